//! Corrupt model directories and bad runtime inputs: every failure must be an `Err` (never a panic)
//! whose text names the problem — the file, the tensor, expected vs found shape where that applies.
//!
//! Each test starts from a fresh tiny model (`vla_tools::tiny::write_tiny`) in its own temporary
//! directory and corrupts one thing. The safetensors files are edited with the small generic reader /
//! writer in [`st`] (header JSON + data region), so the loader is tested against files that no
//! safetensors library would write.

use std::collections::HashMap;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::{Path, PathBuf};

use half::bf16;
use serde_json::{json, Value};
use vla_runtime::image::RgbImage;
use vla_runtime::policy::open_checkpoint;
use vla_runtime::schema::{model_tensors, TensorSpec};
use vla_runtime::{Device, Policy, PolicyOptions};
use vla_tools::tiny::{tiny_config, write_tiny, Variant};

// ---------------------------------------------------------------------------------------------
// A generic safetensors reader / writer (8-byte little-endian header length, JSON header, data).
// ---------------------------------------------------------------------------------------------

mod st {
    use serde_json::{Map, Value};
    use std::path::Path;

    /// One tensor: header fields plus its bytes.
    #[derive(Debug, Clone)]
    pub struct Tensor {
        pub name: String,
        pub dtype: String,
        pub shape: Vec<usize>,
        pub data: Vec<u8>,
    }

    /// A whole file, tensors in data order.
    #[derive(Debug, Clone)]
    pub struct File {
        pub metadata: Option<Value>,
        pub tensors: Vec<Tensor>,
    }

    /// The header object and the data region, unvalidated.
    pub fn read_raw(path: &Path) -> (Map<String, Value>, Vec<u8>) {
        let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
        let header: Map<String, Value> = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
        (header, bytes[8 + n..].to_vec())
    }

    /// Writes a header object and a data region as they are (the header is space-padded so that
    /// `8 + header` is a multiple of `align`; `align = 1` adds no padding).
    pub fn write_raw_aligned(path: &Path, header: &Map<String, Value>, data: &[u8], align: usize) {
        let mut h = serde_json::to_vec(header).unwrap();
        while !(8 + h.len()).is_multiple_of(align) {
            h.push(b' ');
        }
        let mut out = Vec::with_capacity(8 + h.len() + data.len());
        out.extend_from_slice(&(h.len() as u64).to_le_bytes());
        out.extend_from_slice(&h);
        out.extend_from_slice(data);
        std::fs::write(path, out).unwrap();
    }

    pub fn write_raw(path: &Path, header: &Map<String, Value>, data: &[u8]) {
        write_raw_aligned(path, header, data, 8)
    }

    /// `(begin, end)` of a header entry.
    pub fn offsets(entry: &Value) -> (usize, usize) {
        let o = entry["data_offsets"].as_array().unwrap();
        (o[0].as_u64().unwrap() as usize, o[1].as_u64().unwrap() as usize)
    }

    pub fn read(path: &Path) -> File {
        let (header, data) = read_raw(path);
        let mut metadata = None;
        let mut tensors = Vec::new();
        for (name, v) in header {
            if name == "__metadata__" {
                metadata = Some(v);
                continue;
            }
            let (b, e) = offsets(&v);
            tensors.push((
                b,
                Tensor {
                    name,
                    dtype: v["dtype"].as_str().unwrap().to_string(),
                    shape: v["shape"].as_array().unwrap().iter().map(|d| d.as_u64().unwrap() as usize).collect(),
                    data: data[b..e].to_vec(),
                },
            ));
        }
        tensors.sort_by_key(|t| t.0);
        File { metadata, tensors: tensors.into_iter().map(|t| t.1).collect() }
    }

    impl File {
        /// Header and data with the tensors laid out back to back, in order.
        pub fn to_raw(&self) -> (Map<String, Value>, Vec<u8>) {
            let mut header = Map::new();
            if let Some(m) = &self.metadata {
                header.insert("__metadata__".into(), m.clone());
            }
            let mut data = Vec::new();
            for t in &self.tensors {
                let b = data.len();
                data.extend_from_slice(&t.data);
                header.insert(
                    t.name.clone(),
                    serde_json::json!({"dtype": t.dtype, "shape": t.shape, "data_offsets": [b, data.len()]}),
                );
            }
            (header, data)
        }

        pub fn write(&self, path: &Path) {
            let (h, d) = self.to_raw();
            write_raw(path, &h, &d);
        }

