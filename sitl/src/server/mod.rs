//! The thin shell around the world and the autopilot: two UDP links as PX4 SITL opens them,
//! the telemetry schedule, episodes, the tlog and pacing simulation time against the wall clock
//! (here); message dispatch (`dispatch.rs`); the camera stream (`camera.rs`). Messages take effect
//! at the next physics step, so the same commands at the same simulation times give the same
//! flight at any `--speed`.

use std::io::Write;
use std::net::{Ipv4Addr, SocketAddr};
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::Context;
use mavlink::dialects::common::*;
use mavlink::Message;

use crate::autopilot::{Autopilot, FlightMode, VehicleView};
use crate::link::{Link, LinkFaults, LinkStats, Received, Tlog};
use crate::params::{Param, Params};
use crate::telemetry::{self, Home, Schedule, Snapshot};
use crate::world::{ControlParams, EpisodeEnd, Scenario, World, WorldParams};
use mavwire::px4::{unix_us, CustomMode, AUTOPILOT_COMPONENT_ID, FORCE_ARM_DISARM_MAGIC};
use mavwire::signing::{Signer, SigningKey};

use camera::CameraStream;
pub use camera::{CameraConfig, CameraFaults, CameraStats};

mod camera;
mod dispatch;

/// PX4 SITL's system id for the vehicle (instance 0), and the UGV's.
const SYSTEM_ID: u8 = 1;
const UGV_SYSTEM_ID: u8 = 2;
/// With `--once`, exit at most this long (simulation time) after the episode ended, if the
/// vehicle is not disarmed by then.
const ONCE_GRACE_S: f64 = 30.0;
/// After an episode's end and the disarm, the vehicle stays where it is this long (simulation
/// time) before the reset (or the exit with `--once`), so clients see the disarmed HEARTBEAT.
const LINGER_AFTER_DISARM_S: f64 = 2.5;
/// The tlog is flushed at least this often, so a killed `sitl` loses little.
const TLOG_FLUSH_PERIOD: Duration = Duration::from_millis(250);

/// Everything `sitl` runs with.
#[derive(Debug, Clone)]
pub struct Config {
    /// PX4 SITL instance: ports 14580+i (onboard), 18570+i (GCS), partner 14540+i.
    pub instance: u16,
    pub scenario: Scenario,
    /// Episode k flies `scenario.sample(seed + k)`.
    pub seed: u64,
    /// Simulated seconds per wall second.
    pub speed: f64,
    /// Exit after the first episode.
    pub once: bool,
    pub tlog: Option<PathBuf>,
    pub params: Params,
    pub world: WorldParams,
    pub home: Home,
    /// The downward camera's frame stream; None without a camera.
    pub camera: Option<CameraConfig>,
    /// MAVLink 2 signing on both links; None: nothing is signed, everything is accepted.
    pub signing: Option<SigningConfig>,
    /// Loss and latency injected on both links (each link draws its own seeded losses).
    pub link_faults: LinkFaults,
}

/// MAVLink 2 signing of both links.
#[derive(Debug, Clone)]
pub struct SigningConfig {
    pub key: SigningKey,
    /// Reject unsigned frames (and MAVLink 1) too, not only wrongly signed and replayed ones.
    pub require_signed: bool,
}

/// Signing link ids as PX4 SITL numbers its MAVLink channels (instances start GCS first).
const GCS_LINK_ID: u8 = 0;
const ONBOARD_LINK_ID: u8 = 1;

/// The stand-in's two MAVLink links, as PX4 SITL opens them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LinkId {
    /// The onboard link (14580+i, partner 14540+i): the companion's, MAVSDK's.
    Onboard = 0,
    /// The GCS link (18570+i): QGroundControl's; the UGV's telemetry goes here too.
    Gcs = 1,
}

impl LinkId {
    /// Both, in the order of the server's link arrays.
    pub const ALL: [LinkId; 2] = [LinkId::Onboard, LinkId::Gcs];
}

/// Signing rejections at the last log line about them.
#[derive(Debug, Clone, Copy, Default)]
struct LoggedRejections {
    /// Rejected frames of both links together.
    rejected: u64,
    /// When the line was logged, boot time, s.
    at_s: f64,
}

struct Episode {
    index: u64,
    seed: u64,
    world: World,
    autopilot: Autopilot,
    /// Boot time at which the end was reported.
    reported_at_s: Option<f64>,
    /// Boot time of the first disarm after the end.
    disarmed_at_s: Option<f64>,
}

