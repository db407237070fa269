//! A MAVLink link over UDP as PX4 SITL runs it: bind a port, send to a default address until the
//! first datagram arrives, then lock onto that sender (and still parse datagrams from anyone).
//! Sends MAVLink 2, parses v1 and v2; frames that fail CRC or decoding are counted and skipped.
//! Every frame in or out can be appended to a telemetry log (tlog); signed frames are logged
//! without their signature, as the MAVLink spec asks.
//!
//! With a [`Signer`] the link signs every frame it sends and checks every frame it receives
//! (`mavwire::signing`). With [`LinkFaults`] it drops datagrams at random (seeded) and delays them
//! in both directions by a fixed wall-clock latency, as `tc netem` would between PX4 SITL and
//! its peer.

use std::collections::{HashMap, VecDeque};
use std::io;
use std::net::{SocketAddr, UdpSocket};
use std::time::{Duration, Instant};

use mavlink::dialects::common::MavMessage;
use mavlink::{MAVLinkMessageRaw, MAVLinkV2MessageRaw, MavHeader};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use mavwire::datagram::decode;
use mavwire::signing::{Signer, Verdict, IFLAG_SIGNED};
pub use mavwire::tlog::Tlog;

/// A decoded frame and who sent it.
#[derive(Debug, Clone)]
pub struct Received {
    pub header: MavHeader,
    pub message: MavMessage,
    pub from: SocketAddr,
}

/// Faults a link injects into its own traffic.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LinkFaults {
    /// Each datagram, in or out, is dropped with this probability (0..=1).
    pub loss_probability: f64,
    /// Each datagram, in or out, is held this long (wall clock) before it is delivered or sent.
    pub latency: Duration,
    /// Seeds the loss draws; the same seed and the same traffic drop the same datagrams.
    pub seed: u64,
}

impl Default for LinkFaults {
    fn default() -> Self {
        Self {
            loss_probability: 0.0,
            latency: Duration::ZERO,
            seed: 0,
        }
    }
}

/// What a link carried and dropped.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct LinkStats {
    /// Datagrams received (before loss).
    pub datagrams_in: u64,
    /// Datagrams sent or meant to be sent (before loss).
    pub datagrams_out: u64,
    /// Received datagrams dropped by `loss_probability`.
    pub dropped_in: u64,
    /// Outgoing datagrams dropped by `loss_probability`.
    pub dropped_out: u64,
}

impl LinkStats {
    /// The counts since `earlier`, a snapshot of the same link.
    pub fn since(&self, earlier: &Self) -> Self {
        Self {
            datagrams_in: self.datagrams_in - earlier.datagrams_in,
            datagrams_out: self.datagrams_out - earlier.datagrams_out,
            dropped_in: self.dropped_in - earlier.dropped_in,
            dropped_out: self.dropped_out - earlier.dropped_out,
        }
    }
}

/// One UDP link.
pub struct Link {
    pub name: &'static str,
    socket: UdpSocket,
    default_partner: SocketAddr,
    partner: Option<SocketAddr>,
    sequence_by_source: HashMap<(u32, u8), u8>,
    buffer: Vec<u8>,
    pub malformed: u64,
    signer: Option<Signer>,
    faults: LinkFaults,
    rng: ChaCha8Rng,
    /// Received datagrams held back by the latency: (due, bytes, sender).
    inbound: VecDeque<(Instant, Vec<u8>, SocketAddr)>,
    /// Datagrams to send once due.
    outbound: VecDeque<(Instant, Vec<u8>)>,
    stats: LinkStats,
}

/// The largest UDP payload.
const MAX_DATAGRAM: usize = 65_536;

impl Link {
    /// Binds `bind` (non-blocking) and sends to `default_partner` until someone talks to it.
    pub fn bind(
        name: &'static str,
        bind: SocketAddr,
        default_partner: SocketAddr,
    ) -> io::Result<Self> {
        let socket = UdpSocket::bind(bind)?;
        socket.set_nonblocking(true)?;
        Ok(Self {
            name,
            socket,
            default_partner,
            partner: None,
            sequence_by_source: HashMap::new(),
            buffer: vec![0; MAX_DATAGRAM],
            malformed: 0,
            signer: None,
            faults: LinkFaults::default(),
            rng: ChaCha8Rng::seed_from_u64(0),
            inbound: VecDeque::new(),
            outbound: VecDeque::new(),
            stats: LinkStats::default(),
        })
    }

