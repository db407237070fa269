use super::*;
use crate::world::{EpisodeSpec, Scenario, WorldParams};
use lvs::lens::Calibration;

const MARKER_SIDE_M: f64 = 0.5;

fn params(width_px: u32, height_px: u32) -> CameraParams {
    CameraParams {
        width_px,
        height_px,
        ..CameraParams::default()
    }
}

/// A camera whose marker is plain black, so it can be found by thresholding.
fn black_marker_camera(p: CameraParams) -> Camera {
    let marker = GrayImage::from_pixel(64, 64, image::Luma([0]));
    Camera::new(p, marker, MARKER_SIDE_M, 1).expect("valid camera")
}

/// The UGV parked at the origin facing north, the camera `height_m` above the marker's centre
/// with the given roll, pitch, yaw (rad).
fn scene_above_marker(height_m: f64, roll: f64, pitch: f64, yaw: f64) -> Scene {
    let ugv_params = UgvParams::default();
    let ugv = UgvState::parked(0.0, 0.0, 0.0);
    let marker = ugv.marker_ned_m(&ugv_params);
    Scene {
        camera_position_ned_m: marker - Vector3::new(0.0, 0.0, height_m),
        attitude: UnitQuaternion::from_euler_angles(roll, pitch, yaw),
        body_rates_frd_rad_s: Vector3::zeros(),
        ugv,
        ugv_params,
        light: Light::default(),
    }
}

fn render(camera: &mut Camera, scene: &Scene) -> GrayImage {
    let mut out = GrayImage::new(1, 1);
    camera.render_scene(scene, &mut out);
    out
}

/// Centroid (of pixel centres) and count of the pixels darker than 64 within `half_px` of
/// (`u`, `v`).
fn dark_blob(image: &GrayImage, u: f64, v: f64, half_px: f64) -> ((f64, f64), usize) {
    let (mut su, mut sv, mut n) = (0.0, 0.0, 0usize);
    for (x, y, p) in image.enumerate_pixels() {
        let (cu, cv) = (f64::from(x) + 0.5, f64::from(y) + 0.5);
        if (cu - u).abs() <= half_px && (cv - v).abs() <= half_px && p.0[0] < 64 {
            su += cu;
            sv += cv;
            n += 1;
        }
    }
    ((su / n.max(1) as f64, sv / n.max(1) as f64), n)
}

#[test]
fn defaults_are_documented_values_and_validate() {
    let p = CameraParams::default();
    assert_eq!(
        (p.width_px, p.height_px, p.fov_deg, p.rate_hz),
        (640, 480, 120.0, 30.0)
    );
    assert_eq!(
        (p.noise_std, p.blur_radius_px, p.exposure_gain),
        (0.0, 0, 1.0)
    );
    assert!(p.validate().is_ok());
    assert!((p.focal_length_px() - 320.0 / 3f64.sqrt()).abs() < 1e-9);
    let bad = [
        CameraParams { width_px: 0, ..p },
        CameraParams {
            height_px: 5000,
            ..p
        },
        CameraParams {
            fov_deg: 180.0,
            ..p
        },
        CameraParams {
            fov_deg: f64::NAN,
            ..p
        },
        CameraParams { rate_hz: 0.0, ..p },
        CameraParams {
            noise_std: -1.0,
            ..p
        },
        CameraParams {
            blur_radius_px: 65,
            ..p
        },
        CameraParams {
            exposure_gain: 0.0,
            ..p
        },
    ];
    for b in bad {
        assert!(b.validate().is_err(), "{b:?}");
    }
    let marker = lvs::marker::generate(32);
    assert_eq!(
        Camera::new(p, GrayImage::new(0, 0), 0.5, 0).err(),
        Some(CameraError::EmptyMarker)
    );
    assert_eq!(
        Camera::new(p, marker, -0.5, 0).err(),
        Some(CameraError::MarkerSide(-0.5))
    );
}

#[test]
fn params_load_from_toml_with_defaults() {
    let p: CameraParams = toml::from_str("width_px = 320\nnoise_std = 2.5").expect("valid TOML");
    assert_eq!(p.width_px, 320);
    assert_eq!(p.noise_std, 2.5);
    assert_eq!(p.height_px, 480);
    assert!(toml::from_str::<CameraParams>("colour = true").is_err());
}

