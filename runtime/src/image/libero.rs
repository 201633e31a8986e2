//! The LIBERO evaluation-time image transform of OpenVLA's `experiments/robot/libero` scripts
//! (spec §3.3): rotate 180°, the JPEG round trip (feature `jpeg`), TF Lanczos-3 resize to 224x224,
//! then the 90%-area centre crop done with `tf.image.crop_and_resize`.
//!
//! Exactness:
//! * the rotation is exact;
//! * [`resize_lanczos3_tf`] follows TF's `ScaleAndTranslate` kernel (Lanczos-3, half-pixel centres,
//!   kernel stretched by in/out on downscale, weights normalised in f32, rows gathered first into an f32
//!   intermediate, then columns) and rounds half to even and clamps like the eval script. It is written
//!   from a description of TF's kernel, uses the platform `sinf`, and cannot reproduce TF's exact
//!   summation / contraction, so it is **not bit-exact** against TF (measured against TF 2.22.0 and
//!   2.15.0 CPU: 0 to 3 bytes of a 224x224x3 output one level off; gathering columns first instead was just as
//!   close, so the pass order could not be confirmed from outputs);
//! * the JPEG encode/decode that the eval script applies before resizing is exact with cargo feature
//!   `jpeg` (`super::tf_jpeg_round_trip`; bit-exact against TF 2.15.0) and skipped without it;
//! * [`tf_center_crop_and_resize`] reproduces TF's CPU `crop_and_resize` bilinear arithmetic in f32
//!   step by step, plus TF's `convert_image_dtype` rules (u8 -> f32 is `v * (1/255)`, f32 -> u8 is
//!   `x * 255.5` then a saturating, truncating cast).

use super::RgbImage;
use crate::error::Result;

/// Side of the image the LIBERO policies see.
pub const LIBERO_SIZE: u32 = 224;
/// Area fraction kept by the eval-time centre crop (`crop_scale = 0.9`).
pub const LIBERO_CROP_SCALE: f32 = 0.9;

/// Rotates by 180°: reverses both the row and the column order (`img[::-1, ::-1]`).
pub fn rotate_180(img: &RgbImage) -> RgbImage {
    let mut data = Vec::with_capacity(img.data.len());
    for px in img.data.chunks_exact(3).rev() {
        data.extend_from_slice(px);
    }
    RgbImage { width: img.width, height: img.height, data }
}

/// Lanczos kernel as in TF's `sampling_kernels.h` (f32, its own value of pi).
fn tf_lanczos(radius: f32, x: f32) -> f32 {
    // TF writes `constexpr float kPI = 3.14159265359`, which rounds to the same f32 as `PI`.
    const K_PI: f32 = std::f32::consts::PI;
    let x = x.abs();
    if x > radius {
        return 0.0;
    }
    if x <= 1e-3 {
        return 1.0;
    }
    radius * (K_PI * x).sin() * (K_PI * x / radius).sin() / (K_PI * K_PI * x * x)
}

/// Per-output sampling spans of TF's `ScaleAndTranslate` (translation 0, antialias on).
struct Spans {
    span_size: usize,
    starts: Vec<usize>,
    /// `span_size` weights per output index (zero-padded).
    weights: Vec<f32>,
}