    /// Signs what this link sends and checks what it receives.
    pub fn with_signer(mut self, signer: Signer) -> Self {
        self.signer = Some(signer);
        self
    }

    /// Injects `faults` into this link's traffic.
    pub fn with_faults(mut self, faults: LinkFaults) -> Self {
        self.rng = ChaCha8Rng::seed_from_u64(faults.seed);
        self.faults = faults;
        self
    }

    pub fn signer(&self) -> Option<&Signer> {
        self.signer.as_ref()
    }

    pub fn stats(&self) -> LinkStats {
        self.stats
    }

    fn lost(&mut self) -> bool {
        self.faults.loss_probability > 0.0
            && self.rng.random::<f64>() < self.faults.loss_probability
    }

    /// Everything delivered since the last call (at wall time `now`), decoded, and accepted by
    /// the signer if there is one. Locks the partner on the first accepted frame (a malformed
    /// or rejected datagram does not). Accepted frames go to the tlog.
    pub fn receive(
        &mut self,
        unix_us: u64,
        now: Instant,
        mut tlog: Option<&mut Tlog>,
    ) -> io::Result<Vec<Received>> {
        loop {
            let (len, from) = match self.socket.recv_from(&mut self.buffer) {
                Ok(r) => r,
                Err(e) if e.kind() == io::ErrorKind::WouldBlock => break,
                // An ICMP "port unreachable" from an earlier send: the partner is not up yet.
                Err(e) if e.kind() == io::ErrorKind::ConnectionRefused => continue,
                Err(e) => return Err(e),
            };
            self.stats.datagrams_in += 1;
            if self.lost() {
                self.stats.dropped_in += 1;
                continue;
            }
            let due = now + self.faults.latency;
            self.inbound
                .push_back((due, self.buffer[..len].to_vec(), from));
        }
        let mut received = Vec::new();
        while self.inbound.front().is_some_and(|(due, _, _)| *due <= now) {
            let Some((_, datagram, from)) = self.inbound.pop_front() else {
                break;
            };
            received.extend(self.accept(&datagram, from, unix_us, tlog.as_deref_mut())?);
        }
        Ok(received)
    }

    /// What the link does with one datagram from `from` once it is delivered (after the
    /// injected loss and latency): decodes it, checks each frame's signature, locks the partner
    /// on the first accepted frame and logs the accepted ones.
    pub fn accept(
        &mut self,
        datagram: &[u8],
        from: SocketAddr,
        unix_us: u64,
        mut tlog: Option<&mut Tlog>,
    ) -> io::Result<Vec<Received>> {
        let mut received = Vec::new();
        let decoded = decode(datagram);
        self.malformed += decoded.malformed as u64;
        for (header, message, raw) in decoded.frames {
            if let Some(signer) = self.signer.as_mut() {
                let verdict = signer.check(&raw, unix_us);
                if !verdict.accepted() {
                    log_rejection(self.name, verdict, &header, from, signer);
                    continue;
                }
            }
            // With a signer only an accepted frame may choose where the link sends.
            if self.partner.is_none() {
                tracing::info!(link = self.name, partner = %from, "partner locked");
                self.partner = Some(from);
            }
            if let Some(t) = tlog.as_deref_mut() {
                match &raw {
                    MAVLinkMessageRaw::V2(f) if f.incompatibility_flags() & IFLAG_SIGNED != 0 => {
                        t.write(unix_us, unsigned_frame(header, &message).raw_bytes())?
                    }
                    MAVLinkMessageRaw::V2(f) => t.write(unix_us, f.raw_bytes())?,
                    MAVLinkMessageRaw::V1(f) => t.write(unix_us, f.raw_bytes())?,
                }
            }
            received.push(Received {
                header,
                message,
                from,
            });
        }
        Ok(received)
    }