/// The running stand-in.
pub struct Server {
    cfg: Config,
    links: [Link; 2],
    schedules: [Schedule; 2],
    ugv_schedule: Schedule,
    tlog: Option<Tlog>,
    params: Params,
    episode: Episode,
    camera: Option<CameraStream>,
    /// Simulation time since start (PX4's boot time), seconds.
    boot_s: f64,
    /// Wall time of the current loop iteration (the links' latency runs on it).
    now: Instant,
    /// The counters at the last episode report, so each report counts its own episode.
    reported_links: [LinkStats; 2],
    reported_camera: CameraStats,
    logged_rejections: LoggedRejections,
}

/// One log line of a link's signing counts (`what`: "signing totals" at exit, "signing counts"
/// when rejections grew), if it signs.
fn log_signing_counts(link: &Link, what: &str) {
    if let Some(signer) = link.signer() {
        let c = signer.counts;
        tracing::info!(
            link = link.name,
            accepted = c.accepted,
            unsigned_accepted = c.unsigned_accepted,
            unsigned_rejected = c.unsigned_rejected,
            bad_signature = c.bad_signature,
            replayed = c.replayed,
            "{what}"
        );
    }
}

/// Mirrors the PX4 parameters that the controller reads into the world's controller.
fn apply_params(params: &Params, control: &mut ControlParams) {
    control.xy_vel_max_m_s = params.get(Param::MpcXyVelMax);
    control.z_vel_max_up_m_s = params.get(Param::MpcZVelMaxUp);
    control.z_vel_max_dn_m_s = params.get(Param::MpcZVelMaxDn);
    control.tilt_max_air_deg = params.get(Param::MpcTiltmaxAir);
}

impl Episode {
    fn new(cfg: &Config, index: u64) -> Self {
        let seed = cfg.seed.wrapping_add(index);
        let spec = cfg.scenario.sample(seed);
        Self {
            index,
            seed,
            world: World::new(&spec, &cfg.world, seed),
            autopilot: Autopilot::new(cfg.speed),
            reported_at_s: None,
            disarmed_at_s: None,
        }
    }
}

impl Server {
    /// Opens both links as PX4 SITL instance `cfg.instance` does.
    pub fn bind(cfg: Config) -> anyhow::Result<Self> {
        let any = Ipv4Addr::UNSPECIFIED;
        let local = Ipv4Addr::LOCALHOST;
        let i = cfg.instance;
        let port = |base: u16| {
            base.checked_add(i)
                .with_context(|| format!("--instance {i} is too large for port {base}+{i}"))
        };
        let onboard = Link::bind(
            "onboard",
            SocketAddr::from((any, port(14580)?)),
            SocketAddr::from((local, port(14540)?)),
        )
        .with_context(|| {
            format!(
                "cannot bind UDP port {} (onboard link)",
                14580 + u32::from(i)
            )
        })?;
        let gcs = Link::bind(
            "gcs",
            SocketAddr::from((any, port(18570)?)),
            SocketAddr::from((local, 14550)),
        )
        .with_context(|| format!("cannot bind UDP port {} (GCS link)", 18570 + u32::from(i)))?;
        let setup = |link: Link, link_id: u8| {
            let link = link.with_faults(LinkFaults {
                // Each link draws its own losses from the run's seed.
                seed: cfg.link_faults.seed ^ (0x6c69_6e6b_0000 + u64::from(link_id)),
                ..cfg.link_faults
            });
            match &cfg.signing {
                Some(signing) => link.with_signer(Signer::new(
                    signing.key.clone(),
                    link_id,
                    signing.require_signed,
                )),
                None => link,
            }
        };
        let links = [setup(onboard, ONBOARD_LINK_ID), setup(gcs, GCS_LINK_ID)];
        let tlog = match &cfg.tlog {
            Some(path) => Some(
                Tlog::create(path)
                    .with_context(|| format!("cannot create tlog {}", path.display()))?,
            ),
            None => None,
        };
        let camera = match &cfg.camera {
            Some(camera) => Some(CameraStream::open(camera, cfg.seed)?),
            None => {
                tracing::info!("no camera");
                None
            }
        };
        let episode = Episode::new(&cfg, 0);
        Ok(Self {
            params: cfg.params.clone(),
            links,
            schedules: [
                Schedule::new(telemetry::ONBOARD_RATES_HZ),
                Schedule::new(telemetry::GCS_RATES_HZ),
            ],
            ugv_schedule: Schedule::new(telemetry::UGV_RATES_HZ),
            tlog,
            episode,
            camera,
            boot_s: 0.0,
            now: Instant::now(),
            reported_links: [LinkStats::default(); 2],
            reported_camera: CameraStats::default(),
            logged_rejections: LoggedRejections::default(),
            cfg,
        })
    }

