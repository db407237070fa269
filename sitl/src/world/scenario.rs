//! Scenarios: the paper's test scenarios `a` and `b` and the curriculum task types `basic`,
//! `default` and `frontier` (Table 1), as parameter ranges; a TOML file with the same fields.
//! `Scenario::sample` draws one concrete `EpisodeSpec` from the ranges with a seed.
//!
//! Start pose: the UGV parks 1.0-1.5 m from home, so that its footprint (half-diagonal 0.6 m)
//! leaves the Iris (0.35 m span radius) clear on the ground, and the marker is well inside the
//! 120 degree downward camera's view from 3.5 m above home (a 60 degree half angle covers 5.4 m
//! around the nadir at the plate's 3.1 m below).

use std::f64::consts::PI;
use std::path::{Path, PathBuf};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::ugv::UgvParams;
use super::wind::WindParams;

/// The longest `setpoint_delay_s` a scenario may ask for, s.
pub const MAX_SETPOINT_DELAY_S: f64 = 2.0;

/// The longest `exposure_s` a scenario may ask for, s (a frame at 30 Hz lasts 33 ms).
pub const MAX_EXPOSURE_S: f64 = 0.033;

/// ChaCha stream of the scenario sampler, apart from the world's streams.
const SAMPLER_STREAM: u64 = 0x5343_454e; // "SCEN"

/// A closed interval [min, max] a parameter is drawn from uniformly; `[x, x]` fixes it.
/// Written as a two-element array in TOML.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(from = "[f64; 2]", into = "[f64; 2]")]
pub struct Range {
    /// Lower bound.
    pub min: f64,
    /// Upper bound.
    pub max: f64,
}

impl From<[f64; 2]> for Range {
    fn from([min, max]: [f64; 2]) -> Self {
        Self { min, max }
    }
}

impl From<Range> for [f64; 2] {
    fn from(range: Range) -> Self {
        [range.min, range.max]
    }
}

impl Range {
    /// [min, max].
    pub const fn new(min: f64, max: f64) -> Self {
        Self { min, max }
    }

    /// [value, value].
    pub const fn fixed(value: f64) -> Self {
        Self {
            min: value,
            max: value,
        }
    }

    /// A uniform draw; one draw from `rng` whatever the width, so streams stay aligned.
    fn sample(&self, rng: &mut ChaCha8Rng) -> f64 {
        self.min + (self.max - self.min) * rng.random::<f64>()
    }
}

/// A family of episodes. Every numeric task parameter is a range drawn once per episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scenario {
    /// Name carried into every episode.
    pub name: String,
    /// UGV cruise speed, m/s.
    pub ugv_speed_m_s: Range,
    /// The UGV's speed stays within these bounds while random accelerations act, m/s; it must
    /// contain the cruise speed range.
    pub ugv_speed_limits_m_s: Range,
    /// Magnitude a of the UGV's sudden accelerations, m/s^2: every period a new acceleration
    /// is drawn uniformly in [-a, a] (0: constant speed).
    pub ugv_accel_m_s2: Range,
    /// Time between the UGV's acceleration changes, s.
    pub ugv_accel_period_s: Range,
    /// UGV turn rate, rad/s, positive clockwise seen from above (0: straight).
    pub ugv_turn_rate_rad_s: Range,
    /// Time between flips of the turn direction, s (absent: never flips).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ugv_turn_flip_period_s: Option<Range>,
    /// UGV start position north of home, m.
    pub ugv_start_north_m: Range,
    /// UGV start position east of home, m.
    pub ugv_start_east_m: Range,
    /// UGV start heading, rad from north, clockwise seen from above.
    pub ugv_start_heading_rad: Range,
    /// Largest wind velocity offset on the UAV's commands, m/s.
    pub wind_max_speed_m_s: Range,
    /// Longest wind burst, s.
    pub wind_max_burst_s: f64,
    /// Whether the wind also pushes the airframe through its drag.
    pub wind_gust_force: bool,
    /// The UGV starts when the UAV first climbs to this altitude above home, m (paper 4.1: 3.5;
    /// reached within `UGV_START_ALTITUDE_TOLERANCE_M`).
    pub ugv_start_altitude_m: f64,
    /// Episode time limit, counted from the UGV's start, s.
    pub time_limit_s: f64,
    /// The UAV must stay within this horizontal distance of home, m.
    pub arena_radius_m: f64,
    /// The UAV must stay below this altitude above home, m.
    pub ceiling_m: f64,
    /// A plate touchdown within this horizontal distance of the marker centre is a success, m
    /// (paper 4.2: 0.8).
    pub success_radius_m: f64,
    /// The UGV's start offset from home (`ugv_start_north_m`, `ugv_start_east_m`) turned about
    /// home by this angle, rad, clockwise seen from above (absent: not turned, the paper's).
    /// `[-pi, pi]` starts the UGV in any direction.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ugv_start_bearing_rad: Option<Range>,
    /// The UGV model's top speed, m/s (absent: the Husky's, 1 m/s); `ugv_speed_limits_m_s`
    /// must stay below it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ugv_top_speed_m_s: Option<f64>,
    /// Time between a setpoint and its taking effect on the vehicle, s (absent: 0): the
    /// companion's frame-to-setpoint time plus the link and PX4's response, which PX4 users
    /// measure at around 100-150 ms.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub setpoint_delay_s: f64,
    /// The light's brightness, a factor on the camera's exposure gain (absent: 1, daylight;
    /// dusk is a fraction of it).
    #[serde(default = "daylight", skip_serializing_if = "is_daylight")]
    pub light_gain: f64,
    /// Gaussian sensor noise the light adds to the camera's own, gray levels (absent: 0; a
    /// camera at dusk raises its gain, and its noise with it).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub sensor_noise_std: f64,
    /// The camera's exposure time, s (absent: 0, instantaneous; at most
    /// `MAX_EXPOSURE_S`): the UAV's body rates (roll, pitch and yaw) during it blur the frame.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub exposure_s: f64,
}

