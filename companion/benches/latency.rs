//! Frame in -> setpoint out, one core: the companion's per-period work on a deterministic
//! synthetic landing (`lvs::detect::testframes::landing_pose`: 300 frames, the marker growing
//! from 15 to 200 px wide while it turns and drifts, hidden in frames 90-93 and 200-203) at the
//! policy contract's camera resolution. Timed per frame: the LVSF datagrams reassembled into the
//! frame, the LVS, the observation, the policy (tract), the scaling and PX4 limits, and the
//! SET_POSITION_TARGET_LOCAL_NED encoded as a MAVLink 2 frame — everything but the two sockets.
//! After each period, as the companion does once the setpoint is sent, the LVS's acquisition of
//! a frame that found nothing (`ControlStep::acquire`): timed apart, it must end within the
//! frame period (100 ms at 10 Hz), not within the latency goal.
//!
//! Each sequence runs `COMPANION_BENCH_ROUNDS` times (default 5, the LVS reset between runs);
//! a frame's time is the median of its rounds, so that a busy machine disturbs the figures less.
//!
//! `cargo bench --workspace --bench latency --locked -- /ABS/POLICY.onnx` (cargo runs it in
//! companion/; default: the workspace's models/land-acl-td3.onnx). A random policy:
//! `target/debug/examples/export_random /tmp/random.onnx`.

use std::path::PathBuf;
use std::time::Instant;

use companion::control::ControlStep;
use companion::offboard::velocity_setpoint;
use companion::supervisor::VelocityLimits;
use image::GrayImage;
use lvs::detect::testframes::{self, Camera, Draw};
use lvs::marker::{generate, MARKER_SIDE_M};
use lvs::state::StateParams;
use lvs::track::VehicleState;
use lvs::{DetectorParams, LandingVisionSystem, MarkerTemplate};
use mavlink::dialects::common::MavMessage;
use mavlink::{MAVLinkV2MessageRaw, MavHeader};
use mavwire::lvsf::{encode, FrameMeta, PixelFormat, Reassembler, DEFAULT_FRAGMENT_BYTES};
use policy::Policy;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const N_FRAMES: usize = 300;
const HIDDEN: [std::ops::Range<usize>; 2] = [90..94, 200..204];
const SEED: u64 = 0xC0_4A_11_0E;
/// Marker width at the start and the end of the sequence at 320 px frame width, pixels.
const FIRST_PX: f64 = 15.0;
const LAST_PX: f64 = 200.0;

struct Rng8(ChaCha8Rng);

impl Draw for Rng8 {
    fn uniform(&mut self, range: std::ops::Range<f64>) -> f64 {
        self.0.random_range(range)
    }
    fn int(&mut self, range: std::ops::Range<i32>) -> i32 {
        self.0.random_range(range)
    }
    fn chance(&mut self, p: f64) -> bool {
        self.0.random_bool(p)
    }
}

/// The frames as the camera sends them: LVSF datagrams per frame.
fn sequence(camera: &Camera) -> Vec<Vec<Vec<u8>>> {
    let mut rng = Rng8(ChaCha8Rng::seed_from_u64(SEED));
    let ground = testframes::background(&mut rng, camera);
    let k = f64::from(camera.width_px) / 320.0;
    (0..N_FRAMES)
        .map(|i| {
            let hidden = HIDDEN.iter().any(|r| r.contains(&i));
            let pose = (!hidden)
                .then(|| testframes::landing_pose(camera, i, N_FRAMES, FIRST_PX * k, LAST_PX * k));
            let texture = pose
                .as_ref()
                .map(|p| generate(testframes::texture_side_px(p)));
            let frame: GrayImage = testframes::render(
                &mut rng,
                camera,
                &ground,
                pose.as_ref().zip(texture.as_ref()),
            );
            let meta = FrameMeta {
                sequence: i as u32,
                timestamp_us: i as u64 * 100_000,
                width_px: frame.width() as u16,
                height_px: frame.height() as u16,
                pixel_format: PixelFormat::Gray8,
            };
            let mut fragments =
                encode(&meta, frame.as_raw(), DEFAULT_FRAGMENT_BYTES).expect("a valid frame");
            let mut datagrams = Vec::new();
            let mut d = Vec::new();
            while fragments.next_into(&mut d) {
                datagrams.push(d.clone());
            }
            datagrams
        })
        .collect()
}

fn quantile(sorted: &[f64], q: f64) -> f64 {
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}

