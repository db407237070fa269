//! The flight: a state machine over the link, the offboard part, the camera and the control
//! step, each transition logged.
//!
//! wait for the heartbeat -> preflight (policy, contract vs camera and marker, frame rate,
//! marker template; any failure refuses to arm) -> arm -> take off -> wait for the marker ->
//! OFFBOARD -> per control period: LVS -> observation -> policy -> velocity setpoint, decided by
//! the [`Supervisor`] (failsafes) -> touchdown (ON_GROUND) -> disarm -> summary.
//!
//! `--dry-run` stops after the preflight and runs the pipeline on the frames, logging the
//! setpoints it would send: the link is opened read-only, so no command or setpoint can leave.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use image::GrayImage;
use lvs::lens::Calibration;
use lvs::marker::MARKER_SIDE_M;
use lvs::state::StateParams;
use lvs::{DetectorParams, LandingVisionSystem, MarkerTemplate};
use mavlink::dialects::common::{
    MavLandedState, MavMessage, DISTANCE_SENSOR_DATA, LOCAL_POSITION_NED_DATA,
};
use mavlink::MAVLinkV2MessageRaw;
use mavwire::signing::SigningArgs;
use serde::Serialize;

use crate::address::MavlinkAddress;
use crate::camera::{CameraFrame, CameraSource};
use crate::control::ControlStep;
use crate::link::{Link, LinkCounts, LinkError, Px4Mode, Streams, Telemetry, Tlog};
use crate::offboard::{velocity_setpoint, Offboard};
use crate::supervisor::{
    AbortAction, Cadence, Decision, FlightConfig, Inputs, PolicyAction, PolicyOutput, Stop,
    Supervisor,
};
use policy::{Contract, Policy};

/// `companion [fly flags]`: the landing flight.
#[derive(Debug, Clone, clap::Args)]
pub struct FlyArgs {
    /// The autopilot: udp:|udpin:|udpout:|tcpin:|tcpout:HOST:PORT or serial:DEVICE:BAUD.
    #[arg(long, default_value = "udpin:0.0.0.0:14540")]
    pub mavlink: String,
    /// The camera: udp:HOST:PORT (the LVSF stream), dir:PATH (replay), v4l2:DEVICE.
    #[arg(long, default_value = "udp:127.0.0.1:5600")]
    pub camera: String,
    /// The policy (ONNX with its contract).
    #[arg(long, default_value = "models/land-acl-td3.onnx")]
    pub policy: PathBuf,
    /// The marker image (PNG or JPEG).
    #[arg(long, default_value = "models/marker.png")]
    pub marker: PathBuf,
    /// Physical side of the printed marker, metres.
    #[arg(long, default_value_t = MARKER_SIDE_M)]
    pub marker_side_m: f64,
    /// The camera's horizontal field of view, degrees (checked against the policy's contract;
    /// not used with --camera-calibration).
    #[arg(long, default_value_t = 120.0)]
    pub camera_fov_deg: f64,
    /// The camera's lens, an OpenCV / ROS camera_info YAML (plumb_bob or equidistant): every
    /// frame is rectified to the policy's pinhole before the LVS. Refused if its image size is
    /// not the policy's or its field of view does not cover the policy's pinhole.
    #[arg(long, value_name = "FILE")]
    pub camera_calibration: Option<PathBuf>,
    /// Thresholds from a TOML file (the fields of FlightConfig); flags below override it.
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Takeoff altitude above home, metres [default: 3.5].
    #[arg(long)]
    pub takeoff_alt_m: Option<f32>,
    /// T1: marker unseen this long -> hold and climb, seconds [default: 2].
    #[arg(long)]
    pub marker_lost_hold_s: Option<f64>,
    /// T2: marker unseen this long -> the abort action, seconds [default: 10].
    #[arg(long)]
    pub marker_lost_abort_s: Option<f64>,
    /// What aborts hand over to: land | return [default: land].
    #[arg(long, value_parser = parse_abort_action)]
    pub abort_action: Option<AbortAction>,
    /// Altitude limit above home, metres [default: 8].
    #[arg(long)]
    pub max_altitude_m: Option<f32>,
    /// Horizontal distance limit from home, metres [default: 60].
    #[arg(long)]
    pub max_distance_m: Option<f32>,
    /// Landing time limit after OFFBOARD starts, seconds [default: 90].
    #[arg(long)]
    pub max_flight_s: Option<f64>,
    /// The autopilot is lost after this long without any message from it, seconds [default: 3].
    #[arg(long)]
    pub autopilot_timeout_s: Option<f64>,
    /// Preflight asks the autopilot for the rangefinder and velocity at this rate, Hz; 0 keeps
    /// its rates [default: 50].
    #[arg(long)]
    pub telemetry_rate_hz: Option<f64>,
    /// Connect, check everything, run the pipeline and log the setpoints it would send; never
    /// arm, change the mode or send a setpoint or command.
    #[arg(long)]
    pub dry_run: bool,
    /// How long a dry run runs the pipeline, seconds of autopilot time [default: 10].
    #[arg(long)]
    pub dry_run_s: Option<f64>,
    /// Write a tlog of every MAVLink frame in and out.
    #[arg(long, value_name = "FILE")]
    pub tlog: Option<PathBuf>,
    /// Write frames.csv (one row per control period), companion.log and summary.json here.
    #[arg(long, value_name = "DIR")]
    pub log_dir: Option<PathBuf>,
    /// With --log-dir, also save every Nth processed camera frame, as received, as
    /// DIR/frames/SEQ.png (SEQ: frames.csv's frame_seq), for the landing picture
    /// (`scripts/landing_picture.py`).
    #[arg(long, value_name = "N", requires = "log_dir", value_parser = clap::value_parser!(u64).range(1..))]
    pub frames_every: Option<u64>,
    /// System ids of the ground stations whose messages are accepted besides the autopilot's
    /// (comma-separated) [default: 255]; everything else is dropped and counted.
    #[arg(long, value_name = "SYSID[,SYSID]", value_delimiter = ',')]
    pub gcs: Option<Vec<u8>>,
    // With a key, everything sent is signed and every frame received must be correctly signed
    // and fresh; the rest is dropped and counted (the summary's link.signing).
    #[command(flatten)]
    pub signing: SigningArgs,
}