fn is_zero(value: &f64) -> bool {
    *value == 0.0
}

fn daylight() -> f64 {
    1.0
}

fn is_daylight(gain: &f64) -> bool {
    *gain == 1.0
}

/// Why a scenario could not be had.
#[derive(Debug, thiserror::Error)]
pub enum ScenarioError {
    /// Not one of the built-in names.
    #[error("unknown scenario `{0}`: no file there, and no built-in one (a, b, basic, default, frontier)")]
    UnknownName(String),
    /// The file could not be read.
    #[error("cannot read scenario file {path}: {source}")]
    Read {
        /// The file.
        path: PathBuf,
        /// The operating system's reason.
        source: std::io::Error,
    },
    /// The text is not valid TOML for a scenario (syntax, unknown or missing field, type).
    #[error("line {line}: {message}")]
    Toml {
        /// Line of the problem, from 1.
        line: usize,
        /// What is wrong.
        message: String,
    },
    /// A field's value is out of its range.
    #[error("`{field}`: {problem}")]
    Invalid {
        /// The field.
        field: &'static str,
        /// What is wrong.
        problem: String,
    },
    /// A problem in a scenario file (its message includes the problem's, so the problem is
    /// no `source` that an error chain would print twice).
    #[error("{}: {problem}", path.display())]
    InFile {
        /// The file.
        path: PathBuf,
        /// The problem.
        problem: Box<ScenarioError>,
    },
}

/// The common part of every built-in scenario: the paper's start altitude, success radius and
/// wind burst length, a time limit of 30 s (the training env's episodes; a landing from 3.5 m
/// at 1 m/s needs under 10 s), a 15 m ceiling (the rangefinder's reach), and no UGV motion or
/// wind.
fn still() -> Scenario {
    Scenario {
        name: String::new(),
        ugv_speed_m_s: Range::fixed(0.0),
        ugv_speed_limits_m_s: Range::new(0.0, 1.0),
        ugv_accel_m_s2: Range::fixed(0.0),
        ugv_accel_period_s: Range::fixed(5.0),
        ugv_turn_rate_rad_s: Range::fixed(0.0),
        ugv_turn_flip_period_s: None,
        ugv_start_north_m: Range::fixed(1.5),
        ugv_start_east_m: Range::fixed(0.0),
        ugv_start_heading_rad: Range::fixed(0.0),
        wind_max_speed_m_s: Range::fixed(0.0),
        wind_max_burst_s: 2.0,
        wind_gust_force: false,
        ugv_start_altitude_m: 3.5,
        time_limit_s: 30.0,
        arena_radius_m: 100.0,
        ceiling_m: 15.0,
        success_radius_m: 0.8,
        ugv_start_bearing_rad: None,
        ugv_top_speed_m_s: None,
        setpoint_delay_s: 0.0,
        light_gain: 1.0,
        sensor_noise_std: 0.0,
        exposure_s: 0.0,
    }
}

