//! A classical vision-based landing controller through the same LVS, as the honest baseline
//! the learned policies are measured against (`evaluate --controller pid`).
//!
//! Per frame: the marker's track ([`lvs::track`]: the detection's centre through the pinhole,
//! the attitude and the rangefinder height becomes a horizontal offset in metres, which an
//! alpha-beta filter follows together with the UGV's velocity, the UAV's own velocity estimate
//! as its input). The horizontal command is the UGV's estimated velocity plus a proportional
//! pull on the offset predicted `lead_s` ahead (the delay of PX4's velocity loop). Vertically:
//! a steady descent while the offset is within the centring radius, hold outside it. When the
//! marker is lost the track predicts (the UGV keeps its velocity); below `commit_height_m` over
//! what the rangefinder sees, where the marker no longer fits the frame, a centred descent goes
//! on, otherwise the controller climbs to a search height where the LVS finds the marker well.
//! The output is the same [-1, 1]^3 action a policy gives, so it flies through the same env and
//! metrics.
//!
//! It does not use the ghosted 3x3 state: the detection's centre is what a classical
//! controller would take from the same LVS.

use lvs::track::{MarkerTrack, Pinhole, TrackParams, VehicleState};
use lvs::LvsOutput;
use nalgebra::Vector2;
use policy::{ActionMap, Feedforward};
use serde::{Deserialize, Serialize};

/// The gains and limits, with the values the baseline was tuned to (`evaluate --controller
/// pid` on scenarios a and b).
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct PidParams {
    /// Proportional gain on the horizontal offset, (m/s) per m (default 1.0).
    pub kp: f64,
    /// The offset the proportional term pulls on is predicted this far ahead, s (default 0.3).
    pub lead_s: f64,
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
    /// The track's bound on the UGV's estimated speed, m/s (default 1.5: the paper's UGV tops
    /// out at 1 m/s; a car needs its own top speed here, and an action scale above it).
    pub ugv_speed_limit_m_s: f64,
}

impl Default for PidParams {
    fn default() -> Self {
        Self {
            kp: 1.0,
            lead_s: 0.3,
            descent_m_s: 0.6,
            centred_radius_m: 0.15,
            centred_per_m: 0.1,
            commit_height_m: 0.6,
            search_speed_m_s: 0.5,
            search_height_m: 2.5,
            lost_after_frames: 2,
            ugv_speed_limit_m_s: TrackParams::default().target_speed_limit_m_s,
        }
    }
}

impl PidParams {
    /// Gains and limits from a TOML file of these fields (the others keep their defaults);
    /// errors are one line naming the file.
    pub fn load(path: &std::path::Path) -> Result<Self, String> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| format!("cannot read {}: {e}", path.display()))?;
        toml::from_str(&text)
            .map_err(|e: toml::de::Error| format!("{}: {}", path.display(), e.message().trim()))
    }
}

/// The baseline controller; one per flight (it keeps the track and the last vertical command).
#[derive(Clone, Debug)]
pub struct PidController {
    params: PidParams,
    /// How its velocities become actions (the action map of the policy contract it speaks).
    actions: ActionMap,
    /// The base its actions are added to, as the env or companion that flies them tracks it.
    feedforward: Feedforward,
    track: MarkerTrack,
    last_down_m_s: f64,
}

impl PidController {
    /// A controller for a camera of `camera`, steps of `dt_s`, its velocities turned into
    /// actions by `actions` ([`ActionMap::action_for_velocity_ned_m_s`]).
    pub fn new(params: PidParams, camera: Pinhole, actions: ActionMap, dt_s: f64) -> Self {
        Self {
            actions,
            feedforward: Feedforward::new(&actions, camera, dt_s),
            track: MarkerTrack::new(
                TrackParams {
                    target_speed_limit_m_s: params.ugv_speed_limit_m_s,
                    ..TrackParams::default()
                },
                camera,
                dt_s,
            ),
            params,
            last_down_m_s: 0.0,
        }
    }

