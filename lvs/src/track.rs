//! The marker's track in metres: the detection's centre pixel through the camera's pinhole and
//! the UAV's attitude and height becomes a horizontal offset from the UAV to the marker (NED),
//! and an alpha-beta filter (a steady-state constant-velocity Kalman filter) follows that offset
//! and the UGV's velocity, with the UAV's own velocity estimate as the known input: the offset
//! changes at the UGV's velocity minus the UAV's. While the marker is unseen the filter predicts.
//!
//! One implementation for everyone who needs it: the PID baseline steers on it, and the
//! `lvs9_track` observation layout shows it to a policy, in training and in flight alike.

use nalgebra::{UnitQuaternion, Vector2, Vector3};

use crate::LvsOutput;

/// The camera's intrinsics as the LVS sees its frames: principal point at the image centre,
/// square pixels, no distortion.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Pinhole {
    pub width_px: u32,
    pub height_px: u32,
    /// Horizontal field of view, degrees.
    pub fov_deg: f64,
}

impl Pinhole {
    /// Focal length, pixels.
    pub fn focal_length_px(&self) -> f64 {
        0.5 * f64::from(self.width_px) / (0.5 * self.fov_deg.to_radians()).tan()
    }

    /// The horizontal offset from the camera to the point seen at pixel `center_px` (pixel
    /// centres at integer coordinates, as [`crate::Detection`]), NED m, for a surface
    /// `height_m` below the camera along the vertical; None for a ray at or above the horizon.
    /// The camera looks along the body's down axis, image up is the body's forward.
    pub fn offset_ned_m(
        &self,
        center_px: [f32; 2],
        attitude: &UnitQuaternion<f64>,
        height_m: f64,
    ) -> Option<Vector2<f64>> {
        let f = self.focal_length_px();
        let u = f64::from(center_px[0]) + 0.5 - 0.5 * f64::from(self.width_px);
        let v = f64::from(center_px[1]) + 0.5 - 0.5 * f64::from(self.height_px);
        let ray_ned = attitude * Vector3::new(-v / f, u / f, 1.0);
        (ray_ned.z > 1e-3).then(|| ray_ned.xy() * (height_m / ray_ned.z))
    }
}

/// The filter's gains.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TrackParams {
    /// Position gain per measurement, in (0, 1] (default 0.5).
    pub alpha: f64,
    /// Velocity gain per measurement, in (0, 2) (default 0.1): lower smooths the UGV velocity
    /// estimate, higher follows its accelerations sooner.
    pub beta: f64,
    /// The UGV velocity estimate is kept within this speed, m/s (default 1.5: above the UGV's
    /// top speed of 1 m/s plus wind).
    pub target_speed_limit_m_s: f64,
}

impl Default for TrackParams {
    fn default() -> Self {
        Self {
            alpha: 0.5,
            beta: 0.1,
            target_speed_limit_m_s: 1.5,
        }
    }
}

/// What the UAV's own sensors say at a frame (PX4's ATTITUDE, LOCAL_POSITION_NED and
/// DISTANCE_SENSOR).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct VehicleState {
    /// Body FRD to local NED.
    pub attitude: UnitQuaternion<f64>,
    /// Velocity estimate, NED m/s.
    pub velocity_ned_m_s: Vector3<f64>,
    /// The downward rangefinder's distance along the body's down axis, m; None out of range.
    pub range_m: Option<f64>,
}

impl VehicleState {
    /// Height of the camera over what the rangefinder sees, along the vertical, m.
    pub fn height_m(&self) -> Option<f64> {
        let down = self.attitude * Vector3::z();
        self.range_m.map(|r| r * down.z.max(0.0))
    }
}

/// The estimate.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TrackEstimate {
    /// The marker's horizontal position minus the UAV's, NED m.
    pub offset_ne_m: Vector2<f64>,
    /// The UGV's horizontal velocity, NED m/s.
    pub target_velocity_ne_m_s: Vector2<f64>,
}

/// The track of one flight.
#[derive(Clone, Debug)]
pub struct MarkerTrack {
    params: TrackParams,
    camera: Pinhole,
    dt_s: f64,
    estimate: Option<TrackEstimate>,
    measured: Option<Vector2<f64>>,
}

impl MarkerTrack {
    /// A track for frames of `camera` every `dt_s`.
    pub fn new(params: TrackParams, camera: Pinhole, dt_s: f64) -> Self {
        Self {
            params,
            camera,
            dt_s,
            estimate: None,
            measured: None,
        }
    }

    /// Forgets the flight.
    pub fn reset(&mut self) {
        self.estimate = None;
        self.measured = None;
    }

    /// The estimate after the last update (None until the marker is first seen).
    pub fn estimate(&self) -> Option<TrackEstimate> {
        self.estimate
    }

    /// The offset measured in the last frame, NED m (None when the marker was not found in it
    /// or the height is unknown).
    pub fn measured_ne_m(&self) -> Option<Vector2<f64>> {
        self.measured
    }

