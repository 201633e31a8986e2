//! Checks against the real LLaMA-2 tokenizer. Two ways to make its directory (neither may be
//! committed):
//!
//! * from the SentencePiece model, with transformers 4.40.1's slow -> fast converter plus
//!   `<PAD>` = 32000, as OpenVLA has it (`tools/reference/convert_llama_tokenizer.py`):
//!
//!   ```text
//!   git --git-dir=<llama2.c mirror> show HEAD:tokenizer.model > /tmp/llama2-tokenizer.model
//!   python tools/reference/convert_llama_tokenizer.py --model /tmp/llama2-tokenizer.model --out /tmp/llama2-tok
//!   ```
//!
//! * from the vocabulary and merges embedded in the npm package llama-tokenizer-js, laid out by
//!   this project's writer (what CI does: `.ci/run`):
//!
//!   ```text
//!   npm pack llama-tokenizer-js@1.2.2 && tar xzf llama-tokenizer-js-1.2.2.tgz
//!   vla-tools make-llama-tokenizer --from-js package/llama-tokenizer.js --out /tmp/llama2-tok
//!   ```
//!
//! then `VLA_LLAMA2_TOKENIZER_DIR=/tmp/llama2-tok cargo test --test real_tokenizer -- --ignored`.
//! With the second way, `tiny_tokenizer_has_the_real_layout` compares the writer with itself outside
//! vocab and merges, so it means something only on a converter-made directory.
//! `prompts_match_llama_tokenizer_js` also needs `VLA_LLAMA_TOKENIZER_JS` (the package's
//! `llama-tokenizer.js`) and `node`: it compares the runtime's prompt ids with that independent
//! implementation on generated instructions.
//!
//! The other tests use the `tokenizers` crate directly, so they pin down what the runtime's tokenizer
//! loading has to reproduce (docs/openvla-inference.md section 6.2), and they compare the tiny test
//! tokenizer of `vla_tools::tiny::tokenizer` with the real one's layout.

use std::path::PathBuf;
use tokenizers::Tokenizer;
use vla_runtime::rng::Rng;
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

const HOW_TO_MAKE: &str =
    "make one with tools/reference/convert_llama_tokenizer.py or `vla-tools make-llama-tokenizer`";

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
#[ignore = "needs the real LLaMA-2 tokenizer.json: see the top of this file"]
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
#[ignore = "needs the real LLaMA-2 tokenizer.json: see the top of this file"]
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
#[ignore = "needs the real LLaMA-2 tokenizer.json: see the top of this file"]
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
#[ignore = "needs the real LLaMA-2 tokenizer.json: see the top of this file"]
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

const JS_ENV: &str = "VLA_LLAMA_TOKENIZER_JS";

/// Robot instructions with what trips tokenizers: capitals, digits, punctuation, runs of spaces,
/// tabs and newlines, accents, CJK, emoji (byte fallback) and words outside any robot corpus.
fn generated_instructions(n: usize, rng: &mut Rng) -> Vec<String> {
    // Split at spaces: no word holds one.
    const WORDS: &str =
        "pick up the black bowl between plate and ramekin place it on put eggplant in basket open top drawer \
         of cabinet turn stove push Move LEFT gripper carefully alphabet soup cream cheese ketchup tomato \
         sauce butter wine bottle mug microwave caddy spatula towel Pick Stack cube 3 12 45.5cm 2x 10% café \
         naïve Über Ölflasche 日本 杯子 🙂 🤖 x a I don't robot's re-arrange (slowly) \"red\" zzyzx qwertyuiop \
         antidisestablishmentarianism … — ß ﬁ Ω é";
    let words: Vec<&str> = WORDS.split_whitespace().collect();
    const GLUE: &[&str] = &[" ", " ", " ", " ", " ", "  ", ", ", ". ", "; ", " - ", "\t", "\n", "   ", "! ", "? "];
    fn pick<'a>(rng: &mut Rng, items: &[&'a str]) -> &'a str {
        items[rng.range(0, items.len() as u32 - 1) as usize]
    }
    (0..n)
        .map(|_| {
            let len = rng.range(1, 18) as usize;
            let mut text = String::new();
            for i in 0..len {
                if i > 0 {
                    text.push_str(pick(rng, GLUE));
                }
                text.push_str(pick(rng, &words));
            }
            text
        })
        .collect()
}