    /// Runs until `--once` is satisfied (or forever), writing one JSON line per episode end to
    /// `events`.
    pub fn run(&mut self, events: &mut impl Write) -> anyhow::Result<()> {
        let wall_start = Instant::now();
        let mut last_flush = wall_start;
        tracing::info!(scenario = %self.cfg.scenario.name, seed = self.cfg.seed, "episode 0 starts");
        while !self.tick(events)? {
            if let Some(tlog) = self.tlog.as_mut() {
                if last_flush.elapsed() >= TLOG_FLUSH_PERIOD {
                    tlog.flush()?;
                    last_flush = Instant::now();
                }
            }
            let target = wall_start + Duration::from_secs_f64(self.boot_s / self.cfg.speed);
            let now = Instant::now();
            if target > now {
                std::thread::sleep(target - now);
            }
        }
        if let Some(tlog) = self.tlog.as_mut() {
            tlog.flush()?;
        }
        if let Some(camera) = &self.camera {
            let stats = camera.stats;
            tracing::info!(
                frames = stats.frames,
                dropped = stats.dropped,
                frozen = stats.frozen,
                not_sent = stats.not_sent,
                "camera stream ends"
            );
        }
        for link in &self.links {
            let stats = link.stats();
            tracing::info!(
                link = link.name,
                datagrams_in = stats.datagrams_in,
                datagrams_out = stats.datagrams_out,
                dropped_in = stats.dropped_in,
                dropped_out = stats.dropped_out,
                "link totals"
            );
            log_signing_counts(link, "signing totals");
        }
        Ok(())
    }

    /// One turn of the server loop: what arrived on both links, one physics step, the camera,
    /// the episode's bookkeeping, telemetry. True when `--once` is satisfied.
    pub fn tick(&mut self, events: &mut impl Write) -> anyhow::Result<bool> {
        let now_us = unix_us();
        self.now = Instant::now();
        for link in LinkId::ALL {
            let received =
                self.links[link as usize].receive(now_us, self.now, self.tlog.as_mut())?;
            for rx in received {
                self.handle(link, rx, now_us)?;
            }
        }
        self.step(self.cfg.world.integration.dt_s);
        if let Some(camera) = self.camera.as_mut() {
            camera.tick(&self.episode.world, self.episode.index, self.boot_s)?;
        }
        if self.bookkeep_episode(events, now_us)? {
            return Ok(true);
        }
        self.send_telemetry(now_us)?;
        self.send_notices(now_us)?;
        for link in &mut self.links {
            link.flush(self.now)
                .with_context(|| format!("{} link: send failed", link.name))?;
        }
        self.log_signing_rejections();
        Ok(false)
    }

    /// Handles one datagram as if `link` had just delivered it from `from`: the socket-free
    /// entry of the fuzz target and the in-process tests.
    pub fn inject(
        &mut self,
        link: LinkId,
        datagram: &[u8],
        from: SocketAddr,
    ) -> anyhow::Result<()> {
        let now_us = unix_us();
        for rx in self.links[link as usize].accept(datagram, from, now_us, self.tlog.as_mut())? {
            self.handle(link, rx, now_us)?;
        }
        Ok(())
    }

    /// One log line with the signing counts of both links when frames were rejected since the
    /// last such line, at most once per simulated second.
    fn log_signing_rejections(&mut self) {
        let rejected: u64 = self
            .links
            .iter()
            .filter_map(|l| l.signer().map(|s| s.counts.rejected()))
            .sum();
        let logged = self.logged_rejections;
        if rejected == logged.rejected || self.boot_s - logged.at_s < 1.0 {
            return;
        }
        self.logged_rejections = LoggedRejections {
            rejected,
            at_s: self.boot_s,
        };
        for link in &self.links {
            log_signing_counts(link, "signing counts");
        }
    }

    fn step(&mut self, dt_s: f64) {
        let e = &mut self.episode;
        let view = VehicleView::of(&e.world);
        let (setpoint, armed) = e.autopilot.update(&view, &self.params, dt_s);
        if e.autopilot.mode() == FlightMode::Offboard {
            e.world.start_ugv();
        }
        apply_params(&self.params, e.world.control_params_mut());
        e.world.step(&setpoint, armed, dt_s);
        self.boot_s += dt_s;
    }

    /// Reports an episode's end once, and starts the next episode after disarm. Returns true
    /// when `--once` is done.
    fn bookkeep_episode(&mut self, events: &mut impl Write, now_us: u64) -> anyhow::Result<bool> {
        if self.episode.reported_at_s.is_none() {
            if let Some(end) = self.episode.world.episode_end() {
                self.report(&end, events, now_us)?;
                self.episode.reported_at_s = Some(self.boot_s);
            }
        }
        let Some(reported_at_s) = self.episode.reported_at_s else {
            return Ok(false);
        };
        if self.episode.autopilot.armed() {
            self.episode.disarmed_at_s = None;
            return Ok(self.cfg.once && self.boot_s - reported_at_s > ONCE_GRACE_S);
        }
        let disarmed_at_s = *self.episode.disarmed_at_s.get_or_insert(self.boot_s);
        if self.boot_s - disarmed_at_s < LINGER_AFTER_DISARM_S {
            return Ok(false);
        }
        if self.cfg.once {
            return Ok(true);
        }
        let next = self.episode.index + 1;
        self.episode = Episode::new(&self.cfg, next);
        tracing::info!(episode = next, seed = self.episode.seed, "episode starts");
        self.broadcast_text(
            MavSeverity::MAV_SEVERITY_INFO,
            &format!("Episode {next} starts"),
            now_us,
        )?;
        Ok(false)
    }

