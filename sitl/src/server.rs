//! The thin shell around the world and the autopilot: two UDP links as PX4 SITL opens them,
//! message dispatch, the telemetry schedule, episodes, the tlog, the camera stream, and pacing
//! simulation time against the wall clock. Messages take effect at the next physics step, so the
//! same commands at the same simulation times give the same flight at any `--speed`.

use std::io::Write;
use std::net::{Ipv4Addr, Ipv6Addr, SocketAddr, UdpSocket};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::Context;
use mavlink::dialects::common::*;
use mavlink::Message;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::autopilot::{Autopilot, FlightMode, VehicleView};
use crate::camera::{Camera, CameraParams};
use crate::link::{Link, LinkFaults, LinkStats, Received, Tlog};
use crate::params::{Param, Params};
use crate::telemetry::{self, Home, Schedule, Snapshot};
use crate::world::{ControlParams, EpisodeEnd, Scenario, World, WorldParams};
use mavwire::px4::{unix_us, CustomMode, AUTOPILOT_COMPONENT_ID, FORCE_ARM_DISARM_MAGIC};
use mavwire::signing::{Signer, SigningKey};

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

/// The downward camera and where its frames go.
#[derive(Debug, Clone)]
pub struct CameraConfig {
    /// The camera and its sensor.
    pub params: CameraParams,
    /// Where every frame is sent, as `mavwire::lvsf` datagrams (default 127.0.0.1:5600+instance).
    pub addr: SocketAddr,
    /// Payload bytes per datagram (default 1400, within an Ethernet MTU).
    pub fragment_bytes: usize,
    /// The marker image (PNG or JPEG, shown as `lvs::marker::MARKER_SIDE_M` square); None: the
    /// shipped marker (`lvs::marker::generate`, which `models/marker.png` is).
    pub marker: Option<PathBuf>,
    /// Also write every frame to this directory as `frame_<sequence>.png`.
    pub save_frames: Option<PathBuf>,
    /// Dropped and frozen frames.
    pub faults: CameraFaults,
}

/// Faults of the camera stream, in simulated time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraFaults {
    /// Each fresh frame is dropped whole with this probability: rendered and numbered (the
    /// receiver sees a sequence gap) but not sent.
    pub drop_probability: f64,
    /// How long the camera freezes, simulated seconds (0: never). A frozen camera keeps sending
    /// at its rate, but always the last frame again, with the same sequence number, timestamp
    /// and pixels, so a receiver can tell a stale frame from a fresh one.
    pub freeze_s: f64,
    /// In every episode the freeze starts this long (simulated seconds) after the UGV starts.
    pub freeze_after_ugv_start_s: f64,
    /// Seeds the drop draws.
    pub seed: u64,
}

impl Default for CameraFaults {
    fn default() -> Self {
        Self {
            drop_probability: 0.0,
            freeze_s: 0.0,
            freeze_after_ugv_start_s: 1.0,
            seed: 0,
        }
    }
}

/// What the camera stream rendered, dropped and resent.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub struct CameraStats {
    /// Fresh frames rendered (each got a new sequence number).
    pub frames: u64,
    /// Fresh frames dropped by `drop_probability`.
    pub dropped: u64,
    /// Frozen resends of the last frame.
    pub frozen: u64,
    /// Frames of which not every datagram could be sent (no receiver, a full buffer).
    pub not_sent: u64,
}

impl CameraStats {
    /// The counts since `earlier`, a snapshot of the same stream.
    pub fn since(&self, earlier: &Self) -> Self {
        Self {
            frames: self.frames - earlier.frames,
            dropped: self.dropped - earlier.dropped,
            frozen: self.frozen - earlier.frozen,
            not_sent: self.not_sent - earlier.not_sent,
        }
    }
}

impl CameraConfig {
    /// The default camera of PX4 SITL instance `instance`: frames to 127.0.0.1:5600+instance.
    pub fn for_instance(instance: u16) -> Self {
        Self {
            params: CameraParams::default(),
            addr: SocketAddr::from((Ipv4Addr::LOCALHOST, 5600u16.saturating_add(instance))),
            fragment_bytes: mavwire::lvsf::DEFAULT_FRAGMENT_BYTES,
            marker: None,
            save_frames: None,
            faults: CameraFaults::default(),
        }
    }
}