fn tf_spans(in_size: u32, out_size: u32) -> Spans {
    const RADIUS: f32 = 3.0;
    // tf.image.resize: scale = out / in in f32; the kernel computes inv_scale = 1.0 / scale in double
    // and stores it as f32.
    let scale = out_size as f32 / in_size as f32;
    let inv_scale = (1.0f64 / scale as f64) as f32;
    let kernel_scale = inv_scale.max(1.0);
    let span_size = ((2.0 * (RADIUS * kernel_scale).ceil()) as usize + 1).min(in_size as usize);
    let out = out_size as usize;
    let mut starts = vec![0usize; out];
    let mut weights = vec![0f32; out * span_size];
    let mut tmp = Vec::with_capacity(span_size);
    let last = in_size as i64 - 1;
    for (x, start) in starts.iter_mut().enumerate() {
        let sample = (x as f32 + 0.5) * inv_scale;
        if sample < 0.0 || sample > in_size as f32 {
            continue;
        }
        let lo = ((sample - RADIUS * kernel_scale - 0.5).ceil() as i64).clamp(0, last);
        let hi = ((sample + RADIUS * kernel_scale - 0.5).floor() as i64).clamp(0, last) + 1;
        tmp.clear();
        let mut total = 0.0f32;
        for src in lo..hi {
            let pos = src as f32 + 0.5 - sample;
            let w = tf_lanczos(RADIUS, (pos / kernel_scale).abs());
            total += w;
            tmp.push(w);
        }
        if total.abs() >= 1000.0 * f32::MIN_POSITIVE {
            let inv = 1.0 / total;
            for (dst, &w) in weights[x * span_size..].iter_mut().zip(tmp.iter().take(span_size)) {
                *dst = w * inv;
            }
        }
        *start = lo as usize;
    }
    Spans { span_size, starts, weights }
}

/// TF-style `tf.image.resize(img, (h, w), method="lanczos3", antialias=True)` followed by the eval
/// script's `tf.round` (half to even), clamp to [0, 255] and cast to u8. Approximate (see module docs).
pub fn resize_lanczos3_tf(img: &RgbImage, width: u32, height: u32) -> RgbImage {
    if width == 0 || height == 0 {
        return RgbImage { width, height, data: Vec::new() };
    }
    let (iw, ih) = (img.width as usize, img.height as usize);
    let (ow, oh) = (width as usize, height as usize);
    let rows = tf_spans(img.height, height);
    let cols = tf_spans(img.width, width);
    let row_len = iw * 3;

    // Rows first: intermediate is out_h x in_w, f32.
    let mut mid = vec![0f32; oh * row_len];
    for y in 0..oh {
        let out_row = &mut mid[y * row_len..(y + 1) * row_len];
        let start = rows.starts[y];
        let real = (start + rows.span_size).min(ih) - start;
        for (t, &w) in rows.weights[y * rows.span_size..][..real].iter().enumerate() {
            let in_row = &img.data[(start + t) * row_len..(start + t + 1) * row_len];
            for (o, &v) in out_row.iter_mut().zip(in_row) {
                *o += w * v as f32;
            }
        }
    }

    // Then columns.
    let mut data = vec![0u8; ow * oh * 3];
    for y in 0..oh {
        let in_row = &mid[y * row_len..(y + 1) * row_len];
        for x in 0..ow {
            let start = cols.starts[x];
            let real = (start + cols.span_size).min(iw) - start;
            let mut acc = [0f32; 3];
            for (t, &w) in cols.weights[x * cols.span_size..][..real].iter().enumerate() {
                let p = &in_row[(start + t) * 3..(start + t) * 3 + 3];
                acc[0] += w * p[0];
                acc[1] += w * p[1];
                acc[2] += w * p[2];
            }
            let o = (y * ow + x) * 3;
            for c in 0..3 {
                data[o + c] = acc[c].round_ties_even().clamp(0.0, 255.0) as u8;
            }
        }
    }
    RgbImage { width, height, data }
}

/// TF `convert_image_dtype(u8 -> float32)`: `v * (1/255)` with the scale rounded to f32.
#[inline]
pub(crate) fn tf_u8_to_f32(v: u8) -> f32 {
    const SCALE: f32 = (1.0f64 / 255.0) as f32;
    v as f32 * SCALE
}

/// TF `convert_image_dtype(float32 -> u8, saturate=True)`: `x * 255.5`, then clamp to [0, 255] and
/// truncate.
#[inline]
pub(crate) fn tf_f32_to_u8(x: f32) -> u8 {
    let s = x * 255.5;
    if s.is_nan() {
        return 0;
    }
    s.clamp(0.0, 255.0) as u8
}

