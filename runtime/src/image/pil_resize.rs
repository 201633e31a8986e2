//! A bit-exact re-implementation of Pillow's 8-bit convolution resampler (`Image.resize` with
//! BILINEAR, BICUBIC or LANCZOS on an RGB image, no `box`, no `reducing_gap`).
//!
//! The algorithm (Pillow's `Resample.c`, written here from its description):
//! * per axis, scale `s = in/out`, `filterscale = max(s, 1)` (antialias on downscale: the filter is
//!   stretched by `s`), `support = filter_support * filterscale`;
//! * output index `i` has centre `c = (i + 0.5) * s`; taps run over `[trunc(c - support + 0.5),
//!   trunc(c + support + 0.5))` clipped to the image; tap `j` has weight `f((j - c + 0.5) / filterscale)`;
//! * weights are computed in f64, divided by their sum, then quantised to fixed point with 22 fractional
//!   bits, rounding half away from zero;
//! * each output sample is `clip8((1 << 21) + sum(k_j * v_j))` with `clip8(x) = clamp(x >> 22, 0, 255)`;
//! * two separable passes with a rounded and clamped u8 intermediate. A pass whose size does not change
//!   is skipped; when neither changes the result is a copy.
//!
//! Pass order: Pillow <= 12 always runs the horizontal pass first. Pillow 13 (PR #9549) runs the
//! vertical pass first when both passes run, the height shrinks, and it shrinks by more than twice as
//! many pixels as the width (see [`PassOrder::pillow13`]). The two orders give different pixels (by one
//! level here and there) only in those cases; landscape or square camera frames to 224x224 are
//! unaffected. [`resize_bicubic_pil`] uses the Pillow <= 12 order; golden files should pin the Pillow
//! version (the tests use 10.4.0).

use super::RgbImage;

/// Fixed-point precision of Pillow's 8-bit resampler: 32 - 8 - 2.
const PRECISION_BITS: u32 = 22;

/// Pillow resampling filters implemented here.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PilFilter {
    /// `Image.BILINEAR` (triangle, support 1).
    Bilinear,
    /// `Image.BICUBIC` (cubic convolution with a = -0.5, support 2).
    Bicubic,
    /// `Image.LANCZOS` (Lanczos-3, support 3).
    Lanczos,
}

impl PilFilter {
    fn support(self) -> f64 {
        match self {
            PilFilter::Bilinear => 1.0,
            PilFilter::Bicubic => 2.0,
            PilFilter::Lanczos => 3.0,
        }
    }

    fn eval(self, x: f64) -> f64 {
        match self {
            PilFilter::Bilinear => {
                let x = x.abs();
                if x < 1.0 {
                    1.0 - x
                } else {
                    0.0
                }
            }
            PilFilter::Bicubic => {
                const A: f64 = -0.5;
                let x = x.abs();
                if x < 1.0 {
                    ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0
                } else if x < 2.0 {
                    (((x - 5.0) * x + 8.0) * x - 4.0) * A
                } else {
                    0.0
                }
            }
            PilFilter::Lanczos => {
                if (-3.0..3.0).contains(&x) {
                    sinc(x) * sinc(x / 3.0)
                } else {
                    0.0
                }
            }
        }
    }
}

fn sinc(x: f64) -> f64 {
    if x == 0.0 {
        1.0
    } else {
        let px = x * std::f64::consts::PI;
        px.sin() / px
    }
}

/// Which separable pass runs first when both the width and the height change.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PassOrder {
    /// Pillow <= 12 (and what [`resize_bicubic_pil`] does).
    HorizontalFirst,
    VerticalFirst,
}

impl PassOrder {
    /// The order Pillow 13 picks: vertical first iff the height shrinks and
    /// `in_h - out_h > 2 * (in_w - out_w)`; this rule was inferred from Pillow 13.0.0's outputs on
    /// boundary cases, not read from its source. It only matters when both passes run.
    pub fn pillow13(in_w: u32, in_h: u32, out_w: u32, out_h: u32) -> PassOrder {
        let dh = in_h as i64 - out_h as i64;
        let dw = in_w as i64 - out_w as i64;
        if out_h < in_h && dh > 2 * dw {
            PassOrder::VerticalFirst
        } else {
            PassOrder::HorizontalFirst
        }
    }
}