#[test]
fn the_marker_centre_projects_to_the_image_centre_when_hovering_level_above_it() {
    let mut camera = black_marker_camera(params(640, 480));
    for yaw in [0.0, 0.7] {
        let scene = scene_above_marker(3.0, 0.0, 0.0, yaw);
        let image = render(&mut camera, &scene);
        let ((u, v), n) = dark_blob(&image, 320.0, 240.0, 18.0);
        assert!(n > 500, "marker seen: {n} px");
        assert!(
            (u - 320.0).abs() < 1.0 && (v - 240.0).abs() < 1.0,
            "centroid ({u}, {v})"
        );
        let (pu, pv) = camera
            .project(&scene, &scene.ugv.marker_ned_m(&scene.ugv_params))
            .expect("in front");
        assert!((pu - 320.0).abs() < 1e-9 && (pv - 240.0).abs() < 1e-9);
    }
}

#[test]
fn the_marker_has_the_expected_size_at_each_altitude() {
    // Large enough that the marker spans >= 18 px at 10 m: pixels sample points, so the side
    // measured by counting is quantised to whole pixels.
    let mut camera = black_marker_camera(params(1280, 960));
    let f = camera.params().focal_length_px();
    for height_m in [1.5, 3.0, 6.0, 10.0] {
        let image = render(&mut camera, &scene_above_marker(height_m, 0.0, 0.0, 0.0));
        let expected_px = f * MARKER_SIDE_M / height_m;
        let (_, n) = dark_blob(&image, 640.0, 480.0, 0.5 * expected_px + 2.0);
        let side_px = (n as f64).sqrt();
        assert!(
            (side_px / expected_px - 1.0).abs() < 0.05,
            "{height_m} m: {side_px:.1} px, expected {expected_px:.1}"
        );
    }
}

#[test]
fn the_plate_is_mid_grey_around_the_marker() {
    let mut camera = black_marker_camera(params(640, 480));
    let image = render(&mut camera, &scene_above_marker(3.0, 0.0, 0.0, 0.0));
    let f = camera.params().focal_length_px();
    // Between the marker's edge (0.25 m) and the plate's side (0.335 m), right of centre.
    let u = 320.0 + f * 0.3 / 3.0;
    assert_eq!(image.get_pixel(u as u32, 240).0[0], PLATE_GRAY);
}

#[test]
fn image_up_is_forward_and_yaw_turns_the_scene() {
    let mut camera = black_marker_camera(params(640, 480));
    let f = camera.params().focal_length_px();
    let mut scene = scene_above_marker(4.6, 0.0, 0.0, 0.0);
    scene.camera_position_ned_m.x -= 2.0; // 2 m south of the marker
                                          // Facing north: the UGV is ahead, so above the centre.
    let image = render(&mut camera, &scene);
    let expected = (320.0, 240.0 - f * 2.0 / 4.6);
    let ((u, v), n) = dark_blob(&image, expected.0, expected.1, 12.0);
    assert!(
        n > 100 && (u - expected.0).abs() < 1.0 && (v - expected.1).abs() < 1.0,
        "({u}, {v})"
    );
    // Facing east: north is to the left.
    scene.attitude = UnitQuaternion::from_euler_angles(0.0, 0.0, 90f64.to_radians());
    let image = render(&mut camera, &scene);
    let expected = (320.0 - f * 2.0 / 4.6, 240.0);
    let ((u, v), n) = dark_blob(&image, expected.0, expected.1, 12.0);
    assert!(
        n > 100 && (u - expected.0).abs() < 1.0 && (v - expected.1).abs() < 1.0,
        "({u}, {v})"
    );
}

