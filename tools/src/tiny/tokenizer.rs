//! A LLaMA-2-style `tokenizer.json` (plus the companion files of a Hugging Face
//! `LlamaTokenizerFast` directory) for tiny test models.
//!
//! The layout follows what transformers' slow -> fast converter (`LlamaConverter`) writes for the real
//! LLaMA-2 SentencePiece model, which is also what `openvla/openvla-7b` ships:
//!
//! * model: BPE with `byte_fallback: true`, `fuse_unk: true`, unk `<unk>`;
//! * normalizer: `Sequence[Prepend("▁"), Replace(" ", "▁")]`, no pre-tokenizer;
//! * post-processor: `TemplateProcessing` adding `<s>` (id 1) in front (pair: `<s> $A <s> $B`);
//! * decoder: `Sequence[Replace("▁", " "), ByteFallback, Fuse, Strip(" ", 1, 0)]`;
//! * added tokens `<unk>` = 0, `<s>` = 1, `</s>` = 2 and `<PAD>` = 32000, all special.
//!
//! The vocabulary has exactly [`VOCAB_SIZE`] = 32000 model pieces:
//!
//! | ids | pieces |
//! |---|---|
//! | 0, 1, 2 | `<unk>`, `<s>`, `</s>` |
//! | 3 ..= 258 | byte tokens `<0x00>` ..= `<0xFF>` (as in LLaMA) |
//! | 259 .. 259 + 94 | the printable ASCII characters `!` ..= `~` |
//! | then | pieces made by BPE merges learned from a built-in robot-instruction corpus |
//! | then, up to 31999 | filler pieces (seeded, never produced by a merge) |
//! | 29871 | the lone piece `▁`, as in the real LLaMA vocabulary |
//!
//! (In the real LLaMA-2 vocabulary the single characters sit at 29871..=31999 after the merged
//! pieces; here they come first. Only ids 0..=258 and 29871 are meant to agree with LLaMA.)
//!
//! Characters outside printable ASCII (newline, `ö`, emoji, ...) have no piece of their own and are
//! encoded through the byte tokens, so no input ever produces `<unk>`.
//!
//! The merges are learned by a small deterministic BPE learner over the built-in corpus plus
//! instructions generated from `seed`; words are split at `▁` (which starts a word) and between
//! letters and punctuation, and digits stay single, like SentencePiece's defaults for LLaMA.
//!
//! Merges format: [`llama_style_tokenizer_json`] writes merges as `"left right"` strings, the format of
//! the real LLaMA-2 / OpenVLA `tokenizer.json` and the only one the Python `tokenizers` 0.19 that
//! transformers 4.40.1 requires can read. The Rust `tokenizers` 0.23 crate reads that format and
//! writes `[["left", "right"]]` pairs when it serialises; [`MergesFormat::Pairs`] gives that form.
//! No piece contains a space, so the string form is unambiguous.

use serde::ser::{SerializeMap, SerializeSeq};
use serde::{Serialize, Serializer};
use std::collections::{BTreeMap, HashMap, HashSet};
use std::path::Path;

/// Number of pieces in the BPE model (ids 0..32000); `<PAD>` = 32000 is an added token on top.
pub const VOCAB_SIZE: usize = 32000;
/// Model pieces plus the added `<PAD>` token.
pub const VOCAB_SIZE_WITH_PAD: usize = VOCAB_SIZE + 1;
pub const UNK_TOKEN: &str = "<unk>";
pub const BOS_TOKEN: &str = "<s>";
pub const EOS_TOKEN: &str = "</s>";
pub const PAD_TOKEN: &str = "<PAD>";
pub const UNK_ID: u32 = 0;
pub const BOS_ID: u32 = 1;
pub const EOS_ID: u32 = 2;
pub const PAD_ID: u32 = 32000;
/// Id of `<0x00>`; byte `b` is token `BYTE_TOKEN_OFFSET + b`.
pub const BYTE_TOKEN_OFFSET: u32 = 3;
/// The SentencePiece word-boundary marker.
pub const SPACE_PIECE: &str = "\u{2581}";
/// Id of the lone piece "▁" (OpenVLA appends it to every prompt).
pub const SPACE_PIECE_ID: u32 = 29871;
/// Model max length written to tokenizer_config.json (LLaMA-2 / OpenVLA).
pub const MODEL_MAX_LENGTH: usize = 2048;

/// First id after the byte tokens.
const FIRST_CHAR_ID: u32 = BYTE_TOKEN_OFFSET + 256;
/// Upper bound on learned merges (the corpus gives far fewer; this only guards the id layout).
const MAX_MERGES: usize = 8000;
/// A pair must occur at least this often to be merged.
const MIN_PAIR_FREQUENCY: u64 = 2;
/// Instructions generated from the seed, on top of the built-in ones.
const GENERATED_INSTRUCTIONS: usize = 160;

/// How `model.merges` is written.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MergesFormat {
    /// `["▁ t", "e r", ...]`: the real LLaMA-2 tokenizer.json format (readable by Python tokenizers
    /// 0.19 / transformers 4.40.1 and by the Rust crate).
    Strings,
    /// `[["▁", "t"], ["e", "r"], ...]`: what tokenizers 0.23 (Rust) and Python >= 0.20 write.
    Pairs,
}