/// Normalised centred crop box `(lo, hi)` of side `sqrt(crop_scale)` (clipped to [0, 1]), in f32 as the
/// eval script computes it.
fn crop_box(crop_scale: f32) -> (f32, f32) {
    let side = crop_scale.sqrt().clamp(0.0, 1.0);
    let lo = (1.0 - side) / 2.0;
    (lo, lo + side)
}

/// Source coordinates that `crop_and_resize` samples along one axis: `lo*(n-1) + i*(hi-lo)*(n-1)/(m-1)`.
fn crop_sample_coords(in_size: u32, out_size: u32, lo: f32, hi: f32) -> Vec<f32> {
    let n1 = (in_size as i64 - 1) as f32;
    if out_size <= 1 {
        return vec![0.5 * (lo + hi) * n1; out_size as usize];
    }
    let step = (hi - lo) * n1 / (out_size as i64 - 1) as f32;
    (0..out_size).map(|i| lo * n1 + i as f32 * step).collect()
}

/// One axis of bilinear sampling: (low index, high index, fraction), or `None` outside the image
/// (TF writes the extrapolation value 0 there).
fn lerp_axis(coords: &[f32], in_size: u32) -> Vec<Option<(usize, usize, f32)>> {
    let max = (in_size as i64 - 1) as f32;
    coords
        .iter()
        .map(|&c| {
            if c < 0.0 || c > max {
                None
            } else {
                let lo = c.floor();
                Some((lo as usize, c.ceil() as usize, c - lo))
            }
        })
        .collect()
}

/// The eval script's centre crop: u8 -> f32 (`*1/255`), `tf.image.crop_and_resize` of the centred box
/// of side `sqrt(crop_scale)` to `out_w x out_h` (bilinear, corner-aligned, no antialias), clamp to
/// [0, 1], then back to u8 with TF's saturating `x * 255.5` truncation.
pub fn tf_center_crop_and_resize(img: &RgbImage, crop_scale: f32, out_w: u32, out_h: u32) -> RgbImage {
    let (lo, hi) = crop_box(crop_scale);
    let ys = lerp_axis(&crop_sample_coords(img.height, out_h, lo, hi), img.height);
    let xs = lerp_axis(&crop_sample_coords(img.width, out_w, lo, hi), img.width);
    let w = img.width as usize;
    let at = |y: usize, x: usize, c: usize| tf_u8_to_f32(img.data[(y * w + x) * 3 + c]);
    let mut data = Vec::with_capacity(out_w as usize * out_h as usize * 3);
    for y in &ys {
        for x in &xs {
            for c in 0..3 {
                let v = match (y, x) {
                    (Some((top, bottom, yl)), Some((left, right, xl))) => {
                        let tl = at(*top, *left, c);
                        let tr = at(*top, *right, c);
                        let bl = at(*bottom, *left, c);
                        let br = at(*bottom, *right, c);
                        let t = tl + (tr - tl) * xl;
                        let b = bl + (br - bl) * xl;
                        t + (b - t) * yl
                    }
                    _ => 0.0,
                };
                data.push(tf_f32_to_u8(v.clamp(0.0, 1.0)));
            }
        }
    }
    RgbImage { width: out_w, height: out_h, data }
}

/// The LIBERO eval crop: 90% of the area, centred, resized back to 224x224.
pub fn libero_center_crop(img: &RgbImage) -> RgbImage {
    tf_center_crop_and_resize(img, LIBERO_CROP_SCALE, LIBERO_SIZE, LIBERO_SIZE)
}

/// The full LIBERO eval-time transform of a raw `agentview_image` frame: rotate 180°, the JPEG round
/// trip (with feature `jpeg`; skipped without it, with a warning the first time), resize to 224x224
/// with TF-style Lanczos-3 when not already 224x224 (approximate), then the 90%-area centre crop. The
/// result goes to [`super::pixel_values`], whose resize is then a no-op.
pub fn libero_eval_transform(img: &RgbImage) -> Result<RgbImage> {
    let rotated = eval_jpeg(rotate_180(img))?;
    let sized = if (rotated.width, rotated.height) == (LIBERO_SIZE, LIBERO_SIZE) {
        rotated
    } else {
        resize_lanczos3_tf(&rotated, LIBERO_SIZE, LIBERO_SIZE)
    };
    Ok(libero_center_crop(&sized))
}

