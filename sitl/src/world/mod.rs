//! The simulated world: an Iris-like quadrotor flown by a PX4-like cascaded controller, a
//! Husky-like UGV with the landing marker on its top plate, wind, ground and plate contact, and
//! the episode judge. Pure: time comes in as `dt_s`, randomness from the seed; no I/O, no clock.
//!
//! Shaped like rapier: state (`UavState`, `UgvState`), parameters (`IntegrationParameters`,
//! `QuadParams`, `ControlParams`), and one stepping pipeline (`World::step`).

pub mod control;
pub mod quad;
pub mod scenario;
pub mod ugv;
pub mod wind;

use std::collections::VecDeque;

use nalgebra::{UnitQuaternion, Vector2, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

use control::{yaw_rad, MulticopterControl};
use quad::QuadModel;
use ugv::UgvDriver;
use wind::Wind;

pub use control::{ControlParams, TrajectorySetpoint};
pub use quad::QuadParams;
pub use scenario::{EpisodeSpec, Range, Scenario, ScenarioError};
pub use ugv::{UgvParams, UgvState};
pub use wind::WindParams;

/// Everything about the simulated hardware that is not the task. `Default` is an Iris on PX4's
/// default gains, a Husky, and a perfect state estimate.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct WorldParams {
    /// Physics step.
    pub integration: IntegrationParameters,
    /// The quadrotor.
    pub quad: QuadParams,
    /// The controller's gains and limits (also changeable during the episode).
    pub control: ControlParams,
    /// The ground vehicle.
    pub ugv: UgvParams,
    /// Noise on the state estimate.
    pub estimate_noise: EstimateNoise,
}

/// Gaussian noise on the state estimate the controller flies on and telemetry reports, like an
/// EKF output, drawn afresh every physics step. Zero by default; a negative or non-finite
/// standard deviation counts as zero.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EstimateNoise {
    /// Standard deviation of the position estimate error per axis, metres.
    pub position_std_m: f64,
    /// Standard deviation of the velocity estimate error per axis, m/s.
    pub velocity_std_m_s: f64,
}

/// How the world is integrated.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IntegrationParameters {
    /// Physics and inner-loop control step, seconds (250 Hz by default).
    pub dt_s: f64,
}

impl Default for IntegrationParameters {
    fn default() -> Self {
        Self { dt_s: 1.0 / 250.0 }
    }
}

/// The quadrotor's true state. Body frame FRD, world frame local NED with origin at home.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct UavState {
    /// Centre of mass, local NED, m.
    pub position_ned_m: Vector3<f64>,
    /// Velocity of the centre of mass, local NED, m/s.
    pub velocity_ned_m_s: Vector3<f64>,
    /// Rotation from body FRD to NED.
    pub attitude: UnitQuaternion<f64>,
    /// Body rates about the FRD axes, rad/s.
    pub angular_velocity_frd_rad_s: Vector3<f64>,
    /// Linear acceleration in NED (not specific force), from the last step.
    pub acceleration_ned_m_s2: Vector3<f64>,
    /// Collective thrust command, normalised to [0, 1] of the maximum.
    pub thrust_normalized: f64,
}

/// What the UAV's landing gear is touching.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Contact {
    /// Touching nothing.
    Airborne,
    /// Resting on the ground.
    Ground,
    /// On the UGV's top plate, riding with it.
    Plate,
}

/// How an episode ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Outcome {
    /// Landed on the marker.
    Success,
    /// Anything else.
    Failure,
}

/// Why an episode ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum EndReason {
    /// Touched down on the plate within the success radius of the marker centre.
    LandedOnMarker,
    /// Touched down on the plate, but farther than the success radius from the marker centre.
    LandedOffMarker,
    /// Touched the ground (not the plate) after the UGV started.
    LandedOnGround,
    /// Tilt beyond the loss-of-control limit, or a non-finite state (quarantined).
    LossOfControl,
    /// Left the arena (horizontal radius or ceiling).
    LeftArena,
    /// No touchdown within the episode's time limit after the UGV started.
    Timeout,
}

/// The end of an episode, as scored.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EpisodeEnd {
    /// Success or failure.
    pub outcome: Outcome,
    /// Why the episode ended.
    pub reason: EndReason,
    /// Horizontal distance from the UAV to the marker centre at touchdown (NaN without one).
    pub landing_distance_m: f64,
    /// Simulation time of the end, seconds since the world was created.
    pub t_s: f64,
}

/// The UGV starts once the UAV is within this distance below the start altitude, m: a position
/// setpoint at the start altitude is approached only asymptotically.
pub const UGV_START_ALTITUDE_TOLERANCE_M: f64 = 0.1;

/// Tilt beyond which the UAV is judged out of control, deg. The controller never asks for more
/// than MPC_TILTMAX_AIR (45 deg); 70 deg is an upset it is unlikely to recover from near a UGV.
pub const LOSS_OF_CONTROL_TILT_DEG: f64 = 70.0;

/// Shortest distance the downward rangefinder reports, m.
pub const RANGEFINDER_MIN_M: f64 = 0.08;

/// Longest distance the downward rangefinder reports, m.
pub const RANGEFINDER_MAX_M: f64 = 15.0;

/// ChaCha streams of the world's random consumers: one seed, independent sequences.
const UGV_STREAM: u64 = 1;
const WIND_STREAM: u64 = 2;
const ESTIMATE_STREAM: u64 = 3;

fn rng_stream(seed: u64, stream: u64) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(stream);
    rng
}

