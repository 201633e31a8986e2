//! The wire types of the iceoryx2 service: fixed-layout `#[repr(C)]` structs that live in shared
//! memory, so any language that can lay out a C struct (Python `ctypes`, C, C++) can speak them.
//!
//! iceoryx2 matches a service's payload by **type name, size and alignment**, so a peer's mirror
//! must carry the same name ([`FRAME_TYPE_NAME`], [`ACTION_TYPE_NAME`]) and exactly this layout.
//! `serve/tests/peers/ipc/vla_ipc_types.py` is the Python mirror, checked by the interop test.
//!
//! | struct | size | align | used as |
//! |---|---|---|---|
//! | [`VlaFrame`] | 8 295 472 B | 8 | request (request-response) and frame (publish-subscribe) |
//! | [`VlaAction`] | 392 B | 8 | response (request-response) and action (publish-subscribe) |
//!
//! A frame declares its own lengths; the server never trusts them: every length is checked against
//! the image geometry and the fixed capacities ([`MAX_IMAGE_BYTES`], [`MAX_INSTRUCTION_BYTES`])
//! before a byte is read, and every violation is answered with an error [`Status`].

use std::fmt;

use iceoryx2::prelude::ZeroCopySend;
use vla_runtime::image::{PixelFormat, RgbImage};

/// `"VLA1"` little-endian: the first field a server checks (catches peers with another layout or
/// version of this protocol).
pub const FRAME_MAGIC: u32 = u32::from_le_bytes(*b"VLA1");
/// Largest image payload: 1920 × 1080 × 4 bytes (full-HD RGBA, or any frame with row padding that fits).
pub const MAX_IMAGE_BYTES: usize = 1920 * 1080 * 4;
/// Longest instruction a frame carries, in bytes of UTF-8.
pub const MAX_INSTRUCTION_BYTES: usize = 1024;
/// Length of the fixed message field of a response (UTF-8, truncated at a character boundary).
pub const MAX_MESSAGE_BYTES: usize = 256;
/// Action dimensions carried by a response (OpenVLA: Δxyz, Δrpy, gripper).
pub const ACTION_DIM: usize = 7;
/// iceoryx2 type name of [`VlaFrame`] (what a foreign peer must declare).
pub const FRAME_TYPE_NAME: &str = "VlaFrame";
/// iceoryx2 type name of [`VlaAction`].
pub const ACTION_TYPE_NAME: &str = "VlaAction";

/// Pixel layout codes of [`VlaFrame::encoding`] (the same numbers as the C API's `vla_encoding`).
pub mod encoding {
    pub const RGB8: u32 = 1;
    pub const BGR8: u32 = 2;
    pub const RGBA8: u32 = 3;
    pub const BGRA8: u32 = 4;
    pub const MONO8: u32 = 5;
}

/// The pixel format of an encoding code, if it is one.
pub fn pixel_format(code: u32) -> Option<PixelFormat> {
    Some(match code {
        encoding::RGB8 => PixelFormat::Rgb8,
        encoding::BGR8 => PixelFormat::Bgr8,
        encoding::RGBA8 => PixelFormat::Rgba8,
        encoding::BGRA8 => PixelFormat::Bgra8,
        encoding::MONO8 => PixelFormat::Mono8,
        _ => return None,
    })
}

/// The encoding code of a pixel format.
pub fn encoding_code(format: PixelFormat) -> u32 {
    match format {
        PixelFormat::Rgb8 => encoding::RGB8,
        PixelFormat::Bgr8 => encoding::BGR8,
        PixelFormat::Rgba8 => encoding::RGBA8,
        PixelFormat::Bgra8 => encoding::BGRA8,
        PixelFormat::Mono8 => encoding::MONO8,
    }
}

/// Status of a response. Everything but [`Status::Ok`] comes with zero action values.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum Status {
    Ok = 0,
    /// The encoding code is not one of [`encoding`].
    BadEncoding = 1,
    /// The declared byte length or the row stride does not fit the width, height and encoding.
    SizeMismatch = 2,
    /// Width or height is zero.
    EmptyImage = 3,
    /// The image needs more than [`MAX_IMAGE_BYTES`].
    ImageTooLarge = 4,
    /// The instruction is empty (or only white space).
    EmptyInstruction = 5,
    /// The declared instruction length is over [`MAX_INSTRUCTION_BYTES`].
    InstructionTooLong = 6,
    /// The instruction bytes are not UTF-8.
    BadInstruction = 7,
    /// The frame declares more image bytes than a frame can hold (`data_len > MAX_IMAGE_BYTES`).
    Truncated = 8,
    /// The frame does not start with [`FRAME_MAGIC`] (another protocol version or layout).
    BadMagic = 9,
    /// The policy returned an error.
    InferenceFailed = 10,
    /// Publish-subscribe watchdog: no frame arrived within the watchdog period; the action is zero.
    Stale = 11,
    /// The server caught a panic while handling the frame (it keeps serving).
    Internal = 12,
}