fn parse_abort_action(text: &str) -> Result<AbortAction, String> {
    match text {
        "land" => Ok(AbortAction::Land),
        "return" => Ok(AbortAction::Return),
        _ => Err(format!("expected land or return, not '{text}'")),
    }
}

impl FlyArgs {
    /// The effective configuration: defaults, then the TOML file, then the flags.
    pub fn flight_config(&self) -> anyhow::Result<FlightConfig> {
        let mut c = match &self.config {
            Some(path) => {
                let text = std::fs::read_to_string(path)
                    .with_context(|| format!("--config: cannot read {}", path.display()))?;
                toml::from_str(&text).map_err(|e| {
                    let line = e
                        .span()
                        .map_or(1, |span| 1 + text[..span.start].matches('\n').count());
                    anyhow::anyhow!(
                        "--config {} line {line}: {}",
                        path.display(),
                        e.message().replace('\n', " ")
                    )
                })?
            }
            None => FlightConfig::default(),
        };
        macro_rules! set {
            ($($field:ident),*) => {$(if let Some(v) = self.$field { c.$field = v; })*};
        }
        set!(
            takeoff_alt_m,
            marker_lost_hold_s,
            marker_lost_abort_s,
            abort_action,
            max_altitude_m,
            max_distance_m,
            max_flight_s,
            dry_run_s,
            telemetry_rate_hz
        );
        if let Some(v) = self.autopilot_timeout_s {
            c.link.autopilot_timeout_s = v;
        }
        if let Some(ids) = &self.gcs {
            c.link.ground_station_ids = ids.clone();
        }
        c.validate().map_err(|e| anyhow::anyhow!("config: {e}"))?;
        Ok(c)
    }
}

/// Latency figures of the control periods, microseconds.
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct Latency {
    pub median_us: u64,
    pub p99_us: u64,
    pub max_us: u64,
}

impl Latency {
    pub fn of(samples: &[u64]) -> Self {
        if samples.is_empty() {
            return Self::default();
        }
        let mut s = samples.to_vec();
        s.sort_unstable();
        let at = |q: f64| s[((s.len() - 1) as f64 * q).round() as usize];
        Self {
            median_us: at(0.5),
            p99_us: at(0.99),
            max_us: s[s.len() - 1],
        }
    }
}

/// The JSON line printed at exit.
#[derive(Debug, Clone, Serialize)]
pub struct Summary {
    pub event: &'static str,
    /// landed | dry_run | yielded | marker_lost | marker_not_found | altitude_limit |
    /// distance_limit | bad_action | flight_timeout | link_lost | offboard_failed
    pub outcome: String,
    pub detail: String,
    pub dry_run: bool,
    /// Autopilot time from the switch to OFFBOARD (the dry run: from its start) to the end, s.
    pub time_s: f64,
    pub frames_received: u64,
    pub frames_dropped: u64,
    pub frames_processed: u64,
    pub detections: u64,
    pub detection_rate: f64,
    /// Frame in -> setpoint out, µs.
    pub latency: Latency,
    /// The full-frame acquisitions after the frames that found nothing (run after their
    /// setpoints, so not part of `latency`; each must end before the next frame), µs.
    pub acquisition: Latency,
    pub final_mode: Option<String>,
    pub armed: Option<bool>,
    pub landed_state: Option<String>,
    pub messages_sent: u64,
    /// What the link received and dropped (strangers, bad signatures, malformed frames).
    pub link: LinkCounts,
    /// The rates the observation's telemetry arrived at, Hz: in a flight from its request
    /// ([`FlightConfig::telemetry_rate_hz`]) to the end, in a dry run over the run.
    pub telemetry_rates_hz: Option<Streams<f64>>,
}

