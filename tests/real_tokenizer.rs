//! Checks against the real LLaMA-2 tokenizer, converted to a Hugging Face fast-tokenizer directory by
//! `tools/reference/convert_llama_tokenizer.py` (transformers 4.40.1's slow -> fast converter plus
//! `<PAD>` = 32000, as OpenVLA has it). The files are not in the repository:
//!
//! ```text
//! git --git-dir=<llama2.c mirror> show HEAD:tokenizer.model > /tmp/llama2-tokenizer.model
//! python tools/reference/convert_llama_tokenizer.py --model /tmp/llama2-tokenizer.model --out /tmp/llama2-tok
//! VLA_LLAMA2_TOKENIZER_DIR=/tmp/llama2-tok cargo test --test real_tokenizer -- --ignored
//! ```
//!
//! The tests use the `tokenizers` crate directly, so they pin down what the runtime's tokenizer
//! loading has to reproduce (docs/openvla-inference.md section 6.2), and they compare the tiny test
//! tokenizer of `vla_tools::tiny::tokenizer` with the real one's layout.

use std::path::PathBuf;
use tokenizers::Tokenizer;
use vla_tools::tiny::tokenizer as tiny;

const DIR_ENV: &str = "VLA_LLAMA2_TOKENIZER_DIR";

/// OpenVLA's ids for "put the eggplant in the basket" (BOS, prompt, then the appended 29871).
const EGGPLANT_IDS: [u32; 22] = [
    1, 512, 29901, 1724, 3158, 881, 278, 19964, 2125, 304, 1925, 278, 19710, 24389, 297, 278, 25972, 29973, 13, 3744,
    29901, 29871,
];

const LIBERO_SPATIAL_INSTRUCTION: &str =
    "pick up the black bowl between the plate and the ramekin and place it on the plate";

/// The same prompt encoded by Python transformers 4.40.1 (`AutoTokenizer.from_pretrained(dir)`, a
/// `LlamaTokenizerFast`) on the converted files, plus 29871. SentencePiece itself
/// (`sentencepiece` 0.2, `[1] + sp.encode(prompt) + [29871]`) gives the same 35 ids.
const LIBERO_SPATIAL_IDS_PYTHON: [u32; 35] = [
    1, 512, 29901, 1724, 3158, 881, 278, 19964, 2125, 304, 5839, 701, 278, 4628, 12580, 29880, 1546, 278, 15284, 322,
    278, 364, 420, 9089, 322, 2058, 372, 373, 278, 15284, 29973, 13, 3744, 29901, 29871,
];

const HOW_TO_MAKE: &str = "make one with tools/reference/convert_llama_tokenizer.py";

fn tokenizer_dir() -> PathBuf {
    match std::env::var_os(DIR_ENV) {
        Some(d) if !d.is_empty() => {
            let dir = PathBuf::from(d);
            assert!(
                dir.join("tokenizer.json").is_file(),
                "{DIR_ENV}={}: no tokenizer.json there ({HOW_TO_MAKE})",
                dir.display()
            );
            dir
        }
        _ => panic!(
            "{DIR_ENV} is not set: point it at a directory holding the real LLaMA-2 tokenizer.json \
             ({HOW_TO_MAKE}), e.g. {DIR_ENV}=/tmp/llama2-tok cargo test --test real_tokenizer -- --ignored"
        ),
    }
}

