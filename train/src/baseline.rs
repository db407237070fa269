//! A classical vision-based landing controller through the same LVS, as the honest baseline
//! the learned policies are measured against (`evaluate --controller pid`).
//!
//! Per frame: the marker's centre in the image (the LVS detection, `LvsOutput::detection`)
//! becomes a bearing with the camera's intrinsics (pinhole, principal point at the image
//! centre), rotated to local NED with the UAV's attitude (PX4's ATTITUDE), and a horizontal
//! offset to the marker in metres with the height from the downward rangefinder (PX4's
//! DISTANCE_SENSOR). A PID on that offset commands the horizontal velocity: the integral term
//! learns the UGV's velocity (a target moving at constant speed needs a constant command, which
//! only the integral supplies at zero offset), the derivative damps. Vertically: a steady
//! descent while the offset is within the centring radius, hold outside it, and when the marker
//! is lost: keep the learned UGV velocity and climb or descend to a search height where the LVS
//! finds the marker well. The output
//! is the same [-1, 1]^3 action a policy gives, so it flies through the same env and metrics.
//!
//! It does not use the ghosted 3x3 state: the detection's centre is what a classical
//! controller would take from the same LVS.

use lvs::LvsOutput;
use nalgebra::{UnitQuaternion, Vector2, Vector3};
use serde::{Deserialize, Serialize};
use sitl::camera::CameraParams;

/// The gains and limits, with the values the baseline was tuned to (`evaluate --controller
/// pid` on scenarios a and b).
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct PidParams {
    /// Proportional gain on the horizontal offset, (m/s) per m (default 1.2).
    pub kp: f64,
    /// Integral gain, (m/s) per (m s) (default 0.4): it builds up the UGV's velocity.
    pub ki: f64,
    /// Derivative gain, (m/s) per (m/s) of offset change (default 0.1).
    pub kd: f64,
    /// The integral's contribution is kept within this speed, m/s (default 1.2: above the
    /// UGV's top speed of 1 m/s), against wind-up.
    pub integral_limit_m_s: f64,
    /// Descent speed while centred, m/s (default 0.6).
    pub descent_m_s: f64,
    /// Centred: the offset is within this radius plus `centred_per_m` per metre of height, m
    /// (default 0.15 + 0.1 per m: looser high up, where a metre of offset is a few pixels).
    pub centred_radius_m: f64,
    /// See `centred_radius_m` (default 0.1).
    pub centred_per_m: f64,
    /// Vertical speed while the marker is lost, m/s (default 0.5).
    pub search_speed_m_s: f64,
    /// Height over what the rangefinder sees that the controller climbs or descends to while
    /// the marker is lost, m (default 2.5): the LVS at 320x240 finds the marker in 86 % of the
    /// frames at 1.5-2.5 m but 8 % at 2.5-3.5 m (README), so searching higher sees less, and
    /// searching lower sees less ground.
    pub search_height_m: f64,
    /// Frames the marker may be missing before the controller counts it as lost and climbs
    /// (default 2: a missed frame or two keeps the last command).
    pub lost_after_frames: u32,
}

impl Default for PidParams {
    fn default() -> Self {
        Self {
            kp: 1.2,
            ki: 0.4,
            kd: 0.1,
            integral_limit_m_s: 1.2,
            descent_m_s: 0.6,
            centred_radius_m: 0.15,
            centred_per_m: 0.1,
            search_speed_m_s: 0.5,
            search_height_m: 2.5,
            lost_after_frames: 2,
        }
    }
}

/// What the controller reads each control step besides the LVS output: what the companion gets
/// from PX4.
#[derive(Clone, Copy, Debug)]
pub struct PidInputs<'a> {
    /// The LVS's output for this frame.
    pub lvs: &'a LvsOutput,
    /// The UAV's attitude, body FRD to NED.
    pub attitude: UnitQuaternion<f64>,
    /// The downward rangefinder's distance, m (None: out of range).
    pub range_m: Option<f64>,
}

/// The PID baseline; one per flight (it keeps the integral and the last offset).
#[derive(Clone, Debug)]
pub struct PidController {
    params: PidParams,
    camera: CameraParams,
    action_scale_m_s: [f32; 3],
    dt_s: f64,
    integral_m_s: Vector2<f64>,
    last_offset_m: Option<Vector2<f64>>,
    last_horizontal_m_s: Vector2<f64>,
}

