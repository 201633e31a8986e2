//! Image input and preprocessing for OpenVLA-style policies.
//!
//! What is **exact** (bit-for-bit against the Python reference):
//! * [`resize_bicubic_pil`] / [`resize_pil`]: Pillow's `Image.resize(size, BICUBIC)` (and BILINEAR /
//!   LANCZOS) for RGB images, checked byte-for-byte against Pillow 10.4.0 by the tests on fresh random
//!   images. The pass order is Pillow <= 12's (horizontal first). Pillow 13 sometimes runs the vertical
//!   pass first, which changes some pixels by one level; see [`PassOrder`].
//! * [`pixel_values`]: the reference processor's resize-naive + to-tensor + normalise path
//!   (`u8 as f32 / 255.0`, then `(x - mean) / std` in f32, as torchvision does on the CPU), with the
//!   mean/std read from the checkpoint's `preprocessor_config.json`.
//! * The 180° rotation of the LIBERO eval pipeline.
//!
//! What is **approximate**:
//! * [`libero_eval_transform`]'s resize (only when the frame is not already 224x224): a
//!   re-implementation of TF's `scale_and_translate` Lanczos-3 with antialias in f32. The float
//!   summation order, `sinf` and compiler contraction can differ from TF's build, so a pixel can land one
//!   level off after rounding: it is **not bit-exact** against TF. (CI's `image_libero_tf_parity`
//!   against tensorflow-cpu 2.15.0, as against 2.22.0 before: 0 to 3 of 150,528 bytes one level off
//!   per random image, never more.)
//!
//! What is **exact** against TF (that test, each CI run):
//! * the eval script's JPEG encode/decode round trip before that resize (`tf.image.encode_jpeg` /
//!   `decode_image`), by `tf_jpeg_round_trip` (libjpeg-turbo, cargo feature `jpeg`). Without the
//!   feature [`libero_eval_transform`] skips it (and says so once): feed frames that already went
//!   through it if you need parity with the Python eval;
//! * the 90%-area centre crop (`tf.image.crop_and_resize`, bilinear, plus TF's `convert_image_dtype`
//!   rules), which follows TF's kernel in f32 operation by operation; another TF build could contract
//!   differently.
//!
//! Layout conventions: [`RgbImage`] is HWC, row-major, RGB8, tightly packed. Pixel values are CHW f32,
//! one 3-channel block per vision tower, towers stacked along the channel axis (6x224x224 for OpenVLA).

#[cfg(feature = "jpeg")]
mod jpeg;
mod libero;
mod pil_resize;
mod preprocess;

#[cfg(feature = "jpeg")]
pub use jpeg::{tf_jpeg_round_trip, TF_JPEG_QUALITY};
pub use libero::{
    libero_center_crop, libero_eval_transform, resize_lanczos3_tf, rotate_180, tf_center_crop_and_resize,
    LIBERO_CROP_SCALE, LIBERO_JPEG_ROUND_TRIP, LIBERO_SIZE,
};
pub use pil_resize::{resize_bicubic_pil, resize_pil, PassOrder, PilFilter};
pub use preprocess::{
    normalize_u8, pixel_stats, pixel_values, pixel_values_bf16, NormalizeParams, PreprocessorConfig,
    ResolvedPreprocess, TvfCropParams, TvfResizeParams, PREPROCESSOR_CONFIG_FILE,
};

use crate::{Error, Result};
use std::path::Path;

/// Byte layout of a raw camera frame handed in by a robot interface (the names follow ROS
/// `sensor_msgs/Image` encodings).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PixelFormat {
    Rgb8,
    Bgr8,
    Rgba8,
    Bgra8,
    /// One grey byte per pixel, replicated to R = G = B (what PIL's `convert("RGB")` does for mode `L`).
    Mono8,
}

impl PixelFormat {
    /// Bytes per pixel of this layout.
    pub fn bytes_per_pixel(self) -> usize {
        match self {
            PixelFormat::Rgb8 | PixelFormat::Bgr8 => 3,
            PixelFormat::Rgba8 | PixelFormat::Bgra8 => 4,
            PixelFormat::Mono8 => 1,
        }
    }