/// Whether [`libero_eval_transform`] reproduces the eval script's JPEG round trip (feature `jpeg`).
pub const LIBERO_JPEG_ROUND_TRIP: bool = cfg!(feature = "jpeg");

#[cfg(feature = "jpeg")]
fn eval_jpeg(img: RgbImage) -> Result<RgbImage> {
    super::tf_jpeg_round_trip(&img)
}

#[cfg(not(feature = "jpeg"))]
fn eval_jpeg(img: RgbImage) -> Result<RgbImage> {
    static WARNED: std::sync::Once = std::sync::Once::new();
    WARNED.call_once(|| {
        tracing::warn!(
            "LIBERO image transform without the eval's JPEG round trip (build with feature `jpeg` for it): \
             frames differ from the Python eval's by the JPEG artifacts"
        )
    });
    Ok(img)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::image::test_util::{random_image, Rng};

    #[test]
    fn image_libero_rotation_small_asymmetric() {
        // 3 wide, 2 high; pixel (x, y) = [10*y + x, 100 + x, 200 + y].
        let mut data = Vec::new();
        for y in 0..2u8 {
            for x in 0..3u8 {
                data.extend_from_slice(&[10 * y + x, 100 + x, 200 + y]);
            }
        }
        let img = RgbImage::new(3, 2, data).unwrap();
        let r = rotate_180(&img);
        assert_eq!((r.width, r.height), (3, 2));
        for y in 0..2 {
            for x in 0..3 {
                assert_eq!(r.pixel(x, y), img.pixel(2 - x, 1 - y), "at ({x}, {y})");
            }
        }
        assert_eq!(r.pixel(0, 0), [12, 102, 201]);
        assert_eq!(rotate_180(&r), img);
    }

    #[test]
    fn image_libero_crop_geometry_closed_form() {
        let (lo, hi) = crop_box(LIBERO_CROP_SCALE);
        assert!((lo - 0.025_658_4).abs() < 1e-6, "y1 = {lo}");
        assert!((hi - lo - 0.948_683).abs() < 1e-6, "side = {}", hi - lo);
        let ys = crop_sample_coords(224, 224, lo, hi);
        assert_eq!(ys.len(), 224);
        for (i, &y) in ys.iter().enumerate() {
            let want = 5.7218 + 0.948_683 * i as f64;
            assert!((y as f64 - want).abs() < 2e-4, "i = {i}: {y} vs {want}");
        }
        // Every sample lies inside the image, so no extrapolation happens.
        assert!(ys[0] > 5.0 && ys[223] < 217.3);
        assert!(lerp_axis(&ys, 224).iter().all(|s| s.is_some()));
    }

    #[test]
    fn image_libero_tf_convert_rule() {
        for v in 0..=255u8 {
            let x = tf_u8_to_f32(v);
            assert!((x as f64 - v as f64 / 255.0).abs() < 1e-7);
            // x*255.5 = v + v/510 + tiny: truncation gives v back.
            assert_eq!(tf_f32_to_u8(x), v);
        }
        assert_eq!(tf_f32_to_u8(0.5), 127); // 127.75, truncated (rounding would give 128)
        assert_eq!(tf_f32_to_u8(0.998), 254); // 254.989
        assert_eq!(tf_f32_to_u8(1.0), 255); // 255.5 saturates
        assert_eq!(tf_f32_to_u8(1.7), 255);
        assert_eq!(tf_f32_to_u8(-0.2), 0);
        assert_eq!(tf_f32_to_u8(f32::NAN), 0);
    }

    /// Independent f64 bilinear crop of one pixel, from the closed-form coordinates.
    fn crop_ref(img: &RgbImage, i: usize, j: usize, c: usize) -> f64 {
        let side = 0.9f64.sqrt();
        let lo = (1.0 - side) / 2.0;
        let n1 = (img.height - 1) as f64;
        let y = lo * n1 + i as f64 * side * n1 / 223.0;
        let x = lo * n1 + j as f64 * side * n1 / 223.0;
        let (y0, x0) = (y.floor(), x.floor());
        let (fy, fx) = (y - y0, x - x0);
        let g = |yy: f64, xx: f64| img.pixel(xx as u32, yy as u32)[c] as f64 / 255.0;
        let v = g(y0, x0) * (1.0 - fy) * (1.0 - fx)
            + g(y0, x0 + 1.0) * (1.0 - fy) * fx
            + g(y0 + 1.0, x0) * fy * (1.0 - fx)
            + g(y0 + 1.0, x0 + 1.0) * fy * fx;
        v.clamp(0.0, 1.0) * 255.5
    }

    #[test]
    fn image_libero_crop_matches_independent_bilinear() {
        let mut rng = Rng::from_env_or_time("image_libero_crop");
        let img = random_image(&mut rng, 224, 224);
        let out = libero_center_crop(&img);
        assert_eq!((out.width, out.height), (224, 224));
        let mut exact = 0usize;
        for i in 0..224 {
            for j in 0..224 {
                for c in 0..3 {
                    let want = crop_ref(&img, i, j, c);
                    let got = out.data[(i * 224 + j) * 3 + c] as f64;
                    // f32 vs f64 only matters right at an integer boundary of x*255.5.
                    assert!(got <= want + 0.01 && got >= want.floor() - 1.0, "({i},{j},{c}): {got} vs {want}");
                    if got == want.floor().min(255.0) {
                        exact += 1;
                    }
                }
            }
        }
        assert!(exact as f64 >= 0.995 * (224.0 * 224.0 * 3.0), "only {exact} exact");

        // A horizontal ramp: the crop samples columns 5.72 .. 217.28 of it.
        let mut ramp = Vec::new();
        for _y in 0..224 {
            for x in 0..224u32 {
                ramp.extend_from_slice(&[x as u8, 0, 255]);
            }
        }
        let ramp = RgbImage::new(224, 224, ramp).unwrap();
        let r = libero_center_crop(&ramp);
        for j in 0..224u32 {
            let want = (5.7218 + 0.948_683 * j as f64) / 255.0 * 255.5;
            let got = r.pixel(j, 100);
            assert!((got[0] as f64 - want.floor()).abs() <= 1.0, "col {j}: {} vs {want}", got[0]);
            assert_eq!(&got[1..], &[0, 255]);
        }
        assert_eq!(r.pixel(0, 0)[0], 5);
        assert_eq!(r.pixel(223, 0)[0], 217);
    }

    #[test]
    fn image_libero_lanczos_properties() {
        // Spans of 256 -> 224: weights sum to 1, kernel widened by 256/224.
        let s = tf_spans(256, 224);
        assert_eq!(s.span_size, 2 * (3.0f32 * (256.0 / 224.0f32)).ceil() as usize + 1);
        for x in 0..224 {
            let sum: f32 = s.weights[x * s.span_size..(x + 1) * s.span_size].iter().sum();
            assert!((sum - 1.0).abs() < 1e-5, "x = {x}: {sum}");
        }
        // Constant stays constant; a linear ramp stays (nearly) linear away from the borders.
        let flat = RgbImage::filled(256, 256, [3, 128, 250]).unwrap();
        let f = resize_lanczos3_tf(&flat, 224, 224);
        assert!(f.data.chunks_exact(3).all(|p| p == [3, 128, 250]));
        let mut ramp = Vec::new();
        for _y in 0..256 {
            for x in 0..256u32 {
                let v = x as u8;
                ramp.extend_from_slice(&[v, v, v]);
            }
        }
        let ramp = RgbImage::new(256, 256, ramp).unwrap();
        let r = resize_lanczos3_tf(&ramp, 224, 224);
        for x in 8..216u32 {
            let centre = (x as f64 + 0.5) * 256.0 / 224.0 - 0.5;
            let want = centre;
            assert!((r.pixel(x, 50)[0] as f64 - want).abs() <= 1.0, "x = {x}");
        }
        // Upscale path and odd sizes run and keep the size.
        let mut rng = Rng::from_env_or_time("image_libero_lanczos");
        let img = random_image(&mut rng, 37, 91);
        let u = resize_lanczos3_tf(&img, 224, 224);
        assert_eq!((u.width, u.height, u.data.len()), (224, 224, 224 * 224 * 3));
    }

    #[test]
    fn image_libero_eval_transform_pipeline() {
        let mut rng = Rng::from_env_or_time("image_libero_pipeline");
        // 224 input: no resize, so the transform is exactly crop(jpeg(rotate(img))).
        let img = random_image(&mut rng, 224, 224);
        let jpeg_of_rotated = eval_jpeg(rotate_180(&img)).unwrap();
        assert_eq!(jpeg_of_rotated != rotate_180(&img), LIBERO_JPEG_ROUND_TRIP);
        assert_eq!(libero_eval_transform(&img).unwrap(), libero_center_crop(&jpeg_of_rotated));
        // 256 input (the LIBERO camera): rotate, JPEG, Lanczos to 224, crop.
        let img = random_image(&mut rng, 256, 256);
        let out = libero_eval_transform(&img).unwrap();
        let want = libero_center_crop(&resize_lanczos3_tf(&eval_jpeg(rotate_180(&img)).unwrap(), 224, 224));
        assert_eq!(out, want);
        assert_eq!((out.width, out.height), (224, 224));
    }
}

