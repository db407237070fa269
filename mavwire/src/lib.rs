//! MAVLink on the wire, as `sitl` and the companion both speak it: message signing
//! ([`signing`]), decoding the frames of one datagram ([`datagram`]), telemetry logs
//! ([`tlog`]) and PX4's protocol facts ([`px4`]: component ids, custom modes, the force magic,
//! the wall clock). The two programs share this crate because neither may link the other
//! (docs/architecture.md) and the two ends of one protocol must not drift apart.

pub mod datagram;
pub mod px4;
pub mod signing;
pub mod tlog;
