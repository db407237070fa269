//! The link core (MAVSDK's `core/` in small): owns the connection and its receive thread, locks
//! onto the autopilot (the first HEARTBEAT from compid 1 with autopilot PX4), keeps a telemetry
//! cache, watches the autopilot's heartbeat, sends its own HEARTBEAT at 1 Hz as an onboard
//! controller (compid 191), and sends COMMAND_LONG with an ACK wait and retries. Parts (offboard,
//! the flight logic) send through it and own no socket. Every frame in and out goes to the tlog,
//! if one is open (signed frames without their signature, as the MAVLink spec advises).
//!
//! Who is heard: with a signing key ([`mavwire::signing`]) everything sent is signed and every received
//! frame must be correctly signed and fresh. Then only the locked autopilot's messages reach the
//! telemetry and the command ACKs; messages from a configured ground station (system ids in
//! [`LinkConfig::ground_station_ids`]) are accepted and logged, but the companion acts on no
//! command; anything else is dropped. Every drop is counted ([`LinkCounts`]) and logged at
//! info level for the 1st, 2nd, 4th, 8th... of its kind (the rest at debug level).

use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use lvs::track::VehicleState;
use mavlink::dialects::common::*;
use mavlink::error::MessageReadError;
use mavlink::{MAVLinkMessageRaw, MAVLinkV2MessageRaw, MavHeader, Message};
use mavwire::datagram::decode;
use mavwire::px4::{
    self, unix_us, CustomMode, AUTOPILOT_COMPONENT_ID, FORCE_ARM_DISARM_MAGIC,
    ONBOARD_COMPUTER_COMPONENT_ID,
};
use mavwire::signing::{Signer, SigningCounts, SigningKey, IFLAG_SIGNED};
pub use mavwire::tlog::Tlog;
use nalgebra::{UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::address::{Connection, MavlinkAddress, UdpIn};

/// HEARTBEAT.base_mode bit: armed.
const SAFETY_ARMED: u8 = 128;
/// HEARTBEAT.base_mode bit: custom mode enabled (DO_SET_MODE param 1).
const CUSTOM_MODE_ENABLED: f32 = 1.0;
/// The signing link id of what the companion sends (its only link).
pub const SIGNING_LINK_ID: u8 = 0;

/// The link's settings (part of the flight configuration).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LinkConfig {
    /// Our system id: the vehicle's (components of one vehicle share it).
    pub system_id: u8,
    /// Our component id (191, MAV_COMP_ID_ONBOARD_COMPUTER).
    pub component_id: u8,
    /// The autopilot counts as lost after this long without any message from it, seconds
    /// (MAVSDK waits 3 s for a HEARTBEAT; its telemetry streams at 4-50 Hz, so 10 % loss drops
    /// three heartbeats in a row once in ~1,000 s but never silences the whole link for 3 s).
    pub autopilot_timeout_s: f64,
    /// How long one try of a command waits for its COMMAND_ACK, seconds (MAVSDK: 0.5).
    pub command_timeout_s: f64,
    /// Tries of a command before giving up (MAVSDK: 3; at 10 % loss each way a try fails 19 %
    /// of the time, so 3 tries lose one command of 150 and a flight sends four or more; 5 lose
    /// one of 4,000).
    pub command_tries: u32,
    /// System ids of the ground stations whose messages are accepted (QGroundControl's and
    /// MAVProxy's 255). Every other system but the autopilot's is dropped.
    pub ground_station_ids: Vec<u8>,
}

impl Default for LinkConfig {
    fn default() -> Self {
        Self {
            system_id: 1,
            component_id: ONBOARD_COMPUTER_COMPONENT_ID,
            autopilot_timeout_s: 3.0,
            command_timeout_s: 0.5,
            command_tries: 5,
            ground_station_ids: vec![255],
        }
    }
}

/// What can go wrong on the link.
#[derive(Debug, Error)]
pub enum LinkError {
    #[error(transparent)]
    Address(#[from] crate::address::AddressError),
    #[error("no PX4 autopilot heartbeat (compid 1) within {0:.1} s")]
    NoAutopilot(f64),
    #[error("autopilot lost: nothing heard from it for {0:.1} s")]
    AutopilotSilent(f64),
    #[error("the link failed: {0}")]
    Closed(String),
    #[error("cannot send {message}: {reason}")]
    Send {
        message: &'static str,
        reason: String,
    },
    #[error("{command:?}: no COMMAND_ACK after {tries} tries")]
    CommandTimeout { command: MavCmd, tries: u32 },
    #[error("{command:?} refused by the autopilot: {result:?}")]
    CommandRefused { command: MavCmd, result: MavResult },
    #[error("dry run: {0:?} is never sent")]
    DryRun(MavCmd),
    #[error("cannot write the tlog: {0}")]
    Tlog(std::io::Error),
}

/// PX4's flight modes as HEARTBEAT.custom_mode carries them (main << 16 | sub << 24).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub enum Px4Mode {
    Manual,
    Altctl,
    Posctl,
    /// AUTO.LOITER.
    Hold,
    Takeoff,
    Land,
    /// AUTO.RTL.
    Return,
    Mission,
    Offboard,
    /// Any other (main, sub).
    Other(u8, u8),
}

