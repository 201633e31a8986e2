//! # vla-capi: the C API for robot controllers
//!
//! `capi/include/vla.h` is the header. Four calls:
//!
//! ```c
//! vla_policy* p = NULL;
//! if (vla_policy_load("models/openvla-7b", "cpu", NULL, &p) != VLA_OK) { puts(vla_last_error()); }
//! vla_action a;
//! if (vla_policy_predict(p, rgb, 224, 224, 0, VLA_ENCODING_RGB8, "pick up the cup", &a) == VLA_OK) { ... }
//! vla_policy_free(p);
//! ```
//!
//! Rules every entry point follows:
//! - errors are a [`vla_status`] code plus a message for [`vla_last_error`] (thread-local, UTF-8,
//!   NUL-terminated, never NULL; `""` after a call that succeeded);
//! - every pointer argument is checked for NULL (`VLA_ERR_NULL_POINTER`);
//! - no panic crosses the boundary: each body runs under `catch_unwind` and a panic becomes
//!   `VLA_ERR_PANIC` (the policy stays usable: its buffers are rewritten by every prediction);
//! - a `vla_policy` may be shared between threads: predictions on it are serialised by a lock.
//!
//! Built as `cdylib` (`libvla_capi.so`) and `staticlib` (`libvla_capi.a`; link it with
//! `-lpthread -ldl -lm -lrt`, or see `cargo rustc -p vla-capi -- --print native-static-libs`).
#![allow(non_camel_case_types)]

use std::cell::RefCell;
use std::ffi::{c_char, c_int, CStr, CString};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::{Mutex, MutexGuard};

use vla_runtime::image::{PixelFormat, RgbImage};
use vla_runtime::{Device, Error, Policy, PolicyOptions};

/// Number of action dimensions in [`vla_action`].
pub const VLA_ACTION_DIM: usize = 7;
/// Largest accepted width or height (a sanity bound on the declared size of the caller's buffer).
pub const VLA_MAX_SIDE: u32 = 32768;

/// Status codes (`vla_status` in the header).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum vla_status {
    VLA_OK = 0,
    VLA_ERR_NULL_POINTER = 1,
    /// A string that is not UTF-8, an unknown device name.
    VLA_ERR_INVALID_ARGUMENT = 2,
    /// The encoding is not one of `vla_encoding`.
    VLA_ERR_BAD_ENCODING = 3,
    /// Zero or too large width/height, row stride shorter than a row.
    VLA_ERR_IMAGE = 4,
    /// Empty or too long instruction.
    VLA_ERR_INSTRUCTION = 5,
    /// The model directory could not be loaded (missing or invalid files, unknown unnorm key).
    VLA_ERR_LOAD = 6,
    /// The prediction itself failed.
    VLA_ERR_INFERENCE = 7,
    /// A panic was caught at the boundary (a bug: please report it with the message).
    VLA_ERR_PANIC = 8,
}

/// Pixel layouts (`vla_encoding` in the header; the same codes as the iceoryx2 service's).
pub const VLA_ENCODING_RGB8: c_int = 1;
pub const VLA_ENCODING_BGR8: c_int = 2;
pub const VLA_ENCODING_RGBA8: c_int = 3;
pub const VLA_ENCODING_BGRA8: c_int = 4;
pub const VLA_ENCODING_MONO8: c_int = 5;

/// One action: `[dx, dy, dz, droll, dpitch, dyaw, gripper]` and the generated token ids.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct vla_action {
    pub values: [f32; VLA_ACTION_DIM],
    pub tokens: [u32; VLA_ACTION_DIM],
}

/// Opaque handle (`vla_policy` in the header).
pub struct vla_policy {
    inner: Mutex<Policy>,
}

thread_local! {
    static LAST_ERROR: RefCell<CString> = RefCell::new(CString::default());
}

fn set_last_error(msg: &str) {
    // Interior NULs would cut the message: replace them.
    let c = CString::new(msg.replace('\0', "\\0")).unwrap_or_default();
    LAST_ERROR.with(|e| *e.borrow_mut() = c);
}

