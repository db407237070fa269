//! The marker detector's rates on the tests' synthetic frames (`lvs::detect::testframes`):
//! detection per marker size, tilt and rotation at 320x240 and false detections on frames
//! without the marker; then tracking from one frame to the next per marker size and motion at
//! 640x480, against a fresh acquisition of the same frame. Measurements, not checks: the tests
//! check the thresholds, this prints the tables the defaults were chosen on.
//!
//! `cargo bench -p lvs --bench detection` (`LVS_REPORT_FRAMES=N`: frames per row, default 50
//! for detection and 30 pairs for tracking)

use lvs::detect::testframes::{self, center_error_px, Camera};
use lvs::marker::{generate, MARKER_SIDE_M};
use lvs::{DetectorParams, MarkerDetector, MarkerTemplate};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

mod common;
use common::Rng8;

/// The default detector on the shipped marker's template.
fn detector() -> MarkerDetector {
    let template = MarkerTemplate::from_image(&generate(600), MARKER_SIDE_M)
        .unwrap_or_else(|e| panic!("the shipped marker makes a template: {e}"));
    MarkerDetector::new(template, DetectorParams::default())
}

fn main() {
    let frames: Option<usize> = std::env::var("LVS_REPORT_FRAMES")
        .ok()
        .and_then(|v| v.parse().ok());
    detection_rates(frames.unwrap_or(50));
    tracking_rates(frames.unwrap_or(30));
}

/// How tracking copes with motion between frames, at the 640x480 camera, and how often
/// tracking and a fresh acquisition of the same frame agree, over `pairs` pairs per row.
fn tracking_rates(pairs: usize) {
    let camera = testframes::Camera::wide(640, 480);
    let mut det = detector();
    let mut rng = Rng8(ChaCha8Rng::seed_from_u64(2025));
    println!("\n640x480, {pairs} pairs per row, tilt 0-20° unless given; of the pairs whose first frame was acquired:");
    println!("case                      | tracked ≤ 3 px | off | acquired ≤ 3 px | both, worst centre gap | mean error tracked / acquired");
    let mut row = |name: &str, size: f64, tilt: f64, step: f64, grow: f64, turn: f64| {
        let (mut n, mut tracked, mut off, mut acquired, mut both, mut gap) =
            (0, 0, 0, 0, 0, 0.0f32);
        let (mut err_t, mut err_a) = (0.0, 0.0);
        for _ in 0..pairs {
            let p = testframes::pair(&mut rng, &camera, size, tilt, step, grow, turn);
            let Some(first) = det.detect(&p.frames[0]) else {
                continue;
            };
            n += 1;
            let t = det.track(&p.frames[1], &first);
            let a = det.detect(&p.frames[1]);
            let et = center_error_px(t.as_ref(), &p.second);
            tracked += usize::from(et <= 3.0);
            off += usize::from(et.is_finite() && et > 3.0);
            acquired += usize::from(center_error_px(a.as_ref(), &p.second) <= 3.0);
            if let (Some(t), Some(a)) = (t, a) {
                both += 1;
                err_t += et;
                err_a += center_error_px(Some(&a), &p.second);
                gap = gap
                    .max((t.center_px[0] - a.center_px[0]).hypot(t.center_px[1] - a.center_px[1]));
            }
        }
        let pct = |k: usize| 100.0 * k as f64 / n.max(1) as f64;
        println!(
            "{name:25} | {:12.0} % | {:3} | {:13.0} % | {both:3} {gap:5.2} px | {:.2} / {:.2} px ({n} acquired)",
            pct(tracked),
            off,
            pct(acquired),
            err_t / both.max(1) as f64,
            err_a / both.max(1) as f64
        );
    };
    for size in [30.0, 40.0, 60.0, 100.0, 150.0, 250.0, 400.0] {
        row(
            &format!("{size:.0} px, 4 px step"),
            size,
            20.0,
            4.0,
            1.03,
            1.0,
        );
    }
    for step in [0.0, 8.0, 16.0, 24.0] {
        row(
            &format!("60 px, {step:.0} px step"),
            60.0,
            20.0,
            step,
            1.0,
            0.0,
        );
    }
    for step in [16.0, 32.0] {
        row(
            &format!("150 px, {step:.0} px step"),
            150.0,
            20.0,
            step,
            1.0,
            0.0,
        );
    }
    for (grow, turn) in [(1.1, 0.0), (0.9, 0.0), (1.0, 5.0), (1.0, 15.0)] {
        row(
            &format!("100 px, x{grow} turn {turn:.0}°"),
            100.0,
            20.0,
            2.0,
            grow,
            turn,
        );
    }
    for tilt in [30.0, 40.0] {
        row(
            &format!("100 px, tilt ≤ {tilt:.0}°"),
            100.0,
            tilt,
            2.0,
            1.0,
            0.0,
        );
        row(
            &format!("40 px, tilt ≤ {tilt:.0}°"),
            40.0,
            tilt,
            2.0,
            1.0,
            0.0,
        );
    }
}