#[test]
fn yaw_rotates_the_marker_in_the_image() {
    let marker = lvs::marker::generate(256);
    let mut camera = Camera::new(params(640, 480), marker, MARKER_SIDE_M, 3).expect("valid");
    let crop =
        |image: &GrayImage| image::imageops::crop_imm(image, 320 - 14, 240 - 14, 28, 28).to_image();
    let level = crop(&render(
        &mut camera,
        &scene_above_marker(3.0, 0.0, 0.0, 0.0),
    ));
    let turned = crop(&render(
        &mut camera,
        &scene_above_marker(3.0, 0.0, 0.0, 90f64.to_radians()),
    ));
    let diff = |a: &GrayImage, b: &GrayImage| {
        a.as_raw()
            .iter()
            .zip(b.as_raw())
            .map(|(&x, &y)| f64::from(x.abs_diff(y)))
            .sum::<f64>()
            / a.as_raw().len() as f64
    };
    // Turning the nose clockwise turns the picture counter-clockwise.
    let ccw = diff(&turned, &image::imageops::rotate270(&level));
    let cw = diff(&turned, &image::imageops::rotate90(&level));
    let same = diff(&turned, &level);
    assert!(ccw < 2.0, "{ccw}");
    assert!(cw > 30.0 && same > 30.0, "{cw} {same}");
}

#[test]
fn tilt_shifts_the_image() {
    let mut camera = black_marker_camera(params(640, 480));
    let f = camera.params().focal_length_px();
    let angle = 10f64.to_radians();
    // Nose up: the camera looks ahead, the marker below slides down the image.
    let image = render(&mut camera, &scene_above_marker(3.0, 0.0, angle, 0.0));
    let expected_v = 240.0 + f * angle.tan();
    let ((u, v), n) = dark_blob(&image, 320.0, expected_v, 17.0);
    assert!(
        n > 500 && (u - 320.0).abs() < 1.0 && (v - expected_v).abs() < 1.0,
        "({u}, {v})"
    );
    // Right wing down: the camera looks left, the marker slides right.
    let image = render(&mut camera, &scene_above_marker(3.0, angle, 0.0, 0.0));
    let expected_u = 320.0 + f * angle.tan();
    let ((u, v), n) = dark_blob(&image, expected_u, 240.0, 17.0);
    assert!(
        n > 500 && (u - expected_u).abs() < 1.0 && (v - 240.0).abs() < 1.0,
        "({u}, {v})"
    );
}

#[test]
fn the_ugvs_sides_are_shaded_by_the_sun() {
    let mut camera = black_marker_camera(params(64, 48));
    // Level with the body, 3 m from its front (north) and then its rear, looking at it.
    let mut scene = scene_above_marker(0.0, 0.0, 0.0, 0.0);
    scene.camera_position_ned_m = Vector3::new(3.0, 0.0, -0.3);
    scene.attitude = UnitQuaternion::from_euler_angles(0.0, -90f64.to_radians(), 0.0);
    let front = render(&mut camera, &scene);
    scene.camera_position_ned_m = Vector3::new(-3.0, 0.0, -0.3);
    scene.attitude = UnitQuaternion::from_euler_angles(0.0, 90f64.to_radians(), 0.0);
    let rear = render(&mut camera, &scene);
    let shade = |n: Vector3<f64>| (BODY_GRAY * lambert_relative(&n)).round() as u8;
    assert_eq!(
        front.get_pixel(32, 24).0[0],
        shade(Vector3::x()),
        "north face: shade only"
    );
    assert_eq!(
        rear.get_pixel(32, 24).0[0],
        shade(-Vector3::x()),
        "south face: in the sun"
    );
    assert!(shade(-Vector3::x()) > shade(Vector3::x()) + 30);
    // The tyres below, dark.
    scene.camera_position_ned_m.z = -0.1;
    let low = render(&mut camera, &scene);
    assert!(low.get_pixel(32, 24).0[0] < 40);
}