        pub fn get(&self, name: &str) -> &Tensor {
            self.tensors.iter().find(|t| t.name == name).unwrap_or_else(|| panic!("no tensor {name}"))
        }

        pub fn get_mut(&mut self, name: &str) -> &mut Tensor {
            self.tensors.iter_mut().find(|t| t.name == name).unwrap_or_else(|| panic!("no tensor {name}"))
        }

        pub fn remove(&mut self, name: &str) -> Tensor {
            let i = self.tensors.iter().position(|t| t.name == name).unwrap_or_else(|| panic!("no tensor {name}"));
            self.tensors.remove(i)
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Helpers.
// ---------------------------------------------------------------------------------------------

const UP_PROJ_2: &str = "language_model.model.layers.2.mlp.up_proj.weight";
const FC2: &str = "projector.fc2.weight";
const INSTRUCTION: &str = "pick up the black bowl and place it on the plate";

/// A fresh tiny dense model in its own temporary directory.
fn fresh() -> (tempfile::TempDir, PathBuf) {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("model");
    write_tiny(&dir, 0, Variant::Dense).unwrap();
    (tmp, dir)
}

fn panic_text(p: &(dyn std::any::Any + Send)) -> String {
    p.downcast_ref::<String>().cloned().or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string())).unwrap_or_default()
}

/// Runs `f`, failing the test with a clear message if it panics.
fn no_panic<T>(what: &str, f: impl FnOnce() -> T) -> T {
    match catch_unwind(AssertUnwindSafe(f)) {
        Ok(v) => v,
        Err(p) => panic!("{what} panicked instead of returning an error: {}", panic_text(&*p)),
    }
}

/// The error text of `Policy::load_with(dir, Cpu, options)`, which must fail.
fn load_err_with(dir: &Path, options: PolicyOptions) -> String {
    match no_panic("Policy::load", || Policy::load_with(dir, Device::Cpu, options)) {
        Ok(_) => panic!("{}: a corrupt model directory loaded", dir.display()),
        Err(e) => {
            eprintln!("load error: {e}");
            e.to_string()
        }
    }
}

fn load_err(dir: &Path) -> String {
    load_err_with(dir, PolicyOptions::default())
}

/// The error text of `open_checkpoint(dir)`, which must fail.
fn open_err(dir: &Path) -> String {
    match no_panic("open_checkpoint", || open_checkpoint(dir)) {
        Ok(_) => panic!("{}: a corrupt checkpoint validated", dir.display()),
        Err(e) => {
            eprintln!("open error: {e}");
            e.to_string()
        }
    }
}

#[track_caller]
fn assert_mentions(err: &str, parts: &[&str]) {
    for p in parts {
        assert!(err.contains(p), "error does not mention `{p}`:\n  {err}");
    }
}

fn weights(dir: &Path) -> PathBuf {
    dir.join("model.safetensors")
}

fn read_json(path: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

fn write_json(path: &Path, v: &Value) {
    std::fs::write(path, serde_json::to_string_pretty(v).unwrap()).unwrap();
}

/// Edits `config.json` in place.
fn edit_config(dir: &Path, f: impl FnOnce(&mut Value)) {
    let p = dir.join("config.json");
    let mut v = read_json(&p);
    f(&mut v);
    write_json(&p, &v);
}

/// A deterministic non-square test image (not 224x224, so the resize runs too).
fn test_image(seed: u64) -> RgbImage {
    let (w, h) = (200u32, 150u32);
    let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    let data = (0..w * h * 3)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 56) as u8
        })
        .collect();
    RgbImage::new(w, h, data).unwrap()
}

fn load(dir: &Path) -> Policy {
    match no_panic("Policy::load", || Policy::load(dir, Device::Cpu)) {
        Ok(p) => p,
        Err(e) => panic!("{}: {e}", dir.display()),
    }
}

// ---------------------------------------------------------------------------------------------
// 0. The helper itself: a rewritten file (no change) still loads, also with unaligned tensor data.
// ---------------------------------------------------------------------------------------------

