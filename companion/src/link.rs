//! The link core (MAVSDK's `core/` in small): owns the connection and its receive thread, locks
//! onto the autopilot (the first HEARTBEAT from compid 1 with autopilot PX4), keeps a telemetry
//! cache, watches the autopilot's heartbeat, sends its own HEARTBEAT at 1 Hz as an onboard
//! controller (compid 191), and sends COMMAND_LONG with an ACK wait and retries. Parts (offboard,
//! the flight logic) send through it and own no socket. Messages from any other system or
//! component are logged and dropped. Every frame in and out goes to the tlog, if one is open.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use lvs::track::VehicleState;
use mavlink::dialects::common::*;
use mavlink::error::MessageReadError;
use mavlink::{MAVLinkMessageRaw, MAVLinkV2MessageRaw, MavHeader, Message};
use nalgebra::{UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::address::{Connection, MavlinkAddress};

/// MAV_COMP_ID_AUTOPILOT1.
pub const AUTOPILOT_COMPONENT_ID: u8 = 1;
/// MAV_COMP_ID_ONBOARD_COMPUTER.
pub const ONBOARD_COMPUTER_COMPONENT_ID: u8 = 191;
/// HEARTBEAT.base_mode bit: armed.
const SAFETY_ARMED: u8 = 128;
/// HEARTBEAT.base_mode bit: custom mode enabled (DO_SET_MODE param 1).
const CUSTOM_MODE_ENABLED: f32 = 1.0;
/// MAV_CMD_COMPONENT_ARM_DISARM param 2 that forces the action.
const FORCE_MAGIC: f32 = 21196.0;

/// The link's settings (part of the flight configuration).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LinkConfig {
    /// Our system id: the vehicle's (components of one vehicle share it).
    pub system_id: u8,
    /// Our component id (191, MAV_COMP_ID_ONBOARD_COMPUTER).
    pub component_id: u8,
    /// The autopilot counts as lost after this long without its HEARTBEAT, seconds (MAVSDK: 3).
    pub heartbeat_timeout_s: f64,
    /// How long one try of a command waits for its COMMAND_ACK, seconds (MAVSDK: 0.5).
    pub command_timeout_s: f64,
    /// Tries of a command before giving up (MAVSDK: 3).
    pub command_tries: u32,
}