impl Px4Mode {
    pub fn from_custom_mode(custom_mode: u32) -> Self {
        use px4::{auto_sub_mode as sub, main_mode as main};
        let mode = CustomMode::from_u32(custom_mode);
        match (mode.main, mode.sub) {
            (main::MANUAL, _) => Self::Manual,
            (main::ALTCTL, _) => Self::Altctl,
            (main::POSCTL, _) => Self::Posctl,
            (main::AUTO, sub::TAKEOFF) => Self::Takeoff,
            (main::AUTO, sub::LOITER) => Self::Hold,
            (main::AUTO, sub::MISSION) => Self::Mission,
            (main::AUTO, sub::RTL) => Self::Return,
            (main::AUTO, sub::LAND) => Self::Land,
            (main::OFFBOARD, _) => Self::Offboard,
            (main, sub) => Self::Other(main, sub),
        }
    }

    /// The custom mode MAV_CMD_DO_SET_MODE asks for.
    pub fn custom_mode(self) -> CustomMode {
        use px4::{auto_sub_mode as sub, main_mode as main};
        let (main, sub) = match self {
            Self::Manual => (main::MANUAL, 0),
            Self::Altctl => (main::ALTCTL, 0),
            Self::Posctl => (main::POSCTL, 0),
            Self::Takeoff => (main::AUTO, sub::TAKEOFF),
            Self::Hold => (main::AUTO, sub::LOITER),
            Self::Mission => (main::AUTO, sub::MISSION),
            Self::Return => (main::AUTO, sub::RTL),
            Self::Land => (main::AUTO, sub::LAND),
            Self::Offboard => (main::OFFBOARD, 0),
            Self::Other(main, sub) => (main, sub),
        };
        CustomMode { main, sub }
    }
}

/// The autopilot's last HEARTBEAT.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AutopilotHeartbeat {
    pub mode: Px4Mode,
    pub armed: bool,
    pub system_status: MavState,
}

/// The newest value of each message the flight logic reads.
#[derive(Debug, Clone, Default)]
pub struct Telemetry {
    pub heartbeat: Option<AutopilotHeartbeat>,
    pub landed_state: Option<MavLandedState>,
    pub local_position: Option<LOCAL_POSITION_NED_DATA>,
    /// Rangefinder distance, metres (DISTANCE_SENSOR.current_distance / 100); None while it
    /// reads out of range (at max_distance or signal_quality 1, "invalid", as `sitl` sends it).
    pub range_m: Option<f32>,
    pub attitude: Option<ATTITUDE_DATA>,
    pub global_position: Option<GLOBAL_POSITION_INT_DATA>,
    /// The autopilot's boot time from its newest timestamped message, seconds: the clock of the
    /// flight logic's timers (the simulation's time under `sitl`, as the camera frames').
    pub autopilot_time_s: Option<f64>,
}

impl Telemetry {
    /// The vehicle as the observation needs it (level and still for what has not arrived).
    pub fn vehicle(&self) -> VehicleState {
        VehicleState {
            attitude: self
                .attitude
                .as_ref()
                .map_or(UnitQuaternion::identity(), |a| {
                    UnitQuaternion::from_euler_angles(a.roll.into(), a.pitch.into(), a.yaw.into())
                }),
            velocity_ned_m_s: self.local_position.as_ref().map_or(Vector3::zeros(), |p| {
                Vector3::new(p.vx.into(), p.vy.into(), p.vz.into())
            }),
            range_m: self.range_m.map(f64::from),
        }
    }

    fn note_boot_ms(&mut self, time_boot_ms: u32) {
        let t_s = f64::from(time_boot_ms) / 1000.0;
        self.autopilot_time_s = Some(self.autopilot_time_s.map_or(t_s, |old| old.max(t_s)));
    }

    /// Updates the cache from one message of the autopilot.
    pub fn update(&mut self, message: &MavMessage) {
        match message {
            MavMessage::HEARTBEAT(h) => {
                self.heartbeat = Some(AutopilotHeartbeat {
                    mode: Px4Mode::from_custom_mode(h.custom_mode),
                    armed: h.base_mode.bits() & SAFETY_ARMED != 0,
                    system_status: h.system_status,
                })
            }
            MavMessage::EXTENDED_SYS_STATE(s) => self.landed_state = Some(s.landed_state),
            MavMessage::LOCAL_POSITION_NED(p) => {
                self.note_boot_ms(p.time_boot_ms);
                self.local_position = Some(p.clone());
            }
            MavMessage::DISTANCE_SENSOR(d) => {
                self.note_boot_ms(d.time_boot_ms);
                let valid = d.current_distance < d.max_distance && d.signal_quality != 1;
                self.range_m = valid.then(|| f32::from(d.current_distance) / 100.0);
            }
            MavMessage::ATTITUDE(a) => {
                self.note_boot_ms(a.time_boot_ms);
                self.attitude = Some(a.clone());
            }
            MavMessage::GLOBAL_POSITION_INT(g) => {
                self.note_boot_ms(g.time_boot_ms);
                self.global_position = Some(g.clone());
            }
            _ => {}
        }
    }
}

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
    pub signing: Option<SigningCounts>,
}

/// Rate limit of the drop logs: the 1st, 2nd, 4th, 8th... drop of a kind is logged at info.
fn worth_logging(count: u64) -> bool {
    count.is_power_of_two()
}