/// The pieces and merges of a generated tokenizer.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct TinyVocab {
    /// `pieces[id]`, exactly [`VOCAB_SIZE`] entries, all distinct.
    pub pieces: Vec<String>,
    /// BPE merges in rank order; `left + right` is always a piece.
    pub merges: Vec<(String, String)>,
    /// Number of pieces created by merges (they follow the single characters).
    pub merged_pieces: usize,
}

/// The OpenVLA prompt for an instruction (lower-cased, no trailing space).
pub fn openvla_prompt(instruction: &str) -> String {
    format!("In: What action should the robot take to {}?\nOut:", instruction.to_lowercase())
}

/// The byte token of `b`, e.g. `<0x0A>`.
pub fn byte_piece(b: u8) -> String {
    format!("<0x{b:02X}>")
}

// ---------------------------------------------------------------------------------------------
// Deterministic pseudo-random numbers (SplitMix64).

struct SplitMix64(u64);

impl SplitMix64 {
    fn new(seed: u64) -> Self {
        SplitMix64(seed ^ 0x5EED_70CE_11A1_1A2A)
    }
    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next_u64() % n as u64) as usize
    }
    fn pick<'a, T>(&mut self, items: &'a [T]) -> &'a T {
        &items[self.below(items.len())]
    }
}

// ---------------------------------------------------------------------------------------------
// The training corpus.

/// Robot-manipulation instructions in the style of LIBERO and BridgeData (written for this crate).
const INSTRUCTIONS: &[&str] = &[
    "pick up the black bowl between the plate and the ramekin and place it on the plate",
    "pick up the black bowl next to the ramekin and place it on the plate",
    "pick up the black bowl from the table center and place it on the plate",
    "pick up the black bowl on the cookie box and place it on the plate",
    "pick up the black bowl in the top drawer of the wooden cabinet and place it on the plate",
    "pick up the black bowl on the ramekin and place it on the plate",
    "pick up the black bowl next to the cookie box and place it on the plate",
    "pick up the black bowl on the stove and place it on the plate",
    "pick up the black bowl next to the plate and place it on the plate",
    "pick up the black bowl on the wooden cabinet and place it on the plate",
    "pick up the alphabet soup and place it in the basket",
    "pick up the cream cheese and place it in the basket",
    "pick up the salad dressing and place it in the basket",
    "pick up the tomato sauce and place it in the basket",
    "pick up the ketchup and place it in the basket",
    "pick up the butter and place it in the basket",
    "pick up the milk and place it in the basket",
    "pick up the orange juice and place it in the basket",
    "pick up the chocolate pudding and place it in the basket",
    "pick up the cup and put it in the sink",
    "pick up the red cup and place it on the saucer",
    "pick up the book and place it in the back compartment of the caddy",
    "open the middle drawer of the cabinet",
    "open the top drawer and put the bowl inside",
    "close the top drawer of the cabinet",
    "put the bowl on the stove",
    "put the bowl on the plate",
    "put the bowl on top of the cabinet",
    "put the wine bottle on top of the cabinet",
    "put the wine bottle on the rack",
    "put the cream cheese in the bowl",
    "push the plate to the front of the stove",
    "turn on the stove",
    "turn on the stove and put the moka pot on it",
    "put both the alphabet soup and the tomato sauce in the basket",
    "put both the cream cheese box and the butter in the basket",
    "put the black bowl in the bottom drawer of the cabinet and close it",
    "put the white mug on the left plate and put the yellow and white mug on the right plate",
    "put the white mug on the plate and put the chocolate pudding to the right of the plate",
    "put the eggplant in the basket",
    "put the carrot on the plate",
    "put the spoon on the towel",
    "put the corn in the pot",
    "put the mushroom in the metal pot",
    "flip the pot upright which is in the sink",
    "stack the green block on the yellow block",
    "stack the blue cup on top of the red cup",
    "close the microwave door",
    "open the microwave and put the bowl inside",
    "wipe the table with the sponge",
    "move the red cup to the left side of the table",
    "move the banana close to the pan",
    "fold the cloth from the bottom left corner to the top right corner",
    "sweep the beans into the dustpan",
    "lift the lid off the pot and place it on the counter",
    "take the apple out of the drawer",
    "knock the can over",
    "place the knife in the sink",
    "slide the plate to the right",
    "rotate the bottle so the label faces the camera",
];

/// Plain sentences about the robot, so common words also appear outside the prompt.
const SENTENCES: &[&str] = &[
    "The robot arm moves its gripper above the bowl, then closes the gripper and lifts the bowl.",
    "The policy predicts seven action tokens: three for position, three for rotation and one for the gripper.",
    "Each action is a small change of the end effector position and orientation.",
    "The gripper opens when the value is high and closes when it is low.",
    "A camera image of the table is shown to the model together with the instruction.",
    "What should the robot do next? It should pick up the object and place it in the target.",
    "The plate is on the left, the bowl is on the right, and the basket is behind them.",
];

