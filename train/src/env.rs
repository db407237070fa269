//! The reinforcement-learning environment, in process (no sockets): the `sitl` world with its
//! PX4-like controller, the simulated downward camera and the Landing Vision System, stepped at
//! the control rate the companion flies.
//!
//! An episode is the paper's (section 4.1): the UAV takes off from home as PX4's AUTO.TAKEOFF
//! flies it (the real `sitl` autopilot, MPC_TKO_SPEED ramp) to `takeoff_altitude_m`; the UGV
//! starts when the UAV reaches it (as in `sitl`, within 0.1 m); from then on every step renders
//! one frame, runs the LVS on it, builds the observation of the layout, and flies the action as
//! a local-NED velocity setpoint (what OFFBOARD flies from SET_POSITION_TARGET_LOCAL_NED) for
//! one control period. The world judges the end (`sitl::world::World::episode_end`): touchdown
//! on the plate within the success radius is a success; touchdown elsewhere, loss of control,
//! leaving the arena or `max_episode_s` after the UGV started are failures.
//!
//! Same spec, seed and actions give the same observations and rewards, bit for bit.

use std::collections::BTreeMap;
use std::sync::Arc;

use crate::file_param::FileParam;
use image::GrayImage;
use lvs::layout::{ObservationLayout, Observer};
use lvs::lens::{Calibration, CalibrationError, Rectifier};
use lvs::state::{StateParams, STATE_LEN};
use lvs::track::VehicleState;
use lvs::{DetectorParams, LandingVisionSystem, LvsOutput, MarkerTemplate};
use nalgebra::Vector3;
use policy::{ActionBase, ActionMap, Contract, Feedforward};
use serde::{Deserialize, Serialize};
use sitl::autopilot::{Autopilot, VehicleView};
use sitl::camera::{Camera, CameraError, CameraParams, Scene};
use sitl::params::Params;
use sitl::world::{
    EpisodeEnd, EpisodeSpec, Outcome, Scenario, TrajectorySetpoint, World, WorldParams,
};

/// Side of the marker image the camera draws and the LVS template is built from, pixels (the
/// shipped `models/marker.png`, 1 mm per pixel).
const MARKER_IMAGE_PX: u32 = 600;

/// Longest take-off, simulated seconds: far more than the MPC_TKO_SPEED ramp needs to any
/// altitude below the ceiling; a guard against a take-off that never completes.
const MAX_TAKEOFF_S: f64 = 60.0;

/// The reward of eqs. 5-6.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct RewardParams {
    /// Reward of the step that ends in a success (default 100, eq. 5).
    pub success: f32,
    /// Reward of the step that ends in a failure, the timeout included (default -100, eq. 5).
    pub failure: f32,
    /// Subtracted from r_c on every other step, so that hovering never pays (default 2, eq. 5).
    pub step_penalty: f32,
    /// r_c (eq. 6) counts the cells of the 3x3 state whose value exceeds this (default 0: every
    /// cell the marker's highlighted box covers any part of).
    pub rc_cell_threshold: f32,
    /// Progress reward per metre (default 0: eqs. 5-6 as written). Added to every step's
    /// reward: this much times the decrease, in that step, of the true distance between the
    /// UAV and the marker (drone racing's progress reward; with gamma near 1, potential-based
    /// shaping, Ng et al. 1999). It reads the simulator's true state, so it exists in training
    /// only; the policy never sees it.
    pub progress_per_m: f32,
    /// Horizontal progress reward per metre (default 0: eqs. 5-6 as written): as
    /// `progress_per_m`, for the decrease of the true horizontal distance between the UAV and
    /// the marker. It pays for closing in on the UGV before the descent pays: with the 3-D
    /// distance alone, dropping straight down is most of the progress there is to be had.
    pub horizontal_progress_per_m: f32,
    /// Subtracted from every step's reward: this much times the squared change of the action
    /// since the previous step (default 0: eqs. 5-6 as written). A jittery policy swings the
    /// airframe, and with it the camera, from step to step, so that the LVS loses the marker.
    pub action_change_penalty: f32,
    /// Subtracted from the reward of the step that touches down (on the plate or the ground):
    /// this much times the horizontal distance between the UAV and the marker's centre then
    /// (default 0: eqs. 5-6 as written, whose success reward pays a landing 0.7 m off the
    /// centre as much as one on it).
    pub touchdown_distance_per_m: f32,
}

impl Default for RewardParams {
    fn default() -> Self {
        Self {
            success: 100.0,
            failure: -100.0,
            step_penalty: 2.0,
            rc_cell_threshold: 0.0,
            progress_per_m: 0.0,
            horizontal_progress_per_m: 0.0,
            action_change_penalty: 0.0,
            touchdown_distance_per_m: 0.0,
        }
    }
}

impl RewardParams {
    /// r_c of eq. 6, in [0, 1]: the share of the 9 state cells above `rc_cell_threshold`, when
    /// the LVS found the marker in this frame; 0 when it did not. The state itself keeps the
    /// last detection while the marker is lost (lost-target reuse), but the reward does not pay
    /// for a marker the UAV no longer sees: losing track costs the full step penalty (paper,
    /// section 4.1). Near the marker its box covers every cell (r_c = 1); from 3.5 m, centred,
    /// it covers one to four.
    pub fn r_c(&self, lvs: &LvsOutput) -> f32 {
        if lvs.frames_since_detection != 0 {
            return 0.0;
        }
        let above = lvs
            .state
            .iter()
            .filter(|&&v| v > self.rc_cell_threshold)
            .count();
        above as f32 / STATE_LEN as f32
    }

    /// The reward of a step: eq. 5 with `end` the episode's end if this step ended it, less
    /// the touchdown's distance term.
    pub fn reward(&self, lvs: &LvsOutput, end: Option<&EpisodeEnd>) -> f32 {
        let Some(end) = end else {
            return self.r_c(lvs) - self.step_penalty;
        };
        let outcome = match end.outcome {
            Outcome::Success => self.success,
            Outcome::Failure => self.failure,
        };
        // NaN: the episode did not end in a touchdown.
        let touchdown_m = end.landing_distance_m;
        if touchdown_m.is_finite() {
            outcome - self.touchdown_distance_per_m * touchdown_m as f32
        } else {
            outcome
        }
    }
}