/// The detection rate per marker size, tilt and rotation at 320x240, `frames_per_cell` frames
/// per row, and the false-detection rate.
fn detection_rates(frames_per_cell: usize) {
    let camera = Camera::wide(320, 240);
    let mut det = detector();
    let mut rng = Rng8(ChaCha8Rng::seed_from_u64(2024));
    // (% within 3 px, % found but off by more, mean error of the good ones, worst error px)
    let mut run = |size: f64, yaw: Option<f64>, tilt: (f64, f64), rng: &mut Rng8| {
        let (mut ok, mut wrong, mut err_sum, mut worst) = (0, 0, 0.0, 0.0f64);
        for _ in 0..frames_per_cell {
            let yaw = yaw.unwrap_or_else(|| rng.0.random_range(0.0..360.0));
            let tilt = if tilt.1 > tilt.0 {
                rng.0.random_range(tilt.0..tilt.1)
            } else {
                tilt.0
            };
            let p = testframes::pose(rng, &camera, size, yaw, tilt);
            let d = det.detect(&testframes::frame(rng, &camera, Some(&p)));
            let e = center_error_px(d.as_ref(), &p);
            if e <= 3.0 {
                ok += 1;
                err_sum += e;
            } else if e.is_finite() {
                wrong += 1;
                worst = worst.max(e);
            }
        }
        let pct = |k: usize| 100.0 * k as f64 / frames_per_cell as f64;
        (pct(ok), pct(wrong), err_sum / ok.max(1) as f64, worst)
    };
    println!("\n{frames_per_cell} frames per row; rotation 0-360° and tilt 0-20° unless fixed");
    println!("case          | within 3 px | found, off > 3 px (worst) | mean centre error");
    let row = |name: String, r: (f64, f64, f64, f64)| {
        println!(
            "{name:13} | {:9.0} % | {:5.0} % ({:5.1} px)        | {:.2} px",
            r.0, r.1, r.3, r.2
        );
    };
    for size in [15.0, 20.0, 30.0, 40.0, 60.0, 100.0, 200.0] {
        row(
            format!("{size:.0} px"),
            run(size, None, (0.0, 20.0), &mut rng),
        );
    }
    for tilt in [0.0, 10.0, 20.0, 30.0] {
        row(
            format!("60 px tilt {tilt:.0}"),
            run(60.0, None, (tilt, tilt), &mut rng),
        );
    }
    for yaw in [0.0, 30.0, 45.0, 90.0, 135.0, 180.0, 270.0, 315.0] {
        row(
            format!("60 px rot {yaw:.0}"),
            run(60.0, Some(yaw), (0.0, 20.0), &mut rng),
        );
    }
    let n_empty = 10 * frames_per_cell;
    let false_detections = (0..n_empty)
        .filter(|_| {
            det.detect(&testframes::frame(&mut rng, &camera, None))
                .is_some()
        })
        .count();
    println!(
        "\nfalse detections: {false_detections} of {n_empty} frames without the marker ({:.2} %)",
        100.0 * false_detections as f64 / n_empty as f64
    );
}