    /// Sends one MAVLink 2 frame from `(system_id, component_id)` to the partner (signed if
    /// the link has a signer), after the latency.
    pub fn send(
        &mut self,
        source: (u8, u8),
        message: &MavMessage,
        unix_us: u64,
        now: Instant,
        tlog: Option<&mut Tlog>,
    ) -> io::Result<()> {
        let sequence = self
            .sequence_by_source
            .entry((u32::from(source.0), source.1))
            .or_insert(0);
        let header = MavHeader {
            system_id: u32::from(source.0),
            component_id: source.1,
            sequence: *sequence,
        };
        *sequence = sequence.wrapping_add(1);
        let unsigned = unsigned_frame(header, message);
        if let Some(t) = tlog {
            t.write(unix_us, unsigned.raw_bytes())?;
        }
        self.stats.datagrams_out += 1;
        if self.lost() {
            self.stats.dropped_out += 1;
            return Ok(());
        }
        let bytes = match self.signer.as_mut() {
            Some(signer) => signer.sign(header, message, unix_us).raw_bytes().to_vec(),
            None => unsigned.raw_bytes().to_vec(),
        };
        self.outbound.push_back((now + self.faults.latency, bytes));
        self.flush(now)
    }

    /// Sends every held-back datagram that is due at wall time `now`.
    pub fn flush(&mut self, now: Instant) -> io::Result<()> {
        let to = self.partner.unwrap_or(self.default_partner);
        while self.outbound.front().is_some_and(|(due, _)| *due <= now) {
            let Some((_, bytes)) = self.outbound.pop_front() else {
                break;
            };
            match self.socket.send_to(&bytes, to) {
                Ok(_) => {}
                // Nobody listens yet (or the partner went away): PX4 keeps sending regardless.
                Err(e)
                    if matches!(
                        e.kind(),
                        io::ErrorKind::ConnectionRefused | io::ErrorKind::WouldBlock
                    ) => {}
                Err(e) => return Err(e),
            }
        }
        Ok(())
    }
}

fn unsigned_frame(header: MavHeader, message: &MavMessage) -> MAVLinkV2MessageRaw {
    let mut frame = MAVLinkV2MessageRaw::new();
    frame.serialize_message(header, message);
    frame
}

/// A warning for the first rejection of each kind on a link, debug lines for the rest (a flood
/// must not flood the log); the counts are logged by the server and at exit.
fn log_rejection(
    link: &str,
    verdict: Verdict,
    header: &MavHeader,
    from: SocketAddr,
    signer: &Signer,
) {
    let c = &signer.counts;
    let count = match verdict {
        Verdict::UnsignedRejected => c.unsigned_rejected,
        Verdict::BadSignature => c.bad_signature,
        Verdict::Replayed => c.replayed,
        Verdict::Accepted | Verdict::UnsignedAccepted => return,
    };
    let (system_id, component_id) = (header.system_id, header.component_id);
    if count == 1 {
        tracing::warn!(link, ?verdict, system_id, component_id, %from, "frame rejected by signing (first of its kind; later ones at debug level)");
    } else {
        tracing::debug!(link, ?verdict, system_id, component_id, %from, count, "frame rejected by signing");
    }
}

#[cfg(test)]
#[allow(deprecated)] // BODY_NED and PING: what PX4 speaks
mod tests {
    use super::*;
    use mavlink::dialects::common::HEARTBEAT_DATA;
    use mavlink::MavlinkReader;

    fn v2_frame(message: &MavMessage) -> Vec<u8> {
        let mut f = MAVLinkV2MessageRaw::new();
        f.serialize_message(
            MavHeader {
                system_id: 255,
                component_id: 190,
                sequence: 7,
            },
            message,
        );
        f.raw_bytes().to_vec()
    }