#[derive(Default)]
struct State {
    autopilot: Option<(u8, u8)>,
    /// When the autopilot was last heard (any message of its, from its address).
    last_heard: Option<Instant>,
    telemetry: Telemetry,
    /// The newest COMMAND_ACK for each command id since it was last sent.
    acks: Vec<(MavCmd, MavResult)>,
    closed: Option<String>,
    counts: LinkCounts,
}

struct Inner {
    connection: Connection,
    config: LinkConfig,
    /// Commands and setpoints are refused (the dry run).
    read_only: bool,
    state: Mutex<State>,
    changed: Condvar,
    tlog: Mutex<Option<Tlog>>,
    /// The sequence number of the next frame, and the signer (it owns the signing timestamps)
    /// under the same lock, so frames leave in the order of both.
    sender: Mutex<(u8, Option<Signer>)>,
    /// With a key: checks every received frame.
    checker: Option<Mutex<Signer>>,
    stop: AtomicBool,
    started: Instant,
    sent: AtomicU64,
}

impl Inner {
    fn state(&self) -> MutexGuard<'_, State> {
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }

    fn log_frame(&self, bytes: &[u8]) {
        let mut tlog = self.tlog.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(t) = tlog.as_mut() {
            if let Err(e) = t.write(unix_us(), bytes) {
                tracing::error!(error = %e, "tlog write failed; the tlog is closed");
                *tlog = None;
            }
        }
    }

    fn send(&self, message: &MavMessage) -> Result<(), LinkError> {
        let mut unsigned = MAVLinkV2MessageRaw::new();
        let raw = {
            let mut sender = self.sender.lock().unwrap_or_else(|e| e.into_inner());
            let (sequence, signer) = &mut *sender;
            let header = MavHeader {
                system_id: u32::from(self.config.system_id),
                component_id: self.config.component_id,
                sequence: *sequence,
            };
            *sequence = sequence.wrapping_add(1);
            unsigned.serialize_message(header, message);
            match signer {
                Some(signer) => signer.sign(header, message, unix_us()),
                None => unsigned.clone(),
            }
        };
        let bytes = self
            .connection
            .send(&raw)
            .map_err(|reason| LinkError::Send {
                message: message.message_name(),
                reason,
            })?;
        // 0 bytes: a udpin link not locked yet has nowhere to send.
        if bytes > 0 {
            self.log_frame(unsigned.raw_bytes());
            self.sent.fetch_add(1, Ordering::Relaxed);
        }
        Ok(())
    }

    fn receive_loop(&self) {
        let timed_out = |e: &std::io::Error| {
            matches!(
                e.kind(),
                std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
            )
        };
        let mut buffer = vec![0u8; UdpIn::MAX_DATAGRAM_BYTES];
        while !self.stop.load(Ordering::Relaxed) {
            let failure = match &self.connection {
                Connection::UdpIn(u) => match u.recv(&mut buffer) {
                    Ok((n, from)) => {
                        self.receive_datagram(&buffer[..n], from);
                        None
                    }
                    Err(e) if timed_out(&e) => None,
                    // An ICMP "port unreachable" from an earlier send: the peer is not up.
                    Err(e) if e.kind() == std::io::ErrorKind::ConnectionRefused => None,
                    Err(e) => Some(e.to_string()),
                },
                Connection::Transport(c) => match c.recv_raw() {
                    Ok(raw) => {
                        match MavMessage::parse(raw.version(), raw.message_id(), raw.payload()) {
                            Ok(message) => self.handle(&raw, &message, None),
                            Err(_) => self.state().counts.malformed += 1,
                        }
                        None
                    }
                    Err(MessageReadError::Io(e)) if timed_out(&e) => None,
                    Err(MessageReadError::Parse(e)) => {
                        self.state().counts.malformed += 1;
                        tracing::debug!(error = %e, "undecodable MAVLink frame skipped");
                        None
                    }
                    Err(MessageReadError::Io(e)) => Some(e.to_string()),
                },
            };
            if let Some(reason) = failure {
                tracing::error!(error = %reason, "MAVLink link failed");
                self.state().closed = Some(reason);
                self.changed.notify_all();
                return;
            }
        }
    }

    /// One datagram of a `udpin:` link from `from`: every frame in it, handled.
    fn receive_datagram(&self, datagram: &[u8], from: SocketAddr) {
        let decoded = decode(datagram);
        if decoded.malformed > 0 {
            self.state().counts.malformed += decoded.malformed as u64;
        }
        for (_, message, raw) in &decoded.frames {
            self.handle(raw, message, Some(from));
        }
    }

    /// With a key: whether `raw` is correctly signed and fresh; a rejection is logged.
    fn signature_ok(&self, raw: &MAVLinkMessageRaw) -> bool {
        let Some(checker) = &self.checker else {
            return true;
        };
        let mut checker = checker.lock().unwrap_or_else(|e| e.into_inner());
        let verdict = checker.check(raw, unix_us());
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

    /// One decoded frame (`from`: its sender's address on a `udpin:` link).
    fn handle(&self, raw: &MAVLinkMessageRaw, message: &MavMessage, from: Option<SocketAddr>) {
        if !self.signature_ok(raw) {
            return;
        }
        match raw {
            MAVLinkMessageRaw::V1(f) => self.log_frame(f.raw_bytes()),
            MAVLinkMessageRaw::V2(f) if f.incompatibility_flags() & IFLAG_SIGNED == 0 => {
                self.log_frame(f.raw_bytes())
            }
            MAVLinkMessageRaw::V2(f) => {
                let mut unsigned = MAVLinkV2MessageRaw::new();
                let header = MavHeader {
                    system_id: f.system_id(),
                    component_id: f.component_id(),
                    sequence: f.sequence(),
                };
                unsigned.serialize_message(header, message);
                self.log_frame(unsigned.raw_bytes());
            }
        }
        let source = (raw.system_id().min(255) as u8, raw.component_id());
        let udp = match &self.connection {
            Connection::UdpIn(u) => Some(u),
            Connection::Transport(_) => None,
        };
        let mut state = self.state();
        if state.autopilot.is_none() {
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
                    state.autopilot = Some(source);
                    if let (Some(u), Some(from)) = (udp, from) {
                        u.lock(from);
                    }
                }
            }
        }
        // On UDP the autopilot is its ids *and* its address: the same ids from elsewhere are
        // somebody else's.
        let from_locked_address = match (udp.and_then(UdpIn::peer), from) {
            (Some(peer), Some(from)) => peer == from,
            _ => true,
        };
        if state.autopilot != Some(source) || !from_locked_address {
            self.from_other(&mut state, source, message);
            return;
        }
        state.counts.from_autopilot += 1;
        state.last_heard = Some(Instant::now());
        match message {
            MavMessage::COMMAND_ACK(ack)
                if ack.target_system == 0 || ack.target_system == self.config.system_id =>
            {
                state.acks.retain(|(c, _)| *c != ack.command);
                state.acks.push((ack.command, ack.result));
            }
            MavMessage::STATUSTEXT(text) => {
                let text = String::from_utf8_lossy(text.text.as_ref())
                    .trim_end_matches('\0')
                    .to_string();
                tracing::info!(%text, "autopilot says");
            }
            _ => {}
        }
        state.telemetry.update(message);
        drop(state);
        self.changed.notify_all();
    }

    /// A message from anyone but the locked autopilot: a ground station's is logged (commands
    /// at info level), anything else is dropped. Before the lock, the autopilot's own other
    /// messages (compid 1) are dropped uncounted.
    fn from_other(&self, state: &mut State, source: (u8, u8), message: &MavMessage) {
        let name = message.message_name();
        if self.config.ground_station_ids.contains(&source.0) {
            state.counts.from_ground_stations += 1;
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
                    state.counts.ground_station_commands += 1;
                    tracing::info!(
                        ?source,
                        ?command,
                        "ground station command: the companion acts on none"
                    );
                }
            }
            return;
        }
        if state.autopilot.is_none() && source.1 == AUTOPILOT_COMPONENT_ID {
            tracing::debug!(
                ?source,
                message = name,
                "not an autopilot heartbeat: dropped"
            );
            return;
        }
        state.counts.dropped_foreign += 1;
        let dropped = state.counts.dropped_foreign;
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
    }

    fn heartbeat_loop(&self) {
        let heartbeat = MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: 0,
            mavtype: MavType::MAV_TYPE_ONBOARD_CONTROLLER,
            autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
            base_mode: MavModeFlag::empty(),
            system_status: MavState::MAV_STATE_ACTIVE,
            mavlink_version: 3,
        });
        let mut next = Instant::now();
        while !self.stop.load(Ordering::Relaxed) {
            if Instant::now() >= next {
                if let Err(e) = self.send(&heartbeat) {
                    tracing::warn!(error = %e, "own heartbeat not sent");
                }
                if let Some(t) = self.tlog.lock().unwrap_or_else(|e| e.into_inner()).as_mut() {
                    if let Err(e) = t.flush() {
                        tracing::warn!(error = %e, "tlog flush failed");
                    }
                }
                next += Duration::from_secs(1);
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }
}

