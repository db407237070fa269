//! The MAVLink link: a pure state machine ([`core`]: the lock onto the autopilot, the source
//! filter, signing, the telemetry cache, the watchdog) behind a thin shell ([`Link`]) that owns
//! the connection, its receive thread, the clock and the tlog; [`command`] retries a
//! COMMAND_LONG until its ACK and [`telemetry`] caches what the autopilot says (MAVSDK's core,
//! `mavlink_command_sender` and plugins in small). The shell locks onto PX4 as the core says,
//! sends its own HEARTBEAT at 1 Hz as an onboard controller (compid 191), and sends commands
//! and setpoints for the parts (offboard, the flight logic), which own no socket. Every frame
//! in and out goes to the tlog, if one is open (signed frames without their signature, as the
//! MAVLink spec advises).

pub mod command;
pub mod core;
pub mod telemetry;

use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use mavlink::dialects::common::*;
use mavlink::error::MessageReadError;
use mavlink::{Message, MessageData};
use mavwire::px4::{
    unix_us, CustomMode, AUTOPILOT_COMPONENT_ID, FORCE_ARM_DISARM_MAGIC,
    ONBOARD_COMPUTER_COMPONENT_ID,
};
use mavwire::signing::SigningKey;
pub use mavwire::tlog::Tlog;
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::address::{Connection, MavlinkAddress, UdpIn};
use command::{CommandRetry, CommandStep};
pub use core::{LinkCore, LinkCounts, Received};
pub use telemetry::{AutopilotHeartbeat, Px4Mode, Streams, Telemetry};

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

struct Inner {
    connection: Connection,
    /// Commands and setpoints are refused (the dry run).
    read_only: bool,
    core: Mutex<LinkCore>,
    /// Notified whenever the core heard something or the transport failed.
    changed: Condvar,
    tlog: Mutex<Option<Tlog>>,
    stop: AtomicBool,
    /// The clock the core's times count from.
    started: Instant,
    sent: AtomicU64,
}

impl Inner {
    fn core(&self) -> MutexGuard<'_, LinkCore> {
        self.core.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Time since the link opened: the core's clock.
    fn now(&self) -> Duration {
        self.started.elapsed()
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
        let out = self.core().outgoing(message, unix_us());
        let bytes = self
            .connection
            .send(&out.wire)
            .map_err(|reason| LinkError::Send {
                message: message.message_name(),
                reason,
            })?;
        // 0 bytes: a udpin link not locked yet has nowhere to send.
        if bytes > 0 {
            self.log_frame(out.unsigned.raw_bytes());
            self.sent.fetch_add(1, Ordering::Relaxed);
        }
        Ok(())
    }