    /// One frame: predicts the track over a period with the UAV's velocity, then corrects it
    /// with the offset measured from this frame's detection, if any.
    pub fn update(&mut self, lvs: &LvsOutput, vehicle: &VehicleState) {
        let p = &self.params;
        let velocity_ne_m_s = vehicle.velocity_ned_m_s.xy();
        self.measured = match (&lvs.detection, vehicle.height_m()) {
            (Some(d), Some(h)) if lvs.frames_since_detection == 0 => {
                self.camera.offset_ned_m(d.center_px, &vehicle.attitude, h)
            }
            _ => None,
        };
        let predicted = self.estimate.map(|t| TrackEstimate {
            offset_ne_m: t.offset_ne_m + (t.target_velocity_ne_m_s - velocity_ne_m_s) * self.dt_s,
            ..t
        });
        self.estimate = match (predicted, self.measured) {
            (Some(t), Some(z)) => {
                let residual = z - t.offset_ne_m;
                let v = t.target_velocity_ne_m_s + residual * (p.beta / self.dt_s);
                let speed = v.norm();
                Some(TrackEstimate {
                    offset_ne_m: t.offset_ne_m + residual * p.alpha,
                    target_velocity_ne_m_s: if speed > p.target_speed_limit_m_s {
                        v * (p.target_speed_limit_m_s / speed)
                    } else {
                        v
                    },
                })
            }
            // The first sighting: the UGV's velocity is unknown, assume it still.
            (None, Some(z)) => Some(TrackEstimate {
                offset_ne_m: z,
                target_velocity_ne_m_s: Vector2::zeros(),
            }),
            (t, None) => t,
        };
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// The pixel coordinates of the tests are for this 320x240, 120 deg camera.
    pub(crate) fn camera() -> Pinhole {
        Pinhole {
            width_px: 320,
            height_px: 240,
            fov_deg: 120.0,
        }
    }

    fn level(velocity_north_m_s: f64, range_m: f64) -> VehicleState {
        VehicleState {
            attitude: UnitQuaternion::identity(),
            velocity_ned_m_s: Vector3::new(velocity_north_m_s, 0.0, 0.0),
            range_m: Some(range_m),
        }
    }

    #[test]
    fn bearings_follow_the_pinhole_and_the_attitude() {
        let cam = camera();
        let level = UnitQuaternion::identity();
        // The principal point (pixel centres at integer coordinates) is straight below.
        let centre = cam
            .offset_ned_m([159.5, 119.5], &level, 2.0)
            .expect("below");
        assert!(centre.norm() < 1e-12, "{centre}");
        // The right edge of a 120 deg camera is 60 deg off the axis; image up is forward.
        let right = cam
            .offset_ned_m([319.5, 119.5], &level, 2.0)
            .expect("below");
        assert!(
            (right - Vector2::new(0.0, 2.0 * 3f64.sqrt())).norm() < 1e-9,
            "{right}"
        );
        let f = cam.focal_length_px() as f32;
        let ahead = cam
            .offset_ned_m([159.5, 119.5 - f], &level, 2.0)
            .expect("below");
        assert!((ahead - Vector2::new(2.0, 0.0)).norm() < 1e-6, "{ahead}");
        // Facing east, forward is east; pitched nose-up 10 deg, the axis looks 10 deg ahead.
        let east = UnitQuaternion::from_euler_angles(0.0, 0.0, std::f64::consts::FRAC_PI_2);
        let ahead = cam
            .offset_ned_m([159.5, 119.5 - f], &east, 2.0)
            .expect("below");
        assert!((ahead - Vector2::new(0.0, 2.0)).norm() < 1e-6, "{ahead}");
        let pitched = UnitQuaternion::from_euler_angles(0.0, 10f64.to_radians(), 0.0);
        let axis = cam
            .offset_ned_m([159.5, 119.5], &pitched, 2.0)
            .expect("below");
        assert!(
            (axis.x - 2.0 * 10f64.to_radians().tan()).abs() < 1e-9,
            "{axis}"
        );
        // Rolled past the horizon: no ground point.
        let rolled = UnitQuaternion::from_euler_angles(1.7, 0.0, 0.0);
        assert_eq!(cam.offset_ned_m([159.5, 119.5], &rolled, 2.0), None);
    }

    #[test]
    fn learns_the_ugv_velocity_and_predicts_while_the_marker_is_unseen() {
        let mut track = MarkerTrack::new(TrackParams::default(), camera(), 0.1);
        let unseen = LvsOutput::lost_for(1);
        track.update(&unseen, &level(0.0, 2.0));
        assert_eq!(track.estimate(), None, "nothing before the first sighting");
        // The marker stays centred under a UAV flying 0.5 m/s north: the UGV moves with it.
        let centred = LvsOutput::found_at([159.5, 119.5]);
        for _ in 0..60 {
            track.update(&centred, &level(0.5, 2.0));
        }
        let t = track.estimate().expect("seen");
        assert!(t.offset_ne_m.norm() < 0.01, "{t:?}");
        assert!(
            (t.target_velocity_ne_m_s - Vector2::new(0.5, 0.0)).norm() < 0.01,
            "{t:?}"
        );
        // The UAV stops; unseen for a second, the marker runs 0.5 m ahead.
        for _ in 0..10 {
            track.update(&unseen, &level(0.0, 2.0));
        }
        assert_eq!(track.measured_ne_m(), None);
        let t = track.estimate().expect("predicted");
        assert!((t.offset_ne_m.x - 0.5).abs() < 0.02, "{t:?}");
        // Out of range: no height, no measurement, whatever the detection.
        let high = VehicleState {
            range_m: None,
            ..level(0.0, 2.0)
        };
        track.update(&centred, &high);
        assert_eq!(track.measured_ne_m(), None);
        track.reset();
        assert_eq!(track.estimate(), None);
    }
}
