//! sitl's handling of MAVLink datagrams, socket-free: a fresh `sitl::server::Server` (no
//! camera, both links bound on an unused instance), each datagram handed to a link as if it
//! had just arrived (`Server::inject`), with a few 4 ms physics steps and telemetry between
//! them (`Server::tick`), so absurd setpoints, modes, commands and parameters are flown.
#![no_main]

use std::net::SocketAddr;

use landing_fuzz::datagrams;
use libfuzzer_sys::fuzz_target;
use sitl::params::Params;
use sitl::server::{Config, LinkId, Server};
use sitl::telemetry::Home;
use sitl::world::{Scenario, WorldParams};

/// Physics steps after each datagram.
const STEPS_PER_DATAGRAM: usize = 5;

fn config() -> Config {
    Config {
        // Ports 14580+i and 18570+i far above any PX4 SITL instance in use; one per process.
        instance: 40_000 + (std::process::id() % 6_000) as u16,
        scenario: Scenario::by_name("a").expect("scenario a"),
        seed: 0,
        speed: 1.0,
        once: false,
        tlog: None,
        params: Params::default(),
        world: WorldParams::default(),
        home: Home::default(),
        camera: None,
        signing: None,
        link_faults: Default::default(),
    }
}

fuzz_target!(|data: &[u8]| {
    let mut server = Server::bind(config()).expect("bind the fuzz instance's ports");
    let senders: [SocketAddr; 2] = ["127.0.0.1:1".parse().unwrap(), "127.0.0.1:2".parse().unwrap()];
    let mut events = std::io::sink();
    for d in datagrams(data) {
        let link = LinkId::ALL[usize::from(d.bytes.first().copied().unwrap_or(0) & 1)];
        server
            .inject(link, &d.bytes, senders[usize::from(d.sender)])
            .expect("handling a datagram never fails");
        for _ in 0..STEPS_PER_DATAGRAM {
            server.tick(&mut events).expect("a turn of the server loop never fails");
        }
    }
});