impl Status {
    pub fn from_code(code: u32) -> Option<Status> {
        use Status::*;
        Some(match code {
            0 => Ok,
            1 => BadEncoding,
            2 => SizeMismatch,
            3 => EmptyImage,
            4 => ImageTooLarge,
            5 => EmptyInstruction,
            6 => InstructionTooLong,
            7 => BadInstruction,
            8 => Truncated,
            9 => BadMagic,
            10 => InferenceFailed,
            11 => Stale,
            12 => Internal,
            _ => return None,
        })
    }

    pub fn code(self) -> u32 {
        self as u32
    }

    /// Lower-case name, as logged and as the Python peer prints it.
    pub fn name(self) -> &'static str {
        use Status::*;
        match self {
            Ok => "ok",
            BadEncoding => "bad_encoding",
            SizeMismatch => "size_mismatch",
            EmptyImage => "empty_image",
            ImageTooLarge => "image_too_large",
            EmptyInstruction => "empty_instruction",
            InstructionTooLong => "instruction_too_long",
            BadInstruction => "bad_instruction",
            Truncated => "truncated",
            BadMagic => "bad_magic",
            InferenceFailed => "inference_failed",
            Stale => "stale",
            Internal => "internal",
        }
    }
}

impl fmt::Display for Status {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// One camera frame plus the instruction: the request of the request-response service and the
/// sample of the frame stream. About 8.3 MB: never build one on the stack; loan it from iceoryx2
/// and write the fields in place (see [`super::client::write_frame`]).
#[derive(ZeroCopySend)]
#[type_name("VlaFrame")]
#[repr(C)]
pub struct VlaFrame {
    /// Chosen by the sender, echoed in [`VlaAction::request_id`].
    pub request_id: u64,
    /// Sender's time stamp (any clock; e.g. ns since the epoch), echoed in [`VlaAction::stamp_ns`].
    pub stamp_ns: u64,
    /// Must be [`FRAME_MAGIC`].
    pub magic: u32,
    pub width: u32,
    pub height: u32,
    /// One of [`encoding`].
    pub encoding: u32,
    /// Bytes from one row to the next; 0 means tightly packed (`width * bytes_per_pixel`).
    pub stride: u32,
    /// Number of valid bytes in `data`: between `stride * (height - 1) + row` and `stride * height`.
    pub data_len: u32,
    /// Number of valid bytes in `instruction`.
    pub instruction_len: u32,
    pub reserved: u32,
    /// UTF-8, not NUL-terminated.
    pub instruction: [u8; MAX_INSTRUCTION_BYTES],
    /// Rows top to bottom, `stride` bytes apart.
    pub data: [u8; MAX_IMAGE_BYTES],
}

impl fmt::Debug for VlaFrame {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("VlaFrame")
            .field("request_id", &self.request_id)
            .field("magic", &format_args!("{:#010x}", self.magic))
            .field("width", &self.width)
            .field("height", &self.height)
            .field("encoding", &self.encoding)
            .field("stride", &self.stride)
            .field("data_len", &self.data_len)
            .field("instruction_len", &self.instruction_len)
            .finish_non_exhaustive()
    }
}

