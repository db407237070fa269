//! Chooses the camera's default resolution by measurement. For each resolution:
//! - acquisition on random rendered views (any yaw, altitude 0.6-4 m, tilt up to 20 degrees,
//!   the marker entirely in view): the marker found with its centre within 3 px, per altitude
//!   band; how often a candidate region holds the marker; false detections on views without
//!   it; acquisition (stateless `detect`) time, median / p90 / p99;
//! - the whole LVS (`LandingVisionSystem::process`, tracking after a find) along a rendered
//!   descent from 4 m to 0.6 m over the UGV with a wobbling tilt up to 20 degrees and a turning
//!   yaw: time per frame, median / p99, and the frames found within 3 px.
//!
//! `cargo bench -p sitl --bench lvs_resolution [-- FRAMES] [--only WxH] [--write-frames DIR]`
//! `--write-frames` also writes the 640x480 frames with their truth (frames.jsonl) for
//! scripts/bench/lvs_opencv.py, and lists the missed views (misses.jsonl).

use std::io::Write;
use std::time::Instant;

use image::GrayImage;
use lvs::{DetectorParams, LandingVisionSystem, MarkerDetector, MarkerTemplate};
use nalgebra::{UnitQuaternion, Vector3};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use sitl::camera::views::{view_with_marker, view_without_marker, ViewRanges};
use sitl::camera::{Camera, CameraParams, Light, Scene};
use sitl::world::{UgvParams, UgvState};

const RESOLUTIONS: [(u32, u32); 5] = [(320, 240), (424, 240), (480, 360), (560, 420), (640, 480)];
const BANDS_M: [(f64, f64); 4] = [(0.6, 1.5), (1.5, 2.5), (2.5, 3.5), (3.5, 4.0)];
/// Frames of the rendered descent (at 30 Hz: 10 s from 4 m to 0.6 m).
const DESCENT_FRAMES: usize = 300;

