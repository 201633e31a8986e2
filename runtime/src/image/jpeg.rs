//! The JPEG round trip of OpenVLA's LIBERO eval script (`tf.image.encode_jpeg` with its defaults,
//! then `tf.io.decode_image`), through the system's libjpeg-turbo (TurboJPEG API; Debian/Ubuntu
//! package `libturbojpeg0-dev` to build, `libturbojpeg0` to run). Cargo feature `jpeg`.
//!
//! TF's settings, and the TurboJPEG flags that give them:
//! * encode: quality 95, 4:2:0 chroma subsampling, baseline, libjpeg's default ISLOW forward DCT.
//!   TurboJPEG picks the fast DCT unless told otherwise, hence `TJFLAG_ACCURATEDCT`;
//! * decode: `decode_image` uses the fast integer IDCT (IFAST) with fancy upsampling, hence
//!   `TJFLAG_FASTDCT`.
//!
//! With libjpeg-turbo 2.1.5 these reproduce tensorflow-cpu 2.15.0's round trip bit for bit
//! (`image_libero_tf_parity`); the compressed bytes differ only in the JFIF header (TF writes a
//! density of 300 dpi), which no decoder reads into pixels.

use std::ffi::{c_char, c_int, c_ulong, c_void, CStr};

use super::RgbImage;
use crate::error::{Error, Result};

/// `tf.image.encode_jpeg`'s default quality.
pub const TF_JPEG_QUALITY: i32 = 95;

type TjHandle = *mut c_void;

const TJPF_RGB: c_int = 0;
const TJSAMP_420: c_int = 2;
const TJFLAG_FASTDCT: c_int = 2048;
const TJFLAG_ACCURATEDCT: c_int = 4096;

#[link(name = "turbojpeg")]
extern "C" {
    fn tjInitCompress() -> TjHandle;
    fn tjInitDecompress() -> TjHandle;
    fn tjDestroy(handle: TjHandle) -> c_int;
    #[allow(clippy::too_many_arguments)]
    fn tjCompress2(
        handle: TjHandle,
        src: *const u8,
        width: c_int,
        pitch: c_int,
        height: c_int,
        pixel_format: c_int,
        jpeg_buf: *mut *mut u8,
        jpeg_size: *mut c_ulong,
        subsamp: c_int,
        quality: c_int,
        flags: c_int,
    ) -> c_int;
    fn tjDecompressHeader3(
        handle: TjHandle,
        jpeg_buf: *const u8,
        jpeg_size: c_ulong,
        width: *mut c_int,
        height: *mut c_int,
        subsamp: *mut c_int,
        colorspace: *mut c_int,
    ) -> c_int;
    #[allow(clippy::too_many_arguments)]
    fn tjDecompress2(
        handle: TjHandle,
        jpeg_buf: *const u8,
        jpeg_size: c_ulong,
        dst: *mut u8,
        width: c_int,
        pitch: c_int,
        height: c_int,
        pixel_format: c_int,
        flags: c_int,
    ) -> c_int;
    fn tjFree(buf: *mut u8);
    fn tjGetErrorStr2(handle: TjHandle) -> *mut c_char;
}

/// A TurboJPEG instance, destroyed on drop.
struct Handle(TjHandle);

impl Handle {
    fn new(init: unsafe extern "C" fn() -> TjHandle, what: &str) -> Result<Self> {
        // SAFETY: the init functions take no arguments and return null on failure.
        let h = unsafe { init() };
        if h.is_null() {
            return Err(Error::Image(format!("libturbojpeg: cannot create a {what} instance")));
        }
        Ok(Handle(h))
    }

    /// The error of the last call on this instance.
    fn error(&self, call: &str) -> Error {
        // SAFETY: the handle is live; the library returns a NUL-terminated string it owns.
        let msg = unsafe {
            let p = tjGetErrorStr2(self.0);
            if p.is_null() {
                "unknown error".into()
            } else {
                CStr::from_ptr(p).to_string_lossy().into_owned()
            }
        };
        Error::Image(format!("libturbojpeg {call}: {msg}"))
    }
}

impl Drop for Handle {
    fn drop(&mut self) {
        // SAFETY: created by tjInit*, destroyed once.
        unsafe { tjDestroy(self.0) };
    }
}

/// Compressed bytes owned by libturbojpeg, freed on drop.
struct JpegBuf {
    ptr: *mut u8,
    len: usize,
}

impl Drop for JpegBuf {
    fn drop(&mut self) {
        if !self.ptr.is_null() {
            // SAFETY: allocated by tjCompress2 (tjAlloc), freed once.
            unsafe { tjFree(self.ptr) };
        }
    }
}

fn dims(img: &RgbImage) -> Result<(c_int, c_int)> {
    let w = c_int::try_from(img.width).ok().filter(|&w| (1..=65_535).contains(&w));
    let h = c_int::try_from(img.height).ok().filter(|&h| (1..=65_535).contains(&h));
    match (w, h) {
        (Some(w), Some(h)) if img.data.len() == img.width as usize * img.height as usize * 3 => Ok((w, h)),
        _ => Err(Error::Image(format!(
            "JPEG round trip: a {}x{} image with {} bytes is not a JPEG-sized RGB image",
            img.width,
            img.height,
            img.data.len()
        ))),
    }
}