#[test]
fn rewritten_checkpoint_loads_even_unaligned() {
    let (_tmp, dir) = fresh();
    let img = test_image(1);
    let want = load(&dir).predict(&img, INSTRUCTION).unwrap();

    let f = st::read(&weights(&dir));
    f.write(&weights(&dir));
    assert_eq!(load(&dir).predict(&img, INSTRUCTION).unwrap(), want, "rewritten (8-aligned) checkpoint");

    // A header of odd length puts every bf16 tensor at an odd address: the loader must fall back to
    // its unaligned decoding and give the same action.
    let (mut h, d) = f.to_raw();
    h.insert("__metadata__".into(), json!({"format": "pt", "pad": "x"}));
    let mut len = serde_json::to_vec(&h).unwrap().len();
    if (8 + len) % 2 == 0 {
        h.insert("__metadata__".into(), json!({"format": "pt", "pad": "xx"}));
        len = serde_json::to_vec(&h).unwrap().len();
    }
    assert_eq!((8 + len) % 2, 1);
    st::write_raw_aligned(&weights(&dir), &h, &d, 1);
    assert_eq!(load(&dir).predict(&img, INSTRUCTION).unwrap(), want, "unaligned checkpoint");
}

// ---------------------------------------------------------------------------------------------
// 1-5. Tensors and safetensors files.
// ---------------------------------------------------------------------------------------------

#[test]
fn missing_tensor_is_named() {
    let (_tmp, dir) = fresh();
    let mut f = st::read(&weights(&dir));
    f.remove(UP_PROJ_2);
    f.write(&weights(&dir));
    let e = open_err(&dir);
    assert_mentions(&e, &[UP_PROJ_2, "in no shard", dir.to_str().unwrap()]);
    assert_eq!(load_err(&dir), e);
}

#[test]
fn missing_weights_file_is_named() {
    let (_tmp, dir) = fresh();
    std::fs::remove_file(weights(&dir)).unwrap();
    let e = open_err(&dir);
    assert_mentions(&e, &["model.safetensors", "missing"]);
}

#[test]
fn extra_tensor_is_named() {
    for extra in ["language_model.model.layers.9.mlp.up_proj.weight", "foo.bar"] {
        let (_tmp, dir) = fresh();
        let mut f = st::read(&weights(&dir));
        let mut t = f.get(UP_PROJ_2).clone();
        t.name = extra.to_string();
        if extra == "foo.bar" {
            t.shape = vec![4];
            t.data = vec![0; 8];
        }
        f.tensors.push(t);
        f.write(&weights(&dir));
        let e = open_err(&dir);
        assert_mentions(&e, &[extra, "model.safetensors", "not part of the architecture"]);
    }
}

#[test]
fn fewer_layers_in_config_than_in_checkpoint_names_the_extra_layer() {
    let (_tmp, dir) = fresh();
    edit_config(&dir, |c| c["text_config"]["num_hidden_layers"] = json!(3));
    let e = open_err(&dir);
    assert_mentions(&e, &["language_model.model.layers.3.", "model.safetensors", "not part of the architecture"]);
}

#[test]
fn misshapen_tensor_shows_expected_and_found() {
    let (_tmp, dir) = fresh();
    let mut f = st::read(&weights(&dir));
    let t = f.get_mut(FC2);
    let (r, c) = (t.shape[0], t.shape[1]);
    assert_eq!(t.dtype, "BF16");
    // Transpose, header and data consistently.
    let mut data = vec![0u8; t.data.len()];
    for i in 0..r {
        for j in 0..c {
            let (src, dst) = ((i * c + j) * 2, (j * r + i) * 2);
            data[dst..dst + 2].copy_from_slice(&t.data[src..src + 2]);
        }
    }
    t.data = data;
    t.shape = vec![c, r];
    f.write(&weights(&dir));
    let e = open_err(&dir);
    let (exp, found) = (format!("{:?}", vec![r, c]), format!("{:?}", vec![c, r]));
    assert_mentions(&e, &[FC2, "model.safetensors", "expected shape", &exp, "found", &found]);
    // The expected shape comes before the found one.
    assert!(e.find(&exp) < e.rfind(&found), "{e}");
}

#[test]
fn unsupported_dtype_is_named() {
    let (_tmp, dir) = fresh();
    let (mut h, d) = st::read_raw(&weights(&dir));
    // Same byte count (2 per element), unsupported type.
    h.get_mut(FC2).unwrap()["dtype"] = json!("I16");
    st::write_raw(&weights(&dir), &h, &d);
    let e = open_err(&dir);
    assert_mentions(&e, &[FC2, "model.safetensors", "I16"]);
}

