//! Fail-safe rules shared by the serving paths (to be written).