const VERBS: &[&str] = &["pick up", "grasp", "lift", "move", "push", "put", "place", "take"];
const COLOURS: &[&str] = &["black", "white", "red", "green", "blue", "yellow", "orange", "purple"];
const OBJECTS: &[&str] = &[
    "bowl", "plate", "cup", "mug", "spoon", "fork", "knife", "bottle", "can", "block", "sponge", "towel", "cloth",
    "pot", "pan", "lid", "apple", "banana", "carrot", "eggplant", "book", "box",
];
const RELATIONS: &[&str] = &[
    "on",
    "in",
    "into",
    "next to",
    "behind",
    "in front of",
    "to the left of",
    "to the right of",
    "on top of",
    "inside",
];
const PLACES: &[&str] = &[
    "the plate",
    "the basket",
    "the table",
    "the sink",
    "the stove",
    "the drawer",
    "the cabinet",
    "the shelf",
    "the tray",
    "the box",
    "the counter",
    "the rack",
];

/// The texts the merges are learned from: every instruction wrapped in the OpenVLA prompt (so the
/// prompt words become single pieces), the plain sentences, and seeded generated instructions.
fn corpus(seed: u64) -> Vec<String> {
    let mut rng = SplitMix64::new(seed);
    let mut texts = Vec::new();
    for instruction in INSTRUCTIONS {
        texts.push(openvla_prompt(instruction));
        texts.push(instruction.to_string());
    }
    texts.extend(SENTENCES.iter().map(|s| s.to_string()));
    for _ in 0..GENERATED_INSTRUCTIONS {
        let instruction = format!(
            "{} the {} {} {} {}",
            rng.pick(VERBS),
            rng.pick(COLOURS),
            rng.pick(OBJECTS),
            rng.pick(RELATIONS),
            rng.pick(PLACES)
        );
        texts.push(openvla_prompt(&instruction));
    }
    texts
}

// ---------------------------------------------------------------------------------------------
// Word splitting and the BPE merge learner.

#[derive(Clone, Copy, PartialEq, Eq)]
enum CharClass {
    Letter,
    Punct,
}

/// Normalises like the tokenizer (prepend "▁", spaces -> "▁") and splits into the words merges are
/// learned within: "▁" starts a word, letters and punctuation are split apart, digits and
/// characters without a piece of their own (newline, non-ASCII) stand alone and are not learned from.
fn split_words(text: &str, singles: &HashSet<char>) -> Vec<String> {
    let space = '\u{2581}';
    let normalized = format!("{space}{}", text.replace(' ', SPACE_PIECE));
    let mut words = Vec::new();
    let mut current = String::new();
    let mut class: Option<CharClass> = None;
    let flush = |current: &mut String, words: &mut Vec<String>| {
        if current.chars().count() >= 2 {
            words.push(std::mem::take(current));
        } else {
            current.clear();
        }
    };
    for c in normalized.chars() {
        if c == space {
            flush(&mut current, &mut words);
            current.push(c);
            class = None;
        } else if !singles.contains(&c) || c.is_ascii_digit() {
            flush(&mut current, &mut words);
            class = None;
        } else {
            let k = if c.is_alphabetic() { CharClass::Letter } else { CharClass::Punct };
            if class.is_some_and(|prev| prev != k) {
                flush(&mut current, &mut words);
            }
            current.push(c);
            class = Some(k);
        }
    }
    flush(&mut current, &mut words);
    words
}

/// Learns BPE merges (most frequent adjacent pair first; ties go to the lexicographically smallest
/// pair) until no pair occurs [`MIN_PAIR_FREQUENCY`] times. Deterministic.
fn learn_merges(word_counts: &BTreeMap<String, u64>, max_merges: usize) -> Vec<(String, String)> {
    let mut symbols: Vec<String> = Vec::new();
    let mut symbol_ids: HashMap<String, u32> = HashMap::new();
    let mut intern = |s: String, symbols: &mut Vec<String>| -> u32 {
        *symbol_ids.entry(s.clone()).or_insert_with(|| {
            symbols.push(s);
            (symbols.len() - 1) as u32
        })
    };
    let mut words: Vec<(Vec<u32>, u64)> = word_counts
        .iter()
        .map(|(w, &n)| (w.chars().map(|c| intern(c.to_string(), &mut symbols)).collect(), n))
        .collect();

    let mut merges = Vec::new();
    let mut seen_pairs: HashSet<(u32, u32)> = HashSet::new();
    while merges.len() < max_merges {
        let mut pair_counts: HashMap<(u32, u32), u64> = HashMap::new();
        for (word, n) in &words {
            for w in word.windows(2) {
                *pair_counts.entry((w[0], w[1])).or_insert(0) += n;
            }
        }
        let best = pair_counts
            .iter()
            .filter(|(_, &n)| n >= MIN_PAIR_FREQUENCY)
            .min_by(|(pa, na), (pb, nb)| {
                nb.cmp(na).then_with(|| {
                    let ka = (&symbols[pa.0 as usize], &symbols[pa.1 as usize]);
                    let kb = (&symbols[pb.0 as usize], &symbols[pb.1 as usize]);
                    ka.cmp(&kb)
                })
            })
            .map(|(&p, _)| p);
        let Some((a, b)) = best else { break };
        let merged = format!("{}{}", symbols[a as usize], symbols[b as usize]);
        let m = intern(merged, &mut symbols);
        if seen_pairs.insert((a, b)) {
            merges.push((symbols[a as usize].clone(), symbols[b as usize].clone()));
        }
        for (word, _) in words.iter_mut() {
            let mut i = 0;
            while i + 1 < word.len() {
                if word[i] == a && word[i + 1] == b {
                    word[i] = m;
                    word.remove(i + 1);
                }
                i += 1;
            }
        }
    }
    merges
}