/// The answer to one frame.
#[derive(ZeroCopySend, Clone, Copy)]
#[type_name("VlaAction")]
#[repr(C)]
pub struct VlaAction {
    /// The frame's `request_id` (0 for a watchdog [`Status::Stale`] action).
    pub request_id: u64,
    /// The frame's `stamp_ns`.
    pub stamp_ns: u64,
    /// Server-side sequence number, +1 for every response or published action of that service.
    pub seq: u64,
    /// Wall time of `Policy::predict` (preprocessing + model), ns; 0 when it was not called.
    pub inference_ns: u64,
    /// Wall time from taking the frame to writing this answer, ns (validation, conversion,
    /// inference).
    pub server_ns: u64,
    /// `[Δx, Δy, Δz, Δroll, Δpitch, Δyaw, gripper]`, exactly `Action::values`; zero unless `status == 0`.
    pub values: [f64; ACTION_DIM],
    /// The generated token ids; zero unless `status == 0`.
    pub tokens: [u32; ACTION_DIM],
    /// A [`Status`] code.
    pub status: u32,
    /// Number of valid entries in `values`/`tokens` (7 on success, 0 otherwise).
    pub action_dim: u32,
    /// Number of valid bytes in `message`.
    pub message_len: u32,
    /// UTF-8 error description (empty on success), not NUL-terminated.
    pub message: [u8; MAX_MESSAGE_BYTES],
}

impl fmt::Debug for VlaAction {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("VlaAction")
            .field("request_id", &self.request_id)
            .field("seq", &self.seq)
            .field("status", &self.status)
            .field("values", &self.values)
            .field("tokens", &self.tokens)
            .field("message", &self.message_str())
            .finish_non_exhaustive()
    }
}

impl VlaAction {
    /// An all-zero answer with a status and a message (what every failure and the watchdog send).
    pub fn failure(status: Status, message: &str) -> VlaAction {
        let mut a = VlaAction {
            request_id: 0,
            stamp_ns: 0,
            seq: 0,
            inference_ns: 0,
            server_ns: 0,
            values: [0.0; ACTION_DIM],
            tokens: [0; ACTION_DIM],
            status: status.code(),
            action_dim: 0,
            message_len: 0,
            message: [0; MAX_MESSAGE_BYTES],
        };
        a.set_message(message);
        a
    }

    /// A successful answer.
    pub fn ok(values: &[f64], tokens: &[u32]) -> VlaAction {
        let mut a = VlaAction::failure(Status::Ok, "");
        let n = values.len().min(ACTION_DIM);
        a.values[..n].copy_from_slice(&values[..n]);
        let m = tokens.len().min(ACTION_DIM);
        a.tokens[..m].copy_from_slice(&tokens[..m]);
        a.action_dim = n as u32;
        a
    }

    /// Stores `msg`, cut at a character boundary to fit [`MAX_MESSAGE_BYTES`].
    pub fn set_message(&mut self, msg: &str) {
        let mut n = msg.len().min(MAX_MESSAGE_BYTES);
        while !msg.is_char_boundary(n) {
            n -= 1;
        }
        self.message = [0; MAX_MESSAGE_BYTES];
        self.message[..n].copy_from_slice(&msg.as_bytes()[..n]);
        self.message_len = n as u32;
    }

    pub fn message_str(&self) -> &str {
        let n = (self.message_len as usize).min(MAX_MESSAGE_BYTES);
        std::str::from_utf8(&self.message[..n]).unwrap_or("<message is not UTF-8>")
    }

    pub fn status(&self) -> Option<Status> {
        Status::from_code(self.status)
    }
}

/// A frame rejected before inference: the status to answer with and why.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Rejection {
    pub status: Status,
    pub message: String,
}

fn reject<T>(status: Status, message: String) -> Result<T, Rejection> {
    Err(Rejection { status, message })
}

/// What a checked frame holds.
#[derive(Debug)]
pub struct DecodedFrame<'a> {
    pub image: RgbImage,
    pub instruction: &'a str,
}

