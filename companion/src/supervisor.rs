//! The flight's configuration and its pure decision logic: every control period the
//! [`Supervisor`] takes what the companion knows (autopilot time, mode, landed state, position,
//! this period's detection and action) and says what to fly, or why to stop. No I/O, no clock:
//! time is the autopilot's, passed in, so the same inputs give the same decisions.

use serde::{Deserialize, Serialize};

use crate::link::{LinkConfig, Px4Mode};

/// What to do when the flight must be given back to the autopilot.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum AbortAction {
    /// AUTO.LAND where the vehicle is.
    Land,
    /// AUTO.RTL.
    Return,
}

impl AbortAction {
    pub fn mode(self) -> Px4Mode {
        match self {
            Self::Land => Px4Mode::Land,
            Self::Return => Px4Mode::Return,
        }
    }
}

/// PX4's velocity limits the setpoints stay within (PX4's names and defaults).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct VelocityLimits {
    /// MPC_XY_VEL_MAX: horizontal speed, m/s.
    pub mpc_xy_vel_max_m_s: f32,
    /// MPC_Z_VEL_MAX_UP: ascent speed, m/s.
    pub mpc_z_vel_max_up_m_s: f32,
    /// MPC_Z_VEL_MAX_DN: descent speed, m/s.
    pub mpc_z_vel_max_dn_m_s: f32,
}

impl Default for VelocityLimits {
    fn default() -> Self {
        Self {
            mpc_xy_vel_max_m_s: 12.0,
            mpc_z_vel_max_up_m_s: 3.0,
            mpc_z_vel_max_dn_m_s: 1.5,
        }
    }
}

impl VelocityLimits {
    /// The velocity (NED, m/s) scaled into the horizontal speed limit (direction kept) and the
    /// vertical limits (down positive).
    pub fn clamp(&self, v: [f32; 3]) -> [f32; 3] {
        let xy = v[0].hypot(v[1]);
        let k = if xy > self.mpc_xy_vel_max_m_s {
            self.mpc_xy_vel_max_m_s / xy
        } else {
            1.0
        };
        [
            v[0] * k,
            v[1] * k,
            v[2].clamp(-self.mpc_z_vel_max_up_m_s, self.mpc_z_vel_max_dn_m_s),
        ]
    }
}

/// Every threshold of a flight, with its default. Loadable from TOML (`--config`), each field
/// overridable by its flag; logged whole at start.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FlightConfig {
    /// Takeoff altitude above home, metres (the paper's 3.5 m: the UGV starts there).
    pub takeoff_alt_m: f32,
    /// The takeoff must reach the altitude within this long, seconds (autopilot time).
    pub takeoff_timeout_s: f64,
    /// After takeoff, the marker must be seen within this long, or the flight aborts, seconds.
    pub marker_search_timeout_s: f64,
    /// T1: marker unseen this long -> hold and climb to reacquire it, seconds. Shorter losses
    /// are flown on the LVS's reused last state, as in training.
    pub marker_lost_hold_s: f64,
    /// T2: marker unseen this long -> `abort_action`, seconds.
    pub marker_lost_abort_s: f64,
    /// Climb speed while reacquiring, m/s.
    pub reacquire_climb_m_s: f32,
    /// The reacquiring climb stops at this altitude above home, metres.
    pub reacquire_max_alt_m: f32,
    /// Altitude limit above home, metres: above it the flight aborts.
    pub max_altitude_m: f32,
    /// Horizontal distance limit from home, metres: beyond it the flight aborts.
    pub max_distance_m: f32,
    /// The landing must be done within this long of the switch to OFFBOARD, seconds.
    pub max_flight_s: f64,
    /// What aborts (marker lost, limits, time) hand over to.
    pub abort_action: AbortAction,
    /// Final descent: once the rangefinder reads this close, metres (the gear stands 0.1 m
    /// under it), the policy is done (training ends an episode at the touch) and the
    /// companion descends at `final_descent_m_s` with the last horizontal command until PX4's
    /// land detector says ON_GROUND; the marker is too close to see and is not waited for.
    pub final_descent_range_m: f32,
    /// Descent speed of the final descent, m/s.
    pub final_descent_m_s: f32,
    /// A policy action beyond +-(1 + this) is out of contract (the actor ends in tanh).
    pub action_tolerance: f32,
    /// Preflight: frames must arrive at least at this fraction of the control rate.
    pub min_frame_rate_fraction: f64,
    /// Preflight: frames are counted over this long, seconds (autopilot time).
    pub preflight_frames_s: f64,
    /// How long to wait for the autopilot's first heartbeat, seconds (wall clock).
    pub heartbeat_wait_s: f64,
    /// After touchdown, the disarm must show in the heartbeat within this long, seconds.
    pub disarm_timeout_s: f64,
    /// Dry run: how long to run the pipeline, seconds (autopilot time; a replay ends earlier at
    /// its last image).
    pub dry_run_s: f64,
    /// Preflight asks the autopilot to stream the rangefinder (DISTANCE_SENSOR) and the
    /// velocity (LOCAL_POSITION_NED) at this rate, Hz; 0 keeps the autopilot's rates. The
    /// observation reads the newest of each at every frame, and training reads them fresh: at
    /// PX4's onboard defaults (10 and 30 Hz) they are up to 100 and 33 ms old.
    pub telemetry_rate_hz: f64,
    pub limits: VelocityLimits,
    pub link: LinkConfig,
}