/// Everything about the environment, with documented defaults.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct EnvParams {
    /// Steps per simulated second (default 10). The companion processes one camera frame per
    /// control step and streams one velocity setpoint per frame: 10 Hz is five times PX4's
    /// 2 Hz offboard minimum, gives the LVS 100 ms per frame on the companion computer (an
    /// acquisition costs 20-50 ms, tracking under 1 ms), and makes the 4-frame ghosting trail
    /// span 0.4 s, in which the UGV (0.2-1 m/s) moves visibly. One frame is rendered per step.
    pub control_rate_hz: f64,
    /// The downward camera (default: `sitl`'s, 320x240, 120 deg). Its `rate_hz` is not used:
    /// the env renders one frame per control step.
    pub camera: CameraParams,
    /// What the policy sees (default `lvs9`, the paper's 9 values).
    #[serde(with = "by_name")]
    pub layout: ObservationLayout,
    /// Velocity of a full-scale action (+-1) per axis (N, E, D), m/s (default [2, 2, 1]: within
    /// PX4's MPC_XY_VEL_MAX of 12 and MPC_Z_VEL_MAX_DN of 1.5; the UGV's top speed is 1 m/s).
    pub action_scale_m_s: [f32; 3],
    /// Velocity per unit action near zero per axis (N, E, D), m/s (default none: the linear
    /// map, `action_scale_m_s` per unit). Each in (0, `action_scale_m_s`]; below it the map
    /// is `policy::Contract::velocity_ned_m_s`'s cubic: e.g. `[2, 2, 1]` with a scale of
    /// `[5, 5, 1]` commands as finely as the 2 m/s map near hover and 5 m/s at full.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub action_fine_scale_m_s: Option<[f32; 3]>,
    /// What the action's north and east velocities are added to, the sums clamped to
    /// +-`action_scale_m_s` (default `zero`: the action is the velocity; `ugv_track`: the
    /// UGV's velocity as the marker's track estimates it, `policy::ActionBase`).
    #[serde(with = "by_name", skip_serializing_if = "is_zero_base")]
    pub action_base: ActionBase,
    /// Take-off altitude above home, m (default 3.5, paper section 4.1). The UGV starts when
    /// the UAV reaches it: it replaces the spec's `ugv_start_altitude_m`.
    pub takeoff_altitude_m: f64,
    /// Time limit after the UGV starts, s (default 30: a landing from 3.5 m at 1 m/s needs
    /// under 10); reaching it is a failure. It replaces the spec's `time_limit_s`.
    pub max_episode_s: f64,
    /// The reward (eqs. 5-6).
    pub reward: RewardParams,
    /// Seed of the camera's ground texture (tiling every 41 m) and sensor noise (default 0).
    /// The texture is built once per env, since building one costs tens of milliseconds; the
    /// noise restarts from this seed every episode.
    pub camera_seed: u64,
    /// Render only the pixels the LVS reads (default true): while it tracks, the tracking
    /// region; the whole frame when it acquires. The observations are those of whole frames,
    /// bit for bit (tested); a camera with noise or blur always renders whole frames.
    pub partial_frames: bool,
    /// Skip the LVS's acquisition on frames in which no part of the marker is in view (default
    /// true): it would find nothing there unless the LVS false-detected the marker in the
    /// ground, which it did on none of the recorded episodes of the test that compares the
    /// observations with and without this; it saves the acquisitions of a UAV that has lost
    /// the UGV, the most expensive frames of early training.
    pub skip_blind_acquisitions: bool,
    /// A real lens (default none: the ideal pinhole of `camera`): an OpenCV / ROS
    /// `camera_info` YAML of `camera`'s image size whose field of view covers `camera`'s
    /// pinhole. The camera renders through it and every frame is rectified to `camera`'s
    /// pinhole before the LVS, as the companion does with `--camera-calibration`; the frames
    /// are whole (no `partial_frames`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub camera_calibration: Option<LensFile>,
}

/// A calibration file named in the parameters (serialised as its path).
pub type LensFile = FileParam<Calibration>;

impl Default for EnvParams {
    fn default() -> Self {
        Self {
            control_rate_hz: 10.0,
            camera: CameraParams::default(),
            layout: ObservationLayout::Lvs9,
            action_scale_m_s: [2.0, 2.0, 1.0],
            action_fine_scale_m_s: None,
            action_base: ActionBase::Zero,
            takeoff_altitude_m: 3.5,
            max_episode_s: 30.0,
            reward: RewardParams::default(),
            camera_seed: 0,
            partial_frames: true,
            skip_blind_acquisitions: true,
            camera_calibration: None,
        }
    }
}

/// A value known by one of a fixed set of names in config files (a layout, an action base).
trait Named: Copy + Sized + 'static {
    /// What the names name, for the error of an unknown one ("layout").
    const WHAT: &'static str;
    const ALL: &'static [Self];
    fn name(self) -> &'static str;
    fn from_name(name: &str) -> Option<Self>;
}

impl Named for ObservationLayout {
    const WHAT: &'static str = "layout";
    const ALL: &'static [Self] = &ObservationLayout::ALL;
    fn name(self) -> &'static str {
        ObservationLayout::name(self)
    }
    fn from_name(name: &str) -> Option<Self> {
        ObservationLayout::from_name(name)
    }
}

impl Named for ActionBase {
    const WHAT: &'static str = "action base";
    const ALL: &'static [Self] = &ActionBase::ALL;
    fn name(self) -> &'static str {
        ActionBase::name(self)
    }
    fn from_name(name: &str) -> Option<Self> {
        ActionBase::from_name(name)
    }
}

/// Serde for a [`Named`] value as its name (a layout: `lvs9`, `lvs9_alt_vel`, `lvs9_track`,
/// `lvs9_alt_vel_h3`; an action base: `zero`, `ugv_track`).
mod by_name {
    use super::Named;
    use serde::{de::Error, Deserialize, Deserializer, Serializer};

    pub fn serialize<T: Named, S: Serializer>(value: &T, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(value.name())
    }

    pub fn deserialize<'de, T: Named, D: Deserializer<'de>>(d: D) -> Result<T, D::Error> {
        let name = String::deserialize(d)?;
        T::from_name(&name).ok_or_else(|| {
            let known: Vec<_> = T::ALL.iter().map(|v| v.name()).collect();
            D::Error::custom(format!(
                "unknown {} `{name}` (known: {})",
                T::WHAT,
                known.join(", ")
            ))
        })
    }
}

fn is_zero_base(base: &ActionBase) -> bool {
    *base == ActionBase::Zero
}

