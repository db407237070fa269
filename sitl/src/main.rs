//! `sitl`: the PX4 SITL stand-in with the UGV. See `sitl --help`.

use std::net::{SocketAddr, ToSocketAddrs};
use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::Parser;
use mavwire::signing::SigningArgs;
use sitl::camera::CameraParams;
use sitl::link::LinkFaults;
use sitl::params::Params;
use sitl::server::{CameraConfig, CameraFaults, Config, Server, SigningConfig};
use sitl::telemetry::Home;
use sitl::world::{EstimateNoise, Scenario, WorldParams};

/// A PX4 SITL stand-in: an Iris-like quadrotor on PX4's control cascade and a Husky-like UGV,
/// speaking MAVLink 2 over UDP on PX4 SITL's ports, and a downward camera whose frames go out as
/// UDP datagrams (the LVSF format of mavwire::lvsf) at its rate in simulated time; its ground
/// texture and noise follow --seed for the whole run. One JSON line per episode on stdout; logs
/// on stderr (RUST_LOG=debug for more).
#[derive(Debug, Parser)]
#[command(version)]
struct Cli {
    /// PX4 SITL instance i: binds 14580+i (onboard, sends to 127.0.0.1:14540+i) and 18570+i
    /// (GCS, sends to 127.0.0.1:14550).
    #[arg(long, default_value_t = 0)]
    instance: u16,
    /// a | b | basic | default | frontier, or a scenario TOML file.
    #[arg(long, default_value = "a")]
    scenario: String,
    /// Seed of episode 0; episode k uses seed + k.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Simulated seconds per wall second.
    #[arg(long, default_value_t = 1.0)]
    speed: f64,
    /// Exit after the first episode has ended and the vehicle disarmed.
    #[arg(long)]
    once: bool,
    /// Write every MAVLink frame in and out to this telemetry log (tlog).
    #[arg(long, value_name = "FILE")]
    log: Option<PathBuf>,
    /// Set a PX4 parameter at start, e.g. --param COM_OF_LOSS_T=2 (repeatable).
    #[arg(long = "param", value_name = "NAME=VALUE")]
    params: Vec<String>,
    /// Standard deviation of the position estimate noise, metres.
    #[arg(long, default_value_t = 0.0)]
    position_noise_m: f64,
    /// Standard deviation of the velocity estimate noise, m/s.
    #[arg(long, default_value_t = 0.0)]
    velocity_noise_m_s: f64,
    /// No downward camera: no frames are rendered or sent.
    #[arg(long, conflicts_with = "save_frames")]
    no_camera: bool,
    /// Where camera frames go, as LVSF datagrams (mavwire::lvsf) [default: 127.0.0.1:5600+i].
    #[arg(long, value_name = "HOST:PORT")]
    camera_addr: Option<String>,
    /// Camera image width, pixels.
    #[arg(long, value_name = "PX", default_value_t = CameraParams::default().width_px)]
    camera_width: u32,
    /// Camera image height, pixels.
    #[arg(long, value_name = "PX", default_value_t = CameraParams::default().height_px)]
    camera_height: u32,
    /// Camera horizontal field of view, degrees.
    #[arg(long, value_name = "DEG", default_value_t = CameraParams::default().fov_deg)]
    camera_fov_deg: f64,
    /// Frames per simulated second.
    #[arg(long, value_name = "HZ", default_value_t = CameraParams::default().rate_hz)]
    camera_rate_hz: f64,
    /// Standard deviation of the camera's Gaussian noise, gray levels.
    #[arg(long, value_name = "STD", default_value_t = CameraParams::default().noise_std)]
    camera_noise: f64,
    /// Camera box-blur radius, pixels.
    #[arg(long, value_name = "PX", default_value_t = CameraParams::default().blur_radius_px)]
    camera_blur_px: u32,
    /// Camera exposure gain.
    #[arg(long, value_name = "GAIN", default_value_t = CameraParams::default().exposure_gain)]
    camera_gain: f64,
    /// Payload bytes per camera datagram (1400 fits an Ethernet MTU; up to 65467 on loopback).
    #[arg(long, value_name = "BYTES", default_value_t = mavwire::lvsf::DEFAULT_FRAGMENT_BYTES)]
    camera_fragment_bytes: usize,
    /// The marker image on the UGV's plate (PNG or JPEG) [default: a built-in marker].
    #[arg(long, value_name = "FILE")]
    camera_marker: Option<PathBuf>,
    /// Render through a real lens: an OpenCV / ROS camera_info YAML (plumb_bob or equidistant
    /// distortion). Its image size replaces --camera-width and --camera-height.
    #[arg(long, value_name = "FILE")]
    camera_calibration: Option<PathBuf>,
    /// Also write every camera frame to DIR as frame_<sequence>.png (DIR is created).
    #[arg(long, value_name = "DIR")]
    save_frames: Option<PathBuf>,
    // With a key, everything sent is signed (link id 0 on the GCS link, 1 onboard); wrongly
    // signed and replayed frames are dropped and counted.
    #[command(flatten)]
    signing: SigningArgs,
    /// Also drop (and count) unsigned frames, MAVLink 1 included. Needs a signing key.
    #[arg(long)]
    require_signing: bool,
    /// Drop each MAVLink datagram, in and out, on both links with probability P (seeded by --seed).
    #[arg(long, value_name = "P", default_value_t = 0.0)]
    link_loss: f64,
    /// Delay each MAVLink datagram, in and out, on both links by MS milliseconds of wall-clock
    /// time (as netem would; at --speed X that is X times as much simulated time).
    #[arg(long, value_name = "MS", default_value_t = 0.0)]
    link_latency_ms: f64,
    /// Drop each fresh camera frame whole with probability P (seeded by --seed): its sequence
    /// number is used, so the receiver sees the gap.
    #[arg(long, value_name = "P", default_value_t = 0.0)]
    camera_drop: f64,
    /// Freeze the camera for S simulated seconds in every episode, starting
    /// --camera-freeze-after-s after the UGV starts: it resends its last frame unchanged (same
    /// sequence number, timestamp and pixels) at its rate.
    #[arg(long, value_name = "S", default_value_t = 0.0)]
    camera_freeze_s: f64,
    /// When the freeze starts, simulated seconds after the UGV starts.
    #[arg(long, value_name = "S", default_value_t = CameraFaults::default().freeze_after_ugv_start_s)]
    camera_freeze_after_s: f64,
}

