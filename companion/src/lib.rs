//! The companion computer's library: the flight binary's parts.
//!
//! A core plus parts, as MAVSDK: [`link`] owns the MAVLink connection ([`address`]), the
//! heartbeat watchdog, commands and the telemetry cache; [`offboard`] streams setpoints through
//! it. [`camera`] brings frames in (from a Linux camera through [`v4l2`]); [`control`] is one
//! period from frame to velocity, the ONNX actor run by the `policy` crate; [`supervisor`] holds
//! the flight's thresholds and decides each period without I/O; [`flight`] is the state machine
//! of the flight binary.

pub mod address;
pub mod camera;
pub mod control;
pub mod flight;
pub mod link;
pub mod offboard;
pub mod supervisor;
pub mod v4l2;
pub mod worker;
