//! Training of the landing policy (TD3, SAC, Land-ACL) on the in-process simulator: issue 4.
//!
//! - [`env`]: the RL environment over the `sitl` world, its camera and the `lvs` pipeline.
//! - [`td3`], [`sac`]: the learners, sharing [`replay`], [`nets`] and [`learner`] (the
//!   update schedule); [`land_acl`]: the curriculum and its difficulty discriminator.
//! - [`run`]: one training trial; [`report`]: metrics.csv and the training plots.

pub mod env;
pub mod land_acl;
pub mod learner;
pub mod nets;
pub mod onnx;
pub mod replay;
pub mod report;
pub mod run;
pub mod sac;
pub mod td3;