#[test]
fn truncated_shard_names_file_and_tensor() {
    let (_tmp, dir) = fresh();
    let path = weights(&dir);
    let bytes = std::fs::read(&path).unwrap();
    let (h, d) = st::read_raw(&path);
    let cut = 1000;
    std::fs::write(&path, &bytes[..bytes.len() - cut]).unwrap();
    // The tensors whose data reach into the cut-off bytes.
    let data_len = d.len() - cut;
    let hit: Vec<&String> =
        h.iter().filter(|(k, v)| *k != "__metadata__" && st::offsets(v).1 > data_len).map(|(k, _)| k).collect();
    assert!(!hit.is_empty());
    let e = open_err(path.parent().unwrap());
    assert_mentions(&e, &["truncated", "model.safetensors"]);
    assert!(hit.iter().any(|n| e.contains(&format!("`{n}`"))), "error names none of {hit:?}: {e}");

    // Cut inside the header, and below the 8-byte length itself.
    std::fs::write(&path, &bytes[..100]).unwrap();
    assert_mentions(&open_err(&dir), &["model.safetensors", "truncated", "header length"]);
    std::fs::write(&path, &bytes[..5]).unwrap();
    assert_mentions(&open_err(&dir), &["model.safetensors", "truncated", "5 bytes"]);
    std::fs::write(&path, b"").unwrap();
    assert_mentions(&open_err(&dir), &["model.safetensors", "truncated", "0 bytes"]);
}

#[test]
fn lying_header_offsets_disagree_with_shape() {
    let (_tmp, dir) = fresh();
    let path = weights(&dir);
    let (h0, d) = st::read_raw(&path);
    let shape = h0[FC2]["shape"].clone();

    // Shape says [a+1, b]; the offsets still span a * b elements.
    let mut h = h0.clone();
    let (a, b) = (shape[0].as_u64().unwrap(), shape[1].as_u64().unwrap());
    h.get_mut(FC2).unwrap()["shape"] = json!([a + 1, b]);
    st::write_raw(&path, &h, &d);
    let e = open_err(&dir);
    assert_mentions(&e, &[FC2, "model.safetensors", "data_offsets", &format!("[{}, {b}]", a + 1)]);
    assert_mentions(&e, &[&format!("{} bytes", (a + 1) * b * 2), &format!("span {} bytes", a * b * 2)]);

    // Offsets reversed (end before begin).
    let mut h = h0.clone();
    let (b0, e0) = st::offsets(&h0[FC2]);
    h.get_mut(FC2).unwrap()["data_offsets"] = json!([e0, b0]);
    st::write_raw(&path, &h, &d);
    assert_mentions(&open_err(&dir), &[FC2, "model.safetensors", "data_offsets"]);

    // A shape whose byte count overflows usize.
    let mut h = h0.clone();
    h.get_mut(FC2).unwrap()["shape"] = json!([u64::MAX, 4]);
    st::write_raw(&path, &h, &d);
    assert_mentions(&open_err(&dir), &[FC2, "model.safetensors", "overflowing"]);

    // Offsets consistent with the shape but past the end of the data.
    let mut h = h0.clone();
    let len = d.len();
    h.get_mut(FC2).unwrap()["data_offsets"] = json!([len, len + (e0 - b0)]);
    st::write_raw(&path, &h, &d);
    assert_mentions(&open_err(&dir), &[FC2, "model.safetensors", "truncated"]);

    // Two tensors sharing bytes.
    let mut h = h0.clone();
    let other = "projector.fc2.bias";
    let (ob, _) = st::offsets(&h0[other]);
    let n = e0 - b0;
    // Make fc2.weight start where fc2.bias starts (so it overlaps it or its neighbours).
    let start = if ob + n <= len { ob } else { ob - n };
    h.get_mut(FC2).unwrap()["data_offsets"] = json!([start, start + n]);
    st::write_raw(&path, &h, &d);
    assert_mentions(&open_err(&dir), &["model.safetensors", "overlap"]);

    // Malformed entry (shape is a string).
    let mut h = h0.clone();
    h.get_mut(FC2).unwrap()["shape"] = json!("128x1088");
    st::write_raw(&path, &h, &d);
    assert_mentions(&open_err(&dir), &[FC2, "model.safetensors", "malformed"]);
}