fn percentile(sorted: &[f64], p: f64) -> f64 {
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

fn within_3_px(found: Option<&lvs::Detection>, truth: (f64, f64)) -> bool {
    found.is_some_and(|d| {
        (f64::from(d.center_px[0]) - truth.0).hypot(f64::from(d.center_px[1]) - truth.1) <= 3.0
    })
}

/// Frame `i` of the descent: the camera sinks from 4 m to 0.6 m above the ground, circling
/// the marker at a radius shrinking with the altitude, its tilt wobbling up to 20° and its yaw
/// turning; the UGV parked at the origin.
fn descent_scene(i: usize, ugv: &UgvParams) -> Scene {
    let t = i as f64 / (DESCENT_FRAMES - 1) as f64;
    let altitude_m = 4.0 - 3.4 * t;
    let phase = 6.0 * std::f64::consts::TAU * t;
    let radius_m = 0.3 * (altitude_m - ugv.plate_height_m);
    let tilt = 20f64.to_radians() * (0.5 + 0.5 * (3.7 * phase).sin());
    let axis = nalgebra::Unit::new_normalize(Vector3::new(phase.cos(), phase.sin(), 0.0));
    let attitude = UnitQuaternion::from_axis_angle(&axis, tilt)
        * UnitQuaternion::from_euler_angles(0.0, 0.0, 0.8 * phase);
    Scene {
        camera_position_ned_m: Vector3::new(
            radius_m * phase.cos(),
            radius_m * phase.sin(),
            -altitude_m,
        ),
        attitude,
        body_rates_frd_rad_s: Vector3::zeros(),
        ugv: UgvState::parked(0.0, 0.0, 0.3),
        ugv_params: *ugv,
        light: Light::default(),
    }
}

fn main() {
    let args: Vec<String> = std::env::args()
        .skip(1)
        .filter(|a| a != "--bench")
        .collect();
    let value_of = |flag: &str| {
        args.iter()
            .position(|a| a == flag)
            .and_then(|i| args.get(i + 1))
    };
    let frames: usize = args.iter().find_map(|a| a.parse().ok()).unwrap_or(200);
    let write_dir = value_of("--write-frames").map(std::path::PathBuf::from);
    let only = value_of("--only").cloned();
    let marker = lvs::marker::generate(600);
    let template = MarkerTemplate::from_image(&marker, lvs::marker::MARKER_SIDE_M)
        .expect("the shipped marker");
    let mut detector = MarkerDetector::new(template.clone(), DetectorParams::default());
    let mut lvs = LandingVisionSystem::new(
        template,
        DetectorParams::default(),
        lvs::state::StateParams::default(),
    );
    let ugv = UgvParams::default();
    println!("{frames} random views with the marker and {frames} without per resolution; descent: {DESCENT_FRAMES} frames, 4 m -> 0.6 m");
    println!("resolution | found within 3 px (0.6-1.5 / 1.5-2.5 / 2.5-3.5 / 3.5-4 m) | a candidate holds it | false | acquisition ms median / p90 / p99 | descent: LVS µs median / p99, found | render µs median");
    for (w, h) in RESOLUTIONS {
        if only.as_ref().is_some_and(|o| *o != format!("{w}x{h}")) {
            continue;
        }
        let params = CameraParams {
            width_px: w,
            height_px: h,
            ..CameraParams::default()
        };
        let mut camera = Camera::new(params, marker.clone(), lvs::marker::MARKER_SIDE_M, 1)
            .expect("valid camera");
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let mut frame = GrayImage::new(1, 1);
        let (mut render_us, mut detect_ms) = (Vec::new(), Vec::new());
        let mut band_hits = [(0usize, 0usize); BANDS_M.len()];
        let mut candidate_hits = [0usize; BANDS_M.len()];
        let mut files = write_dir.as_ref().filter(|_| w == 640).map(|dir| {
            std::fs::create_dir_all(dir).expect("create --write-frames DIR");
            let create = |name: &str| std::fs::File::create(dir.join(name)).expect(name);
            (create("frames.jsonl"), create("misses.jsonl"))
        });
        for i in 0..frames {
            let view = view_with_marker(&camera, &ugv, &ViewRanges::default(), &mut rng);
            let t = Instant::now();
            camera.render_scene(&view.scene, &mut frame);
            render_us.push(t.elapsed().as_secs_f64() * 1e6);
            let held = detector.candidates(&frame).iter().any(|c| {
                (c.center_px[0] - view.center_px.0 + 0.5).abs() <= c.side_px / 2.0
                    && (c.center_px[1] - view.center_px.1 + 0.5).abs() <= c.side_px / 2.0
            });
            let t = Instant::now();
            let found = detector.detect(&frame);
            detect_ms.push(t.elapsed().as_secs_f64() * 1e3);
            let hit = within_3_px(found.as_ref(), view.center_px);
            let band = BANDS_M
                .iter()
                .position(|(lo, hi)| view.altitude_m >= *lo && view.altitude_m <= *hi)
                .unwrap_or(0);
            band_hits[band].0 += usize::from(hit);
            band_hits[band].1 += 1;
            candidate_hits[band] += usize::from(held);
            if let (Some((truth, misses)), Some(dir)) = (files.as_mut(), write_dir.as_ref()) {
                let name = format!("marker_{i:04}.png");
                frame.save(dir.join(&name)).expect("write frame");
                let line = format!("{{\"file\":\"{name}\",\"marker\":true,\"center_px\":[{},{}],\"altitude_m\":{}}}", view.center_px.0, view.center_px.1, view.altitude_m);
                writeln!(truth, "{line}").expect("write truth");
                if !hit {
                    writeln!(misses, "{{\"file\":\"{name}\",\"altitude_m\":{:.2},\"candidate_holds_it\":{held},\"corners_px\":{:?},\"found\":{:?}}}", view.altitude_m, view.corners_px, found.map(|d| d.center_px)).expect("write misses");
                }
            }
        }
        let mut false_hits = 0;
        for i in 0..frames {
            let scene = view_without_marker(&ugv, &ViewRanges::default(), &mut rng);
            camera.render_scene(&scene, &mut frame);
            let t = Instant::now();
            false_hits += usize::from(detector.detect(&frame).is_some());
            detect_ms.push(t.elapsed().as_secs_f64() * 1e3);
            if let (Some((truth, _)), Some(dir)) = (files.as_mut(), write_dir.as_ref()) {
                let name = format!("empty_{i:04}.png");
                frame.save(dir.join(&name)).expect("write frame");
                writeln!(truth, "{{\"file\":\"{name}\",\"marker\":false}}").expect("write truth");
            }
        }
        // The descent, through the whole LVS.
        lvs.reset();
        let (mut lvs_us, mut descent_hits, mut descent_shown) = (Vec::new(), 0, 0);
        for i in 0..DESCENT_FRAMES {
            let scene = descent_scene(i, &ugv);
            camera.render_scene(&scene, &mut frame);
            let t = Instant::now();
            let out = lvs.process(&frame);
            lvs_us.push(t.elapsed().as_secs_f64() * 1e6);
            // After the frame's output, as the companion does: not in the per-frame time.
            lvs.acquire(&frame);
            let corners =
                sitl::camera::views::marker_corners_ned_m(&scene.ugv, &ugv, camera.marker_side_m())
                    .map(|c| camera.project(&scene, &c));
            let inside = corners.iter().all(|p| {
                p.is_some_and(|(u, v)| {
                    u >= 1.0 && v >= 1.0 && u <= f64::from(w) - 1.0 && v <= f64::from(h) - 1.0
                })
            });
            if inside {
                let centre = camera
                    .project(&scene, &scene.ugv.marker_ned_m(&ugv))
                    .expect("in front of the camera");
                descent_shown += 1;
                descent_hits += usize::from(within_3_px(out.detection.as_ref(), centre));
            }
        }
        render_us.sort_by(f64::total_cmp);
        detect_ms.sort_by(f64::total_cmp);
        lvs_us.sort_by(f64::total_cmp);
        let pct = |k: usize, n: usize| 100.0 * k as f64 / n.max(1) as f64;
        let total: usize = band_hits.iter().map(|b| b.0).sum();
        let bands: Vec<String> = band_hits
            .iter()
            .map(|(hit, n)| format!("{:.0}%", pct(*hit, *n)))
            .collect();
        let held: Vec<String> = candidate_hits
            .iter()
            .zip(&band_hits)
            .map(|(held, (_, n))| format!("{:.0}%", pct(*held, *n)))
            .collect();
        println!(
            "{w}x{h} | {:.1}% ({}) | {} | {:.1}% | {:.2} / {:.2} / {:.2} | {:.0} / {:.0}, {:.1}% of {descent_shown} | {:.0}",
            pct(total, frames),
            bands.join(" / "),
            held.join(" / "),
            pct(false_hits, frames),
            percentile(&detect_ms, 0.5),
            percentile(&detect_ms, 0.9),
            percentile(&detect_ms, 0.99),
            percentile(&lvs_us, 0.5),
            percentile(&lvs_us, 0.99),
            pct(descent_hits, descent_shown),
            percentile(&render_us, 0.5),
        );
    }
}