/// What holds the UAV up, with what it needs to stay put.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Support {
    Airborne,
    /// Friction holds the UAV where and as it touched down.
    Ground {
        anchor_ned_m: Vector2<f64>,
        yaw_rad: f64,
    },
    /// Attached to the plate: position and heading fixed in the UGV's frame.
    Plate {
        offset_body_m: Vector2<f64>,
        yaw_offset_rad: f64,
    },
}

/// The whole simulated world for one episode.
#[derive(Clone)]
pub struct World {
    spec: EpisodeSpec,
    params: WorldParams,
    quad: QuadModel,
    control: MulticopterControl,
    uav: UavState,
    estimate: UavState,
    motor_thrust_n: [f64; 4],
    support: Support,
    ugv: UgvState,
    ugv_driver: UgvDriver,
    wind: Wind,
    estimate_rng: ChaCha8Rng,
    steps: u64,
    pending_s: f64,
    ugv_start_step: Option<u64>,
    end: Option<EpisodeEnd>,
    quarantined: bool,
    /// Setpoints given but not yet in effect (`setpoint_delay_s`), each with the physics step
    /// it takes effect at, oldest first.
    delayed: VecDeque<(u64, TrajectorySetpoint)>,
    /// The setpoint in effect under a delay (None: none has taken effect yet).
    in_effect: Option<TrajectorySetpoint>,
}

impl World {
    /// A new episode: the UAV disarmed on the ground at home, the UGV parked at its start pose.
    /// The same `spec` and `seed` give the same episode, bit for bit.
    pub fn new(spec: &EpisodeSpec, params: &WorldParams, seed: u64) -> World {
        let uav = UavState {
            position_ned_m: Vector3::new(0.0, 0.0, -params.quad.gear_height_m),
            velocity_ned_m_s: Vector3::zeros(),
            attitude: UnitQuaternion::identity(),
            angular_velocity_frd_rad_s: Vector3::zeros(),
            acceleration_ned_m_s2: Vector3::zeros(),
            thrust_normalized: 0.0,
        };
        let mut params = params.clone();
        if let Some(top_m_s) = spec.ugv_top_speed_m_s {
            params.ugv.max_speed_m_s = top_m_s;
        }
        let mut world = World {
            spec: spec.clone(),
            quad: QuadModel::new(&params.quad, params.integration.dt_s),
            params,
            control: MulticopterControl::default(),
            uav,
            estimate: uav,
            motor_thrust_n: [0.0; 4],
            support: Support::Ground {
                anchor_ned_m: Vector2::zeros(),
                yaw_rad: 0.0,
            },
            ugv: UgvState::parked(
                spec.ugv_start_north_m,
                spec.ugv_start_east_m,
                spec.ugv_start_heading_rad,
            ),
            ugv_driver: UgvDriver::new(spec, rng_stream(seed, UGV_STREAM)),
            wind: Wind::new(&spec.wind, rng_stream(seed, WIND_STREAM)),
            estimate_rng: rng_stream(seed, ESTIMATE_STREAM),
            steps: 0,
            pending_s: 0.0,
            ugv_start_step: None,
            end: None,
            quarantined: false,
            delayed: VecDeque::new(),
            in_effect: None,
        };
        world.estimate = world.estimated();
        world
    }

    /// Advances the world by `dt_s` (rounded to whole physics steps). While `armed` is false the
    /// motors are off. The controller flies `setpoint` (PX4 trajectory_setpoint semantics: NaN
    /// fields are unused). Physics goes on after the episode has been judged (the autopilot still
    /// lands and disarms); only the judge stops. A non-finite state is quarantined: the UAV freezes
    /// and the episode ends with `LossOfControl`.
    ///
    /// The rounding carries over: steps of 0.01 s at 250 Hz alternate 2 and 3 physics steps.
    ///
    /// With the spec's `setpoint_delay_s`, `setpoint` takes effect that much later (rounded to
    /// whole physics steps); until the first one does, the controller flies the newest.
    pub fn step(&mut self, setpoint: &TrajectorySetpoint, armed: bool, dt_s: f64) {
        let physics_dt_s = self.params.integration.dt_s;
        if !(dt_s.is_finite() && dt_s > 0.0 && physics_dt_s > 0.0) {
            return;
        }
        self.pending_s += dt_s;
        let steps = (self.pending_s / physics_dt_s + 0.5).floor();
        self.pending_s -= steps * physics_dt_s;
        let delay_steps = (self.spec.setpoint_delay_s / physics_dt_s).round() as u64;
        if delay_steps > 0 {
            self.delayed
                .push_back((self.steps + delay_steps, *setpoint));
        }
        for _ in 0..steps as u64 {
            while let Some(&(due, next)) = self.delayed.front() {
                if due > self.steps {
                    break;
                }
                self.in_effect = Some(next);
                self.delayed.pop_front();
            }
            let flown = if delay_steps > 0 {
                self.in_effect.unwrap_or(*setpoint)
            } else {
                *setpoint
            };
            self.physics_step(&flown, armed, physics_dt_s);
        }
    }