#[test]
fn lying_header_length() {
    let (_tmp, dir) = fresh();
    let path = weights(&dir);
    let bytes = std::fs::read(&path).unwrap();
    for n in [bytes.len() as u64, bytes.len() as u64 - 7, u64::MAX, u64::MAX - 7, 200 << 20] {
        let mut b = bytes.clone();
        b[..8].copy_from_slice(&n.to_le_bytes());
        std::fs::write(&path, &b).unwrap();
        let e = open_err(&dir);
        assert_mentions(&e, &["model.safetensors", "header length"]);
    }
    // A header length that ends inside the data: the header is then not valid JSON.
    let real = u64::from_le_bytes(bytes[..8].try_into().unwrap());
    let mut b = bytes.clone();
    b[..8].copy_from_slice(&(real + 10).to_le_bytes());
    std::fs::write(&path, &b).unwrap();
    assert_mentions(&open_err(&dir), &["model.safetensors", "header", "JSON"]);
    // Garbage in place of the header.
    let mut b = bytes.clone();
    for x in &mut b[8..40] {
        *x = 0xFF;
    }
    std::fs::write(&path, &b).unwrap();
    assert_mentions(&open_err(&dir), &["model.safetensors", "JSON"]);
}

// ---------------------------------------------------------------------------------------------
// 6-7. Tokenizer, preprocessor config, config.
// ---------------------------------------------------------------------------------------------

#[test]
fn missing_tokenizer() {
    let (_tmp, dir) = fresh();
    std::fs::remove_file(dir.join("tokenizer.json")).unwrap();
    assert_mentions(&load_err(&dir), &["tokenizer.json", "missing"]);
}

#[test]
fn corrupted_tokenizer() {
    let (_tmp, dir) = fresh();
    let p = dir.join("tokenizer.json");
    let text = std::fs::read_to_string(&p).unwrap();
    std::fs::write(&p, &text[..text.len() / 2]).unwrap();
    assert_mentions(&load_err(&dir), &["tokenizer.json", "tokenizer"]);
    std::fs::write(&p, "{ this is not json").unwrap();
    assert_mentions(&load_err(&dir), &["tokenizer.json", "tokenizer"]);
    std::fs::write(&p, "").unwrap();
    assert_mentions(&load_err(&dir), &["tokenizer.json"]);
}

#[test]
fn missing_preprocessor_config() {
    let (_tmp, dir) = fresh();
    std::fs::remove_file(dir.join("preprocessor_config.json")).unwrap();
    assert_mentions(&load_err(&dir), &["preprocessor_config.json", "missing"]);
}

#[test]
fn corrupted_preprocessor_config() {
    let (_tmp, dir) = fresh();
    let p = dir.join("preprocessor_config.json");
    std::fs::write(&p, "{\"input_sizes\": [[3, 224").unwrap();
    assert_mentions(&load_err(&dir), &["preprocessor_config.json", "invalid JSON"]);
}

#[test]
fn missing_config() {
    let (_tmp, dir) = fresh();
    std::fs::remove_file(dir.join("config.json")).unwrap();
    assert_mentions(&load_err(&dir), &["config.json", "missing"]);
    assert_mentions(&open_err(&dir), &["config.json", "missing"]);
}

#[test]
fn config_with_invalid_json() {
    let (_tmp, dir) = fresh();
    let p = dir.join("config.json");
    let text = std::fs::read_to_string(&p).unwrap();
    std::fs::write(&p, text.replacen(':', "", 1)).unwrap();
    assert_mentions(&load_err(&dir), &["config.json", "invalid JSON"]);
    std::fs::write(&p, "").unwrap();
    assert_mentions(&load_err(&dir), &["config.json", "invalid JSON"]);
    // Valid JSON, wrong type for a field.
    std::fs::write(&p, text.replace("\"n_action_bins\": 256", "\"n_action_bins\": \"many\"")).unwrap();
    // (serde_json names the position, not the field.)
    assert_mentions(&load_err(&dir), &["config.json", "invalid JSON", "\"many\"", "expected usize", "line "]);
}

/// A `dwip` block matching the dense tiny model, with `heads[i]` heads in layer `i`.
fn dwip_block(heads: [usize; 4]) -> Value {
    let layers: Vec<Value> = heads
        .iter()
        .enumerate()
        .map(
            |(i, &h)| json!({"index": i, "num_attention_heads": h, "num_key_value_heads": h, "intermediate_size": 344}),
        )
        .collect();
    json!({"schema_version": 1, "head_dim": 32, "hidden_size": 128, "num_hidden_layers": 4, "layers": layers})
}