type Failure = (vla_status, String);

/// Runs an entry point's body: clears the last error, catches panics, records failures.
fn guard(body: impl FnOnce() -> Result<(), Failure>) -> c_int {
    set_last_error("");
    let status = match catch_unwind(AssertUnwindSafe(body)) {
        Ok(Ok(())) => vla_status::VLA_OK,
        Ok(Err((status, msg))) => {
            set_last_error(&msg);
            status
        }
        Err(panic) => {
            let what = panic
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| panic.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "non-string panic payload".into());
            set_last_error(&format!("internal error (panic caught at the C boundary): {what}"));
            vla_status::VLA_ERR_PANIC
        }
    };
    status as c_int
}

fn null(what: &str) -> Failure {
    (vla_status::VLA_ERR_NULL_POINTER, format!("{what} is NULL"))
}

/// A NUL-terminated UTF-8 argument.
///
/// # Safety
/// `p` must be NULL or point to a NUL-terminated string.
unsafe fn str_arg<'a>(p: *const c_char, what: &str) -> Result<&'a str, Failure> {
    if p.is_null() {
        return Err(null(what));
    }
    CStr::from_ptr(p).to_str().map_err(|e| (vla_status::VLA_ERR_INVALID_ARGUMENT, format!("{what} is not UTF-8: {e}")))
}

fn pixel_format(code: c_int) -> Option<PixelFormat> {
    Some(match code {
        VLA_ENCODING_RGB8 => PixelFormat::Rgb8,
        VLA_ENCODING_BGR8 => PixelFormat::Bgr8,
        VLA_ENCODING_RGBA8 => PixelFormat::Rgba8,
        VLA_ENCODING_BGRA8 => PixelFormat::Bgra8,
        VLA_ENCODING_MONO8 => PixelFormat::Mono8,
        _ => return None,
    })
}

/// `vla_policy_load_with_flags` flag: OpenVLA's LIBERO eval conventions (the image transform, with
/// the JPEG round trip when built with feature `jpeg`, and the ±1 gripper).
pub const VLA_LOAD_LIBERO: u32 = 1;
const KNOWN_LOAD_FLAGS: u32 = VLA_LOAD_LIBERO;

/// Loads a model directory. `device`: `"cpu"`, `"cuda"`, `"cuda:N"` (NULL means `"cpu"`);
/// `unnorm_key_or_null`: the dataset statistics to un-normalize with (NULL: the model's only one).
///
/// # Safety
/// String arguments must be NULL or NUL-terminated; `out` must be NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn vla_policy_load(
    model_dir: *const c_char,
    device: *const c_char,
    unnorm_key_or_null: *const c_char,
    out: *mut *mut vla_policy,
) -> c_int {
    vla_policy_load_with_flags(model_dir, device, unnorm_key_or_null, 0, out)
}

/// [`vla_policy_load`] with `flags`: 0 or [`VLA_LOAD_LIBERO`]; an unknown bit is an invalid argument.
///
/// # Safety
/// As [`vla_policy_load`].
#[no_mangle]
pub unsafe extern "C" fn vla_policy_load_with_flags(
    model_dir: *const c_char,
    device: *const c_char,
    unnorm_key_or_null: *const c_char,
    flags: u32,
    out: *mut *mut vla_policy,
) -> c_int {
    guard(|| {
        if out.is_null() {
            return Err(null("out (vla_policy**)"));
        }
        *out = std::ptr::null_mut();
        if flags & !KNOWN_LOAD_FLAGS != 0 {
            return Err((
                vla_status::VLA_ERR_INVALID_ARGUMENT,
                format!("flags {flags:#x}: unknown bits {:#x} (known: VLA_LOAD_LIBERO = 1)", flags & !KNOWN_LOAD_FLAGS),
            ));
        }
        let dir = str_arg(model_dir, "model_dir")?;
        let device: Device = if device.is_null() {
            Device::Cpu
        } else {
            str_arg(device, "device")?
                .parse()
                .map_err(|e: Error| (vla_status::VLA_ERR_INVALID_ARGUMENT, e.to_string()))?
        };
        let unnorm_key = if unnorm_key_or_null.is_null() {
            None
        } else {
            Some(str_arg(unnorm_key_or_null, "unnorm_key")?.to_string())
        };
        let options = PolicyOptions { unnorm_key, ..PolicyOptions::default() }.libero(flags & VLA_LOAD_LIBERO != 0);
        let policy = Policy::load_with(dir, device, options).map_err(|e| (vla_status::VLA_ERR_LOAD, e.to_string()))?;
        *out = Box::into_raw(Box::new(vla_policy { inner: Mutex::new(policy) }));
        Ok(())
    })
}