impl Summary {
    /// Exit 0 for a landing and a finished dry run.
    pub fn succeeded(&self) -> bool {
        matches!(self.outcome.as_str(), "landed" | "dry_run")
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Phase {
    WaitHeartbeat,
    Preflight,
    DryRun,
    Arm,
    Takeoff,
    WaitMarker,
    StartOffboard,
    Landing,
    Reacquire,
    FinalDescent,
    Touchdown,
    Done,
}

/// The per-frame CSV, and every Nth frame's image.
struct FrameLog {
    out: BufWriter<File>,
    /// Where the images go, and N.
    images: Option<(PathBuf, u64)>,
    rows: u64,
}

impl FrameLog {
    /// frames.csv in `dir`, and with `frames_every` = Some(N) every Nth image in dir/frames/.
    fn create(dir: &Path, n_obs: usize, frames_every: Option<u64>) -> anyhow::Result<Self> {
        let path = dir.join("frames.csv");
        let mut out = BufWriter::new(
            File::create(&path).with_context(|| format!("cannot create {}", path.display()))?,
        );
        let obs: Vec<String> = (0..n_obs).map(|i| format!("obs_{i}")).collect();
        let corners: Vec<String> = (0..4)
            .map(|i| format!("corner_{i}_x_px,corner_{i}_y_px"))
            .collect();
        writeln!(
            out,
            "t_s,frame_seq,frame_t_s,phase,detected,center_x_px,center_y_px,{},action_0,action_1,action_2,velocity_n_m_s,velocity_e_m_s,velocity_d_m_s,sent,latency_us,step_us,acquisition_us,{}",
            obs.join(","),
            corners.join(",")
        )?;
        let images = match frames_every {
            Some(every) => {
                let frames = dir.join("frames");
                std::fs::create_dir_all(&frames)
                    .with_context(|| format!("cannot create {}", frames.display()))?;
                Some((frames, every))
            }
            None => None,
        };
        Ok(Self {
            out,
            images,
            rows: 0,
        })
    }
}

struct Row<'a> {
    t_s: f64,
    frame: &'a CameraFrame,
    phase: Phase,
    detected: bool,
    center_px: Option<[f32; 2]>,
    /// The marker's four corners in the frame, when found.
    corners_px: Option<[[f32; 2]; 4]>,
    observation: &'a [f32],
    action: Option<[f32; 3]>,
    velocity: Option<[f32; 3]>,
    sent: bool,
    latency_us: u64,
    step_us: u64,
    /// The acquisition after the setpoint, when the frame found nothing, µs.
    acquisition_us: Option<u64>,
}

fn write_row(log: &mut Option<FrameLog>, r: &Row) -> anyhow::Result<()> {
    let Some(log) = log else { return Ok(()) };
    let opt = |v: Option<f32>| v.map_or(String::new(), |v| v.to_string());
    let obs: Vec<String> = r.observation.iter().map(|v| v.to_string()).collect();
    let corners = match r.corners_px {
        Some(c) => c.map(|[x, y]| format!("{x:.1},{y:.1}")).join(","),
        None => ",,,,,,,".to_string(),
    };
    writeln!(
        log.out,
        "{:.3},{},{:.3},{:?},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}",
        r.t_s,
        r.frame.sequence,
        r.frame.timestamp_us as f64 / 1e6,
        r.phase,
        u8::from(r.detected),
        r.center_px
            .map_or(String::new(), |c| format!("{:.1}", c[0])),
        r.center_px
            .map_or(String::new(), |c| format!("{:.1}", c[1])),
        obs.join(","),
        opt(r.action.map(|a| a[0])),
        opt(r.action.map(|a| a[1])),
        opt(r.action.map(|a| a[2])),
        opt(r.velocity.map(|v| v[0])),
        opt(r.velocity.map(|v| v[1])),
        opt(r.velocity.map(|v| v[2])),
        u8::from(r.sent),
        r.latency_us,
        r.step_us,
        r.acquisition_us.map_or(String::new(), |us| us.to_string()),
        corners
    )?;
    if let Some((dir, every)) = &log.images {
        if log.rows % every == 0 {
            let path = dir.join(format!("{:06}.png", r.frame.sequence));
            r.frame
                .image
                .save(&path)
                .with_context(|| format!("cannot write {}", path.display()))?;
        }
    }
    log.rows += 1;
    Ok(())
}

/// Checks the camera's frame size against the policy's contract.
pub fn check_frame_size(contract: &Contract, (w, h): (u32, u32)) -> Result<(), String> {
    if (w, h) != (contract.camera_width_px, contract.camera_height_px) {
        return Err(format!(
            "the policy was trained on {}x{} frames, the camera sends {w}x{h}",
            contract.camera_width_px, contract.camera_height_px
        ));
    }
    Ok(())
}

/// Checks the policy's contract against the camera and marker the companion has: the pinhole
/// camera's field of view (None: a calibrated lens, checked by [`ControlStep::with_lens`]).
pub fn check_contract(
    contract: &Contract,
    camera_fov_deg: Option<f64>,
    marker_side_m: f64,
) -> Result<(), String> {
    if let Some(fov_deg) = camera_fov_deg.filter(|f| (contract.camera_fov_deg - f).abs() > 0.5) {
        return Err(format!(
            "the policy was trained with a {} deg field of view, the camera has {fov_deg} deg (--camera-fov-deg)",
            contract.camera_fov_deg
        ));
    }
    if (contract.marker_side_m - marker_side_m).abs() > 1e-3 * marker_side_m.max(1e-3) {
        return Err(format!(
            "the policy was trained on a {} m marker, this one is {marker_side_m} m (--marker-side-m)",
            contract.marker_side_m
        ));
    }
    if !(contract.control_rate_hz.is_finite() && contract.control_rate_hz > 0.0) {
        return Err(format!(
            "the policy declares a control rate of {} Hz",
            contract.control_rate_hz
        ));
    }
    Ok(())
}

fn mode_name(t: &Telemetry) -> Option<String> {
    t.heartbeat.map(|h| format!("{:?}", h.mode))
}

fn landed_name(t: &Telemetry) -> Option<String> {
    t.landed_state.map(|s| match s {
        MavLandedState::MAV_LANDED_STATE_ON_GROUND => "ON_GROUND".to_string(),
        MavLandedState::MAV_LANDED_STATE_IN_AIR => "IN_AIR".to_string(),
        MavLandedState::MAV_LANDED_STATE_TAKEOFF => "TAKEOFF".to_string(),
        MavLandedState::MAV_LANDED_STATE_LANDING => "LANDING".to_string(),
        other => format!("{other:?}"),
    })
}

/// How long the setpoint stream runs before the flight asks for OFFBOARD, seconds of autopilot
/// time (two of the stream's resends; PX4 wants a live stream, MAVSDK asks after one setpoint).
const OFFBOARD_PRIME_S: f64 = 0.1;

/// The running flight: everything the state machine uses.
struct Flight {
    config: FlightConfig,
    link: Arc<Link>,
    camera: CameraSource,
    camera_spec: String,
    control: ControlStep,
    cadence: Cadence,
    log: Option<FrameLog>,
    phase: Phase,
    processed: u64,
    detections: u64,
    latencies_us: Vec<u64>,
    /// How long each acquisition took, µs.
    acquisitions_us: Vec<u64>,
    setpoint_bytes: MAVLinkV2MessageRaw,
    /// Autopilot time and telemetry counts where `telemetry_rates_hz` is counted from.
    streams_since: Option<(f64, Streams<u64>)>,
}

/// What one processed period gave.
struct Period {
    detected: bool,
    /// The marker's centre in the frame, pixels, when found.
    center_px: Option<[f32; 2]>,
    /// Its four corners, pixels, when found.
    corners_px: Option<[[f32; 2]; 4]>,
    action: PolicyOutput,
    frame: CameraFrame,
    t_s: f64,
    /// The control step's own time (LVS, observation, policy), µs: the latency less the wait
    /// for the control loop and the send.
    step_us: u64,
}

impl Flight {
    fn enter(&mut self, phase: Phase) {
        tracing::info!(from = ?self.phase, to = ?phase, "flight state");
        self.phase = phase;
    }