#[test]
fn dwip_block_inconsistent_with_tensors() {
    let (_tmp, dir) = fresh();
    // Sanity: the matching block loads.
    edit_config(&dir, |c| c["dwip"] = dwip_block([4, 4, 4, 4]));
    open_checkpoint(&dir).unwrap();

    edit_config(&dir, |c| c["dwip"] = dwip_block([4, 2, 4, 4]));
    let e = open_err(&dir);
    assert_mentions(
        &e,
        &[
            "language_model.model.layers.1.self_attn.q_proj.weight",
            "model.safetensors",
            "expected shape [64, 128]",
            "found [128, 128]",
        ],
    );

    // A dwip block that disagrees with text_config is a config error naming the file.
    edit_config(&dir, |c| {
        c["dwip"] = dwip_block([4, 4, 4, 4]);
        c["dwip"]["num_hidden_layers"] = json!(3);
    });
    assert_mentions(&open_err(&dir), &["config.json", "dwip", "num_hidden_layers"]);
    edit_config(&dir, |c| {
        c["dwip"] = dwip_block([4, 4, 4, 4]);
        c["dwip"]["head_dim"] = json!(64);
    });
    assert_mentions(&open_err(&dir), &["config.json", "dwip", "head_dim"]);
    edit_config(&dir, |c| {
        c["dwip"] = dwip_block([4, 3, 4, 4]);
        c["dwip"]["layers"][1]["num_key_value_heads"] = json!(2);
    });
    assert_mentions(&open_err(&dir), &["config.json", "dwip.layers[1]"]);
}

// ---------------------------------------------------------------------------------------------
// 8. Sharded checkpoints.
// ---------------------------------------------------------------------------------------------

/// Writes the tiny model at `single` again as a sharded checkpoint in `out` (same values; other
/// files copied). Returns the shard file names, in order.
fn write_sharded(single: &Path, out: &Path, max_shard_bytes: usize) -> Vec<String> {
    std::fs::create_dir_all(out).unwrap();
    for entry in std::fs::read_dir(single).unwrap() {
        let p = entry.unwrap().path();
        if p.file_name().unwrap() != "model.safetensors" {
            std::fs::copy(&p, out.join(p.file_name().unwrap())).unwrap();
        }
    }
    let f = st::read(&weights(single));
    let values: HashMap<String, Vec<bf16>> = f
        .tensors
        .iter()
        .map(|t| {
            assert_eq!(t.dtype, "BF16");
            (t.name.clone(), t.data.chunks_exact(2).map(|c| bf16::from_le_bytes([c[0], c[1]])).collect())
        })
        .collect();
    let spec = tiny_config(Variant::Dense).unwrap().spec(Path::new("config.json")).unwrap();
    let tensors = model_tensors(&spec);
    let src = |t: &TensorSpec| values[&t.name].clone();
    vla_tools::writer::write_weights(out, &tensors, &src, Some(max_shard_bytes), false).unwrap();
    let index = read_json(&out.join("model.safetensors.index.json"));
    let mut files: Vec<String> =
        index["weight_map"].as_object().unwrap().values().map(|v| v.as_str().unwrap().to_string()).collect();
    files.sort();
    files.dedup();
    files
}

#[test]
fn sharded_checkpoint_loads_and_matches_single_file() {
    let (tmp, dir) = fresh();
    let sharded = tmp.path().join("sharded");
    let files = write_sharded(&dir, &sharded, 3 << 20);
    assert!(files.len() >= 3, "expected several shards, got {files:?}");
    assert!(!sharded.join("model.safetensors").exists());
    for f in &files {
        assert!(sharded.join(f).exists(), "{f}");
    }
    let mut a = load(&dir);
    let mut b = load(&sharded);
    for seed in [7, 8] {
        let img = test_image(seed);
        let (x, y) = (a.predict(&img, INSTRUCTION).unwrap(), b.predict(&img, INSTRUCTION).unwrap());
        assert_eq!(x, y, "sharded vs single-file action (image seed {seed})");
    }
}

#[test]
fn sharded_index_names_a_missing_shard() {
    let (tmp, dir) = fresh();
    let sharded = tmp.path().join("sharded");
    let files = write_sharded(&dir, &sharded, 3 << 20);
    let gone = &files[1];
    std::fs::remove_file(sharded.join(gone)).unwrap();
    let e = open_err(&sharded);
    assert_mentions(&e, &[gone, "missing", "index"]);
    assert_eq!(load_err(&sharded), e);
}

