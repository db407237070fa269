//! The link's state machine without I/O (MAVSDK's `core/` in small): frames in, with their
//! sender's address and the time, give what the shell does (log the frame, lock the socket
//! onto the autopilot's address) and update the lock, the telemetry cache, the COMMAND_ACKs,
//! the counts and the watchdog; messages out get their sequence number and signature here. The
//! shell (`Link`) owns the socket, the threads and the clock; this core can be driven by a
//! test or a fuzzer with made-up datagrams and times.
//!
//! Who is heard: with a signing key ([`mavwire::signing`]) every received frame must be
//! correctly signed and fresh. The first HEARTBEAT from compid 1 with autopilot PX4 locks the
//! link onto its (system, component) and, on UDP, its address: from then on only its messages
//! reach the telemetry and the ACKs, and keep the watchdog quiet. A configured ground station
//! ([`LinkConfig::ground_station_ids`]) is accepted and counted, but the companion acts on no
//! command; anything else is dropped. Every drop is counted ([`LinkCounts`]) and logged at
//! info level for the 1st, 2nd, 4th, 8th... of its kind (the rest at debug level).

use std::net::SocketAddr;
use std::time::Duration;

use mavlink::dialects::common::*;
use mavlink::{MAVLinkMessageRaw, MAVLinkV2MessageRaw, MavHeader, Message};
use mavwire::datagram::decode;
use mavwire::px4::AUTOPILOT_COMPONENT_ID;
use mavwire::signing::{Signer, SigningKey, IFLAG_SIGNED};
use serde::Serialize;

use super::telemetry::Telemetry;
use super::{LinkConfig, LinkError, SIGNING_LINK_ID};

/// What the link received and dropped so far (the summary's `link`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct LinkCounts {
    /// Messages from the locked autopilot.
    pub from_autopilot: u64,
    /// Messages from a configured ground station (accepted, never acted on).
    pub from_ground_stations: u64,
    /// Of those, commands addressed to the companion (or to all).
    pub ground_station_commands: u64,
    /// Messages from any other system or component, dropped.
    pub dropped_foreign: u64,
    /// Undecodable frames, skipped.
    pub malformed: u64,
    /// With a signing key: the verdicts on every received frame (rejected ones are dropped).
    pub signing: Option<mavwire::signing::SigningCounts>,
}

/// Who a received frame came from, as the link judged it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Heard {
    /// The locked autopilot (the telemetry, ACKs and watchdog took it).
    Autopilot,
    /// A configured ground station (counted, not acted on).
    GroundStation,
    /// Anyone else, or the autopilot's ids from another address: dropped.
    Dropped,
    /// Refused by signing: dropped.
    Rejected,
}

/// What one received frame asks of the shell.
#[derive(Debug, Clone, PartialEq)]
pub struct Received {
    /// Who it came from.
    pub heard: Heard,
    /// The frame as the tlog keeps it (without a signature); None when signing refused it.
    pub tlog_frame: Option<Vec<u8>>,
    /// With this frame the link locked onto the autopilot at this address: send only there.
    pub locked_address: Option<SocketAddr>,
}

/// A message ready to send.
#[derive(Debug, Clone)]
pub struct Outgoing {
    /// What goes on the wire (signed with a key).
    pub wire: MAVLinkV2MessageRaw,
    /// What the tlog keeps (the same frame, unsigned).
    pub unsigned: MAVLinkV2MessageRaw,
}

/// Rate limit of the drop logs: the 1st, 2nd, 4th, 8th... drop of a kind is logged at info.
fn worth_logging(count: u64) -> bool {
    count.is_power_of_two()
}

/// The link's state (module docs). Times are since the link opened.
pub struct LinkCore {
    config: LinkConfig,
    autopilot: Option<(u8, u8)>,
    /// On UDP, the address the autopilot was locked at.
    autopilot_address: Option<SocketAddr>,
    /// When the autopilot was last heard (any message of its, from its address).
    last_heard: Option<Duration>,
    telemetry: Telemetry,
    /// The newest COMMAND_ACK for each command id since it was last taken or cleared.
    acks: Vec<(MavCmd, MavResult)>,
    /// Why the transport failed, once it has.
    closed: Option<String>,
    counts: LinkCounts,
    /// The sequence number of the next frame sent.
    sequence: u8,
    /// With a key: signs what is sent.
    signer: Option<Signer>,
    /// With a key: checks every received frame.
    checker: Option<Signer>,
}

