//! The OpenVLA prompt and its tokenization with the checkpoint's own `tokenizer.json`.

use std::path::{Path, PathBuf};

use crate::error::{Error, Result};

/// OpenVLA appends the lone SentencePiece space "▁" (id 29871 in LLaMA-2) after `Out:`, which
/// restores the prefix the model saw in training.
pub const SPACE_TOKEN: u32 = 29871;

/// Longest instruction accepted, in bytes (a robot instruction is a sentence, not a document).
pub const MAX_INSTRUCTION_BYTES: usize = 4096;

/// The OpenVLA v1 prompt for an instruction (lower-cased as in training and inference).
pub fn prompt_text(instruction: &str) -> String {
    format!("In: What action should the robot take to {}?\nOut:", instruction.to_lowercase())
}

/// The checkpoint's tokenizer.
pub struct PromptTokenizer {
    path: PathBuf,
    inner: tokenizers::Tokenizer,
}

impl PromptTokenizer {
    /// Loads `tokenizer.json` from a model directory.
    pub fn load(dir: &Path) -> Result<Self> {
        let path = dir.join("tokenizer.json");
        if !path.exists() {
            return Err(Error::MissingFile { path, what: "tokenizer (tokenizer.json)" });
        }
        let inner = tokenizers::Tokenizer::from_file(&path)
            .map_err(|e| Error::Tokenizer { path: path.clone(), msg: e.to_string() })?;
        Ok(PromptTokenizer { path, inner })
    }

    /// Token ids of the full prompt: BOS, the template with the instruction, then [`SPACE_TOKEN`].
    pub fn prompt_ids(&self, instruction: &str) -> Result<Vec<u32>> {
        let instruction = instruction.trim();
        if instruction.is_empty() {
            return Err(Error::Input("the instruction is empty".into()));
        }
        if instruction.len() > MAX_INSTRUCTION_BYTES {
            return Err(Error::Input(format!(
                "the instruction is {} bytes long; the limit is {MAX_INSTRUCTION_BYTES}",
                instruction.len()
            )));
        }
        let enc = self
            .inner
            .encode(prompt_text(instruction), true)
            .map_err(|e| Error::Tokenizer { path: self.path.clone(), msg: e.to_string() })?;
        let mut ids = enc.get_ids().to_vec();
        if ids.last() != Some(&SPACE_TOKEN) {
            ids.push(SPACE_TOKEN);
        }
        Ok(ids)
    }

    pub fn inner(&self) -> &tokenizers::Tokenizer {
        &self.inner
    }
}
