//! `preprocessor_config.json` (PrismaticImageProcessor) and the reference processor's image path
//! (spec §3.1): resize-naive with PIL bicubic, centre crop (a no-op after resize-naive), to-tensor,
//! per-tower normalisation, towers stacked along the channel axis.

use super::{resize_bicubic_pil, RgbImage};
use crate::{Error, Result};
use serde::{Deserialize, Serialize};
use serde_json::Value;
use std::path::{Path, PathBuf};

/// File name of the image processor config in a model directory.
pub const PREPROCESSOR_CONFIG_FILE: &str = "preprocessor_config.json";

/// DINOv2 ImageNet mean/std as they appear in OpenVLA's `tvf_normalize_params` (rounded to bf16).
const DINO_MEAN: [f64; 3] = [0.484375, 0.455078125, 0.40625];
const DINO_STD: [f64; 3] = [0.228515625, 0.2236328125, 0.224609375];
const DINO_MEAN_NOMINAL: [f64; 3] = [0.485, 0.456, 0.406];
const DINO_STD_NOMINAL: [f64; 3] = [0.229, 0.224, 0.225];
const SIGLIP_MEAN: [f64; 3] = [0.5, 0.5, 0.5];
const SIGLIP_STD: [f64; 3] = [0.5, 0.5, 0.5];

/// torchvision `Normalize` parameters of one tower.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NormalizeParams {
    pub mean: [f64; 3],
    pub std: [f64; 3],
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub inplace: Option<bool>,
}

/// torchvision `resize` parameters of one tower (`interpolation` 3 = bicubic).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TvfResizeParams {
    #[serde(default)]
    pub size: Value,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub interpolation: Option<i64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub antialias: Option<bool>,
    #[serde(default)]
    pub max_size: Value,
}

/// torchvision `center_crop` parameters of one tower.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TvfCropParams {
    #[serde(default)]
    pub output_size: Value,
}

fn default_strategy() -> String {
    "resize-naive".to_string()
}
fn default_input_sizes() -> Vec<[u32; 3]> {
    vec![[3, 224, 224], [3, 224, 224]]
}
fn default_interpolations() -> Vec<String> {
    vec!["bicubic".to_string(), "bicubic".to_string()]
}
fn default_true() -> bool {
    true
}

/// `preprocessor_config.json` of a Prismatic / OpenVLA checkpoint.
///
/// Missing fields take OpenVLA's values (two 224x224 bicubic towers, resize-naive). Normalisation comes
/// from `tvf_normalize_params` (what the HF processor actually runs), else from `means`/`stds`, else the
/// OpenVLA defaults (bf16-rounded DINOv2 ImageNet constants, then SigLIP 0.5/0.5; two towers only).
/// Unknown keys (`auto_map`, `processor_class`, ...) are kept in `extra` and written back.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PreprocessorConfig {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub image_processor_type: Option<String>,
    #[serde(default = "default_true")]
    pub use_fused_vision_backbone: bool,
    #[serde(default = "default_strategy")]
    pub image_resize_strategy: String,
    /// `[channels, height, width]` per tower.
    #[serde(default = "default_input_sizes")]
    pub input_sizes: Vec<[u32; 3]>,
    #[serde(default = "default_interpolations")]
    pub interpolations: Vec<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub means: Option<Vec<[f64; 3]>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stds: Option<Vec<[f64; 3]>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tvf_resize_params: Option<Vec<TvfResizeParams>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tvf_crop_params: Option<Vec<TvfCropParams>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tvf_normalize_params: Option<Vec<NormalizeParams>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tvf_do_letterbox: Option<bool>,
    #[serde(default)]
    pub tvf_letterbox_fill: Value,
    /// Every other key of the file, kept verbatim.
    #[serde(flatten)]
    pub extra: serde_json::Map<String, Value>,
    /// The file this was loaded from (for error messages).
    #[serde(skip)]
    source: Option<PathBuf>,
}

/// A validated config reduced to what the image path needs: output size and per-tower f32 mean/std.
#[derive(Debug, Clone, PartialEq)]
pub struct ResolvedPreprocess {
    pub width: u32,
    pub height: u32,
    pub mean: Vec<[f32; 3]>,
    pub std: Vec<[f32; 3]>,
}