    /// The pipeline of one physics step: wind -> controller on the estimate -> allocation and
    /// motors -> rigid body -> UGV -> contact (against the UGV's new pose) -> judge.
    fn physics_step(&mut self, setpoint: &TrajectorySetpoint, armed: bool, dt_s: f64) {
        self.wind.step(dt_s);
        let before = self.uav;
        if !self.quarantined {
            let commands = if armed {
                let setpoint = self.with_wind(setpoint);
                let actuators =
                    self.control
                        .update(&self.params.control, &self.estimate, &setpoint, dt_s);
                self.uav.thrust_normalized = actuators.thrust_normalized;
                self.quad
                    .allocate(actuators.thrust_normalized, &actuators.torque_normalized)
            } else {
                self.control.reset();
                self.uav.thrust_normalized = 0.0;
                [0.0; 4]
            };
            self.quad.update_motors(&mut self.motor_thrust_n, &commands);
            self.quad.integrate(
                &mut self.uav,
                &self.motor_thrust_n,
                &self.wind.air_velocity_ned_m_s(),
                dt_s,
            );
        }
        if self.ugv_start_step.is_some() {
            self.ugv_driver.step(&mut self.ugv, &self.params.ugv, dt_s);
        }
        let touchdown = if self.quarantined {
            None
        } else {
            self.resolve_contact(&before, dt_s)
        };
        self.steps += 1;
        if !is_finite(&self.uav) {
            self.quarantine(&before);
        }
        if self.ugv_start_step.is_none()
            && -self.uav.position_ned_m.z
                >= self.spec.ugv_start_altitude_m - UGV_START_ALTITUDE_TOLERANCE_M
        {
            self.ugv_start_step = Some(self.steps);
        }
        self.judge(touchdown);
        self.estimate = self.estimated();
    }

    /// The setpoint with the wind's offset added to its horizontal velocity; a horizontal axis
    /// flown on position alone gets the offset as its velocity feed-forward.
    fn with_wind(&self, setpoint: &TrajectorySetpoint) -> TrajectorySetpoint {
        let offset = self.wind.command_offset_ned_m_s();
        let mut setpoint = *setpoint;
        for axis in 0..2 {
            if setpoint.velocity_ned_m_s[axis].is_finite() {
                setpoint.velocity_ned_m_s[axis] += offset[axis];
            } else if setpoint.position_ned_m[axis].is_finite() {
                setpoint.velocity_ned_m_s[axis] = offset[axis];
            }
        }
        setpoint
    }

    /// Ground and plate contact after the integration; returns the surface of a new touchdown.
    /// The plate is only landed on from above: a UAV below its top passes beside or under it.
    fn resolve_contact(&mut self, before: &UavState, dt_s: f64) -> Option<Contact> {
        let gear_m = self.params.quad.gear_height_m;
        let plate_top_z_m = -self.params.ugv.plate_height_m;
        let gear_z_m = self.uav.position_ned_m.z + gear_m;
        let crossed_plate_top =
            before.position_ned_m.z + gear_m < plate_top_z_m && gear_z_m >= plate_top_z_m;
        let (support, touchdown) = match self.support {
            Support::Plate { .. } if gear_z_m >= plate_top_z_m => (self.support, None),
            _ if crossed_plate_top
                && self
                    .ugv
                    .footprint_contains(&self.params.ugv, &self.uav.position_ned_m) =>
            {
                let offset_body_m = self.ugv.to_body_xy_m(&self.uav.position_ned_m);
                let yaw_offset_rad = yaw_rad(&self.uav.attitude) - self.ugv.heading_rad;
                (
                    Support::Plate {
                        offset_body_m,
                        yaw_offset_rad,
                    },
                    Some(Contact::Plate),
                )
            }
            Support::Ground { .. } if gear_z_m >= 0.0 => (self.support, None),
            _ if gear_z_m >= 0.0 => {
                let anchor_ned_m = self.uav.position_ned_m.xy();
                (
                    Support::Ground {
                        anchor_ned_m,
                        yaw_rad: yaw_rad(&self.uav.attitude),
                    },
                    Some(Contact::Ground),
                )
            }
            _ => (Support::Airborne, None),
        };
        self.support = support;
        match support {
            Support::Airborne => {}
            Support::Ground {
                anchor_ned_m,
                yaw_rad,
            } => {
                let position = Vector3::new(anchor_ned_m.x, anchor_ned_m.y, -gear_m);
                self.rest(position, Vector3::zeros(), yaw_rad, 0.0, before, dt_s);
            }
            Support::Plate {
                offset_body_m,
                yaw_offset_rad,
            } => {
                let position =
                    self.ugv
                        .point_ned_m(offset_body_m.x, offset_body_m.y, plate_top_z_m - gear_m);
                let velocity = self.ugv.velocity_ned_m_s();
                let yaw = self.ugv.heading_rad + yaw_offset_rad;
                self.rest(
                    position,
                    velocity,
                    yaw,
                    self.ugv.turn_rate_rad_s,
                    before,
                    dt_s,
                );
            }
        }
        touchdown
    }

    /// Puts the UAV level on a surface, moving with it.
    fn rest(
        &mut self,
        position_ned_m: Vector3<f64>,
        velocity_ned_m_s: Vector3<f64>,
        yaw_rad: f64,
        yaw_rate_rad_s: f64,
        before: &UavState,
        dt_s: f64,
    ) {
        self.uav.position_ned_m = position_ned_m;
        self.uav.velocity_ned_m_s = velocity_ned_m_s;
        self.uav.acceleration_ned_m_s2 = (velocity_ned_m_s - before.velocity_ned_m_s) / dt_s;
        self.uav.attitude = UnitQuaternion::from_euler_angles(0.0, 0.0, yaw_rad);
        self.uav.angular_velocity_frd_rad_s = Vector3::new(0.0, 0.0, yaw_rate_rad_s);
    }

    /// Freezes the UAV at its last finite state, for good, and ends the episode.
    fn quarantine(&mut self, last_finite: &UavState) {
        self.uav = UavState {
            velocity_ned_m_s: Vector3::zeros(),
            angular_velocity_frd_rad_s: Vector3::zeros(),
            acceleration_ned_m_s2: Vector3::zeros(),
            thrust_normalized: 0.0,
            ..*last_finite
        };
        self.motor_thrust_n = [0.0; 4];
        self.quarantined = true;
        if self.end.is_none() {
            self.end = Some(self.failure(EndReason::LossOfControl, f64::NAN));
        }
    }

