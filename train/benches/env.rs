//! Environment throughput, camera and LVS included, in one run:
//! - the single env with whole frames (`partial_frames` and `skip_blind_acquisitions` off),
//! - the single env as training runs it (both on: the same observations, fewer pixels),
//! - the vectorized env (`VecEnv`) of `ENV_BENCH_ENVS` envs (default 8) over both cores,
//!
//! each flying seeded episodes of the `frontier` task type (random UGV speed, acceleration,
//! turn and wind) with the PID baseline, and with uniformly random actions (what early training
//! flies: the marker mostly lost), `ENV_BENCH_STEPS` steps each (default 2,000). Steps per
//! second count resets, as training pays them. Then where the time of the whole-frame env goes:
//! the same episodes' scenes rendered again and their frames run through a fresh LVS, timed
//! apart. Goals: >= 1,000 steps/s on one core, >= 2,000 on two.
//!
//! `cargo bench -p train --bench env`

use std::hint::black_box;
use std::time::Instant;

use image::GrayImage;
use lvs::state::StateParams;
use lvs::{DetectorParams, LandingVisionSystem, MarkerTemplate};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sitl::camera::{Camera, Scene};
use sitl::world::Scenario;
use train::baseline::PidParams;
use train::env::{EnvParams, LandingEnv};
use train::evaluate::{PidPilot, Pilot};
use train::vec_env::VecEnv;

/// One episode as flown: the scene and the frame of every observation.
struct Episode {
    scenes: Vec<Scene>,
    frames: Vec<GrayImage>,
}

/// Who flies.
#[derive(Clone, Copy, PartialEq)]
enum Flyer {
    Pid,
    Random,
}

/// Steps `n_envs` envs of `params` (one: a plain `LandingEnv` in this thread) over `threads`
/// threads until `target_steps` steps are done; steps per second.
fn throughput(
    params: &EnvParams,
    flyer: Flyer,
    n_envs: usize,
    threads: usize,
    target_steps: usize,
) -> f64 {
    let scenario = Scenario::frontier();
    let mut envs = VecEnv::new(params, n_envs, threads).expect("default env");
    let mut pilots: Vec<PidPilot> = (0..n_envs)
        .map(|_| PidPilot::new(PidParams::default(), params))
        .collect();
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let mut next_seed = 0u64;
    let start = Instant::now();
    let mut obs: Vec<Vec<f32>> = (0..n_envs)
        .map(|i| {
            next_seed += 1;
            pilots[i].reset();
            envs.reset(i, &scenario.sample(next_seed), next_seed)
        })
        .collect();
    let mut steps = 0;
    while steps < target_steps {
        let actions: Vec<[f32; 3]> = (0..n_envs)
            .map(|i| match flyer {
                Flyer::Pid => pilots[i]
                    .act(envs.env(i), &obs[i])
                    .expect("the PID never fails"),
                Flyer::Random => [0; 3].map(|_| rng.random_range(-1.0f32..=1.0)),
            })
            .collect();
        for (i, step) in envs.step(black_box(&actions)).into_iter().enumerate() {
            steps += 1;
            obs[i] = if step.done {
                next_seed += 1;
                pilots[i].reset();
                envs.reset(i, &scenario.sample(next_seed), next_seed)
            } else {
                step.obs
            };
        }
    }
    steps as f64 / start.elapsed().as_secs_f64()
}