fn size_matches(v: &Value, h: u32, w: u32) -> bool {
    match v {
        Value::Array(a) if a.len() == 2 => a[0].as_u64() == Some(h as u64) && a[1].as_u64() == Some(w as u64),
        Value::Array(a) if a.len() == 1 => h == w && a[0].as_u64() == Some(h as u64),
        Value::Number(n) => h == w && n.as_u64() == Some(h as u64),
        _ => false,
    }
}

impl PreprocessorConfig {
    /// OpenVLA-7b's `preprocessor_config.json` (spec §1.5), suitable for a model writer to emit.
    /// `auto_map` points at `processing_prismatic.py`; drop it from `extra` if that file is not shipped.
    pub fn default_openvla() -> Self {
        let resize = TvfResizeParams {
            size: serde_json::json!([224, 224]),
            interpolation: Some(3),
            antialias: Some(true),
            max_size: Value::Null,
        };
        let crop = TvfCropParams { output_size: serde_json::json!([224, 224]) };
        let mut extra = serde_json::Map::new();
        extra.insert(
            "auto_map".into(),
            serde_json::json!({
                "AutoImageProcessor": "processing_prismatic.PrismaticImageProcessor",
                "AutoProcessor": "processing_prismatic.PrismaticProcessor"
            }),
        );
        extra.insert("processor_class".into(), Value::String("PrismaticProcessor".into()));
        PreprocessorConfig {
            image_processor_type: Some("PrismaticImageProcessor".into()),
            use_fused_vision_backbone: true,
            image_resize_strategy: default_strategy(),
            input_sizes: default_input_sizes(),
            interpolations: default_interpolations(),
            means: Some(vec![DINO_MEAN_NOMINAL, SIGLIP_MEAN]),
            stds: Some(vec![DINO_STD_NOMINAL, SIGLIP_STD]),
            tvf_resize_params: Some(vec![resize.clone(), resize]),
            tvf_crop_params: Some(vec![crop.clone(), crop]),
            tvf_normalize_params: Some(vec![
                NormalizeParams { mean: DINO_MEAN, std: DINO_STD, inplace: Some(false) },
                NormalizeParams { mean: SIGLIP_MEAN, std: SIGLIP_STD, inplace: Some(false) },
            ]),
            tvf_do_letterbox: Some(false),
            tvf_letterbox_fill: Value::Null,
            extra,
            source: None,
        }
    }

    /// Reads and validates `dir/preprocessor_config.json`. A missing file is [`Error::MissingFile`],
    /// unparsable JSON [`Error::Json`], unsupported settings [`Error::Config`]; all name the file.
    pub fn load(dir: &Path) -> Result<Self> {
        let path = dir.join(PREPROCESSOR_CONFIG_FILE);
        Self::load_file(&path)
    }

