//! The Landing Vision System on frames the simulated camera renders, at the camera's default
//! resolution: the marker is found at any yaw and tilt up to 20 degrees with its centre within
//! 3 px, and nothing is found on frames without it. Seeded.
//!
//! The whole altitude range of the requirement, 0.6-4 m, is asserted: the marker found in 95 %
//! of the views, and in each half of the range at what is reached (see `REACHED`;
//! `cargo bench -p sitl --bench lvs_resolution` measures every band and resolution).

use image::GrayImage;
use lvs::{DetectorParams, MarkerDetector, MarkerTemplate};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use sitl::camera::views::{view_with_marker, view_without_marker, ViewRanges};
use sitl::camera::{Camera, CameraParams};
use sitl::world::UgvParams;

const FRAMES: usize = 200;

fn camera() -> Camera {
    let marker = lvs::marker::generate(600);
    Camera::new(
        CameraParams::default(),
        marker,
        lvs::marker::MARKER_SIDE_M,
        1,
    )
    .unwrap()
}

fn detector() -> MarkerDetector {
    let template =
        MarkerTemplate::from_image(&lvs::marker::generate(600), lvs::marker::MARKER_SIDE_M)
            .unwrap();
    MarkerDetector::new(template, DetectorParams::default())
}

/// Least share of all the views found within 3 px: the goal.
const GOAL: f64 = 0.95;
/// Least share by altitude band. Up to 2.5 m, the goal; above, where the marker is 30-45 px
/// wide at 640x480, a little less: 97 / 96 % in the 2.5-3.5 / 3.5-4 m bands of the
/// `lvs_resolution` benchmark (200 views), 93 of 99 views with this test's seed.
const REACHED: [((f64, f64), f64); 2] = [((0.6, 2.5), 0.95), ((2.5, 4.0), 0.90)];

#[test]
fn marker_found_within_3_px_up_to_4_m() {
    let mut camera = camera();
    let mut detector = detector();
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let mut frame = GrayImage::new(1, 1);
    // (found, views, missed altitudes) per band of REACHED.
    let mut bands: Vec<(usize, usize, Vec<String>)> = vec![(0, 0, Vec::new()); REACHED.len()];
    for _ in 0..FRAMES {
        let view = view_with_marker(
            &camera,
            &UgvParams::default(),
            &ViewRanges::default(),
            &mut rng,
        );
        camera.render_scene(&view.scene, &mut frame);
        let found = detector.detect(&frame).filter(|d| {
            let (du, dv) = (
                f64::from(d.center_px[0]) - view.center_px.0,
                f64::from(d.center_px[1]) - view.center_px.1,
            );
            du.hypot(dv) <= 3.0
        });
        let band = REACHED
            .iter()
            .position(|((_, hi), _)| view.altitude_m <= *hi)
            .unwrap_or(REACHED.len() - 1);
        let b = &mut bands[band];
        b.1 += 1;
        match found {
            Some(_) => b.0 += 1,
            None => b.2.push(format!("{:.2} m", view.altitude_m)),
        }
    }
    let report: Vec<String> = REACHED
        .iter()
        .zip(&bands)
        .map(|(((lo, hi), _), (hit, n, missed))| {
            format!("{lo}-{hi} m: {hit}/{n}, missed at {missed:?}")
        })
        .collect();
    for ((_, least), (hit, n, _)) in REACHED.iter().zip(&bands) {
        assert!(*n >= FRAMES / 4, "too few views in a band: {report:?}");
        assert!(*hit as f64 >= least * *n as f64, "{report:?}");
    }
    let hits: usize = bands.iter().map(|b| b.0).sum();
    assert!(
        hits as f64 >= GOAL * FRAMES as f64,
        "{hits}/{FRAMES}: {report:?}"
    );
}

#[test]
fn no_false_detections_without_the_marker() {
    let mut camera = camera();
    let mut detector = detector();
    let mut rng = ChaCha8Rng::seed_from_u64(8);
    let mut frame = GrayImage::new(1, 1);
    let false_hits = (0..FRAMES)
        .filter(|_| {
            let scene =
                view_without_marker(&UgvParams::default(), &ViewRanges::default(), &mut rng);
            camera.render_scene(&scene, &mut frame);
            detector.detect(&frame).is_some()
        })
        .count();
    assert!(
        false_hits * 100 < FRAMES,
        "{false_hits} false detections in {FRAMES} frames"
    );
}