impl LinkCore {
    /// A link not locked onto anything yet; with `signing_key` it signs what it sends (link id
    /// [`SIGNING_LINK_ID`]) and requires every received frame to be signed.
    pub fn new(config: LinkConfig, signing_key: Option<&SigningKey>) -> Self {
        let signer = |key: &SigningKey| Signer::new(key.clone(), SIGNING_LINK_ID, true);
        Self {
            config,
            autopilot: None,
            autopilot_address: None,
            last_heard: None,
            telemetry: Telemetry::default(),
            acks: Vec::new(),
            closed: None,
            counts: LinkCounts::default(),
            sequence: 0,
            signer: signing_key.map(signer),
            checker: signing_key.map(signer),
        }
    }

    pub fn config(&self) -> &LinkConfig {
        &self.config
    }

    /// The locked autopilot's (system id, component id).
    pub fn autopilot(&self) -> Option<(u8, u8)> {
        self.autopilot
    }

    pub fn telemetry(&self) -> &Telemetry {
        &self.telemetry
    }

    /// What was received and dropped so far.
    pub fn counts(&self) -> LinkCounts {
        LinkCounts {
            signing: self.checker.as_ref().map(|c| c.counts),
            ..self.counts
        }
    }

    /// The watchdog at `now`: an error once the autopilot has been silent longer than the
    /// timeout, or the transport failed.
    pub fn check(&self, now: Duration) -> Result<(), LinkError> {
        if let Some(reason) = &self.closed {
            return Err(LinkError::Closed(reason.clone()));
        }
        let age_s = self
            .last_heard
            .map_or(0.0, |t| now.saturating_sub(t).as_secs_f64());
        if age_s > self.config.autopilot_timeout_s {
            return Err(LinkError::AutopilotSilent(age_s));
        }
        Ok(())
    }

    /// The transport failed for `reason`: every wait ends with it.
    pub fn close(&mut self, reason: String) {
        self.closed = Some(reason);
    }

    /// Why the transport failed, if it has.
    pub fn closed(&self) -> Option<&str> {
        self.closed.as_deref()
    }

    /// The newest ACK of `command` since it was last taken or cleared, taken.
    pub fn take_ack(&mut self, command: MavCmd) -> Option<MavResult> {
        let i = self.acks.iter().position(|(c, _)| *c == command)?;
        Some(self.acks.remove(i).1)
    }

    /// Forgets the ACKs of `command` (before a new try).
    pub fn clear_ack(&mut self, command: MavCmd) {
        self.acks.retain(|(c, _)| *c != command);
    }

    /// Frames that could not be decoded, skipped.
    pub fn count_malformed(&mut self, frames: u64) {
        self.counts.malformed += frames;
    }

    /// `message` as our next frame, signed at `unix_us` with a key.
    pub fn outgoing(&mut self, message: &MavMessage, unix_us: u64) -> Outgoing {
        let header = MavHeader {
            system_id: u32::from(self.config.system_id),
            component_id: self.config.component_id,
            sequence: self.sequence,
        };
        self.sequence = self.sequence.wrapping_add(1);
        let mut unsigned = MAVLinkV2MessageRaw::new();
        unsigned.serialize_message(header, message);
        let wire = match &mut self.signer {
            Some(signer) => signer.sign(header, message, unix_us),
            None => unsigned,
        };
        Outgoing { wire, unsigned }
    }

    /// One datagram of a `udpin:` link from `from`: every frame in it.
    pub fn receive_datagram(
        &mut self,
        datagram: &[u8],
        from: SocketAddr,
        now: Duration,
        unix_us: u64,
    ) -> Vec<Received> {
        let decoded = decode(datagram);
        self.count_malformed(decoded.malformed as u64);
        decoded
            .frames
            .iter()
            .map(|(_, message, raw)| self.receive(raw, message, Some(from), now, unix_us))
            .collect()
    }