/// The running link; cheap to share (`Arc`) between the flight logic and its parts.
pub struct Link {
    inner: Arc<Inner>,
    threads: Mutex<Vec<JoinHandle<()>>>,
}

impl Link {
    /// Opens `address`, starts the receive and heartbeat threads. With `read_only` (the dry run)
    /// every command and setpoint is refused here, whatever the caller does. With a signing key
    /// everything sent is signed (link id [`SIGNING_LINK_ID`]) and every frame received must be
    /// correctly signed and fresh.
    pub fn open(
        address: &MavlinkAddress,
        config: LinkConfig,
        tlog: Option<Tlog>,
        read_only: bool,
        signing_key: Option<SigningKey>,
    ) -> Result<Arc<Self>, LinkError> {
        let connection = address.open()?;
        let signer = |key: &SigningKey| Signer::new(key.clone(), SIGNING_LINK_ID, true);
        let inner = Arc::new(Inner {
            connection,
            read_only,
            state: Mutex::new(State::default()),
            changed: Condvar::new(),
            tlog: Mutex::new(tlog),
            sender: Mutex::new((0, signing_key.as_ref().map(signer))),
            checker: signing_key.as_ref().map(|k| Mutex::new(signer(k))),
            config,
            stop: AtomicBool::new(false),
            started: Instant::now(),
            sent: AtomicU64::new(0),
        });
        let rx = Arc::clone(&inner);
        let hb = Arc::clone(&inner);
        let threads = vec![
            std::thread::Builder::new()
                .name("mavlink-rx".into())
                .spawn(move || rx.receive_loop())
                .map_err(|e| LinkError::Closed(e.to_string()))?,
            std::thread::Builder::new()
                .name("mavlink-heartbeat".into())
                .spawn(move || hb.heartbeat_loop())
                .map_err(|e| LinkError::Closed(e.to_string()))?,
        ];
        tracing::info!(%address, config = ?inner.config, read_only, signed = inner.checker.is_some(), "MAVLink link open");
        Ok(Arc::new(Self {
            inner,
            threads: Mutex::new(threads),
        }))
    }