    fn failure(&self, reason: EndReason, landing_distance_m: f64) -> EpisodeEnd {
        EpisodeEnd {
            outcome: Outcome::Failure,
            reason,
            landing_distance_m,
            t_s: self.t_s(),
        }
    }

    /// Scores the step, once: upset, arena, then (after the UGV started) touchdown and time.
    fn judge(&mut self, touchdown: Option<Contact>) {
        if self.end.is_some() {
            return;
        }
        let position = &self.uav.position_ned_m;
        let cos_tilt = (self.uav.attitude * Vector3::z()).z;
        let end = if cos_tilt < LOSS_OF_CONTROL_TILT_DEG.to_radians().cos() {
            Some(self.failure(EndReason::LossOfControl, f64::NAN))
        } else if position.xy().norm() > self.spec.arena_radius_m
            || -position.z > self.spec.ceiling_m
        {
            Some(self.failure(EndReason::LeftArena, f64::NAN))
        } else if let Some(start_step) = self.ugv_start_step {
            let since_start_s = (self.steps - start_step) as f64 * self.params.integration.dt_s;
            match touchdown {
                Some(surface) => {
                    let distance_m = (self.marker_position_ned_m().xy() - position.xy()).norm();
                    let on_marker = distance_m <= self.spec.success_radius_m;
                    Some(match (surface, on_marker) {
                        (Contact::Plate, true) => EpisodeEnd {
                            outcome: Outcome::Success,
                            reason: EndReason::LandedOnMarker,
                            landing_distance_m: distance_m,
                            t_s: self.t_s(),
                        },
                        (Contact::Plate, false) => {
                            self.failure(EndReason::LandedOffMarker, distance_m)
                        }
                        _ => self.failure(EndReason::LandedOnGround, distance_m),
                    })
                }
                None if since_start_s >= self.spec.time_limit_s => {
                    Some(self.failure(EndReason::Timeout, f64::NAN))
                }
                None => None,
            }
        } else {
            None
        };
        self.end = end;
    }

    /// The true state plus the configured Gaussian noise on position and velocity.
    fn estimated(&mut self) -> UavState {
        let noise = self.params.estimate_noise;
        let mut estimate = self.uav;
        let rng = &mut self.estimate_rng;
        let mut gaussian = || Vector3::from_fn(|_, _| rng.sample::<f64, _>(StandardNormal));
        if noise.position_std_m.is_finite() && noise.position_std_m > 0.0 {
            estimate.position_ned_m += gaussian() * noise.position_std_m;
        }
        if noise.velocity_std_m_s.is_finite() && noise.velocity_std_m_s > 0.0 {
            estimate.velocity_ned_m_s += gaussian() * noise.velocity_std_m_s;
        }
        estimate
    }

    /// The episode.
    pub fn spec(&self) -> &EpisodeSpec {
        &self.spec
    }

    /// Simulation time, seconds since the world was created.
    pub fn t_s(&self) -> f64 {
        self.steps as f64 * self.params.integration.dt_s
    }

    /// The UAV's true state.
    pub fn uav(&self) -> &UavState {
        &self.uav
    }

    /// The state estimate the autopilot would report (true state plus the configured noise).
    pub fn uav_estimate(&self) -> &UavState {
        &self.estimate
    }

    /// The UGV's state.
    pub fn ugv(&self) -> &UgvState {
        &self.ugv
    }

    /// The UGV's geometry and limits.
    pub fn ugv_params(&self) -> &UgvParams {
        &self.params.ugv
    }

    /// What the landing gear touches.
    pub fn contact(&self) -> Contact {
        match self.support {
            Support::Airborne => Contact::Airborne,
            Support::Ground { .. } => Contact::Ground,
            Support::Plate { .. } => Contact::Plate,
        }
    }

    /// Marker centre on the top plate, NED metres.
    pub fn marker_position_ned_m(&self) -> Vector3<f64> {
        self.ugv.marker_ned_m(&self.params.ugv)
    }

    /// Downward rangefinder reading along the body's down axis to the ground or the UGV's plate,
    /// metres, or None beyond its range. The sensor sits at the centre of mass (so it reads the
    /// gear height, 0.1 m, when landed) and sees only the tops of surfaces.
    pub fn rangefinder_m(&self) -> Option<f64> {
        let origin = &self.uav.position_ned_m;
        let down = self.uav.attitude * Vector3::z();
        if down.z <= 0.0 {
            return None;
        }
        let to_ground_m = -origin.z / down.z;
        let plate_top_z_m = -self.params.ugv.plate_height_m;
        let to_plate_m = (plate_top_z_m - origin.z) / down.z;
        let hits_plate = to_plate_m >= 0.0
            && self
                .ugv
                .footprint_contains(&self.params.ugv, &(origin + down * to_plate_m));
        let range_m = if hits_plate { to_plate_m } else { to_ground_m };
        (RANGEFINDER_MIN_M..=RANGEFINDER_MAX_M)
            .contains(&range_m)
            .then_some(range_m)
    }

    /// The wind velocity offset currently added to the UAV's velocity commands, NED m/s.
    pub fn wind_ned_m_s(&self) -> Vector3<f64> {
        self.wind.command_offset_ned_m_s()
    }

    /// Set once the UAV first reached the UGV start altitude, or [`World::start_ugv`] was
    /// called; the UGV drives from then on.
    pub fn ugv_started(&self) -> bool {
        self.ugv_start_step.is_some()
    }

    /// Starts the UGV now, if the UAV has not reached the start altitude yet: the landing
    /// begins (sitl: the autopilot flies OFFBOARD), as it begins in training once the UGV
    /// starts.
    pub fn start_ugv(&mut self) {
        self.ugv_start_step.get_or_insert(self.steps);
    }