impl Scenario {
    /// The built-in names, in the order of the paper.
    pub const NAMES: [&'static str; 5] = ["a", "b", "basic", "default", "frontier"];

    /// Test scenario A (paper 4.2.1): straight line at 0.6 m/s, no acceleration, no wind; the
    /// UGV starts 1.5 m north of home heading north.
    pub fn a() -> Self {
        Self {
            name: "a".into(),
            ugv_speed_m_s: Range::fixed(0.6),
            ugv_speed_limits_m_s: Range::new(0.2, 1.0),
            ..still()
        }
    }

    /// Test scenario B (paper 4.2.2): a curved path (a constant 0.1 rad/s, a 6 m radius at
    /// 0.6 m/s; the paper gives no figure), the 0.6 m/s of A as cruise speed, a new random
    /// acceleration in [-0.2, 0.2] m/s^2 every 5 s with the speed kept in [0.2, 1.0] m/s, and
    /// wind up to 0.2 m/s.
    pub fn b() -> Self {
        Self {
            name: "b".into(),
            ugv_accel_m_s2: Range::fixed(0.2),
            ugv_turn_rate_rad_s: Range::fixed(0.1),
            wind_max_speed_m_s: Range::fixed(0.2),
            ..Self::a()
        }
    }

    /// The `basic` task type: UGV speed in [0.2, 1.0] m/s (paper 4.1) on a straight line, from a
    /// start 1.0-1.5 m north and within 0.5 m east of home, any heading.
    pub fn basic() -> Self {
        Self {
            name: "basic".into(),
            ugv_speed_m_s: Range::new(0.2, 1.0),
            ugv_speed_limits_m_s: Range::new(0.2, 1.0),
            ugv_start_north_m: Range::new(1.0, 1.5),
            ugv_start_east_m: Range::new(-0.5, 0.5),
            ugv_start_heading_rad: Range::new(-PI, PI),
            ..still()
        }
    }

    /// The `default` task type: `basic` plus an acceleration magnitude in [0, 0.2] m/s^2
    /// changing every 5 s, and a turn rate of up to 0.3 rad/s (a 0.7-3.3 m radius over the
    /// speed range) whose direction flips every 5 s.
    pub fn default_task() -> Self {
        Self {
            name: "default".into(),
            ugv_accel_m_s2: Range::new(0.0, 0.2),
            ugv_turn_rate_rad_s: Range::new(-0.3, 0.3),
            ugv_turn_flip_period_s: Some(Range::fixed(5.0)),
            ..Self::basic()
        }
    }

    /// The `frontier` task type: `default` plus wind up to 0.3 m/s in bursts of at most 2 s.
    pub fn frontier() -> Self {
        Self {
            name: "frontier".into(),
            wind_max_speed_m_s: Range::new(0.0, 0.3),
            ..Self::default_task()
        }
    }

    /// One curriculum task U = (v_ugv, a_ugv, omega_ugv, v_wind): `frontier` with those four
    /// fixed. `omega_ugv` is signed (positive clockwise seen from above).
    pub fn task(v_ugv_m_s: f64, a_ugv_m_s2: f64, omega_ugv_rad_s: f64, v_wind_m_s: f64) -> Self {
        Self::frontier().with_task(v_ugv_m_s, a_ugv_m_s2, omega_ugv_rad_s, v_wind_m_s)
    }

    /// This scenario with a curriculum task's four parameters fixed (named `task`); the rest
    /// (start pose, gusts, delay, light, ...) stays drawn from its ranges.
    pub fn with_task(
        &self,
        v_ugv_m_s: f64,
        a_ugv_m_s2: f64,
        omega_ugv_rad_s: f64,
        v_wind_m_s: f64,
    ) -> Self {
        Self {
            name: "task".into(),
            ugv_speed_m_s: Range::fixed(v_ugv_m_s),
            ugv_accel_m_s2: Range::fixed(a_ugv_m_s2),
            ugv_turn_rate_rad_s: Range::fixed(omega_ugv_rad_s),
            wind_max_speed_m_s: Range::fixed(v_wind_m_s),
            ..self.clone()
        }
    }

    /// A built-in scenario by name (`a`, `b`, `basic`, `default`, `frontier`).
    pub fn by_name(name: &str) -> Result<Self, ScenarioError> {
        match name {
            "a" => Ok(Self::a()),
            "b" => Ok(Self::b()),
            "basic" => Ok(Self::basic()),
            "default" => Ok(Self::default_task()),
            "frontier" => Ok(Self::frontier()),
            other => Err(ScenarioError::UnknownName(other.to_string())),
        }
    }

    /// A built-in scenario by name, else the scenario file at that path (what `--scenario`
    /// takes in sitl and evaluate, and the Python env's `scenario`).
    pub fn named_or_file(name_or_path: &str) -> Result<Self, ScenarioError> {
        if Self::NAMES.contains(&name_or_path) {
            return Self::by_name(name_or_path);
        }
        let path = Path::new(name_or_path);
        if !path.exists() {
            return Err(ScenarioError::UnknownName(name_or_path.to_string()));
        }
        Self::load(path)
    }

    /// A scenario from TOML text with every field present, validated.
    pub fn from_toml_str(text: &str) -> Result<Self, ScenarioError> {
        let scenario: Self = toml::from_str(text).map_err(|error| ScenarioError::Toml {
            line: error
                .span()
                .map_or(1, |span| 1 + text[..span.start].matches('\n').count()),
            message: error.message().replace('\n', " "),
        })?;
        scenario.validate()?;
        Ok(scenario)
    }

    /// A scenario from a TOML file, validated; errors name the file.
    pub fn load(path: &Path) -> Result<Self, ScenarioError> {
        let text = std::fs::read_to_string(path).map_err(|source| ScenarioError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        Self::from_toml_str(&text).map_err(|problem| ScenarioError::InFile {
            path: path.to_path_buf(),
            problem: Box::new(problem),
        })
    }

    /// The scenario as TOML text that `from_toml_str` reads back.
    pub fn to_toml_string(&self) -> String {
        toml::to_string(self)
            .unwrap_or_else(|error| unreachable!("a scenario is plain TOML: {error}"))
    }

    /// Checks every field against its range of meaning.
    pub fn validate(&self) -> Result<(), ScenarioError> {
        let invalid = |field, problem: String| Err(ScenarioError::Invalid { field, problem });
        let ranges = [
            ("ugv_speed_m_s", self.ugv_speed_m_s, Some(0.0)),
            ("ugv_speed_limits_m_s", self.ugv_speed_limits_m_s, Some(0.0)),
            ("ugv_accel_m_s2", self.ugv_accel_m_s2, Some(0.0)),
            (
                "ugv_accel_period_s",
                self.ugv_accel_period_s,
                Some(f64::MIN_POSITIVE),
            ),
            ("ugv_turn_rate_rad_s", self.ugv_turn_rate_rad_s, None),
            ("ugv_start_north_m", self.ugv_start_north_m, None),
            ("ugv_start_east_m", self.ugv_start_east_m, None),
            ("ugv_start_heading_rad", self.ugv_start_heading_rad, None),
            ("wind_max_speed_m_s", self.wind_max_speed_m_s, Some(0.0)),
        ];
        let flip = self
            .ugv_turn_flip_period_s
            .map(|r| ("ugv_turn_flip_period_s", r, Some(f64::MIN_POSITIVE)));
        let bearing = self
            .ugv_start_bearing_rad
            .map(|r| ("ugv_start_bearing_rad", r, None));
        for (field, range, lowest) in ranges.into_iter().chain(flip).chain(bearing) {
            if !(range.min.is_finite() && range.max.is_finite()) {
                return invalid(
                    field,
                    format!("[{}, {}] is not finite", range.min, range.max),
                );
            }
            if range.min > range.max {
                return invalid(field, format!("min {} > max {}", range.min, range.max));
            }
            if let Some(lowest) = lowest.filter(|&lowest| range.min < lowest) {
                let bound = if lowest > 0.0 { "positive" } else { "negative" };
                let must = if lowest > 0.0 {
                    "must be"
                } else {
                    "must not be"
                };
                return invalid(field, format!("{} {must} {bound}", range.min));
            }
        }
        let limits = self.ugv_speed_limits_m_s;
        // The UGV model clamps its speed at its top speed: a faster scenario would be flown
        // slower than it says.
        let top_m_s = match self.ugv_top_speed_m_s {
            Some(top_m_s) if !(top_m_s.is_finite() && top_m_s > 0.0) => {
                return invalid("ugv_top_speed_m_s", format!("{top_m_s} must be positive"));
            }
            Some(top_m_s) => top_m_s,
            None => UgvParams::default().max_speed_m_s,
        };
        if limits.max > top_m_s {
            let model = match self.ugv_top_speed_m_s {
                Some(_) => "ugv_top_speed_m_s",
                None => "the Husky model; set ugv_top_speed_m_s for a faster vehicle",
            };
            return invalid(
                "ugv_speed_limits_m_s",
                format!(
                    "{} m/s is above the UGV's top speed, {top_m_s} m/s ({model})",
                    limits.max
                ),
            );
        }
        if !(self.light_gain.is_finite() && self.light_gain > 0.0) {
            return invalid(
                "light_gain",
                format!("{} must be positive", self.light_gain),
            );
        }
        let noise = self.sensor_noise_std;
        if !(noise.is_finite() && noise >= 0.0) {
            return invalid("sensor_noise_std", format!("{noise} must not be negative"));
        }
        let exposure_s = self.exposure_s;
        if !(exposure_s.is_finite() && (0.0..=MAX_EXPOSURE_S).contains(&exposure_s)) {
            return invalid(
                "exposure_s",
                format!("{exposure_s} must be in [0, {MAX_EXPOSURE_S}] s"),
            );
        }
        let delay_s = self.setpoint_delay_s;
        if !(delay_s.is_finite() && (0.0..=MAX_SETPOINT_DELAY_S).contains(&delay_s)) {
            return invalid(
                "setpoint_delay_s",
                format!("{delay_s} must be in [0, {MAX_SETPOINT_DELAY_S}] s"),
            );
        }
        if self.ugv_speed_m_s.min < limits.min || self.ugv_speed_m_s.max > limits.max {
            return invalid(
                "ugv_speed_m_s",
                format!(
                    "must lie within ugv_speed_limits_m_s [{}, {}]",
                    limits.min, limits.max
                ),
            );
        }
        let positives = [
            ("wind_max_burst_s", self.wind_max_burst_s),
            ("ugv_start_altitude_m", self.ugv_start_altitude_m),
            ("time_limit_s", self.time_limit_s),
            ("arena_radius_m", self.arena_radius_m),
            ("success_radius_m", self.success_radius_m),
        ];
        for (field, value) in positives {
            if !(value.is_finite() && value > 0.0) {
                return invalid(field, format!("{value} must be positive"));
            }
        }
        if !self.ceiling_m.is_finite() || self.ceiling_m <= self.ugv_start_altitude_m {
            return invalid(
                "ceiling_m",
                format!(
                    "{} must be above ugv_start_altitude_m {}",
                    self.ceiling_m, self.ugv_start_altitude_m
                ),
            );
        }
        Ok(())
    }

    /// One concrete episode, the same for the same seed.
    pub fn sample(&self, seed: u64) -> EpisodeSpec {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(SAMPLER_STREAM);
        let rng = &mut rng;
        let mut spec = EpisodeSpec {
            name: self.name.clone(),
            seed,
            ugv_speed_m_s: self.ugv_speed_m_s.sample(rng),
            ugv_speed_min_m_s: self.ugv_speed_limits_m_s.min,
            ugv_speed_max_m_s: self.ugv_speed_limits_m_s.max,
            ugv_accel_max_m_s2: self.ugv_accel_m_s2.sample(rng),
            ugv_accel_period_s: self.ugv_accel_period_s.sample(rng),
            ugv_turn_rate_rad_s: self.ugv_turn_rate_rad_s.sample(rng),
            ugv_turn_flip_period_s: self.ugv_turn_flip_period_s.map(|r| r.sample(rng)),
            ugv_start_north_m: self.ugv_start_north_m.sample(rng),
            ugv_start_east_m: self.ugv_start_east_m.sample(rng),
            ugv_start_heading_rad: self.ugv_start_heading_rad.sample(rng),
            wind: WindParams {
                max_speed_m_s: self.wind_max_speed_m_s.sample(rng),
                max_burst_s: self.wind_max_burst_s,
                gust_force: self.wind_gust_force,
            },
            ugv_start_altitude_m: self.ugv_start_altitude_m,
            time_limit_s: self.time_limit_s,
            arena_radius_m: self.arena_radius_m,
            ceiling_m: self.ceiling_m,
            success_radius_m: self.success_radius_m,
            ugv_top_speed_m_s: self.ugv_top_speed_m_s,
            setpoint_delay_s: self.setpoint_delay_s,
            light_gain: self.light_gain,
            sensor_noise_std: self.sensor_noise_std,
            exposure_s: self.exposure_s,
        };
        // Drawn last, so that scenarios without it draw as before.
        if let Some(bearing) = self.ugv_start_bearing_rad {
            let (sin, cos) = bearing.sample(rng).sin_cos();
            let (north, east) = (spec.ugv_start_north_m, spec.ugv_start_east_m);
            spec.ugv_start_north_m = cos * north - sin * east;
            spec.ugv_start_east_m = sin * north + cos * east;
        }
        spec
    }
}

/// One concrete episode: every value the world needs, drawn from a `Scenario` (or built
/// directly, e.g. by the curriculum). Units as in `Scenario`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EpisodeSpec {
    /// The scenario's name.
    pub name: String,
    /// The seed the values were drawn with.
    pub seed: u64,
    /// UGV cruise speed, m/s.
    pub ugv_speed_m_s: f64,
    /// Lowest UGV speed under random acceleration, m/s.
    pub ugv_speed_min_m_s: f64,
    /// Highest UGV speed under random acceleration, m/s.
    pub ugv_speed_max_m_s: f64,
    /// Magnitude a of the UGV's random accelerations, drawn in [-a, a] each period, m/s^2.
    pub ugv_accel_max_m_s2: f64,
    /// Time between the UGV's acceleration changes, s.
    pub ugv_accel_period_s: f64,
    /// Initial UGV turn rate, rad/s, positive clockwise seen from above.
    pub ugv_turn_rate_rad_s: f64,
    /// Time between flips of the turn direction, s (None: never).
    pub ugv_turn_flip_period_s: Option<f64>,
    /// UGV start position north of home, m.
    pub ugv_start_north_m: f64,
    /// UGV start position east of home, m.
    pub ugv_start_east_m: f64,
    /// UGV start heading, rad.
    pub ugv_start_heading_rad: f64,
    /// The wind.
    pub wind: WindParams,
    /// Altitude above home at which the UGV starts, m.
    pub ugv_start_altitude_m: f64,
    /// Time limit after the UGV starts, s.
    pub time_limit_s: f64,
    /// Arena radius around home, m.
    pub arena_radius_m: f64,
    /// Ceiling above home, m.
    pub ceiling_m: f64,
    /// Success radius around the marker centre, m.
    pub success_radius_m: f64,
    /// The UGV model's top speed, m/s (None: the world's UGV model's).
    #[serde(default)]
    pub ugv_top_speed_m_s: Option<f64>,
    /// Time between a setpoint and its taking effect, s.
    #[serde(default)]
    pub setpoint_delay_s: f64,
    /// The light's brightness, a factor on the camera's exposure gain.
    #[serde(default = "daylight")]
    pub light_gain: f64,
    /// Sensor noise the light adds, gray levels.
    #[serde(default)]
    pub sensor_noise_std: f64,
    /// The camera's exposure time, s.
    #[serde(default)]
    pub exposure_s: f64,
}

impl EpisodeSpec {
    /// The curriculum task U = (v_ugv, a_ugv, omega_ugv, v_wind) with the start pose drawn from
    /// `seed` (see `Scenario::task`). The cruise speed is clipped to the UGV's [0.2, 1.0] m/s
    /// speed range.
    pub fn task(
        v_ugv_m_s: f64,
        a_ugv_m_s2: f64,
        omega_ugv_rad_s: f64,
        v_wind_m_s: f64,
        seed: u64,
    ) -> Self {
        Scenario::task(v_ugv_m_s, a_ugv_m_s2, omega_ugv_rad_s, v_wind_m_s).sample(seed)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_built_in_scenario_is_valid_and_named() {
        for name in Scenario::NAMES {
            let scenario = Scenario::by_name(name).expect("built-in");
            scenario.validate().expect("valid");
            assert_eq!(scenario.name, name);
        }
        assert!(matches!(
            Scenario::by_name("c"),
            Err(ScenarioError::UnknownName(_))
        ));
    }

    #[test]
    fn toml_round_trip_keeps_every_field() {
        for name in Scenario::NAMES {
            let scenario = Scenario::by_name(name).expect("built-in");
            let text = scenario.to_toml_string();
            assert_eq!(
                Scenario::from_toml_str(&text).expect("reads back"),
                scenario,
                "{text}"
            );
        }
    }

    fn error_of(edit: impl Fn(&str) -> String) -> String {
        let text = edit(&Scenario::frontier().to_toml_string());
        let error = Scenario::from_toml_str(&text)
            .expect_err("must be rejected")
            .to_string();
        assert!(!error.contains('\n'), "not one line: {error}");
        error
    }

    #[test]
    fn bad_files_are_rejected_with_a_clear_line() {
        let min_above_max =
            error_of(|t| t.replace("ugv_speed_m_s = [0.2, 1.0]", "ugv_speed_m_s = [0.9, 0.3]"));
        assert_eq!(min_above_max, "`ugv_speed_m_s`: min 0.9 > max 0.3");
        let negative = error_of(|t| {
            t.replace(
                "wind_max_speed_m_s = [0.0, 0.3]",
                "wind_max_speed_m_s = [-0.1, 0.3]",
            )
        });
        assert_eq!(negative, "`wind_max_speed_m_s`: -0.1 must not be negative");
        let faster_than_the_ugv = error_of(|t| {
            t.replace("ugv_speed_m_s = [0.2, 1.0]", "ugv_speed_m_s = [2.0, 4.5]")
                .replace(
                    "ugv_speed_limits_m_s = [0.2, 1.0]",
                    "ugv_speed_limits_m_s = [2.0, 4.5]",
                )
        });
        assert_eq!(
            faster_than_the_ugv,
            "`ugv_speed_limits_m_s`: 4.5 m/s is above the UGV's top speed, 1 m/s (the Husky \
             model; set ugv_top_speed_m_s for a faster vehicle)"
        );
        let fast = |top: &str| {
            Scenario::frontier().to_toml_string().replace(
                "ugv_speed_limits_m_s = [0.2, 1.0]",
                &format!("ugv_speed_limits_m_s = [0.2, 4.5]\nugv_top_speed_m_s = {top}"),
            )
        };
        let car = Scenario::from_toml_str(&fast("5.0")).expect("a car may drive 4.5 m/s");
        assert_eq!(car.ugv_top_speed_m_s, Some(5.0));
        assert_eq!(car.sample(1).ugv_top_speed_m_s, Some(5.0));
        let slow_car = Scenario::from_toml_str(&fast("4.0")).expect_err("too slow");
        assert_eq!(
            slow_car.to_string(),
            "`ugv_speed_limits_m_s`: 4.5 m/s is above the UGV's top speed, 4 m/s \
             (ugv_top_speed_m_s)"
        );
        let no_car = Scenario::from_toml_str(&fast("-1")).expect_err("negative");
        assert_eq!(
            no_car.to_string(),
            "`ugv_top_speed_m_s`: -1 must be positive"
        );
        let late = error_of(|t| format!("{t}setpoint_delay_s = 3.0\n"));
        assert_eq!(late, "`setpoint_delay_s`: 3 must be in [0, 2] s");
        let dark = error_of(|t| format!("{t}light_gain = 0.0\n"));
        assert_eq!(dark, "`light_gain`: 0 must be positive");
        let long = error_of(|t| format!("{t}exposure_s = 0.5\n"));
        assert_eq!(long, "`exposure_s`: 0.5 must be in [0, 0.033] s");
        let noise = error_of(|t| format!("{t}sensor_noise_std = -2.0\n"));
        assert_eq!(noise, "`sensor_noise_std`: -2 must not be negative");
        let bearing = error_of(|t| format!("{t}ugv_start_bearing_rad = [1.0, -1.0]\n"));
        assert_eq!(bearing, "`ugv_start_bearing_rad`: min 1 > max -1");
        let unknown = error_of(|t| format!("{t}wind_speed = 3\n"));
        assert!(
            unknown.starts_with("line ") && unknown.contains("unknown field `wind_speed`"),
            "{unknown}"
        );
        let missing = error_of(|t| {
            t.lines()
                .filter(|l| !l.starts_with("time_limit_s"))
                .collect::<Vec<_>>()
                .join("\n")
        });
        assert!(
            missing.contains("missing field `time_limit_s`"),
            "{missing}"
        );
        let wrong_type =
            error_of(|t| t.replace("wind_gust_force = false", "wind_gust_force = \"no\""));
        assert!(wrong_type.contains("line "), "{wrong_type}");
        let zero_period = error_of(|t| {
            t.replace(
                "ugv_accel_period_s = [5.0, 5.0]",
                "ugv_accel_period_s = [0.0, 5.0]",
            )
        });
        assert_eq!(zero_period, "`ugv_accel_period_s`: 0 must be positive");
        let low_ceiling = error_of(|t| t.replace("ceiling_m = 15.0", "ceiling_m = 2.0"));
        assert!(low_ceiling.starts_with("`ceiling_m`"), "{low_ceiling}");
        let outside_limits =
            error_of(|t| t.replace("ugv_speed_m_s = [0.2, 1.0]", "ugv_speed_m_s = [0.2, 1.5]"));
        assert!(
            outside_limits.contains("within ugv_speed_limits_m_s"),
            "{outside_limits}"
        );
    }

    #[test]
    fn load_names_the_file() {
        let missing = Scenario::load(Path::new("/nonexistent/scenario.toml")).expect_err("no file");
        assert!(missing
            .to_string()
            .starts_with("cannot read scenario file /nonexistent/scenario.toml"));
        let path =
            std::env::temp_dir().join(format!("sitl-scenario-test-{}.toml", std::process::id()));
        std::fs::write(&path, "name = \"x\"\n").expect("temp file");
        let error = Scenario::load(&path).expect_err("incomplete").to_string();
        std::fs::write(&path, Scenario::b().to_toml_string()).expect("temp file");
        let loaded = Scenario::load(&path);
        std::fs::remove_file(&path).expect("cleanup");
        assert!(
            error.starts_with(&format!("{}: line 1: missing field", path.display())),
            "{error}"
        );
        assert_eq!(loaded.expect("valid file"), Scenario::b());
    }

    #[test]
    fn sampling_is_deterministic_and_within_ranges() {
        let frontier = Scenario::frontier();
        assert_eq!(frontier.sample(5), frontier.sample(5));
        assert_ne!(frontier.sample(5), frontier.sample(6));
        for seed in 0..200 {
            let spec = frontier.sample(seed);
            assert!((0.2..=1.0).contains(&spec.ugv_speed_m_s));
            assert!((0.0..=0.2).contains(&spec.ugv_accel_max_m_s2));
            assert!(spec.ugv_turn_rate_rad_s.abs() <= 0.3);
            assert!((0.0..=0.3).contains(&spec.wind.max_speed_m_s));
            let start_distance_m = spec.ugv_start_north_m.hypot(spec.ugv_start_east_m);
            assert!((1.0..=1.6).contains(&start_distance_m));
        }
        let a = Scenario::a().sample(9);
        assert_eq!(
            (a.ugv_speed_m_s, a.ugv_accel_max_m_s2, a.ugv_turn_rate_rad_s),
            (0.6, 0.0, 0.0)
        );
        assert_eq!(a.wind, WindParams::CALM);
    }

    #[test]
    fn a_start_bearing_turns_the_start_offset_about_home() {
        let around = Scenario {
            ugv_start_north_m: Range::fixed(5.0),
            ugv_start_east_m: Range::fixed(1.0),
            ugv_start_bearing_rad: Some(Range::new(-PI, PI)),
            ..Scenario::b()
        };
        let mut quadrants = [0; 4];
        for seed in 0..200 {
            let spec = around.sample(seed);
            let (n, e) = (spec.ugv_start_north_m, spec.ugv_start_east_m);
            assert!((n.hypot(e) - 26f64.sqrt()).abs() < 1e-9, "{n}, {e}");
            quadrants[usize::from(n < 0.0) * 2 + usize::from(e < 0.0)] += 1;
        }
        assert!(quadrants.iter().all(|&q| q > 30), "{quadrants:?}");
        // A quarter turn clockwise seen from above: north becomes east.
        let quarter = Scenario {
            ugv_start_bearing_rad: Some(Range::fixed(PI / 2.0)),
            ..around.clone()
        };
        let spec = quarter.sample(1);
        assert!((spec.ugv_start_north_m - -1.0).abs() < 1e-9);
        assert!((spec.ugv_start_east_m - 5.0).abs() < 1e-9);
        // Everything else is drawn as without a bearing.
        let unturned = Scenario {
            ugv_start_bearing_rad: None,
            ..around.clone()
        };
        let (a, b) = (around.sample(7), unturned.sample(7));
        assert_eq!(
            (a.ugv_speed_m_s, a.ugv_start_heading_rad, a.wind),
            (b.ugv_speed_m_s, b.ugv_start_heading_rad, b.wind)
        );
        let text = around.to_toml_string();
        assert_eq!(Scenario::from_toml_str(&text).expect("reads back"), around);
    }

    #[test]
    fn a_task_fixes_the_four_curriculum_values() {
        let spec = EpisodeSpec::task(0.7, 0.1, -0.2, 0.25, 3);
        assert_eq!(spec.ugv_speed_m_s, 0.7);
        assert_eq!(spec.ugv_accel_max_m_s2, 0.1);
        assert_eq!(spec.ugv_turn_rate_rad_s, -0.2);
        assert_eq!(spec.wind.max_speed_m_s, 0.25);
        assert_eq!(spec.seed, 3);
        let json = serde_json::to_string(&spec).expect("serialises");
        assert_eq!(
            serde_json::from_str::<EpisodeSpec>(&json).expect("reads back"),
            spec
        );
    }
}