/// Checks every declared field of a frame against its geometry and the fixed capacities, then
/// converts the image to RGB8. Reads only the declared bytes, and only after they were checked.
pub fn decode_frame(frame: &VlaFrame) -> Result<DecodedFrame<'_>, Rejection> {
    if frame.magic != FRAME_MAGIC {
        return reject(
            Status::BadMagic,
            format!(
                "frame magic {:#010x} is not {FRAME_MAGIC:#010x} (\"VLA1\"): another protocol version?",
                frame.magic
            ),
        );
    }
    let ilen = frame.instruction_len as usize;
    if ilen > MAX_INSTRUCTION_BYTES {
        return reject(
            Status::InstructionTooLong,
            format!("instruction_len {ilen} is over the limit of {MAX_INSTRUCTION_BYTES} bytes"),
        );
    }
    let dlen = frame.data_len as usize;
    if dlen > MAX_IMAGE_BYTES {
        return reject(
            Status::Truncated,
            format!("data_len {dlen} declares more bytes than a frame carries ({MAX_IMAGE_BYTES})"),
        );
    }
    let Some(format) = pixel_format(frame.encoding) else {
        return reject(
            Status::BadEncoding,
            format!("encoding code {} is not one of 1 rgb8, 2 bgr8, 3 rgba8, 4 bgra8, 5 mono8", frame.encoding),
        );
    };
    let (w, h) = (frame.width as u64, frame.height as u64);
    if w == 0 || h == 0 {
        return reject(Status::EmptyImage, format!("image size {w}x{h}: width and height must be > 0"));
    }
    let bpp = format.bytes_per_pixel() as u64;
    let row = w * bpp;
    // u64 holds w * bpp (< 2^35) but not always w * h * bpp: check the product.
    match row.checked_mul(h) {
        Some(n) if n <= MAX_IMAGE_BYTES as u64 => {}
        n => {
            let n = n.map_or_else(|| "more than 2^64".to_string(), |n| n.to_string());
            return reject(
                Status::ImageTooLarge,
                format!("{format:?} image {w}x{h} needs {n} bytes; the limit is {MAX_IMAGE_BYTES}"),
            );
        }
    }
    let stride = if frame.stride == 0 { row } else { frame.stride as u64 };
    if stride < row {
        return reject(
            Status::SizeMismatch,
            format!("row stride {stride} is shorter than a row of {format:?} {w}x{h} ({row} bytes)"),
        );
    }
    let need = stride * (h - 1) + row;
    let full = stride * h;
    if need > MAX_IMAGE_BYTES as u64 {
        return reject(
            Status::ImageTooLarge,
            format!("image {w}x{h} with stride {stride} needs {need} bytes; the limit is {MAX_IMAGE_BYTES}"),
        );
    }
    if (dlen as u64) < need || dlen as u64 > full {
        return reject(
            Status::SizeMismatch,
            format!(
                "data_len {dlen} does not fit {format:?} {w}x{h} with stride {stride} (expected {need}..={full} bytes)"
            ),
        );
    }
    let instruction = match std::str::from_utf8(&frame.instruction[..ilen]) {
        Ok(s) => s,
        Err(e) => return reject(Status::BadInstruction, format!("instruction is not UTF-8: {e}")),
    };
    if instruction.trim().is_empty() {
        return reject(Status::EmptyInstruction, "the instruction is empty".into());
    }
    let image = match RgbImage::from_raw(frame.width, frame.height, format, stride as usize, &frame.data[..dlen]) {
        Ok(img) => img,
        Err(e) => return reject(Status::SizeMismatch, e.to_string()),
    };
    Ok(DecodedFrame { image, instruction })
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::mem::{align_of, offset_of, size_of};

    /// The layout the Python and C mirrors are written against.
    #[test]
    fn layout_is_fixed() {
        assert_eq!(size_of::<VlaFrame>(), 8_295_472);
        assert_eq!(align_of::<VlaFrame>(), 8);
        assert_eq!(offset_of!(VlaFrame, magic), 16);
        assert_eq!(offset_of!(VlaFrame, instruction), 48);
        assert_eq!(offset_of!(VlaFrame, data), 48 + MAX_INSTRUCTION_BYTES);
        assert_eq!(size_of::<VlaAction>(), 392);
        assert_eq!(align_of::<VlaAction>(), 8);
        assert_eq!(offset_of!(VlaAction, values), 40);
        assert_eq!(offset_of!(VlaAction, tokens), 96);
        assert_eq!(offset_of!(VlaAction, status), 124);
        assert_eq!(offset_of!(VlaAction, message), 136);
        assert_eq!(unsafe { <VlaFrame as ZeroCopySend>::type_name() }, FRAME_TYPE_NAME);
        assert_eq!(unsafe { <VlaAction as ZeroCopySend>::type_name() }, ACTION_TYPE_NAME);
    }

    fn frame(w: u32, h: u32, enc: u32, stride: u32, data_len: u32, instr: &str) -> Box<VlaFrame> {
        // Heap-allocate zeroed: 8 MB is too large for a test thread's stack.
        let mut f: Box<VlaFrame> = unsafe {
            let layout = std::alloc::Layout::new::<VlaFrame>();
            let p = std::alloc::alloc_zeroed(layout) as *mut VlaFrame;
            assert!(!p.is_null());
            Box::from_raw(p)
        };
        f.magic = FRAME_MAGIC;
        f.width = w;
        f.height = h;
        f.encoding = enc;
        f.stride = stride;
        f.data_len = data_len;
        f.instruction[..instr.len()].copy_from_slice(instr.as_bytes());
        f.instruction_len = instr.len() as u32;
        f
    }

    fn status_of(f: &VlaFrame) -> Status {
        match decode_frame(f) {
            Ok(_) => Status::Ok,
            Err(r) => r.status,
        }
    }

    #[test]
    fn accepts_packed_and_strided() {
        let mut f = frame(4, 3, encoding::BGR8, 0, 36, "pick");
        for (i, b) in f.data[..36].iter_mut().enumerate() {
            *b = i as u8;
        }
        let d = decode_frame(&f).unwrap();
        assert_eq!(d.instruction, "pick");
        assert_eq!(&d.image.data[..3], &[2, 1, 0]);
        // stride 16 with the last row's padding omitted (need = 16*2 + 12 = 44) and included (48)
        assert_eq!(status_of(&frame(4, 3, encoding::RGB8, 16, 44, "x")), Status::Ok);
        assert_eq!(status_of(&frame(4, 3, encoding::RGB8, 16, 48, "x")), Status::Ok);
        assert_eq!(status_of(&frame(1920, 1080, encoding::RGBA8, 0, MAX_IMAGE_BYTES as u32, "x")), Status::Ok);
    }

    #[test]
    fn rejects_each_malformed_field() {
        let ok = || frame(4, 3, encoding::RGB8, 0, 36, "pick");
        let mut f = ok();
        f.magic = 0;
        assert_eq!(status_of(&f), Status::BadMagic);
        assert_eq!(status_of(&frame(4, 3, 0, 0, 36, "x")), Status::BadEncoding);
        assert_eq!(status_of(&frame(4, 3, 99, 0, 36, "x")), Status::BadEncoding);
        assert_eq!(status_of(&frame(0, 3, encoding::RGB8, 0, 0, "x")), Status::EmptyImage);
        assert_eq!(status_of(&frame(4, 0, encoding::RGB8, 0, 0, "x")), Status::EmptyImage);
        assert_eq!(status_of(&frame(4, 3, encoding::RGB8, 0, 35, "x")), Status::SizeMismatch);
        assert_eq!(status_of(&frame(4, 3, encoding::RGB8, 0, 37, "x")), Status::SizeMismatch);
        assert_eq!(status_of(&frame(4, 3, encoding::RGB8, 11, 36, "x")), Status::SizeMismatch);
        assert_eq!(status_of(&frame(4096, 4096, encoding::RGB8, 0, 0, "x")), Status::ImageTooLarge);
        assert_eq!(status_of(&frame(u32::MAX, u32::MAX, encoding::RGBA8, 0, 0, "x")), Status::ImageTooLarge);
        assert_eq!(status_of(&frame(1920, 1080, encoding::RGB8, 8000, 0, "x")), Status::ImageTooLarge);
        assert_eq!(status_of(&frame(4, 3, encoding::RGB8, 0, MAX_IMAGE_BYTES as u32 + 1, "x")), Status::Truncated);
        assert_eq!(status_of(&frame(4, 3, encoding::RGB8, 0, u32::MAX, "x")), Status::Truncated);
        assert_eq!(status_of(&frame(4, 3, encoding::RGB8, 0, 36, "")), Status::EmptyInstruction);
        assert_eq!(status_of(&frame(4, 3, encoding::RGB8, 0, 36, "  \n")), Status::EmptyInstruction);
        let mut f = ok();
        f.instruction_len = 100_000;
        assert_eq!(status_of(&f), Status::InstructionTooLong);
        let mut f = ok();
        f.instruction[..2].copy_from_slice(&[0xff, 0xfe]);
        f.instruction_len = 2;
        assert_eq!(status_of(&f), Status::BadInstruction);
    }

    #[test]
    fn messages_are_cut_at_char_boundaries() {
        let long = "é".repeat(200); // 400 bytes
        let a = VlaAction::failure(Status::Internal, &long);
        assert!(a.message_len as usize <= MAX_MESSAGE_BYTES);
        assert_eq!(a.message_str(), &long[..256]);
        let a = VlaAction::ok(&[1.0; 7], &[5; 7]);
        assert_eq!((a.status, a.action_dim, a.message_len), (0, 7, 0));
        for c in 0..=12 {
            assert_eq!(Status::from_code(c).unwrap().code(), c);
        }
        assert_eq!(Status::from_code(13), None);
    }
}