    /// The episode's end, once judged.
    pub fn episode_end(&self) -> Option<EpisodeEnd> {
        self.end
    }

    /// The controller's gains and limits.
    pub fn control_params(&self) -> &ControlParams {
        &self.params.control
    }

    /// Parameters change at run time (PX4 params such as MPC_XY_VEL_MAX).
    pub fn control_params_mut(&mut self) -> &mut ControlParams {
        &mut self.params.control
    }
}

fn is_finite(state: &UavState) -> bool {
    let vectors = [
        &state.position_ned_m,
        &state.velocity_ned_m_s,
        &state.angular_velocity_frd_rad_s,
        &state.acceleration_ned_m_s2,
    ];
    vectors.iter().all(|v| v.iter().all(|x| x.is_finite()))
        && state.attitude.coords.iter().all(|x| x.is_finite())
        && state.thrust_normalized.is_finite()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The autopilot shell's setpoint period in these tests, s (a 50 Hz offboard stream).
    const CONTROL_DT_S: f64 = 0.02;

    fn spec(scenario: &str, seed: u64) -> EpisodeSpec {
        Scenario::by_name(scenario).expect("built-in").sample(seed)
    }

    fn world(scenario: &str, seed: u64) -> World {
        World::new(&spec(scenario, seed), &WorldParams::default(), seed)
    }

    fn fly(world: &mut World, setpoint: &TrajectorySetpoint, seconds: f64) {
        for _ in 0..(seconds / CONTROL_DT_S).round() as usize {
            world.step(setpoint, true, CONTROL_DT_S);
        }
    }

    /// Climbs over home on a position setpoint until the UGV starts.
    fn take_off(world: &mut World) {
        let above_home = TrajectorySetpoint::hold_position(Vector3::new(0.0, 0.0, -3.6), 0.0);
        while !world.ugv_started() {
            assert!(world.t_s() < 15.0, "never reached the start altitude");
            world.step(&above_home, true, CONTROL_DT_S);
        }
    }

    /// The velocity command of a cheating lander (tests only): it sees the true UGV, flies over
    /// the point (`aim_forward_m`, `aim_right_m`) of the plate and descends once within 0.2 m.
    fn chase_command(world: &World, aim_forward_m: f64, aim_right_m: f64) -> TrajectorySetpoint {
        let ugv = world.ugv();
        let aim = ugv.point_ned_m(aim_forward_m, aim_right_m, 0.0);
        let error = aim.xy() - world.uav().position_ned_m.xy();
        let horizontal = ugv.velocity_ned_m_s().xy() + error * 1.5;
        let down = if error.norm() < 0.2 { 0.8 } else { 0.0 };
        TrajectorySetpoint::velocity(Vector3::new(horizontal.x, horizontal.y, down), f64::NAN)
    }

    fn chase_and_land(world: &mut World, aim_forward_m: f64, aim_right_m: f64) -> EpisodeEnd {
        loop {
            if let Some(end) = world.episode_end() {
                return end;
            }
            assert!(world.t_s() < 120.0, "no end");
            let command = chase_command(world, aim_forward_m, aim_right_m);
            world.step(&command, true, CONTROL_DT_S);
        }
    }

    #[test]
    fn starts_disarmed_on_the_ground_at_home_and_stays() {
        let mut world = world("a", 1);
        let start = *world.uav();
        assert_eq!(start.position_ned_m, Vector3::new(0.0, 0.0, -0.1));
        assert_eq!(world.contact(), Contact::Ground);
        for _ in 0..500 {
            world.step(
                &TrajectorySetpoint::hold_position(Vector3::new(0.0, 0.0, -5.0), 0.0),
                false,
                CONTROL_DT_S,
            );
        }
        assert_eq!(world.uav().position_ned_m, start.position_ned_m);
        assert_eq!(world.uav().velocity_ned_m_s, Vector3::zeros());
        assert_eq!(world.contact(), Contact::Ground);
        assert!(!world.ugv_started() && world.episode_end().is_none());
        assert_eq!(world.ugv().position_ned_m, Vector3::new(1.5, 0.0, 0.0));
    }

    #[test]
    fn the_ugv_starts_when_the_uav_reaches_the_start_altitude() {
        let mut world = world("a", 2);
        take_off(&mut world);
        let altitude_m = -world.uav().position_ned_m.z;
        assert!((3.4..3.5).contains(&altitude_m), "{altitude_m}");
        // Started within the last control step: at most that long spinning up at 1 m/s^2.
        assert!(world.ugv().speed_m_s <= CONTROL_DT_S * 1.0 + 1e-12);
        fly(
            &mut world,
            &TrajectorySetpoint::hold_position(Vector3::new(0.0, 0.0, -3.6), 0.0),
            2.0,
        );
        assert_eq!(world.ugv().speed_m_s, 0.6);
        // Holding position: no drift, no episode end yet.
        assert!((world.uav().position_ned_m - Vector3::new(0.0, 0.0, -3.6)).norm() < 0.1);
        assert!(world.episode_end().is_none());
    }

    #[test]
    fn a_landing_begun_below_the_start_altitude_starts_the_ugv_and_is_judged() {
        let mut world = world("a", 2);
        let climb = TrajectorySetpoint::hold_position(Vector3::new(0.0, 0.0, -3.6), 0.0);
        while -world.uav().position_ned_m.z < 3.0 {
            world.step(&climb, true, CONTROL_DT_S);
        }
        assert!(!world.ugv_started());
        world.start_ugv();
        let descend = TrajectorySetpoint::velocity(Vector3::new(0.0, 0.0, 1.0), f64::NAN);
        fly(&mut world, &descend, 1.0);
        assert!(world.ugv().speed_m_s > 0.5, "the UGV drives");
        fly(&mut world, &descend, 4.0);
        let end = world.episode_end().expect("the touchdown is judged");
        assert_eq!(end.reason, EndReason::LandedOnGround);
    }

    #[test]
    fn disarmed_in_the_air_it_falls_at_g() {
        let mut world = world("a", 3);
        take_off(&mut world);
        fly(
            &mut world,
            &TrajectorySetpoint::hold_position(Vector3::new(0.0, 0.0, -3.6), 0.0),
            3.0,
        );
        // Motors stop within a few time constants; then gravity less a little drag.
        for _ in 0..5 {
            world.step(&TrajectorySetpoint::UNUSED, false, CONTROL_DT_S);
        }
        let acceleration = world.uav().acceleration_ned_m_s2.z;
        assert!(
            acceleration > 0.97 * quad::GRAVITY_M_S2 && acceleration <= quad::GRAVITY_M_S2,
            "{acceleration}"
        );
        assert_eq!(world.uav().thrust_normalized, 0.0);
    }

    #[test]
    fn lands_on_the_ground_and_stays() {
        let mut world = world("a", 4);
        take_off(&mut world);
        let descend = TrajectorySetpoint::velocity(Vector3::new(0.0, 0.0, 1.0), 0.0);
        while world.episode_end().is_none() {
            world.step(&descend, true, CONTROL_DT_S);
        }
        let end = world.episode_end().expect("judged");
        assert_eq!(
            (end.outcome, end.reason),
            (Outcome::Failure, EndReason::LandedOnGround)
        );
        assert_eq!(world.contact(), Contact::Ground);
        let touchdown = *world.uav();
        fly(&mut world, &descend, 3.0);
        assert_eq!(world.uav().position_ned_m, touchdown.position_ned_m);
        assert_eq!(world.uav().position_ned_m.z, -0.1);
        assert_eq!(world.uav().velocity_ned_m_s, Vector3::zeros());
        assert_eq!(world.episode_end(), Some(end), "judged once");
    }

    #[test]
    fn lands_on_the_moving_plate_in_scenario_a_and_rides_with_it() {
        let mut world = world("a", 5);
        take_off(&mut world);
        let end = chase_and_land(&mut world, 0.0, 0.0);
        assert_eq!(
            (end.outcome, end.reason),
            (Outcome::Success, EndReason::LandedOnMarker)
        );
        assert!(end.landing_distance_m < 0.3, "{}", end.landing_distance_m);
        assert_eq!(world.contact(), Contact::Plate);
        let offset = world.ugv().to_body_xy_m(&world.uav().position_ned_m);
        // Pushing down on the plate: it rides along, level, with the UGV's velocity.
        fly(
            &mut world,
            &TrajectorySetpoint::velocity(Vector3::new(0.0, 0.0, 0.5), f64::NAN),
            3.0,
        );
        assert_eq!(world.contact(), Contact::Plate);
        assert!((world.ugv().to_body_xy_m(&world.uav().position_ned_m) - offset).norm() < 1e-9);
        assert!((world.uav().velocity_ned_m_s - world.ugv().velocity_ned_m_s()).norm() < 1e-12);
        assert!((world.uav().position_ned_m.z - (-0.4 - 0.1)).abs() < 1e-12);
        assert_eq!(
            world.rangefinder_m().map(|r| (r * 1e9).round() / 1e9),
            Some(0.1)
        );
    }

    #[test]
    fn climbs_off_the_plate_with_thrust() {
        let mut world = world("a", 6);
        take_off(&mut world);
        chase_and_land(&mut world, 0.0, 0.0);
        fly(
            &mut world,
            &TrajectorySetpoint::velocity(Vector3::new(0.6, 0.0, -1.0), f64::NAN),
            2.0,
        );
        assert_eq!(world.contact(), Contact::Airborne);
        assert!(-world.uav().position_ned_m.z > 1.5);
    }

    #[test]
    fn lands_in_scenario_b_despite_curve_acceleration_and_wind() {
        for seed in [7, 8] {
            let mut world = world("b", seed);
            take_off(&mut world);
            let end = chase_and_land(&mut world, 0.0, 0.0);
            assert_eq!(
                (end.outcome, end.reason),
                (Outcome::Success, EndReason::LandedOnMarker),
                "seed {seed}"
            );
            assert!(world.ugv().heading_rad != 0.0, "the UGV curved");
        }
    }

    #[test]
    fn a_setpoint_delay_shifts_the_response_by_the_delay() {
        // From a hover, a step to 1 m/s north: with a 100 ms delay nothing moves for the first
        // 25 physics steps (100 ms), and the response then trails the undelayed one.
        let trace = |delay_s: f64| {
            let spec = EpisodeSpec {
                setpoint_delay_s: delay_s,
                ..spec("a", 3)
            };
            let mut world = World::new(&spec, &WorldParams::default(), 3);
            take_off(&mut world);
            let north = TrajectorySetpoint::velocity(Vector3::new(1.0, 0.0, 0.0), 0.0);
            let hover = TrajectorySetpoint::velocity(Vector3::zeros(), 0.0);
            fly(&mut world, &hover, 1.0);
            let start_s = world.t_s();
            let mut trace = Vec::new();
            while world.t_s() < start_s + 1.0 {
                world.step(&north, true, 0.004);
                trace.push(world.uav().velocity_ned_m_s.x);
            }
            trace
        };
        let (now, late) = (trace(0.0), trace(0.1));
        assert!(now[100] > 0.2, "the step is flown: {}", now[100]);
        assert!(
            late[..24].iter().all(|v| v.abs() < 0.01),
            "{:?}",
            &late[..24]
        );
        assert!(now[25] - late[25] > 0.01, "{} vs {}", now[25], late[25]);
    }

    #[test]
    fn the_ugv_drives_at_a_scenario_top_speed_above_the_huskys() {
        let top_speed = |ugv_top_speed_m_s| {
            let spec = EpisodeSpec {
                ugv_speed_m_s: 4.0,
                ugv_speed_max_m_s: 4.5,
                ugv_top_speed_m_s,
                ..spec("a", 4)
            };
            let mut world = World::new(&spec, &WorldParams::default(), 4);
            take_off(&mut world);
            let hover = TrajectorySetpoint::hold_position(Vector3::new(0.0, 0.0, -3.6), 0.0);
            fly(&mut world, &hover, 8.0);
            world.ugv().velocity_ned_m_s().norm()
        };
        assert!((top_speed(None) - 1.0).abs() < 1e-6, "{}", top_speed(None));
        assert!(
            (top_speed(Some(4.5)) - 4.0).abs() < 1e-3,
            "{}",
            top_speed(Some(4.5))
        );
    }

    #[test]
    fn a_touchdown_far_from_the_marker_is_off_marker() {
        let params = WorldParams {
            ugv: UgvParams {
                marker_forward_m: 0.4,
                ..UgvParams::default()
            },
            ..WorldParams::default()
        };
        let spec = EpisodeSpec {
            success_radius_m: 0.3,
            ..spec("a", 9)
        };
        let mut world = World::new(&spec, &params, 9);
        take_off(&mut world);
        let end = chase_and_land(&mut world, -0.4, 0.0);
        assert_eq!(
            (end.outcome, end.reason),
            (Outcome::Failure, EndReason::LandedOffMarker)
        );
        assert!(
            (end.landing_distance_m - 0.8).abs() < 0.2,
            "{}",
            end.landing_distance_m
        );
        assert_eq!(world.contact(), Contact::Plate);
    }

    #[test]
    fn hovering_past_the_time_limit_times_out() {
        let spec = EpisodeSpec {
            time_limit_s: 3.0,
            ..spec("a", 10)
        };
        let mut world = World::new(&spec, &WorldParams::default(), 10);
        take_off(&mut world);
        let started_s = world.t_s();
        fly(
            &mut world,
            &TrajectorySetpoint::hold_position(Vector3::new(0.0, 0.0, -3.6), 0.0),
            5.0,
        );
        let end = world.episode_end().expect("judged");
        assert_eq!(
            (end.outcome, end.reason),
            (Outcome::Failure, EndReason::Timeout)
        );
        // The UGV started during the last take-off control step.
        let limit_after_s = end.t_s - started_s;
        assert!(
            limit_after_s <= 3.0 + 1e-9 && limit_after_s > 3.0 - CONTROL_DT_S,
            "{limit_after_s}"
        );
        assert!(end.landing_distance_m.is_nan());
    }

    #[test]
    fn leaving_the_arena_sideways_or_upward_ends_the_episode() {
        let sideways = TrajectorySetpoint::velocity(Vector3::new(3.0, 0.0, 0.0), 0.0);
        let upward = TrajectorySetpoint::velocity(Vector3::new(0.0, 0.0, -3.0), 0.0);
        for setpoint in [sideways, upward] {
            let spec = EpisodeSpec {
                arena_radius_m: 4.0,
                ceiling_m: 6.0,
                ..spec("a", 11)
            };
            let mut world = World::new(&spec, &WorldParams::default(), 11);
            take_off(&mut world);
            fly(&mut world, &setpoint, 4.0);
            let end = world.episode_end().expect("judged");
            assert_eq!(
                (end.outcome, end.reason),
                (Outcome::Failure, EndReason::LeftArena)
            );
        }
    }

    #[test]
    fn an_upset_beyond_the_tilt_limit_is_loss_of_control() {
        let mut world = world("a", 12);
        take_off(&mut world);
        world.uav.attitude = UnitQuaternion::from_euler_angles(80f64.to_radians(), 0.0, 0.0);
        world.step(
            &TrajectorySetpoint::hold_position(Vector3::new(0.0, 0.0, -3.6), 0.0),
            true,
            CONTROL_DT_S,
        );
        let end = world.episode_end().expect("judged");
        assert_eq!(
            (end.outcome, end.reason),
            (Outcome::Failure, EndReason::LossOfControl)
        );
    }

    #[test]
    fn a_non_finite_state_is_quarantined() {
        let mut world = world("b", 13);
        take_off(&mut world);
        // A NaN gain set at run time (e.g. over PARAM_SET) poisons the torque.
        world.control_params_mut().rollrate_p = f64::NAN;
        fly(
            &mut world,
            &TrajectorySetpoint::hold_position(Vector3::new(0.0, 0.0, -3.6), 0.0),
            1.0,
        );
        let end = world.episode_end().expect("judged");
        assert_eq!(
            (end.outcome, end.reason),
            (Outcome::Failure, EndReason::LossOfControl)
        );
        let frozen = *world.uav();
        assert!(is_finite(&frozen) && is_finite(world.uav_estimate()));
        fly(&mut world, &TrajectorySetpoint::UNUSED, 1.0);
        assert_eq!(*world.uav(), frozen);
        assert!(world.ugv().speed_m_s > 0.0, "the rest of the world goes on");
        assert!(world.rangefinder_m().is_some());
    }

    #[test]
    fn absurd_setpoints_never_spread_nan() {
        let mut world = world("frontier", 14);
        take_off(&mut world);
        let huge = 1e300;
        let setpoints = [
            TrajectorySetpoint::hold_position(Vector3::new(huge, -huge, huge), huge),
            TrajectorySetpoint::velocity(
                Vector3::new(f64::INFINITY, f64::NAN, f64::NEG_INFINITY),
                f64::INFINITY,
            ),
            TrajectorySetpoint {
                acceleration_ned_m_s2: Vector3::new(huge, huge, -huge),
                ..TrajectorySetpoint::UNUSED
            },
            TrajectorySetpoint {
                yaw_rate_rad_s: huge,
                ..TrajectorySetpoint::velocity(Vector3::new(-huge, huge, 0.0), f64::NAN)
            },
            TrajectorySetpoint::UNUSED,
        ];
        for setpoint in setpoints.iter().cycle().take(100) {
            world.step(setpoint, true, 0.1);
            assert!(is_finite(world.uav()), "{setpoint:?} -> {:?}", world.uav());
        }
        assert_ne!(
            world.episode_end().map(|e| e.reason),
            Some(EndReason::LossOfControl)
        );
    }

    /// Takes off and chases in scenario b with estimate noise, recording every physics step.
    fn record(seed: u64) -> Vec<(UavState, UavState, UgvState, Vector3<f64>, Contact)> {
        let params = WorldParams {
            estimate_noise: EstimateNoise {
                position_std_m: 0.02,
                velocity_std_m_s: 0.05,
            },
            ..WorldParams::default()
        };
        let mut world = World::new(&spec("b", seed), &params, seed);
        let mut trace = Vec::new();
        for _ in 0..(30.0 / CONTROL_DT_S) as usize {
            let setpoint = if world.ugv_started() {
                chase_command(&world, 0.0, 0.0)
            } else {
                TrajectorySetpoint::hold_position(Vector3::new(0.0, 0.0, -3.6), 0.0)
            };
            for _ in 0..5 {
                world.step(&setpoint, true, CONTROL_DT_S / 5.0);
                trace.push((
                    *world.uav(),
                    *world.uav_estimate(),
                    *world.ugv(),
                    world.wind_ned_m_s(),
                    world.contact(),
                ));
            }
        }
        trace
    }

    #[test]
    fn the_same_seed_gives_the_same_trajectory_bit_for_bit() {
        let first = record(21);
        let second = record(21);
        assert_eq!(first.len(), second.len());
        for (step, (a, b)) in first.iter().zip(&second).enumerate() {
            assert!(a == b, "diverged at physics step {step}");
        }
        assert_ne!(record(22), first);
    }

    #[test]
    fn estimate_noise_is_applied_and_bounded() {
        let params = WorldParams {
            estimate_noise: EstimateNoise {
                position_std_m: 0.1,
                velocity_std_m_s: 0.0,
            },
            ..WorldParams::default()
        };
        let world = World::new(&spec("a", 23), &params, 23);
        let error = world.uav_estimate().position_ned_m - world.uav().position_ned_m;
        assert!(error.norm() > 0.0 && error.norm() < 1.0);
        assert_eq!(
            world.uav_estimate().velocity_ned_m_s,
            world.uav().velocity_ned_m_s
        );
        let nonsense = WorldParams {
            estimate_noise: EstimateNoise {
                position_std_m: f64::NAN,
                velocity_std_m_s: -1.0,
            },
            ..WorldParams::default()
        };
        let world = World::new(&spec("a", 23), &nonsense, 23);
        assert_eq!(world.uav_estimate(), world.uav());
    }

    #[test]
    fn rangefinder_sees_the_ground_and_the_plate_along_the_body_axis() {
        let mut world = world("a", 24);
        assert!((world.rangefinder_m().expect("in range") - 0.1).abs() < 1e-12);
        world.uav.position_ned_m = Vector3::new(0.0, 0.0, -3.0);
        assert!((world.rangefinder_m().expect("in range") - 3.0).abs() < 1e-12);
        world.uav.attitude = UnitQuaternion::from_euler_angles(0.0, -30f64.to_radians(), 0.0);
        let tilted = world.rangefinder_m().expect("in range");
        assert!((tilted - 3.0 / 30f64.to_radians().cos()).abs() < 1e-12);
        world.uav.attitude = UnitQuaternion::identity();
        world.uav.position_ned_m = Vector3::new(1.5, 0.2, -3.0);
        assert!((world.rangefinder_m().expect("in range") - 2.6).abs() < 1e-12);
        world.uav.position_ned_m = Vector3::new(0.0, 0.0, -20.0);
        assert_eq!(world.rangefinder_m(), None);
    }

    #[test]
    fn steps_round_to_whole_physics_steps_and_ignore_bad_durations() {
        let mut world = world("a", 25);
        for _ in 0..100 {
            world.step(&TrajectorySetpoint::UNUSED, false, 0.01);
        }
        assert!((world.t_s() - 1.0).abs() < 1e-12, "{}", world.t_s());
        for bad in [0.0, -1.0, f64::NAN, f64::INFINITY] {
            world.step(&TrajectorySetpoint::UNUSED, false, bad);
        }
        assert!((world.t_s() - 1.0).abs() < 1e-12);
    }

    #[test]
    fn scenario_b_wind_offsets_the_commands_within_0_2_m_s() {
        let mut world = world("b", 26);
        let mut strongest: f64 = 0.0;
        for _ in 0..500 {
            world.step(&TrajectorySetpoint::UNUSED, false, CONTROL_DT_S);
            let wind = world.wind_ned_m_s();
            assert_eq!(wind.z, 0.0);
            strongest = strongest.max(wind.norm());
        }
        assert!(strongest > 0.05 && strongest <= 0.2 + 1e-12, "{strongest}");
        assert_eq!(world.wind_ned_m_s(), world.wind.command_offset_ned_m_s());
    }
}