/// Per-axis fixed-point coefficients: for output index `i`, taps `start[i] .. start[i] + len[i]` use
/// `k[i * ksize ..][.. len[i]]`.
struct Coeffs {
    ksize: usize,
    start: Vec<usize>,
    len: Vec<usize>,
    k: Vec<i32>,
}

fn precompute_coeffs(in_size: u32, out_size: u32, filter: PilFilter) -> Coeffs {
    let scale = in_size as f64 / out_size as f64;
    let filterscale = scale.max(1.0);
    let support = filter.support() * filterscale;
    let ksize = support.ceil() as usize * 2 + 1;
    let out = out_size as usize;
    let mut start = Vec::with_capacity(out);
    let mut len = Vec::with_capacity(out);
    let mut k = vec![0i32; out * ksize];
    let mut w = vec![0f64; ksize];
    let ss = 1.0 / filterscale;
    for i in 0..out {
        let center = (i as f64 + 0.5) * scale;
        // `as i64` truncates toward zero, like the C `(int)` cast.
        let xmin = ((center - support + 0.5) as i64).max(0);
        let xmax = ((center + support + 0.5) as i64).min(in_size as i64);
        let n = (xmax - xmin).max(0) as usize;
        let mut sum = 0.0f64;
        for (x, wx) in w.iter_mut().enumerate().take(n) {
            let v = filter.eval((((x as i64 + xmin) as f64) - center + 0.5) * ss);
            *wx = v;
            sum += v;
        }
        let row = &mut k[i * ksize..i * ksize + ksize];
        for (x, kx) in row.iter_mut().enumerate().take(n) {
            let mut v = w[x];
            if sum != 0.0 {
                v /= sum;
            }
            let f = v * (1u32 << PRECISION_BITS) as f64;
            *kx = if v < 0.0 { (f - 0.5) as i32 } else { (f + 0.5) as i32 };
        }
        start.push(xmin as usize);
        len.push(n);
    }
    Coeffs { ksize, start, len, k }
}

#[inline]
fn clip8(acc: i32) -> u8 {
    (acc >> PRECISION_BITS).clamp(0, 255) as u8
}

const ROUND: i32 = 1 << (PRECISION_BITS - 1);

fn pass_horizontal(src: &RgbImage, out_w: u32, filter: PilFilter) -> RgbImage {
    let c = precompute_coeffs(src.width, out_w, filter);
    let (iw, h, ow) = (src.width as usize, src.height as usize, out_w as usize);
    let mut data = vec![0u8; ow * h * 3];
    for y in 0..h {
        let in_row = &src.data[y * iw * 3..(y + 1) * iw * 3];
        let out_row = &mut data[y * ow * 3..(y + 1) * ow * 3];
        for (x, px) in out_row.chunks_exact_mut(3).enumerate() {
            let k = &c.k[x * c.ksize..x * c.ksize + c.len[x]];
            let taps = &in_row[c.start[x] * 3..(c.start[x] + c.len[x]) * 3];
            let (mut s0, mut s1, mut s2) = (ROUND, ROUND, ROUND);
            for (&kk, p) in k.iter().zip(taps.chunks_exact(3)) {
                s0 += p[0] as i32 * kk;
                s1 += p[1] as i32 * kk;
                s2 += p[2] as i32 * kk;
            }
            px[0] = clip8(s0);
            px[1] = clip8(s1);
            px[2] = clip8(s2);
        }
    }
    RgbImage { width: out_w, height: src.height, data }
}