impl Default for FlightConfig {
    fn default() -> Self {
        Self {
            takeoff_alt_m: 3.5,
            takeoff_timeout_s: 30.0,
            marker_search_timeout_s: 20.0,
            marker_lost_hold_s: 2.0,
            marker_lost_abort_s: 10.0,
            reacquire_climb_m_s: 0.5,
            reacquire_max_alt_m: 5.0,
            max_altitude_m: 8.0,
            max_distance_m: 60.0,
            max_flight_s: 90.0,
            abort_action: AbortAction::Land,
            final_descent_range_m: 0.2,
            final_descent_m_s: 0.5,
            action_tolerance: 1e-3,
            min_frame_rate_fraction: 0.9,
            preflight_frames_s: 2.0,
            heartbeat_wait_s: 10.0,
            disarm_timeout_s: 10.0,
            dry_run_s: 10.0,
            telemetry_rate_hz: 50.0,
            limits: VelocityLimits::default(),
            link: LinkConfig::default(),
        }
    }
}

impl FlightConfig {
    /// Checks the values a user can get wrong; one line saying which.
    pub fn validate(&self) -> Result<(), String> {
        let positive = [
            ("takeoff_alt_m", f64::from(self.takeoff_alt_m)),
            ("takeoff_timeout_s", self.takeoff_timeout_s),
            ("marker_search_timeout_s", self.marker_search_timeout_s),
            ("marker_lost_hold_s", self.marker_lost_hold_s),
            ("marker_lost_abort_s", self.marker_lost_abort_s),
            ("max_altitude_m", f64::from(self.max_altitude_m)),
            ("max_distance_m", f64::from(self.max_distance_m)),
            ("max_flight_s", self.max_flight_s),
            (
                "final_descent_range_m",
                f64::from(self.final_descent_range_m),
            ),
            ("final_descent_m_s", f64::from(self.final_descent_m_s)),
            ("preflight_frames_s", self.preflight_frames_s),
            ("heartbeat_wait_s", self.heartbeat_wait_s),
            ("dry_run_s", self.dry_run_s),
            ("link.autopilot_timeout_s", self.link.autopilot_timeout_s),
            ("link.command_timeout_s", self.link.command_timeout_s),
        ];
        for (name, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return Err(format!("{name} must be a positive number, not {v}"));
            }
        }
        if self.marker_lost_abort_s < self.marker_lost_hold_s {
            return Err("marker_lost_abort_s must not be shorter than marker_lost_hold_s".into());
        }
        if self.takeoff_alt_m >= self.max_altitude_m
            || self.reacquire_max_alt_m > self.max_altitude_m
        {
            return Err(
                "takeoff_alt_m and reacquire_max_alt_m must stay below max_altitude_m".into(),
            );
        }
        if !(self.telemetry_rate_hz.is_finite() && self.telemetry_rate_hz >= 0.0) {
            return Err(format!(
                "telemetry_rate_hz must be 0 (the autopilot's rates) or a positive number, not {}",
                self.telemetry_rate_hz
            ));
        }
        if !(0.0..=1.0).contains(&self.min_frame_rate_fraction) {
            return Err("min_frame_rate_fraction must be within 0..=1".into());
        }
        Ok(())
    }
}

/// Once per control period of the camera's clock: which frames the policy sees. A frame is due
/// when its timestamp reaches the next period's start, so at 10 Hz on a 30 Hz stream every
/// third frame is taken (the newest available, if one was missed), as training steps.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Cadence {
    period_us: u64,
    next_due_us: Option<u64>,
}

