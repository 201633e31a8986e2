//! # vla-serve
//!
//! The ways a robot uses a policy, all on top of the public `vla_runtime::Policy` API:
//! a ROS 2 node (feature `ros2`) and an iceoryx2 zero-copy service (feature `ipc`). Both share the
//! fail-safe rules of [`failsafe`]: a stale or failed inference never reaches the arm.
pub mod failsafe;
#[cfg(feature = "ipc")]
pub mod ipc;
#[cfg(feature = "ros2")]
pub mod ros2;
