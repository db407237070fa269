//! A classical vision-based landing controller through the same LVS, as the honest baseline
//! the learned policies are measured against (`evaluate --controller pid`).
//!
//! Per frame: the marker's centre in the image (the LVS detection, `LvsOutput::detection`)
//! becomes a bearing with the camera's intrinsics (pinhole, principal point at the image
//! centre), rotated to local NED with the UAV's attitude (PX4's ATTITUDE), and a horizontal
//! offset to the marker in metres with the height from the downward rangefinder (PX4's
//! DISTANCE_SENSOR). An alpha-beta filter (a steady-state constant-velocity Kalman filter)
//! tracks that offset and the UGV's velocity, with the UAV's own velocity (PX4's
//! LOCAL_POSITION_NED) as the known input: the offset changes at the UGV's velocity minus the
//! UAV's. The horizontal command is the UGV's estimated velocity plus a proportional pull on the
//! offset predicted `lead_s` ahead (the delay of PX4's velocity loop). Vertically: a steady
//! descent while the offset is within the centring radius, hold outside it. When the marker is
//! lost, the filter predicts (the UGV keeps its velocity); below `commit_height_m` over what the
//! rangefinder sees, where the marker no longer fits the frame, the descent goes on if the
//! UAV was centred, else the controller climbs to a search height where the LVS finds the
//! marker well. The output is the same [-1, 1]^3 action a policy gives, so it flies through the
//! same env and metrics.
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
    /// Proportional gain on the horizontal offset, (m/s) per m (default 1.0).
    pub kp: f64,
    /// The filter's position gain per measurement, in (0, 1] (default 0.5).
    pub alpha: f64,
    /// The filter's velocity gain per measurement, in (0, 2) (default 0.1): lower smooths the
    /// UGV velocity estimate, higher follows its accelerations sooner.
    pub beta: f64,
    /// The offset the proportional term pulls on is predicted this far ahead, s (default 0.3).
    pub lead_s: f64,
    /// The UGV velocity estimate is kept within this speed, m/s (default 1.5: above the UGV's
    /// top speed of 1 m/s plus wind).
    pub target_speed_limit_m_s: f64,
    /// Descent speed while centred, m/s (default 0.6).
    pub descent_m_s: f64,
    /// Centred: the offset is within this radius plus `centred_per_m` per metre of height, m
    /// (default 0.15 + 0.1 per m: looser high up, where a metre of offset is a few pixels).
    pub centred_radius_m: f64,
    /// See `centred_radius_m` (default 0.1).
    pub centred_per_m: f64,
    /// Below this height over what the rangefinder sees, m (default 0.6), a lost marker (it no
    /// longer fits the frame) does not stop a descent that was centred.
    pub commit_height_m: f64,
    /// Vertical speed while the marker is lost, m/s (default 0.5).
    pub search_speed_m_s: f64,
    /// Height over what the rangefinder sees that the controller climbs or descends to while
    /// the marker is lost, m (default 2.5: the LVS finds the marker in nearly every frame from
    /// 0.6 to 2.5 m at 640x480, README, and sees more ground higher up).
    pub search_height_m: f64,
    /// Frames the marker may be missing before the controller counts it as lost and searches
    /// (default 2: a missed frame or two keeps the last vertical command).
    pub lost_after_frames: u32,
}

impl Default for PidParams {
    fn default() -> Self {
        Self {
            kp: 1.0,
            alpha: 0.5,
            beta: 0.1,
            lead_s: 0.3,
            target_speed_limit_m_s: 1.5,
            descent_m_s: 0.6,
            centred_radius_m: 0.15,
            centred_per_m: 0.1,
            commit_height_m: 0.6,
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
    /// The UAV's horizontal velocity estimate, NED m/s.
    pub velocity_ne_m_s: Vector2<f64>,
    /// The downward rangefinder's distance, m (None: out of range).
    pub range_m: Option<f64>,
}

/// The filter's state: the marker's horizontal offset from the UAV and the UGV's velocity.
#[derive(Clone, Copy, Debug)]
struct Track {
    offset_ne_m: Vector2<f64>,
    target_velocity_ne_m_s: Vector2<f64>,
}

/// The baseline controller; one per flight (it keeps the track and the last vertical command).
#[derive(Clone, Debug)]
pub struct PidController {
    params: PidParams,
    camera: CameraParams,
    action_scale_m_s: [f32; 3],
    dt_s: f64,
    track: Option<Track>,
    last_down_m_s: f64,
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
            track: None,
            last_down_m_s: 0.0,
        }
    }

