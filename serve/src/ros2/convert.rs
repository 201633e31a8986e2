//! From ROS messages to the policy's inputs, and from actions to ROS messages.
use std::time::Duration;

use vla_runtime::image::{PixelFormat, RgbImage};
use vla_runtime::prompt::MAX_INSTRUCTION_BYTES;
use vla_runtime::Action;

use super::msgs::{
    Float32MultiArray, Float64, Header, Image, MultiArrayDimension, MultiArrayLayout, Time, TwistStamped,
};

/// Largest frame accepted, in pixels (64 Mpx; 8192 × 8192). Larger frames are rejected before any
/// conversion.
pub const MAX_IMAGE_PIXELS: u64 = 8192 * 8192;

/// Why an input was rejected.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum Rejected {
    #[error("unsupported encoding {0:?} (accepted: rgb8, bgr8, rgba8)")]
    Encoding(String),
    #[error("zero-sized image {width}x{height}")]
    ZeroSized { width: u32, height: u32 },
    #[error("image {width}x{height} has more than {MAX_IMAGE_PIXELS} pixels")]
    TooLarge { width: u32, height: u32 },
    #[error("image {width}x{height} {encoding}: step {step} is shorter than a row of {row} bytes")]
    Step { width: u32, height: u32, encoding: String, step: u32, row: u64 },
    #[error("image {width}x{height} {encoding}: {got} data bytes, step {step} × height needs {need}")]
    Size { width: u32, height: u32, encoding: String, step: u32, got: usize, need: u64 },
    #[error("image conversion failed: {0}")]
    Convert(String),
    #[error("empty instruction")]
    EmptyInstruction,
    #[error("instruction of {0} bytes; the limit is {MAX_INSTRUCTION_BYTES}")]
    LongInstruction(usize),
}

/// Checks a `sensor_msgs/Image` and converts it to the policy's RGB8 layout. Accepts `rgb8`,
/// `bgr8`, `rgba8` with any `step >= width * bpp`; needs `data.len() >= step * height` (ROS's
/// definition of a complete frame). `is_bigendian` does not matter for 8-bit encodings.
pub fn image_from_msg(msg: Image) -> Result<RgbImage, Rejected> {
    let format = match msg.encoding.as_str() {
        "rgb8" | "bgr8" | "rgba8" => PixelFormat::from_ros_encoding(&msg.encoding).expect("known encoding"),
        other => return Err(Rejected::Encoding(other.chars().take(64).collect())),
    };
    let (width, height) = (msg.width, msg.height);
    if width == 0 || height == 0 {
        return Err(Rejected::ZeroSized { width, height });
    }
    if width as u64 * height as u64 > MAX_IMAGE_PIXELS {
        return Err(Rejected::TooLarge { width, height });
    }
    let row = width as u64 * format.bytes_per_pixel() as u64;
    if (msg.step as u64) < row {
        return Err(Rejected::Step { width, height, encoding: msg.encoding, step: msg.step, row });
    }
    let need = msg.step as u64 * height as u64;
    if (msg.data.len() as u64) < need {
        return Err(Rejected::Size {
            width,
            height,
            encoding: msg.encoding,
            step: msg.step,
            got: msg.data.len(),
            need,
        });
    }
    if format == PixelFormat::Rgb8 && msg.step as u64 == row {
        let mut data = msg.data;
        data.truncate(need as usize);
        return RgbImage::new(width, height, data).map_err(|e| Rejected::Convert(e.to_string()));
    }
    RgbImage::from_raw(width, height, format, msg.step as usize, &msg.data)
        .map_err(|e| Rejected::Convert(e.to_string()))
}

/// Checks an instruction: not blank, at most [`MAX_INSTRUCTION_BYTES`] once trimmed.
pub fn instruction_from_msg(text: &str) -> Result<String, Rejected> {
    let t = text.trim();
    if t.is_empty() {
        return Err(Rejected::EmptyInstruction);
    }
    if t.len() > MAX_INSTRUCTION_BYTES {
        return Err(Rejected::LongInstruction(t.len()));
    }
    Ok(t.to_string())
}

/// How actions map to commands.
#[derive(Debug, Clone, PartialEq)]
pub struct CommandScale {
    pub control_period: Duration,
    pub velocity_scale: f64,
    pub frame_id: String,
}

impl CommandScale {
    /// The velocity for one delta: `delta * velocity_scale / control_period` (in this order, in f64).
    pub fn velocity(&self, delta: f64) -> f64 {
        delta * self.velocity_scale / self.control_period.as_secs_f64()
    }

    /// The twist of an action `[Δx, Δy, Δz, Δroll, Δpitch, Δyaw, gripper]`: linear from the first
    /// three values, angular from the next three. Missing values are zero.
    pub fn twist(&self, action: &Action, stamp: Time) -> TwistStamped {
        let v = |i: usize| self.velocity(action.values.get(i).copied().unwrap_or(0.0));
        let mut t = self.zero_twist(stamp);
        t.twist.linear.x = v(0);
        t.twist.linear.y = v(1);
        t.twist.linear.z = v(2);
        t.twist.angular.x = v(3);
        t.twist.angular.y = v(4);
        t.twist.angular.z = v(5);
        t
    }