/// A frame due this little after the current boot time counts as due: boot time adds up
/// physics steps in floating point.
const DUE_TOLERANCE_S: f64 = 1e-9;

/// The shipped marker is drawn at 1 mm per pixel (`models/marker.png`).
const SHIPPED_MARKER_PX: u32 = 600;

/// Renders the camera at its rate in simulation time and sends each frame, fragmented, over
/// UDP. Sending never blocks and never fails the run: with no receiver, or a full socket
/// buffer, frames are dropped (and counted).
struct CameraStream {
    camera: Camera,
    image: image::GrayImage,
    socket: UdpSocket,
    addr: SocketAddr,
    fragment_bytes: usize,
    save_frames: Option<PathBuf>,
    period_s: f64,
    /// The next frame is due at boot time `due_index * period_s`.
    due_index: u64,
    sequence: u32,
    datagram: Vec<u8>,
    faults: CameraFaults,
    rng: ChaCha8Rng,
    /// The last fresh frame's header, resent while frozen.
    last_meta: Option<mavwire::lvsf::FrameMeta>,
    /// The episode and boot time at which its UGV started.
    ugv_started: Option<(u64, f64)>,
    stats: CameraStats,
}

impl CameraStream {
    fn open(cfg: &CameraConfig, seed: u64) -> anyhow::Result<Self> {
        let marker = match &cfg.marker {
            Some(path) => image::open(path)
                .with_context(|| format!("cannot read the marker image {}", path.display()))?
                .into_luma8(),
            None => lvs::marker::generate(SHIPPED_MARKER_PX),
        };
        let camera =
            Camera::new(cfg.params, marker, lvs::marker::MARKER_SIDE_M, seed).context("camera")?;
        if let Some(dir) = &cfg.save_frames {
            std::fs::create_dir_all(dir).with_context(|| {
                format!(
                    "cannot create the --save-frames directory {}",
                    dir.display()
                )
            })?;
        }
        let local = match cfg.addr {
            SocketAddr::V4(_) => SocketAddr::from((Ipv4Addr::UNSPECIFIED, 0)),
            SocketAddr::V6(_) => SocketAddr::from((Ipv6Addr::UNSPECIFIED, 0)),
        };
        let socket = UdpSocket::bind(local).context("cannot open the camera's UDP socket")?;
        socket.set_nonblocking(true)?;
        // Refuses a fragment size the format cannot carry before the first frame.
        let image = image::GrayImage::new(cfg.params.width_px, cfg.params.height_px);
        let meta = frame_meta(&image, 0, 0);
        mavwire::lvsf::encode(&meta, image.as_raw(), cfg.fragment_bytes)
            .context("--camera-fragment-bytes")?;
        tracing::info!(
            addr = %cfg.addr,
            width_px = cfg.params.width_px,
            height_px = cfg.params.height_px,
            fov_deg = cfg.params.fov_deg,
            rate_hz = cfg.params.rate_hz,
            noise_std = cfg.params.noise_std,
            blur_radius_px = cfg.params.blur_radius_px,
            exposure_gain = cfg.params.exposure_gain,
            fragment_bytes = cfg.fragment_bytes,
            marker = %cfg.marker.as_deref().map_or("built-in".into(), |p| p.display().to_string()),
            save_frames = ?cfg.save_frames,
            faults = ?cfg.faults,
            "camera streaming"
        );
        Ok(Self {
            image,
            camera,
            socket,
            addr: cfg.addr,
            fragment_bytes: cfg.fragment_bytes,
            save_frames: cfg.save_frames.clone(),
            period_s: 1.0 / cfg.params.rate_hz,
            due_index: 0,
            sequence: 0,
            datagram: Vec::new(),
            faults: cfg.faults,
            rng: ChaCha8Rng::seed_from_u64(cfg.faults.seed),
            last_meta: None,
            ugv_started: None,
            stats: CameraStats::default(),
        })
    }