#[test]
fn the_ground_is_textured_and_the_sky_bright() {
    let mut camera = black_marker_camera(params(160, 120));
    let mut scene = scene_above_marker(5.0, 0.0, 0.0, 0.0);
    scene.camera_position_ned_m.x += 30.0; // far from the UGV
    let image = render(&mut camera, &scene);
    let values: Vec<f64> = image.as_raw().iter().map(|&v| f64::from(v)).collect();
    let mean = values.iter().sum::<f64>() / values.len() as f64;
    let std = (values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / values.len() as f64).sqrt();
    assert!(std > 10.0, "textured: std {std}");
    let sky_like = image.as_raw().iter().filter(|&&v| v == SKY_GRAY).count();
    assert!(
        sky_like < image.as_raw().len() / 20,
        "no sky looking down: {sky_like}"
    );
    // Tilted 80 degrees nose up: the upper part of the image is sky, the lower part ground.
    scene.attitude = UnitQuaternion::from_euler_angles(0.0, 80f64.to_radians(), 0.0);
    let image = render(&mut camera, &scene);
    assert!(
        (0..160).all(|u| image.get_pixel(u, 0).0[0] == SKY_GRAY),
        "sky at the top"
    );
    assert!(
        (0..160).any(|u| image.get_pixel(u, 119).0[0] != SKY_GRAY),
        "ground at the bottom"
    );
    // Upside down, and below the ground: sky, no panic.
    scene.attitude = UnitQuaternion::from_euler_angles(std::f64::consts::PI, 0.0, 0.0);
    assert!(render(&mut camera, &scene)
        .as_raw()
        .iter()
        .all(|&v| v == SKY_GRAY));
    scene.camera_position_ned_m.z = 1.0;
    scene.attitude = UnitQuaternion::identity();
    assert!(render(&mut camera, &scene)
        .as_raw()
        .iter()
        .all(|&v| v == SKY_GRAY));
}

#[test]
fn any_attitude_and_odd_sizes_render_without_panic() {
    for (w, h) in [(1, 1), (3, 5), (5, 3), (2, 1), (17, 11)] {
        let mut camera = black_marker_camera(CameraParams {
            blur_radius_px: 2,
            noise_std: 3.0,
            ..params(w, h)
        });
        for k in 0..40 {
            let a = f64::from(k) * 0.37;
            let mut scene = scene_above_marker(0.05 + f64::from(k % 7), a, 2.0 * a, 3.0 * a);
            scene.camera_position_ned_m.x += f64::from(k % 3) * 0.4 - 0.4;
            let image = render(&mut camera, &scene);
            assert_eq!(image.dimensions(), (w, h));
        }
    }
    // Non-finite poses render something and do not panic either.
    let mut camera = black_marker_camera(params(8, 6));
    let mut scene = scene_above_marker(3.0, 0.0, 0.0, 0.0);
    scene.camera_position_ned_m.x = f64::NAN;
    render(&mut camera, &scene);
    scene.camera_position_ned_m = Vector3::new(1e12, -1e12, -1e9);
    render(&mut camera, &scene);
}

#[test]
fn rendering_is_deterministic() {
    let spec = Scenario::b().sample(4);
    let mut world = World::new(&spec, &WorldParams::default(), 4);
    let noisy = CameraParams {
        noise_std: 4.0,
        blur_radius_px: 1,
        exposure_gain: 1.2,
        ..params(96, 72)
    };
    let mut a = Camera::new(noisy, lvs::marker::generate(128), MARKER_SIDE_M, 9).expect("valid");
    let mut b = a.clone();
    let mut c = Camera::new(noisy, lvs::marker::generate(128), MARKER_SIDE_M, 10).expect("valid");
    let (mut ia, mut ib, mut ic) = (
        GrayImage::new(1, 1),
        GrayImage::new(96, 72),
        GrayImage::new(3, 3),
    );
    let climb = crate::world::TrajectorySetpoint::hold_position(Vector3::new(0.5, 0.5, -3.0), 0.3);
    let mut previous = None;
    for _ in 0..20 {
        world.step(&climb, true, 0.1);
        a.render(&world, &mut ia);
        b.render(&world, &mut ib);
        c.render(&world, &mut ic);
        assert_eq!(ia, ib, "same seed, same frames");
        assert_ne!(ia, ic, "another seed");
        assert_ne!(
            Some(&ia),
            previous.as_ref(),
            "noise and motion change the frame"
        );
        previous = Some(ia.clone());
    }
    // Without noise the same scene gives the same image, bit for bit.
    let mut quiet = black_marker_camera(params(96, 72));
    let scene = Scene::of(&world);
    let first = render(&mut quiet, &scene);
    for _ in 0..3 {
        assert_eq!(render(&mut quiet, &scene), first);
    }
}