    fn autopilot_time_s(&self) -> f64 {
        self.link.telemetry().autopilot_time_s.unwrap_or(0.0)
    }

    /// Waits up to `timeout_s` of autopilot time (with a wall-clock cap, for a clock that does
    /// not advance) for `condition`.
    fn wait_autopilot(
        &self,
        timeout_s: f64,
        mut condition: impl FnMut(&Telemetry) -> bool,
    ) -> Result<Option<Telemetry>, LinkError> {
        let start_s = self.autopilot_time_s();
        let wall_cap = Instant::now() + Duration::from_secs_f64(timeout_s * 4.0 + 5.0);
        loop {
            if let Some(t) = self
                .link
                .wait_until(Duration::from_millis(100), &mut condition)?
            {
                return Ok(Some(t));
            }
            if self.autopilot_time_s() - start_s > timeout_s || Instant::now() > wall_cap {
                return Ok(None);
            }
        }
    }

    /// Takes the next frame if one is due this control period, and runs the control step on it.
    fn next_period(&mut self) -> anyhow::Result<Option<Period>> {
        let Some(frame) = self.camera.next_frame(Duration::from_millis(20))? else {
            return Ok(None);
        };
        if !self.cadence.due(frame.timestamp_us) {
            return Ok(None);
        }
        let telemetry = self.link.telemetry();
        let start = Instant::now();
        let step = self.control.step(&frame.image, &telemetry.vehicle());
        let step_us = start.elapsed().as_micros() as u64;
        self.processed += 1;
        let detected = step.lvs.detection.is_some();
        self.detections += u64::from(detected);
        let action = match (&step.action, step.velocity_ned_m_s) {
            (Ok(a), Some(v)) => Ok(PolicyAction {
                velocity_ned_m_s: v,
                action: *a,
            }),
            (Err(e), _) => {
                tracing::error!(error = %e, "the policy failed");
                Err(())
            }
            (Ok(_), None) => Err(()),
        };
        let t_s = telemetry.autopilot_time_s.unwrap_or(0.0);
        Ok(Some(Period {
            detected,
            center_px: step.lvs.detection.as_ref().map(|d| d.center_px),
            corners_px: step.lvs.detection.as_ref().map(|d| d.corners_px),
            action,
            frame,
            t_s,
            step_us,
        }))
    }

    /// Ends a period once its setpoint is sent (`velocity`: what was, or in a dry run would
    /// be, sent): its latency, the LVS's acquisition if the frame found nothing (off the
    /// latency, before the next frame), and its row.
    fn end_period(
        &mut self,
        p: &Period,
        velocity: Option<[f32; 3]>,
        sent: bool,
    ) -> anyhow::Result<()> {
        // The encode of the setpoint belongs to the latency (the dry run encodes what it would send).
        if let Some(v) = velocity {
            if !sent {
                self.setpoint_bytes.serialize_message(
                    mavlink::MavHeader::default(),
                    &MavMessage::SET_POSITION_TARGET_LOCAL_NED(velocity_setpoint(
                        self.link.boot_ms(),
                        v,
                    )),
                );
            }
        }
        let latency_us = p.frame.received_at.elapsed().as_micros() as u64;
        self.latencies_us.push(latency_us);
        let acquisition_us = (!p.detected).then(|| {
            let start = Instant::now();
            self.control.acquire(&p.frame.image);
            start.elapsed().as_micros() as u64
        });
        self.acquisitions_us.extend(acquisition_us);
        let row = Row {
            t_s: p.t_s,
            frame: &p.frame,
            phase: self.phase,
            detected: p.detected,
            center_px: p.center_px,
            corners_px: p.corners_px,
            observation: self.control.observation(),
            action: p.action.ok().map(|a| a.action),
            velocity,
            sent,
            latency_us,
            step_us: p.step_us,
            acquisition_us,
        };
        write_row(&mut self.log, &row)?;
        if self.phase == Phase::DryRun {
            tracing::info!(
                t_s = p.t_s,
                seq = p.frame.sequence,
                detected = p.detected,
                velocity_ned_m_s = ?velocity,
                latency_us,
                "dry run: would send this setpoint"
            );
        }
        Ok(())
    }

    /// Drops the frame that arrived while the flight waited on the autopilot (the take-off,
    /// the switch to OFFBOARD), if any: it has aged in the queue, and the setpoint flown on it
    /// would be that much late. The control takes the next frame instead.
    fn drop_waiting_frame(&mut self) {
        if matches!(self.camera, CameraSource::Dir(_)) {
            // A replay's frames wait for no one: each is shown when due.
            return;
        }
        if let Ok(Some(frame)) = self.camera.next_frame(Duration::ZERO) {
            tracing::debug!(
                seq = frame.sequence,
                waited_us = frame.received_at.elapsed().as_micros() as u64,
                "dropped a frame that waited through a blocking step"
            );
        }
    }

    /// Runs the pipeline once on `frame`, tracking and acquisition, and forgets it: the first
    /// run of each allocates its buffers (and tract its plan's), which would otherwise land
    /// in the first control period's latency.
    fn warm_up(&mut self, frame: &GrayImage) {
        let vehicle = self.link.telemetry().vehicle();
        let start = Instant::now();
        let _ = self.control.step(frame, &vehicle);
        self.control.acquire(frame);
        let _ = self.control.step(frame, &vehicle);
        self.control.reset();
        tracing::info!(
            warm_up_us = start.elapsed().as_micros() as u64,
            "preflight: pipeline warmed up"
        );
    }

