//! The whole Landing Vision System per frame, one core, on a deterministic synthetic landing:
//! 300 frames in which the marker grows from 30 to 400 px wide at 640x480 (15 to 200 px at
//! 320x240: the same flight seen by a camera of half the resolution) while it turns, drifts
//! and the camera tilts (`lvs::detect::testframes::landing_pose`), over one cluttered ground,
//! with fresh sensor noise in every frame and the marker hidden in frames 90-93 and 200-203.
//!
//! For each resolution it prints:
//! - ORB alone on every frame (the detector's frame settings);
//! - `LandingVisionSystem::process` over the sequence, the frame's output: per-frame µs
//!   (median, p90, p99, max); and the full-frame acquisitions (`acquire`) after the frames
//!   whose output found nothing, which the companion runs after the setpoint (median and max µs);
//! - the detection rate along the sequence (centre within 3 px of the truth), per 30 frames.
//!
//! Each sequence is run `LVS_BENCH_ROUNDS` times (default 5, `reset()` between runs); a frame's
//! time is the median of its rounds, so that a busy machine disturbs the figures less.
//!
//! `cargo bench -p lvs --bench lvs`

use std::time::Instant;

use image::GrayImage;
use lvs::detect::testframes::{self, Camera, Pose};
use lvs::marker::{generate, MARKER_SIDE_M};
use lvs::orb::{Descriptor, Keypoint, Orb};
use lvs::state::StateParams;
use lvs::{DetectorParams, LandingVisionSystem, MarkerTemplate};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

mod common;
use common::Rng8;

const N_FRAMES: usize = 300;
/// Frames in which the marker is hidden (lost).
const HIDDEN: [std::ops::Range<usize>; 2] = [90..94, 200..204];
const SEED: u64 = 0x1A5D_7AC4;
/// Marker width at the start and the end of the sequence at 640 px frame width, pixels.
const FIRST_PX: f64 = 30.0;
const LAST_PX: f64 = 400.0;