    /// One decoded frame (`from`: its sender's address on a `udpin:` link) at `now`, its
    /// signature checked at `unix_us`.
    pub fn receive(
        &mut self,
        raw: &MAVLinkMessageRaw,
        message: &MavMessage,
        from: Option<SocketAddr>,
        now: Duration,
        unix_us: u64,
    ) -> Received {
        let mut received = Received {
            heard: Heard::Rejected,
            tlog_frame: None,
            locked_address: None,
        };
        if !self.signature_ok(raw, unix_us) {
            return received;
        }
        received.tlog_frame = Some(unsigned_bytes(raw, message));
        let source = (raw.system_id().min(255) as u8, raw.component_id());
        if self.autopilot.is_none() {
            if let MavMessage::HEARTBEAT(h) = message {
                if source.1 == AUTOPILOT_COMPONENT_ID
                    && h.autopilot == MavAutopilot::MAV_AUTOPILOT_PX4
                {
                    tracing::info!(
                        system_id = source.0,
                        component_id = source.1,
                        ?from,
                        "locked onto the PX4 autopilot"
                    );
                    self.autopilot = Some(source);
                    self.autopilot_address = from;
                    received.locked_address = from;
                }
            }
        }
        // On UDP the autopilot is its ids *and* its address: the same ids from elsewhere are
        // somebody else's.
        let from_locked_address = match (self.autopilot_address, from) {
            (Some(locked), Some(from)) => locked == from,
            _ => true,
        };
        if self.autopilot != Some(source) || !from_locked_address {
            received.heard = self.from_other(source, message);
            return received;
        }
        received.heard = Heard::Autopilot;
        self.counts.from_autopilot += 1;
        self.last_heard = Some(now);
        match message {
            MavMessage::COMMAND_ACK(ack)
                if ack.target_system == 0 || ack.target_system == self.config.system_id =>
            {
                self.clear_ack(ack.command);
                self.acks.push((ack.command, ack.result));
            }
            MavMessage::STATUSTEXT(text) => {
                let text = String::from_utf8_lossy(text.text.as_ref())
                    .trim_end_matches('\0')
                    .to_string();
                tracing::info!(%text, "autopilot says");
            }
            _ => {}
        }
        self.telemetry.update(message);
        received
    }

    /// With a key: whether `raw` is correctly signed and fresh at `unix_us`; a rejection is
    /// logged.
    fn signature_ok(&mut self, raw: &MAVLinkMessageRaw, unix_us: u64) -> bool {
        let Some(checker) = &mut self.checker else {
            return true;
        };
        let verdict = checker.check(raw, unix_us);
        if verdict.accepted() {
            return true;
        }
        let rejected = checker.counts.rejected();
        let source = (raw.system_id(), raw.component_id());
        if worth_logging(rejected) {
            tracing::info!(
                ?source,
                ?verdict,
                rejected,
                "frame rejected by signing: dropped"
            );
        } else {
            tracing::debug!(
                ?source,
                ?verdict,
                rejected,
                "frame rejected by signing: dropped"
            );
        }
        false
    }

    /// A message from anyone but the locked autopilot: a ground station's is counted
    /// (commands at info level), anything else is dropped. Before the lock, the autopilot's own
    /// other messages (compid 1) are dropped uncounted.
    fn from_other(&mut self, source: (u8, u8), message: &MavMessage) -> Heard {
        let name = message.message_name();
        if self.config.ground_station_ids.contains(&source.0) {
            self.counts.from_ground_stations += 1;
            let target = match message {
                MavMessage::COMMAND_LONG(c) => {
                    Some((c.target_system, c.target_component, c.command))
                }
                MavMessage::COMMAND_INT(c) => {
                    Some((c.target_system, c.target_component, c.command))
                }
                _ => None,
            };
            if let Some((system, component, command)) = target {
                let ours = |id, our_id| id == 0 || id == our_id;
                if ours(system, self.config.system_id) && ours(component, self.config.component_id)
                {
                    self.counts.ground_station_commands += 1;
                    tracing::info!(
                        ?source,
                        ?command,
                        "ground station command: the companion acts on none"
                    );
                }
            }
            return Heard::GroundStation;
        }
        if self.autopilot.is_none() && source.1 == AUTOPILOT_COMPONENT_ID {
            tracing::debug!(
                ?source,
                message = name,
                "not an autopilot heartbeat: dropped"
            );
            return Heard::Dropped;
        }
        self.counts.dropped_foreign += 1;
        let dropped = self.counts.dropped_foreign;
        if worth_logging(dropped) {
            tracing::info!(
                ?source,
                message = name,
                dropped,
                "message from another system or component dropped"
            );
        } else {
            tracing::debug!(
                ?source,
                message = name,
                dropped,
                "message from another system or component dropped"
            );
        }
        Heard::Dropped
    }
}

