//! CUDA C++ kernel sources, one op family per file, embedded in the crate and compiled at run time
//! with NVRTC. The CUDA backend (a later milestone) builds on this crate; it knows shapes, not models.
