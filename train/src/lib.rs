//! Training of the landing policy (TD3, SAC, Land-ACL) on the in-process simulator: issue 4.
//!
//! - [`env`]: the RL environment over the `sitl` world, its camera and the `lvs` pipeline.

pub mod env;