    /// Whether the camera is frozen at boot time `boot_s` of episode `episode`.
    fn frozen(&mut self, world: &World, episode: u64, boot_s: f64) -> bool {
        if self.faults.freeze_s <= 0.0 {
            return false;
        }
        if self.ugv_started.is_none_or(|(e, _)| e != episode) {
            self.ugv_started = world.ugv_started().then_some((episode, boot_s));
        }
        let Some((_, started_s)) = self.ugv_started else {
            return false;
        };
        let start_s = started_s + self.faults.freeze_after_ugv_start_s;
        (start_s..start_s + self.faults.freeze_s).contains(&boot_s)
    }

    /// Renders, sends (and saves) a frame of `world` (in episode `episode`) if one is due at boot
    /// time `boot_s`; frozen, sends the last frame again. Fails only if a frame cannot be saved.
    fn tick(&mut self, world: &World, episode: u64, boot_s: f64) -> anyhow::Result<()> {
        // Due times stay on the rate's grid; a frame is rendered at the first physics step at
        // or after its due time (within rounding: boot time is a sum of physics steps).
        let due = |index: u64| index as f64 * self.period_s - DUE_TOLERANCE_S;
        if boot_s < due(self.due_index) {
            return Ok(());
        }
        while due(self.due_index) <= boot_s {
            self.due_index += 1;
        }
        let frozen = self.frozen(world, episode, boot_s);
        if let (true, Some(meta)) = (frozen, self.last_meta) {
            self.stats.frozen += 1;
            return self.send(&meta);
        }
        self.camera.render(world, &mut self.image);
        let meta = frame_meta(&self.image, self.sequence, (boot_s * 1e6).round() as u64);
        self.last_meta = Some(meta);
        self.stats.frames += 1;
        if self.faults.drop_probability > 0.0
            && self.rng.random::<f64>() < self.faults.drop_probability
        {
            self.stats.dropped += 1;
        } else {
            self.send(&meta)?;
        }
        if let Some(dir) = &self.save_frames {
            let path = dir.join(format!("frame_{:06}.png", self.sequence));
            save_png(&self.image, &path)?;
        }
        self.sequence = self.sequence.wrapping_add(1);
        Ok(())
    }

    /// Sends the current image as frame `meta`, fragmented.
    fn send(&mut self, meta: &mavwire::lvsf::FrameMeta) -> anyhow::Result<()> {
        let mut fragments = mavwire::lvsf::encode(meta, self.image.as_raw(), self.fragment_bytes)
            .context("camera frame")?;
        while fragments.next_into(&mut self.datagram) {
            if let Err(e) = self.socket.send_to(&self.datagram, self.addr) {
                // No receiver, a full buffer or a down interface: the frame is lost, the
                // simulation goes on.
                if self.stats.not_sent == 0 {
                    tracing::debug!(error = %e, addr = %self.addr, "camera frame not sent");
                }
                self.stats.not_sent += 1;
                break;
            }
        }
        Ok(())
    }
}

fn frame_meta(
    image: &image::GrayImage,
    sequence: u32,
    timestamp_us: u64,
) -> mavwire::lvsf::FrameMeta {
    mavwire::lvsf::FrameMeta {
        sequence,
        timestamp_us,
        // At most 4096 (CameraParams::validate); larger would fail to encode, not wrap.
        width_px: image.width().min(u32::from(u16::MAX)) as u16,
        height_px: image.height().min(u32::from(u16::MAX)) as u16,
        pixel_format: mavwire::lvsf::PixelFormat::Gray8,
    }
}

