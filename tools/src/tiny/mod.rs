//! The tiny model generator (to be written).
pub mod tokenizer;