    /// Forgets the flight (a new episode).
    pub fn reset(&mut self) {
        self.track.reset();
        self.feedforward.reset();
        self.last_down_m_s = 0.0;
    }

    /// This step's action in [-1, 1]^3 from this frame's LVS output and what PX4 says of the
    /// vehicle.
    pub fn act(&mut self, lvs: &LvsOutput, vehicle: &VehicleState) -> [f32; 3] {
        self.track.update(lvs, vehicle);
        self.feedforward.update(lvs, vehicle);
        let p = &self.params;
        let velocity_ne_m_s = vehicle.velocity_ned_m_s.xy();
        let estimate = self.track.estimate();
        let horizontal = estimate.map_or(Vector2::zeros(), |t| {
            let ahead_m = t.offset_ne_m + (t.target_velocity_ne_m_s - velocity_ne_m_s) * p.lead_s;
            t.target_velocity_ne_m_s + ahead_m * p.kp
        });
        let centred = |offset: Vector2<f64>, h: f64| {
            offset.norm() <= p.centred_radius_m + p.centred_per_m * h
        };
        let height_m = vehicle.height_m();
        let down_m_s = match (self.track.measured_ne_m(), height_m, estimate) {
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
            _ if lvs.frames_since_detection <= p.lost_after_frames => self.last_down_m_s,
            _ => {
                // Out of range counts as too high.
                let error_m = height_m.map_or(f64::INFINITY, |h| h - p.search_height_m);
                (error_m * 2.0).clamp(-p.search_speed_m_s, p.search_speed_m_s)
            }
        };
        self.last_down_m_s = down_m_s;
        self.actions.action_for_velocity_ned_m_s(
            [horizontal.x, horizontal.y, down_m_s],
            self.feedforward.velocity_ne_m_s().map(f64::from),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{UnitQuaternion, Vector3};
    use policy::ActionBase;

    /// The pixel coordinates below are for this 320x240, 120 deg camera.
    const CAMERA: Pinhole = Pinhole {
        width_px: 320,
        height_px: 240,
        fov_deg: 120.0,
    };

    fn controller() -> PidController {
        PidController::new(
            PidParams::default(),
            CAMERA,
            ActionMap::linear([2.0, 2.0, 1.0]),
            0.1,
        )
    }

    fn vehicle(velocity_north_m_s: f64, range_m: Option<f64>) -> VehicleState {
        VehicleState {
            attitude: UnitQuaternion::identity(),
            velocity_ned_m_s: Vector3::new(velocity_north_m_s, 0.0, 0.0),
            range_m,
        }
    }

    #[test]
    fn descends_when_centred_chases_when_off_and_searches_when_lost() {
        let mut pid = controller();
        let still = vehicle(0.0, Some(2.0));
        let centred = pid.act(&LvsOutput::found_at([159.5, 119.5]), &still);
        assert_eq!(centred, [0.0, 0.0, 0.6], "steady descent");
        pid.reset();
        // The marker ahead: fly forward, do not descend.
        let ahead = pid.act(&LvsOutput::found_at([159.5, 40.0]), &still);
        assert!(
            ahead[0] > 0.3 && ahead[1].abs() < 1e-6 && ahead[2] == 0.0,
            "{ahead:?}"
        );
        // Lost for one frame: the track predicts (the UAV is still, so the same offset), the
        // vertical command stays; then back to 2.5 m, and down when out of range.
        assert_eq!(pid.act(&LvsOutput::lost_for(1), &still), ahead);
        let searching = pid.act(&LvsOutput::lost_for(3), &still);
        assert!(
            (searching[0] - ahead[0]).abs() < 1e-6 && searching[2] < 0.0,
            "climbs from 2.0 to 2.5 m: {searching:?}"
        );
        assert!(
            pid.act(&LvsOutput::lost_for(4), &vehicle(0.0, None))[2] > 0.0,
            "out of range: descends"
        );
    }

    #[test]
    fn follows_the_ugv_velocity_and_commits_to_a_centred_descent_below_the_commit_height() {
        let mut pid = controller();
        // The marker stays centred under a UAV flying 0.5 m/s north: the UGV moves with it.
        let moving = vehicle(0.5, Some(2.0));
        let mut action = [0.0; 3];
        for _ in 0..60 {
            action = pid.act(&LvsOutput::found_at([159.5, 119.5]), &moving);
        }
        assert!(
            (action[0] - 0.25).abs() < 0.01 && action[1].abs() < 1e-6 && action[2] == 0.6,
            "0.5 m/s of a 2 m/s scale, descending: {action:?}"
        );
        // Lost 0.3 m above the plate while centred: the descent goes on at the UGV's velocity;
        // lost at 2 m, it climbs to search.
        let committed = pid.act(&LvsOutput::lost_for(5), &vehicle(0.5, Some(0.3)));
        assert!(
            (committed[0] - 0.25).abs() < 0.01 && committed[2] == 0.6,
            "{committed:?}"
        );
        let searching = pid.act(&LvsOutput::lost_for(6), &moving);
        assert!(searching[2] < 0.0, "{searching:?}");
    }

    #[test]
    fn follows_a_car_only_as_fast_as_its_ugv_speed_limit() {
        // The marker centred under a UAV flying 4 m/s north, a 5 m/s scale: the track sees a
        // UGV at 4 m/s, but the default bound believes only 1.5 m/s of it.
        let fly = |ugv_speed_limit_m_s: f64| {
            let params = PidParams {
                ugv_speed_limit_m_s,
                ..PidParams::default()
            };
            let mut pid =
                PidController::new(params, CAMERA, ActionMap::linear([5.0, 5.0, 1.0]), 0.1);
            let car = vehicle(4.0, Some(2.0));
            let mut action = [0.0; 3];
            for _ in 0..100 {
                action = pid.act(&LvsOutput::found_at([159.5, 119.5]), &car);
            }
            action[0] * 5.0
        };
        let (paper_m_s, car_m_s) = (fly(1.5), fly(5.0));
        assert!(paper_m_s < 2.5, "falls behind: {paper_m_s} m/s");
        assert!((car_m_s - 4.0).abs() < 0.05, "keeps up: {car_m_s} m/s");
    }

    #[test]
    fn commands_the_same_velocities_through_a_cubic_map_or_on_the_ugv_track() {
        let linear = ActionMap::linear([5.0, 5.0, 1.0]);
        let cubic = ActionMap {
            fine_scale_m_s: [2.0, 2.0, 1.0],
            ..linear
        };
        let on_track = ActionMap {
            base: ActionBase::UgvTrack,
            ..cubic
        };
        let car = vehicle(3.0, Some(2.0));
        let fly = |map: &ActionMap| {
            let params = PidParams {
                ugv_speed_limit_m_s: 5.0,
                ..PidParams::default()
            };
            let mut pid = PidController::new(params, CAMERA, *map, 0.1);
            // What the env or the companion adds to the actions, tracked on the same frames.
            let mut flown = Feedforward::new(map, CAMERA, 0.1);
            (0..40)
                .map(|i| {
                    let lvs = LvsOutput::found_at([100.0 + i as f32 * 2.0, 90.0]);
                    let action = pid.act(&lvs, &car);
                    flown.update(&lvs, &car);
                    map.velocity_ned_m_s(action, flown.velocity_ne_m_s())
                })
                .collect::<Vec<_>>()
        };
        let through_linear = fly(&linear);
        for other in [fly(&cubic), fly(&on_track)] {
            for (l, c) in through_linear.iter().zip(&other) {
                assert!(
                    l.iter().zip(c).all(|(l, c)| (l - c).abs() < 1e-4),
                    "{l:?} {c:?}"
                );
            }
        }
        assert!(
            through_linear.iter().any(|v| v[0] > 2.0),
            "faster than 2 m/s"
        );
    }
}