#[test]
fn blur_gain_and_noise_change_the_picture_as_asked() {
    let scene = scene_above_marker(3.0, 0.0, 0.0, 0.0);
    let sharp = render(&mut black_marker_camera(params(160, 120)), &scene);
    let variation = |i: &GrayImage| {
        i.as_raw()
            .windows(2)
            .map(|w| f64::from(w[0].abs_diff(w[1])))
            .sum::<f64>()
    };
    let blurred = render(
        &mut black_marker_camera(CameraParams {
            blur_radius_px: 2,
            ..params(160, 120)
        }),
        &scene,
    );
    assert!(variation(&blurred) < 0.6 * variation(&sharp));
    let bright = render(
        &mut black_marker_camera(CameraParams {
            exposure_gain: 1.5,
            ..params(160, 120)
        }),
        &scene,
    );
    let mean = |i: &GrayImage| {
        i.as_raw().iter().map(|&v| f64::from(v)).sum::<f64>() / i.as_raw().len() as f64
    };
    assert!(mean(&bright) > 1.3 * mean(&sharp));
    let noisy = render(
        &mut black_marker_camera(CameraParams {
            noise_std: 5.0,
            ..params(160, 120)
        }),
        &scene,
    );
    let diff: Vec<f64> = noisy
        .as_raw()
        .iter()
        .zip(sharp.as_raw())
        .map(|(&a, &b)| f64::from(a) - f64::from(b))
        .collect();
    let std = (diff.iter().map(|d| d * d).sum::<f64>() / diff.len() as f64).sqrt();
    assert!((std - 5.0).abs() < 0.5, "{std}");
}

#[test]
fn ground_spans_match_the_exact_ground_point_of_every_pixel() {
    // Tilted, so the perspective bends the rows' ground lines; east wraps around texel 0.
    let mut camera = black_marker_camera(params(320, 240));
    let mut scene = scene_above_marker(4.0, 0.25, -0.45, 0.8);
    scene.camera_position_ned_m.x += 20.0; // no UGV in view
    let image = render(&mut camera, &scene);
    let setup = camera.setup(&scene);
    assert_eq!(
        setup.ugv_rows.0, setup.ugv_rows.1,
        "no pixel takes the exact UGV path"
    );
    let (mut same, mut abs_diff) = (0usize, 0.0);
    for (u, v, p) in image.enumerate_pixels() {
        let ray = along(
            &along(&setup.ray0, &setup.ray_dv, v as f32),
            &setup.ray_du,
            u as f32,
        );
        let exact = camera
            .ground_point(&setup, &ray)
            .map_or(SKY_GRAY, |g| camera.ground_texel(&setup, &g));
        same += usize::from(exact == p.0[0]);
        abs_diff += f64::from(exact.abs_diff(p.0[0]));
    }
    // Linear steps stray by at most MAX_CHORD_ERROR_TEXELS (0.1), so only pixels that close
    // to a texel edge may take the neighbouring texel.
    let n = (320 * 240) as f64;
    assert!(same as f64 > 0.85 * n, "{same} of {n} pixels identical");
    assert!(abs_diff / n < 1.5, "mean |difference| {}", abs_diff / n);
}

#[test]
fn a_ugv_out_of_view_costs_no_per_pixel_box_tests() {
    let camera = black_marker_camera(params(320, 240));
    // On the ground at home, the UGV parked 1.5 m ahead: its plate is above the camera.
    let mut scene = scene_above_marker(0.0, 0.0, 0.0, 0.0);
    scene.ugv = UgvState::parked(1.5, 0.0, 0.0);
    scene.camera_position_ned_m = Vector3::new(0.0, 0.0, -0.1);
    let setup = camera.setup(&scene);
    assert_eq!(setup.ugv_rows.0, setup.ugv_rows.1);
    // Right above it, the whole plate is in view.
    let setup = camera.setup(&scene_above_marker(0.05, 0.0, 0.0, 0.0));
    assert_eq!((setup.ugv_columns, setup.ugv_rows), ((0, 320), (0, 240)));
}