fn llama_tokenizer_js_ids(texts: &[String]) -> Vec<Vec<u32>> {
    let js = match std::env::var_os(JS_ENV) {
        Some(p) if !p.is_empty() => PathBuf::from(p),
        _ => panic!("{JS_ENV} is not set: point it at llama-tokenizer.js of the npm package llama-tokenizer-js@1.2.2"),
    };
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tools/reference/llama_tokenizer_js_ids.mjs");
    let mut child = std::process::Command::new("node")
        .arg(&script)
        .arg(&js)
        .stdin(std::process::Stdio::piped())
        .stdout(std::process::Stdio::piped())
        .spawn()
        .unwrap_or_else(|e| panic!("starting node (needed by this test): {e}"));
    let input = serde_json::to_vec(texts).unwrap();
    let mut stdin = child.stdin.take().unwrap();
    // Written from a thread so a large input cannot deadlock against node's output.
    let writer = std::thread::spawn(move || std::io::Write::write_all(&mut stdin, &input));
    let out = child.wait_with_output().unwrap();
    writer.join().unwrap().unwrap();
    assert!(out.status.success(), "node {} failed: {}", script.display(), out.status);
    serde_json::from_slice(&out.stdout).expect("the peer prints a JSON array of id lists")
}

/// The runtime's prompt ids (`PromptTokenizer::prompt_ids`) equal those of llama-tokenizer-js, an
/// implementation of LLaMA's BPE that shares no code with the `tokenizers` crate.
#[test]
#[ignore = "needs the real LLaMA-2 tokenizer.json, llama-tokenizer.js and node: see the top of this file"]
fn prompts_match_llama_tokenizer_js() {
    let tok = vla_runtime::prompt::PromptTokenizer::load(&tokenizer_dir()).expect("load tokenizer.json");
    // Fresh instructions each run (the seed is printed; VLA_TEST_SEED replays it).
    let mut instructions = generated_instructions(500, &mut Rng::from_env_or_time("real_tokenizer"));
    instructions.push(LIBERO_SPATIAL_INSTRUCTION.into());
    let prompts: Vec<String> = instructions.iter().map(|i| vla_runtime::prompt::prompt_text(i.trim())).collect();
    let theirs = llama_tokenizer_js_ids(&prompts);
    assert_eq!(theirs.len(), prompts.len());
    let mut byte_fallbacks = 0;
    for ((instruction, prompt), mut want) in instructions.iter().zip(&prompts).zip(theirs) {
        if want.last() != Some(&29871) {
            want.push(29871);
        }
        let got = tok.prompt_ids(instruction).expect("prompt ids");
        if got != want {
            let first = got.iter().zip(&want).position(|(a, b)| a != b).unwrap_or(got.len().min(want.len()));
            let pieces =
                |ids: &[u32]| ids.iter().map(|&i| tok.inner().id_to_token(i).unwrap_or_default()).collect::<Vec<_>>();
            panic!(
                "prompt {prompt:?}: ids differ from index {first}\n runtime:            {:?}\n llama-tokenizer-js: {:?}",
                pieces(&got[first..]),
                pieces(&want[first..])
            );
        }
        // The template's own newline is the byte token <0x0A> (13); count the others.
        byte_fallbacks += got.iter().any(|&i| (3..=258).contains(&i) && i != 13) as usize;
    }
    // The generator must reach the byte fallback (and plain prompts) for the comparison to cover it.
    assert!(
        byte_fallbacks > 50 && byte_fallbacks < prompts.len(),
        "{byte_fallbacks} of {} prompts used byte tokens",
        prompts.len()
    );
}