impl Default for LinkConfig {
    fn default() -> Self {
        Self {
            system_id: 1,
            component_id: ONBOARD_COMPUTER_COMPONENT_ID,
            heartbeat_timeout_s: 3.0,
            command_timeout_s: 0.5,
            command_tries: 3,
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
    #[error("autopilot heartbeat lost: none for {0:.1} s")]
    HeartbeatLost(f64),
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
        let main = ((custom_mode >> 16) & 0xFF) as u8;
        let sub = ((custom_mode >> 24) & 0xFF) as u8;
        match (main, sub) {
            (1, _) => Self::Manual,
            (2, _) => Self::Altctl,
            (3, _) => Self::Posctl,
            (4, 2) => Self::Takeoff,
            (4, 3) => Self::Hold,
            (4, 4) => Self::Mission,
            (4, 5) => Self::Return,
            (4, 6) => Self::Land,
            (6, _) => Self::Offboard,
            (main, sub) => Self::Other(main, sub),
        }
    }

    /// (main, sub) for MAV_CMD_DO_SET_MODE.
    pub fn main_sub(self) -> (u8, u8) {
        match self {
            Self::Manual => (1, 0),
            Self::Altctl => (2, 0),
            Self::Posctl => (3, 0),
            Self::Takeoff => (4, 2),
            Self::Hold => (4, 3),
            Self::Mission => (4, 4),
            Self::Return => (4, 5),
            Self::Land => (4, 6),
            Self::Offboard => (6, 0),
            Self::Other(main, sub) => (main, sub),
        }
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
            attitude: self.attitude.as_ref().map_or(UnitQuaternion::identity(), |a| {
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

/// A telemetry log: each frame prefixed by its 64-bit big-endian Unix time in microseconds (the
/// format pymavlink, MAVProxy and QGroundControl read).
pub struct Tlog {
    out: BufWriter<File>,
}

impl Tlog {
    pub fn create(path: &Path) -> std::io::Result<Self> {
        Ok(Self {
            out: BufWriter::new(File::create(path)?),
        })
    }

    pub fn write(&mut self, unix_us: u64, frame: &[u8]) -> std::io::Result<()> {
        self.out.write_all(&unix_us.to_be_bytes())?;
        self.out.write_all(frame)
    }

    pub fn flush(&mut self) -> std::io::Result<()> {
        self.out.flush()
    }
}

fn unix_us() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_micros() as u64)
}

#[derive(Default)]
struct State {
    autopilot: Option<(u8, u8)>,
    last_heartbeat: Option<Instant>,
    telemetry: Telemetry,
    /// The newest COMMAND_ACK for each command id since it was last sent.
    acks: Vec<(MavCmd, MavResult)>,
    closed: Option<String>,
    /// Messages dropped because they came from another system or component.
    foreign: u64,
    malformed: u64,
}

struct Inner {
    connection: Connection,
    config: LinkConfig,
    /// Commands and setpoints are refused (the dry run).
    read_only: bool,
    state: Mutex<State>,
    changed: Condvar,
    tlog: Mutex<Option<Tlog>>,
    sequence: Mutex<u8>,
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
        let mut raw = MAVLinkV2MessageRaw::new();
        {
            let mut sequence = self.sequence.lock().unwrap_or_else(|e| e.into_inner());
            let header = MavHeader {
                system_id: u32::from(self.config.system_id),
                component_id: self.config.component_id,
                sequence: *sequence,
            };
            *sequence = sequence.wrapping_add(1);
            raw.serialize_message(header, message);
        }
        let raw = MAVLinkMessageRaw::V2(raw);
        let bytes = self
            .connection
            .send_raw(&raw)
            .map_err(|e| LinkError::Send {
                message: message.message_name(),
                reason: e.to_string(),
            })?;
        // 0 bytes: a udpin link that has not heard from anyone yet has nowhere to send.
        if bytes > 0 {
            if let MAVLinkMessageRaw::V2(frame) = &raw {
                self.log_frame(frame.raw_bytes());
            }
            self.sent.fetch_add(1, Ordering::Relaxed);
        }
        Ok(())
    }

    fn receive_loop(&self) {
        while !self.stop.load(Ordering::Relaxed) {
            match self.connection.recv_raw() {
                Ok(raw) => self.handle(&raw),
                Err(MessageReadError::Io(e))
                    if matches!(
                        e.kind(),
                        std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                    ) => {}
                Err(MessageReadError::Parse(e)) => {
                    self.state().malformed += 1;
                    tracing::debug!(error = %e, "undecodable MAVLink frame skipped");
                }
                Err(MessageReadError::Io(e)) => {
                    tracing::error!(error = %e, "MAVLink link failed");
                    self.state().closed = Some(e.to_string());
                    self.changed.notify_all();
                    return;
                }
            }
        }
    }

    fn handle(&self, raw: &MAVLinkMessageRaw) {
        let bytes = match raw {
            MAVLinkMessageRaw::V1(f) => f.raw_bytes(),
            MAVLinkMessageRaw::V2(f) => f.raw_bytes(),
        };
        self.log_frame(bytes);
        let Ok(message) = MavMessage::parse(raw.version(), raw.message_id(), raw.payload()) else {
            self.state().malformed += 1;
            return;
        };
        let source = (raw.system_id().min(255) as u8, raw.component_id());
        let mut state = self.state();
        match state.autopilot {
            None => match &message {
                MavMessage::HEARTBEAT(h)
                    if source.1 == AUTOPILOT_COMPONENT_ID
                        && h.autopilot == MavAutopilot::MAV_AUTOPILOT_PX4 =>
                {
                    tracing::info!(
                        system_id = source.0,
                        component_id = source.1,
                        "locked onto the PX4 autopilot"
                    );
                    state.autopilot = Some(source);
                }
                _ => {
                    tracing::debug!(
                        ?source,
                        message = message.message_name(),
                        "not an autopilot heartbeat: dropped"
                    );
                    return;
                }
            },
            Some(autopilot) if autopilot != source => {
                state.foreign += 1;
                if state.foreign == 1 || state.foreign.is_power_of_two() {
                    tracing::info!(
                        ?source,
                        message = message.message_name(),
                        dropped = state.foreign,
                        "message from another system or component dropped"
                    );
                }
                return;
            }
            Some(_) => {}
        }
        match &message {
            MavMessage::HEARTBEAT(_) => state.last_heartbeat = Some(Instant::now()),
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
        state.telemetry.update(&message);
        drop(state);
        self.changed.notify_all();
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
    /// every command and setpoint is refused here, whatever the caller does.
    pub fn open(
        address: &MavlinkAddress,
        config: LinkConfig,
        tlog: Option<Tlog>,
        read_only: bool,
    ) -> Result<Arc<Self>, LinkError> {
        let connection = address.open()?;
        let inner = Arc::new(Inner {
            connection,
            config,
            read_only,
            state: Mutex::new(State::default()),
            changed: Condvar::new(),
            tlog: Mutex::new(tlog),
            sequence: Mutex::new(0),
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
        tracing::info!(%address, ?config, read_only, "MAVLink link open");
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

    /// The watchdog: an error once the autopilot's heartbeat is older than the timeout, or the
    /// link failed.
    pub fn check(&self) -> Result<(), LinkError> {
        let state = self.inner.state();
        if let Some(reason) = &state.closed {
            return Err(LinkError::Closed(reason.clone()));
        }
        let age_s = state
            .last_heartbeat
            .map_or(0.0, |t| t.elapsed().as_secs_f64());
        if age_s > self.inner.config.heartbeat_timeout_s {
            return Err(LinkError::HeartbeatLost(age_s));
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

    /// Messages dropped from other systems, and undecodable frames, so far.
    pub fn dropped(&self) -> (u64, u64) {
        let state = self.inner.state();
        (state.foreign, state.malformed)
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
        let (main, sub) = mode.main_sub();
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
        let p2 = if force { FORCE_MAGIC } else { 0.0 };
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
            let (main, sub) = mode.main_sub();
            let custom = (u32::from(main) << 16) | (u32::from(sub) << 24);
            assert_eq!(Px4Mode::from_custom_mode(custom), mode);
        }
        assert_eq!(Px4Mode::from_custom_mode(0x0304_0000), Px4Mode::Hold);
        assert_eq!(Px4Mode::from_custom_mode(393_216), Px4Mode::Offboard);
    }

    /// A fake PX4 on a UDP socket: the link (udpin) locks onto it from its first heartbeat,
    /// ignores another system, answers commands, and its watchdog fires when it goes quiet.
    #[test]
    fn locks_onto_px4_drops_strangers_acks_commands_and_watches_the_heartbeat() {
        let listen = UdpSocket::bind("127.0.0.1:0").unwrap();
        let port = listen.local_addr().unwrap().port();
        drop(listen);
        let address = MavlinkAddress::parse(&format!("udpin:127.0.0.1:{port}")).unwrap();
        let config = LinkConfig {
            heartbeat_timeout_s: 0.6,
            command_timeout_s: 0.2,
            ..LinkConfig::default()
        };
        let link = Link::open(&address, config, None, false).unwrap();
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
        // Another system's heartbeat with OFFBOARD does not change what we believe.
        px4.send_to(&frame((2, 1), &px4_heartbeat(393_216, 157)), &to)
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
        assert_eq!(link.dropped().0, 1, "the other system's heartbeat");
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
        assert!(matches!(link.check(), Err(LinkError::HeartbeatLost(_))));
        link.close();
    }

    #[test]
    fn a_read_only_link_refuses_commands_and_setpoints() {
        let address = MavlinkAddress::parse("udpin:127.0.0.1:0").unwrap();
        let link = Link::open(&address, LinkConfig::default(), None, true).unwrap();
        assert!(matches!(link.arm(), Err(LinkError::DryRun(_))));
        assert!(link
            .send_setpoint(SET_POSITION_TARGET_LOCAL_NED_DATA::DEFAULT)
            .is_err());
        link.close();
    }
}