    /// Forgets the flight (a new episode).
    pub fn reset(&mut self) {
        self.track = None;
        self.last_down_m_s = 0.0;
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

    /// Advances the track one step with the UAV's velocity, then corrects it with the measured
    /// offset, if any.
    fn update_track(&mut self, measured_m: Option<Vector2<f64>>, velocity_ne_m_s: Vector2<f64>) {
        let p = &self.params;
        let predicted = self.track.map(|t| Track {
            offset_ne_m: t.offset_ne_m + (t.target_velocity_ne_m_s - velocity_ne_m_s) * self.dt_s,
            ..t
        });
        self.track = match (predicted, measured_m) {
            (Some(t), Some(z)) => {
                let residual = z - t.offset_ne_m;
                let v = t.target_velocity_ne_m_s + residual * (p.beta / self.dt_s);
                let speed = v.norm();
                Some(Track {
                    offset_ne_m: t.offset_ne_m + residual * p.alpha,
                    target_velocity_ne_m_s: if speed > p.target_speed_limit_m_s {
                        v * (p.target_speed_limit_m_s / speed)
                    } else {
                        v
                    },
                })
            }
            // The first sighting: the UGV's velocity is unknown, assume it still.
            (None, Some(z)) => Some(Track {
                offset_ne_m: z,
                target_velocity_ne_m_s: Vector2::zeros(),
            }),
            (t, None) => t,
        };
    }

    /// This step's action in [-1, 1]^3.
    pub fn act(&mut self, inputs: &PidInputs) -> [f32; 3] {
        let down = inputs.attitude * Vector3::z();
        // The rangefinder measures along the body's down axis; its vertical part is the height.
        let height_m = inputs.range_m.map(|r| r * down.z.max(0.0));
        let measured_m = match (&inputs.lvs.detection, height_m) {
            (Some(d), Some(h)) if inputs.lvs.frames_since_detection == 0 => {
                self.offset_ned_m(d.center_px, &inputs.attitude, h)
            }
            _ => None,
        };
        self.update_track(measured_m, inputs.velocity_ne_m_s);
        let p = &self.params;
        let horizontal = self.track.map_or(Vector2::zeros(), |t| {
            let ahead_m =
                t.offset_ne_m + (t.target_velocity_ne_m_s - inputs.velocity_ne_m_s) * p.lead_s;
            t.target_velocity_ne_m_s + ahead_m * p.kp
        });
        let centred = |offset: Vector2<f64>, h: f64| {
            offset.norm() <= p.centred_radius_m + p.centred_per_m * h
        };
        let down_m_s = match (measured_m, height_m, self.track) {
            (Some(offset), Some(h), _) => {
                if centred(offset, h) {
                    p.descent_m_s
                } else {
                    0.0
                }
            }
            // Too low to see the marker whole: finish a centred descent.
            (None, Some(h), Some(t)) if h < p.commit_height_m && centred(t.offset_ne_m, h) => {
                p.descent_m_s
            }
            _ if inputs.lvs.frames_since_detection <= p.lost_after_frames => self.last_down_m_s,
            _ => {
                // Out of range counts as too high.
                let error_m = height_m.map_or(f64::INFINITY, |h| h - p.search_height_m);
                (error_m * 2.0).clamp(-p.search_speed_m_s, p.search_speed_m_s)
            }
        };
        self.last_down_m_s = down_m_s;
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
            velocity_ne_m_s: Vector2::zeros(),
            range_m: Some(2.0),
        }
    }

    #[test]
    fn descends_when_centred_chases_when_off_and_searches_when_lost() {
        let mut pid = controller();
        let seen = seen_at([159.5, 119.5]);
        let centred = pid.act(&inputs(&seen));
        assert_eq!(centred, [0.0, 0.0, 0.6], "steady descent");
        pid.reset();
        // The marker ahead: fly forward, do not descend.
        let seen = seen_at([159.5, 40.0]);
        let ahead = pid.act(&inputs(&seen));
        assert!(
            ahead[0] > 0.3 && ahead[1].abs() < 1e-6 && ahead[2] == 0.0,
            "{ahead:?}"
        );
        // Lost for one frame: the track predicts (the UAV is still, so the same offset), the
        // vertical command stays; then back to 2.5 m, and down when out of range.
        let mut lost = seen_at([0.0, 0.0]);
        lost.detection = None;
        lost.frames_since_detection = 1;
        assert_eq!(pid.act(&inputs(&lost)), ahead);
        lost.frames_since_detection = 3;
        let searching = pid.act(&inputs(&lost));
        assert!(
            (searching[0] - ahead[0]).abs() < 1e-6 && searching[2] < 0.0,
            "climbs from 2.0 to 2.5 m: {searching:?}"
        );
        let high = PidInputs {
            range_m: None,
            ..inputs(&lost)
        };
        assert!(pid.act(&high)[2] > 0.0, "out of range: descends");
    }

    #[test]
    fn learns_the_ugv_velocity_and_commits_to_a_centred_descent_below_the_commit_height() {
        let mut pid = controller();
        // The marker stays centred under a UAV flying 0.5 m/s north: the UGV moves with it.
        let seen = seen_at([159.5, 119.5]);
        let moving = PidInputs {
            velocity_ne_m_s: Vector2::new(0.5, 0.0),
            ..inputs(&seen)
        };
        let mut action = [0.0; 3];
        for _ in 0..60 {
            action = pid.act(&moving);
        }
        assert!(
            (action[0] - 0.25).abs() < 0.01 && action[1].abs() < 1e-6 && action[2] == 0.6,
            "0.5 m/s of a 2 m/s scale, descending: {action:?}"
        );
        // Lost 0.3 m above the plate while centred: the descent goes on at the UGV's velocity;
        // lost at 2 m, it climbs to search.
        let mut lost = seen.clone();
        lost.detection = None;
        lost.frames_since_detection = 5;
        let low = PidInputs {
            range_m: Some(0.3),
            ..moving
        };
        let committed = pid.act(&PidInputs { lvs: &lost, ..low });
        assert!(
            (committed[0] - 0.25).abs() < 0.01 && committed[2] == 0.6,
            "{committed:?}"
        );
        let searching = pid.act(&PidInputs {
            lvs: &lost,
            ..moving
        });
        assert!(searching[2] < 0.0, "{searching:?}");
    }
}