    pub fn config(&self) -> &LinkConfig {
        &self.inner.config
    }

    /// Waits for the autopilot's first heartbeat; its (system id, component id).
    pub fn wait_for_autopilot(&self, timeout: Duration) -> Result<(u8, u8), LinkError> {
        let deadline = Instant::now() + timeout;
        let mut state = self.inner.state();
        loop {
            if let Some(autopilot) = state.autopilot {
                return Ok(autopilot);
            }
            if let Some(reason) = &state.closed {
                return Err(LinkError::Closed(reason.clone()));
            }
            let now = Instant::now();
            if now >= deadline {
                return Err(LinkError::NoAutopilot(timeout.as_secs_f64()));
            }
            state = self
                .inner
                .changed
                .wait_timeout(state, deadline - now)
                .unwrap_or_else(|e| e.into_inner())
                .0;
        }
    }

    /// The watchdog: an error once the autopilot has been silent longer than the timeout, or
    /// the link failed.
    pub fn check(&self) -> Result<(), LinkError> {
        let state = self.inner.state();
        if let Some(reason) = &state.closed {
            return Err(LinkError::Closed(reason.clone()));
        }
        let age_s = state.last_heard.map_or(0.0, |t| t.elapsed().as_secs_f64());
        if age_s > self.inner.config.autopilot_timeout_s {
            return Err(LinkError::AutopilotSilent(age_s));
        }
        Ok(())
    }

    /// A copy of the telemetry cache.
    pub fn telemetry(&self) -> Telemetry {
        self.inner.state().telemetry.clone()
    }

    /// Waits (at most `timeout`) until `condition` holds on the telemetry; returns it then, or
    /// None on timeout. Fails when the watchdog fires.
    pub fn wait_until(
        &self,
        timeout: Duration,
        mut condition: impl FnMut(&Telemetry) -> bool,
    ) -> Result<Option<Telemetry>, LinkError> {
        let deadline = Instant::now() + timeout;
        loop {
            self.check()?;
            let state = self.inner.state();
            if condition(&state.telemetry) {
                return Ok(Some(state.telemetry.clone()));
            }
            let now = Instant::now();
            if now >= deadline {
                return Ok(None);
            }
            let wait = (deadline - now).min(Duration::from_millis(100));
            drop(self.inner.changed.wait_timeout(state, wait));
        }
    }

    /// Handles one datagram as the receive thread of a `udpin:` link does with each one it
    /// reads: the socket-free entry of the fuzz target.
    pub fn receive_datagram(&self, datagram: &[u8], from: SocketAddr) {
        self.inner.receive_datagram(datagram, from);
    }

    /// What was received and dropped so far.
    pub fn counts(&self) -> LinkCounts {
        let signing = self
            .inner
            .checker
            .as_ref()
            .map(|c| c.lock().unwrap_or_else(|e| e.into_inner()).counts);
        LinkCounts {
            signing,
            ..self.inner.state().counts
        }
    }

    /// Our milliseconds since start (the time_boot_ms of what we send).
    pub fn boot_ms(&self) -> u32 {
        self.inner.started.elapsed().as_millis() as u32
    }

    fn autopilot(&self) -> (u8, u8) {
        self.inner
            .state()
            .autopilot
            .unwrap_or((0, AUTOPILOT_COMPONENT_ID))
    }

    /// Sends a setpoint (SET_POSITION_TARGET_LOCAL_NED) to the autopilot; refused in a dry run.
    pub fn send_setpoint(
        &self,
        mut setpoint: SET_POSITION_TARGET_LOCAL_NED_DATA,
    ) -> Result<(), LinkError> {
        if self.inner.read_only {
            return Err(LinkError::Send {
                message: "SET_POSITION_TARGET_LOCAL_NED",
                reason: "dry run".into(),
            });
        }
        (setpoint.target_system, setpoint.target_component) = self.autopilot();
        self.inner
            .send(&MavMessage::SET_POSITION_TARGET_LOCAL_NED(setpoint))
    }