/// The instruction argument: NULL is a null pointer, anything else that is not UTF-8 a bad
/// instruction.
///
/// # Safety
/// `p` NULL or NUL-terminated.
unsafe fn instruction_arg<'a>(p: *const c_char) -> Result<&'a str, Failure> {
    str_arg(p, "instruction").map_err(|(s, m)| {
        (if s == vla_status::VLA_ERR_INVALID_ARGUMENT { vla_status::VLA_ERR_INSTRUCTION } else { s }, m)
    })
}

/// The policy behind a handle; a panic in an earlier call does not lock it out.
///
/// # Safety
/// `policy` non-NULL, from [`vla_policy_load`] and not yet freed.
unsafe fn lock<'a>(policy: *mut vla_policy) -> MutexGuard<'a, Policy> {
    (*policy).inner.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// Predicts one action. `rgb` holds `height` rows of `width` pixels in `encoding`, rows `stride`
/// bytes apart (0: tightly packed); the buffer must hold at least `stride * (height - 1) +
/// width * bytes_per_pixel` bytes. `instruction` is UTF-8. On failure `*out` is zeroed.
///
/// # Safety
/// Pointers must be NULL or valid: `rgb` for the size above, `instruction` NUL-terminated, `out`
/// writable, `policy` from [`vla_policy_load`] and not yet freed.
#[no_mangle]
#[allow(clippy::too_many_arguments)]
pub unsafe extern "C" fn vla_policy_predict(
    policy: *mut vla_policy,
    rgb: *const u8,
    width: u32,
    height: u32,
    stride: u32,
    encoding: c_int,
    instruction: *const c_char,
    out: *mut vla_action,
) -> c_int {
    guard(|| {
        if out.is_null() {
            return Err(null("out (vla_action*)"));
        }
        *out = vla_action { values: [0.0; VLA_ACTION_DIM], tokens: [0; VLA_ACTION_DIM] };
        if policy.is_null() {
            return Err(null("policy"));
        }
        if rgb.is_null() {
            return Err(null("rgb"));
        }
        let instruction = instruction_arg(instruction)?;
        let format = pixel_format(encoding).ok_or_else(|| {
            (
                vla_status::VLA_ERR_BAD_ENCODING,
                format!("encoding {encoding} is not one of 1 rgb8, 2 bgr8, 3 rgba8, 4 bgra8, 5 mono8"),
            )
        })?;
        let image_err = |m: String| (vla_status::VLA_ERR_IMAGE, m);
        if width == 0 || height == 0 {
            return Err(image_err(format!("image size {width}x{height}: width and height must be > 0")));
        }
        if width > VLA_MAX_SIDE || height > VLA_MAX_SIDE {
            return Err(image_err(format!("image size {width}x{height}: each side must be at most {VLA_MAX_SIDE}")));
        }
        let row = width as usize * format.bytes_per_pixel();
        let stride = if stride == 0 { row } else { stride as usize };
        if stride < row {
            return Err(image_err(format!(
                "row stride {stride} is shorter than a row of {width} {format:?} pixels ({row} bytes)"
            )));
        }
        let len = stride * (height as usize - 1) + row;
        let data = std::slice::from_raw_parts(rgb, len);
        let image = RgbImage::from_raw(width, height, format, stride, data).map_err(|e| image_err(e.to_string()))?;
        let mut policy = lock(policy);
        let action = policy.predict(&image, instruction).map_err(|e| match e {
            Error::Image(_) => (vla_status::VLA_ERR_IMAGE, e.to_string()),
            Error::Input(_) => (vla_status::VLA_ERR_INSTRUCTION, e.to_string()),
            _ => (vla_status::VLA_ERR_INFERENCE, e.to_string()),
        })?;
        if action.values.len() != VLA_ACTION_DIM || action.tokens.len() != VLA_ACTION_DIM {
            return Err((
                vla_status::VLA_ERR_INFERENCE,
                format!("the model predicts {}-D actions; vla_action holds {VLA_ACTION_DIM}", action.values.len()),
            ));
        }
        let mut a = vla_action { values: [0.0; VLA_ACTION_DIM], tokens: [0; VLA_ACTION_DIM] };
        for i in 0..VLA_ACTION_DIM {
            a.values[i] = action.values[i] as f32;
            a.tokens[i] = action.tokens[i];
        }
        *out = a;
        Ok(())
    })
}

/// Runs two actions on a gray frame with `instruction` (kernels compiled, GEMM tiles tuned, on
/// CUDA the action graph recorded for this prompt length), so that a control loop's first frame
/// runs at full speed. `ms_out_or_null`, if not NULL, receives the warm-up's wall time in ms.
///
/// # Safety
/// `policy` from [`vla_policy_load`] and not yet freed, `instruction` NUL-terminated,
/// `ms_out_or_null` NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn vla_policy_warm_up(
    policy: *mut vla_policy,
    instruction: *const c_char,
    ms_out_or_null: *mut f64,
) -> c_int {
    guard(|| {
        if !ms_out_or_null.is_null() {
            *ms_out_or_null = 0.0;
        }
        if policy.is_null() {
            return Err(null("policy"));
        }
        let instruction = instruction_arg(instruction)?;
        let mut policy = lock(policy);
        let took = policy.warm_up(instruction).map_err(|e| match e {
            Error::Input(_) => (vla_status::VLA_ERR_INSTRUCTION, e.to_string()),
            _ => (vla_status::VLA_ERR_INFERENCE, e.to_string()),
        })?;
        if !ms_out_or_null.is_null() {
            *ms_out_or_null = took.as_secs_f64() * 1e3;
        }
        Ok(())
    })
}