/// Parity check against TensorFlow, ignored by a plain `cargo test` (TF is a 1.3 GB install); `.ci/run`
/// sets up `tensorflow-cpu==2.15.0` in a venv of its own and runs it, with feature `jpeg` so the JPEG
/// round trip is compared too. By hand:
/// `VLA_REF_TF_PYTHON=/path/to/python-with-tensorflow cargo test -p vla-runtime --features jpeg image_libero_tf -- --ignored`.
#[cfg(test)]
mod tf_parity {
    use super::*;
    use crate::image::test_util::{random_image, Rng};
    use std::process::Command;

    const TF_SCRIPT: &str = r#"
import json, os, sys
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
import numpy as np
import tensorflow as tf
with open(sys.argv[1]) as f:
    cases = json.load(f)
def jpeg(img):  # the eval script's round trip, with TF's defaults
    return tf.io.decode_image(tf.image.encode_jpeg(img), expand_animations=False, dtype=tf.uint8)
def resize(img, oh, ow):
    out = tf.image.resize(img, (oh, ow), method="lanczos3", antialias=True)
    return tf.cast(tf.clip_by_value(tf.round(out), 0, 255), tf.uint8)
def crop(img):  # the eval script's centre crop
    x = tf.image.convert_image_dtype(tf.convert_to_tensor(img), tf.float32)
    s = tf.reshape(tf.clip_by_value(tf.sqrt(0.9), 0, 1), shape=(1,))
    off = (1 - s) / 2
    boxes = tf.stack([off, off, off + s, off + s], axis=1)
    x = tf.image.crop_and_resize(x[None], boxes, tf.range(1), (224, 224))[0]
    x = tf.clip_by_value(x, 0, 1)
    return tf.image.convert_image_dtype(x, tf.uint8, saturate=True)
for c in cases:
    img = np.fromfile(c["src"], dtype=np.uint8).reshape(c["h"], c["w"], 3)
    if c["op"] == "jpeg":
        out = jpeg(img)
    elif c["op"] == "resize":
        out = resize(img, c["oh"], c["ow"])
    elif c["op"] == "eval":  # the whole transform of a 256x256 agentview frame
        out = crop(resize(jpeg(np.ascontiguousarray(img[::-1, ::-1])), 224, 224))
    else:
        out = crop(img)
    np.asarray(out, dtype=np.uint8).tofile(c["dst"])
print(tf.__version__)
"#;