    /// Parses a ROS `sensor_msgs/Image` encoding string (`rgb8`, `bgr8`, `rgba8`, `bgra8`, `mono8`).
    pub fn from_ros_encoding(encoding: &str) -> Option<Self> {
        match encoding {
            "rgb8" => Some(PixelFormat::Rgb8),
            "bgr8" => Some(PixelFormat::Bgr8),
            "rgba8" => Some(PixelFormat::Rgba8),
            "bgra8" => Some(PixelFormat::Bgra8),
            "mono8" | "8UC1" => Some(PixelFormat::Mono8),
            _ => None,
        }
    }
}

/// An 8-bit RGB image, HWC, row-major, tightly packed (`data.len() == width * height * 3`).
#[derive(Clone, PartialEq, Eq)]
pub struct RgbImage {
    pub width: u32,
    pub height: u32,
    pub data: Vec<u8>,
}

impl std::fmt::Debug for RgbImage {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RgbImage")
            .field("width", &self.width)
            .field("height", &self.height)
            .field("data_len", &self.data.len())
            .finish()
    }
}

/// `w * h * bpp` as usize, or an error when it overflows or a side is zero.
fn checked_len(width: u32, height: u32, bpp: usize) -> Result<usize> {
    if width == 0 || height == 0 {
        return Err(Error::Image(format!("image size {width}x{height}: width and height must be > 0")));
    }
    (width as usize)
        .checked_mul(height as usize)
        .and_then(|n| n.checked_mul(bpp))
        .ok_or_else(|| Error::Image(format!("image size {width}x{height}x{bpp} overflows usize")))
}

impl RgbImage {
    /// Wraps tightly packed RGB8 bytes; checks `width, height > 0` and `data.len() == width*height*3`.
    pub fn new(width: u32, height: u32, data: Vec<u8>) -> Result<Self> {
        let want = checked_len(width, height, 3)?;
        if data.len() != want {
            return Err(Error::Image(format!("RGB8 image {width}x{height} needs {want} bytes, got {}", data.len())));
        }
        Ok(RgbImage { width, height, data })
    }

    /// Checks an image built by hand (the fields are public): sides > 0 and exactly `w*h*3` bytes.
    pub fn validate(&self) -> Result<()> {
        let want = checked_len(self.width, self.height, 3)?;
        if self.data.len() != want {
            return Err(Error::Image(format!(
                "RGB8 image {}x{} needs {want} bytes, got {}",
                self.width,
                self.height,
                self.data.len()
            )));
        }
        Ok(())
    }

    /// An image of one colour.
    pub fn filled(width: u32, height: u32, rgb: [u8; 3]) -> Result<Self> {
        let n = checked_len(width, height, 3)?;
        let data = rgb.iter().copied().cycle().take(n).collect();
        Ok(RgbImage { width, height, data })
    }

    /// Converts tightly packed RGBA8 bytes; alpha is dropped (not composited), as PIL's
    /// `convert("RGB")` does.
    pub fn from_rgba(width: u32, height: u32, data: &[u8]) -> Result<Self> {
        Self::from_packed(width, height, PixelFormat::Rgba8, data)
    }

    /// Converts tightly packed BGR8 bytes (OpenCV / ROS `bgr8` order).
    pub fn from_bgr(width: u32, height: u32, data: &[u8]) -> Result<Self> {
        Self::from_packed(width, height, PixelFormat::Bgr8, data)
    }

    /// Converts tightly packed bytes of any [`PixelFormat`]; `data.len()` must be exactly
    /// `width * height * bytes_per_pixel`.
    pub fn from_packed(width: u32, height: u32, format: PixelFormat, data: &[u8]) -> Result<Self> {
        let want = checked_len(width, height, format.bytes_per_pixel())?;
        if data.len() != want {
            return Err(Error::Image(format!(
                "{format:?} image {width}x{height} needs {want} bytes, got {}",
                data.len()
            )));
        }
        Self::from_raw(width, height, format, width as usize * format.bytes_per_pixel(), data)
    }