/// Builds the pieces and merges for `seed`.
pub fn build_vocab(seed: u64) -> TinyVocab {
    let mut pieces: Vec<String> = vec![UNK_TOKEN.into(), BOS_TOKEN.into(), EOS_TOKEN.into()];
    pieces.extend((0..=255u8).map(byte_piece));
    debug_assert_eq!(pieces.len(), FIRST_CHAR_ID as usize);
    let ascii: Vec<char> = ('!'..='~').collect();
    pieces.extend(ascii.iter().map(|c| c.to_string()));
    let singles: HashSet<char> = ascii.iter().copied().chain(std::iter::once('\u{2581}')).collect();

    let mut word_counts: BTreeMap<String, u64> = BTreeMap::new();
    for text in corpus(seed) {
        for w in split_words(&text, &singles) {
            *word_counts.entry(w).or_insert(0) += 1;
        }
    }
    let merges = learn_merges(&word_counts, MAX_MERGES);

    let mut present: HashSet<String> = pieces.iter().cloned().collect();
    present.insert(SPACE_PIECE.to_string());
    let before = pieces.len();
    for (a, b) in &merges {
        let m = format!("{a}{b}");
        if present.insert(m.clone()) {
            pieces.push(m);
        }
    }
    let merged_pieces = pieces.len() - before;
    assert!(
        pieces.len() < SPACE_PIECE_ID as usize,
        "tiny tokenizer: {} merged pieces do not fit below id {SPACE_PIECE_ID}",
        merged_pieces
    );

    // Filler: seeded lower-case "words" (half of them with the "▁" prefix). No merge produces them.
    let mut rng = SplitMix64::new(seed.rotate_left(17) ^ 0xF111_E500);
    while pieces.len() < VOCAB_SIZE {
        if pieces.len() == SPACE_PIECE_ID as usize {
            pieces.push(SPACE_PIECE.to_string());
            continue;
        }
        let len = 3 + rng.below(6);
        let mut p = String::new();
        if rng.below(2) == 0 {
            p.push('\u{2581}');
        }
        for _ in 0..len {
            p.push((b'a' + rng.below(26) as u8) as char);
        }
        if present.insert(p.clone()) {
            pieces.push(p);
        }
    }
    TinyVocab { pieces, merges, merged_pieces }
}

// ---------------------------------------------------------------------------------------------
// JSON writing with a fixed key order (serde_json's own map sorts keys).

enum J {
    Null,
    Bool(bool),
    U(u64),
    S(String),
    A(Vec<J>),
    O(Vec<(String, J)>),
}

impl Serialize for J {
    fn serialize<S: Serializer>(&self, ser: S) -> Result<S::Ok, S::Error> {
        match self {
            J::Null => ser.serialize_unit(),
            J::Bool(b) => ser.serialize_bool(*b),
            J::U(n) => ser.serialize_u64(*n),
            J::S(s) => ser.serialize_str(s),
            J::A(items) => {
                let mut seq = ser.serialize_seq(Some(items.len()))?;
                for item in items {
                    seq.serialize_element(item)?;
                }
                seq.end()
            }
            J::O(fields) => {
                let mut map = ser.serialize_map(Some(fields.len()))?;
                for (k, v) in fields {
                    map.serialize_entry(k, v)?;
                }
                map.end()
            }
        }
    }
}

fn obj(fields: Vec<(&str, J)>) -> J {
    J::O(fields.into_iter().map(|(k, v)| (k.to_string(), v)).collect())
}

fn s(x: &str) -> J {
    J::S(x.to_string())
}

fn pretty(j: &J) -> String {
    serde_json::to_string_pretty(j).expect("serialising JSON to a string cannot fail")
}

/// Companion files end with a newline, as transformers' `save_pretrained` writes them.
fn pretty_file(j: &J) -> String {
    pretty(j) + "\n"
}

const SPECIAL_TOKENS: [(u32, &str); 4] =
    [(UNK_ID, UNK_TOKEN), (BOS_ID, BOS_TOKEN), (EOS_ID, EOS_TOKEN), (PAD_ID, PAD_TOKEN)];

fn template_piece(kind: &str, id: &str, type_id: u64) -> J {
    obj(vec![(kind, obj(vec![("id", s(id)), ("type_id", J::U(type_id))]))])
}