    /// Like [`PreprocessorConfig::load`], for an explicit file path.
    pub fn load_file(path: &Path) -> Result<Self> {
        let bytes = match std::fs::read(path) {
            Ok(b) => b,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                return Err(Error::MissingFile { path: path.to_path_buf(), what: "image preprocessor config" })
            }
            Err(e) => return Err(Error::io(path, e)),
        };
        let mut cfg: PreprocessorConfig =
            serde_json::from_slice(&bytes).map_err(|source| Error::Json { path: path.to_path_buf(), source })?;
        cfg.source = Some(path.to_path_buf());
        cfg.resolve()?;
        Ok(cfg)
    }

    /// Parses a config from a JSON string and validates it (errors name `<in-memory ...>`).
    pub fn from_json_str(json: &str) -> Result<Self> {
        let cfg: PreprocessorConfig = serde_json::from_str(json)
            .map_err(|source| Error::Json { path: PathBuf::from(Self::IN_MEMORY), source })?;
        cfg.resolve()?;
        Ok(cfg)
    }

    const IN_MEMORY: &'static str = "<in-memory preprocessor_config.json>";

    /// The file this config was loaded from, if any.
    pub fn source(&self) -> Option<&Path> {
        self.source.as_deref()
    }

    /// Pretty JSON, as a model writer would put in `preprocessor_config.json`.
    pub fn to_json(&self) -> String {
        // Serialising plain data with string keys cannot fail; fall back to compact form just in case.
        serde_json::to_string_pretty(self).unwrap_or_else(|_| String::from("{}"))
    }

    /// Writes `dir/preprocessor_config.json`.
    pub fn save(&self, dir: &Path) -> Result<()> {
        let path = dir.join(PREPROCESSOR_CONFIG_FILE);
        std::fs::write(&path, self.to_json() + "\n").map_err(|e| Error::io(&path, e))
    }

    /// Number of vision towers (one `input_sizes` entry each).
    pub fn num_towers(&self) -> usize {
        self.input_sizes.len()
    }

    fn err(&self, msg: impl Into<String>) -> Error {
        Error::config(self.source.clone().unwrap_or_else(|| PathBuf::from(Self::IN_MEMORY)), msg)
    }

    /// Validates the config against what this runtime implements and returns the output size and
    /// per-tower f32 normalisation.
    pub fn resolve(&self) -> Result<ResolvedPreprocess> {
        if self.image_resize_strategy != "resize-naive" {
            return Err(self.err(format!(
                "image_resize_strategy `{}` is not supported (only `resize-naive`)",
                self.image_resize_strategy
            )));
        }
        let n = self.input_sizes.len();
        if n == 0 {
            return Err(self.err("input_sizes is empty (need one [3, H, W] entry per vision tower)"));
        }
        let [c0, h, w] = self.input_sizes[0];
        for (t, s) in self.input_sizes.iter().enumerate() {
            if s[0] != 3 || s[1] == 0 || s[2] == 0 {
                return Err(self.err(format!("input_sizes[{t}] = {s:?}: expected [3, H, W] with H, W > 0")));
            }
            if *s != [c0, h, w] {
                return Err(self.err(format!(
                    "input_sizes differ between towers ({:?} vs {s:?}); stacking pixel values needs one size",
                    self.input_sizes[0]
                )));
            }
        }
        if self.interpolations.len() != n {
            return Err(
                self.err(format!("interpolations has {} entries but input_sizes has {n}", self.interpolations.len()))
            );
        }
        for (t, i) in self.interpolations.iter().enumerate() {
            if i != "bicubic" {
                return Err(self.err(format!("interpolations[{t}] = `{i}` is not supported (only `bicubic`)")));
            }
        }
        if let Some(rp) = &self.tvf_resize_params {
            if rp.len() != n {
                return Err(self.err(format!("tvf_resize_params has {} entries, expected {n}", rp.len())));
            }
            for (t, r) in rp.iter().enumerate() {
                if let Some(i) = r.interpolation {
                    if i != 3 {
                        return Err(self.err(format!(
                            "tvf_resize_params[{t}].interpolation = {i} is not supported (only 3 = bicubic)"
                        )));
                    }
                }
                if !r.size.is_null() && !size_matches(&r.size, h, w) {
                    return Err(self.err(format!(
                        "tvf_resize_params[{t}].size = {} does not match input size {h}x{w} (resize-naive)",
                        r.size
                    )));
                }
            }
        }
        if let Some(cp) = &self.tvf_crop_params {
            if cp.len() != n {
                return Err(self.err(format!("tvf_crop_params has {} entries, expected {n}", cp.len())));
            }
            for (t, c) in cp.iter().enumerate() {
                if !c.output_size.is_null() && !size_matches(&c.output_size, h, w) {
                    return Err(self.err(format!(
                        "tvf_crop_params[{t}].output_size = {} differs from input size {h}x{w}; a real centre \
                         crop is not supported",
                        c.output_size
                    )));
                }
            }
        }
        if self.tvf_do_letterbox == Some(true) {
            return Err(self.err("tvf_do_letterbox = true is not supported"));
        }

        let params: Vec<([f64; 3], [f64; 3])> = if let Some(p) = &self.tvf_normalize_params {
            if p.len() != n {
                return Err(self.err(format!("tvf_normalize_params has {} entries, expected {n}", p.len())));
            }
            p.iter().map(|p| (p.mean, p.std)).collect()
        } else {
            match (&self.means, &self.stds) {
                (Some(m), Some(s)) => {
                    if m.len() != n || s.len() != n {
                        return Err(self.err(format!("means/stds have {}/{} entries, expected {n}", m.len(), s.len())));
                    }
                    m.iter().copied().zip(s.iter().copied()).collect()
                }
                (None, None) if n == 2 => vec![(DINO_MEAN, DINO_STD), (SIGLIP_MEAN, SIGLIP_STD)],
                (None, None) => {
                    return Err(self.err(format!(
                        "no tvf_normalize_params or means/stds, and no default for {n} tower(s) \
                         (defaults exist only for the fused DINOv2 + SigLIP pair)"
                    )))
                }
                _ => return Err(self.err("only one of means / stds is present")),
            }
        };
        let mut mean = Vec::with_capacity(n);
        let mut std = Vec::with_capacity(n);
        for (t, (m, s)) in params.iter().enumerate() {
            if m.iter().chain(s).any(|v| !v.is_finite()) || s.iter().any(|&v| v as f32 == 0.0) {
                return Err(self
                    .err(format!("normalisation of tower {t}: mean {m:?} / std {s:?} must be finite with std != 0")));
            }
            mean.push(m.map(|v| v as f32));
            std.push(s.map(|v| v as f32));
        }
        Ok(ResolvedPreprocess { width: w, height: h, mean, std })
    }
}