/// Encodes with `tf.image.encode_jpeg`'s defaults and decodes as `tf.io.decode_image` does.
pub fn tf_jpeg_round_trip(img: &RgbImage) -> Result<RgbImage> {
    let (w, h) = dims(img)?;
    let enc = Handle::new(tjInitCompress, "compressor")?;
    let mut buf = JpegBuf { ptr: std::ptr::null_mut(), len: 0 };
    let mut size: c_ulong = 0;
    // SAFETY: `img.data` holds w*h*3 bytes (checked by `dims`); the library allocates `buf.ptr`.
    let rc = unsafe {
        tjCompress2(
            enc.0,
            img.data.as_ptr(),
            w,
            0,
            h,
            TJPF_RGB,
            &mut buf.ptr,
            &mut size,
            TJSAMP_420,
            TF_JPEG_QUALITY,
            TJFLAG_ACCURATEDCT,
        )
    };
    if rc != 0 {
        return Err(enc.error("tjCompress2"));
    }
    buf.len = size as usize;

    let dec = Handle::new(tjInitDecompress, "decompressor")?;
    let (mut dw, mut dh, mut subsamp, mut colorspace) = (0, 0, 0, 0);
    // SAFETY: `buf` holds `buf.len` bytes written by tjCompress2.
    let rc = unsafe {
        tjDecompressHeader3(dec.0, buf.ptr, buf.len as c_ulong, &mut dw, &mut dh, &mut subsamp, &mut colorspace)
    };
    if rc != 0 {
        return Err(dec.error("tjDecompressHeader3"));
    }
    if (dw, dh) != (w, h) {
        return Err(Error::Image(format!("JPEG round trip: encoded {w}x{h}, the header says {dw}x{dh}")));
    }
    let mut data = vec![0u8; img.data.len()];
    // SAFETY: `data` holds w*h*3 bytes, the size of a w x h RGB image with a packed pitch.
    let rc = unsafe {
        tjDecompress2(dec.0, buf.ptr, buf.len as c_ulong, data.as_mut_ptr(), w, 0, h, TJPF_RGB, TJFLAG_FASTDCT)
    };
    if rc != 0 {
        return Err(dec.error("tjDecompress2"));
    }
    Ok(RgbImage { width: img.width, height: img.height, data })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::image::test_util::{random_image, Rng};

    /// A smooth image (JPEG keeps it close) with a little noise, as a camera frame would be.
    fn smooth_image(rng: &mut Rng, w: u32, h: u32) -> RgbImage {
        let mut data = Vec::with_capacity((w * h * 3) as usize);
        let phase = rng.uniform() * 6.0;
        for y in 0..h {
            for x in 0..w {
                for c in 0..3 {
                    let v = 127.0 + 100.0 * ((x as f32 * 0.03 + y as f32 * 0.02 + c as f32 + phase).sin());
                    data.push((v + rng.uniform() * 6.0 - 3.0).clamp(0.0, 255.0) as u8);
                }
            }
        }
        RgbImage { width: w, height: h, data }
    }

    #[test]
    fn image_jpeg_round_trip_is_close_and_lossy() {
        let mut rng = Rng::from_env_or_time("image_jpeg_round_trip");
        for (w, h) in [(256, 256), (rng.range(1, 40), rng.range(1, 40)), (17, 5)] {
            let img = smooth_image(&mut rng, w, h);
            let out = tf_jpeg_round_trip(&img).unwrap();
            assert_eq!((out.width, out.height, out.data.len()), (w, h, img.data.len()));
            let mean_abs: f64 = img.data.iter().zip(&out.data).map(|(&a, &b)| (a as f64 - b as f64).abs()).sum::<f64>()
                / img.data.len() as f64;
            // Quality 95 on a smooth image: a few levels on average, and not the identity (4:2:0).
            assert!(mean_abs < 6.0, "{w}x{h}: mean |diff| {mean_abs}");
            assert!(out.data != img.data, "{w}x{h}: the round trip changed nothing");
            // Deterministic: the same input gives the same output.
            assert_eq!(tf_jpeg_round_trip(&img).unwrap().data, out.data);
        }
        // Noise, the hardest input for JPEG, also comes back at its size.
        let noise = random_image(&mut rng, 64, 48);
        assert_eq!(tf_jpeg_round_trip(&noise).unwrap().data.len(), noise.data.len());
    }

    #[test]
    fn image_jpeg_rejects_bad_images() {
        for img in [
            RgbImage { width: 0, height: 4, data: vec![] },
            RgbImage { width: 70_000, height: 1, data: vec![0; 210_000] },
            RgbImage { width: 4, height: 4, data: vec![0; 47] },
        ] {
            let e = tf_jpeg_round_trip(&img).unwrap_err().to_string();
            assert!(e.contains("not a JPEG-sized RGB image"), "{e}");
        }
    }
}