    /// A stop: all zero, stamped, in the command frame.
    pub fn zero_twist(&self, stamp: Time) -> TwistStamped {
        TwistStamped { header: Header { stamp, frame_id: self.frame_id.clone() }, ..Default::default() }
    }
}

/// The gripper command: the action's last (7th) value, unscaled.
pub fn gripper(action: &Action) -> Float64 {
    Float64 { data: action.values.get(6).copied().unwrap_or(0.0) }
}

/// The raw action as `float32[]` with one dimension labelled `action`.
pub fn raw_action(action: &Action) -> Float32MultiArray {
    let n = action.values.len() as u32;
    Float32MultiArray {
        layout: MultiArrayLayout {
            dim: vec![MultiArrayDimension { label: "action".into(), size: n, stride: n }],
            data_offset: 0,
        },
        data: action.values.iter().map(|&v| v as f32).collect(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn img(w: u32, h: u32, enc: &str, step: u32, len: usize) -> Image {
        Image {
            width: w,
            height: h,
            encoding: enc.into(),
            step,
            data: (0..len).map(|i| i as u8).collect(),
            ..Default::default()
        }
    }

    #[test]
    fn accepts_the_three_encodings() {
        let rgb = image_from_msg(img(2, 2, "rgb8", 6, 12)).unwrap();
        assert_eq!(rgb.data, (0..12).collect::<Vec<u8>>());
        let bgr = image_from_msg(img(2, 1, "bgr8", 6, 6)).unwrap();
        assert_eq!(bgr.data, vec![2, 1, 0, 5, 4, 3]);
        let rgba = image_from_msg(img(2, 1, "rgba8", 8, 8)).unwrap();
        assert_eq!(rgba.data, vec![0, 1, 2, 4, 5, 6]);
        // Padded rows, and extra trailing data.
        let padded = image_from_msg(img(1, 2, "rgb8", 4, 9)).unwrap();
        assert_eq!(padded.data, vec![0, 1, 2, 4, 5, 6]);
        let extra = image_from_msg(img(1, 1, "rgb8", 3, 5)).unwrap();
        assert_eq!(extra.data, vec![0, 1, 2]);
    }

    #[test]
    fn rejects_malformed_frames() {
        assert!(matches!(image_from_msg(img(2, 2, "mono8", 2, 4)), Err(Rejected::Encoding(_))));
        assert!(matches!(image_from_msg(img(2, 2, "16UC1", 4, 8)), Err(Rejected::Encoding(_))));
        assert!(matches!(image_from_msg(img(0, 0, "rgb8", 0, 0)), Err(Rejected::ZeroSized { .. })));
        assert!(matches!(image_from_msg(img(8193, 8192, "rgb8", 8193 * 3, 16)), Err(Rejected::TooLarge { .. })));
        assert!(matches!(image_from_msg(img(8192, 8192, "rgb8", 8192 * 3, 16)), Err(Rejected::Size { .. })));
        assert!(matches!(image_from_msg(img(4, 4, "rgb8", 12, 47)), Err(Rejected::Size { .. })));
        assert!(matches!(image_from_msg(img(4, 4, "rgb8", 11, 48)), Err(Rejected::Step { .. })));
        // u32 overflow of step * height is computed in u64.
        assert!(matches!(image_from_msg(img(u32::MAX / 4, 2, "rgba8", u32::MAX, 1)), Err(Rejected::TooLarge { .. })));
    }

    #[test]
    fn instructions() {
        assert_eq!(instruction_from_msg("  pick it up \n").unwrap(), "pick it up");
        assert_eq!(instruction_from_msg(" \t"), Err(Rejected::EmptyInstruction));
        assert!(matches!(instruction_from_msg(&"a".repeat(100_000)), Err(Rejected::LongInstruction(100_000))));
    }

    #[test]
    fn twist_and_outputs() {
        let s =
            CommandScale { control_period: Duration::from_millis(200), velocity_scale: 0.5, frame_id: "tool0".into() };
        let a = Action { values: vec![0.1, -0.2, 0.3, 0.01, 0.02, -0.03, 1.0], tokens: vec![0; 7] };
        let t = s.twist(&a, Time { sec: 1, nanosec: 2 });
        assert_eq!(t.twist.linear.x, 0.1 * 0.5 / 0.2);
        assert_eq!(t.twist.angular.z, -0.03 * 0.5 / 0.2);
        assert_eq!(t.header.frame_id, "tool0");
        assert_eq!(t.header.stamp, Time { sec: 1, nanosec: 2 });
        assert!(!t.is_zero());
        assert!(s.zero_twist(Time::default()).is_zero());
        assert_eq!(gripper(&a).data, 1.0);
        let r = raw_action(&a);
        assert_eq!(r.data[1], -0.2f32);
        assert_eq!(r.layout.dim[0].size, 7);
    }
}
