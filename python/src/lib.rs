//! `uav_ugv_landing._native`: the Rust landing environment (`train::env::LandingEnv`: the
//! world, the rendered camera, the LVS and the observation the companion builds) and its
//! batched `VecEnv`, for the Gymnasium wrappers in `uav_ugv_landing`. Observations and actions
//! cross as lists of floats (a batch's observations as one buffer of little-endian f32), the
//! camera frame as its grey bytes; every step runs with the GIL released.

use pyo3::exceptions::{PyIndexError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyBytes;
use sitl::world::{EndReason, EpisodeEnd, Scenario};
use train::env::{EnvParams, LandingEnv, Step};
use train::learner::Algo;
use train::report::serde_name;
use train::run::{Curriculum, TrainConfig};
use train::vec_env::VecEnv;

fn invalid(e: impl std::fmt::Display) -> PyErr {
    PyValueError::new_err(e.to_string())
}

/// `preset`'s environment (a `train` preset: paper, scratch, fast), with the fields of the JSON
/// object `overrides` in place of its own (the layout of train's `[env]` section).
fn env_params(preset: &str, overrides: &str) -> PyResult<EnvParams> {
    let bad = |e: &dyn std::fmt::Display| invalid(format!("env parameters: {e}"));
    let base = TrainConfig::preset(preset, Algo::Td3, Curriculum::LandAcl)
        .map_err(invalid)?
        .env;
    let mut table = toml::Table::try_from(&base).map_err(invalid)?;
    let over: serde_json::Value = serde_json::from_str(overrides).map_err(|e| bad(&e))?;
    train::run::merge(
        &mut table,
        toml::Table::try_from(over).map_err(|e| bad(&e))?,
    );
    let params: EnvParams = toml::Value::Table(table)
        .try_into()
        .map_err(|e: toml::de::Error| bad(&e.message()))?;
    params.validate().map_err(invalid)?;
    Ok(params)
}

/// A built-in scenario's name (a, b, basic, default, frontier) or a scenario TOML file.
fn load_scenario(name_or_path: &str) -> PyResult<Scenario> {
    Scenario::named_or_file(name_or_path).map_err(invalid)
}

/// What Gymnasium's step returns besides the observation: (reward, terminated, truncated,
/// outcome, reason, landing distance). A timeout truncates; every other end terminates.
type Transition = (f32, bool, bool, Option<String>, Option<String>, f64);

fn transition(step: &Step) -> Transition {
    let end: Option<&EpisodeEnd> = step.end.as_ref();
    let timeout = end.is_some_and(|e| e.reason == EndReason::Timeout);
    (
        step.reward,
        end.is_some() && !timeout,
        timeout,
        end.map(|e| serde_name(e.outcome)),
        end.map(|e| serde_name(e.reason)),
        end.map_or(f64::NAN, |e| e.landing_distance_m),
    )
}

fn action(values: &[f32]) -> PyResult<[f32; 3]> {
    match values {
        [n, e, d] if values.iter().all(|v| v.is_finite()) => Ok([*n, *e, *d]),
        _ => Err(invalid(format!(
            "an action is 3 finite values (north, east, down in [-1, 1]), not {values:?}"
        ))),
    }
}

/// An exported policy (ONNX with its contract), run by the companion's runtime (tract).
#[pyclass(module = "uav_ugv_landing._native")]
struct Policy {
    policy: policy::Policy,
}

#[pymethods]
impl Policy {
    #[new]
    fn new(path: std::path::PathBuf) -> PyResult<Self> {
        Ok(Self {
            policy: policy::Policy::load(&path).map_err(invalid)?,
        })
    }

    /// The action in [-1, 1]^3 for one observation.
    fn act(&self, py: Python<'_>, obs: Vec<f32>) -> PyResult<[f32; 3]> {
        let policy = &self.policy;
        py.detach(|| policy.act(&obs)).map_err(invalid)
    }

    /// The env parameters its contract asks for, as JSON (train's `[env]` section).
    #[getter]
    fn env_json(&self) -> PyResult<String> {
        let params = EnvParams::from_contract(self.policy.contract()).map_err(invalid)?;
        serde_json::to_string(&params).map_err(invalid)
    }
}

/// One landing environment.
#[pyclass(module = "uav_ugv_landing._native")]
struct Env {
    env: LandingEnv,
    scenario: Scenario,
}

#[pymethods]
impl Env {
    /// `scenario`: a built-in name or a TOML file; `preset`: the train preset whose env it
    /// is; `overrides`: a JSON object of env fields to change.
    #[new]
    #[pyo3(signature = (scenario = "frontier", preset = "scratch", overrides = "{}"))]
    fn new(scenario: &str, preset: &str, overrides: &str) -> PyResult<Self> {
        let params = env_params(preset, overrides)?;
        Ok(Self {
            scenario: load_scenario(scenario)?,
            env: LandingEnv::new(params).map_err(invalid)?,
        })
    }

    /// Length of an observation.
    #[getter]
    fn n_obs(&self) -> usize {
        self.env.n_obs()
    }

    /// The names of the observation's values, in order (with units where they have one).
    #[getter]
    fn fields(&self) -> Vec<&'static str> {
        self.env.params().layout.fields().to_vec()
    }

    /// The range [low, high] of each value of the observation.
    #[getter]
    fn bounds(&self) -> Vec<[f32; 2]> {
        self.env.params().layout.bounds()
    }

    /// The env's parameters as JSON (train's `[env]` section).
    #[getter]
    fn params_json(&self) -> PyResult<String> {
        serde_json::to_string(self.env.params()).map_err(invalid)
    }

    /// A new episode of the scenario drawn with `seed`; its first observation.
    fn reset(&mut self, py: Python<'_>, seed: u64) -> Vec<f32> {
        let spec = self.scenario.sample(seed);
        let env = &mut self.env;
        py.detach(|| env.reset(&spec, seed))
    }

    /// One control step: (observation, reward, terminated, truncated, outcome, reason,
    /// landing distance m).
    #[allow(clippy::type_complexity)]
    fn step(
        &mut self,
        py: Python<'_>,
        values: Vec<f32>,
    ) -> PyResult<(
        Vec<f32>,
        f32,
        bool,
        bool,
        Option<String>,
        Option<String>,
        f64,
    )> {
        let a = action(&values)?;
        let env = &mut self.env;
        let step = py.detach(|| env.step(a));
        let (reward, terminated, truncated, outcome, reason, distance) = transition(&step);
        Ok((
            step.obs, reward, terminated, truncated, outcome, reason, distance,
        ))
    }

    /// The last camera frame: (grey bytes, width, height).
    fn frame<'py>(&mut self, py: Python<'py>) -> (Bound<'py, PyBytes>, u32, u32) {
        let frame = self.env.frame();
        let (w, h) = frame.dimensions();
        (PyBytes::new(py, frame.as_raw()), w, h)
    }
}