    /// The next frame, waiting as long as the preflight's frame check allows.
    fn preflight_frame(&mut self) -> anyhow::Result<CameraFrame> {
        let timeout = Duration::from_secs_f64(self.config.preflight_frames_s.max(2.0));
        self.camera
            .next_frame(timeout)?
            .with_context(|| format!("no camera frames from {}", self.camera_spec))
    }

    /// The preflight frame check: frames arrive, at the contract's size and at least at the
    /// configured fraction of the control rate.
    fn check_frames(&mut self) -> anyhow::Result<()> {
        let contract = self.control.contract().clone();
        let first = self.preflight_frame()?;
        check_frame_size(&contract, first.image.dimensions()).map_err(anyhow::Error::msg)?;
        self.warm_up(&first.image);
        if matches!(self.camera, CameraSource::Dir(_)) {
            // A replay is paced at the contract rate by construction; its first frame is the
            // pipeline's first.
            self.cadence = Cadence::new(contract.control_rate_hz);
            return Ok(());
        }
        // The rate is counted from a frame after the warm-up, which a slow computer may take
        // a good part of the window for.
        let first = self.preflight_frame()?;
        let (t0, mut last, mut n) = (first.timestamp_us, first.timestamp_us, 1u64);
        let window_us = (self.config.preflight_frames_s * 1e6) as u64;
        let wall_cap =
            Instant::now() + Duration::from_secs_f64(self.config.preflight_frames_s * 4.0 + 5.0);
        while last.saturating_sub(t0) < window_us && Instant::now() < wall_cap {
            self.link.check()?;
            if let Some(f) = self.camera.next_frame(Duration::from_millis(100))? {
                last = f.timestamp_us;
                n += 1;
            }
        }
        let span_s = last.saturating_sub(t0) as f64 / 1e6;
        let rate_hz = if span_s > 0.0 {
            (n - 1) as f64 / span_s
        } else {
            0.0
        };
        let needed_hz = contract.control_rate_hz * self.config.min_frame_rate_fraction;
        tracing::info!(
            frames = n,
            span_s,
            rate_hz,
            needed_hz,
            "preflight: camera frame rate"
        );
        if rate_hz < needed_hz || span_s * 1e6 < window_us as f64 * 0.5 {
            bail!(
                "camera frames arrive at {rate_hz:.1} Hz over {span_s:.1} s; the policy needs {needed_hz:.1} Hz"
            );
        }
        Ok(())
    }

    fn summary(&self, outcome: &str, detail: String, started_s: f64) -> Summary {
        let t = self.link.telemetry();
        let stats = self.camera.stats();
        Summary {
            event: "companion_summary",
            outcome: outcome.to_string(),
            detail,
            dry_run: self.phase == Phase::DryRun,
            time_s: t.autopilot_time_s.map_or(0.0, |now| now - started_s),
            frames_received: stats.frames,
            frames_dropped: stats.dropped,
            frames_processed: self.processed,
            detections: self.detections,
            detection_rate: if self.processed > 0 {
                self.detections as f64 / self.processed as f64
            } else {
                0.0
            },
            latency: Latency::of(&self.latencies_us),
            acquisition: Latency::of(&self.acquisitions_us),
            final_mode: mode_name(&t),
            armed: t.heartbeat.map(|h| h.armed),
            landed_state: landed_name(&t),
            messages_sent: self.link.sent(),
            link: self.link.counts(),
            telemetry_rates_hz: self.streams_since.and_then(|(since_s, since)| {
                let span_s = t.autopilot_time_s? - since_s;
                let rate_hz = |n: u64, n0: u64| (n - n0) as f64 / span_s;
                (span_s > 0.0).then(|| Streams {
                    distance_sensor: rate_hz(t.received.distance_sensor, since.distance_sensor),
                    local_position_ned: rate_hz(
                        t.received.local_position_ned,
                        since.local_position_ned,
                    ),
                })
            }),
        }
    }

    /// What the offboard stream flies before the supervisor decides: the policy's velocity
    /// within PX4's limits, or none (hover) for a failed action.
    fn streamed_velocity(&self, p: &Period) -> [f32; 3] {
        match p.action {
            Ok(a) => self.config.limits.clamp(a.velocity_ned_m_s),
            Err(()) => [0.0; 3],
        }
    }

    fn count_streams_from_now(&mut self) {
        let t = self.link.telemetry();
        self.streams_since = Some((t.autopilot_time_s.unwrap_or(0.0), t.received));
    }

    /// Asks for the rangefinder and velocity at `telemetry_rate_hz`. A refusal only warns: the
    /// flight goes on with older readings than training's.
    fn request_telemetry_rates(&mut self) {
        let rate_hz = self.config.telemetry_rate_hz;
        if rate_hz > 0.0 {
            let results = [
                (
                    "DISTANCE_SENSOR",
                    self.link.set_message_rate::<DISTANCE_SENSOR_DATA>(rate_hz),
                ),
                (
                    "LOCAL_POSITION_NED",
                    self.link
                        .set_message_rate::<LOCAL_POSITION_NED_DATA>(rate_hz),
                ),
            ];
            for (message, result) in results {
                match result {
                    Ok(()) => tracing::info!(message, rate_hz, "telemetry rate set"),
                    Err(e) => tracing::warn!(
                        message,
                        rate_hz,
                        error = %e,
                        "telemetry rate not set: the observation reads older values than in training"
                    ),
                }
            }
        }
        self.count_streams_from_now();
    }