    /// Converts a frame whose rows are `stride` bytes apart (ROS `step`; rows may carry padding).
    /// Needs `stride >= width * bpp` and `data.len() >= stride * (height - 1) + width * bpp`.
    pub fn from_raw(width: u32, height: u32, format: PixelFormat, stride: usize, data: &[u8]) -> Result<Self> {
        let bpp = format.bytes_per_pixel();
        let row = checked_len(width, 1, bpp)?;
        let out_len = checked_len(width, height, 3)?;
        if stride < row {
            return Err(Error::Image(format!(
                "{format:?} image {width}x{height}: row stride {stride} is shorter than a row ({row} bytes)"
            )));
        }
        let need = stride
            .checked_mul(height as usize - 1)
            .and_then(|n| n.checked_add(row))
            .ok_or_else(|| Error::Image(format!("image {width}x{height} with stride {stride} overflows usize")))?;
        if data.len() < need {
            return Err(Error::Image(format!(
                "{format:?} image {width}x{height} with stride {stride} needs at least {need} bytes, got {}",
                data.len()
            )));
        }
        let mut out = Vec::with_capacity(out_len);
        for y in 0..height as usize {
            let src = &data[y * stride..y * stride + row];
            match format {
                PixelFormat::Rgb8 => out.extend_from_slice(src),
                PixelFormat::Bgr8 => src.chunks_exact(3).for_each(|p| out.extend_from_slice(&[p[2], p[1], p[0]])),
                PixelFormat::Rgba8 => src.chunks_exact(4).for_each(|p| out.extend_from_slice(&p[..3])),
                PixelFormat::Bgra8 => src.chunks_exact(4).for_each(|p| out.extend_from_slice(&[p[2], p[1], p[0]])),
                PixelFormat::Mono8 => src.iter().for_each(|&g| out.extend_from_slice(&[g, g, g])),
            }
        }
        Ok(RgbImage { width, height, data: out })
    }

    /// Decodes a PNG or JPEG file (format guessed from the content) and converts it to RGB8 (alpha
    /// dropped, 16-bit scaled down by the `image` crate). Errors name the file.
    ///
    /// Note: the `image` crate's JPEG decoder differs from PIL's libjpeg-turbo by a few levels; use
    /// PNG or raw frames for golden tests.
    pub fn open(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let reader = image::ImageReader::open(path)
            .map_err(|e| Error::io(path, e))?
            .with_guessed_format()
            .map_err(|e| Error::io(path, e))?;
        let decoded =
            reader.decode().map_err(|e| Error::Image(format!("{}: cannot decode image: {e}", path.display())))?;
        let rgb = decoded.to_rgb8();
        let (width, height) = rgb.dimensions();
        RgbImage::new(width, height, rgb.into_raw()).map_err(|e| Error::Image(format!("{}: {e}", path.display())))
    }

    /// Writes the image as a PNG file (for dumping golden / debug images).
    pub fn save_png(&self, path: impl AsRef<Path>) -> Result<()> {
        let path = path.as_ref();
        image::save_buffer_with_format(
            path,
            &self.data,
            self.width,
            self.height,
            image::ExtendedColorType::Rgb8,
            image::ImageFormat::Png,
        )
        .map_err(|e| Error::Image(format!("{}: cannot write PNG: {e}", path.display())))
    }

    /// The pixel at column `x`, row `y` (panics when out of range, like slice indexing).
    pub fn pixel(&self, x: u32, y: u32) -> [u8; 3] {
        let i = (y as usize * self.width as usize + x as usize) * 3;
        [self.data[i], self.data[i + 1], self.data[i + 2]]
    }

    /// `(width, height)`.
    pub fn dimensions(&self) -> (u32, u32) {
        (self.width, self.height)
    }
}

#[cfg(test)]
pub(crate) mod test_util {
    use super::RgbImage;

    pub use crate::rng::Rng;