impl PidController {
    /// A controller for a camera of `camera`, steps of `dt_s`, actions scaled by
    /// `action_scale_m_s` (N, E, D) into velocities.
    pub fn new(
        params: PidParams,
        camera: CameraParams,
        action_scale_m_s: [f32; 3],
        dt_s: f64,
    ) -> Self {
        Self {
            params,
            camera,
            action_scale_m_s,
            dt_s,
            integral_m_s: Vector2::zeros(),
            last_offset_m: None,
            last_horizontal_m_s: Vector2::zeros(),
        }
    }

    /// Forgets the flight (a new episode).
    pub fn reset(&mut self) {
        self.integral_m_s = Vector2::zeros();
        self.last_offset_m = None;
        self.last_horizontal_m_s = Vector2::zeros();
    }

    /// The horizontal offset from the UAV to the point seen at detector pixel `center_px`
    /// (pixel centres at integer coordinates, as `lvs::Detection`), NED m, for a surface
    /// `height_m` below the camera along the vertical.
    pub fn offset_ned_m(
        &self,
        center_px: [f32; 2],
        attitude: &UnitQuaternion<f64>,
        height_m: f64,
    ) -> Option<Vector2<f64>> {
        let f = self.camera.focal_length_px();
        let u = f64::from(center_px[0]) + 0.5 - 0.5 * f64::from(self.camera.width_px);
        let v = f64::from(center_px[1]) + 0.5 - 0.5 * f64::from(self.camera.height_px);
        // Body FRD: image up is forward, image right is right, the optical axis is down.
        let ray_ned = attitude * Vector3::new(-v / f, u / f, 1.0);
        (ray_ned.z > 1e-3).then(|| ray_ned.xy() * (height_m / ray_ned.z))
    }