fn pass_vertical(src: &RgbImage, out_h: u32, filter: PilFilter) -> RgbImage {
    let c = precompute_coeffs(src.height, out_h, filter);
    let row_len = src.width as usize * 3;
    let oh = out_h as usize;
    let mut data = vec![0u8; row_len * oh];
    // Integer sums are order-independent (and cannot overflow i32: |sum| < 2^21 + 255 * 1.3 * 2^22), so
    // accumulating row by row gives exactly the per-pixel loop's result.
    let mut acc = vec![0i32; row_len];
    for y in 0..oh {
        acc.iter_mut().for_each(|a| *a = ROUND);
        let k = &c.k[y * c.ksize..y * c.ksize + c.len[y]];
        for (t, &kk) in k.iter().enumerate() {
            let r = c.start[y] + t;
            let in_row = &src.data[r * row_len..(r + 1) * row_len];
            for (a, &v) in acc.iter_mut().zip(in_row) {
                *a += v as i32 * kk;
            }
        }
        for (o, &a) in data[y * row_len..(y + 1) * row_len].iter_mut().zip(&acc) {
            *o = clip8(a);
        }
    }
    RgbImage { width: src.width, height: out_h, data }
}

/// Pillow-exact resize of an RGB image to `width x height` with the given filter and pass order.
/// Sizes must be > 0 (a zero size returns an empty image with that size and no data).
pub fn resize_pil(img: &RgbImage, width: u32, height: u32, filter: PilFilter, order: PassOrder) -> RgbImage {
    if width == 0 || height == 0 {
        return RgbImage { width, height, data: Vec::new() };
    }
    let need_h = width != img.width;
    let need_v = height != img.height;
    match (need_h, need_v, order) {
        (false, false, _) => img.clone(),
        (true, false, _) => pass_horizontal(img, width, filter),
        (false, true, _) => pass_vertical(img, height, filter),
        (true, true, PassOrder::HorizontalFirst) => pass_vertical(&pass_horizontal(img, width, filter), height, filter),
        (true, true, PassOrder::VerticalFirst) => pass_horizontal(&pass_vertical(img, height, filter), width, filter),
    }
}

