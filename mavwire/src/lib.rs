//! The wire formats `sitl` and the companion both speak. MAVLink: message signing
//! ([`signing`]), decoding the frames of one datagram ([`datagram`]), telemetry logs
//! ([`tlog`]) and PX4's protocol facts ([`px4`]: component ids, custom modes, the force magic,
//! the wall clock). The camera stream: LVSF datagrams and their reassembler ([`lvsf`], bytes
//! only: the sockets are the binaries'). The two programs share this crate because neither may link the other
//! (docs/architecture.md) and the two ends of one protocol must not drift apart.

pub mod datagram;
pub mod lvsf;
pub mod px4;
pub mod signing;
pub mod tlog;