impl ResolvedPreprocess {
    /// Number of vision towers.
    pub fn num_towers(&self) -> usize {
        self.mean.len()
    }

    /// Length of the pixel-value tensor: `3 * towers * H * W`.
    pub fn output_len(&self) -> usize {
        3 * self.num_towers() * self.height as usize * self.width as usize
    }

    /// The image at the towers' size: resized with PIL bicubic when its size differs, else itself.
    pub fn resized<'a>(&self, img: &'a RgbImage) -> Result<std::borrow::Cow<'a, RgbImage>> {
        let expect = img.width as usize * img.height as usize * 3;
        if img.width == 0 || img.height == 0 || img.data.len() != expect {
            return Err(Error::Image(format!(
                "RgbImage {}x{} has {} bytes (expected {expect}, sizes > 0)",
                img.width,
                img.height,
                img.data.len()
            )));
        }
        Ok(if (img.width, img.height) == (self.width, self.height) {
            std::borrow::Cow::Borrowed(img)
        } else {
            std::borrow::Cow::Owned(resize_bicubic_pil(img, self.width, self.height))
        })
    }

    /// Resize (PIL bicubic, only when the size differs) and normalise; CHW per tower, stacked.
    pub fn apply(&self, img: &RgbImage) -> Result<Vec<f32>> {
        let src = self.resized(img)?;
        let hw = self.width as usize * self.height as usize;
        let mut out = vec![0f32; self.output_len()];
        for (t, (m, s)) in self.mean.iter().zip(&self.std).enumerate() {
            for c in 0..3 {
                let plane = &mut out[(t * 3 + c) * hw..(t * 3 + c + 1) * hw];
                for (o, px) in plane.iter_mut().zip(src.data.chunks_exact(3)) {
                    *o = normalize_u8(px[c], m[c], s[c]);
                }
            }
        }
        Ok(out)
    }
}

/// One channel value as the reference normalises it: torchvision's to-tensor divides the byte by
/// 255 in f32, then normalize subtracts the mean and divides by the std (`sub_`, then `div_`). The
/// CUDA backend's `normalize_rgb8` runs the same three IEEE operations, so its bits are these.
pub fn normalize_u8(byte: u8, mean: f32, std: f32) -> f32 {
    (byte as f32 / 255.0f32 - mean) / std
}

/// The reference processor's `pixel_values` for one image: resize-naive to the config's input size with
/// PIL bicubic (skipped when the size already matches), then per tower `(u8/255 - mean) / std` in f32,
/// CHW, towers stacked along channels (length `3 * towers * H * W`; 6x224x224 for OpenVLA).
pub fn pixel_values(img: &RgbImage, cfg: &PreprocessorConfig) -> Result<Vec<f32>> {
    cfg.resolve()?.apply(img)
}

/// [`pixel_values`] rounded to bf16 (round to nearest even), as the reference does with
/// `.to(dtype=torch.bfloat16)` before the patch embedding.
pub fn pixel_values_bf16(img: &RgbImage, cfg: &PreprocessorConfig) -> Result<Vec<half::bf16>> {
    Ok(pixel_values(img, cfg)?.into_iter().map(half::bf16::from_f32).collect())
}