/// Bit-exact `PIL.Image.resize((width, height), Image.BICUBIC)` of an RGB image, with Pillow <= 12's
/// pass order (horizontal first). Returns a copy when the size is unchanged.
pub fn resize_bicubic_pil(img: &RgbImage, width: u32, height: u32) -> RgbImage {
    resize_pil(img, width, height, PilFilter::Bicubic, PassOrder::HorizontalFirst)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::image::test_util::{random_image, Rng};
    use std::path::Path;
    use std::process::Command;

    /// Reads cases from a JSON file, resizes each raw RGB image with Pillow, writes raw RGB back.
    /// Exit code 3: Pillow is not importable.
    const PIL_SCRIPT: &str = r#"
import json, sys
try:
    import PIL
    from PIL import Image
except Exception as e:
    sys.stderr.write("cannot import PIL: %r\n" % (e,))
    sys.exit(3)
filters = {"bicubic": Image.BICUBIC, "bilinear": Image.BILINEAR, "lanczos": Image.LANCZOS}
with open(sys.argv[1]) as f:
    cases = json.load(f)
for c in cases:
    with open(c["src"], "rb") as f:
        im = Image.frombytes("RGB", (c["w"], c["h"]), f.read())
    out = im.resize((c["ow"], c["oh"]), filters[c["filter"]])
    assert out.mode == "RGB" and out.size == (c["ow"], c["oh"])
    with open(c["dst"], "wb") as f:
        f.write(out.tobytes())
print(PIL.__version__)
"#;

    const INSTALL_HINT: &str = "the Pillow parity test needs a Python with Pillow 10.4.0: run \
        `python3 -m pip install pillow==10.4.0`, or point VLA_REF_PYTHON at an interpreter that has it";

    fn reference_python() -> String {
        std::env::var("VLA_REF_PYTHON").unwrap_or_else(|_| "python3".to_string())
    }

    fn filter_name(f: PilFilter) -> &'static str {
        match f {
            PilFilter::Bilinear => "bilinear",
            PilFilter::Bicubic => "bicubic",
            PilFilter::Lanczos => "lanczos",
        }
    }

    struct Case {
        img: RgbImage,
        ow: u32,
        oh: u32,
        filter: PilFilter,
    }

    /// Runs all cases through Pillow in one interpreter; returns Pillow's version and outputs.
    fn run_pillow(dir: &Path, cases: &[Case]) -> (String, Vec<Vec<u8>>) {
        let mut manifest = Vec::new();
        for (i, c) in cases.iter().enumerate() {
            let src = dir.join(format!("in{i}.rgb"));
            let dst = dir.join(format!("out{i}.rgb"));
            std::fs::write(&src, &c.img.data).unwrap();
            manifest.push(serde_json::json!({
                "src": src, "dst": dst, "w": c.img.width, "h": c.img.height,
                "ow": c.ow, "oh": c.oh, "filter": filter_name(c.filter),
            }));
        }
        let manifest_path = dir.join("cases.json");
        std::fs::write(&manifest_path, serde_json::to_vec(&manifest).unwrap()).unwrap();
        let script_path = dir.join("pil_resize.py");
        std::fs::write(&script_path, PIL_SCRIPT).unwrap();

        let py = reference_python();
        let out = match Command::new(&py).arg(&script_path).arg(&manifest_path).output() {
            Ok(o) => o,
            Err(e) => panic!("cannot run the reference Python `{py}` ({e}); {INSTALL_HINT}"),
        };
        let stderr = String::from_utf8_lossy(&out.stderr);
        if out.status.code() == Some(3) {
            panic!("`{py}` has no usable Pillow ({}); {INSTALL_HINT}", stderr.trim());
        }
        assert!(out.status.success(), "`{py}` failed running the Pillow script: {stderr}");
        let version = String::from_utf8_lossy(&out.stdout).trim().to_string();
        let outputs = (0..cases.len()).map(|i| std::fs::read(dir.join(format!("out{i}.rgb"))).unwrap()).collect();
        (version, outputs)
    }

    fn pillow_major(version: &str) -> u32 {
        version.split('.').next().and_then(|m| m.parse().ok()).unwrap_or(0)
    }

    fn transpose(img: &RgbImage) -> RgbImage {
        let (w, h) = (img.width as usize, img.height as usize);
        let mut data = vec![0u8; w * h * 3];
        for y in 0..h {
            for x in 0..w {
                let s = (y * w + x) * 3;
                let d = (x * h + y) * 3;
                data[d..d + 3].copy_from_slice(&img.data[s..s + 3]);
            }
        }
        RgbImage { width: img.height, height: img.width, data }
    }

    #[test]
    fn image_pil_resize_matches_pillow() {
        let mut rng = Rng::from_env_or_time("image_pil_resize_matches_pillow");
        let mut sizes: Vec<(u32, u32, u32, u32)> = vec![
            (640, 480, 224, 224), // typical camera frame
            (256, 256, 224, 224), // LIBERO frame through the plain processor
            (224, 224, 224, 224), // unchanged: a copy
            (300, 224, 224, 224), // only the horizontal pass
            (224, 301, 224, 224), // only the vertical pass
            (100, 80, 224, 224),  // upscale
            (37, 53, 301, 97),    // mixed: up in x, down in y
            (1, 1, 5, 3),
            (7, 1, 2, 9),
            (1920, 1080, 224, 224), // strong downscale, wide support
            // Boundaries of Pillow 13's pass-order rule (dh vs 2*dw): vertical-first, then equal.
            (300, 400, 250, 289),
            (300, 400, 250, 300),
        ];
        for _ in 0..10 {
            let (w, h) = (rng.range(1, 700), rng.range(1, 700));
            let (ow, oh) = (rng.range(1, 500), rng.range(1, 500));
            sizes.push((w, h, ow, oh));
        }
        let mut cases: Vec<Case> = sizes
            .iter()
            .map(|&(w, h, ow, oh)| Case { img: random_image(&mut rng, w, h), ow, oh, filter: PilFilter::Bicubic })
            .collect();
        for filter in [PilFilter::Bilinear, PilFilter::Lanczos] {
            for &(w, h, ow, oh) in
                &[(640, 480, 224, 224), (rng.range(5, 400), rng.range(5, 400), rng.range(5, 400), rng.range(5, 400))]
            {
                cases.push(Case { img: random_image(&mut rng, w, h), ow, oh, filter });
            }
        }

        let dir = tempfile::tempdir().unwrap();
        let (version, outputs) = run_pillow(dir.path(), &cases);
        eprintln!("reference Pillow {version}");
        if version != "10.4.0" {
            eprintln!("warning: the pinned reference is Pillow 10.4.0, found {version}");
        }
        let major = pillow_major(&version);
        let mut failures = Vec::new();
        for (c, want) in cases.iter().zip(&outputs) {
            let order = if major >= 13 {
                PassOrder::pillow13(c.img.width, c.img.height, c.ow, c.oh)
            } else {
                PassOrder::HorizontalFirst
            };
            let got = resize_pil(&c.img, c.ow, c.oh, c.filter, order);
            assert_eq!((got.width, got.height), (c.ow, c.oh));
            if c.filter == PilFilter::Bicubic && order == PassOrder::HorizontalFirst {
                assert_eq!(got, resize_bicubic_pil(&c.img, c.ow, c.oh));
            }
            if &got.data != want {
                let ndiff = got.data.iter().zip(want).filter(|(a, b)| a != b).count();
                let maxd = got.data.iter().zip(want).map(|(&a, &b)| (a as i32 - b as i32).abs()).max();
                failures.push(format!(
                    "{:?} {}x{} -> {}x{} ({order:?}): {ndiff} of {} bytes differ (max |diff| {maxd:?}, lens {} vs {})",
                    c.filter,
                    c.img.width,
                    c.img.height,
                    c.ow,
                    c.oh,
                    want.len(),
                    got.data.len(),
                    want.len()
                ));
            }
        }
        assert!(failures.is_empty(), "mismatches against Pillow {version}:\n{}", failures.join("\n"));
    }

    #[test]
    fn image_pil_resize_unchanged_is_copy_and_orders() {
        let mut rng = Rng::from_env_or_time("image_pil_resize_orders");
        let img = random_image(&mut rng, 31, 17);
        assert_eq!(resize_bicubic_pil(&img, 31, 17), img);

        // Vertical-first is horizontal-first on the transposed image (the axes use the same code).
        let (ow, oh) = (rng.range(3, 60), rng.range(3, 60));
        let v = resize_pil(&img, ow, oh, PilFilter::Bicubic, PassOrder::VerticalFirst);
        let h = resize_pil(&transpose(&img), oh, ow, PilFilter::Bicubic, PassOrder::HorizontalFirst);
        assert_eq!(v, transpose(&h));

        // A constant image stays constant under any resize (weights sum to 1 in fixed point too).
        let flat = RgbImage::filled(97, 45, [0, 128, 255]).unwrap();
        let r = resize_bicubic_pil(&flat, 13, 200);
        assert!(r.data.chunks_exact(3).all(|p| p == [0, 128, 255]));

        assert_eq!(PassOrder::pillow13(300, 400, 250, 289), PassOrder::VerticalFirst);
        assert_eq!(PassOrder::pillow13(300, 400, 250, 300), PassOrder::HorizontalFirst);
        assert_eq!(PassOrder::pillow13(640, 480, 224, 224), PassOrder::HorizontalFirst);
    }

    #[test]
    fn image_pil_coeffs_fixed_point() {
        // Downscale 256 -> 224: support 2 * 256/224, taps clipped at the borders, sums ~ 1 << 22.
        let c = precompute_coeffs(256, 224, PilFilter::Bicubic);
        assert_eq!(c.ksize, 2 * (2.0f64 * 256.0 / 224.0).ceil() as usize + 1);
        assert_eq!(c.start[0], 0);
        for i in 0..224 {
            let s: i32 = c.k[i * c.ksize..i * c.ksize + c.len[i]].iter().sum();
            assert!((s - (1 << 22)).abs() <= c.len[i] as i32, "row {i}: sum {s}");
            assert!(c.start[i] + c.len[i] <= 256);
        }
        // Upscale keeps support 2: at most 5 taps.
        let c = precompute_coeffs(10, 40, PilFilter::Bicubic);
        assert_eq!(c.ksize, 5);
    }
}