    fn dry_run(&mut self) -> anyhow::Result<Summary> {
        self.enter(Phase::DryRun);
        self.count_streams_from_now();
        let started_s = self.autopilot_time_s();
        let wall_cap = Instant::now() + Duration::from_secs_f64(self.config.dry_run_s * 4.0 + 10.0);
        let limits = self.config.limits;
        while self.autopilot_time_s() - started_s < self.config.dry_run_s
            && Instant::now() < wall_cap
            && !self.camera.is_finished()
        {
            if let Err(e) = self.link.check() {
                return Ok(self.summary("link_lost", e.to_string(), started_s));
            }
            if let Some(p) = self.next_period()? {
                let velocity = p.action.ok().map(|a| limits.clamp(a.velocity_ned_m_s));
                self.end_period(&p, velocity, false)?;
            }
        }
        Ok(self.summary("dry_run", "nothing was sent".into(), started_s))
    }

    /// Hands the vehicle to the autopilot in `mode` (still streaming, so the switch is not an
    /// offboard loss), then stops streaming.
    fn hand_over(&mut self, offboard: Option<&Offboard>, mode: Px4Mode) -> String {
        let result = self.link.set_mode(mode);
        if let Some(offboard) = offboard {
            offboard.stop_streaming();
        }
        match result {
            Ok(()) => format!("handed over to {mode:?}"),
            Err(e) => format!("could not switch to {mode:?}: {e}"),
        }
    }

    fn fly(&mut self) -> anyhow::Result<Summary> {
        let c = self.config.clone();
        self.request_telemetry_rates();
        self.enter(Phase::Arm);
        let t = self.link.telemetry();
        let global = t.global_position.context(
            "no GLOBAL_POSITION_INT from the autopilot: cannot compute the takeoff altitude",
        )?;
        let home_amsl_m = (global.alt - global.relative_alt) as f32 / 1000.0;
        self.link.arm().context("arm")?;
        self.enter(Phase::Takeoff);
        self.link
            .takeoff(home_amsl_m + c.takeoff_alt_m)
            .context("takeoff")?;
        let reached = self.wait_autopilot(c.takeoff_timeout_s, |t| {
            t.local_position
                .as_ref()
                .is_some_and(|p| -p.z >= c.takeoff_alt_m - 0.15)
                && t.heartbeat.is_some_and(|h| h.mode == Px4Mode::Hold)
        });
        match reached {
            Ok(Some(_)) => {}
            Ok(None) => bail!(
                "takeoff: {} m not reached within {} s",
                c.takeoff_alt_m,
                c.takeoff_timeout_s
            ),
            Err(e) => return Ok(self.summary("link_lost", e.to_string(), self.autopilot_time_s())),
        }
        self.enter(Phase::WaitMarker);
        self.drop_waiting_frame();
        let search_started_s = self.autopilot_time_s();
        let first = loop {
            if let Err(e) = self.link.check() {
                return Ok(self.summary("link_lost", e.to_string(), search_started_s));
            }
            if self.autopilot_time_s() - search_started_s > c.marker_search_timeout_s {
                let detail = self.hand_over(None, c.abort_action.mode());
                return Ok(self.summary("marker_not_found", detail, search_started_s));
            }
            if let Some(p) = self.next_period()? {
                self.end_period(&p, None, false)?;
                if p.detected {
                    break p;
                }
            }
        };
        self.enter(Phase::StartOffboard);
        let offboard = Offboard::new(Arc::clone(&self.link));
        offboard.set_velocity_ned(self.streamed_velocity(&first))?;
        offboard.start_streaming()?;
        // PX4 takes OFFBOARD only from a vehicle that already receives setpoints: the policy
        // goes on flying the frames (PX4 holds) while the stream primes.
        while self.autopilot_time_s() < first.t_s + OFFBOARD_PRIME_S {
            if let Err(e) = self.link.check() {
                offboard.stop_streaming();
                return Ok(self.summary("link_lost", e.to_string(), first.t_s));
            }
            if let Some(p) = self.next_period()? {
                let velocity = self.streamed_velocity(&p);
                offboard.set_velocity_ned(velocity)?;
                self.end_period(&p, Some(velocity), true)?;
            }
        }
        if let Err(e) = self.link.set_mode(Px4Mode::Offboard) {
            let detail = format!("{e}; {}", self.hand_over(Some(&offboard), Px4Mode::Hold));
            return Ok(self.summary("offboard_failed", detail, first.t_s));
        }
        // PX4 acknowledges the switch once made; its heartbeat (1 Hz) reports it up to a second
        // later. Until a heartbeat sent after the acknowledgement arrives, the mode is OFFBOARD
        // (a heartbeat from before it would read as a switch away).
        let heartbeats_at_switch = self.link.telemetry().heartbeats_received;
        let started_s = self.autopilot_time_s();
        let mut supervisor = Supervisor::new(c.clone(), started_s);
        self.enter(Phase::Landing);
        loop {
            if let Err(e) = self.link.check() {
                offboard.stop_streaming();
                tracing::error!(error = %e, "autopilot lost: stopped commanding");
                return Ok(self.summary("link_lost", e.to_string(), started_s));
            }
            let period = self.next_period()?;
            let t = self.link.telemetry();
            let (altitude_m, distance_m) = t
                .local_position
                .map_or((0.0, 0.0), |p| (-p.z, p.x.hypot(p.y)));
            let inputs = Inputs {
                t_s: t.autopilot_time_s.unwrap_or(0.0),
                mode: match t.heartbeat {
                    Some(h) if t.heartbeats_received > heartbeats_at_switch => h.mode,
                    _ => Px4Mode::Offboard,
                },
                on_ground: t.landed_state == Some(MavLandedState::MAV_LANDED_STATE_ON_GROUND),
                altitude_m,
                distance_m,
                range_m: t.range_m,
                detected: period.as_ref().map(|p| p.detected),
                action: period.as_ref().map(|p| p.action),
            };
            let decision = supervisor.decide(&inputs);
            let velocity = match decision {
                Decision::Policy {
                    velocity_ned_m_s: v,
                } => {
                    if self.phase != Phase::Landing {
                        self.enter(Phase::Landing);
                    }
                    v
                }
                Decision::Reacquire {
                    velocity_ned_m_s: v,
                } => {
                    if self.phase != Phase::Reacquire {
                        self.enter(Phase::Reacquire);
                    }
                    v
                }
                Decision::FinalDescent {
                    velocity_ned_m_s: v,
                } => {
                    if self.phase != Phase::FinalDescent {
                        self.enter(Phase::FinalDescent);
                    }
                    v
                }
                Decision::Stop(stop) => return self.stop(stop, &offboard, &inputs, started_s),
            };
            if let Some(p) = period {
                offboard.set_velocity_ned(velocity)?;
                self.end_period(&p, Some(velocity), true)?;
            } else if matches!(
                decision,
                Decision::Reacquire { .. } | Decision::FinalDescent { .. }
            ) {
                offboard.set_velocity_ned(velocity)?;
            }
        }
    }