fn main() {
    let policy_path = std::env::args()
        .skip(1)
        .find(|a| !a.starts_with('-'))
        .map_or_else(
            // cargo runs benches in the package's folder: the default is the workspace's file.
            || {
                PathBuf::from(concat!(
                    env!("CARGO_MANIFEST_DIR"),
                    "/../models/land-acl-td3.onnx"
                ))
            },
            PathBuf::from,
        );
    let rounds: usize = std::env::var("COMPANION_BENCH_ROUNDS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(5)
        .max(1);
    let policy = match Policy::load(&policy_path) {
        Ok(p) => p,
        Err(e) => {
            eprintln!("latency bench: {e} (make one: target/debug/examples/export_random /tmp/random.onnx)");
            std::process::exit(1);
        }
    };
    let contract = policy.contract().clone();
    let template =
        MarkerTemplate::from_image(&generate(600), MARKER_SIDE_M).expect("the shipped marker");
    let camera = Camera::wide(contract.camera_width_px, contract.camera_height_px);
    let frames = sequence(&camera);
    println!(
        "policy {} ({}), {}x{} frames, {N_FRAMES} frames x {rounds} rounds",
        policy_path.display(),
        contract.layout.name(),
        contract.camera_width_px,
        contract.camera_height_px
    );
    let lvs = LandingVisionSystem::new(template, DetectorParams::default(), StateParams::default());
    let mut control = ControlStep::new(lvs, policy);
    let limits = VelocityLimits::default();
    // Level, 3 m over the plate, descending slowly forward.
    let vehicle = VehicleState {
        attitude: nalgebra::UnitQuaternion::identity(),
        velocity_ned_m_s: nalgebra::Vector3::new(0.1, 0.0, 0.2),
        range_m: Some(3.0),
    };
    let mut reassembler = Reassembler::default();
    let mut setpoint = MAVLinkV2MessageRaw::new();
    // per frame, per round, µs: the whole period; scaling + limits + encode; the policy alone
    // (run once more on the period's observation, outside the period's time)
    let mut total_us: Vec<Vec<f64>> = (0..N_FRAMES).map(|_| Vec::with_capacity(rounds)).collect();
    let mut after_lvs_us: Vec<Vec<f64>> =
        (0..N_FRAMES).map(|_| Vec::with_capacity(rounds)).collect();
    let mut policy_us: Vec<Vec<f64>> = (0..N_FRAMES).map(|_| Vec::with_capacity(rounds)).collect();
    let mut acquisition_us: Vec<Vec<f64>> = (0..N_FRAMES).map(|_| Vec::new()).collect();
    let mut detected = 0usize;
    for round in 0..rounds {
        control.reset();
        for (i, datagrams) in frames.iter().enumerate() {
            let t0 = Instant::now();
            for d in datagrams {
                reassembler.push(d);
            }
            let frame = reassembler.take_latest().expect("a complete frame");
            let image = GrayImage::from_raw(
                u32::from(frame.meta.width_px),
                u32::from(frame.meta.height_px),
                frame.pixels,
            )
            .expect("GRAY8 bytes");
            let step = control.step(&image, &vehicle);
            let t1 = Instant::now();
            let velocity = limits.clamp(step.velocity_ned_m_s.unwrap_or([0.0; 3]));
            setpoint.serialize_message(
                MavHeader::default(),
                &MavMessage::SET_POSITION_TARGET_LOCAL_NED(velocity_setpoint(i as u32, velocity)),
            );
            std::hint::black_box(setpoint.raw_bytes());
            let t2 = Instant::now();
            total_us[i].push((t2 - t0).as_secs_f64() * 1e6);
            after_lvs_us[i].push((t2 - t1).as_secs_f64() * 1e6);
            let t3 = Instant::now();
            std::hint::black_box(control.policy().act(control.observation()).ok());
            policy_us[i].push(t3.elapsed().as_secs_f64() * 1e6);
            if step.lvs.detection.is_none() {
                let t4 = Instant::now();
                std::hint::black_box(control.acquire(&image));
                acquisition_us[i].push(t4.elapsed().as_secs_f64() * 1e6);
            }
            if round == 0 {
                detected += usize::from(step.lvs.detection.is_some());
            }
        }
    }
    let per_frame = |samples: &mut Vec<Vec<f64>>| {
        let mut v: Vec<f64> = samples
            .iter_mut()
            .filter(|s| !s.is_empty())
            .map(|s| {
                s.sort_by(f64::total_cmp);
                s[s.len() / 2]
            })
            .collect();
        v.sort_by(f64::total_cmp);
        v
    };
    let total = per_frame(&mut total_us);
    let tail = per_frame(&mut after_lvs_us);
    let policy = per_frame(&mut policy_us);
    let acquisition = per_frame(&mut acquisition_us);
    println!(
        "frame in -> setpoint out: median {:.0} µs, p90 {:.0} µs, p99 {:.0} µs, max {:.0} µs (goal p99 <= 2000 µs)",
        quantile(&total, 0.5),
        quantile(&total, 0.9),
        quantile(&total, 0.99),
        total[total.len() - 1]
    );
    println!(
        "of which the policy (tract): median {:.1} µs, p99 {:.1} µs; scaling + limits + setpoint encode: median {:.1} µs, p99 {:.1} µs",
        quantile(&policy, 0.5),
        quantile(&policy, 0.99),
        quantile(&tail, 0.5),
        quantile(&tail, 0.99)
    );
    if let (Some(first), Some(last)) = (acquisition.first(), acquisition.last()) {
        println!(
            "acquisitions after the setpoint (frames that found nothing): {} frames, median {:.0} µs, min {first:.0} µs, max {last:.0} µs (must end within the 100 ms frame period)",
            acquisition.len(),
            quantile(&acquisition, 0.5),
        );
    }
    println!(
        "marker found in {detected} of {N_FRAMES} frames ({} hidden)",
        HIDDEN.iter().map(|r| r.len()).sum::<usize>()
    );
}