    #[test]
    fn locks_onto_the_first_sender_and_answers_there() {
        let sink = UdpSocket::bind("127.0.0.1:0").unwrap();
        let mut link = Link::bind(
            "test",
            "127.0.0.1:0".parse().unwrap(),
            sink.local_addr().unwrap(),
        )
        .unwrap();
        let link_addr = link.socket.local_addr().unwrap();
        let hb = MavMessage::HEARTBEAT(HEARTBEAT_DATA::DEFAULT);
        link.send((1, 1), &hb, 0, Instant::now(), None).unwrap();
        let mut buf = [0u8; 512];
        sink.set_read_timeout(Some(std::time::Duration::from_secs(2)))
            .unwrap();
        let (n, _) = sink.recv_from(&mut buf).unwrap();
        assert!(n > 0, "default partner gets the unsolicited frame");

        let client = UdpSocket::bind("127.0.0.1:0").unwrap();
        client.send_to(&v2_frame(&hb), link_addr).unwrap();
        let mut received = Vec::new();
        for _ in 0..200 {
            received = link.receive(0, Instant::now(), None).unwrap();
            if !received.is_empty() {
                break;
            }
            std::thread::sleep(std::time::Duration::from_millis(5));
        }
        assert_eq!(received.len(), 1);
        assert_eq!(received[0].from, client.local_addr().unwrap());
        link.send((1, 1), &hb, 0, Instant::now(), None).unwrap();
        client
            .set_read_timeout(Some(std::time::Duration::from_secs(2)))
            .unwrap();
        let (n, from) = client.recv_from(&mut buf).unwrap();
        assert_eq!(from, link_addr);
        let d = decode(&buf[..n]);
        assert_eq!(d.frames[0].0.sequence, 1, "sequence counts per source");
    }

    /// Sends `n` heartbeats through a link with `faults` and returns the sequence numbers that
    /// arrive, flushing at `now + flush_after`.
    fn survivors(faults: LinkFaults, n: usize, flush_after: Duration) -> Vec<u8> {
        let sink = UdpSocket::bind("127.0.0.1:0").unwrap();
        sink.set_nonblocking(true).unwrap();
        let mut link = Link::bind(
            "test",
            "127.0.0.1:0".parse().unwrap(),
            sink.local_addr().unwrap(),
        )
        .unwrap()
        .with_faults(faults);
        let hb = MavMessage::HEARTBEAT(HEARTBEAT_DATA::DEFAULT);
        let now = Instant::now();
        for _ in 0..n {
            link.send((1, 1), &hb, 0, now, None).unwrap();
        }
        link.flush(now + flush_after).unwrap();
        let stats = link.stats();
        assert_eq!(stats.datagrams_out, n as u64);
        let mut buf = [0u8; 512];
        let mut got = Vec::new();
        std::thread::sleep(Duration::from_millis(50));
        while let Ok(len) = sink.recv(&mut buf) {
            got.push(decode(&buf[..len]).frames[0].0.sequence);
        }
        if !link.outbound.is_empty() {
            assert!(got.is_empty(), "held back until due");
        } else {
            assert_eq!(got.len() as u64, stats.datagrams_out - stats.dropped_out);
        }
        got
    }

    #[test]
    fn loss_is_seeded_and_drops_about_its_share() {
        let faults = |seed| LinkFaults {
            loss_probability: 0.3,
            seed,
            ..LinkFaults::default()
        };
        let a = survivors(faults(1), 200, Duration::ZERO);
        assert_eq!(
            a,
            survivors(faults(1), 200, Duration::ZERO),
            "same seed, same drops"
        );
        assert_ne!(a, survivors(faults(2), 200, Duration::ZERO));
        assert!(
            (120..=160).contains(&a.len()),
            "{} of 200 survived",
            a.len()
        );
        assert_eq!(
            survivors(LinkFaults::default(), 50, Duration::ZERO).len(),
            50
        );
    }

    #[test]
    fn latency_holds_datagrams_until_they_are_due() {
        let faults = LinkFaults {
            latency: Duration::from_millis(50),
            ..LinkFaults::default()
        };
        assert!(survivors(faults, 5, Duration::from_millis(49)).is_empty());
        assert_eq!(
            survivors(faults, 5, Duration::from_millis(50)),
            vec![0, 1, 2, 3, 4]
        );
    }

