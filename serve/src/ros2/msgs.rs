//! The ROS 2 message types the node speaks, as CDR-compatible serde structs.
//!
//! CDR carries no field names: every struct lists its fields in exactly the order of the `.msg`
//! definition it mirrors. Each type's [`TYPE`](RosType::TYPE) names its ROS package and message, from
//! which ros2-client derives the DDS type name (`sensor_msgs::msg::dds_::Image_`).
use serde::{Deserialize, Serialize};

/// A ROS message type: its package and name (`("sensor_msgs", "Image")`).
pub trait RosType: ros2_client::Message {
    const TYPE: (&'static str, &'static str);
    fn type_name() -> ros2_client::MessageTypeName {
        ros2_client::MessageTypeName::new(Self::TYPE.0, Self::TYPE.1)
    }
}

/// `builtin_interfaces/Time`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Time {
    pub sec: i32,
    pub nanosec: u32,
}

impl Time {
    /// The system clock now (saturating at the i32 second range, as ROS does).
    pub fn now() -> Self {
        let d = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap_or_default();
        Time { sec: d.as_secs().min(i32::MAX as u64) as i32, nanosec: d.subsec_nanos() }
    }
}

/// `std_msgs/Header`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Header {
    pub stamp: Time,
    pub frame_id: String,
}

/// `sensor_msgs/Image`.
#[derive(Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Image {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    pub encoding: String,
    pub is_bigendian: u8,
    /// Row length in bytes.
    pub step: u32,
    #[serde(with = "serde_bytes")]
    pub data: Vec<u8>,
}

impl std::fmt::Debug for Image {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Image")
            .field("header", &self.header)
            .field("height", &self.height)
            .field("width", &self.width)
            .field("encoding", &self.encoding)
            .field("is_bigendian", &self.is_bigendian)
            .field("step", &self.step)
            .field("data_len", &self.data.len())
            .finish()
    }
}

/// `geometry_msgs/Vector3`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Vector3 {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

/// `geometry_msgs/Twist`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Twist {
    pub linear: Vector3,
    pub angular: Vector3,
}

/// `geometry_msgs/TwistStamped`, what MoveIt Servo takes on `~/delta_twist_cmds`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct TwistStamped {
    pub header: Header,
    pub twist: Twist,
}

impl TwistStamped {
    /// Whether every component is exactly zero (a stop).
    pub fn is_zero(&self) -> bool {
        let l = self.twist.linear;
        let a = self.twist.angular;
        [l.x, l.y, l.z, a.x, a.y, a.z].iter().all(|v| *v == 0.0)
    }
}

/// `std_msgs/String` (wire-identical to a bare string; a struct keeps the field name visible).
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct StringMsg {
    pub data: String,
}

/// `std_msgs/Float64`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Float64 {
    pub data: f64,
}

/// `std_msgs/MultiArrayDimension`.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct MultiArrayDimension {
    pub label: String,
    pub size: u32,
    pub stride: u32,
}

/// `std_msgs/MultiArrayLayout`.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct MultiArrayLayout {
    pub dim: Vec<MultiArrayDimension>,
    pub data_offset: u32,
}

/// `std_msgs/Float32MultiArray`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Float32MultiArray {
    pub layout: MultiArrayLayout,
    pub data: Vec<f32>,
}

macro_rules! ros_type {
    ($t:ty, $pkg:literal, $name:literal) => {
        impl ros2_client::Message for $t {}
        impl RosType for $t {
            const TYPE: (&'static str, &'static str) = ($pkg, $name);
        }
    };
}

ros_type!(Image, "sensor_msgs", "Image");
ros_type!(TwistStamped, "geometry_msgs", "TwistStamped");
ros_type!(StringMsg, "std_msgs", "String");
ros_type!(Float64, "std_msgs", "Float64");
ros_type!(Float32MultiArray, "std_msgs", "Float32MultiArray");
