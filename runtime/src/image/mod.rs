//! Image preprocessing (to be written).