    /// A random test image: uniform noise, a smooth field plus noise, or hard 0/255 structures (which
    /// drive the bicubic overshoot into the clamps), chosen at random.
    pub fn random_image(rng: &mut Rng, w: u32, h: u32) -> RgbImage {
        let kind = rng.range(0, 2);
        let mut data = Vec::with_capacity((w * h * 3) as usize);
        let (fx, fy, ph) = (rng.unit() * 0.3, rng.unit() * 0.3, rng.unit() * 6.0);
        for y in 0..h {
            for x in 0..w {
                for c in 0..3u32 {
                    let v = match kind {
                        0 => rng.byte(),
                        1 => {
                            let s = ((x as f64 * fx + y as f64 * fy + ph + c as f64).sin() * 0.5 + 0.5) * 230.0;
                            (s + rng.unit() * 25.0) as u8
                        }
                        _ => {
                            if rng.range(0, 9) == 0 {
                                rng.byte()
                            } else if ((x / 3) + (y / 2) + c) % 2 == 0 {
                                255
                            } else {
                                0
                            }
                        }
                    };
                    data.push(v);
                }
            }
        }
        RgbImage { width: w, height: h, data }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn image_new_validates() {
        assert!(RgbImage::new(2, 2, vec![0; 12]).is_ok());
        let e = RgbImage::new(2, 2, vec![0; 11]).unwrap_err().to_string();
        assert!(e.contains("12") && e.contains("11"), "{e}");
        assert!(RgbImage::new(0, 2, vec![]).unwrap_err().to_string().contains("> 0"));
        assert!(RgbImage::new(2, 0, vec![]).is_err());
        assert!(RgbImage::new(u32::MAX, u32::MAX, vec![]).is_err());
    }

    #[test]
    fn image_conversions() {
        // 2x1: a red-ish and a blue-ish pixel.
        let rgba = [10u8, 20, 30, 255, 40, 50, 60, 0];
        let im = RgbImage::from_rgba(2, 1, &rgba).unwrap();
        assert_eq!(im.data, vec![10, 20, 30, 40, 50, 60]);
        let bgr = [30u8, 20, 10, 60, 50, 40];
        let im2 = RgbImage::from_bgr(2, 1, &bgr).unwrap();
        assert_eq!(im2, im);
        let bgra = [30u8, 20, 10, 1, 60, 50, 40, 2];
        assert_eq!(RgbImage::from_packed(2, 1, PixelFormat::Bgra8, &bgra).unwrap(), im);
        assert_eq!(RgbImage::from_packed(2, 1, PixelFormat::Mono8, &[7, 9]).unwrap().data, vec![7, 7, 7, 9, 9, 9]);
        assert!(RgbImage::from_rgba(2, 1, &rgba[..7]).is_err());
        assert!(RgbImage::from_bgr(2, 1, &rgba).is_err());

        // Strided rows (ROS `step` with padding): 2x2 bgr8, step 8.
        let strided = [3u8, 2, 1, 6, 5, 4, 99, 99, 9, 8, 7, 12, 11, 10, 99, 99];
        let im3 = RgbImage::from_raw(2, 2, PixelFormat::Bgr8, 8, &strided).unwrap();
        assert_eq!(im3.data, vec![1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12]);
        assert_eq!(im3.pixel(1, 1), [10, 11, 12]);
        // The last row's padding may be absent.
        assert!(RgbImage::from_raw(2, 2, PixelFormat::Bgr8, 8, &strided[..14]).is_ok());
        assert!(RgbImage::from_raw(2, 2, PixelFormat::Bgr8, 8, &strided[..13]).is_err());
        assert!(RgbImage::from_raw(2, 2, PixelFormat::Bgr8, 5, &strided).is_err());
        assert_eq!(PixelFormat::from_ros_encoding("bgr8"), Some(PixelFormat::Bgr8));
        assert_eq!(PixelFormat::from_ros_encoding("yuv422"), None);
    }

    #[test]
    fn image_png_round_trip_and_open_errors() {
        let dir = tempfile::tempdir().unwrap();
        let mut rng = test_util::Rng::from_env_or_time("image_png_round_trip");
        let im = test_util::random_image(&mut rng, 13, 7);
        let p = dir.path().join("x.png");
        im.save_png(&p).unwrap();
        assert_eq!(RgbImage::open(&p).unwrap(), im);

        let missing = dir.path().join("nope.png");
        let e = RgbImage::open(&missing).unwrap_err().to_string();
        assert!(e.contains("nope.png"), "{e}");

        let bad = dir.path().join("garbage.png");
        std::fs::write(&bad, b"definitely not an image").unwrap();
        let e = RgbImage::open(&bad).unwrap_err().to_string();
        assert!(e.contains("garbage.png"), "{e}");
    }
}