    #[test]
    fn a_signing_link_signs_what_it_sends_and_drops_what_fails_the_check() {
        use mavwire::signing::{Signer, SigningKey};
        let key = SigningKey::from_bytes([3; 32]);
        let peer = UdpSocket::bind("127.0.0.1:0").unwrap();
        let mut link = Link::bind(
            "test",
            "127.0.0.1:0".parse().unwrap(),
            peer.local_addr().unwrap(),
        )
        .unwrap()
        .with_signer(Signer::new(key.clone(), 1, true));
        let link_addr = link.socket.local_addr().unwrap();
        let hb = MavMessage::HEARTBEAT(HEARTBEAT_DATA::DEFAULT);
        link.send((1, 1), &hb, 1_800_000_000_000_000, Instant::now(), None)
            .unwrap();
        let mut buf = [0u8; 512];
        peer.set_read_timeout(Some(Duration::from_secs(2))).unwrap();
        let n = peer.recv(&mut buf).unwrap();
        let mut checker = Signer::new(key.clone(), 0, true);
        let mut reader = MavlinkReader::new(&buf[..n]);
        let raw = reader.read_any_raw_message::<MavMessage>().unwrap();
        assert_eq!(
            checker.check(&raw, 1_800_000_000_000_000),
            Verdict::Accepted
        );

        // An unsigned frame and a correctly signed one from the peer: only the signed one is
        // delivered, and only it locks the partner.
        let stranger = UdpSocket::bind("127.0.0.1:0").unwrap();
        stranger.send_to(&v2_frame(&hb), link_addr).unwrap();
        let mut signer = Signer::new(key, 0, false);
        let signed = signer.sign(
            MavHeader {
                system_id: 255,
                component_id: 190,
                sequence: 0,
            },
            &hb,
            1_800_000_000_000_000,
        );
        std::thread::sleep(Duration::from_millis(20));
        peer.send_to(signed.raw_bytes(), link_addr).unwrap();
        let mut received = Vec::new();
        for _ in 0..200 {
            received.extend(
                link.receive(1_800_000_000_000_000, Instant::now(), None)
                    .unwrap(),
            );
            if !received.is_empty() {
                break;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        assert_eq!(received.len(), 1);
        assert_eq!(received[0].from, peer.local_addr().unwrap());
        assert_eq!(link.partner, Some(peer.local_addr().unwrap()));
        let counts = link.signer().unwrap().counts;
        assert_eq!((counts.accepted, counts.unsigned_rejected), (1, 1));
    }

    #[test]
    fn the_tlog_holds_signed_frames_without_their_signature() {
        use mavwire::signing::{Signer, SigningKey};
        let path = std::env::temp_dir().join(format!("sitl-signed-{}.tlog", std::process::id()));
        let mut tlog = Tlog::create(&path).unwrap();
        let sink = UdpSocket::bind("127.0.0.1:0").unwrap();
        let mut link = Link::bind(
            "test",
            "127.0.0.1:0".parse().unwrap(),
            sink.local_addr().unwrap(),
        )
        .unwrap()
        .with_signer(Signer::new(SigningKey::from_bytes([5; 32]), 1, false));
        let hb = MavMessage::HEARTBEAT(HEARTBEAT_DATA::DEFAULT);
        link.send(
            (1, 1),
            &hb,
            1_800_000_000_000_000,
            Instant::now(),
            Some(&mut tlog),
        )
        .unwrap();
        tlog.flush().unwrap();
        let bytes = std::fs::read(&path).unwrap();
        let _ = std::fs::remove_file(&path);
        let frame = &bytes[8..];
        assert_eq!(frame[2] & 1, 0, "no signed flag");
        let d = decode(frame);
        assert_eq!((d.frames.len(), d.malformed), (1, 0));
        assert_eq!(
            frame.len(),
            10 + usize::from(frame[1]) + 2,
            "no signature block"
        );
        let mut wire = [0u8; 512];
        sink.set_read_timeout(Some(Duration::from_secs(2))).unwrap();
        let n = sink.recv(&mut wire).unwrap();
        assert_eq!(wire[2] & 1, 1, "signed on the wire");
        assert_eq!(n, frame.len() + 13);
    }
}