fn tokenizer_json_tree(pieces: &[String], merges: &[(String, String)], format: MergesFormat) -> J {
    let added_tokens = SPECIAL_TOKENS
        .iter()
        .map(|&(id, content)| {
            obj(vec![
                ("id", J::U(id as u64)),
                ("content", s(content)),
                ("single_word", J::Bool(false)),
                ("lstrip", J::Bool(false)),
                ("rstrip", J::Bool(false)),
                ("normalized", J::Bool(false)),
                ("special", J::Bool(true)),
            ])
        })
        .collect();
    let normalizer = obj(vec![
        ("type", s("Sequence")),
        (
            "normalizers",
            J::A(vec![
                obj(vec![("type", s("Prepend")), ("prepend", s(SPACE_PIECE))]),
                obj(vec![
                    ("type", s("Replace")),
                    ("pattern", obj(vec![("String", s(" "))])),
                    ("content", s(SPACE_PIECE)),
                ]),
            ]),
        ),
    ]);
    let post_processor = obj(vec![
        ("type", s("TemplateProcessing")),
        ("single", J::A(vec![template_piece("SpecialToken", BOS_TOKEN, 0), template_piece("Sequence", "A", 0)])),
        (
            "pair",
            J::A(vec![
                template_piece("SpecialToken", BOS_TOKEN, 0),
                template_piece("Sequence", "A", 0),
                template_piece("SpecialToken", BOS_TOKEN, 1),
                template_piece("Sequence", "B", 1),
            ]),
        ),
        (
            "special_tokens",
            obj(vec![(
                BOS_TOKEN,
                obj(vec![
                    ("id", s(BOS_TOKEN)),
                    ("ids", J::A(vec![J::U(BOS_ID as u64)])),
                    ("tokens", J::A(vec![s(BOS_TOKEN)])),
                ]),
            )]),
        ),
    ]);
    let decoder = obj(vec![
        ("type", s("Sequence")),
        (
            "decoders",
            J::A(vec![
                obj(vec![
                    ("type", s("Replace")),
                    ("pattern", obj(vec![("String", s(SPACE_PIECE))])),
                    ("content", s(" ")),
                ]),
                obj(vec![("type", s("ByteFallback"))]),
                obj(vec![("type", s("Fuse"))]),
                obj(vec![("type", s("Strip")), ("content", s(" ")), ("start", J::U(1)), ("stop", J::U(0))]),
            ]),
        ),
    ]);
    let vocab_map = J::O(pieces.iter().enumerate().map(|(i, p)| (p.clone(), J::U(i as u64))).collect());
    let merges = J::A(
        merges
            .iter()
            .map(|(a, b)| match format {
                MergesFormat::Strings => J::S(format!("{a} {b}")),
                MergesFormat::Pairs => J::A(vec![s(a), s(b)]),
            })
            .collect(),
    );
    let model = obj(vec![
        ("type", s("BPE")),
        ("dropout", J::Null),
        ("unk_token", s(UNK_TOKEN)),
        ("continuing_subword_prefix", J::Null),
        ("end_of_word_suffix", J::Null),
        ("fuse_unk", J::Bool(true)),
        ("byte_fallback", J::Bool(true)),
        ("ignore_merges", J::Bool(false)),
        ("vocab", vocab_map),
        ("merges", merges),
    ]);
    obj(vec![
        ("version", s("1.0")),
        ("truncation", J::Null),
        ("padding", J::Null),
        ("added_tokens", J::A(added_tokens)),
        ("normalizer", normalizer),
        ("pre_tokenizer", J::Null),
        ("post_processor", post_processor),
        ("decoder", decoder),
        ("model", model),
    ])
}

/// The tokenizer.json for `seed`, pretty-printed, merges as `"left right"` strings (loads with the
/// Rust crate and with transformers 4.40.1).
pub fn llama_style_tokenizer_json(seed: u64) -> String {
    llama_style_tokenizer_json_with(seed, MergesFormat::Strings)
}

/// The tokenizer.json for `seed` with the chosen merges format.
pub fn llama_style_tokenizer_json_with(seed: u64, format: MergesFormat) -> String {
    let vocab = build_vocab(seed);
    pretty(&tokenizer_json_tree(&vocab.pieces, &vocab.merges, format))
}

/// The tokenizer.json for `seed` as a `serde_json::Value` (object keys sorted; the string form keeps
/// the usual order).
pub fn llama_style_tokenizer_value(seed: u64) -> serde_json::Value {
    serde_json::from_str(&llama_style_tokenizer_json(seed)).expect("generated JSON parses")
}

fn added_token_decoder_entry(content: &str) -> J {
    obj(vec![
        ("content", s(content)),
        ("lstrip", J::Bool(false)),
        ("normalized", J::Bool(false)),
        ("rstrip", J::Bool(false)),
        ("single_word", J::Bool(false)),
        ("special", J::Bool(true)),
    ])
}

/// `tokenizer_config.json`, as transformers 4.40.1 writes it for OpenVLA's tokenizer
/// (`tokenizer_class: "LlamaTokenizer"`, BOS added, no EOS, `legacy: false`, `<PAD>` padding on the right).
pub fn tokenizer_config_json() -> String {
    let decoder = J::O(
        SPECIAL_TOKENS.iter().map(|&(id, content)| (id.to_string(), added_token_decoder_entry(content))).collect(),
    );
    pretty_file(&obj(vec![
        ("add_bos_token", J::Bool(true)),
        ("add_eos_token", J::Bool(false)),
        ("added_tokens_decoder", decoder),
        ("bos_token", s(BOS_TOKEN)),
        ("clean_up_tokenization_spaces", J::Bool(false)),
        ("eos_token", s(EOS_TOKEN)),
        ("legacy", J::Bool(false)),
        ("model_max_length", J::U(MODEL_MAX_LENGTH as u64)),
        ("pad_token", s(PAD_TOKEN)),
        ("padding_side", s("right")),
        ("tokenizer_class", s("LlamaTokenizer")),
        ("unk_token", s(UNK_TOKEN)),
        ("use_default_system_prompt", J::Bool(false)),
    ]))
}

