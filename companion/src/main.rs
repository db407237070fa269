//! `companion`: the binary for the UAV's companion computer. Without a subcommand it flies the
//! landing (`companion::flight`); `companion detect` runs the Landing Vision System on image
//! files, `companion check` shows a policy file's contract, latency and action. See
//! `companion --help`.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use anyhow::Context;
use policy::{ActionBase, Policy, ACTION_FRAME, INPUT_NAME, OUTPUT_NAME};

use clap::{Parser, Subcommand};
use lvs::marker::MARKER_SIDE_M;
use lvs::state::StateParams;
use lvs::{DetectorParams, LandingVisionSystem, MarkerTemplate};

#[derive(Debug, Parser)]
#[command(
    version,
    about = "Vision-based landing on a moving ground vehicle: the companion computer binary",
    args_conflicts_with_subcommands = true
)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
    /// Without a subcommand: fly the landing (or --dry-run).
    #[command(flatten)]
    fly: companion::flight::FlyArgs,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Run the Landing Vision System on image files, in order (as a sequence, as in flight:
    /// tracking, ghosting and lost-target reuse carry from one image to the next; an image
    /// that tracking finds nothing in is searched whole, "acquired"), one JSON line per image.
    Detect {
        /// The marker image (PNG or JPEG).
        #[arg(long, default_value = "models/marker.png")]
        marker: PathBuf,
        /// Physical side of the printed marker, metres.
        #[arg(long, default_value_t = MARKER_SIDE_M)]
        marker_side_m: f64,
        /// Images to process (PNG or JPEG, any size; colour is converted to grey).
        #[arg(required = true)]
        images: Vec<PathBuf>,
    },
    /// Load a policy file (ONNX) as the flight would: print its contract and the latency of one
    /// action, and with --obs the action for that observation as a last JSON line
    /// {"action":[..],"velocity_ned_m_s":[..]}.
    Check {
        /// The policy file (ONNX with the landing contract in its metadata_props).
        #[arg(long)]
        policy: PathBuf,
        /// One observation, comma-separated, in the order of the policy's layout.
        #[arg(long, allow_hyphen_values = true)]
        obs: Option<String>,
        /// Runs of the policy for the latency figures.
        #[arg(long, default_value_t = 1000, value_parser = clap::value_parser!(u32).range(1..))]
        runs: u32,
    },
}

/// The values of `--obs`.
fn parse_obs(text: &str) -> anyhow::Result<Vec<f32>> {
    text.split(',')
        .enumerate()
        .map(|(i, v)| {
            v.trim()
                .parse::<f32>()
                .ok()
                .filter(|x| x.is_finite())
                .with_context(|| {
                    format!("--obs: value {i} ({:?}) is not a finite number", v.trim())
                })
        })
        .collect()
}