impl Cadence {
    /// Frames this close before their period's start count as due (rounding of frame times).
    pub const TOLERANCE_US: u64 = 1_000;

    pub fn new(rate_hz: f64) -> Self {
        Self {
            period_us: (1e6 / rate_hz).round().max(1.0) as u64,
            next_due_us: None,
        }
    }

    /// Whether the frame of `timestamp_us` is due; if so the next period starts after it.
    pub fn due(&mut self, timestamp_us: u64) -> bool {
        match self.next_due_us {
            Some(next) if timestamp_us + Self::TOLERANCE_US < next => {
                // Frames after a taken one are at most a period before `next`: further back, the
                // sender restarted its clock, and the cadence starts afresh.
                if next - timestamp_us > 2 * self.period_us {
                    self.next_due_us = Some(timestamp_us + self.period_us);
                    return true;
                }
                false
            }
            Some(mut next) => {
                while next <= timestamp_us + Self::TOLERANCE_US {
                    next += self.period_us;
                }
                self.next_due_us = Some(next);
                true
            }
            None => {
                self.next_due_us = Some(timestamp_us + self.period_us);
                true
            }
        }
    }
}

/// Why the companion stops flying.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Stop {
    /// Touchdown: the autopilot reports ON_GROUND.
    Landed,
    /// A ground station (or the pilot) switched the mode away from OFFBOARD.
    Yielded,
    /// The marker was unseen for T2.
    MarkerLost,
    AltitudeLimit,
    DistanceLimit,
    /// Non-finite or beyond the action range.
    BadAction,
    /// Not landed within `max_flight_s`.
    FlightTimeout,
}

/// What to fly this period.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Decision {
    /// The policy's velocity, within the limits.
    Policy {
        velocity_ned_m_s: [f32; 3],
    },
    /// Hold position and climb to reacquire the marker.
    Reacquire {
        velocity_ned_m_s: [f32; 3],
    },
    /// Just above the surface: descend onto it with the last horizontal command.
    FinalDescent {
        velocity_ned_m_s: [f32; 3],
    },
    Stop(Stop),
}

/// What the supervisor knows in one period.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Inputs {
    /// Autopilot time, seconds.
    pub t_s: f64,
    pub mode: Px4Mode,
    pub on_ground: bool,
    /// Altitude above home, metres (-z of LOCAL_POSITION_NED).
    pub altitude_m: f32,
    /// Horizontal distance from home, metres.
    pub distance_m: f32,
    /// The downward rangefinder's distance, metres; None out of range or not yet heard.
    pub range_m: Option<f32>,
    /// Whether a frame was processed this period and found the marker; None: no frame.
    pub detected: Option<bool>,
    /// The policy's output for this period's frame; None: no frame this period.
    pub action: Option<PolicyOutput>,
}

/// One period's policy output, or Err when the policy failed.
pub type PolicyOutput = Result<PolicyAction, ()>;

/// What the policy asked for in one period.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PolicyAction {
    /// The velocity scaled from the action, NED, m/s.
    pub velocity_ned_m_s: [f32; 3],
    /// The action as the policy gave it (in [-1, 1] per axis when it behaves).
    pub action: [f32; 3],
}

/// The decisions of one OFFBOARD flight.
#[derive(Debug, Clone)]
pub struct Supervisor {
    config: FlightConfig,
    started_s: f64,
    last_seen_s: f64,
    /// The last velocity the policy asked for: flown until the next frame.
    policy_velocity: [f32; 3],
    reacquiring: bool,
    was_in_air: bool,
}

impl Supervisor {
    /// Starts at autopilot time `t_s`, right after a detection (OFFBOARD starts on the marker).
    pub fn new(config: FlightConfig, t_s: f64) -> Self {
        Self {
            config,
            started_s: t_s,
            last_seen_s: t_s,
            policy_velocity: [0.0; 3],
            reacquiring: false,
            was_in_air: false,
        }
    }

    /// Seconds since the marker was last seen.
    pub fn marker_unseen_s(&self, t_s: f64) -> f64 {
        t_s - self.last_seen_s
    }

    pub fn is_reacquiring(&self) -> bool {
        self.reacquiring
    }

