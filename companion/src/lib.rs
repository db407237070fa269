//! The companion computer's library: what the flight binary and the training tools share.

pub mod policy;