    #[test]
    #[ignore = "needs VLA_REF_TF_PYTHON, a Python with tensorflow-cpu 2.15.0: .ci/run sets one up and runs it"]
    fn image_libero_tf_parity() {
        let py = std::env::var("VLA_REF_TF_PYTHON").expect("set VLA_REF_TF_PYTHON to a Python with tensorflow");
        let mut rng = Rng::from_env_or_time("image_libero_tf_parity");
        let dir = tempfile::tempdir().unwrap();
        let mut cases = vec![("resize", random_image(&mut rng, 256, 256), 224u32, 224u32)];
        cases.push(("resize", random_image(&mut rng, 640, 480), 224, 224));
        cases.push(("resize", random_image(&mut rng, 100, 150), 224, 224));
        let (w, h) = (rng.range(20, 500), rng.range(20, 500));
        cases.push(("resize", random_image(&mut rng, w, h), rng.range(20, 300), rng.range(20, 300)));
        for _ in 0..3 {
            cases.push(("crop", random_image(&mut rng, 224, 224), 224, 224));
        }
        if LIBERO_JPEG_ROUND_TRIP {
            cases.push(("jpeg", random_image(&mut rng, 256, 256), 256, 256));
            cases.push(("jpeg", random_image(&mut rng, 256, 256), 256, 256));
            let (w, h) = (rng.range(1, 300), rng.range(1, 300));
            cases.push(("jpeg", random_image(&mut rng, w, h), w, h));
            cases.push(("eval", random_image(&mut rng, 256, 256), 224, 224));
        }
        let mut manifest = Vec::new();
        for (i, (op, img, ow, oh)) in cases.iter().enumerate() {
            let src = dir.path().join(format!("in{i}.rgb"));
            std::fs::write(&src, &img.data).unwrap();
            manifest.push(serde_json::json!({"op": op, "src": src, "dst": dir.path().join(format!("out{i}.rgb")),
                "w": img.width, "h": img.height, "ow": ow, "oh": oh}));
        }
        let mpath = dir.path().join("cases.json");
        std::fs::write(&mpath, serde_json::to_vec(&manifest).unwrap()).unwrap();
        let spath = dir.path().join("tf_ref.py");
        std::fs::write(&spath, TF_SCRIPT).unwrap();
        let out = Command::new(&py).arg(&spath).arg(&mpath).output().expect("cannot run VLA_REF_TF_PYTHON");
        assert!(out.status.success(), "TF script failed: {}", String::from_utf8_lossy(&out.stderr));
        eprintln!("TensorFlow {}", String::from_utf8_lossy(&out.stdout).trim());
        let mut bad = Vec::new();
        for (i, (op, img, ow, oh)) in cases.iter().enumerate() {
            let want = std::fs::read(dir.path().join(format!("out{i}.rgb"))).unwrap();
            let got = match *op {
                "resize" => resize_lanczos3_tf(img, *ow, *oh),
                "jpeg" => eval_jpeg(img.clone()).unwrap(),
                "eval" => libero_eval_transform(img).unwrap(),
                _ => libero_center_crop(img),
            };
            assert_eq!(got.data.len(), want.len());
            let ndiff = got.data.iter().zip(&want).filter(|(a, b)| a != b).count();
            let maxd = got.data.iter().zip(&want).map(|(&a, &b)| (a as i32 - b as i32).abs()).max().unwrap_or(0);
            let line = format!(
                "{op} {}x{} -> {ow}x{oh}: {ndiff} of {} bytes differ, max |diff| {maxd}",
                img.width,
                img.height,
                want.len()
            );
            eprintln!("{line}");
            // Crop and JPEG: expected bit-exact. Resize, and the whole transform after it: approximate,
            // at most one level and rarely.
            let exact = *op == "crop" || *op == "jpeg";
            if (exact && ndiff > 0) || maxd > 1 || ndiff * 1000 > want.len() {
                bad.push(line);
            }
        }
        assert!(bad.is_empty(), "TF parity outside tolerance:\n{}", bad.join("\n"));
    }
}