fn check(path: &Path, obs: Option<String>, runs: u32) -> anyhow::Result<bool> {
    let obs = obs.as_deref().map(parse_obs).transpose()?;
    let policy = Policy::load(path)?;
    let c = policy.contract();
    let n = c.layout.n_values();
    let s = c.action_scale_m_s;
    println!("policy: {}", path.display());
    println!(
        "layout: {} ({n} values: {})",
        c.layout.name(),
        c.layout.fields().join(", ")
    );
    println!("input: {INPUT_NAME} [1, {n}] f32 (the file declares [batch, {n}])");
    println!("output: {OUTPUT_NAME} [1, 3] f32, tanh, (north, east, down) in {ACTION_FRAME}");
    let f = c.action_fine_scale_m_s;
    if f == s {
        println!(
            "action scale: {},{},{} m/s (velocity_ned_m_s = clamp(action, -1, 1) * scale)",
            s[0], s[1], s[2]
        );
    } else {
        println!(
            "action scale: {},{},{} m/s at a full command, {},{},{} m/s per unit near zero \
             (velocity_ned_m_s = fine * a + (scale - fine) * a^3, a = clamp(action, -1, 1))",
            s[0], s[1], s[2], f[0], f[1], f[2]
        );
    }
    if c.action_base == ActionBase::UgvTrack {
        println!(
            "action base: ugv_track (north and east added to the UGV velocity the marker's \
             track estimates, each sum clamped to +-scale; the velocity below is for a UGV \
             not yet seen)"
        );
    }
    println!("control rate: {} Hz", c.control_rate_hz);
    println!(
        "camera: {}x{} px, {} deg horizontal field of view",
        c.camera_width_px, c.camera_height_px, c.camera_fov_deg
    );
    println!("marker: {} m side", c.marker_side_m);
    if c.provenance.is_empty() {
        println!("provenance: none");
    }
    for (k, v) in &c.provenance {
        println!("provenance.{k}: {v}");
    }
    let action = obs.as_deref().map(|o| policy.act(o)).transpose()?;
    let probe = obs.unwrap_or_else(|| vec![0.5; n]);
    let mut times_us = Vec::with_capacity(runs as usize);
    for _ in 0..runs {
        let t0 = Instant::now();
        policy.act(&probe)?;
        times_us.push(t0.elapsed().as_secs_f64() * 1e6);
    }
    times_us.sort_by(f64::total_cmp);
    let quantile = |q: f64| times_us[((times_us.len() - 1) as f64 * q).round() as usize];
    println!(
        "latency of act: median {:.1} us, p99 {:.1} us, max {:.1} us over {runs} runs",
        quantile(0.5),
        quantile(0.99),
        quantile(1.0)
    );
    if let Some(action) = action {
        let line = serde_json::json!({
            "action": action,
            "velocity_ned_m_s": c.velocity_ned_m_s(action, [0.0; 2]),
        });
        println!("{line}");
    }
    Ok(true)
}

fn detect(marker: PathBuf, marker_side_m: f64, images: Vec<PathBuf>) -> anyhow::Result<bool> {
    // LvsError already names the file and the cause in one line.
    let template = MarkerTemplate::load(&marker, marker_side_m)
        .map_err(|e| anyhow::anyhow!("--marker: {e}"))?;
    let mut lvs =
        LandingVisionSystem::new(template, DetectorParams::default(), StateParams::default());
    let mut all_read = true;
    for path in images {
        let line = match image::open(&path) {
            Ok(img) => {
                // As in flight: the track from the previous image, else an acquisition, which
                // the policy's state shows only from the next image.
                let frame = img.to_luma8();
                let out = lvs.process(&frame);
                let acquired = lvs.acquire(&frame);
                let d = out.detection.as_ref().or(acquired.as_ref());
                serde_json::json!({
                    "image": path.display().to_string(),
                    "detected": d.is_some(),
                    "acquired": acquired.is_some(),
                    "bbox_px": d.map(|d| d.bbox_px),
                    "center_px": d.map(|d| d.center_px),
                    "matches": d.map_or(0, |d| d.matches),
                    "inliers": d.map_or(0, |d| d.inliers),
                    "confidence": d.map_or(0.0, |d| d.confidence),
                    "state": out.state,
                })
            }
            Err(e) => {
                all_read = false;
                serde_json::json!({"image": path.display().to_string(), "error": format!("cannot read image: {e}")})
            }
        };
        println!("{line}");
    }
    Ok(all_read)
}

/// Flies (or dry-runs), prints the summary as one JSON line on stdout.
fn fly(args: &companion::flight::FlyArgs) -> ExitCode {
    let result = companion::flight::init_tracing(args.log_dir.as_deref())
        .and_then(|()| companion::flight::run(args));
    match result {
        Ok(summary) => {
            println!("{}", serde_json::to_string(&summary).unwrap_or_default());
            if summary.succeeded() {
                ExitCode::SUCCESS
            } else {
                eprintln!("companion: error: {}: {}", summary.outcome, summary.detail);
                ExitCode::FAILURE
            }
        }
        Err(e) => {
            eprintln!("companion: error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        None => return fly(&cli.fly),
        Some(Command::Detect {
            marker,
            marker_side_m,
            images,
        }) => detect(marker, marker_side_m, images),
        Some(Command::Check { policy, obs, runs }) => check(&policy, obs, runs),
    };
    match result {
        Ok(true) => ExitCode::SUCCESS,
        Ok(false) => {
            eprintln!("companion: error: some images could not be read (see their JSON lines)");
            ExitCode::FAILURE
        }
        Err(e) => {
            eprintln!("companion: error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