/// N landing environments stepped as one batch over `threads` threads.
#[pyclass(module = "uav_ugv_landing._native")]
struct BatchEnv {
    envs: VecEnv,
    scenario: Scenario,
}

#[pymethods]
impl BatchEnv {
    #[new]
    #[pyo3(signature = (n, threads = 1, scenario = "frontier", preset = "scratch", overrides = "{}"))]
    fn new(
        n: usize,
        threads: usize,
        scenario: &str,
        preset: &str,
        overrides: &str,
    ) -> PyResult<Self> {
        if n == 0 || threads == 0 {
            return Err(invalid("n and threads must be at least 1"));
        }
        let params = env_params(preset, overrides)?;
        Ok(Self {
            scenario: load_scenario(scenario)?,
            envs: VecEnv::new(&params, n, threads).map_err(invalid)?,
        })
    }

    #[getter]
    fn n_obs(&self) -> usize {
        self.envs.env(0).n_obs()
    }

    /// The range [low, high] of each value of an observation.
    #[getter]
    fn bounds(&self) -> Vec<[f32; 2]> {
        self.envs.env(0).params().layout.bounds()
    }

    /// Resets env `i` to an episode drawn with `seed`; its first observation.
    fn reset(&mut self, py: Python<'_>, i: usize, seed: u64) -> PyResult<Vec<f32>> {
        if i >= self.envs.len() {
            return Err(PyIndexError::new_err(format!(
                "no env {i} of {}",
                self.envs.len()
            )));
        }
        let spec = self.scenario.sample(seed);
        let envs = &mut self.envs;
        Ok(py.detach(|| envs.reset(i, &spec, seed)))
    }

    /// One step of every env with its row of `actions` (n x 3, row-major): the observations
    /// (n x n_obs little-endian f32) and one (reward, terminated, truncated, outcome, reason,
    /// landing distance m) per env.
    fn step<'py>(
        &mut self,
        py: Python<'py>,
        actions: Vec<f32>,
    ) -> PyResult<(Bound<'py, PyBytes>, Vec<Transition>)> {
        let n = self.envs.len();
        if actions.len() != 3 * n {
            return Err(invalid(format!(
                "{} action values for {n} envs (3 each)",
                actions.len()
            )));
        }
        let actions = actions
            .chunks(3)
            .map(action)
            .collect::<PyResult<Vec<_>>>()?;
        let envs = &mut self.envs;
        let steps = py.detach(|| envs.step(&actions));
        let obs: Vec<u8> = steps
            .iter()
            .flat_map(|s| s.obs.iter().flat_map(|v| v.to_le_bytes()))
            .collect();
        Ok((
            PyBytes::new(py, &obs),
            steps.iter().map(transition).collect(),
        ))
    }
}

#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<Env>()?;
    m.add_class::<Policy>()?;
    m.add_class::<BatchEnv>()?;
    m.add("SCENARIOS", Scenario::NAMES.to_vec())?;
    Ok(())
}