fn main() {
    let rounds: usize = std::env::var("LVS_BENCH_ROUNDS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(5)
        .max(1);
    let template = match MarkerTemplate::from_image(&generate(600), MARKER_SIDE_M) {
        Ok(t) => t,
        Err(e) => {
            eprintln!("lvs bench: {e}");
            std::process::exit(1);
        }
    };
    println!(
        "template: {} descriptors; {N_FRAMES} frames, {rounds} rounds",
        template.len()
    );
    for (w, h) in [(640, 480), (320, 240)] {
        run(Camera::wide(w, h), &template, rounds);
    }
}

/// The landing sequence for `camera`: frames and the marker's pose where it is shown.
fn sequence(camera: &Camera) -> Vec<(GrayImage, Option<Pose>)> {
    let mut rng = Rng8(ChaCha8Rng::seed_from_u64(SEED));
    let ground = testframes::background(&mut rng, camera);
    let k = f64::from(camera.width_px) / 640.0;
    let mut textures: Vec<(u32, GrayImage)> = Vec::new();
    (0..N_FRAMES)
        .map(|i| {
            let hidden = HIDDEN.iter().any(|r| r.contains(&i));
            let pose = (!hidden)
                .then(|| testframes::landing_pose(camera, i, N_FRAMES, FIRST_PX * k, LAST_PX * k));
            let texture = pose.as_ref().map(|p| {
                let side = testframes::texture_side_px(p);
                match textures.iter().position(|t| t.0 == side) {
                    Some(j) => j,
                    None => {
                        textures.push((side, generate(side)));
                        textures.len() - 1
                    }
                }
            });
            let frame = testframes::render(
                &mut rng,
                camera,
                &ground,
                pose.as_ref().zip(texture.map(|j| &textures[j].1)),
            );
            (frame, pose)
        })
        .collect()
}

/// One frame's measurement.
#[derive(Clone, Copy)]
struct Sample {
    /// `process`: the frame's output, µs.
    us: f64,
    /// The acquisition after it, when the output found nothing: µs, and whether it found the
    /// marker (for the next frame to track).
    acquisition: Option<(f64, bool)>,
    /// The output found the marker within 3 px of the true centre.
    correct: bool,
    /// The output found the marker, but off by more than 3 px.
    wrong: bool,
}

fn run(camera: Camera, template: &MarkerTemplate, rounds: usize) {
    let (w, h) = (camera.width_px, camera.height_px);
    let frames = sequence(&camera);
    println!("\n== {w}x{h}");

    let params = DetectorParams::default();
    let mut orb = Orb::new(params.orb.clone());
    let (mut keypoints, mut descriptors): (Vec<Keypoint>, Vec<Descriptor>) = (vec![], vec![]);
    let mut orb_us = Vec::new();
    for _ in 0..rounds.min(3) {
        for (frame, _) in &frames {
            let t = Instant::now();
            orb.detect_and_compute(frame, &mut keypoints, &mut descriptors);
            orb_us.push(t.elapsed().as_secs_f64() * 1e6);
            std::hint::black_box(&descriptors);
        }
    }
    orb_us.sort_by(f64::total_cmp);
    println!(
        "ORB alone ({} features, {} levels): median {:.0} µs, p90 {:.0} µs",
        params.orb.n_features,
        params.orb.n_levels,
        quantile(&orb_us, 0.5),
        quantile(&orb_us, 0.9)
    );

    let mut lvs = LandingVisionSystem::new(template.clone(), params, StateParams::default());
    let mut per_round: Vec<Vec<Sample>> = Vec::new();
    for _ in 0..rounds {
        lvs.reset();
        let mut samples = Vec::with_capacity(frames.len());
        for (frame, pose) in &frames {
            let t = Instant::now();
            let out = lvs.process(frame);
            let us = t.elapsed().as_secs_f64() * 1e6;
            let t = Instant::now();
            let found = lvs.acquire(frame).is_some();
            let acquisition =
                (out.detection.is_none()).then(|| (t.elapsed().as_secs_f64() * 1e6, found));
            let error = pose.as_ref().map_or(f64::INFINITY, |p| {
                testframes::center_error_px(out.detection.as_ref(), p)
            });
            samples.push(Sample {
                us,
                acquisition,
                correct: error <= 3.0,
                wrong: out.detection.is_some() && error > 3.0,
            });
        }
        per_round.push(samples);
    }
    // The rounds see the same frames and give the same results (deterministic); times are the
    // medians over the rounds.
    let median_of = |i: usize, f: fn(&Sample) -> f64| {
        let mut us: Vec<f64> = per_round.iter().map(|r| f(&r[i])).collect();
        us.sort_by(f64::total_cmp);
        quantile(&us, 0.5)
    };
    let samples: Vec<Sample> = (0..frames.len())
        .map(|i| Sample {
            us: median_of(i, |s| s.us),
            acquisition: per_round[0][i]
                .acquisition
                .map(|(_, found)| (median_of(i, |s| s.acquisition.map_or(0.0, |a| a.0)), found)),
            ..per_round[0][i]
        })
        .collect();
    let outcome = |s: &Sample| (s.acquisition.map(|a| a.1), s.correct, s.wrong);
    let deterministic = per_round.iter().all(|r| {
        r.iter()
            .zip(&samples)
            .all(|(a, b)| outcome(a) == outcome(b))
    });

    let mut all: Vec<f64> = samples.iter().map(|s| s.us).collect();
    all.sort_by(f64::total_cmp);
    println!(
        "LVS output per frame (process): median {:.0} µs, p90 {:.0} µs, p99 {:.0} µs, max {:.0} µs{}",
        quantile(&all, 0.5),
        quantile(&all, 0.9),
        quantile(&all, 0.99),
        all.last().copied().unwrap_or(0.0),
        if deterministic {
            ""
        } else {
            " (results differ between rounds!)"
        }
    );
    for (name, found) in [("found", true), ("not found", false)] {
        let mut us: Vec<f64> = samples
            .iter()
            .filter_map(|s| s.acquisition.filter(|a| a.1 == found).map(|a| a.0))
            .collect();
        us.sort_by(f64::total_cmp);
        if us.is_empty() {
            println!("  acquisitions after the output, {name}: none");
        } else {
            println!(
                "  acquisitions after the output, {name}: {} frames, median {:.0} µs, p90 {:.0} µs, max {:.0} µs",
                us.len(),
                quantile(&us, 0.5),
                quantile(&us, 0.9),
                us.last().copied().unwrap_or(0.0)
            );
        }
    }

    println!("frames   | marker px | shown | found ≤ 3 px | off > 3 px | acquisitions | median µs");
    let mut total = (0, 0, 0);
    for start in (0..frames.len()).step_by(30) {
        let range = start..(start + 30).min(frames.len());
        let shown: Vec<usize> = range.clone().filter(|&i| frames[i].1.is_some()).collect();
        let sizes: Vec<f64> = shown
            .iter()
            .filter_map(|&i| frames[i].1.as_ref().map(marker_width_px))
            .collect();
        let correct = range.clone().filter(|&i| samples[i].correct).count();
        let wrong = range.clone().filter(|&i| samples[i].wrong).count();
        let acquisitions = range
            .clone()
            .filter(|&i| samples[i].acquisition.is_some())
            .count();
        let mut us: Vec<f64> = range.clone().map(|i| samples[i].us).collect();
        us.sort_by(f64::total_cmp);
        println!(
            "{:3}-{:3}  | {:3.0}-{:3.0}   | {:5} | {:12} | {:10} | {:12} | {:.0}",
            range.start,
            range.end - 1,
            sizes.iter().copied().fold(f64::INFINITY, f64::min),
            sizes.iter().copied().fold(0.0, f64::max),
            shown.len(),
            correct,
            wrong,
            acquisitions,
            quantile(&us, 0.5)
        );
        total.0 += shown.len();
        total.1 += correct;
        total.2 += wrong;
    }
    println!(
        "detection rate: {} of {} frames with the marker ({:.1} %), {} off by more than 3 px",
        total.1,
        total.0,
        100.0 * total.1 as f64 / total.0.max(1) as f64,
        total.2
    );
}

/// Mean side of the marker's quadrilateral in the frame, pixels.
fn marker_width_px(pose: &Pose) -> f64 {
    let c = pose.corners_px();
    (0..4)
        .map(|i| {
            let (a, b) = (c[i], c[(i + 1) % 4]);
            (a[0] - b[0]).hypot(a[1] - b[1])
        })
        .sum::<f64>()
        / 4.0
}

/// The `q` quantile of sorted values (nearest rank); 0 if empty.
fn quantile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}