    fn stop(
        &mut self,
        stop: Stop,
        offboard: &Offboard,
        inputs: &Inputs,
        started_s: f64,
    ) -> anyhow::Result<Summary> {
        let c = self.config.clone();
        let outcome = serde_json::to_value(stop)?
            .as_str()
            .unwrap_or("stopped")
            .to_string();
        tracing::info!(?stop, t_s = inputs.t_s, "the companion stops flying");
        let detail = match stop {
            Stop::Landed => {
                self.enter(Phase::Touchdown);
                offboard.set_velocity_ned([0.0; 3])?;
                offboard.stop_streaming();
                let acknowledged = match self.link.disarm(false) {
                    Ok(()) => true,
                    Err(e) => {
                        tracing::warn!(error = %e, "disarm refused: waiting for the autopilot's auto-disarm");
                        false
                    }
                };
                let disarm_timeout_s = c.disarm_timeout_s;
                match self
                    .wait_autopilot(disarm_timeout_s, |t| t.heartbeat.is_some_and(|h| !h.armed))
                {
                    Ok(Some(_)) => "touchdown, disarmed".to_string(),
                    // PX4 acknowledges ARM_DISARM once done; an autopilot that goes quiet or
                    // loses the heartbeats that would show it has still disarmed.
                    Ok(None) | Err(LinkError::AutopilotSilent(_)) if acknowledged => {
                        "touchdown, disarm acknowledged (no disarmed heartbeat heard)".to_string()
                    }
                    Ok(None) => {
                        return Ok(self.summary(
                            "landed_not_disarmed",
                            format!("still armed {disarm_timeout_s} s after touchdown"),
                            started_s,
                        ))
                    }
                    Err(e) => return Err(e.into()),
                }
            }
            Stop::Yielded => {
                offboard.stop_streaming();
                format!(
                    "the mode was switched to {:?} by someone else: the companion yields and does not switch back",
                    inputs.mode
                )
            }
            Stop::BadAction => {
                offboard.set_velocity_ned([0.0; 3])?;
                self.hand_over(Some(offboard), Px4Mode::Hold)
            }
            Stop::MarkerLost | Stop::AltitudeLimit | Stop::DistanceLimit | Stop::FlightTimeout => {
                let mode = c.abort_action.mode();
                self.hand_over(Some(offboard), mode)
            }
        };
        self.enter(Phase::Done);
        Ok(self.summary(&outcome, detail, started_s))
    }
}

/// Sets up logging to stderr (and to `DIR/companion.log` with `--log-dir`).
pub fn init_tracing(log_dir: Option<&Path>) -> anyhow::Result<()> {
    use tracing_subscriber::fmt::writer::MakeWriterExt;
    let filter =
        || tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into());
    match log_dir {
        Some(dir) => {
            std::fs::create_dir_all(dir)
                .with_context(|| format!("--log-dir: cannot create {}", dir.display()))?;
            let path = dir.join("companion.log");
            let file = File::create(&path)
                .with_context(|| format!("--log-dir: cannot create {}", path.display()))?;
            tracing_subscriber::fmt()
                .with_writer(std::io::stderr.and(std::sync::Mutex::new(file)))
                .with_ansi(false)
                .with_env_filter(filter())
                .init();
        }
        None => tracing_subscriber::fmt()
            .with_writer(std::io::stderr)
            .with_env_filter(filter())
            .init(),
    }
    Ok(())
}

