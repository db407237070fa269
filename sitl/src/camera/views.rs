//! Random views of the landing marker, for measuring the Landing Vision System on rendered
//! frames: the UAV at a random altitude, yaw and tilt above the UGV, with the marker entirely
//! in view, and views without the marker. Deterministic from the caller's RNG.

use nalgebra::{UnitQuaternion, Vector3};
use rand::Rng;

use super::{Camera, Light, Scene};
use crate::world::{UgvParams, UgvState};

/// The ranges views are drawn from. Default: the LVS requirement (altitude 0.6-4 m above the
/// ground, any yaw, tilt up to 20 degrees).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ViewRanges {
    pub min_altitude_m: f64,
    pub max_altitude_m: f64,
    pub max_tilt_deg: f64,
    /// The marker's corners must be at least this far inside the image, pixels.
    pub margin_px: f64,
}

impl Default for ViewRanges {
    fn default() -> Self {
        Self {
            min_altitude_m: 0.6,
            max_altitude_m: 4.0,
            max_tilt_deg: 20.0,
            margin_px: 1.0,
        }
    }
}

/// A view and where the marker is in it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MarkerView {
    pub scene: Scene,
    /// Altitude of the camera above the ground, m.
    pub altitude_m: f64,
    /// Where the marker's centre projects, pixels (u right, v down).
    pub center_px: (f64, f64),
    /// The marker's corners, pixels.
    pub corners_px: [(f64, f64); 4],
}

fn random_attitude(rng: &mut impl Rng, max_tilt_deg: f64) -> UnitQuaternion<f64> {
    let yaw = rng.random_range(0.0..std::f64::consts::TAU);
    let tilt = rng.random_range(0.0..=max_tilt_deg).to_radians();
    let tilt_axis = rng.random_range(0.0..std::f64::consts::TAU);
    let axis = nalgebra::Unit::new_normalize(Vector3::new(tilt_axis.cos(), tilt_axis.sin(), 0.0));
    UnitQuaternion::from_axis_angle(&axis, tilt) * UnitQuaternion::from_euler_angles(0.0, 0.0, yaw)
}

fn ugv_at_origin(rng: &mut impl Rng) -> UgvState {
    UgvState::parked(
        0.0,
        0.0,
        rng.random_range(-std::f64::consts::PI..std::f64::consts::PI),
    )
}

/// The marker's four corners on the plate, NED, m.
pub fn marker_corners_ned_m(
    ugv: &UgvState,
    params: &UgvParams,
    marker_side_m: f64,
) -> [Vector3<f64>; 4] {
    let h = 0.5 * marker_side_m;
    [(h, -h), (h, h), (-h, h), (-h, -h)].map(|(f, r)| {
        ugv.point_ned_m(
            params.marker_forward_m + f,
            params.marker_right_m + r,
            -params.plate_height_m,
        )
    })
}

/// A random view with the marker entirely in view (rejection sampling over the UAV's
/// horizontal offset from the marker).
pub fn view_with_marker(
    camera: &Camera,
    ugv_params: &UgvParams,
    ranges: &ViewRanges,
    rng: &mut impl Rng,
) -> MarkerView {
    let (w, h) = (
        f64::from(camera.params().width_px),
        f64::from(camera.params().height_px),
    );
    let inside = |p: (f64, f64)| {
        p.0 >= ranges.margin_px
            && p.0 <= w - ranges.margin_px
            && p.1 >= ranges.margin_px
            && p.1 <= h - ranges.margin_px
    };
    loop {
        let ugv = ugv_at_origin(rng);
        let altitude_m = rng.random_range(ranges.min_altitude_m..=ranges.max_altitude_m);
        let reach_m = (altitude_m - ugv_params.plate_height_m).max(0.05) * 1.5;
        let marker = ugv.marker_ned_m(ugv_params);
        let camera_position_ned_m = Vector3::new(
            marker.x + rng.random_range(-reach_m..=reach_m),
            marker.y + rng.random_range(-reach_m..=reach_m),
            -altitude_m,
        );
        let scene = Scene {
            camera_position_ned_m,
            attitude: random_attitude(rng, ranges.max_tilt_deg),
            body_rates_frd_rad_s: Vector3::zeros(),
            ugv,
            ugv_params: *ugv_params,
            light: Light::default(),
        };
        let corners = marker_corners_ned_m(&ugv, ugv_params, camera.marker_side_m());
        let projected = corners.map(|c| camera.project(&scene, &c));
        if projected.iter().all(|p| p.is_some_and(inside)) {
            let center_px = camera
                .project(&scene, &marker)
                .unwrap_or((f64::NAN, f64::NAN));
            return MarkerView {
                scene,
                altitude_m,
                center_px,
                corners_px: projected.map(|p| p.unwrap_or((f64::NAN, f64::NAN))),
            };
        }
    }
}

/// A random view of the ground alone: the UGV (and its marker) far out of view.
pub fn view_without_marker(
    ugv_params: &UgvParams,
    ranges: &ViewRanges,
    rng: &mut impl Rng,
) -> Scene {
    let altitude_m = rng.random_range(ranges.min_altitude_m..=ranges.max_altitude_m);
    Scene {
        camera_position_ned_m: Vector3::new(
            rng.random_range(-500.0..500.0),
            rng.random_range(-500.0..500.0),
            -altitude_m,
        ),
        attitude: random_attitude(rng, ranges.max_tilt_deg),
        body_rates_frd_rad_s: Vector3::zeros(),
        ugv: UgvState::parked(5_000.0, 5_000.0, 0.0),
        ugv_params: *ugv_params,
        light: Light::default(),
    }
}