#[test]
fn sharded_index_renames_a_shard() {
    let (tmp, dir) = fresh();
    let sharded = tmp.path().join("sharded");
    write_sharded(&dir, &sharded, 3 << 20);
    let p = sharded.join("model.safetensors.index.json");
    let mut index = read_json(&p);
    index["weight_map"][FC2] = json!("model-00099-of-00099.safetensors");
    write_json(&p, &index);
    assert_mentions(&open_err(&sharded), &["model-00099-of-00099.safetensors", "missing"]);
    // A path instead of a file name.
    index["weight_map"][FC2] = json!("../model.safetensors");
    write_json(&p, &index);
    assert_mentions(&open_err(&sharded), &["model.safetensors.index.json", "../model.safetensors", "plain file name"]);
    // Not JSON at all.
    std::fs::write(&p, "{\"weight_map\": {").unwrap();
    assert_mentions(&open_err(&sharded), &["model.safetensors.index.json", "invalid JSON"]);
}

#[test]
fn sharded_index_maps_tensor_to_wrong_shard() {
    let (tmp, dir) = fresh();
    let sharded = tmp.path().join("sharded");
    let files = write_sharded(&dir, &sharded, 3 << 20);
    let p = sharded.join("model.safetensors.index.json");
    let mut index = read_json(&p);
    let right = index["weight_map"][FC2].as_str().unwrap().to_string();
    let wrong = files.iter().find(|f| **f != right).unwrap().clone();
    index["weight_map"][FC2] = json!(wrong);
    write_json(&p, &index);
    let e = open_err(&sharded);
    assert_mentions(&e, &[FC2, "index"]);
    assert!(e.contains(&right) || e.contains(&wrong), "{e}");

    // The index lists a tensor that no shard holds.
    let mut index = read_json(&p);
    index["weight_map"][FC2] = json!(right);
    index["weight_map"]["foo.bar"] = json!(right);
    write_json(&p, &index);
    assert_mentions(&open_err(&sharded), &["foo.bar", &right, "index"]);

    // A tensor is missing from the index and from every shard.
    let mut index = read_json(&p);
    index["weight_map"].as_object_mut().unwrap().remove("foo.bar");
    let up_file = index["weight_map"][UP_PROJ_2].as_str().unwrap().to_string();
    index["weight_map"].as_object_mut().unwrap().remove(UP_PROJ_2);
    write_json(&p, &index);
    // The shard still holds it: the index does not map it there.
    assert_mentions(&open_err(&sharded), &[UP_PROJ_2, &up_file, "index"]);
    let mut f = st::read(&sharded.join(&up_file));
    f.remove(UP_PROJ_2);
    f.write(&sharded.join(&up_file));
    assert_mentions(&open_err(&sharded), &[UP_PROJ_2, "in no shard"]);
}

// ---------------------------------------------------------------------------------------------
// 9. unnorm_key.
// ---------------------------------------------------------------------------------------------

#[test]
fn unnorm_key_required_with_several_datasets() {
    let (_tmp, dir) = fresh();
    edit_config(&dir, |c| {
        let s = c["norm_stats"]["libero_spatial"].clone();
        c["norm_stats"]["bridge_orig"] = s;
    });
    let e = load_err_with(&dir, PolicyOptions::default());
    assert_mentions(&e, &["libero_spatial", "bridge_orig", "unnorm_key"]);

    let opts = |k: &str| PolicyOptions { unnorm_key: Some(k.into()), ..PolicyOptions::default() };
    let e = load_err_with(&dir, opts("fractal"));
    assert_mentions(&e, &["fractal", "libero_spatial", "bridge_orig"]);

    let p = Policy::load_with(&dir, Device::Cpu, opts("bridge_orig")).unwrap();
    assert_eq!(p.unnorm_key(), "bridge_orig");

    // No statistics at all.
    edit_config(&dir, |c| c["norm_stats"] = json!({}));
    assert_mentions(&load_err(&dir), &["norm_stats"]);
}

// ---------------------------------------------------------------------------------------------
// 10. Bad runtime inputs.
// ---------------------------------------------------------------------------------------------

