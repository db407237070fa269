//! Training of the landing policy (TD3, SAC, Land-ACL) on the in-process simulator, and its
//! evaluation: issue 4.
//!
//! - [`env`]: the RL environment over the `sitl` world, its camera and the `lvs` pipeline.
//! - [`baseline`]: the classical PID controller on the marker's image position.
//! - [`evaluate`]: seeded trials and the paper's Tables 3 and 4; [`plots`]: its figures.
//! - [`onnx`]: the actor's ONNX export.

pub mod baseline;
pub mod env;
pub mod evaluate;
pub mod onnx;
pub mod plots;
