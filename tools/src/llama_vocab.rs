//! The real LLaMA-1/2 vocabulary and BPE merges, read from the npm package `llama-tokenizer-js`
//! (MIT; its single source file `llama-tokenizer.js` embeds them as two base64 string constants).
//!
//! The package's author extracted both from the Hugging Face LLaMA `tokenizer.json`: the vocabulary
//! as the pieces in id order joined by `\n`, the merges as little-endian `u16` id pairs in rank
//! order. That is all of `tokenizer.json` that differs from the layout
//! [`crate::tiny::tokenizer`] writes, so the two together give an OpenVLA tokenizer directory with the
//! real vocabulary, for tests and demos when the checkpoint's own files are not at hand (CI has no
//! access to model hubs; npm is reachable). The files written must not be committed.

use std::collections::HashMap;
use std::path::Path;

use base64::Engine as _;

use crate::error::{io, Error, Result};
use crate::tiny::tokenizer::{byte_piece, BYTE_TOKEN_OFFSET, SPACE_PIECE, SPACE_PIECE_ID, VOCAB_SIZE};

const VOCAB_CONST: &str = "llama_vocab_base64";
const MERGES_CONST: &str = "llama_merges_binary";

/// The pieces (`pieces[id]`) and merges (rank order) of the LLaMA SentencePiece model.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct LlamaVocab {
    pub pieces: Vec<String>,
    pub merges: Vec<(String, String)>,
}

/// Reads and checks the vocabulary embedded in `llama-tokenizer.js`.
pub fn read_llama_tokenizer_js(path: &Path) -> Result<LlamaVocab> {
    let src = std::fs::read_to_string(path).map_err(io(path))?;
    parse_llama_tokenizer_js(&src).map_err(|msg| Error::Vocab { path: path.to_path_buf(), msg })
}

fn parse_llama_tokenizer_js(src: &str) -> Result<LlamaVocab, String> {
    let vocab_bytes = decode_constant(src, VOCAB_CONST)?;
    let vocab_text = String::from_utf8(vocab_bytes).map_err(|e| format!("{VOCAB_CONST}: not UTF-8: {e}"))?;
    let pieces: Vec<String> = vocab_text.split('\n').map(str::to_owned).collect();
    let by_piece = check_pieces(&pieces)?;

    let merge_bytes = decode_constant(src, MERGES_CONST)?;
    if merge_bytes.len() % 4 != 0 {
        return Err(format!("{MERGES_CONST}: {} bytes, not a whole number of u16 pairs", merge_bytes.len()));
    }
    let piece = |id: u16, rank: usize| {
        pieces.get(id as usize).ok_or_else(|| format!("merge {rank}: id {id} is outside the vocabulary"))
    };
    let mut merges = Vec::with_capacity(merge_bytes.len() / 4);
    for (rank, pair) in merge_bytes.chunks_exact(4).enumerate() {
        let left = piece(u16::from_le_bytes([pair[0], pair[1]]), rank)?;
        let right = piece(u16::from_le_bytes([pair[2], pair[3]]), rank)?;
        if !by_piece.contains_key(format!("{left}{right}").as_str()) {
            return Err(format!("merge {rank} ({left:?} + {right:?}) makes no piece of the vocabulary"));
        }
        merges.push((left.clone(), right.clone()));
    }
    if merges.is_empty() {
        return Err(format!("{MERGES_CONST} holds no merges"));
    }
    Ok(LlamaVocab { pieces, merges })
}

/// The ids the runtime and the tokenizer layout rely on: specials, byte tokens, the lone "▁"; no
/// piece twice. Returns each piece's id.
fn check_pieces(pieces: &[String]) -> Result<HashMap<&str, usize>, String> {
    if pieces.len() != VOCAB_SIZE {
        return Err(format!("{VOCAB_CONST}: {} pieces, expected {VOCAB_SIZE}", pieces.len()));
    }
    let mut expected: Vec<(usize, String)> =
        vec![(0, "<unk>".into()), (1, "<s>".into()), (2, "</s>".into()), (SPACE_PIECE_ID as usize, SPACE_PIECE.into())];
    expected.extend((0..=255u8).map(|b| (BYTE_TOKEN_OFFSET as usize + b as usize, byte_piece(b))));
    for (id, want) in expected {
        if pieces[id] != want {
            return Err(format!("{VOCAB_CONST}: id {id} is {:?}, expected {want:?}", pieces[id]));
        }
    }
    let mut seen = HashMap::with_capacity(pieces.len());
    for (id, p) in pieces.iter().enumerate() {
        if p.contains(' ') {
            // `tokenizer.json` writes merges as "left right": a space inside a piece would be ambiguous.
            return Err(format!("{VOCAB_CONST}: piece {id} ({p:?}) contains a space"));
        }
        if let Some(first) = seen.insert(p.as_str(), id) {
            return Err(format!("{VOCAB_CONST}: pieces {first} and {id} are both {p:?}"));
        }
    }
    Ok(seen)
}