fn probability(name: &str, p: f64) -> anyhow::Result<f64> {
    anyhow::ensure!(
        (0.0..=1.0).contains(&p),
        "{name} must be a probability in [0, 1], not {p}"
    );
    Ok(p)
}

fn signing_config(cli: &Cli) -> anyhow::Result<Option<SigningConfig>> {
    let Some(key) = cli.signing.key()? else {
        anyhow::ensure!(
            !cli.require_signing,
            "--require-signing needs --signing-key FILE or --signing-passphrase TEXT"
        );
        return Ok(None);
    };
    Ok(Some(SigningConfig {
        key,
        require_signed: cli.require_signing,
    }))
}

fn camera_config(cli: &Cli) -> anyhow::Result<Option<CameraConfig>> {
    if cli.no_camera {
        return Ok(None);
    }
    let mut camera = CameraConfig::for_instance(cli.instance);
    if let Some(text) = &cli.camera_addr {
        camera.addr = resolve(text).with_context(|| format!("--camera-addr {text}"))?;
    }
    camera.params = CameraParams {
        width_px: cli.camera_width,
        height_px: cli.camera_height,
        fov_deg: cli.camera_fov_deg,
        rate_hz: cli.camera_rate_hz,
        noise_std: cli.camera_noise,
        blur_radius_px: cli.camera_blur_px,
        exposure_gain: cli.camera_gain,
    };
    if let Some(path) = &cli.camera_calibration {
        let lens = lvs::lens::Calibration::load(path)?;
        camera.params.width_px = lens.width_px;
        camera.params.height_px = lens.height_px;
        camera.lens = Some(lens);
    }
    camera.params.validate().context("camera")?;
    camera.fragment_bytes = cli.camera_fragment_bytes;
    camera.marker = cli.camera_marker.clone();
    camera.save_frames = cli.save_frames.clone();
    for (name, v) in [
        ("--camera-freeze-s", cli.camera_freeze_s),
        ("--camera-freeze-after-s", cli.camera_freeze_after_s),
    ] {
        anyhow::ensure!(
            v.is_finite() && v >= 0.0,
            "{name} must be >= 0 seconds, not {v}"
        );
    }
    camera.faults = CameraFaults {
        drop_probability: probability("--camera-drop", cli.camera_drop)?,
        freeze_s: cli.camera_freeze_s,
        freeze_after_ugv_start_s: cli.camera_freeze_after_s,
        seed: cli.seed ^ 0x6361_6d65_7261,
    };
    Ok(Some(camera))
}

/// The first address `HOST:PORT` resolves to.
fn resolve(text: &str) -> anyhow::Result<SocketAddr> {
    text.to_socket_addrs()
        .context("expected HOST:PORT")?
        .next()
        .context("the host has no address")
}

fn config(cli: Cli) -> anyhow::Result<Config> {
    let camera = camera_config(&cli)?;
    let signing = signing_config(&cli)?;
    anyhow::ensure!(
        cli.link_latency_ms.is_finite() && (0.0..=60_000.0).contains(&cli.link_latency_ms),
        "--link-latency-ms must be in [0, 60000], not {}",
        cli.link_latency_ms
    );
    let link_faults = LinkFaults {
        loss_probability: probability("--link-loss", cli.link_loss)?,
        latency: std::time::Duration::from_secs_f64(cli.link_latency_ms / 1e3),
        seed: cli.seed,
    };
    anyhow::ensure!(
        cli.speed.is_finite() && cli.speed > 0.0,
        "--speed must be a positive number, not {}",
        cli.speed
    );
    for (name, v) in [
        ("--position-noise-m", cli.position_noise_m),
        ("--velocity-noise-m-s", cli.velocity_noise_m_s),
    ] {
        anyhow::ensure!(v.is_finite() && v >= 0.0, "{name} must be >= 0, not {v}");
    }
    let scenario = Scenario::named_or_file(&cli.scenario).context("--scenario")?;
    let mut params = Params::default();
    for assignment in &cli.params {
        params
            .set_from_str(assignment)
            .map_err(anyhow::Error::msg)?;
    }
    let world = WorldParams {
        estimate_noise: EstimateNoise {
            position_std_m: cli.position_noise_m,
            velocity_std_m_s: cli.velocity_noise_m_s,
        },
        ..WorldParams::default()
    };
    Ok(Config {
        instance: cli.instance,
        scenario,
        seed: cli.seed,
        speed: cli.speed,
        once: cli.once,
        tlog: cli.log,
        params,
        world,
        home: Home::default(),
        camera,
        signing,
        link_faults,
    })
}

fn run() -> anyhow::Result<()> {
    let config = config(Cli::parse())?;
    tracing::info!(?config, "sitl starting");
    let mut server = Server::bind(config)?;
    server.run(&mut std::io::stdout().lock())
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .init();
    match run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("sitl: error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