#[test]
fn bad_runtime_inputs_are_errors_and_the_policy_keeps_working() {
    let (_tmp, dir) = fresh();
    let mut policy = load(&dir);
    let img = test_image(3);
    let want = policy.predict(&img, INSTRUCTION).unwrap();

    let expect_err = |policy: &mut Policy, what: &str, image: &RgbImage, instruction: &str, parts: &[&str]| {
        let r = no_panic(what, || policy.predict(image, instruction));
        match r {
            Ok(a) => panic!("{what}: expected an error, got {a:?}"),
            Err(e) => {
                let e = e.to_string();
                eprintln!("{what}: {e}");
                assert_mentions(&e, parts);
            }
        }
        // A correct call right after gives the same action as before.
        assert_eq!(policy.predict(&img, INSTRUCTION).unwrap(), want, "after {what}");
    };

    expect_err(&mut policy, "empty instruction", &img, "", &["instruction", "empty"]);
    expect_err(&mut policy, "blank instruction", &img, " \n\t ", &["instruction", "empty"]);
    let huge = "pick up the bowl ".repeat(100 * 1024 / 17 + 1);
    assert!(huge.len() >= 100 * 1024);
    expect_err(&mut policy, "100 kB instruction", &img, &huge, &["instruction", &format!("{}", huge.trim().len())]);
    // Under the byte limit but over the planned prompt length (256 tokens).
    let long = "pick up the bowl ".repeat(200);
    assert!(long.len() < vla_runtime::prompt::MAX_INSTRUCTION_BYTES);
    expect_err(&mut policy, "long instruction", &img, &long, &["prompt", "tokens", "256"]);

    // Images: the checked constructor refuses bad sizes ...
    let e = RgbImage::new(0, 10, vec![]).unwrap_err().to_string();
    assert_mentions(&e, &["0x10", "> 0"]);
    assert!(RgbImage::new(10, 0, vec![]).is_err());
    let e = RgbImage::new(10, 10, vec![0; 299]).unwrap_err().to_string();
    assert_mentions(&e, &["300", "299"]);
    assert!(RgbImage::filled(0, 0, [1, 2, 3]).is_err());
    // ... and predict refuses hand-built ones (the fields are public).
    let zero = RgbImage { width: 0, height: 10, data: vec![] };
    expect_err(&mut policy, "zero-sized image", &zero, INSTRUCTION, &["0x10"]);
    let short = RgbImage { width: 10, height: 10, data: vec![0; 299] };
    expect_err(&mut policy, "short image data", &short, INSTRUCTION, &["10x10", "299", "300"]);
    let long_data = RgbImage { width: 10, height: 10, data: vec![0; 301] };
    expect_err(&mut policy, "long image data", &long_data, INSTRUCTION, &["10x10", "301", "300"]);
    let tiny = RgbImage::new(1, 1, vec![1, 2, 3]).unwrap();
    // A 1x1 image is valid: it must give some action, not panic.
    no_panic("1x1 image", || policy.predict(&tiny, INSTRUCTION)).unwrap();
    assert_eq!(policy.predict(&img, INSTRUCTION).unwrap(), want);
}

/// With `libero_image` on, `Policy::predict_detailed` runs `image::libero_eval_transform` before
/// `pixel_values` validates the image, so a hand-built `RgbImage` with a zero side or a wrong data
/// length panics (clamp with min > max in `tf_spans`; slice index out of range in the resize) or is
/// silently accepted (data longer than width × height × 3). Not a loader bug: the fix belongs in
/// `runtime/src/policy.rs` (validate the image first) or `runtime/src/image/libero.rs`.
#[test]
fn bad_images_with_libero_transform_are_errors() {
    let (_tmp, dir) = fresh();
    let opts = PolicyOptions::default().libero(true);
    let mut policy = match Policy::load_with(&dir, Device::Cpu, opts) {
        Ok(p) => p,
        Err(e) => panic!("{e}"),
    };
    let img = test_image(5);
    let want = policy.predict(&img, INSTRUCTION).unwrap();
    let mut failures = Vec::new();
    for (what, bad) in [
        ("zero-sized image", RgbImage { width: 0, height: 10, data: vec![] }),
        ("short image data", RgbImage { width: 10, height: 10, data: vec![0; 299] }),
        ("long image data", RgbImage { width: 10, height: 10, data: vec![0; 301] }),
    ] {
        match catch_unwind(AssertUnwindSafe(|| policy.predict(&bad, INSTRUCTION))) {
            Ok(Ok(a)) => failures.push(format!("{what}: expected an error, got {a:?}")),
            Ok(Err(e)) => eprintln!("{what}: {e}"),
            Err(p) => failures.push(format!("{what}: panicked: {}", panic_text(&*p))),
        }
        assert_eq!(policy.predict(&img, INSTRUCTION).unwrap(), want, "after {what}");
    }
    assert!(failures.is_empty(), "with the LIBERO image transform:\n  {}", failures.join("\n  "));
}