/// Why an environment cannot be built.
#[derive(Debug, thiserror::Error)]
pub enum EnvError {
    #[error("control rate {0} Hz is not in (0, {max}] (the physics rate)", max = physics_rate_hz())]
    ControlRate(f64),
    #[error("camera: {0}")]
    Camera(#[from] CameraError),
    #[error("cannot start the env threads: {0}")]
    Threads(String),
    #[error("action scale {axis} = {value} m/s is not in (0, {limit}] (the PX4 limit {param})")]
    ActionScale {
        axis: &'static str,
        value: f32,
        limit: f64,
        param: &'static str,
    },
    #[error("action fine scale {axis} = {value} m/s is not in (0, {scale}] (its action scale)")]
    ActionFineScale {
        axis: &'static str,
        value: f32,
        scale: f32,
    },
    #[error("take-off altitude {0} m is not in (0.5, 15) m (above the plate, below the ceiling)")]
    TakeoffAltitude(f64),
    #[error("episode time limit {0} s is not a positive number")]
    MaxEpisode(f64),
    #[error(
        "the policy assumes a {0} m marker; the simulated UGV carries the shipped {shipped} m one",
        shipped = lvs::marker::MARKER_SIDE_M
    )]
    MarkerSide(f64),
    #[error("marker template: {0}")]
    Marker(#[from] lvs::LvsError),
    #[error("{0}")]
    Lens(#[from] CalibrationError),
}

fn physics_rate_hz() -> f64 {
    1.0 / sitl::world::IntegrationParameters::default().dt_s
}

impl EnvParams {
    /// Checks every field against what the world, the camera and PX4's limits allow.
    pub fn validate(&self) -> Result<(), EnvError> {
        let rate = self.control_rate_hz;
        if !(rate.is_finite() && rate > 0.0 && rate <= physics_rate_hz()) {
            return Err(EnvError::ControlRate(rate));
        }
        self.camera.validate()?;
        let px4 = Params::default();
        use sitl::params::Param;
        let xy_max = px4.get(Param::MpcXyVelMax);
        let z_max = px4
            .get(Param::MpcZVelMaxDn)
            .min(px4.get(Param::MpcZVelMaxUp));
        let limits = [
            ("north", xy_max, "MPC_XY_VEL_MAX"),
            ("east", xy_max, "MPC_XY_VEL_MAX"),
            ("down", z_max, "MPC_Z_VEL_MAX_DN"),
        ];
        for (&value, (axis, limit, param)) in self.action_scale_m_s.iter().zip(limits) {
            if !(value.is_finite() && value > 0.0 && f64::from(value) <= limit) {
                return Err(EnvError::ActionScale {
                    axis,
                    value,
                    limit,
                    param,
                });
            }
        }
        for ((axis, _, _), (&value, &scale)) in limits.iter().zip(
            self.action_fine_scale_m_s
                .iter()
                .flatten()
                .zip(&self.action_scale_m_s),
        ) {
            if !(value.is_finite() && value > 0.0 && value <= scale) {
                return Err(EnvError::ActionFineScale { axis, value, scale });
            }
        }
        let alt = self.takeoff_altitude_m;
        if !(alt > 0.5 && alt < 15.0) {
            return Err(EnvError::TakeoffAltitude(alt));
        }
        if !(self.max_episode_s.is_finite() && self.max_episode_s > 0.0) {
            return Err(EnvError::MaxEpisode(self.max_episode_s));
        }
        Ok(())
    }

    /// Control period, s.
    pub fn control_dt_s(&self) -> f64 {
        1.0 / self.control_rate_hz
    }

    /// `spec` as this env flies it: the UGV starts at the take-off altitude and the time limit
    /// is `max_episode_s`.
    pub fn episode_spec(&self, spec: &EpisodeSpec) -> EpisodeSpec {
        EpisodeSpec {
            ugv_start_altitude_m: self.takeoff_altitude_m,
            time_limit_s: self.max_episode_s,
            ..spec.clone()
        }
    }

    /// How this env's actions become velocities (`action_scale_m_s`, `action_fine_scale_m_s`,
    /// `action_base`).
    pub fn action_map(&self) -> ActionMap {
        ActionMap {
            scale_m_s: self.action_scale_m_s,
            fine_scale_m_s: self.action_fine_scale_m_s.unwrap_or(self.action_scale_m_s),
            base: self.action_base,
        }
    }

    /// The policy contract of a policy trained in this env, with `provenance` (algo, seed, ...).
    pub fn contract(&self, provenance: BTreeMap<String, String>) -> Contract {
        let actions = self.action_map();
        Contract {
            layout: self.layout,
            action_scale_m_s: actions.scale_m_s,
            action_fine_scale_m_s: actions.fine_scale_m_s,
            action_base: actions.base,
            control_rate_hz: self.control_rate_hz,
            camera_width_px: self.camera.width_px,
            camera_height_px: self.camera.height_px,
            camera_fov_deg: self.camera.fov_deg,
            camera_model: self
                .camera_calibration
                .as_ref()
                .map_or("pinhole", |l| l.value.distortion.name())
                .to_string(),
            marker_side_m: lvs::marker::MARKER_SIDE_M,
            provenance,
        }
    }

    /// The env a policy of `contract` flies in: its layout, action scale, control rate and
    /// camera, everything else default. Refuses a contract this env cannot meet (another marker
    /// size, a rate, scale or camera out of range).
    pub fn from_contract(contract: &Contract) -> Result<EnvParams, EnvError> {
        if contract.marker_side_m != lvs::marker::MARKER_SIDE_M {
            return Err(EnvError::MarkerSide(contract.marker_side_m));
        }
        let params = EnvParams {
            control_rate_hz: contract.control_rate_hz,
            camera: CameraParams {
                width_px: contract.camera_width_px,
                height_px: contract.camera_height_px,
                fov_deg: contract.camera_fov_deg,
                ..CameraParams::default()
            },
            layout: contract.layout,
            action_scale_m_s: contract.action_scale_m_s,
            action_fine_scale_m_s: (contract.action_fine_scale_m_s != contract.action_scale_m_s)
                .then_some(contract.action_fine_scale_m_s),
            action_base: contract.action_base,
            ..EnvParams::default()
        };
        params.validate()?;
        Ok(params)
    }
}

/// Length of [`LandingEnv::privileged`].
pub const PRIVILEGED_LEN: usize = 9;

/// The result of one control step.
#[derive(Clone, Debug, PartialEq)]
pub struct Step {
    /// The observation after the step, in the env's layout.
    pub obs: Vec<f32>,
    /// Eq. 5: +100 on success, -100 on failure, else r_c - 2.
    pub reward: f32,
    /// The episode ended in this step (or before it).
    pub done: bool,
    /// How it ended, once it has: outcome, reason, landing distance.
    pub end: Option<EpisodeEnd>,
}

/// The environment; see the [module docs](self). A clone is an independent env that shares
/// the camera's read-only textures.
#[derive(Clone)]
pub struct LandingEnv {
    params: EnvParams,
    /// How its actions become velocities.
    actions: ActionMap,
    /// What the actions' horizontal velocities are added to.
    feedforward: Feedforward,
    world_params: WorldParams,
    px4: Params,
    camera: Camera,
    /// The camera as built, cloned at every reset so the sensor noise restarts.
    camera_at_start: Camera,
    lvs: LandingVisionSystem,
    observer: Observer,
    world: World,
    /// The frame the LVS reads (rectified, with a lens).
    frame: GrayImage,
    /// With a lens: its rectifier (shared by clones) and the frame as the lens renders it.
    lens: Option<(Arc<Rectifier>, GrayImage)>,
    /// Whether every pixel of `frame` is rendered (see `EnvParams::partial_frames`).
    frame_complete: bool,
    lvs_output: LvsOutput,
    obs: Vec<f32>,
    /// The previous step's action (zero at a reset).
    last_action: [f32; 3],
    end: Option<EpisodeEnd>,
}

impl LandingEnv {
    /// Builds the camera (ground texture, marker) and the LVS (marker template) once; the env
    /// starts reset to scenario a, seed 0.
    pub fn new(params: EnvParams) -> Result<LandingEnv, EnvError> {
        params.validate()?;
        let marker = lvs::marker::generate(MARKER_IMAGE_PX);
        let mut camera = Camera::new(
            params.camera,
            marker.clone(),
            lvs::marker::MARKER_SIDE_M,
            params.camera_seed,
        )?;
        let mut lens = None;
        if let Some(file) = &params.camera_calibration {
            camera = camera.with_lens(file.value)?;
            let rectifier =
                Rectifier::new(&file.value, params.camera.pinhole()).map_err(|e| match e {
                    CalibrationError::Mismatch(m) => CalibrationError::Invalid {
                        path: file.path.clone(),
                        reason: m,
                    },
                    other => other,
                })?;
            let raw = GrayImage::new(params.camera.width_px, params.camera.height_px);
            lens = Some((Arc::new(rectifier), raw));
        }
        let template = MarkerTemplate::from_image(&marker, lvs::marker::MARKER_SIDE_M)?;
        let lvs =
            LandingVisionSystem::new(template, DetectorParams::default(), StateParams::default());
        let world_params = WorldParams::default();
        let spec = params.episode_spec(&Scenario::a().sample(0));
        let mut env = LandingEnv {
            world: World::new(&spec, &world_params, 0),
            world_params,
            px4: Params::default(),
            camera_at_start: camera.clone(),
            camera,
            lvs,
            observer: Observer::new(
                params.layout,
                params.camera.pinhole(),
                params.control_dt_s(),
            ),
            frame: GrayImage::new(params.camera.width_px, params.camera.height_px),
            lens,
            frame_complete: false,
            lvs_output: LvsOutput {
                state: [0.0; STATE_LEN],
                detection: None,
                frames_since_detection: 0,
            },
            obs: Vec::with_capacity(params.layout.n_values()),
            last_action: [0.0; 3],
            end: None,
            actions: params.action_map(),
            feedforward: Feedforward::new(
                &params.action_map(),
                params.camera.pinhole(),
                params.control_dt_s(),
            ),
            params,
        };
        env.reset(&spec, 0);
        Ok(env)
    }

    pub fn params(&self) -> &EnvParams {
        &self.params
    }

    /// Length of an observation.
    pub fn n_obs(&self) -> usize {
        self.params.layout.n_values()
    }

    /// New episode: world from spec+seed, PX4-like takeoff to takeoff_altitude_m (the UGV
    /// starts when the UAV reaches it, as in sitl), returns the first observation.
    pub fn reset(&mut self, spec: &EpisodeSpec, seed: u64) -> Vec<f32> {
        let spec = self.params.episode_spec(spec);
        self.world = World::new(&spec, &self.world_params, seed);
        self.end = None;
        self.last_action = [0.0; 3];
        self.lvs.reset();
        self.observer.reset();
        self.feedforward.reset();
        if self.params.camera.noise_std > 0.0 || spec.sensor_noise_std > 0.0 {
            self.camera = self.camera_at_start.clone();
        }
        self.take_off();
        self.observe();
        self.obs.clone()
    }

    /// Arms and flies AUTO.TAKEOFF with sitl's autopilot, at the physics rate as sitl does,
    /// until the UGV starts (or the world ends the episode first).
    fn take_off(&mut self) {
        let mut autopilot = Autopilot::new(1.0);
        let dt_s = self.world_params.integration.dt_s;
        let view = VehicleView::of(&self.world);
        autopilot.arm_disarm(true, false, &view, &self.px4);
        autopilot.takeoff(self.params.takeoff_altitude_m, 0.0, &view, &self.px4);
        while !self.world.ugv_started()
            && self.world.episode_end().is_none()
            && self.world.t_s() < MAX_TAKEOFF_S
        {
            let view = VehicleView::of(&self.world);
            let (setpoint, armed) = autopilot.update(&view, &self.px4, dt_s);
            self.world.step(&setpoint, armed, dt_s);
        }
        self.end = self.world.episode_end();
    }

    /// Renders the frame, runs the LVS and builds the observation; then the LVS's acquisition
    /// if the frame found nothing, where the companion runs it (after the frame's setpoint).
    /// With `partial_frames` only the pixels the LVS reads are rendered: the tracking region
    /// first, the rest of the frame when the acquisition needs it; every pixel the LVS reads
    /// is the one the whole frame's render gives it, so the outputs are the same bit for bit.
    /// With `skip_blind_acquisitions` no acquisition runs while the marker is out of view.
    fn observe(&mut self) {
        let (w, h) = self.frame.dimensions();
        let partial = self.params.partial_frames && self.camera.renders_regions(&self.world);
        if !partial {
            self.render_frame();
        } else if let Some(region) = self.lvs.region_to_process(w, h) {
            self.camera
                .render_region(&self.world, &mut self.frame, region);
        } // else nothing to track: the LVS reads no pixel before the acquisition.
        self.frame_complete = !partial;
        self.lvs_output = self.lvs.process(&self.frame);
        if self.lvs.acquisition_due()
            && !(self.params.skip_blind_acquisitions && !self.marker_in_view())
        {
            self.complete_frame();
            self.lvs.acquire(&self.frame);
        }
        let vehicle = self.vehicle();
        self.observer
            .observe(&self.lvs_output, &vehicle, &mut self.obs);
        self.feedforward.update(&self.lvs_output, &vehicle);
    }

    /// What PX4 would tell the companion of the vehicle now: the estimate's attitude and
    /// velocity (ATTITUDE, LOCAL_POSITION_NED) and the rangefinder (DISTANCE_SENSOR).
    pub fn vehicle(&self) -> VehicleState {
        let estimate = self.world.uav_estimate();
        VehicleState {
            attitude: estimate.attitude,
            velocity_ned_m_s: estimate.velocity_ned_m_s,
            range_m: self.world.rangefinder_m(),
        }
    }

    /// What the observation does not hold, for a privileged critic (never the actor): the
    /// marker's true position relative to the UAV, NED, m, the UGV's true velocity relative to
    /// the UAV's, NED, m/s, and the previous action (which the action-change penalty depends
    /// on).
    pub fn privileged(&self) -> [f32; PRIVILEGED_LEN] {
        let world = &self.world;
        let offset = world.marker_position_ned_m() - world.uav().position_ned_m;
        let relative = world.ugv().velocity_ned_m_s() - world.uav().velocity_ned_m_s;
        let [a, b, c] = self.last_action;
        [
            offset.x as f32,
            offset.y as f32,
            offset.z as f32,
            relative.x as f32,
            relative.y as f32,
            relative.z as f32,
            a,
            b,
            c,
        ]
    }

    /// Whether any part of the marker can be in the camera's view: the bounding box of its
    /// projected corners meets the image (also when a corner is behind the camera).
    fn marker_in_view(&self) -> bool {
        let scene = Scene::of(&self.world);
        let corners = sitl::camera::views::marker_corners_ned_m(
            self.world.ugv(),
            self.world.ugv_params(),
            self.camera.marker_side_m(),
        );
        let mut lo = [f64::INFINITY; 2];
        let mut hi = [f64::NEG_INFINITY; 2];
        for corner in &corners {
            let Some((u, v)) = self.camera.project(&scene, corner) else {
                return true;
            };
            lo = [lo[0].min(u), lo[1].min(v)];
            hi = [hi[0].max(u), hi[1].max(v)];
        }
        let (w, h) = (
            f64::from(self.params.camera.width_px),
            f64::from(self.params.camera.height_px),
        );
        hi[0] >= 0.0 && lo[0] <= w && hi[1] >= 0.0 && lo[1] <= h
    }

    /// The true distance between the UAV and the marker, and its horizontal part, m.
    fn marker_distances_m(&self) -> (f64, f64) {
        let offset = self.world.marker_position_ned_m() - self.world.uav().position_ned_m;
        (offset.norm(), offset.xy().norm())
    }

    /// One control period with action in [-1,1]^3 (tanh output), velocity setpoint through
    /// `Contract::velocity_ned_m_s` (clamped, scaled; the companion's own conversion), the world stepped at its own physics rate. After the end, a step
    /// changes nothing and returns the end again with reward 0.
    pub fn step(&mut self, action: [f32; 3]) -> Step {
        if self.end.is_some() {
            return Step {
                obs: self.obs.clone(),
                reward: 0.0,
                done: true,
                end: self.end,
            };
        }
        let v = self
            .actions
            .velocity_ned_m_s(action, self.feedforward.velocity_ne_m_s());
        let setpoint = TrajectorySetpoint::velocity(
            Vector3::new(f64::from(v[0]), f64::from(v[1]), f64::from(v[2])),
            f64::NAN,
        );
        let (distance_before_m, horizontal_before_m) = self.marker_distances_m();
        self.world.step(&setpoint, true, self.params.control_dt_s());
        self.end = self.world.episode_end();
        self.observe();
        let reward = &self.params.reward;
        let (distance_m, horizontal_m) = self.marker_distances_m();
        let progress_m = (distance_before_m - distance_m) as f32;
        let horizontal_progress_m = (horizontal_before_m - horizontal_m) as f32;
        let change: f32 = action
            .iter()
            .zip(&self.last_action)
            .map(|(a, b)| (a - b) * (a - b))
            .sum();
        self.last_action = action;
        Step {
            obs: self.obs.clone(),
            reward: reward.reward(&self.lvs_output, self.end.as_ref())
                + reward.progress_per_m * progress_m
                + reward.horizontal_progress_per_m * horizontal_progress_m
                - reward.action_change_penalty * change,
            done: self.end.is_some(),
            end: self.end,
        }
    }

    /// The world, for evaluation metrics and plots.
    pub fn world(&self) -> &World {
        &self.world
    }

    /// The last frame's LVS output (detection, state).
    pub fn lvs_output(&self) -> &LvsOutput {
        &self.lvs_output
    }

    /// The last frame, whole (rendered now where `partial_frames` left it partial).
    pub fn frame(&mut self) -> &GrayImage {
        self.complete_frame();
        &self.frame
    }

    /// Renders the rest of a partially rendered frame.
    fn complete_frame(&mut self) {
        if !self.frame_complete {
            self.render_frame();
            self.frame_complete = true;
        }
    }

    /// Renders the whole frame the LVS reads: the camera's, rectified if it has a lens.
    fn render_frame(&mut self) {
        match &mut self.lens {
            Some((rectifier, raw)) => {
                self.camera.render(&self.world, raw);
                rectifier.rectify(raw, &mut self.frame);
            }
            None => self.camera.render(&self.world, &mut self.frame),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use sitl::world::EndReason;
    use std::path::{Path, PathBuf};

    fn env(layout: ObservationLayout) -> LandingEnv {
        LandingEnv::new(EnvParams {
            layout,
            ..EnvParams::default()
        })
        .expect("default params are valid")
    }

    fn spec(scenario: &str, seed: u64) -> EpisodeSpec {
        Scenario::by_name(scenario).expect("built-in").sample(seed)
    }

    /// A cheating lander (tests only): flies over the marker with the world's true UGV state
    /// and descends once within 0.2 m of it; the action it returns is in [-1, 1]^3.
    fn chase_action(env: &LandingEnv) -> [f32; 3] {
        let world = env.world();
        let marker = world.marker_position_ned_m();
        let error = marker.xy() - world.uav().position_ned_m.xy();
        let horizontal = world.ugv().velocity_ned_m_s().xy() + error * 1.5;
        let down_m_s = if error.norm() < 0.2 { 0.8 } else { 0.0 };
        let scale = env.params().action_scale_m_s;
        [
            (horizontal.x / f64::from(scale[0])) as f32,
            (horizontal.y / f64::from(scale[1])) as f32,
            down_m_s / scale[2],
        ]
    }

    /// Steps `policy` until the end; every step.
    fn run(env: &mut LandingEnv, policy: impl Fn(&LandingEnv) -> [f32; 3]) -> Vec<Step> {
        let mut steps = Vec::new();
        loop {
            let step = env.step(policy(env));
            let done = step.done;
            steps.push(step);
            if done {
                return steps;
            }
            assert!(steps.len() < 1000, "no end");
        }
    }

    fn lvs_output(state: [f32; STATE_LEN], frames_since_detection: u32) -> LvsOutput {
        LvsOutput {
            state,
            detection: None,
            frames_since_detection,
        }
    }

    #[test]
    fn observations_have_the_layouts_length_and_the_ugv_starts_at_take_off_altitude() {
        for (layout, n) in [
            (ObservationLayout::Lvs9, 9),
            (ObservationLayout::Lvs9AltVel, 13),
        ] {
            let mut env = env(layout);
            assert_eq!(env.n_obs(), n);
            let obs = env.reset(&spec("a", 1), 1);
            assert_eq!(obs.len(), n);
            let world = env.world();
            assert!(world.ugv_started() && world.episode_end().is_none());
            let altitude_m = -world.uav().position_ned_m.z;
            assert!((3.39..3.5).contains(&altitude_m), "{altitude_m}");
            let t0_s = world.t_s();
            let step = env.step([0.0, 0.0, 0.0]);
            assert_eq!(step.obs.len(), n);
            assert!(!step.done && step.end.is_none());
            assert!((-2.0..=-1.0).contains(&step.reward), "{}", step.reward);
            assert!(
                (env.world().t_s() - t0_s - 0.1).abs() < 1e-9,
                "one control period"
            );
            if layout == ObservationLayout::Lvs9AltVel {
                let range_m = step.obs[9];
                assert!((3.3..3.6).contains(&range_m), "{range_m}");
                let v = env.world().uav_estimate().velocity_ned_m_s;
                assert_eq!(step.obs[10..], [v.x as f32, v.y as f32, v.z as f32]);
            }
        }
    }

    #[test]
    fn reward_is_eq_5_with_r_c_the_share_of_lit_cells_of_a_fresh_detection() {
        let reward = RewardParams::default();
        let mut state = [0.0; STATE_LEN];
        assert_eq!(reward.reward(&lvs_output(state, 0), None), -2.0);
        state[4] = 0.02;
        state[5] = 0.3;
        assert_eq!(reward.r_c(&lvs_output(state, 0)), 2.0 / 9.0);
        assert_eq!(reward.reward(&lvs_output(state, 0), None), 2.0 / 9.0 - 2.0);
        // Lost: the state keeps the last detection, the reward does not pay for it.
        assert_eq!(reward.reward(&lvs_output(state, 3), None), -2.0);
        assert_eq!(reward.reward(&lvs_output([1.0; STATE_LEN], 0), None), -1.0);
        let thresholded = RewardParams {
            rc_cell_threshold: 0.1,
            ..RewardParams::default()
        };
        assert_eq!(thresholded.r_c(&lvs_output(state, 0)), 1.0 / 9.0);
        let end = |outcome, reason| EpisodeEnd {
            outcome,
            reason,
            landing_distance_m: 0.1,
            t_s: 10.0,
        };
        let success = end(Outcome::Success, EndReason::LandedOnMarker);
        let failure = end(Outcome::Failure, EndReason::Timeout);
        assert_eq!(reward.reward(&lvs_output(state, 0), Some(&success)), 100.0);
        assert_eq!(reward.reward(&lvs_output(state, 0), Some(&failure)), -100.0);
        // The touchdown term charges the distance of touchdowns only.
        let precise = RewardParams {
            touchdown_distance_per_m: 50.0,
            ..RewardParams::default()
        };
        let lvs = lvs_output(state, 0);
        assert_eq!(precise.reward(&lvs, Some(&success)), 95.0);
        let off_plate = EpisodeEnd {
            landing_distance_m: 1.5,
            ..end(Outcome::Failure, EndReason::LandedOnGround)
        };
        assert_eq!(precise.reward(&lvs, Some(&off_plate)), -175.0);
        let timeout = EpisodeEnd {
            landing_distance_m: f64::NAN,
            ..failure
        };
        assert_eq!(precise.reward(&lvs, Some(&timeout)), -100.0);
        assert_eq!(precise.reward(&lvs, None), reward.reward(&lvs, None));
    }

    #[test]
    fn the_contract_round_trips_and_one_the_env_cannot_meet_is_refused() {
        let params = EnvParams {
            layout: ObservationLayout::Lvs9AltVel,
            ..EnvParams::default()
        };
        let contract = params.contract(BTreeMap::from([("algo".into(), "td3".into())]));
        assert_eq!(
            contract.velocity_ned_m_s([0.5, -3.0, 1.0], [0.0; 2]),
            [1.0, -2.0, 1.0]
        );
        assert_eq!(
            EnvParams::from_contract(&contract).expect("meets it"),
            params
        );
        let car = EnvParams {
            action_scale_m_s: [5.0, 5.0, 1.0],
            action_fine_scale_m_s: Some([2.0, 2.0, 1.0]),
            ..params.clone()
        };
        let car_contract = car.contract(BTreeMap::new());
        assert_eq!(
            car_contract.velocity_ned_m_s([1.0, 0.5, 1.0], [0.0; 2]),
            [5.0, 1.375, 1.0]
        );
        assert_eq!(
            EnvParams::from_contract(&car_contract).expect("meets it"),
            car
        );
        let relative = EnvParams {
            action_base: ActionBase::UgvTrack,
            ..car
        };
        let relative_contract = relative.contract(BTreeMap::new());
        assert_eq!(relative_contract.action_base, ActionBase::UgvTrack);
        assert_eq!(
            EnvParams::from_contract(&relative_contract).expect("meets it"),
            relative
        );
        let other_marker = Contract {
            marker_side_m: 0.3,
            ..contract.clone()
        };
        assert!(matches!(
            EnvParams::from_contract(&other_marker),
            Err(EnvError::MarkerSide(_))
        ));
        let too_fast = Contract {
            action_scale_m_s: [20.0, 2.0, 1.0],
            ..contract.clone()
        };
        assert!(EnvParams::from_contract(&too_fast).is_err());
        let no_camera = Contract {
            camera_width_px: 0,
            ..contract
        };
        assert!(EnvParams::from_contract(&no_camera).is_err());
    }

    #[test]
    fn a_fine_action_scale_flies_half_a_command_slower_and_a_full_one_at_the_full_scale() {
        // Hovering at 3.5 m, each action held for 4 s: the velocity PX4 settles at.
        let settled_north_m_s = |fine: Option<[f32; 3]>, action_north: f32| {
            let mut env = LandingEnv::new(EnvParams {
                action_scale_m_s: [5.0, 5.0, 1.0],
                action_fine_scale_m_s: fine,
                max_episode_s: 10.0,
                ..EnvParams::default()
            })
            .expect("valid");
            env.reset(&spec("a", 1), 1);
            for _ in 0..40 {
                env.step([action_north, 0.0, 0.0]);
            }
            env.world().uav().velocity_ned_m_s.x
        };
        let cubic = Some([2.0, 2.0, 1.0]);
        let (linear_half, cubic_half) =
            (settled_north_m_s(None, 0.5), settled_north_m_s(cubic, 0.5));
        assert!((linear_half - 2.5).abs() < 0.1, "{linear_half}");
        assert!(
            (cubic_half - 1.375).abs() < 0.1,
            "2 * 0.5 + 3 * 0.125: {cubic_half}"
        );
        let cubic_full = settled_north_m_s(cubic, 1.0);
        assert!((cubic_full - 5.0).abs() < 0.15, "{cubic_full}");
    }

    #[test]
    fn on_the_ugv_track_base_the_zero_action_follows_the_ugv() {
        // Scenario a's UGV drives off from 1.5 m ahead; the zero action, held for 8 s.
        let velocity_gap_m_s = |action_base: ActionBase| {
            let mut env = LandingEnv::new(EnvParams {
                action_base,
                max_episode_s: 10.0,
                ..EnvParams::default()
            })
            .expect("valid");
            env.reset(&spec("a", 1), 1);
            for _ in 0..80 {
                env.step([0.0; 3]);
            }
            let world = env.world();
            (world.ugv().velocity_ned_m_s() - world.uav().velocity_ned_m_s)
                .xy()
                .norm()
        };
        let (still, following) = (
            velocity_gap_m_s(ActionBase::Zero),
            velocity_gap_m_s(ActionBase::UgvTrack),
        );
        assert!(still > 0.5, "the zero base hovers: {still} m/s behind");
        assert!(following < 0.15, "{following} m/s off the UGV's velocity");
    }

    #[test]
    fn descending_straight_down_lands_beside_the_ugv_and_fails() {
        let mut env = env(ObservationLayout::Lvs9);
        env.reset(&spec("a", 2), 2);
        let steps = run(&mut env, |_| [0.0, 0.0, 1.0]);
        let last = steps.last().expect("at least one step");
        let end = last.end.expect("ended");
        assert_eq!(
            (end.outcome, end.reason),
            (Outcome::Failure, EndReason::LandedOnGround)
        );
        assert_eq!(last.reward, -100.0);
        assert!(steps[..steps.len() - 1]
            .iter()
            .all(|s| s.reward < -1.0 && !s.done));
        // About 3.4 m at 1 m/s after the ramp-up.
        assert!((30..50).contains(&steps.len()), "{}", steps.len());
        // Stepping on after the end changes nothing.
        let t_s = env.world().t_s();
        let again = env.step([0.0, 0.0, -1.0]);
        assert_eq!(
            (again.done, again.reward, again.end),
            (true, 0.0, Some(end))
        );
        assert_eq!(env.world().t_s(), t_s);
    }

    #[test]
    fn a_chase_with_the_true_ugv_state_lands_on_the_marker_in_scenario_a() {
        let mut env = env(ObservationLayout::Lvs9);
        for seed in [3, 4] {
            env.reset(&spec("a", seed), seed);
            let steps = run(&mut env, chase_action);
            let last = steps.last().expect("at least one step");
            let end = last.end.expect("ended");
            assert_eq!(
                (end.outcome, end.reason),
                (Outcome::Success, EndReason::LandedOnMarker),
                "seed {seed}"
            );
            assert!(end.landing_distance_m < 0.3, "{}", end.landing_distance_m);
            assert_eq!(last.reward, 100.0);
            // The LVS saw the marker on the way down: r_c paid on some steps.
            assert!(steps.iter().any(|s| s.reward > -2.0 && !s.done));
        }
    }

    #[test]
    fn the_same_spec_seed_and_actions_give_the_same_episode_bit_for_bit() {
        let record = |seed: u64| {
            let mut env = env(ObservationLayout::Lvs9AltVel);
            let first = env.reset(&spec("b", seed), seed);
            let steps = run(&mut env, |env| {
                let [n, e, d] = chase_action(env);
                [n + 0.3 * (env.world().t_s() as f32).sin(), e, d]
            });
            (first, steps)
        };
        let a = record(5);
        assert_eq!(a, record(5));
        assert_ne!(a, record(6));
        // A reused env gives what a fresh one gives.
        let mut env = env(ObservationLayout::Lvs9AltVel);
        env.reset(&spec("a", 9), 9);
        run(&mut env, |_| [0.0, 0.0, 1.0]);
        assert_eq!(env.reset(&spec("b", 5), 5), a.0);
    }

    #[test]
    fn a_scenarios_sensor_noise_restarts_every_episode() {
        // Dusk's noise: an episode does not depend on the episodes the env flew before it.
        let dusk = |seed: u64| EpisodeSpec {
            light_gain: 0.35,
            sensor_noise_std: 4.0,
            ..spec("b", seed)
        };
        let record = |env: &mut LandingEnv| {
            let first = env.reset(&dusk(5), 5);
            (first, run(env, chase_action))
        };
        let fresh = record(&mut env(ObservationLayout::Lvs9AltVel));
        let mut reused = env(ObservationLayout::Lvs9AltVel);
        reused.reset(&dusk(8), 8);
        for _ in 0..10 {
            reused.step([0.0, 0.0, 0.0]);
        }
        assert_eq!(record(&mut reused), fresh);
    }

    #[test]
    fn partial_frames_and_skipped_blind_acquisitions_give_the_observations_of_whole_frames() {
        // A chase that swerves away every few seconds, so that the marker leaves the view and
        // is acquired again: tracking frames, lost frames and acquisitions all occur.
        let swerving = |env: &LandingEnv| {
            let [n, e, d] = chase_action(env);
            let t_s = env.world().t_s();
            if t_s % 8.0 > 5.0 {
                [1.0, -1.0, -0.3]
            } else {
                [n, e, d]
            }
        };
        let record = |lazy: bool, scenario: &str, seed: u64| {
            let mut env = LandingEnv::new(EnvParams {
                layout: ObservationLayout::Lvs9Track,
                partial_frames: lazy,
                skip_blind_acquisitions: lazy,
                ..EnvParams::default()
            })
            .expect("valid");
            let first = env.reset(&spec(scenario, seed), seed);
            let mut steps = Vec::new();
            let mut found = Vec::new();
            let mut blind = 0;
            loop {
                let step = env.step(swerving(&env));
                found.push(env.lvs_output().detection.is_some());
                blind += usize::from(!env.marker_in_view());
                let done = step.done;
                steps.push(step);
                if done || steps.len() >= 250 {
                    break;
                }
            }
            (first, steps, found, blind)
        };
        let (mut reacquired, mut blind) = (0, 0);
        for (scenario, seed) in [("a", 11), ("b", 12), ("frontier", 13)] {
            let whole = record(false, scenario, seed);
            let partial = record(true, scenario, seed);
            assert_eq!(partial.0, whole.0, "{scenario} {seed}: first observation");
            assert_eq!(partial.1.len(), whole.1.len(), "{scenario} {seed}: steps");
            // As text: bit for bit, and a timeout's NaN landing distance equals itself.
            for (k, (p, w)) in partial.1.iter().zip(&whole.1).enumerate() {
                assert_eq!(
                    format!("{p:?}"),
                    format!("{w:?}"),
                    "{scenario} {seed}: step {k}"
                );
            }
            let found = &whole.2;
            assert!(found.iter().filter(|&&f| f).count() > 20, "tracked frames");
            reacquired += found.windows(2).filter(|w| !w[0] && w[1]).count();
            blind += whole.3;
        }
        assert!(reacquired >= 2, "acquisitions after a loss: {reacquired}");
        assert!(blind >= 10, "frames without the marker in view: {blind}");
    }

    #[test]
    fn the_action_change_penalty_charges_the_squared_change_and_the_critic_sees_the_last_action() {
        let run = |penalty: f32, actions: &[[f32; 3]]| {
            let mut env = LandingEnv::new(EnvParams {
                reward: RewardParams {
                    action_change_penalty: penalty,
                    ..RewardParams::default()
                },
                ..EnvParams::default()
            })
            .expect("valid");
            env.reset(&spec("a", 4), 4);
            let rewards: Vec<f32> = actions.iter().map(|&a| env.step(a).reward).collect();
            (rewards, env.privileged())
        };
        let actions = [[0.5, 0.0, 0.0], [0.5, 0.0, 0.0], [-0.5, 0.0, 0.2]];
        let (plain, _) = run(0.0, &actions);
        let (penalised, privileged) = run(2.0, &actions);
        // Changes from the reset's zero action: 0.25, then 0, then 1 + 0.04.
        for (k, change) in [0.25f32, 0.0, 1.04].into_iter().enumerate() {
            assert!(
                (plain[k] - penalised[k] - 2.0 * change).abs() < 1e-5,
                "step {k}"
            );
        }
        assert_eq!(privileged[6..], [-0.5, 0.0, 0.2]);
    }

    #[test]
    fn the_progress_rewards_pay_the_decrease_of_the_true_distances_to_the_marker() {
        let run = |progress_per_m: f32, horizontal_progress_per_m: f32| {
            let mut env = LandingEnv::new(EnvParams {
                reward: RewardParams {
                    progress_per_m,
                    horizontal_progress_per_m,
                    ..RewardParams::default()
                },
                ..EnvParams::default()
            })
            .expect("valid");
            env.reset(&spec("a", 5), 5);
            let mut offsets = vec![env.privileged()];
            let mut rewards = Vec::new();
            // North towards the marker while descending, then away from it.
            for action in [[0.8, 0.0, 0.5]; 8]
                .into_iter()
                .chain([[-0.8, 0.3, 0.0]; 8])
            {
                rewards.push(env.step(action).reward);
                offsets.push(env.privileged());
            }
            (rewards, offsets)
        };
        let (plain, offsets) = run(0.0, 0.0);
        let (shaped, _) = run(10.0, 30.0);
        let norm = |o: &[f32; PRIVILEGED_LEN], n: usize| {
            o[..n].iter().map(|v| f64::from(v * v)).sum::<f64>().sqrt()
        };
        let (mut closer, mut away) = (0, 0);
        for k in 0..plain.len() {
            let (before, after) = (&offsets[k], &offsets[k + 1]);
            let progress = norm(before, 3) - norm(after, 3);
            let horizontal = norm(before, 2) - norm(after, 2);
            let expected = 10.0 * progress + 30.0 * horizontal;
            let paid = f64::from(shaped[k] - plain[k]);
            assert!(
                (paid - expected).abs() < 1e-3,
                "step {k}: {paid} vs {expected}"
            );
            if horizontal > 0.01 {
                closer += 1;
            } else if horizontal < -0.01 {
                away += 1;
            }
        }
        assert!(closer >= 4 && away >= 4, "closer {closer}, away {away}");
    }

    #[test]
    fn a_partial_frame_is_completed_on_request() {
        let mut partial = env(ObservationLayout::Lvs9);
        let mut whole = LandingEnv::new(EnvParams {
            partial_frames: false,
            skip_blind_acquisitions: false,
            ..EnvParams::default()
        })
        .expect("valid");
        for env in [&mut partial, &mut whole] {
            env.reset(&spec("a", 3), 3);
            for _ in 0..5 {
                let action = chase_action(env);
                env.step(action);
            }
        }
        assert!(partial.lvs_output().detection.is_some(), "tracking");
        assert_eq!(partial.frame(), whole.frame());
    }

    #[test]
    fn params_out_of_range_are_refused_and_round_trip_through_toml() {
        let bad = [
            EnvParams {
                control_rate_hz: 0.0,
                ..EnvParams::default()
            },
            EnvParams {
                action_scale_m_s: [2.0, 2.0, 2.0],
                ..EnvParams::default()
            },
            EnvParams {
                action_scale_m_s: [f32::NAN, 2.0, 1.0],
                ..EnvParams::default()
            },
            EnvParams {
                action_fine_scale_m_s: Some([2.0, 3.0, 1.0]),
                ..EnvParams::default()
            },
            EnvParams {
                action_fine_scale_m_s: Some([2.0, 2.0, 0.0]),
                ..EnvParams::default()
            },
            EnvParams {
                takeoff_altitude_m: 20.0,
                ..EnvParams::default()
            },
            EnvParams {
                max_episode_s: -1.0,
                ..EnvParams::default()
            },
            EnvParams {
                camera: CameraParams {
                    width_px: 0,
                    ..CameraParams::default()
                },
                ..EnvParams::default()
            },
        ];
        for params in bad {
            assert!(LandingEnv::new(params.clone()).is_err(), "{params:?}");
        }
        let params = EnvParams {
            layout: ObservationLayout::Lvs9AltVel,
            ..EnvParams::default()
        };
        let text = toml::to_string(&params).expect("serialises");
        assert!(text.contains("layout = \"lvs9_alt_vel\""), "{text}");
        assert!(!text.contains("action_fine_scale_m_s"), "linear: {text}");
        assert!(!text.contains("action_base"), "on zero: {text}");
        assert_eq!(toml::from_str::<EnvParams>(&text).expect("parses"), params);
        let car = EnvParams {
            action_scale_m_s: [5.0, 5.0, 1.0],
            action_fine_scale_m_s: Some([2.0, 2.0, 1.0]),
            action_base: ActionBase::UgvTrack,
            ..params
        };
        let text = toml::to_string(&car).expect("serialises");
        assert!(text.contains("action_base = \"ugv_track\""), "{text}");
        assert_eq!(toml::from_str::<EnvParams>(&text).expect("parses"), car);
        for (line, known) in [
            (
                "layout = \"lvs10\"",
                "unknown layout `lvs10` (known: lvs9, ",
            ),
            (
                "action_base = \"velocity\"",
                "unknown action base `velocity` (known: zero, ugv_track)",
            ),
        ] {
            let message = toml::from_str::<EnvParams>(line).unwrap_err().to_string();
            assert!(message.contains(known), "{message}");
        }
    }

    /// A shipped calibration (`cameras/`).
    fn camera(name: &str) -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../cameras")
            .join(name)
    }

    #[test]
    fn a_lens_is_read_with_the_parameters_rectified_for_the_lvs_and_named_in_the_contract() {
        let path = camera("fisheye-150.yaml");
        let text = format!("camera_calibration = {:?}", path.display().to_string());
        let params: EnvParams = toml::from_str(&text).expect("reads the calibration");
        let written = toml::to_string(&params).unwrap();
        assert!(written.contains(&text), "the path, as given: {written}");
        assert_eq!(toml::from_str::<EnvParams>(&written).unwrap(), params);
        assert_eq!(params.contract(BTreeMap::new()).camera_model, "equidistant");
        assert_eq!(
            EnvParams::default().contract(BTreeMap::new()).camera_model,
            "pinhole"
        );
        let mut env = LandingEnv::new(params.clone()).expect("the lens covers the pinhole");
        // Chasing the UGV of scenario a, the rectified frames show the marker.
        env.reset(&spec("a", 1), 1);
        let steps = run(&mut env, chase_action);
        assert!(
            steps
                .iter()
                .any(|s| s.obs.iter().take(STATE_LEN).any(|&v| v > 0.0)),
            "the LVS state lights up"
        );
        let missing = toml::from_str::<EnvParams>("camera_calibration = \"/nope.yaml\"");
        assert!(missing
            .unwrap_err()
            .to_string()
            .contains("/nope.yaml: cannot read"));
        let narrow = EnvParams {
            camera_calibration: Some(LensFile::load(&camera("fisheye-120.yaml")).unwrap()),
            ..params
        };
        let err = LandingEnv::new(narrow).err().expect("refused").to_string();
        assert!(err.contains("fisheye-120.yaml: its 640x480 image"), "{err}");
    }
}