fn main() {
    let target_steps: usize = std::env::var("ENV_BENCH_STEPS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(2_000);
    let n_envs: usize = std::env::var("ENV_BENCH_ENVS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(8);
    let params = EnvParams::default();
    let whole = EnvParams {
        partial_frames: false,
        skip_blind_acquisitions: false,
        ..params.clone()
    };
    let threads = std::thread::available_parallelism().map_or(2, |n| n.get());
    println!(
        "env steps/s, frontier tasks, {}x{} camera, {} Hz, {target_steps} steps each:",
        params.camera.width_px, params.camera.height_px, params.control_rate_hz
    );
    println!("{:<48} {:>10} {:>10}", "", "PID", "random");
    let vectorized = format!("VecEnv of {n_envs}, {threads} threads");
    for (name, params, n, t) in [
        ("single env, whole frames (1 core)", &whole, 1, 1),
        ("single env, as training runs it (1 core)", &params, 1, 1),
        (vectorized.as_str(), &params, n_envs, threads),
    ] {
        let pid = throughput(params, Flyer::Pid, n, t, target_steps);
        let random = throughput(params, Flyer::Random, n, t, target_steps);
        println!("{name:<48} {pid:>10.0} {random:>10.0}");
    }

    // Where the whole-frame env's time goes: its episodes, recorded.
    let mut env = LandingEnv::new(whole.clone()).expect("default env");
    let mut pilot = PidPilot::new(PidParams::default(), &whole);
    let scenario = Scenario::frontier();
    let mut steps = 0;
    let mut episodes = Vec::new();
    let mut ends = [0usize; 2];
    let mut wall_s = 0.0;
    let mut seed = 0;
    while steps < target_steps {
        let spec = scenario.sample(seed);
        let start = Instant::now();
        pilot.reset();
        let mut obs = env.reset(&spec, seed);
        wall_s += start.elapsed().as_secs_f64();
        let mut episode = Episode {
            scenes: vec![Scene::of(env.world())],
            frames: vec![env.frame().clone()],
        };
        loop {
            let start = Instant::now();
            let action = pilot.act(&env, &obs).expect("the PID never fails");
            let step = env.step(black_box(action));
            wall_s += start.elapsed().as_secs_f64();
            steps += 1;
            episode.scenes.push(Scene::of(env.world()));
            episode.frames.push(env.frame().clone());
            obs = step.obs;
            if let Some(end) = step.end {
                ends[usize::from(end.outcome == sitl::world::Outcome::Success)] += 1;
                break;
            }
        }
        episodes.push(episode);
        seed += 1;
    }
    let frames: usize = episodes.iter().map(|e| e.frames.len()).sum();

    // 2. Render alone, on the same scenes.
    let marker = lvs::marker::generate(600);
    let mut camera = Camera::new(
        params.camera,
        marker.clone(),
        lvs::marker::MARKER_SIDE_M,
        params.camera_seed,
    )
    .expect("camera");
    let mut out = GrayImage::new(params.camera.width_px, params.camera.height_px);
    let start = Instant::now();
    for scene in episodes.iter().flat_map(|e| &e.scenes) {
        camera.render_scene(black_box(scene), &mut out);
        black_box(&out);
    }
    let render_s = start.elapsed().as_secs_f64();

    // 3. The LVS alone, on the same frames, episode by episode.
    let template =
        MarkerTemplate::from_image(&marker, lvs::marker::MARKER_SIDE_M).expect("template");
    let mut lvs =
        LandingVisionSystem::new(template, DetectorParams::default(), StateParams::default());
    let (mut tracked_s, mut acquire_s, mut tracked_n, mut found_n) = (0.0, 0.0, 0usize, 0usize);
    let mut acquire_us = Vec::new();
    for episode in &episodes {
        lvs.reset();
        for frame in &episode.frames {
            let start = Instant::now();
            let output = lvs.process(black_box(frame));
            let tracked = start.elapsed().as_secs_f64();
            lvs.acquire(frame);
            let s = start.elapsed().as_secs_f64();
            found_n += usize::from(output.detection.is_some());
            if output.detection.is_some() {
                tracked_s += s;
                tracked_n += 1;
            } else {
                acquire_s += s;
                acquire_us.push((s - tracked) * 1e6);
            }
        }
    }
    acquire_us.sort_by(f64::total_cmp);
    let lvs_s = tracked_s + acquire_s;
    let acquisitions = frames - tracked_n;
    let pct = |s: f64| 100.0 * s / wall_s;
    let per_frame_us = |s: f64, n: usize| if n == 0 { 0.0 } else { s * 1e6 / n as f64 };
    println!(
        "single env, whole frames, PID: {steps} steps in {} episodes ({} successes, {} \
         failures), {:.1} us per step:",
        episodes.len(),
        ends[1],
        ends[0],
        wall_s * 1e6 / steps as f64
    );
    println!(
        "  render:           {:5.1} % ({:.0} us per frame, {frames} frames)",
        pct(render_s),
        per_frame_us(render_s, frames)
    );
    println!(
        "  LVS tracking:     {:5.1} % ({:.0} us per frame, {tracked_n} frames)",
        pct(tracked_s),
        per_frame_us(tracked_s, tracked_n)
    );
    println!(
        "  LVS acquisition:  {:5.1} % ({:.0} us per frame, median {:.0} us, {acquisitions} \
         frames, {:.0} % of all)",
        pct(acquire_s),
        per_frame_us(acquire_s, acquisitions),
        acquire_us.get(acquire_us.len() / 2).copied().unwrap_or(0.0),
        100.0 * acquisitions as f64 / frames as f64
    );
    println!(
        "  physics, take-off, observation, pilot: {:5.1} %",
        pct(wall_s - render_s - lvs_s)
    );
    println!(
        "  marker found in {:.0} % of the frames",
        100.0 * found_n as f64 / frames as f64
    );
}
