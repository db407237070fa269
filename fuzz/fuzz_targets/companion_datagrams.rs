//! The companion's handling of MAVLink datagrams on a `udpin:` link, socket-free: each
//! datagram goes through `Link::receive_datagram` (decode, signature, lock onto the autopilot,
//! source filter, telemetry cache) from one of two addresses (the autopilot's, a spoofer's).
//! One link for the whole run (opening one starts two threads): its state carries over.
#![no_main]

use std::net::SocketAddr;
use std::sync::{Arc, OnceLock};

use companion::address::MavlinkAddress;
use companion::link::{Link, LinkConfig};
use landing_fuzz::datagrams;
use libfuzzer_sys::fuzz_target;

fn link() -> &'static Arc<Link> {
    static LINK: OnceLock<Arc<Link>> = OnceLock::new();
    LINK.get_or_init(|| {
        let address = MavlinkAddress::parse("udpin:127.0.0.1:0").expect("address");
        Link::open(&address, LinkConfig::default(), None, false, None).expect("open the link")
    })
}

fuzz_target!(|data: &[u8]| {
    // Nothing listens at these ports: what the link sends to the autopilot goes nowhere.
    let senders: [SocketAddr; 2] = ["127.0.0.1:1".parse().unwrap(), "127.0.0.1:2".parse().unwrap()];
    let link = link();
    for d in datagrams(data) {
        link.receive_datagram(&d.bytes, senders[usize::from(d.sender)]);
    }
    let telemetry = link.telemetry();
    let _ = (link.counts(), link.check(), telemetry.autopilot_time_s);
});