fn load() -> Tokenizer {
    let path = tokenizer_dir().join("tokenizer.json");
    Tokenizer::from_file(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

fn read_json(name: &str) -> serde_json::Value {
    let path = tokenizer_dir().join(name);
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// What OpenVLA's `predict_action` feeds the model: the prompt with special tokens (BOS), then
/// token 29871 unless the ids already end with it.
fn openvla_ids(tok: &Tokenizer, instruction: &str) -> Vec<u32> {
    let prompt = tiny::openvla_prompt(instruction);
    let mut ids = tok.encode(prompt.as_str(), true).expect("encode").get_ids().to_vec();
    if ids.last() != Some(&29871) {
        ids.push(29871);
    }
    ids
}

#[test]
#[ignore = "needs the real LLaMA-2 tokenizer.json: see tools/reference/convert_llama_tokenizer.py"]
fn eggplant_prompt_matches_openvla() {
    let tok = load();
    assert_eq!(tok.get_vocab_size(false), 32000);
    assert_eq!(tok.get_vocab_size(true), 32001);
    for (piece, id) in [("<unk>", 0), ("<s>", 1), ("</s>", 2), ("<0x0A>", 13), ("\u{2581}", 29871), ("<PAD>", 32000)] {
        assert_eq!(tok.token_to_id(piece), Some(id), "{piece:?}");
    }
    let ids = openvla_ids(&tok, "put the eggplant in the basket");
    assert_eq!(ids, EGGPLANT_IDS);
    assert_eq!(&ids[..10], &[1, 512, 29901, 1724, 3158, 881, 278, 19964, 2125, 304], "fixed prefix");
    let prompt = tiny::openvla_prompt("put the eggplant in the basket");
    assert_eq!(tok.decode(&ids[..ids.len() - 1], true).unwrap(), prompt);
}

#[test]
#[ignore = "needs the real LLaMA-2 tokenizer.json: see tools/reference/convert_llama_tokenizer.py"]
fn libero_spatial_prompt_matches_python() {
    let tok = load();
    let ids = openvla_ids(&tok, LIBERO_SPATIAL_INSTRUCTION);
    assert_eq!(ids.len(), 35, "{ids:?}");
    assert_eq!(ids, LIBERO_SPATIAL_IDS_PYTHON);
    // L_ids = 15 + n_instr, with the instruction tokenized in context.
    let n_instr = ids.len() - 10 - 5;
    assert_eq!(&ids[ids.len() - 5..], &[29973, 13, 3744, 29901, 29871]);
    assert_eq!(n_instr, 20);
}

#[test]
#[ignore = "needs the real LLaMA-2 tokenizer.json: see tools/reference/convert_llama_tokenizer.py"]
fn byte_fallback_on_the_real_tokenizer() {
    let tok = load();
    let text = "wörld 🙂\tend";
    let enc = tok.encode(text, true).unwrap();
    assert!(!enc.get_ids().contains(&0), "{:?}", enc.get_tokens());
    assert!(enc.get_tokens().iter().any(|t| t == "<0xF0>"), "{:?}", enc.get_tokens());
    assert_eq!(tok.decode(enc.get_ids(), true).unwrap(), text);
}

/// The tiny generator mimics the converter's output: same tokenizer.json apart from vocab and
/// merges, same ids for the specials, the byte tokens and "▁", and companion files that agree.
#[test]
#[ignore = "needs the real LLaMA-2 tokenizer.json: see tools/reference/convert_llama_tokenizer.py"]
fn tiny_tokenizer_has_the_real_layout() {
    let mut real = read_json("tokenizer.json");
    let mut mine = tiny::llama_style_tokenizer_value(0);
    let real_vocab = real["model"]["vocab"].take();
    let mine_vocab = mine["model"]["vocab"].take();
    let real_merges = real["model"]["merges"].take();
    let mine_merges = mine["model"]["merges"].take();
    assert_eq!(mine, real, "tokenizer.json outside vocab/merges");
    assert_eq!(real_vocab.as_object().unwrap().len(), mine_vocab.as_object().unwrap().len());
    assert!(real_merges[0].is_string() && mine_merges[0].is_string(), "both write merges as \"a b\" strings");
    for piece in ["<unk>", "<s>", "</s>", "<0x00>", "<0x0A>", "<0xFF>", "\u{2581}"] {
        assert_eq!(mine_vocab[piece], real_vocab[piece], "{piece:?}");
    }
    for b in 0..=255u8 {
        let p = tiny::byte_piece(b);
        assert_eq!(mine_vocab[&p], real_vocab[&p], "{p}");
    }

    for (name, text) in
        [("special_tokens_map.json", tiny::special_tokens_map_json()), ("added_tokens.json", tiny::added_tokens_json())]
    {
        let mine: serde_json::Value = serde_json::from_str(&text).unwrap();
        assert_eq!(mine, read_json(name), "{name}");
    }
    // tokenizer_config.json: every key the tiny one writes has the real value (the real directory may
    // carry more, e.g. openvla-7b's auto_map / processor_class / sp_model_kwargs).
    let real_cfg = read_json("tokenizer_config.json");
    let mine_cfg: serde_json::Value = serde_json::from_str(&tiny::tokenizer_config_json()).unwrap();
    for (k, v) in mine_cfg.as_object().unwrap() {
        assert_eq!(Some(v), real_cfg.get(k), "tokenizer_config.json key {k}");
    }
}