#[test]
fn a_magnified_ground_is_smooth_not_blocks() {
    // 0.5 m up at 320 px: a 2 cm texel spans 3.7 pixels.
    let mut camera = black_marker_camera(params(320, 240));
    let mut scene = scene_above_marker(0.0, 0.0, 0.0, 0.0);
    scene.camera_position_ned_m = Vector3::new(-20.0, 5.0, -0.5);
    let image = render(&mut camera, &scene);
    let pairs: Vec<(u8, u8)> = image
        .rows()
        .flat_map(|row| {
            let row: Vec<u8> = row.map(|p| p.0[0]).collect();
            row.windows(2).map(|w| (w[0], w[1])).collect::<Vec<_>>()
        })
        .collect();
    let equal = pairs.iter().filter(|(a, b)| a == b).count();
    assert!(
        (equal as f64) < 0.4 * pairs.len() as f64,
        "{equal} of {} neighbours equal: blocky",
        pairs.len()
    );
    let largest_step = pairs.iter().map(|(a, b)| a.abs_diff(*b)).max().unwrap_or(0);
    assert!(largest_step > 10, "still textured");
}

#[test]
fn a_scenarios_dusk_darkens_the_frame_and_adds_its_noise_to_the_cameras() {
    let frame = |light_gain: f64, sensor_noise_std: f64, camera_noise_std: f64| {
        let spec = EpisodeSpec {
            light_gain,
            sensor_noise_std,
            ..Scenario::a().sample(2)
        };
        let world = World::new(&spec, &WorldParams::default(), 2);
        let mut camera = black_marker_camera(CameraParams {
            noise_std: camera_noise_std,
            ..params(160, 120)
        });
        let mut out = GrayImage::new(160, 120);
        // A region, which falls back to the whole frame when noise is on.
        let partial = camera.renders_regions(&world);
        camera.render_region(&world, &mut out, [0, 0, 160, 120]);
        (out, partial)
    };
    let mean = |i: &GrayImage| {
        i.as_raw().iter().map(|&v| f64::from(v)).sum::<f64>() / i.as_raw().len() as f64
    };
    let std_from = |a: &GrayImage, b: &GrayImage| {
        let n = a.as_raw().len() as f64;
        let sum: f64 = a
            .as_raw()
            .iter()
            .zip(b.as_raw())
            .map(|(&a, &b)| (f64::from(a) - f64::from(b)).powi(2))
            .sum();
        (sum / n).sqrt()
    };
    let (day, day_partial) = frame(1.0, 0.0, 0.0);
    let (dark, _) = frame(0.4, 0.0, 0.0);
    assert!(day_partial, "daylight without noise renders regions");
    assert!(
        (mean(&dark) / mean(&day) - 0.4).abs() < 0.02,
        "{} {}",
        mean(&dark),
        mean(&day)
    );
    // The scene's 3 and the camera's 4 gray levels add in variance: 5 (the ground is well
    // inside 0..=255, so the clamp does not cut the noise).
    let (dusk, dusk_partial) = frame(0.4, 3.0, 4.0);
    assert!(
        !dusk_partial,
        "noise is drawn row by row: whole frames only"
    );
    let std = std_from(&dusk, &dark);
    assert!((std - 5.0).abs() < 0.3, "{std}");
}

#[test]
fn roll_and_pitch_during_the_exposure_blur_as_the_frames_of_the_turn_averaged() {
    // The truth: the mean of sharp frames rendered at the attitudes the UAV turns through
    // during the exposure. The camera's blur of one frame must be near it, the sharp frame not.
    let exposure_s = 0.01;
    let base = scene_above_marker(3.0, 0.05, -0.03, 0.4);
    let mut camera = black_marker_camera(params(160, 120));
    for rates in [
        Vector3::new(10.0, 0.0, 0.0),
        Vector3::new(0.0, -8.0, 0.0),
        Vector3::new(6.0, 6.0, 4.0),
    ] {
        let blurred = render(
            &mut camera,
            &Scene {
                body_rates_frd_rad_s: rates,
                light: Light {
                    exposure_s,
                    ..Light::default()
                },
                ..base
            },
        );
        let taps = 15;
        let mut truth = vec![0.0f64; blurred.as_raw().len()];
        for k in 0..taps {
            let t_s = exposure_s * (k as f64 / (taps - 1) as f64 - 0.5);
            let turned = Scene {
                attitude: base.attitude * UnitQuaternion::from_scaled_axis(rates * t_s),
                ..base
            };
            for (sum, &v) in truth.iter_mut().zip(render(&mut camera, &turned).as_raw()) {
                *sum += f64::from(v) / taps as f64;
            }
        }
        let error = |i: &GrayImage| {
            i.as_raw()
                .iter()
                .zip(&truth)
                .map(|(&v, t)| (f64::from(v) - t).abs())
                .sum::<f64>()
                / truth.len() as f64
        };
        let sharp = render(&mut camera, &base);
        let (blur_error, sharp_error) = (error(&blurred), error(&sharp));
        assert!(
            blur_error < 0.5 * sharp_error,
            "{rates:?}: blur {blur_error}, sharp {sharp_error}"
        );
    }
    let still = Scene {
        light: Light {
            exposure_s,
            ..Light::default()
        },
        ..base
    };
    assert_eq!(
        render(&mut camera, &still),
        render(&mut camera, &base),
        "no rate, no blur"
    );
}