    /// COMMAND_LONG to the autopilot, retried until a final ACK; the result of that ACK
    /// (IN_PROGRESS is not final).
    pub fn command(&self, command: MavCmd, params: [f32; 7]) -> Result<MavResult, LinkError> {
        if self.inner.read_only {
            return Err(LinkError::DryRun(command));
        }
        let (target_system, target_component) = self.autopilot();
        let timeout = Duration::from_secs_f64(self.inner.config.command_timeout_s);
        let tries = self.inner.config.command_tries.max(1);
        for confirmation in 0..tries {
            self.inner.state().acks.retain(|(c, _)| *c != command);
            self.inner
                .send(&MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
                    target_system,
                    target_component,
                    command,
                    confirmation: confirmation.min(255) as u8,
                    param1: params[0],
                    param2: params[1],
                    param3: params[2],
                    param4: params[3],
                    param5: params[4],
                    param6: params[5],
                    param7: params[6],
                }))?;
            let deadline = Instant::now() + timeout;
            let mut state = self.inner.state();
            loop {
                if let Some(i) = state.acks.iter().position(|(c, _)| *c == command) {
                    let (_, result) = state.acks.remove(i);
                    if result != MavResult::MAV_RESULT_IN_PROGRESS {
                        tracing::info!(?command, ?result, "command acknowledged");
                        return Ok(result);
                    }
                }
                if let Some(reason) = &state.closed {
                    return Err(LinkError::Closed(reason.clone()));
                }
                let now = Instant::now();
                if now >= deadline {
                    break;
                }
                state = self
                    .inner
                    .changed
                    .wait_timeout(state, deadline - now)
                    .unwrap_or_else(|e| e.into_inner())
                    .0;
            }
            tracing::warn!(?command, try_ = confirmation + 1, "no COMMAND_ACK yet");
        }
        Err(LinkError::CommandTimeout { command, tries })
    }

    /// A command that must be ACCEPTED.
    pub fn command_accepted(&self, command: MavCmd, params: [f32; 7]) -> Result<(), LinkError> {
        match self.command(command, params)? {
            MavResult::MAV_RESULT_ACCEPTED => Ok(()),
            result => Err(LinkError::CommandRefused { command, result }),
        }
    }

    /// MAV_CMD_DO_SET_MODE to a PX4 mode.
    pub fn set_mode(&self, mode: Px4Mode) -> Result<(), LinkError> {
        let CustomMode { main, sub } = mode.custom_mode();
        tracing::info!(?mode, "requesting mode");
        self.command_accepted(
            MavCmd::MAV_CMD_DO_SET_MODE,
            [
                CUSTOM_MODE_ENABLED,
                f32::from(main),
                f32::from(sub),
                0.0,
                0.0,
                0.0,
                0.0,
            ],
        )
    }

    pub fn arm(&self) -> Result<(), LinkError> {
        self.command_accepted(
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        )
    }

    /// Disarms; `force` also in the air (PX4's 21196).
    pub fn disarm(&self, force: bool) -> Result<(), LinkError> {
        let p2 = if force { FORCE_ARM_DISARM_MAGIC } else { 0.0 };
        self.command_accepted(
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            [0.0, p2, 0.0, 0.0, 0.0, 0.0, 0.0],
        )
    }

    /// MAV_CMD_NAV_TAKEOFF to `altitude_amsl_m` (PX4 reads param 7 as AMSL).
    pub fn takeoff(&self, altitude_amsl_m: f32) -> Result<(), LinkError> {
        let nan = f32::NAN;
        self.command_accepted(
            MavCmd::MAV_CMD_NAV_TAKEOFF,
            [0.0, 0.0, 0.0, nan, nan, nan, altitude_amsl_m],
        )
    }

    /// Stops the heartbeat (the receive thread stops within its timeout), flushes the tlog.
    pub fn close(&self) {
        self.inner.stop.store(true, Ordering::Relaxed);
        let threads = std::mem::take(&mut *self.threads.lock().unwrap_or_else(|e| e.into_inner()));
        for t in threads {
            // TCP and serial receives block without a timeout: do not wait for that thread.
            if t.thread().name() == Some("mavlink-heartbeat") {
                let _ = t.join();
            }
        }
        if let Some(t) = self
            .inner
            .tlog
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .as_mut()
        {
            if let Err(e) = t.flush() {
                tracing::warn!(error = %e, "tlog flush failed");
            }
        }
    }

    /// Frames sent so far.
    pub fn sent(&self) -> u64 {
        self.inner.sent.load(Ordering::Relaxed)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::net::UdpSocket;

    fn frame(source: (u8, u8), message: &MavMessage) -> Vec<u8> {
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

    /// A UDP port free a moment ago (for a udpin link to bind).
    fn free_port() -> u16 {
        let probe = UdpSocket::bind("127.0.0.1:0").unwrap();
        probe.local_addr().unwrap().port()
    }

    fn px4_heartbeat(custom_mode: u32, base_mode: u8) -> MavMessage {
        MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode,
            mavtype: MavType::MAV_TYPE_QUADROTOR,
            autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
            base_mode: MavModeFlag::from_bits_truncate(base_mode),
            system_status: MavState::MAV_STATE_STANDBY,
            mavlink_version: 3,
        })
    }

    #[test]
    fn px4_modes_round_trip_through_custom_mode() {
        for mode in [
            Px4Mode::Posctl,
            Px4Mode::Hold,
            Px4Mode::Takeoff,
            Px4Mode::Land,
            Px4Mode::Return,
            Px4Mode::Offboard,
        ] {
            assert_eq!(Px4Mode::from_custom_mode(mode.custom_mode().to_u32()), mode);
        }
        assert_eq!(Px4Mode::from_custom_mode(0x0304_0000), Px4Mode::Hold);
        assert_eq!(Px4Mode::from_custom_mode(393_216), Px4Mode::Offboard);
    }

    /// A fake PX4 on a UDP socket: the link (udpin) locks onto it from its first heartbeat,
    /// ignores another system, answers commands, and its watchdog fires when it goes quiet.
    #[test]
    fn locks_onto_px4_drops_strangers_acks_commands_and_fires_when_it_goes_quiet() {
        let port = free_port();
        let address = MavlinkAddress::parse(&format!("udpin:127.0.0.1:{port}")).unwrap();
        let config = LinkConfig {
            autopilot_timeout_s: 0.6,
            command_timeout_s: 0.2,
            ..LinkConfig::default()
        };
        let link = Link::open(&address, config, None, false, None).unwrap();
        let px4 = UdpSocket::bind("127.0.0.1:0").unwrap();
        px4.set_read_timeout(Some(Duration::from_millis(100)))
            .unwrap();
        let to = format!("127.0.0.1:{port}");
        // A stranger's heartbeat first (a GCS, compid 190): not locked onto.
        px4.send_to(&frame((255, 190), &px4_heartbeat(0, 0)), &to)
            .unwrap();
        assert!(matches!(
            link.wait_for_autopilot(Duration::from_millis(300)),
            Err(LinkError::NoAutopilot(_))
        ));
        px4.send_to(&frame((1, 1), &px4_heartbeat(0x0304_0000, 29)), &to)
            .unwrap();
        assert_eq!(
            link.wait_for_autopilot(Duration::from_secs(2)).unwrap(),
            (1, 1)
        );
        // Another system's heartbeat with OFFBOARD does not change what we believe, nor does
        // the autopilot's ids from another address (which also must not redirect what we send).
        px4.send_to(&frame((2, 1), &px4_heartbeat(393_216, 157)), &to)
            .unwrap();
        let spoofer = UdpSocket::bind("127.0.0.1:0").unwrap();
        spoofer
            .send_to(&frame((1, 1), &px4_heartbeat(393_216, 157)), &to)
            .unwrap();
        px4.send_to(
            &frame(
                (1, 1),
                &MavMessage::EXTENDED_SYS_STATE(EXTENDED_SYS_STATE_DATA {
                    vtol_state: MavVtolState::MAV_VTOL_STATE_UNDEFINED,
                    landed_state: MavLandedState::MAV_LANDED_STATE_ON_GROUND,
                }),
            ),
            &to,
        )
        .unwrap();
        let t = link
            .wait_until(Duration::from_secs(2), |t| t.landed_state.is_some())
            .unwrap()
            .expect("landed state");
        assert_eq!(t.heartbeat.unwrap().mode, Px4Mode::Hold);
        assert!(!t.heartbeat.unwrap().armed);
        assert_eq!(
            link.counts().dropped_foreign,
            2,
            "the other system's heartbeat, the spoofed one"
        );
        // A command: the fake PX4 answers the second try.
        let responder = std::thread::spawn(move || {
            let mut buf = [0u8; 512];
            let mut tries = 0;
            while tries < 2 {
                let Ok((n, from)) = px4.recv_from(&mut buf) else {
                    continue;
                };
                let mut reader = mavlink::MavlinkReader::new(&buf[..n]);
                while let Ok((h, m)) =
                    reader.read_message::<MavMessage>(mavlink::MavlinkVersion::V2)
                {
                    if let MavMessage::COMMAND_LONG(c) = m {
                        assert_eq!((h.system_id, h.component_id), (1, 191));
                        assert_eq!((c.target_system, c.target_component), (1, 1));
                        assert_eq!(c.confirmation, tries);
                        tries += 1;
                        if tries == 2 {
                            let ack = MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
                                command: c.command,
                                result: MavResult::MAV_RESULT_TEMPORARILY_REJECTED,
                                target_system: 1,
                                target_component: 191,
                                ..COMMAND_ACK_DATA::DEFAULT
                            });
                            px4.send_to(&frame((1, 1), &ack), from).unwrap();
                        }
                    }
                }
            }
        });
        let e = link.arm().unwrap_err();
        assert!(
            matches!(
                e,
                LinkError::CommandRefused {
                    command: MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
                    result: MavResult::MAV_RESULT_TEMPORARILY_REJECTED
                }
            ),
            "{e}"
        );
        responder.join().unwrap();
        // Silence: the watchdog fires after the timeout.
        std::thread::sleep(Duration::from_millis(800));
        assert!(matches!(link.check(), Err(LinkError::AutopilotSilent(_))));
        link.close();
    }

    /// Liveness is anything the locked autopilot says (its telemetry outlives a few lost
    /// heartbeats); the same ids from another address keep nothing alive.
    #[test]
    fn the_autopilots_telemetry_keeps_the_link_alive_and_a_spoofers_does_not() {
        let port = free_port();
        let address = MavlinkAddress::parse(&format!("udpin:127.0.0.1:{port}")).unwrap();
        let config = LinkConfig {
            autopilot_timeout_s: 0.6,
            ..LinkConfig::default()
        };
        let link = Link::open(&address, config, None, false, None).unwrap();
        let to = format!("127.0.0.1:{port}");
        let px4 = UdpSocket::bind("127.0.0.1:0").unwrap();
        px4.send_to(&frame((1, 1), &px4_heartbeat(0x0304_0000, 29)), &to)
            .unwrap();
        link.wait_for_autopilot(Duration::from_secs(2)).unwrap();
        let attitude = frame((1, 1), &MavMessage::ATTITUDE(ATTITUDE_DATA::DEFAULT));
        for _ in 0..12 {
            px4.send_to(&attitude, &to).unwrap();
            std::thread::sleep(Duration::from_millis(100));
        }
        link.check()
            .expect("1.2 s of telemetry and no heartbeat: alive");
        let spoofer = UdpSocket::bind("127.0.0.1:0").unwrap();
        for _ in 0..8 {
            spoofer.send_to(&attitude, &to).unwrap();
            std::thread::sleep(Duration::from_millis(100));
        }
        assert!(matches!(link.check(), Err(LinkError::AutopilotSilent(_))));
        link.close();
    }

    fn extended_sys_state(landed_state: MavLandedState) -> MavMessage {
        MavMessage::EXTENDED_SYS_STATE(EXTENDED_SYS_STATE_DATA {
            vtol_state: MavVtolState::MAV_VTOL_STATE_UNDEFINED,
            landed_state,
        })
    }

    /// With a key: signed frames of the autopilot are heard; unsigned, wrongly signed and
    /// replayed ones are dropped and counted; what the link sends is signed with the key. A
    /// ground station is accepted but not believed, any other system is dropped.
    #[test]
    fn with_a_key_only_signed_fresh_frames_are_heard_and_strangers_are_counted() {
        let key = SigningKey::from_bytes([9; 32]);
        let port = free_port();
        let address = MavlinkAddress::parse(&format!("udpin:127.0.0.1:{port}")).unwrap();
        let config = LinkConfig {
            ground_station_ids: vec![250],
            ..LinkConfig::default()
        };
        let link = Link::open(&address, config, None, false, Some(key.clone())).unwrap();
        let px4 = UdpSocket::bind("127.0.0.1:0").unwrap();
        px4.set_read_timeout(Some(Duration::from_millis(200)))
            .unwrap();
        let to = format!("127.0.0.1:{port}");
        let mut signer = Signer::new(key, 1, false);
        let mut stranger = Signer::new(SigningKey::from_bytes([8; 32]), 1, false);
        let signed = |s: &mut Signer, source: (u8, u8), m: &MavMessage| {
            let header = MavHeader {
                system_id: u32::from(source.0),
                component_id: source.1,
                sequence: 0,
            };
            s.sign(header, m, unix_us()).raw_bytes().to_vec()
        };
        // Unsigned and wrongly signed heartbeats of a PX4 do not lock the link.
        px4.send_to(&frame((1, 1), &px4_heartbeat(0x0304_0000, 29)), &to)
            .unwrap();
        let wrong = signed(&mut stranger, (1, 1), &px4_heartbeat(0x0304_0000, 29));
        px4.send_to(&wrong, &to).unwrap();
        assert!(link.wait_for_autopilot(Duration::from_millis(300)).is_err());
        let first = signed(&mut signer, (1, 1), &px4_heartbeat(0x0304_0000, 29));
        px4.send_to(&first, &to).unwrap();
        assert_eq!(
            link.wait_for_autopilot(Duration::from_secs(2)).unwrap(),
            (1, 1)
        );
        // A replay of that heartbeat, an unsigned ON_GROUND, a ground station's and a
        // stranger's correctly signed ON_GROUND: none reaches the telemetry.
        px4.send_to(&first, &to).unwrap();
        let on_ground = extended_sys_state(MavLandedState::MAV_LANDED_STATE_ON_GROUND);
        px4.send_to(&frame((1, 1), &on_ground), &to).unwrap();
        let gcs = signed(&mut signer, (250, 190), &on_ground);
        px4.send_to(&gcs, &to).unwrap();
        let foreign = signed(&mut signer, (42, 1), &on_ground);
        px4.send_to(&foreign, &to).unwrap();
        let in_air = extended_sys_state(MavLandedState::MAV_LANDED_STATE_IN_AIR);
        px4.send_to(&signed(&mut signer, (1, 1), &in_air), &to)
            .unwrap();
        let t = link
            .wait_until(Duration::from_secs(2), |t| t.landed_state.is_some())
            .unwrap()
            .expect("the autopilot's landed state");
        assert_eq!(
            t.landed_state,
            Some(MavLandedState::MAV_LANDED_STATE_IN_AIR)
        );
        let counts = link.counts();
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
        // What the link sends (its heartbeat) verifies with the key.
        let mut buf = [0u8; 512];
        let deadline = Instant::now() + Duration::from_secs(3);
        let n = loop {
            match px4.recv_from(&mut buf) {
                Ok((n, _)) => break n,
                Err(_) => assert!(Instant::now() < deadline, "no heartbeat from the link"),
            }
        };
        let raw = mavlink::MavlinkReader::new(&buf[..n])
            .read_any_raw_message::<MavMessage>()
            .unwrap();
        let mut checker = Signer::new(SigningKey::from_bytes([9; 32]), 1, true);
        assert_eq!(
            checker.check(&raw, unix_us()),
            mavwire::signing::Verdict::Accepted
        );
        link.close();
    }

    #[test]
    fn a_read_only_link_refuses_commands_and_setpoints() {
        let address = MavlinkAddress::parse("udpin:127.0.0.1:0").unwrap();
        let link = Link::open(&address, LinkConfig::default(), None, true, None).unwrap();
        assert!(matches!(link.arm(), Err(LinkError::DryRun(_))));
        assert!(link
            .send_setpoint(SET_POSITION_TARGET_LOCAL_NED_DATA::DEFAULT)
            .is_err());
        link.close();
    }
}