    /// Does what the core asks for the frames it received, and wakes the waiters.
    fn act_on(&self, received: &[Received]) {
        for r in received {
            if let Some(frame) = &r.tlog_frame {
                self.log_frame(frame);
            }
            if let (Some(address), Connection::UdpIn(u)) = (r.locked_address, &self.connection) {
                u.lock(address);
            }
        }
        self.changed.notify_all();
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
                            Ok(message) => {
                                let received = self.core().receive(
                                    &raw,
                                    &message,
                                    None,
                                    self.now(),
                                    unix_us(),
                                );
                                self.act_on(&[received]);
                            }
                            Err(_) => self.core().count_malformed(1),
                        }
                        None
                    }
                    Err(MessageReadError::Io(e)) if timed_out(&e) => None,
                    Err(MessageReadError::Parse(e)) => {
                        self.core().count_malformed(1);
                        tracing::debug!(error = %e, "undecodable MAVLink frame skipped");
                        None
                    }
                    Err(MessageReadError::Io(e)) => Some(e.to_string()),
                },
            };
            if let Some(reason) = failure {
                tracing::error!(error = %reason, "MAVLink link failed");
                self.core().close(reason);
                self.changed.notify_all();
                return;
            }
        }
    }

    fn receive_datagram(&self, datagram: &[u8], from: SocketAddr) {
        let received = self
            .core()
            .receive_datagram(datagram, from, self.now(), unix_us());
        self.act_on(&received);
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
        tracing::info!(%address, ?config, read_only, signed = signing_key.is_some(), "MAVLink link open");
        let inner = Arc::new(Inner {
            connection,
            read_only,
            core: Mutex::new(LinkCore::new(config, signing_key.as_ref())),
            changed: Condvar::new(),
            tlog: Mutex::new(tlog),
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
        Ok(Arc::new(Self {
            inner,
            threads: Mutex::new(threads),
        }))
    }

    /// Waits for the autopilot's first heartbeat; its (system id, component id).
    pub fn wait_for_autopilot(&self, timeout: Duration) -> Result<(u8, u8), LinkError> {
        let deadline = Instant::now() + timeout;
        let mut core = self.inner.core();
        loop {
            if let Some(autopilot) = core.autopilot() {
                return Ok(autopilot);
            }
            if let Some(reason) = core.closed() {
                return Err(LinkError::Closed(reason.to_string()));
            }
            let now = Instant::now();
            if now >= deadline {
                return Err(LinkError::NoAutopilot(timeout.as_secs_f64()));
            }
            core = self
                .inner
                .changed
                .wait_timeout(core, deadline - now)
                .unwrap_or_else(|e| e.into_inner())
                .0;
        }
    }

    /// The watchdog: an error once the autopilot has been silent longer than the timeout, or
    /// the link failed.
    pub fn check(&self) -> Result<(), LinkError> {
        self.inner.core().check(self.inner.now())
    }

    /// A copy of the telemetry cache.
    pub fn telemetry(&self) -> Telemetry {
        self.inner.core().telemetry().clone()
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
            let core = self.inner.core();
            core.check(self.inner.now())?;
            if condition(core.telemetry()) {
                return Ok(Some(core.telemetry().clone()));
            }
            let now = Instant::now();
            if now >= deadline {
                return Ok(None);
            }
            let wait = (deadline - now).min(Duration::from_millis(100));
            drop(self.inner.changed.wait_timeout(core, wait));
        }
    }

    /// What was received and dropped so far.
    pub fn counts(&self) -> LinkCounts {
        self.inner.core().counts()
    }

    /// Our milliseconds since start (the time_boot_ms of what we send).
    pub fn boot_ms(&self) -> u32 {
        self.inner.now().as_millis() as u32
    }

    fn autopilot(&self) -> (u8, u8) {
        self.inner
            .core()
            .autopilot()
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

    /// COMMAND_LONG to the autopilot, retried until a final ACK ([`command`]); the result of
    /// that ACK.
    pub fn command(&self, command: MavCmd, params: [f32; 7]) -> Result<MavResult, LinkError> {
        if self.inner.read_only {
            return Err(LinkError::DryRun(command));
        }
        let target = self.autopilot();
        let mut core = self.inner.core();
        let config = core.config();
        let mut retry = CommandRetry::new(
            command,
            params,
            target,
            config.command_tries,
            Duration::from_secs_f64(config.command_timeout_s),
        );
        loop {
            let now = self.inner.now();
            let ack = core.take_ack(command);
            match retry.poll(now, ack) {
                CommandStep::Send(message) => {
                    core.clear_ack(command);
                    drop(core);
                    self.inner.send(&message)?;
                    core = self.inner.core();
                }
                CommandStep::WaitUntil(deadline) => {
                    if let Some(reason) = core.closed() {
                        return Err(LinkError::Closed(reason.to_string()));
                    }
                    core = self
                        .inner
                        .changed
                        .wait_timeout(core, deadline.saturating_sub(now))
                        .unwrap_or_else(|e| e.into_inner())
                        .0;
                }
                CommandStep::Done(result) => {
                    tracing::info!(?command, ?result, "command acknowledged");
                    return Ok(result);
                }
                CommandStep::TimedOut { tries } => {
                    return Err(LinkError::CommandTimeout { command, tries })
                }
            }
        }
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

    /// MAV_CMD_SET_MESSAGE_INTERVAL: the autopilot streams message `M` at `rate_hz` (PX4 sends
    /// a sensor's message no faster than the sensor publishes).
    pub fn set_message_rate<M: MessageData>(&self, rate_hz: f64) -> Result<(), LinkError> {
        let interval_us = (1e6 / rate_hz) as f32;
        self.command_accepted(
            MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
            [M::ID as f32, interval_us, 0.0, 0.0, 0.0, 0.0, 0.0],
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
    use super::core::tests::{frame, px4_heartbeat};
    use super::*;
    use std::net::UdpSocket;

    /// The shell over real UDP: a fake PX4 is locked onto, hears what the link sends (only at
    /// the locked address), and answers a command's second try; a dry run refuses to send.
    #[test]
    fn over_udp_the_link_locks_onto_px4_and_a_command_is_retried_until_its_ack() {
        let px4 = UdpSocket::bind("127.0.0.1:0").unwrap();
        px4.set_read_timeout(Some(Duration::from_millis(100)))
            .unwrap();
        let probe = UdpSocket::bind("127.0.0.1:0").unwrap();
        let port = probe.local_addr().unwrap().port();
        drop(probe);
        let address = MavlinkAddress::parse(&format!("udpin:127.0.0.1:{port}")).unwrap();
        let config = LinkConfig {
            command_timeout_s: 0.2,
            ..LinkConfig::default()
        };
        let link = Link::open(&address, config, None, false, None).unwrap();
        let to = format!("127.0.0.1:{port}");
        px4.send_to(&frame((1, 1), &px4_heartbeat(0x0304_0000, 29)), &to)
            .unwrap();
        assert_eq!(
            link.wait_for_autopilot(Duration::from_secs(2)).unwrap(),
            (1, 1)
        );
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
        assert_eq!(link.counts().from_autopilot, 2, "the heartbeat and the ACK");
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
