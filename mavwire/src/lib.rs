//! MAVLink on the wire, as `sitl` and the companion both speak it: message signing
//! ([`signing`]), decoding the frames of one datagram ([`datagram`]) and telemetry logs
//! ([`tlog`]). The two programs share this crate because neither may link the other
//! (DESIGN.md) and the two ends of one protocol must not drift apart.

pub mod datagram;
pub mod signing;
pub mod tlog;