/// The whole flight (or dry run). An error is a refusal before arming (or a failure to take
/// off): one line, exit non-zero. After takeoff every end is a [`Summary`].
pub fn run(args: &FlyArgs) -> anyhow::Result<Summary> {
    let config = args.flight_config()?;
    tracing::info!(config = %serde_json::to_string(&config)?, ?args, "companion starting");
    let mut phase = Phase::Preflight;
    tracing::info!(?phase, "flight state");
    // The parts that need no link first: a bad policy or marker never gets near the vehicle.
    let policy = Policy::load(&args.policy).map_err(|e| anyhow::anyhow!("--policy: {e}"))?;
    let contract = policy.contract().clone();
    tracing::info!(?contract, "policy loaded");
    let pinhole_fov_deg = args
        .camera_calibration
        .is_none()
        .then_some(args.camera_fov_deg);
    check_contract(&contract, pinhole_fov_deg, args.marker_side_m)
        .map_err(|e| anyhow::anyhow!("preflight: {e}"))?;
    let template = MarkerTemplate::load(&args.marker, args.marker_side_m)
        .map_err(|e| anyhow::anyhow!("--marker: {e}"))?;
    let lvs = LandingVisionSystem::new(template, DetectorParams::default(), StateParams::default());
    let mut control = ControlStep::new(lvs, policy);
    if let Some(path) = &args.camera_calibration {
        let calibration =
            Calibration::load(path).map_err(|e| anyhow::anyhow!("--camera-calibration: {e}"))?;
        control = control
            .with_lens(&calibration)
            .map_err(|e| anyhow::anyhow!("--camera-calibration {}: {e}", path.display()))?;
    }
    let address =
        MavlinkAddress::parse(&args.mavlink).map_err(|e| anyhow::anyhow!("--mavlink: {e}"))?;
    let signing_key = args.signing.key()?;
    let camera = CameraSource::open(
        &args.camera,
        contract.control_rate_hz,
        (contract.camera_width_px, contract.camera_height_px),
    )
    .map_err(|e| anyhow::anyhow!("--camera: {e}"))?;
    let log = match &args.log_dir {
        Some(dir) => Some(FrameLog::create(
            dir,
            contract.layout.n_values(),
            args.frames_every,
        )?),
        None => None,
    };
    let tlog = match &args.tlog {
        Some(path) => Some(
            Tlog::create(path)
                .with_context(|| format!("--tlog: cannot create {}", path.display()))?,
        ),
        None => None,
    };
    let link = Link::open(
        &address,
        config.link.clone(),
        tlog,
        args.dry_run,
        signing_key,
    )
    .map_err(|e| anyhow::anyhow!("--mavlink: {e}"))?;
    phase = Phase::WaitHeartbeat;
    tracing::info!(?phase, "flight state");
    let autopilot = link
        .wait_for_autopilot(Duration::from_secs_f64(config.heartbeat_wait_s))
        .map_err(|e| anyhow::anyhow!("{e} on {address}"))?;
    tracing::info!(?autopilot, "autopilot found");
    let mut flight = Flight {
        cadence: Cadence::new(contract.control_rate_hz),
        config,
        link: Arc::clone(&link),
        camera,
        camera_spec: args.camera.clone(),
        control,
        log,
        phase,
        processed: 0,
        detections: 0,
        latencies_us: Vec::new(),
        acquisitions_us: Vec::new(),
        setpoint_bytes: MAVLinkV2MessageRaw::new(),
        streams_since: None,
    };
    flight.enter(Phase::Preflight);
    let result = flight
        .check_frames()
        .map_err(|e| anyhow::anyhow!("preflight: {e:#}"))
        .and_then(|()| {
            if args.dry_run {
                flight.dry_run()
            } else {
                flight.fly()
            }
        });
    if let Some(log) = flight.log.as_mut() {
        log.out.flush().context("frames.csv")?;
    }
    link.close();
    let summary = result?;
    if let Some(dir) = &args.log_dir {
        let path = dir.join("summary.json");
        std::fs::write(&path, serde_json::to_string_pretty(&summary)? + "\n")
            .with_context(|| format!("cannot write {}", path.display()))?;
    }
    Ok(summary)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn latency_quantiles() {
        let samples: Vec<u64> = (1..=100).collect();
        let l = Latency::of(&samples);
        assert_eq!((l.median_us, l.p99_us, l.max_us), (51, 99, 100));
        assert_eq!(Latency::of(&[]).p99_us, 0);
    }

    #[test]
    fn config_flags_override_the_file_and_bad_values_are_refused() {
        let dir = std::env::temp_dir().join(format!("companion-cfg-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("flight.toml");
        std::fs::write(
            &path,
            "takeoff_alt_m = 4.0\nmarker_lost_hold_s = 3.0\n[link]\nautopilot_timeout_s = 2.0\n",
        )
        .unwrap();
        let mut args = FlyArgs {
            mavlink: String::new(),
            camera: String::new(),
            policy: PathBuf::new(),
            marker: PathBuf::new(),
            marker_side_m: MARKER_SIDE_M,
            camera_fov_deg: 120.0,
            camera_calibration: None,
            config: Some(path.clone()),
            takeoff_alt_m: None,
            marker_lost_hold_s: Some(1.5),
            marker_lost_abort_s: None,
            abort_action: Some(AbortAction::Return),
            max_altitude_m: None,
            max_distance_m: None,
            max_flight_s: None,
            autopilot_timeout_s: None,
            telemetry_rate_hz: None,
            dry_run: false,
            dry_run_s: None,
            tlog: None,
            log_dir: None,
            frames_every: None,
            gcs: Some(vec![250, 255]),
            signing: SigningArgs::default(),
        };
        let c = args.flight_config().unwrap();
        assert_eq!(c.takeoff_alt_m, 4.0);
        assert_eq!(c.marker_lost_hold_s, 1.5, "the flag wins");
        assert_eq!(c.abort_action, AbortAction::Return);
        assert_eq!(c.link.autopilot_timeout_s, 2.0);
        assert_eq!(c.link.ground_station_ids, [250, 255]);
        args.marker_lost_abort_s = Some(0.5);
        let e = args.flight_config().unwrap_err().to_string();
        assert!(e.contains("marker_lost_abort_s"), "{e}");
        args.marker_lost_abort_s = None;
        assert_eq!(c.telemetry_rate_hz, 50.0);
        args.telemetry_rate_hz = Some(0.0);
        assert_eq!(
            args.flight_config().unwrap().telemetry_rate_hz,
            0.0,
            "0 is allowed"
        );
        args.telemetry_rate_hz = Some(-10.0);
        let e = args.flight_config().unwrap_err().to_string();
        assert!(e.contains("telemetry_rate_hz"), "{e}");
        args.telemetry_rate_hz = None;
        std::fs::write(&path, "takeoff_alt_m = \"high\"\n").unwrap();
        let e = args.flight_config().unwrap_err().to_string();
        assert!(e.starts_with("--config") && !e.contains('\n'), "{e}");
        std::fs::write(&path, "takeoff_alt_m = 4.0\noffboard_confirm_s = 3.0\n").unwrap();
        let e = args.flight_config().unwrap_err().to_string();
        assert!(
            e.contains("line 2") && e.contains("unknown field `offboard_confirm_s`"),
            "{e}"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