    fn report(
        &mut self,
        end: &EpisodeEnd,
        events: &mut impl Write,
        now_us: u64,
    ) -> anyhow::Result<()> {
        let line = serde_json::json!({
            "event": "episode_end",
            "episode": self.episode.index,
            "outcome": end.outcome,
            "reason": end.reason,
            "landing_distance_m": end.landing_distance_m,
            "time_s": end.t_s,
            "scenario": self.cfg.scenario.name,
            "seed": self.episode.seed,
            "faults": self.fault_counts(),
        });
        writeln!(events, "{line}").context("cannot write the episode event to stdout")?;
        events.flush()?;
        tracing::info!(%line, "episode ended");
        let text = format!(
            "Episode {}: {:?}, {:.2} m",
            self.episode.index, end.reason, end.landing_distance_m
        );
        self.broadcast_text(MavSeverity::MAV_SEVERITY_NOTICE, &text, now_us)
    }

    /// What the links and the camera carried and dropped since the last report.
    fn fault_counts(&mut self) -> serde_json::Value {
        let onboard = self.links[LinkId::Onboard as usize].stats();
        let gcs = self.links[LinkId::Gcs as usize].stats();
        let mut counts = serde_json::json!({
            "onboard": onboard.since(&self.reported_links[LinkId::Onboard as usize]),
            "gcs": gcs.since(&self.reported_links[LinkId::Gcs as usize]),
        });
        self.reported_links = [onboard, gcs];
        if let Some(camera) = &self.camera {
            counts["camera"] = serde_json::json!(camera.stats.since(&self.reported_camera));
            self.reported_camera = camera.stats;
        }
        counts
    }

    fn snapshot(&self, now_us: u64) -> Snapshot<'_> {
        Snapshot {
            boot_s: self.boot_s,
            unix_us: now_us,
            world: &self.episode.world,
            autopilot: &self.episode.autopilot,
            params: &self.params,
            home: &self.cfg.home,
        }
    }

    fn send(
        &mut self,
        link: LinkId,
        source: (u8, u8),
        message: &MavMessage,
        now_us: u64,
    ) -> anyhow::Result<()> {
        self.links[link as usize]
            .send(source, message, now_us, self.now, self.tlog.as_mut())
            .with_context(|| format!("{} link: send failed", self.links[link as usize].name))
    }

    fn send_vehicle(
        &mut self,
        link: LinkId,
        message: &MavMessage,
        now_us: u64,
    ) -> anyhow::Result<()> {
        self.send(link, (SYSTEM_ID, AUTOPILOT_COMPONENT_ID), message, now_us)
    }

    fn broadcast_text(
        &mut self,
        severity: MavSeverity,
        text: &str,
        now_us: u64,
    ) -> anyhow::Result<()> {
        let mut end = text.len().min(50);
        while !text.is_char_boundary(end) {
            end -= 1;
        }
        let message = MavMessage::STATUSTEXT(STATUSTEXT_DATA {
            severity,
            text: text[..end].into(),
            id: 0,
            chunk_seq: 0,
        });
        for link in LinkId::ALL {
            self.send_vehicle(link, &message, now_us)?;
        }
        Ok(())
    }

    fn send_notices(&mut self, now_us: u64) -> anyhow::Result<()> {
        for (severity, text) in self.episode.autopilot.take_notices() {
            tracing::info!(%text, "statustext");
            self.broadcast_text(severity, &text, now_us)?;
        }
        Ok(())
    }

    fn send_telemetry(&mut self, now_us: u64) -> anyhow::Result<()> {
        for link in LinkId::ALL {
            for id in self.schedules[link as usize].due(self.boot_s) {
                if let Some(m) = telemetry::vehicle_message(id, &self.snapshot(now_us)) {
                    self.send_vehicle(link, &m, now_us)?;
                }
            }
        }
        for id in self.ugv_schedule.due(self.boot_s) {
            if let Some(m) = telemetry::ugv_message(id, &self.snapshot(now_us)) {
                self.send(
                    LinkId::Gcs,
                    (UGV_SYSTEM_ID, AUTOPILOT_COMPONENT_ID),
                    &m,
                    now_us,
                )?;
            }
        }
        Ok(())
    }
}
