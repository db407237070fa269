//! The policy file: an exported ONNX actor and its contract, written by `train` ([`onnx`])
//! and run by the companion through tract ([`Policy`]); one crate, so the writer and the
//! reader cannot drift apart.
//!
//! A policy file is an ONNX model with one input `obs` (`[batch, n]` float, `n` the observation
//! layout's length) and one output `action` (`[batch, 3]` float, the actor's tanh output). Its
//! `metadata_props` carry the [`Contract`]: which observation layout it was trained on, how an
//! action becomes a velocity command, the control rate and the camera and marker it assumes, plus
//! the training provenance. The companion refuses a file whose contract it cannot meet.
//!
//! [`Policy::load`] reads and checks the file, fixes the input to `[1, n]` and optimises the model
//! once, as sonos/tract's `examples/onnx-mobilenet-v2` does; [`Policy::act`] only runs it.
//!
//! A policy file is input from outside: what tract would choke on is refused before it sees it
//! (dangling outputs, tensors that are not numbers, whose data does not fill their shape, that
//! live in other files, or that would not fit a companion computer), and what tract still panics
//! on becomes an error: a bad file never takes the companion down.

mod contract;
pub mod onnx;
mod runtime;

pub use contract::{keys, ActionBase, ActionMap, Contract, Feedforward};
pub use runtime::{Policy, PolicyError, MAX_POLICY_VALUES};

/// The input's name in a policy file.
pub const INPUT_NAME: &str = "obs";
/// The output's name in a policy file.
pub const OUTPUT_NAME: &str = "action";
/// Number of action components: velocity (north, east, down).
pub const ACTION_LEN: usize = 3;
/// The only action frame there is: local NED.
pub const ACTION_FRAME: &str = "local_ned";