/// `special_tokens_map.json`.
pub fn special_tokens_map_json() -> String {
    pretty_file(&obj(vec![
        ("bos_token", s(BOS_TOKEN)),
        ("eos_token", s(EOS_TOKEN)),
        (
            "pad_token",
            obj(vec![
                ("content", s(PAD_TOKEN)),
                ("lstrip", J::Bool(false)),
                ("normalized", J::Bool(false)),
                ("rstrip", J::Bool(false)),
                ("single_word", J::Bool(false)),
            ]),
        ),
        ("unk_token", s(UNK_TOKEN)),
    ]))
}

/// `added_tokens.json`: `{"<PAD>": 32000}`.
pub fn added_tokens_json() -> String {
    pretty_file(&obj(vec![(PAD_TOKEN, J::U(PAD_ID as u64))]))
}

/// Writes `tokenizer.json`, `tokenizer_config.json`, `special_tokens_map.json` and
/// `added_tokens.json` into `dir` (created if missing): a directory `AutoTokenizer.from_pretrained`
/// loads as a `LlamaTokenizerFast`.
pub fn write_tokenizer_dir(dir: &Path, seed: u64) -> std::io::Result<()> {
    let vocab = build_vocab(seed);
    write_tokenizer_dir_with(dir, &vocab.pieces, &vocab.merges)
}

