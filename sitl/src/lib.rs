//! `sitl`: a stand-in for PX4 SITL plus the ground vehicle, so the closed loop runs without
//! hardware. The world is pure math (`world`); the autopilot logic (`autopilot`, `params`) is
//! pure too; the PX4-facing shell (`server`, `link`, `telemetry`) speaks MAVLink 2 over UDP.

pub mod autopilot;
pub mod camera;
pub mod link;
pub mod params;
pub mod server;
pub mod telemetry;
pub mod world;