    /// One period's decision.
    pub fn decide(&mut self, i: &Inputs) -> Decision {
        let c = &self.config;
        if !i.on_ground {
            self.was_in_air = true;
        }
        if i.on_ground && self.was_in_air {
            return Decision::Stop(Stop::Landed);
        }
        if i.mode != Px4Mode::Offboard {
            return Decision::Stop(Stop::Yielded);
        }
        if i.altitude_m > c.max_altitude_m {
            return Decision::Stop(Stop::AltitudeLimit);
        }
        if i.distance_m > c.max_distance_m {
            return Decision::Stop(Stop::DistanceLimit);
        }
        if i.t_s - self.started_s > c.max_flight_s {
            return Decision::Stop(Stop::FlightTimeout);
        }
        if i.detected == Some(true) {
            self.last_seen_s = i.t_s;
            if self.reacquiring {
                tracing::info!(t_s = i.t_s, "marker reacquired: the policy flies again");
            }
            self.reacquiring = false;
        }
        let unseen_s = self.marker_unseen_s(i.t_s);
        if unseen_s > c.marker_lost_abort_s {
            return Decision::Stop(Stop::MarkerLost);
        }
        if i.range_m.is_some_and(|r| r <= c.final_descent_range_m) {
            let [north, east, _] = self.policy_velocity;
            return Decision::FinalDescent {
                velocity_ned_m_s: c.limits.clamp([north, east, c.final_descent_m_s]),
            };
        }
        if let Some(action) = i.action {
            let Ok(PolicyAction {
                velocity_ned_m_s: velocity,
                action: raw,
            }) = action
            else {
                return Decision::Stop(Stop::BadAction);
            };
            let limit = 1.0 + c.action_tolerance;
            let bad = raw.iter().chain(&velocity).any(|v| !v.is_finite())
                || raw.iter().any(|a| a.abs() > limit);
            if bad {
                return Decision::Stop(Stop::BadAction);
            }
            self.policy_velocity = c.limits.clamp(velocity);
        }
        if unseen_s > c.marker_lost_hold_s {
            if !self.reacquiring {
                tracing::warn!(unseen_s, "marker lost: holding and climbing to reacquire");
            }
            self.reacquiring = true;
            let climb = if i.altitude_m < c.reacquire_max_alt_m {
                -c.reacquire_climb_m_s
            } else {
                0.0
            };
            return Decision::Reacquire {
                velocity_ned_m_s: c.limits.clamp([0.0, 0.0, climb]),
            };
        }
        Decision::Policy {
            velocity_ned_m_s: self.policy_velocity,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn output(velocity_ned_m_s: [f32; 3], action: [f32; 3]) -> PolicyOutput {
        Ok(PolicyAction {
            velocity_ned_m_s,
            action,
        })
    }

    fn inputs(t_s: f64) -> Inputs {
        Inputs {
            t_s,
            mode: Px4Mode::Offboard,
            on_ground: false,
            altitude_m: 3.5,
            distance_m: 1.0,
            range_m: Some(3.0),
            detected: Some(true),
            action: Some(output([0.5, 0.0, 0.2], [0.1, 0.0, 0.2])),
        }
    }

    #[test]
    fn the_defaults_are_valid_and_bad_values_are_named() {
        FlightConfig::default().validate().unwrap();
        let c = FlightConfig {
            marker_lost_hold_s: f64::NAN,
            ..FlightConfig::default()
        };
        assert!(c.validate().unwrap_err().contains("marker_lost_hold_s"));
        let c = FlightConfig {
            marker_lost_abort_s: 1.0,
            ..FlightConfig::default()
        };
        assert!(c.validate().unwrap_err().contains("marker_lost_abort_s"));
        let text = toml::to_string(&FlightConfig::default()).unwrap();
        assert_eq!(
            toml::from_str::<FlightConfig>(&text).unwrap(),
            FlightConfig::default()
        );
        assert!(
            toml::from_str::<FlightConfig>("takeoff_alt = 3").is_err(),
            "unknown keys are refused"
        );
    }

    #[test]
    fn velocities_stay_within_px4s_limits() {
        let l = VelocityLimits::default();
        assert_eq!(l.clamp([1.0, 2.0, 0.5]), [1.0, 2.0, 0.5]);
        let v = l.clamp([30.0, 40.0, 9.0]);
        assert!((v[0].hypot(v[1]) - 12.0).abs() < 1e-5 && (v[1] / v[0] - 4.0 / 3.0).abs() < 1e-5);
        assert_eq!(v[2], 1.5);
        assert_eq!(l.clamp([0.0, 0.0, -9.0])[2], -3.0);
    }

    #[test]
    fn the_policy_flies_while_the_marker_is_seen_and_short_losses_keep_its_velocity() {
        let mut s = Supervisor::new(FlightConfig::default(), 10.0);
        assert_eq!(
            s.decide(&inputs(10.1)),
            Decision::Policy {
                velocity_ned_m_s: [0.5, 0.0, 0.2]
            }
        );
        // Lost for less than T1: the policy's velocity of the reused state flies on.
        let lost = Inputs {
            detected: Some(false),
            action: Some(output([0.4, 0.1, 0.2], [0.0; 3])),
            ..inputs(11.0)
        };
        assert_eq!(
            s.decide(&lost),
            Decision::Policy {
                velocity_ned_m_s: [0.4, 0.1, 0.2]
            }
        );
        // No frame this period: the last velocity stays.
        let no_frame = Inputs {
            detected: None,
            action: None,
            ..inputs(11.5)
        };
        assert_eq!(
            s.decide(&no_frame),
            Decision::Policy {
                velocity_ned_m_s: [0.4, 0.1, 0.2]
            }
        );
    }

    #[test]
    fn marker_lost_holds_and_climbs_after_t1_resumes_on_reacquisition_and_aborts_after_t2() {
        let c = FlightConfig::default();
        let mut s = Supervisor::new(c.clone(), 0.0);
        let lost = |t_s, altitude_m| Inputs {
            detected: None,
            action: None,
            altitude_m,
            ..inputs(t_s)
        };
        assert!(matches!(s.decide(&lost(1.0, 3.5)), Decision::Policy { .. }));
        assert_eq!(
            s.decide(&lost(2.5, 3.5)),
            Decision::Reacquire {
                velocity_ned_m_s: [0.0, 0.0, -0.5]
            }
        );
        assert!(s.is_reacquiring());
        assert_eq!(
            s.decide(&lost(5.0, 5.2)),
            Decision::Reacquire {
                velocity_ned_m_s: [0.0; 3]
            },
            "stops climbing"
        );
        assert!(
            matches!(s.decide(&inputs(6.0)), Decision::Policy { .. }),
            "reacquired"
        );
        assert!(!s.is_reacquiring());
        assert!(matches!(
            s.decide(&lost(15.9, 4.0)),
            Decision::Reacquire { .. }
        ));
        assert_eq!(s.decide(&lost(16.1, 4.0)), Decision::Stop(Stop::MarkerLost));
    }

    #[test]
    fn just_above_the_plate_the_final_descent_replaces_the_policy_and_the_marker_lost_hold() {
        let c = FlightConfig::default();
        let mut s = Supervisor::new(c.clone(), 0.0);
        assert_eq!(
            s.decide(&inputs(0.1)),
            Decision::Policy {
                velocity_ned_m_s: [0.5, 0.0, 0.2]
            }
        );
        // 0.15 m over the plate, the marker unseen for 3 s (too close): no climb, no policy.
        let low = Inputs {
            range_m: Some(0.15),
            detected: Some(false),
            action: Some(output([0.0, 0.0, -1.0], [0.0, 0.0, -1.0])),
            ..inputs(3.0)
        };
        assert_eq!(
            s.decide(&low),
            Decision::FinalDescent {
                velocity_ned_m_s: [0.5, 0.0, 0.5]
            }
        );
        // Out of range is no final descent; touchdown still stops the flight.
        let high = Inputs {
            range_m: None,
            ..inputs(3.1)
        };
        assert!(matches!(s.decide(&high), Decision::Policy { .. }));
        let down = Inputs {
            on_ground: true,
            ..low
        };
        assert_eq!(s.decide(&down), Decision::Stop(Stop::Landed));
    }

    #[test]
    fn bad_actions_limits_mode_changes_time_and_touchdown_stop_the_flight() {
        let c = FlightConfig::default();
        let stop = |i: Inputs| Supervisor::new(c.clone(), 0.0).decide(&i);
        for raw in [
            [f32::NAN, 0.0, 0.0],
            [0.0, 1.01, 0.0],
            [0.0, 0.0, f32::INFINITY],
        ] {
            let i = Inputs {
                action: Some(output([0.0; 3], raw)),
                ..inputs(1.0)
            };
            assert_eq!(stop(i), Decision::Stop(Stop::BadAction), "{raw:?}");
        }
        let failed = Inputs {
            action: Some(Err(())),
            ..inputs(1.0)
        };
        assert_eq!(stop(failed), Decision::Stop(Stop::BadAction));
        let hold = Inputs {
            mode: Px4Mode::Hold,
            ..inputs(1.0)
        };
        assert_eq!(stop(hold), Decision::Stop(Stop::Yielded));
        let high = Inputs {
            altitude_m: 8.5,
            ..inputs(1.0)
        };
        assert_eq!(stop(high), Decision::Stop(Stop::AltitudeLimit));
        let far = Inputs {
            distance_m: 61.0,
            ..inputs(1.0)
        };
        assert_eq!(stop(far), Decision::Stop(Stop::DistanceLimit));
        assert_eq!(stop(inputs(91.0)), Decision::Stop(Stop::FlightTimeout));
        // Touchdown counts only after being in the air.
        let mut s = Supervisor::new(c.clone(), 0.0);
        let ground = Inputs {
            on_ground: true,
            ..inputs(1.0)
        };
        assert!(matches!(s.decide(&ground), Decision::Policy { .. }));
        assert!(matches!(s.decide(&inputs(1.1)), Decision::Policy { .. }));
        assert_eq!(
            s.decide(&Inputs { t_s: 1.2, ..ground }),
            Decision::Stop(Stop::Landed)
        );
    }

    #[test]
    fn the_cadence_takes_one_frame_per_control_period() {
        let mut c = Cadence::new(10.0);
        // A 30 Hz stream rendered at the first 4 ms physics step at or after each due time.
        let taken: Vec<u64> = (0..31u64)
            .map(|k| (k * 1_000_000 / 30).div_ceil(4_000) * 4_000)
            .filter(|&t| c.due(t))
            .collect();
        assert_eq!(taken.len(), 11, "{taken:?}");
        assert!(
            taken
                .windows(2)
                .all(|w| w[1] - w[0] >= 96_000 && w[1] - w[0] <= 104_000),
            "{taken:?}"
        );
        // A missed due frame: the next one is taken, and the grid holds.
        let mut c = Cadence::new(10.0);
        assert!(c.due(0));
        assert!(!c.due(33_000));
        assert!(c.due(133_000));
        assert!(!c.due(166_000));
        assert!(c.due(200_000));
        // A sender restart (time jumps back) starts afresh.
        assert!(c.due(5_000));
    }

    #[test]
    fn any_inputs_give_velocities_within_the_limits() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let tight = FlightConfig {
            limits: VelocityLimits {
                mpc_xy_vel_max_m_s: 0.8,
                mpc_z_vel_max_up_m_s: 0.3,
                mpc_z_vel_max_dn_m_s: 0.2,
            },
            final_descent_m_s: 2.0,
            reacquire_climb_m_s: 2.0,
            ..FlightConfig::default()
        };
        let mut checked = [0usize; 3];
        for config in [FlightConfig::default(), tight] {
            let l = config.limits;
            for flight in 0..50 {
                let mut s = Supervisor::new(config.clone(), 0.0);
                for k in 0..100 {
                    let mut v = || rng.random_range(-40.0f32..40.0);
                    let velocity = [v(), v(), v()];
                    let raw = [0; 3].map(|_| rng.random_range(-1.0f32..1.0));
                    let i = Inputs {
                        t_s: f64::from(k) * 0.1 + f64::from(flight),
                        altitude_m: rng.random_range(0.0..8.0),
                        range_m: rng.random_bool(0.8).then(|| rng.random_range(0.0..6.0)),
                        detected: [None, Some(false), Some(true)][rng.random_range(0..3)],
                        action: rng.random_bool(0.9).then_some(output(velocity, raw)),
                        ..inputs(0.0)
                    };
                    let (kind, [n, e, d]) = match s.decide(&i) {
                        Decision::Policy {
                            velocity_ned_m_s: v,
                        } => (0, v),
                        Decision::Reacquire {
                            velocity_ned_m_s: v,
                        } => (1, v),
                        Decision::FinalDescent {
                            velocity_ned_m_s: v,
                        } => (2, v),
                        Decision::Stop(_) => break,
                    };
                    checked[kind] += 1;
                    assert!([n, e, d].iter().all(|x| x.is_finite()), "{n} {e} {d}");
                    assert!(n.hypot(e) <= l.mpc_xy_vel_max_m_s * (1.0 + 1e-6), "{n} {e}");
                    assert!(
                        (-l.mpc_z_vel_max_up_m_s..=l.mpc_z_vel_max_dn_m_s).contains(&d),
                        "{d}"
                    );
                }
            }
        }
        assert!(
            checked.iter().all(|&n| n > 10),
            "every kind of decision met: {checked:?}"
        );
    }
}