/// [`write_tokenizer_dir`] with a vocabulary of the caller's (`pieces[id]`, merges in rank order), e.g.
/// the real LLaMA-2 one from [`crate::llama_vocab`].
pub fn write_tokenizer_dir_with(dir: &Path, pieces: &[String], merges: &[(String, String)]) -> std::io::Result<()> {
    std::fs::create_dir_all(dir)?;
    let json = pretty(&tokenizer_json_tree(pieces, merges, MergesFormat::Strings));
    std::fs::write(dir.join("tokenizer.json"), json)?;
    std::fs::write(dir.join("tokenizer_config.json"), tokenizer_config_json())?;
    std::fs::write(dir.join("special_tokens_map.json"), special_tokens_map_json())?;
    std::fs::write(dir.join("added_tokens.json"), added_tokens_json())?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::str::FromStr;
    use std::sync::OnceLock;
    use tokenizers::Tokenizer;

    const PROMPT: &str = "In: What action should the robot take to pick up the cup?\nOut:";

    fn json0() -> &'static str {
        static J: OnceLock<String> = OnceLock::new();
        J.get_or_init(|| llama_style_tokenizer_json(0))
    }

    fn tok0() -> &'static Tokenizer {
        static T: OnceLock<Tokenizer> = OnceLock::new();
        T.get_or_init(|| Tokenizer::from_str(json0()).expect("tiny tokenizer.json loads"))
    }

    fn encode(t: &Tokenizer, text: &str, special: bool) -> Vec<u32> {
        t.encode(text, special).expect("encode").get_ids().to_vec()
    }

    #[test]
    fn vocab_size_and_special_ids() {
        let t = tok0();
        assert_eq!(t.get_vocab_size(false), VOCAB_SIZE);
        assert_eq!(t.get_vocab_size(true), VOCAB_SIZE_WITH_PAD);
        for (id, piece) in [(UNK_ID, UNK_TOKEN), (BOS_ID, BOS_TOKEN), (EOS_ID, EOS_TOKEN), (PAD_ID, PAD_TOKEN)] {
            assert_eq!(t.token_to_id(piece), Some(id), "{piece}");
            assert_eq!(t.id_to_token(id).as_deref(), Some(piece));
        }
        for b in 0..=255u8 {
            assert_eq!(t.token_to_id(&byte_piece(b)), Some(BYTE_TOKEN_OFFSET + b as u32));
        }
        assert_eq!(t.token_to_id("<0x0A>"), Some(13), "newline is token 13 as in LLaMA");
        for c in '!'..='~' {
            assert!(t.token_to_id(&c.to_string()).is_some(), "{c:?} has a piece");
        }
        let v = llama_style_tokenizer_value(0);
        let added = v["added_tokens"].as_array().unwrap();
        assert_eq!(added.len(), 4);
        assert!(added.iter().all(|a| a["special"] == true && a["normalized"] == false));
        assert_eq!(v["model"]["vocab"].as_object().unwrap().len(), VOCAB_SIZE);
    }

    #[test]
    fn space_piece_at_29871() {
        let t = tok0();
        assert_eq!(t.token_to_id(SPACE_PIECE), Some(SPACE_PIECE_ID));
        assert_eq!(t.id_to_token(29871).as_deref(), Some("\u{2581}"));
        // " " normalises to "▁▁"; the corpus has no double spaces, so there is no "▁▁" piece.
        assert_eq!(encode(t, " ", false), vec![SPACE_PIECE_ID, SPACE_PIECE_ID]);
    }

    #[test]
    fn vocab_ids_are_dense_and_distinct() {
        let v = build_vocab(0);
        assert_eq!(v.pieces.len(), VOCAB_SIZE);
        let set: HashSet<&String> = v.pieces.iter().collect();
        assert_eq!(set.len(), VOCAB_SIZE);
        assert!(v.pieces.iter().all(|p| !p.contains(' ')), "no piece may contain a space");
        assert!(v.merged_pieces > 200, "only {} merged pieces", v.merged_pieces);
        let json = llama_style_tokenizer_value(0);
        let ids: HashSet<u64> =
            json["model"]["vocab"].as_object().unwrap().values().map(|x| x.as_u64().unwrap()).collect();
        assert_eq!(ids, (0..VOCAB_SIZE as u64).collect::<HashSet<_>>());
    }

    #[test]
    fn merges_are_consistent() {
        let v = build_vocab(0);
        let index: HashMap<&str, usize> = v.pieces.iter().enumerate().map(|(i, p)| (p.as_str(), i)).collect();
        let mut seen = HashSet::new();
        for (a, b) in &v.merges {
            assert!(index.contains_key(a.as_str()), "merge left {a:?} not in vocab");
            assert!(index.contains_key(b.as_str()), "merge right {b:?} not in vocab");
            assert!(index.contains_key(format!("{a}{b}").as_str()), "merge result {a}{b:?} not in vocab");
            assert!(seen.insert((a, b)), "duplicate merge {a} {b}");
        }
        // The JSON lists the same merges, as "a b" strings.
        let json = llama_style_tokenizer_value(0);
        let listed: Vec<String> =
            json["model"]["merges"].as_array().unwrap().iter().map(|m| m.as_str().unwrap().to_string()).collect();
        let expected: Vec<String> = v.merges.iter().map(|(a, b)| format!("{a} {b}")).collect();
        assert_eq!(listed, expected);
        // Every merged piece is reachable: the BPE model turns its text into that single piece.
        use tokenizers::Model;
        let t = tok0();
        let model = t.get_model();
        let mut unreachable = Vec::new();
        for p in &v.pieces[FIRST_CHAR_ID as usize + 94..FIRST_CHAR_ID as usize + 94 + v.merged_pieces] {
            let toks = model.tokenize(p).unwrap();
            if toks.len() != 1 || toks[0].value != *p {
                unreachable.push(p.clone());
            }
        }
        // The crate applies merges by rank, the same order the learner created them in.
        assert!(unreachable.is_empty(), "unreachable merged pieces: {unreachable:?}");
    }

    #[test]
    fn deterministic_for_equal_seeds() {
        assert_eq!(llama_style_tokenizer_json(7), llama_style_tokenizer_json(7));
        assert_eq!(json0(), llama_style_tokenizer_json(0));
        assert_ne!(llama_style_tokenizer_json(7), llama_style_tokenizer_json(8));
    }

    #[test]
    fn bos_added_and_no_eos() {
        let t = tok0();
        let with = encode(t, PROMPT, true);
        let without = encode(t, PROMPT, false);
        assert_eq!(with[0], BOS_ID);
        assert_eq!(&with[1..], &without[..]);
        assert_ne!(*with.last().unwrap(), EOS_ID);
        assert_ne!(without[0], BOS_ID);
        // Pair form: <s> A <s> B.
        let pair = t.encode(("pick", "up"), true).unwrap();
        assert_eq!(pair.get_ids().iter().filter(|&&i| i == BOS_ID).count(), 2);
        assert_eq!(pair.get_ids()[0], BOS_ID);
    }

    #[test]
    fn prompt_tokenizes_without_unknown_tokens() {
        for seed in [0, 1, 42] {
            let t = Tokenizer::from_str(&llama_style_tokenizer_json(seed)).unwrap();
            let enc = t.encode(PROMPT, true).unwrap();
            let ids = enc.get_ids();
            assert!(!ids.contains(&UNK_ID), "seed {seed}: {:?}", enc.get_tokens());
            // The only byte token is the newline; the prompt words are whole pieces like in LLaMA.
            let bytes: Vec<u32> = ids.iter().copied().filter(|&i| (3..259).contains(&i)).collect();
            assert_eq!(bytes, vec![13], "seed {seed}: {:?}", enc.get_tokens());
            let toks = enc.get_tokens();
            for w in [
                "\u{2581}In",
                "\u{2581}What",
                "\u{2581}action",
                "\u{2581}should",
                "\u{2581}the",
                "\u{2581}robot",
                "\u{2581}take",
                "\u{2581}to",
                "Out",
                ":",
                "?",
            ] {
                assert!(toks.iter().any(|x| x == w), "seed {seed}: {w:?} not a piece in {toks:?}");
            }
            assert_eq!(t.decode(ids, true).unwrap(), PROMPT);
            let mut full = ids.to_vec();
            full.push(SPACE_PIECE_ID);
            assert_eq!(t.decode(&full, true).unwrap(), format!("{PROMPT} "));
        }
    }

    #[test]
    fn byte_fallback_round_trip() {
        let t = tok0();
        let enc = t.encode("wörld 🙂", false).unwrap();
        let toks = enc.get_tokens().join(" ");
        assert!(toks.contains("<0xC3> <0xB6>"), "{toks}");
        assert!(toks.contains("<0xF0> <0x9F> <0x99> <0x82>"), "{toks}");
        assert_eq!(t.decode(enc.get_ids(), true).unwrap(), "wörld 🙂");

        // Random strings over ASCII, Latin-1, Greek, CJK, emoji and control characters.
        let ranges: [(u32, u32); 7] = [
            (0x20, 0x7E),
            (0x20, 0x7E),
            (0x09, 0x0D),
            (0xA1, 0x17F),
            (0x391, 0x3C9),
            (0x4E00, 0x4FFF),
            (0x1F600, 0x1F64F),
        ];
        let mut rng = SplitMix64::new(1234);
        for case in 0..300 {
            let len = rng.below(24);
            let text: String = (0..len)
                .map(|_| {
                    let (lo, hi) = ranges[rng.below(ranges.len())];
                    char::from_u32(lo + rng.below((hi - lo + 1) as usize) as u32).unwrap()
                })
                .collect();
            if text.contains('<') {
                continue; // could spell an added token such as "<s>"
            }
            let ids = encode(t, &text, true);
            assert!(!ids.contains(&UNK_ID), "case {case}: {text:?}");
            assert_eq!(t.decode(&ids, true).unwrap(), text, "case {case}: ids {ids:?}");
        }
    }

    #[test]
    fn serialisation_matches_the_tokenizers_crate() {
        // Round trip through the crate: it must write back exactly our structure, except that
        // tokenizers 0.23 writes merges as pairs.
        let ours_pairs: serde_json::Value =
            serde_json::from_str(&llama_style_tokenizer_json_with(0, MergesFormat::Pairs)).unwrap();
        let written: serde_json::Value = serde_json::from_str(&tok0().to_string(false).unwrap()).unwrap();
        assert_eq!(written, ours_pairs);
        // And the pairs form loads too, with the same result.
        let t2 = Tokenizer::from_str(&llama_style_tokenizer_json_with(0, MergesFormat::Pairs)).unwrap();
        assert_eq!(encode(&t2, PROMPT, true), encode(tok0(), PROMPT, true));
    }

    #[test]
    fn companion_files() {
        let cfg: serde_json::Value = serde_json::from_str(&tokenizer_config_json()).unwrap();
        assert_eq!(cfg["tokenizer_class"], "LlamaTokenizer");
        assert_eq!(cfg["add_bos_token"], true);
        assert_eq!(cfg["add_eos_token"], false);
        assert_eq!(cfg["model_max_length"], 2048);
        assert_eq!(cfg["pad_token"], PAD_TOKEN);
        let dec = cfg["added_tokens_decoder"].as_object().unwrap();
        assert_eq!(dec.keys().cloned().collect::<Vec<_>>(), ["0", "1", "2", "32000"]);
        assert_eq!(dec["32000"]["content"], PAD_TOKEN);
        let added: serde_json::Value = serde_json::from_str(&added_tokens_json()).unwrap();
        assert_eq!(added, serde_json::json!({"<PAD>": 32000}));
        let map: serde_json::Value = serde_json::from_str(&special_tokens_map_json()).unwrap();
        assert_eq!(map["pad_token"]["content"], PAD_TOKEN);
        assert_eq!(map["bos_token"], BOS_TOKEN);

        let dir = tempfile::tempdir().unwrap();
        write_tokenizer_dir(dir.path(), 3).unwrap();
        let t = Tokenizer::from_file(dir.path().join("tokenizer.json")).unwrap();
        assert_eq!(t.get_vocab_size(true), VOCAB_SIZE_WITH_PAD);
        for f in ["tokenizer_config.json", "special_tokens_map.json", "added_tokens.json"] {
            assert!(dir.path().join(f).is_file(), "{f}");
        }
    }

    /// Writes a tiny tokenizer directory plus the Rust ids of a few texts, for a cross-check with
    /// Python transformers: `VLA_TINY_TOKENIZER_OUT=/tmp/tiny-tok cargo test -p vla-tools tokenizer -- --ignored`.
    #[test]
    #[ignore = "writes files for a Python cross-check; set VLA_TINY_TOKENIZER_OUT"]
    fn write_dir_for_python_check() {
        let Ok(out) = std::env::var("VLA_TINY_TOKENIZER_OUT") else {
            panic!("set VLA_TINY_TOKENIZER_OUT to the directory to write");
        };
        let dir = Path::new(&out);
        write_tokenizer_dir(dir, 0).unwrap();
        let t = Tokenizer::from_file(dir.join("tokenizer.json")).unwrap();
        let texts = [
            PROMPT.to_string(),
            openvla_prompt("put the eggplant in the basket"),
            openvla_prompt("pick up the black bowl between the plate and the ramekin and place it on the plate"),
            "wörld 🙂".to_string(),
            "  two  spaces, tabs\tand\nnewlines 123 ÆØÅ 漢字".to_string(),
        ];
        let cases: Vec<serde_json::Value> =
            texts.iter().map(|x| serde_json::json!({"text": x, "ids": encode(&t, x, true)})).collect();
        std::fs::write(dir.join("rust_ids.json"), serde_json::to_string_pretty(&cases).unwrap()).unwrap();
    }
}