/// Frees a policy; NULL is a no-op.
///
/// # Safety
/// `policy` must be NULL or from [`vla_policy_load`], and not used again.
#[no_mangle]
pub unsafe extern "C" fn vla_policy_free(policy: *mut vla_policy) {
    let _ = guard(|| {
        if !policy.is_null() {
            drop(Box::from_raw(policy));
        }
        Ok(())
    });
}

/// The message of the last failed call on this thread (`""` if the last call succeeded). Valid
/// until the next `vla_*` call on the same thread; never NULL.
#[no_mangle]
pub extern "C" fn vla_last_error() -> *const c_char {
    // A static empty string if the thread-local is gone (thread teardown).
    static EMPTY: &[u8; 1] = b"\0";
    LAST_ERROR.try_with(|e| e.borrow().as_ptr()).unwrap_or(EMPTY.as_ptr() as *const c_char)
}

/// A static name for a status code (`"VLA_OK"`, `"VLA_ERR_IMAGE"`, ...; `"VLA_UNKNOWN"` otherwise).
#[no_mangle]
pub extern "C" fn vla_status_name(status: c_int) -> *const c_char {
    let s: &'static [u8] = match status {
        0 => b"VLA_OK\0",
        1 => b"VLA_ERR_NULL_POINTER\0",
        2 => b"VLA_ERR_INVALID_ARGUMENT\0",
        3 => b"VLA_ERR_BAD_ENCODING\0",
        4 => b"VLA_ERR_IMAGE\0",
        5 => b"VLA_ERR_INSTRUCTION\0",
        6 => b"VLA_ERR_LOAD\0",
        7 => b"VLA_ERR_INFERENCE\0",
        8 => b"VLA_ERR_PANIC\0",
        _ => b"VLA_UNKNOWN\0",
    };
    s.as_ptr() as *const c_char
}

