//! Tiny LLaMA-style tokenizer generator (to be written).
