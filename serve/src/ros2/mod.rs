//! The ROS 2 node (feature `ros2`): camera frames and an instruction in, MoveIt Servo twists, a
//! gripper command and the raw action out, over RustDDS (`ros2-client`, pinned).
//!
//! | direction | topic (default) | type | QoS |
//! |---|---|---|---|
//! | in | `/camera/image_raw` | `sensor_msgs/Image` (`rgb8`, `bgr8`, `rgba8`) | best effort, keep last 1 |
//! | in | `/vla/instruction` | `std_msgs/String` | reliable, volatile, keep last 1 |
//! | out | `/servo_node/delta_twist_cmds` | `geometry_msgs/TwistStamped` | reliable, volatile, keep last 10 |
//! | out | `/vla/gripper_command` | `std_msgs/Float64` | same |
//! | out | `/vla/action` | `std_msgs/Float32MultiArray` (7 values, dim label `action`) | same |
//!
//! Twist = action delta × `velocity_scale` / `control_period` (linear from Δxyz, angular from
//! Δroll/Δpitch/Δyaw), stamped with the publish time and `frame_id`. The gripper command is the
//! action's 7th value as is. The fail-safe rules are [`crate::failsafe`]'s; the threads are
//! described in [`node`].
pub mod convert;
pub mod msgs;
pub mod node;
pub mod params;

pub use node::{load_policy, run, NodeError, NodeStats, RunOptions};
pub use params::{NodeParams, ParamError, ParamOverrides};