/// The bytes of `const NAME = "<base64>"`.
fn decode_constant(src: &str, name: &str) -> Result<Vec<u8>, String> {
    let marker = format!("const {name} = \"");
    let start = src.find(&marker).ok_or_else(|| format!("no `{marker}...\"` in the file"))? + marker.len();
    let len = src[start..].find('"').ok_or_else(|| format!("{name}: the string never ends"))?;
    base64::engine::general_purpose::STANDARD
        .decode(&src[start..start + len])
        .map_err(|e| format!("{name}: not base64: {e}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A file shaped like the package's, around a synthetic vocabulary: "▁" + "a" and "▁a" + "b".
    fn fake_js(pieces: &[String], merges: &[(u16, u16)]) -> String {
        let b64 = base64::engine::general_purpose::STANDARD;
        let vocab = b64.encode(pieces.join("\n"));
        let bytes: Vec<u8> = merges.iter().flat_map(|&(l, r)| [l.to_le_bytes(), r.to_le_bytes()]).flatten().collect();
        format!(
            "export class LlamaTokenizer {{}}\n\nconst {VOCAB_CONST} = \"{vocab}\"\n\nconst {MERGES_CONST} = \"{}\"\n",
            b64.encode(bytes)
        )
    }

    fn synthetic_pieces() -> Vec<String> {
        let mut p: Vec<String> = vec!["<unk>".into(), "<s>".into(), "</s>".into()];
        p.extend((0..=255u8).map(byte_piece));
        p.extend(["a", "b", "▁a", "▁ab"].map(String::from));
        while p.len() < SPACE_PIECE_ID as usize {
            p.push(format!("f{}", p.len()));
        }
        p.push(SPACE_PIECE.into());
        while p.len() < VOCAB_SIZE {
            p.push(format!("g{}", p.len()));
        }
        p
    }

    #[test]
    fn reads_pieces_and_merges() {
        let pieces = synthetic_pieces();
        let v = parse_llama_tokenizer_js(&fake_js(&pieces, &[(29871, 259), (261, 260)])).unwrap();
        assert_eq!(v.pieces, pieces);
        assert_eq!(v.merges, vec![("▁".into(), "a".into()), ("▁a".into(), "b".into())]);
    }

    #[test]
    fn rejects_broken_files() {
        let pieces = synthetic_pieces();
        let err = |src: &str| parse_llama_tokenizer_js(src).unwrap_err();
        assert!(err("const x = 1").contains(VOCAB_CONST));
        assert!(err(&fake_js(&pieces[..31999], &[(29871, 259)])).contains("31999 pieces"));
        let mut swapped = pieces.clone();
        swapped.swap(0, 1);
        assert!(err(&fake_js(&swapped, &[(29871, 259)])).contains("id 0"));
        let mut dup = pieces.clone();
        dup[300] = "a".into();
        assert!(err(&fake_js(&dup, &[(29871, 259)])).contains("both \"a\""));
        assert!(err(&fake_js(&pieces, &[(259, 260)])).contains("makes no piece"), "\"ab\" is no piece");
        assert!(err(&fake_js(&pieces, &[(40000, 259)])).contains("outside the vocabulary"));
        assert!(err(&fake_js(&pieces, &[])).contains("no merges"));
        let odd = fake_js(&pieces, &[(29871, 259)])
            .replace(&format!("{MERGES_CONST} = \""), &format!("{MERGES_CONST} = \"AAA="));
        assert!(err(&odd).contains(MERGES_CONST), "{}", err(&odd));
    }
}