/// The 150-degree fisheye the repository ships (`cameras/fisheye-150.yaml`).
fn fisheye_150() -> Calibration {
    let text = include_str!("../../../cameras/fisheye-150.yaml");
    Calibration::parse(text).expect("the shipped calibration parses")
}

#[test]
fn a_lens_renders_each_point_where_its_calibration_projects_it() {
    let mut camera = black_marker_camera(params(640, 480))
        .with_lens(fisheye_150())
        .expect("the calibration's size is the camera's");
    assert!(camera.lens().is_some());
    // The marker 1.5 m ahead and 1 m right of the point below, 3 m down (40 degrees off the
    // axis): the fisheye shows it where its calibration says, not where a pinhole would.
    let mut scene = scene_above_marker(3.0, 0.0, 0.0, 0.0);
    scene.camera_position_ned_m += Vector3::new(-1.5, -1.0, 0.0);
    let marker = scene.ugv.marker_ned_m(&scene.ugv_params);
    let (u, v) = camera.project(&scene, &marker).expect("in view");
    // (Within 22 px: the UGV's dark side and shadow lie beyond.)
    let ((cu, cv), n) = dark_blob(&render(&mut camera, &scene), u, v, 22.0);
    assert!(n > 400, "the marker is seen ({n} px)");
    assert!(
        (cu - u).abs() < 1.0 && (cv - v).abs() < 1.0,
        "{cu},{cv} vs {u},{v}"
    );
    let pinhole = black_marker_camera(params(640, 480));
    let (pu, _) = pinhole.project(&scene, &marker).expect("in view");
    assert!((pu - u).abs() > 8.0, "the lens bends it: {pu} vs {u}");
    let wrong = black_marker_camera(params(320, 240)).with_lens(fisheye_150());
    assert!(matches!(wrong, Err(CameraError::LensSize { .. })));
}

#[test]
fn a_rectified_lens_frame_is_the_pinhole_frame() {
    let lens = fisheye_150();
    let p = params(640, 480);
    let mut fisheye = Camera::new(p, lvs::marker::generate(256), MARKER_SIDE_M, 1)
        .unwrap()
        .with_lens(lens)
        .unwrap();
    let mut pinhole = Camera::new(p, lvs::marker::generate(256), MARKER_SIDE_M, 1).unwrap();
    let rectifier = lvs::lens::Rectifier::new(&lens, p.pinhole()).unwrap();
    let scene = scene_above_marker(2.0, 0.05, -0.03, 0.4);
    let mut rectified = GrayImage::new(1, 1);
    rectifier.rectify(&render(&mut fisheye, &scene), &mut rectified);
    let sharp = render(&mut pinhole, &scene);
    // Resampled twice (the lens, then the rectification), the central half of the frame
    // differs from the pinhole's by a few gray levels on average.
    let (mut sum, mut n) = (0u64, 0u64);
    for y in 120..360 {
        for x in 160..480 {
            let d = i32::from(rectified.get_pixel(x, y)[0]) - i32::from(sharp.get_pixel(x, y)[0]);
            sum += d.unsigned_abs() as u64;
            n += 1;
        }
    }
    let mean = sum as f64 / n as f64;
    assert!(mean < 8.0, "mean difference {mean} gray levels");
}