fn save_png(image: &image::GrayImage, path: &Path) -> anyhow::Result<()> {
    image
        .save_with_format(path, image::ImageFormat::Png)
        .with_context(|| format!("cannot write {}", path.display()))
}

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

    // PX4 still answers SET_MODE and PING, which MAVLink marks deprecated.
    #[allow(deprecated)]
    fn handle(&mut self, link: LinkId, rx: Received, now_us: u64) -> anyhow::Result<()> {
        let message = &rx.message;
        let for_other_system = message
            .target_system_id()
            .is_some_and(|s| s != 0 && s != SYSTEM_ID);
        let for_other_component = message
            .target_component_id()
            .is_some_and(|c| c != 0 && c != AUTOPILOT_COMPONENT_ID);
        if for_other_system || for_other_component {
            return Ok(());
        }
        let asker = (rx.header.system_id as u8, rx.header.component_id);
        match message {
            MavMessage::COMMAND_LONG(c) => {
                let p = [
                    c.param1, c.param2, c.param3, c.param4, c.param5, c.param6, c.param7,
                ];
                self.command(link, asker, c.command, p, now_us)
            }
            MavMessage::COMMAND_INT(c) => {
                let p = [
                    c.param1, c.param2, c.param3, c.param4, c.x as f32, c.y as f32, c.z,
                ];
                self.command(link, asker, c.command, p, now_us)
            }
            MavMessage::SET_MODE(m) => {
                let mode = CustomMode::from_u32(m.custom_mode);
                let result = self.set_mode(m.base_mode.bits(), mode);
                self.ack(link, asker, MavCmd::MAV_CMD_DO_SET_MODE, result, now_us)
            }
            MavMessage::SET_POSITION_TARGET_LOCAL_NED(target) => {
                let e = &mut self.episode;
                let view = VehicleView::of(&e.world);
                match e.autopilot.on_position_target(target, &view) {
                    Ok(()) => Ok(()),
                    Err(text) => {
                        self.broadcast_text(MavSeverity::MAV_SEVERITY_CRITICAL, &text, now_us)
                    }
                }
            }
            MavMessage::TIMESYNC(t) if t.tc1 == 0 => {
                let reply = MavMessage::TIMESYNC(TIMESYNC_DATA {
                    tc1: (self.boot_s * 1e9) as i64,
                    ts1: t.ts1,
                    target_system: asker.0,
                    target_component: asker.1,
                });
                self.send_vehicle(link, &reply, now_us)
            }
            MavMessage::PING(p) if p.target_system == 0 && p.target_component == 0 => {
                let reply = MavMessage::PING(PING_DATA {
                    time_usec: p.time_usec,
                    seq: p.seq,
                    target_system: asker.0,
                    target_component: asker.1,
                });
                self.send_vehicle(link, &reply, now_us)
            }
            MavMessage::PARAM_REQUEST_LIST(_) => {
                let replies = self.params.list();
                self.param_replies(link, replies, now_us)
            }
            MavMessage::PARAM_REQUEST_READ(r) => {
                let reply = self.params.read(r, asker);
                self.param_replies(link, vec![reply], now_us)
            }
            MavMessage::PARAM_SET(s) => {
                let replies = self.params.handle_set(s, asker);
                self.param_replies(link, replies, now_us)
            }
            _ => Ok(()),
        }
    }

    fn param_replies(
        &mut self,
        link: LinkId,
        replies: Vec<crate::params::ParamReply>,
        now_us: u64,
    ) -> anyhow::Result<()> {
        use crate::params::ParamReply;
        for reply in replies {
            match reply {
                ParamReply::ToAsker(m) => self.send_vehicle(link, &m, now_us)?,
                ParamReply::ToAll(m) => {
                    for l in LinkId::ALL {
                        self.send_vehicle(l, &m, now_us)?;
                    }
                }
                ParamReply::StatusText(text) => {
                    self.broadcast_text(MavSeverity::MAV_SEVERITY_WARNING, &text, now_us)?
                }
            }
        }
        Ok(())
    }

    fn ack(
        &mut self,
        link: LinkId,
        asker: (u8, u8),
        command: MavCmd,
        result: MavResult,
        now_us: u64,
    ) -> anyhow::Result<()> {
        let ack = MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
            command,
            result,
            target_system: asker.0,
            target_component: asker.1,
            ..COMMAND_ACK_DATA::DEFAULT
        });
        self.send_vehicle(link, &ack, now_us)?;
        self.send_notices(now_us)
    }

    /// DO_SET_MODE / SET_MODE: only PX4 custom modes (base_mode bit CUSTOM_MODE_ENABLED).
    fn set_mode(&mut self, base_mode: u8, mode: CustomMode) -> MavResult {
        let e = &mut self.episode;
        let view = VehicleView::of(&e.world);
        if base_mode & 1 == 0 {
            return MavResult::MAV_RESULT_DENIED;
        }
        match FlightMode::from_px4(mode) {
            Some(mode) => e.autopilot.set_mode(mode, &view, &self.params),
            None => MavResult::MAV_RESULT_DENIED,
        }
    }

    // MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: the legacy 520 PX4 still serves.
    #[allow(deprecated)]
    fn command(
        &mut self,
        link: LinkId,
        asker: (u8, u8),
        command: MavCmd,
        p: [f32; 7],
        now_us: u64,
    ) -> anyhow::Result<()> {
        let e = &mut self.episode;
        let view = VehicleView::of(&e.world);
        let result = match command {
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM if p[0] == 0.0 || p[0] == 1.0 => {
                let arm = p[0] == 1.0;
                e.autopilot
                    .arm_disarm(arm, p[1] == FORCE_ARM_DISARM_MAGIC, &view, &self.params)
            }
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM => MavResult::MAV_RESULT_DENIED,
            MavCmd::MAV_CMD_DO_SET_MODE => {
                let mode = CustomMode {
                    main: p[1] as u8,
                    sub: p[2] as u8,
                };
                self.set_mode(p[0] as u8, mode)
            }
            MavCmd::MAV_CMD_NAV_TAKEOFF => e.autopilot.takeoff(
                f64::from(p[6]),
                self.cfg.home.altitude_amsl_m,
                &view,
                &self.params,
            ),
            MavCmd::MAV_CMD_NAV_LAND => e.autopilot.set_mode(FlightMode::Land, &view, &self.params),
            MavCmd::MAV_CMD_NAV_RETURN_TO_LAUNCH => {
                e.autopilot.set_mode(FlightMode::Rtl, &view, &self.params)
            }
            MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL => {
                self.schedules[link as usize].set_interval(p[0] as u32, p[1], self.boot_s)
            }
            MavCmd::MAV_CMD_REQUEST_MESSAGE | MavCmd::MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES => {
                let id = if command == MavCmd::MAV_CMD_REQUEST_MESSAGE {
                    p[0] as u32
                } else {
                    telemetry::id::AUTOPILOT_VERSION
                };
                match telemetry::vehicle_message(id, &self.snapshot(now_us)) {
                    Some(m) => {
                        self.send_vehicle(link, &m, now_us)?;
                        MavResult::MAV_RESULT_ACCEPTED
                    }
                    None => MavResult::MAV_RESULT_DENIED,
                }
            }
            _ => MavResult::MAV_RESULT_UNSUPPORTED,
        };
        self.ack(link, asker, command, result, now_us)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::world::TrajectorySetpoint;
    use mavwire::lvsf::{Pushed, Reassembler};

    fn small_camera(addr: SocketAddr, save_frames: Option<PathBuf>) -> CameraConfig {
        CameraConfig {
            params: CameraParams {
                width_px: 64,
                height_px: 48,
                rate_hz: 25.0,
                ..CameraParams::default()
            },
            addr,
            fragment_bytes: 1000,
            marker: None,
            save_frames,
            faults: CameraFaults::default(),
        }
    }

    /// Flies `seconds` of hover at 4 ms steps, ticking the stream after each.
    fn run(stream: &mut CameraStream, seconds: f64, mut after_tick: impl FnMut()) {
        let spec = Scenario::a().sample(0);
        let params = WorldParams::default();
        let mut world = World::new(&spec, &params, 0);
        let dt_s = params.integration.dt_s;
        let climb = TrajectorySetpoint::hold_position(nalgebra::Vector3::new(0.0, 0.0, -2.0), 0.0);
        let mut boot_s = 0.0;
        for _ in 0..(seconds / dt_s).round() as usize {
            world.step(&climb, true, dt_s);
            boot_s += dt_s;
            stream.tick(&world, 0, boot_s).expect("tick");
            after_tick();
        }
    }

    #[test]
    fn the_stream_sends_whole_frames_at_the_rate_in_simulated_time() {
        let receiver = UdpSocket::bind("127.0.0.1:0").expect("bind");
        receiver.set_nonblocking(true).expect("nonblocking");
        let addr = receiver.local_addr().expect("addr");
        let mut stream = CameraStream::open(&small_camera(addr, None), 0).expect("open");
        let mut reassembler = Reassembler::default();
        let mut frames = Vec::new();
        let mut buf = vec![0u8; 65_536];
        run(&mut stream, 1.0, || {
            while let Ok(n) = receiver.recv(&mut buf) {
                if let Pushed::Completed(_) = reassembler.push(&buf[..n]) {
                    frames.push(reassembler.take_latest().expect("completed"));
                }
            }
        });
        assert_eq!(reassembler.stats().malformed, 0);
        assert_eq!(frames.len(), 26, "due at 0, 0.04, ..., 1.0 s");
        for (k, frame) in frames.iter().enumerate() {
            assert_eq!(frame.meta.sequence, k as u32);
            assert_eq!((frame.meta.width_px, frame.meta.height_px), (64, 48));
            // Due at k / 25 s, rendered at the first 4 ms step at or after it.
            let due_us = k as f64 * 40_000.0;
            let late_us = frame.meta.timestamp_us as f64 - due_us;
            assert!(
                (0.0..4_000.5).contains(&late_us),
                "frame {k}: {late_us} us late"
            );
        }
        assert_eq!(stream.stats.not_sent, 0);
    }

    #[test]
    fn camera_drops_are_seeded_and_leave_sequence_gaps() {
        let received = |seed| {
            let receiver = UdpSocket::bind("127.0.0.1:0").expect("bind");
            receiver.set_nonblocking(true).expect("nonblocking");
            let mut cfg = small_camera(receiver.local_addr().expect("addr"), None);
            cfg.faults.drop_probability = 0.5;
            cfg.faults.seed = seed;
            let mut stream = CameraStream::open(&cfg, 0).expect("open");
            let mut reassembler = Reassembler::default();
            let mut sequences = Vec::new();
            let mut buf = vec![0u8; 65_536];
            run(&mut stream, 2.0, || {
                while let Ok(n) = receiver.recv(&mut buf) {
                    if let Pushed::Completed(sequence) = reassembler.push(&buf[..n]) {
                        sequences.push(sequence);
                    }
                }
            });
            let stats = stream.stats;
            assert_eq!(stats.frames, 51);
            assert_eq!(sequences.len() as u64, stats.frames - stats.dropped);
            sequences
        };
        let a = received(4);
        assert_eq!(a, received(4), "same seed, same drops");
        assert_ne!(a, received(5));
        assert!(
            (15..=36).contains(&a.len()),
            "{} of 51 frames sent",
            a.len()
        );
    }

    #[test]
    fn no_receiver_is_fine_and_frames_are_saved() {
        let dir = std::env::temp_dir().join(format!("sitl-frames-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        // A port nobody listens on.
        let closed = UdpSocket::bind("127.0.0.1:0")
            .expect("bind")
            .local_addr()
            .expect("addr");
        let mut stream =
            CameraStream::open(&small_camera(closed, Some(dir.join("a"))), 0).expect("open");
        run(&mut stream, 0.2, || {});
        assert_eq!(stream.sequence, 6, "due at 0, 0.04, ..., 0.2 s");
        assert_eq!(stream.stats.frames, 6);
        for k in 0..6 {
            let saved =
                image::open(dir.join("a").join(format!("frame_{k:06}.png"))).expect("a PNG");
            assert_eq!((saved.width(), saved.height()), (64, 48));
            assert_eq!(saved.color(), image::ColorType::L8);
        }
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_bad_camera_config_fails_at_open() {
        let addr = SocketAddr::from((Ipv4Addr::LOCALHOST, 9));
        let mut cfg = small_camera(addr, None);
        cfg.fragment_bytes = 0;
        assert!(CameraStream::open(&cfg, 0).is_err());
        cfg.fragment_bytes = 1; // 3072 fragments: fine
        assert!(CameraStream::open(&cfg, 0).is_ok());
        cfg.params.width_px = 320;
        cfg.params.height_px = 240; // 76,800 fragments of 1 byte: too many
        assert!(CameraStream::open(&cfg, 0).is_err());
        let mut cfg = small_camera(addr, None);
        cfg.marker = Some(PathBuf::from("/nonexistent/marker.png"));
        let error = CameraStream::open(&cfg, 0).err().expect("no such marker");
        assert!(format!("{error:#}").contains("cannot read the marker image"));
    }
}
