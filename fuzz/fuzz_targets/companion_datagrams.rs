//! The companion's handling of MAVLink datagrams on a `udpin:` link, without sockets or
//! threads: each datagram goes through the link's core (`LinkCore::receive_datagram`: decode,
//! signature, lock onto the autopilot, source filter, telemetry cache, ACKs) from one of two
//! addresses (the autopilot's, a spoofer's), 10 ms apart. One core for the whole run: its state
//! carries over.
#![no_main]

use std::net::SocketAddr;
use std::sync::Mutex;
use std::time::Duration;

use companion::link::{LinkConfig, LinkCore};
use landing_fuzz::datagrams;
use libfuzzer_sys::fuzz_target;

static CORE: Mutex<Option<(LinkCore, Duration)>> = Mutex::new(None);

fuzz_target!(|data: &[u8]| {
    let senders: [SocketAddr; 2] = ["127.0.0.1:1".parse().unwrap(), "127.0.0.1:2".parse().unwrap()];
    let mut guard = CORE.lock().unwrap_or_else(|e| e.into_inner());
    let (core, now) = guard.get_or_insert_with(|| (LinkCore::new(LinkConfig::default(), None), Duration::ZERO));
    for d in datagrams(data) {
        *now += Duration::from_millis(10);
        let unix_us = 1_700_000_000_000_000 + now.as_micros() as u64;
        core.receive_datagram(&d.bytes, senders[usize::from(d.sender)], *now, unix_us);
    }
    let _ = (core.counts(), core.check(*now), core.telemetry().autopilot_time_s);
});