    /// This step's action in [-1, 1]^3.
    pub fn act(&mut self, inputs: &PidInputs) -> [f32; 3] {
        let p = &self.params;
        let down = inputs.attitude * Vector3::z();
        // The rangefinder measures along the body's down axis; its vertical part is the height.
        let height_m = inputs.range_m.map(|r| r * down.z.max(0.0));
        let seen = match (&inputs.lvs.detection, height_m) {
            (Some(d), Some(h)) if inputs.lvs.frames_since_detection == 0 => self
                .offset_ned_m(d.center_px, &inputs.attitude, h)
                .map(|offset| (offset, h)),
            _ => None,
        };
        let (horizontal, down_m_s) = match seen {
            Some((offset, h)) => {
                let limit = p.integral_limit_m_s;
                self.integral_m_s += offset * (p.ki * self.dt_s);
                self.integral_m_s = self.integral_m_s.map(|x| x.clamp(-limit, limit));
                let derivative = self
                    .last_offset_m
                    .map_or(Vector2::zeros(), |last| (offset - last) / self.dt_s);
                self.last_offset_m = Some(offset);
                let horizontal = offset * p.kp + self.integral_m_s + derivative * p.kd;
                let centred = offset.norm() <= p.centred_radius_m + p.centred_per_m * h;
                (horizontal, if centred { p.descent_m_s } else { 0.0 })
            }
            None if inputs.lvs.frames_since_detection <= p.lost_after_frames
                && inputs.lvs.frames_since_detection > 0 =>
            {
                (self.last_horizontal_m_s, 0.0)
            }
            None => {
                self.last_offset_m = None;
                // Out of range counts as too high.
                let error_m = height_m.map_or(f64::INFINITY, |h| h - p.search_height_m);
                let vertical = (error_m * 2.0).clamp(-p.search_speed_m_s, p.search_speed_m_s);
                (self.integral_m_s, vertical)
            }
        };
        self.last_horizontal_m_s = horizontal;
        let s = self.action_scale_m_s.map(f64::from);
        [
            (horizontal.x / s[0]).clamp(-1.0, 1.0) as f32,
            (horizontal.y / s[1]).clamp(-1.0, 1.0) as f32,
            (down_m_s / s[2]).clamp(-1.0, 1.0) as f32,
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The pixel coordinates below are for this 320x240 camera, whatever sitl's default is.
    fn camera() -> CameraParams {
        CameraParams {
            width_px: 320,
            height_px: 240,
            ..CameraParams::default()
        }
    }

    fn controller() -> PidController {
        PidController::new(PidParams::default(), camera(), [2.0, 2.0, 1.0], 0.1)
    }

    fn seen_at(center_px: [f32; 2]) -> LvsOutput {
        LvsOutput {
            state: [0.0; 9],
            detection: Some(lvs::Detection {
                corners_px: [[0.0; 2]; 4],
                bbox_px: [0.0; 4],
                center_px,
                matches: 40,
                inliers: 30,
                confidence: 0.8,
            }),
            frames_since_detection: 0,
            tracked: true,
        }
    }

    #[test]
    fn bearings_follow_the_pinhole_and_the_attitude() {
        let pid = controller();
        let level = UnitQuaternion::identity();
        // The principal point (pixel centres at integer coordinates) is straight below.
        let centre = pid
            .offset_ned_m([159.5, 119.5], &level, 2.0)
            .expect("below");
        assert!(centre.norm() < 1e-12, "{centre}");
        // The right edge of a 120 deg camera is 60 deg off the axis; image up is forward.
        let right = pid
            .offset_ned_m([319.5, 119.5], &level, 2.0)
            .expect("below");
        assert!(
            (right - Vector2::new(0.0, 2.0 * 3f64.sqrt())).norm() < 1e-9,
            "{right}"
        );
        let f = camera().focal_length_px() as f32;
        let ahead = pid
            .offset_ned_m([159.5, 119.5 - f], &level, 2.0)
            .expect("below");
        assert!((ahead - Vector2::new(2.0, 0.0)).norm() < 1e-6, "{ahead}");
        // Facing east, forward is east; pitched nose-up 10 deg, the axis looks 10 deg ahead.
        let east = UnitQuaternion::from_euler_angles(0.0, 0.0, std::f64::consts::FRAC_PI_2);
        let ahead = pid
            .offset_ned_m([159.5, 119.5 - f], &east, 2.0)
            .expect("below");
        assert!((ahead - Vector2::new(0.0, 2.0)).norm() < 1e-6, "{ahead}");
        let pitched = UnitQuaternion::from_euler_angles(0.0, 10f64.to_radians(), 0.0);
        let axis = pid
            .offset_ned_m([159.5, 119.5], &pitched, 2.0)
            .expect("below");
        assert!(
            (axis.x - 2.0 * 10f64.to_radians().tan()).abs() < 1e-9,
            "{axis}"
        );
    }

    fn inputs(lvs: &LvsOutput) -> PidInputs<'_> {
        PidInputs {
            lvs,
            attitude: UnitQuaternion::identity(),
            range_m: Some(2.0),
        }
    }

    #[test]
    fn descends_when_centred_chases_when_off_and_searches_when_lost() {
        let mut pid = controller();
        let seen = seen_at([159.5, 119.5]);
        let centred = pid.act(&inputs(&seen));
        assert_eq!(centred[2], 0.6, "steady descent: {centred:?}");
        pid.reset();
        // The marker ahead: fly forward, do not descend.
        let seen = seen_at([159.5, 40.0]);
        let ahead = pid.act(&inputs(&seen));
        assert!(
            ahead[0] > 0.3 && ahead[1].abs() < 1e-6 && ahead[2] == 0.0,
            "{ahead:?}"
        );
        // Lost for one frame: the last command; then: the learned velocity, back to 2.5 m.
        let mut lost = seen_at([0.0, 0.0]);
        lost.frames_since_detection = 1;
        assert_eq!(pid.act(&inputs(&lost)), ahead);
        let mut lost = lost.clone();
        lost.frames_since_detection = 3;
        let searching = pid.act(&inputs(&lost));
        assert!(
            searching[0] > 0.0 && searching[0] < ahead[0],
            "{searching:?}"
        );
        assert!(
            searching[2] < 0.0,
            "climbs from 2.0 to 2.5 m: {searching:?}"
        );
        let high = PidInputs {
            range_m: None,
            ..inputs(&lost)
        };
        assert!(pid.act(&high)[2] > 0.0, "out of range: descends");
    }
}