/// `raw` as the tlog keeps it: a signed frame re-serialised without its signature.
fn unsigned_bytes(raw: &MAVLinkMessageRaw, message: &MavMessage) -> Vec<u8> {
    match raw {
        MAVLinkMessageRaw::V1(f) => f.raw_bytes().to_vec(),
        MAVLinkMessageRaw::V2(f) if f.incompatibility_flags() & IFLAG_SIGNED == 0 => {
            f.raw_bytes().to_vec()
        }
        MAVLinkMessageRaw::V2(f) => {
            let mut unsigned = MAVLinkV2MessageRaw::new();
            let header = MavHeader {
                system_id: f.system_id(),
                component_id: f.component_id(),
                sequence: f.sequence(),
            };
            unsigned.serialize_message(header, message);
            unsigned.raw_bytes().to_vec()
        }
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::link::telemetry::Px4Mode;

    pub(crate) fn frame(source: (u8, u8), message: &MavMessage) -> Vec<u8> {
        let mut raw = MAVLinkV2MessageRaw::new();
        raw.serialize_message(
            MavHeader {
                system_id: u32::from(source.0),
                component_id: source.1,
                sequence: 0,
            },
            message,
        );
        raw.raw_bytes().to_vec()
    }

    pub(crate) fn px4_heartbeat(custom_mode: u32, base_mode: u8) -> MavMessage {
        MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode,
            mavtype: MavType::MAV_TYPE_QUADROTOR,
            autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
            base_mode: MavModeFlag::from_bits_truncate(base_mode),
            system_status: MavState::MAV_STATE_STANDBY,
            mavlink_version: 3,
        })
    }

    fn extended_sys_state(landed_state: MavLandedState) -> MavMessage {
        MavMessage::EXTENDED_SYS_STATE(EXTENDED_SYS_STATE_DATA {
            vtol_state: MavVtolState::MAV_VTOL_STATE_UNDEFINED,
            landed_state,
        })
    }

    fn ack(command: MavCmd, result: MavResult) -> MavMessage {
        MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
            command,
            result,
            target_system: 1,
            target_component: 191,
            ..COMMAND_ACK_DATA::DEFAULT
        })
    }

    const PX4: &str = "127.0.0.1:14580";
    const SPOOFER: &str = "127.0.0.1:14999";
    /// Unix time of the test's frames, µs.
    const UNIX_US: u64 = 1_700_000_000_000_000;

    /// The core fed whole datagrams at made-up times.
    struct Fed {
        core: LinkCore,
    }

    impl Fed {
        fn new(config: LinkConfig, key: Option<&SigningKey>) -> Self {
            Self {
                core: LinkCore::new(config, key),
            }
        }

        fn datagram(&mut self, from: &str, bytes: &[u8], now_ms: u64) -> Vec<Received> {
            self.core.receive_datagram(
                bytes,
                from.parse().unwrap(),
                Duration::from_millis(now_ms),
                UNIX_US + now_ms * 1_000,
            )
        }

        fn heard(&mut self, from: &str, source: (u8, u8), m: &MavMessage, now_ms: u64) -> Heard {
            let received = self.datagram(from, &frame(source, m), now_ms);
            assert_eq!(received.len(), 1);
            received[0].heard
        }
    }

    #[test]
    fn locks_onto_the_first_px4_heartbeat_and_drops_strangers_and_spoofers() {
        let mut link = Fed::new(LinkConfig::default(), None);
        let hold = px4_heartbeat(0x0304_0000, 29);
        let offboard_armed = px4_heartbeat(393_216, 157);
        // A stranger (compid 190) and a non-PX4 autopilot do not lock the link.
        assert_eq!(link.heard(PX4, (255, 190), &hold, 0), Heard::GroundStation);
        assert_eq!(link.heard(PX4, (3, 190), &hold, 0), Heard::Dropped);
        let MavMessage::HEARTBEAT(mut ardupilot) = hold.clone() else {
            unreachable!()
        };
        ardupilot.autopilot = MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA;
        let ardupilot = MavMessage::HEARTBEAT(ardupilot);
        assert_eq!(link.heard(PX4, (1, 1), &ardupilot, 0), Heard::Dropped);
        assert_eq!(link.core.autopilot(), None);
        let received = link.datagram(PX4, &frame((1, 1), &hold), 10);
        assert_eq!(received[0].heard, Heard::Autopilot);
        assert_eq!(received[0].locked_address, Some(PX4.parse().unwrap()));
        assert_eq!(
            received[0].tlog_frame.as_deref(),
            Some(&frame((1, 1), &hold)[..])
        );
        assert_eq!(link.core.autopilot(), Some((1, 1)));
        // Another system's OFFBOARD heartbeat, and the autopilot's ids from another address,
        // change nothing we believe.
        assert_eq!(link.heard(PX4, (2, 1), &offboard_armed, 20), Heard::Dropped);
        assert_eq!(
            link.heard(SPOOFER, (1, 1), &offboard_armed, 30),
            Heard::Dropped
        );
        let heartbeat = link.core.telemetry().heartbeat.unwrap();
        assert_eq!((heartbeat.mode, heartbeat.armed), (Px4Mode::Hold, false));
        let on_ground = extended_sys_state(MavLandedState::MAV_LANDED_STATE_ON_GROUND);
        assert_eq!(link.heard(PX4, (1, 1), &on_ground, 40), Heard::Autopilot);
        assert_eq!(
            link.core.telemetry().landed_state,
            Some(MavLandedState::MAV_LANDED_STATE_ON_GROUND)
        );
        let counts = link.core.counts();
        assert_eq!(
            (
                counts.from_autopilot,
                counts.from_ground_stations,
                counts.dropped_foreign
            ),
            (2, 1, 3),
            "the stranger, the other system, the spoofer; ArduPilot's compid 1 uncounted"
        );
    }

    #[test]
    fn the_watchdog_fires_after_the_timeout_of_silence_and_a_spoofer_keeps_nothing_alive() {
        let config = LinkConfig {
            autopilot_timeout_s: 0.6,
            ..LinkConfig::default()
        };
        let mut link = Fed::new(config, None);
        assert!(
            link.core.check(Duration::from_secs(100)).is_ok(),
            "not armed before the lock"
        );
        link.heard(PX4, (1, 1), &px4_heartbeat(0x0304_0000, 29), 0);
        // Telemetry without heartbeats keeps it alive; the same ids from elsewhere do not.
        let attitude = MavMessage::ATTITUDE(ATTITUDE_DATA::DEFAULT);
        for t_ms in (100..=1_200).step_by(100) {
            assert_eq!(link.heard(PX4, (1, 1), &attitude, t_ms), Heard::Autopilot);
        }
        assert!(link.core.check(Duration::from_millis(1_800)).is_ok());
        for t_ms in (1_300..=2_000).step_by(100) {
            assert_eq!(link.heard(SPOOFER, (1, 1), &attitude, t_ms), Heard::Dropped);
        }
        match link.core.check(Duration::from_millis(1_801)) {
            Err(LinkError::AutopilotSilent(age_s)) => assert!((age_s - 0.601).abs() < 1e-9),
            other => panic!("{other:?}"),
        }
        link.core.close("socket gone".into());
        assert!(matches!(
            link.core.check(Duration::ZERO),
            Err(LinkError::Closed(_))
        ));
    }

    #[test]
    fn acks_addressed_to_us_are_kept_per_command_until_taken() {
        let mut link = Fed::new(LinkConfig::default(), None);
        link.heard(PX4, (1, 1), &px4_heartbeat(0x0304_0000, 29), 0);
        let arm = MavCmd::MAV_CMD_COMPONENT_ARM_DISARM;
        let mode = MavCmd::MAV_CMD_DO_SET_MODE;
        link.heard(PX4, (1, 1), &ack(arm, MavResult::MAV_RESULT_IN_PROGRESS), 1);
        link.heard(PX4, (1, 1), &ack(arm, MavResult::MAV_RESULT_ACCEPTED), 2);
        let MavMessage::COMMAND_ACK(mut other) = ack(mode, MavResult::MAV_RESULT_ACCEPTED) else {
            unreachable!()
        };
        other.target_system = 7;
        link.heard(PX4, (1, 1), &MavMessage::COMMAND_ACK(other), 3);
        assert_eq!(link.core.take_ack(mode), None, "another system's ACK");
        assert_eq!(
            link.core.take_ack(arm),
            Some(MavResult::MAV_RESULT_ACCEPTED)
        );
        assert_eq!(link.core.take_ack(arm), None);
        link.heard(PX4, (1, 1), &ack(arm, MavResult::MAV_RESULT_DENIED), 4);
        link.core.clear_ack(arm);
        assert_eq!(link.core.take_ack(arm), None);
        // A ground station's ACK is not the autopilot's.
        link.heard(
            PX4,
            (255, 190),
            &ack(arm, MavResult::MAV_RESULT_ACCEPTED),
            5,
        );
        assert_eq!(link.core.take_ack(arm), None);
    }

    #[test]
    fn ground_station_commands_to_us_are_counted_and_not_acted_on() {
        let mut link = Fed::new(LinkConfig::default(), None);
        let command = |target_system, target_component| {
            MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
                target_system,
                target_component,
                command: MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
                ..COMMAND_LONG_DATA::DEFAULT
            })
        };
        for target in [(1, 191), (0, 0), (1, 1), (2, 191)] {
            assert_eq!(
                link.heard(PX4, (255, 190), &command(target.0, target.1), 0),
                Heard::GroundStation
            );
        }
        let counts = link.core.counts();
        assert_eq!(
            (counts.from_ground_stations, counts.ground_station_commands),
            (4, 2)
        );
    }

    #[test]
    fn a_datagram_of_several_frames_is_taken_frame_by_frame_and_garbage_is_counted() {
        let mut link = Fed::new(LinkConfig::default(), None);
        let mut datagram = frame((1, 1), &px4_heartbeat(0x0304_0000, 29));
        datagram.extend(frame((1, 1), &MavMessage::ATTITUDE(ATTITUDE_DATA::DEFAULT)));
        let heard: Vec<Heard> = link
            .datagram(PX4, &datagram, 0)
            .iter()
            .map(|r| r.heard)
            .collect();
        assert_eq!(heard, [Heard::Autopilot, Heard::Autopilot]);
        assert!(link.datagram(PX4, b"not mavlink", 1).is_empty());
        assert_eq!(link.core.counts().malformed, 1);
        assert_eq!(link.core.counts().from_autopilot, 2);
    }

    #[test]
    fn with_a_key_only_signed_fresh_frames_are_heard() {
        let key = SigningKey::from_bytes([9; 32]);
        let config = LinkConfig {
            ground_station_ids: vec![250],
            ..LinkConfig::default()
        };
        let mut link = Fed::new(config, Some(&key));
        let mut px4 = Signer::new(key.clone(), 1, false);
        let mut stranger = Signer::new(SigningKey::from_bytes([8; 32]), 1, false);
        let signed = |s: &mut Signer, source: (u8, u8), m: &MavMessage, t_ms: u64| {
            let header = MavHeader {
                system_id: u32::from(source.0),
                component_id: source.1,
                sequence: 0,
            };
            s.sign(header, m, UNIX_US + t_ms * 1_000)
                .raw_bytes()
                .to_vec()
        };
        let hold = px4_heartbeat(0x0304_0000, 29);
        // Unsigned and wrongly signed heartbeats of a PX4 do not lock the link.
        let unsigned = link.datagram(PX4, &frame((1, 1), &hold), 0);
        assert_eq!(
            (unsigned[0].heard, unsigned[0].tlog_frame.is_none()),
            (Heard::Rejected, true)
        );
        let wrong = signed(&mut stranger, (1, 1), &hold, 1);
        assert_eq!(link.datagram(PX4, &wrong, 1)[0].heard, Heard::Rejected);
        assert_eq!(link.core.autopilot(), None);
        let first = signed(&mut px4, (1, 1), &hold, 2);
        let locked = link.datagram(PX4, &first, 2);
        assert_eq!(locked[0].heard, Heard::Autopilot);
        // The tlog keeps the frame without its signature.
        let tlogged = locked[0].tlog_frame.clone().unwrap();
        assert_eq!(tlogged.len(), first.len() - 13);
        assert_eq!(link.core.autopilot(), Some((1, 1)));
        // A replay, an unsigned ON_GROUND, a ground station's and a stranger's correctly
        // signed ON_GROUND: none reaches the telemetry.
        assert_eq!(link.datagram(PX4, &first, 3)[0].heard, Heard::Rejected);
        let on_ground = extended_sys_state(MavLandedState::MAV_LANDED_STATE_ON_GROUND);
        assert_eq!(
            link.datagram(PX4, &frame((1, 1), &on_ground), 4)[0].heard,
            Heard::Rejected
        );
        let gcs = signed(&mut px4, (250, 190), &on_ground, 5);
        assert_eq!(link.datagram(PX4, &gcs, 5)[0].heard, Heard::GroundStation);
        let foreign = signed(&mut px4, (42, 1), &on_ground, 6);
        assert_eq!(link.datagram(PX4, &foreign, 6)[0].heard, Heard::Dropped);
        assert_eq!(link.core.telemetry().landed_state, None);
        let in_air = extended_sys_state(MavLandedState::MAV_LANDED_STATE_IN_AIR);
        link.datagram(PX4, &signed(&mut px4, (1, 1), &in_air, 7), 7);
        assert_eq!(
            link.core.telemetry().landed_state,
            Some(MavLandedState::MAV_LANDED_STATE_IN_AIR)
        );
        let counts = link.core.counts();
        let signing = counts.signing.expect("signing counts");
        assert_eq!(
            (
                signing.accepted,
                signing.unsigned_rejected,
                signing.bad_signature,
                signing.replayed
            ),
            (4, 2, 1, 1),
            "{counts:?}"
        );
        assert_eq!(
            (
                counts.from_autopilot,
                counts.from_ground_stations,
                counts.dropped_foreign
            ),
            (2, 1, 1)
        );
        // What the link sends verifies with the key; the tlog's copy is unsigned.
        let out = link.core.outgoing(&hold, UNIX_US + 8_000);
        let raw = mavlink::MavlinkReader::new(out.wire.raw_bytes())
            .read_any_raw_message::<MavMessage>()
            .unwrap();
        let mut checker = Signer::new(key, 1, true);
        assert_eq!(
            checker.check(&raw, UNIX_US + 8_000),
            mavwire::signing::Verdict::Accepted
        );
        assert_eq!(out.unsigned.incompatibility_flags() & IFLAG_SIGNED, 0);
    }

    #[test]
    fn frames_sent_count_their_sequence_up_and_wrap() {
        let mut core = LinkCore::new(LinkConfig::default(), None);
        let hold = px4_heartbeat(0, 0);
        let sequences: Vec<u8> = (0..258)
            .map(|_| core.outgoing(&hold, UNIX_US).wire.sequence())
            .collect();
        assert_eq!(&sequences[..3], [0, 1, 2]);
        assert_eq!(&sequences[255..], [255, 0, 1]);
        let first = core.outgoing(&hold, UNIX_US).wire;
        assert_eq!((first.system_id(), first.component_id()), (1, 191));
    }
}
