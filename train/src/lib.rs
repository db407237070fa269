//! Training of the landing policy (TD3, SAC, Land-ACL) on the in-process simulator: issue 4.

pub mod land_acl;
pub mod learner;
pub mod nets;
pub mod replay;
pub mod sac;
pub mod td3;