/// `(mean, population std, min, max)` of a slice, accumulated in f64 (all NaN when empty).
pub fn pixel_stats(values: &[f32]) -> (f64, f64, f64, f64) {
    if values.is_empty() {
        return (f64::NAN, f64::NAN, f64::NAN, f64::NAN);
    }
    let n = values.len() as f64;
    let mean = values.iter().map(|&v| v as f64).sum::<f64>() / n;
    let var = values.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / n;
    let min = values.iter().fold(f64::INFINITY, |a, &v| a.min(v as f64));
    let max = values.iter().fold(f64::NEG_INFINITY, |a, &v| a.max(v as f64));
    (mean, var.sqrt(), min, max)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::image::test_util::{random_image, Rng};

    fn write_cfg(dir: &Path, json: &str) {
        std::fs::write(dir.join(PREPROCESSOR_CONFIG_FILE), json).unwrap();
    }

    #[test]
    fn image_pixel_values_normalisation() {
        let cfg = PreprocessorConfig::default_openvla();
        let mut rng = Rng::from_env_or_time("image_pixel_values");
        let img = random_image(&mut rng, 224, 224);
        let pv = pixel_values(&img, &cfg).unwrap();
        assert_eq!(pv.len(), 6 * 224 * 224);

        // Independent f64 computation; the 224 input is used as is (no resize), pixel (x, y) of
        // channel c of tower t sits at ((t*3 + c)*224 + y)*224 + x.
        let means = [DINO_MEAN, SIGLIP_MEAN];
        let stds = [DINO_STD, SIGLIP_STD];
        let mut max_err = 0f64;
        for t in 0..2 {
            for c in 0..3 {
                for y in 0..224u32 {
                    for x in 0..224u32 {
                        let v = img.pixel(x, y)[c] as f64;
                        let want = (v / 255.0 - means[t][c]) / stds[t][c];
                        let got = pv[((t * 3 + c) * 224 + y as usize) * 224 + x as usize] as f64;
                        max_err = max_err.max((got - want).abs());
                    }
                }
            }
        }
        assert!(max_err < 2e-6, "max |f32 - f64| = {max_err}");

        // Known constants (grey levels 0, 51, 128, 255 in every channel).
        let lv = |g: u8| pixel_values(&RgbImage::filled(224, 224, [g, g, g]).unwrap(), &cfg).unwrap();
        let hw = 224 * 224;
        let p0 = lv(0);
        assert!((p0[0] as f64 - (-0.484375 / 0.228515625)).abs() < 1e-6, "{}", p0[0]); // -2.1196581
        assert!((p0[hw] as f64 - (-0.455078125 / 0.2236328125)).abs() < 1e-6); // -2.0349345
        assert!((p0[2 * hw] as f64 - (-0.40625 / 0.224609375)).abs() < 1e-6); // -1.8086957
        assert_eq!(p0[3 * hw], -1.0);
        let p255 = lv(255);
        assert_eq!(p255[5 * hw + 17], 1.0);
        assert!((p255[0] as f64 - (1.0 - 0.484375) / 0.228515625).abs() < 1e-6, "{}", p255[0]); // 2.2564103
        assert!((lv(51)[4 * hw] - (-0.6)).abs() < 1e-6);
        assert!((lv(128)[3 * hw] as f64 - (128.0 / 255.0 * 2.0 - 1.0)).abs() < 1e-7);

        // The to-tensor step is a correctly rounded f32 division (as torchvision on the CPU), which is
        // not the same as multiplying by an f32 reciprocal for every level.
        let mut differs = 0;
        for v in 0..=255u8 {
            let x = v as f32 / 255.0f32;
            assert_eq!(x, (v as f64 / 255.0) as f32, "v = {v}");
            if x != v as f32 * (1.0f32 / 255.0) {
                differs += 1;
            }
        }
        eprintln!("u8/255 vs u8*(1/255) differ for {differs} of 256 levels");

        // bf16 rounding is nearest-even of the f32 value.
        let b = pixel_values_bf16(&img, &cfg).unwrap();
        assert_eq!(b.len(), pv.len());
        assert!(b.iter().zip(&pv).all(|(b, &f)| *b == half::bf16::from_f32(f)));
    }

    #[test]
    fn image_pixel_values_resizes_other_sizes() {
        let cfg = PreprocessorConfig::default_openvla();
        let mut rng = Rng::from_env_or_time("image_pixel_values_resize");
        let img = random_image(&mut rng, 256, 200);
        let pv = pixel_values(&img, &cfg).unwrap();
        let direct = pixel_values(&resize_bicubic_pil(&img, 224, 224), &cfg).unwrap();
        assert_eq!(pv, direct);
        // Non-square target: input_sizes is [C, H, W], so the image is resized to W x H.
        let mut c2 = cfg.clone();
        c2.input_sizes = vec![[3, 100, 150], [3, 100, 150]];
        c2.tvf_resize_params = None;
        c2.tvf_crop_params = None;
        let pv2 = pixel_values(&img, &c2).unwrap();
        assert_eq!(pv2.len(), 6 * 100 * 150);
        assert_eq!(pv2, pixel_values(&resize_bicubic_pil(&img, 150, 100), &c2).unwrap());
        // An inconsistent image is an error, not a panic.
        let bad = RgbImage { width: 10, height: 10, data: vec![0; 5] };
        assert!(pixel_values(&bad, &cfg).is_err());

        let (m, s, lo, hi) = pixel_stats(&[1.0, 3.0]);
        assert_eq!((m, s, lo, hi), (2.0, 1.0, 1.0, 3.0));
        assert!(pixel_stats(&[]).0.is_nan());
    }

    #[test]
    fn image_config_defaults_overrides_and_round_trip() {
        let dir = tempfile::tempdir().unwrap();

        // Nothing but the processor type: all defaults.
        write_cfg(dir.path(), r#"{"image_processor_type": "PrismaticImageProcessor"}"#);
        let cfg = PreprocessorConfig::load(dir.path()).unwrap();
        let r = cfg.resolve().unwrap();
        assert_eq!((r.width, r.height, r.num_towers()), (224, 224, 2));
        assert_eq!(r.mean[0], DINO_MEAN.map(|v| v as f32));
        assert_eq!(r.std[0], DINO_STD.map(|v| v as f32));
        // The defaults are the ImageNet constants rounded to bf16 (and exact in f32).
        for (b, nominal) in DINO_MEAN.iter().chain(&DINO_STD).zip(DINO_MEAN_NOMINAL.iter().chain(&DINO_STD_NOMINAL)) {
            assert_eq!(half::bf16::from_f64(*nominal).to_f64(), *b);
            assert_eq!(*b as f32 as f64, *b);
        }
        assert_eq!((r.mean[1], r.std[1]), ([0.5f32; 3], [0.5f32; 3]));
        assert_eq!(cfg.source(), Some(dir.path().join(PREPROCESSOR_CONFIG_FILE).as_path()));

        // means/stds only: they are used.
        write_cfg(
            dir.path(),
            r#"{"means": [[0.485,0.456,0.406],[0.5,0.5,0.5]], "stds": [[0.229,0.224,0.225],[0.5,0.5,0.5]]}"#,
        );
        let r = PreprocessorConfig::load(dir.path()).unwrap().resolve().unwrap();
        assert_eq!(r.mean[0], [0.485f32, 0.456, 0.406]);
        assert_eq!(r.std[0], [0.229f32, 0.224, 0.225]);

        // tvf_normalize_params overrides means/stds.
        write_cfg(
            dir.path(),
            r#"{"means": [[0.485,0.456,0.406],[0.5,0.5,0.5]], "stds": [[0.229,0.224,0.225],[0.5,0.5,0.5]],
                "tvf_normalize_params": [{"mean": [0.1,0.2,0.3], "std": [0.4,0.5,0.6], "inplace": false},
                                         {"mean": [0.5,0.5,0.5], "std": [0.25,0.25,0.25]}]}"#,
        );
        let cfg = PreprocessorConfig::load(dir.path()).unwrap();
        let r = cfg.resolve().unwrap();
        assert_eq!((r.mean[0], r.std[0]), ([0.1f32, 0.2, 0.3], [0.4f32, 0.5, 0.6]));
        assert_eq!(r.std[1], [0.25f32; 3]);
        let pv = pixel_values(&RgbImage::filled(224, 224, [255, 0, 0]).unwrap(), &cfg).unwrap();
        assert!((pv[0] - (1.0 - 0.1) / 0.4).abs() < 1e-6);
        assert_eq!(pv[3 * 224 * 224], 2.0);

        // default_openvla has the §1.5 fields, and round-trips through the file.
        let d = PreprocessorConfig::default_openvla();
        let v: Value = serde_json::from_str(&d.to_json()).unwrap();
        for key in [
            "image_processor_type",
            "use_fused_vision_backbone",
            "image_resize_strategy",
            "input_sizes",
            "interpolations",
            "means",
            "stds",
            "tvf_resize_params",
            "tvf_crop_params",
            "tvf_normalize_params",
            "tvf_do_letterbox",
            "tvf_letterbox_fill",
            "auto_map",
            "processor_class",
        ] {
            assert!(v.get(key).is_some(), "missing {key} in {v}");
        }
        assert_eq!(v["tvf_resize_params"][0]["interpolation"], 3);
        assert!(v["tvf_resize_params"][1]["max_size"].is_null());
        assert_eq!(v["tvf_normalize_params"][0]["std"][1], 0.2236328125);
        d.save(dir.path()).unwrap();
        let back = PreprocessorConfig::load(dir.path()).unwrap();
        assert_eq!(back.to_json(), d.to_json());
        assert_eq!(back.resolve().unwrap(), d.resolve().unwrap());
    }

    #[test]
    fn image_config_errors_name_file_and_problem() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join(PREPROCESSOR_CONFIG_FILE);
        let file_s = file.display().to_string();

        let e = PreprocessorConfig::load(dir.path()).unwrap_err();
        assert!(matches!(&e, Error::MissingFile { path, .. } if *path == file), "{e:?}");
        assert!(e.to_string().contains(&file_s), "{e}");

        write_cfg(dir.path(), r#"{"input_sizes": [[3,224,224]"#);
        let e = PreprocessorConfig::load(dir.path()).unwrap_err();
        assert!(matches!(e, Error::Json { .. }), "{e:?}");
        assert!(e.to_string().contains(&file_s) && e.to_string().contains("JSON"), "{e}");

        let cases: &[(&str, &str)] = &[
            (r#"{"interpolations": ["bicubic", "bilinear"]}"#, "`bilinear` is not supported"),
            (r#"{"image_resize_strategy": "resize-crop"}"#, "`resize-crop` is not supported"),
            (r#"{"image_resize_strategy": "letterbox"}"#, "only `resize-naive`"),
            (r#"{"interpolations": ["bicubic"]}"#, "interpolations has 1 entries"),
            (r#"{"input_sizes": [[3,224,224],[3,384,384]]}"#, "differ between towers"),
            (r#"{"means": [[0.5,0.5,0.5],[0.5,0.5,0.5]]}"#, "only one of means / stds"),
            (
                r#"{"tvf_normalize_params": [{"mean": [0,0,0], "std": [0,1,1]}, {"mean": [0,0,0], "std": [1,1,1]}]}"#,
                "std != 0",
            ),
            (
                r#"{"tvf_resize_params": [{"size": [224,224], "interpolation": 2}, {"size": [224,224], "interpolation": 3}]}"#,
                "interpolation = 2",
            ),
            (r#"{"tvf_crop_params": [{"output_size": [200,200]}, {"output_size": [224,224]}]}"#, "centre crop"),
            (r#"{"input_sizes": [[3,224,224]], "interpolations": ["bicubic"]}"#, "no default for 1 tower"),
            (r#"{"tvf_do_letterbox": true}"#, "letterbox"),
        ];
        for (json, want) in cases {
            write_cfg(dir.path(), json);
            let e = PreprocessorConfig::load(dir.path()).unwrap_err();
            let s = e.to_string();
            assert!(matches!(e, Error::Config { .. }), "{json}: {e:?}");
            assert!(s.contains(&file_s) && s.contains(want), "{json}: `{s}` lacks `{want}`");
        }

        // Errors from an in-memory config say so; pixel_values re-validates.
        let mut c = PreprocessorConfig::default_openvla();
        c.interpolations[1] = "lanczos".into();
        let e = pixel_values(&RgbImage::filled(4, 4, [0; 3]).unwrap(), &c).unwrap_err().to_string();
        assert!(e.contains("in-memory") && e.contains("lanczos"), "{e}");
        assert!(PreprocessorConfig::from_json_str("[1, 2]").is_err());
    }
}