/// The library version (`"0.1.0"`), static.
#[no_mangle]
pub extern "C" fn vla_version() -> *const c_char {
    concat!(env!("CARGO_PKG_VERSION"), "\0").as_ptr() as *const c_char
}

#[cfg(test)]
mod tests {
    use super::*;

    fn last() -> String {
        unsafe { CStr::from_ptr(vla_last_error()) }.to_string_lossy().into_owned()
    }

    #[test]
    fn panics_do_not_cross_and_become_a_status() {
        let rc = guard(|| panic!("boom {}", 42));
        assert_eq!(rc, vla_status::VLA_ERR_PANIC as c_int);
        assert!(last().contains("boom 42"), "{}", last());
        let rc = guard(|| Ok(()));
        assert_eq!(rc, 0);
        assert_eq!(last(), "");
    }

    #[test]
    fn null_pointers_are_refused() {
        unsafe {
            assert_eq!(vla_policy_load(std::ptr::null(), std::ptr::null(), std::ptr::null(), std::ptr::null_mut()), 1);
            let mut p = std::ptr::null_mut();
            assert_eq!(vla_policy_load(std::ptr::null(), std::ptr::null(), std::ptr::null(), &mut p), 1);
            assert!(last().contains("model_dir"), "{}", last());
            let mut a = vla_action { values: [1.0; 7], tokens: [1; 7] };
            let px = [0u8; 12];
            assert_eq!(vla_policy_predict(std::ptr::null_mut(), px.as_ptr(), 2, 2, 0, 1, c"x".as_ptr(), &mut a), 1);
            assert_eq!(a.values, [0.0; 7]);
            vla_policy_free(std::ptr::null_mut());
        }
        let names: Vec<_> =
            (0..10).map(|c| unsafe { CStr::from_ptr(vla_status_name(c)) }.to_str().unwrap().to_string()).collect();
        assert_eq!(names[0], "VLA_OK");
        assert_eq!(names[8], "VLA_ERR_PANIC");
        assert_eq!(names[9], "VLA_UNKNOWN");
    }

    /// The header's enums and sizes are the ones this file implements.
    #[test]
    fn header_matches() {
        let h = include_str!("../include/vla.h");
        let flat: String = h.split_whitespace().collect::<Vec<_>>().join(" ");
        for code in 0..=8 {
            let name = unsafe { CStr::from_ptr(vla_status_name(code)) }.to_str().unwrap();
            assert!(flat.contains(&format!("{name} = {code}")), "vla.h lacks `{name} = {code}`");
        }
        for (name, v) in [
            ("VLA_ENCODING_RGB8", VLA_ENCODING_RGB8),
            ("VLA_ENCODING_BGR8", VLA_ENCODING_BGR8),
            ("VLA_ENCODING_RGBA8", VLA_ENCODING_RGBA8),
            ("VLA_ENCODING_BGRA8", VLA_ENCODING_BGRA8),
            ("VLA_ENCODING_MONO8", VLA_ENCODING_MONO8),
        ] {
            assert!(flat.contains(&format!("{name} = {v}")), "vla.h lacks `{name} = {v}`");
        }
        assert!(flat.contains(&format!("#define VLA_ACTION_DIM {VLA_ACTION_DIM}")));
        assert!(flat.contains(&format!("#define VLA_MAX_SIDE {VLA_MAX_SIDE}")));
        assert_eq!(std::mem::size_of::<vla_action>(), 56);
        assert_eq!(std::mem::size_of::<vla_status>(), std::mem::size_of::<c_int>());
    }

    #[test]
    fn messages_with_nul_survive() {
        set_last_error("a\0b");
        assert_eq!(last(), "a\\0b");
    }
}
