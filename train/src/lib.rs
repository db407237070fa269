//! Training of the landing policy (TD3, SAC, Land-ACL) on the in-process simulator: issue 4.

pub mod onnx;
