//! Training of the landing policy (TD3, SAC, Land-ACL) on the in-process simulator, and its
//! evaluation.
//!
//! - [`env`]: the RL environment over the `sitl` world, its camera and the `lvs` pipeline;
//!   [`vec_env`]: N of them stepped as one batch over several threads.
//! - [`baseline`]: the classical PID controller on the marker's image position.
//! - [`evaluate`]: seeded trials and the paper's Tables 3 and 4; [`plots`]: its figures.
//! - the actor is exported by the `policy` crate (`policy::onnx`); [`nets`] gives it the
//!   learners' layers.
//! - [`td3`], [`sac`]: the learners, sharing [`replay`], [`nets`] and [`learner`] (the
//!   update schedule); [`land_acl`]: the curriculum and its difficulty discriminator.
//! - [`run`]: one training trial; [`select`]: keeping its best policy; [`report`]:
//!   metrics.csv and the training plots.

pub mod baseline;
pub mod env;
pub mod evaluate;
pub mod file_param;
pub mod land_acl;
pub mod learner;
pub mod nets;
pub mod normalize;
pub mod plots;
pub mod replay;
pub mod report;
pub mod run;
pub mod sac;
pub mod select;
pub mod td3;
pub mod vec_env;
