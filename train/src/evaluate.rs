//! Evaluation: fly seeded trials of a scenario through the env with a pilot (an ONNX policy
//! through the companion's runtime, or the PID baseline), and measure what the paper reports:
//! Table 3 (mean distance and velocity error, UAV against the UGV's marker, horizontal, averaged
//! over the descent: every control step from the UGV's start to the end) and Table 4 (landing
//! distance mean and standard deviation over the trials that touched down, success rate).
//!
//! Trial i flies `scenario.sample(seed + i)` with world seed `seed + i`. Trials run on
//! `threads` threads, each with its own env and pilot; every trial's result depends only on its
//! seed, so the results do not depend on the thread count.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;

use nalgebra::{Vector2, Vector3};
use serde::Serialize;
use sitl::world::{EndReason, EpisodeEnd, Outcome, Scenario};

use crate::baseline::{PidController, PidParams};
use crate::env::{EnvError, EnvParams, LandingEnv};
use crate::report::serde_name;

/// Why an evaluation failed.
#[derive(Debug, thiserror::Error)]
pub enum EvaluateError {
    #[error("{0}")]
    Env(#[from] EnvError),
    #[error("the pilot failed in trial {trial}: {message}")]
    Pilot { trial: usize, message: String },
    #[error("trials must be at least 1")]
    NoTrials,
}

/// Who flies.
pub trait Pilot {
    /// Forgets the last flight.
    fn reset(&mut self);
    /// The action in [-1, 1]^3 for this step.
    fn act(&mut self, env: &LandingEnv, obs: &[f32]) -> Result<[f32; 3], String>;
}

/// The PID baseline as a pilot, reading what the companion would get from PX4.
pub struct PidPilot(pub PidController);

impl PidPilot {
    /// The baseline for `env`'s camera, control rate and action map.
    pub fn new(params: PidParams, env: &EnvParams) -> Self {
        Self(PidController::new(
            params,
            env.camera.pinhole(),
            env.action_map(),
            env.control_dt_s(),
        ))
    }
}

/// The PID baseline's env and gains as the command line gives them: `--action-scale N,E,D`
/// (m/s at a full command) and `--pid-params FILE` (TOML), each absent for the defaults. The
/// errors are one line naming the flag.
pub fn pid_setup(
    action_scale_m_s: Option<&[f32]>,
    pid_params: Option<&Path>,
) -> Result<(EnvParams, PidParams), String> {
    let mut env = EnvParams::default();
    if let Some(scale) = action_scale_m_s {
        env.action_scale_m_s = match *scale {
            [n, e, d] if [n, e, d].iter().all(|v| v.is_finite() && *v > 0.0) => [n, e, d],
            _ => return Err("--action-scale takes three speeds > 0, N,E,D in m/s".into()),
        };
    }
    let pid = match pid_params {
        Some(path) => PidParams::load(path).map_err(|e| format!("--pid-params: {e}"))?,
        None => PidParams::default(),
    };
    Ok((env, pid))
}

impl Pilot for PidPilot {
    fn reset(&mut self) {
        self.0.reset();
    }
    fn act(&mut self, env: &LandingEnv, _obs: &[f32]) -> Result<[f32; 3], String> {
        Ok(self.0.act(env.lvs_output(), &env.vehicle()))
    }
}

/// An exported policy as a pilot, run by the companion's runtime (tract): the deployed artifact.
pub struct PolicyPilot(pub policy::Policy);

impl Pilot for PolicyPilot {
    fn reset(&mut self) {}
    fn act(&mut self, _env: &LandingEnv, obs: &[f32]) -> Result<[f32; 3], String> {
        self.0.act(obs).map_err(|e| e.to_string())
    }
}

/// One control step of a trial, as measured (truth, not estimates).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Sample {
    /// Time since the UGV started, s.
    pub t_s: f64,
    /// The UAV's position, NED m.
    pub uav_ned_m: Vector3<f64>,
    /// The marker centre's position, NED m.
    pub marker_ned_m: Vector3<f64>,
    /// UAV horizontal position minus the marker's, NED m.
    pub distance_error_m: Vector2<f64>,
    /// UAV horizontal velocity minus the UGV's, NED m/s.
    pub velocity_error_m_s: Vector2<f64>,
}

/// One trial.
#[derive(Clone, Debug)]
pub struct Trial {
    pub index: usize,
    pub seed: u64,
    pub end: EpisodeEnd,
    /// From the UGV's start (the first observation) to the end.
    pub samples: Vec<Sample>,
    /// The touchdown point relative to the marker in the UGV's frame (forward, right), m.
    pub landing_offset_fr_m: Option<[f64; 2]>,
}

/// Mean absolute x, y and mean norm of a 2-vector series.
fn mean_abs(values: impl Iterator<Item = Vector2<f64>>) -> [f64; 3] {
    let (mut sum, mut n) = ([0.0; 3], 0usize);
    for v in values {
        sum[0] += v.x.abs();
        sum[1] += v.y.abs();
        sum[2] += v.norm();
        n += 1;
    }
    sum.map(|s| if n == 0 { f64::NAN } else { s / n as f64 })
}

impl Trial {
    /// Mean |error x|, |error y| and |error| over the descent, m.
    pub fn distance_error_m(&self) -> [f64; 3] {
        mean_abs(self.samples.iter().map(|s| s.distance_error_m))
    }

    /// Mean |error x|, |error y| and |error| of the velocity over the descent, m/s.
    pub fn velocity_error_m_s(&self) -> [f64; 3] {
        mean_abs(self.samples.iter().map(|s| s.velocity_error_m_s))
    }

    /// Time from the UGV's start to the end, s.
    pub fn duration_s(&self) -> f64 {
        self.samples.last().map_or(0.0, |s| s.t_s)
    }

    pub fn success(&self) -> bool {
        self.end.outcome == Outcome::Success
    }
}

fn sample(env: &LandingEnv, start_s: f64) -> Sample {
    let world = env.world();
    let uav = world.uav();
    let marker = world.marker_position_ned_m();
    Sample {
        t_s: world.t_s() - start_s,
        uav_ned_m: uav.position_ned_m,
        marker_ned_m: marker,
        distance_error_m: (uav.position_ned_m - marker).xy(),
        velocity_error_m_s: (uav.velocity_ned_m_s - world.ugv().velocity_ned_m_s()).xy(),
    }
}

/// Flies one trial.
pub fn fly_trial(
    env: &mut LandingEnv,
    pilot: &mut dyn Pilot,
    scenario: &Scenario,
    index: usize,
    seed: u64,
) -> Result<Trial, EvaluateError> {
    pilot.reset();
    let mut obs = env.reset(&scenario.sample(seed), seed);
    let start_s = env.world().t_s();
    let mut samples = vec![sample(env, start_s)];
    // The world ends every episode by its time limit; reset may already have ended it.
    let end = loop {
        if let Some(end) = env.world().episode_end() {
            break end;
        }
        let action = pilot
            .act(env, &obs)
            .map_err(|message| EvaluateError::Pilot {
                trial: index,
                message,
            })?;
        let step = env.step(action);
        obs = step.obs;
        samples.push(sample(env, start_s));
    };
    let landing_offset_fr_m = matches!(
        end.reason,
        EndReason::LandedOnMarker | EndReason::LandedOffMarker | EndReason::LandedOnGround
    )
    .then(|| {
        let world = env.world();
        let offset = world.uav().position_ned_m - world.marker_position_ned_m();
        let (sin, cos) = world.ugv().heading_rad.sin_cos();
        [
            offset.x * cos + offset.y * sin,
            -offset.x * sin + offset.y * cos,
        ]
    });
    Ok(Trial {
        index,
        seed,
        end,
        samples,
        landing_offset_fr_m,
    })
}

/// Flies `trials` trials (trial i: seed `seed + i`) on `threads` threads; each thread builds
/// its env from `env_params` with the scenario's own time limit (as sitl flies it; the env's
/// `max_episode_s` is training's) and its pilot with `make_pilot`. Results in trial order;
/// `progress` is called after each trial.
pub fn run_trials<P: Pilot>(
    env_params: &EnvParams,
    scenario: &Scenario,
    trials: usize,
    seed: u64,
    threads: usize,
    make_pilot: &(dyn Fn() -> Result<P, String> + Sync),
    progress: &(dyn Fn() + Sync),
) -> Result<Vec<Trial>, EvaluateError> {
    if trials == 0 {
        return Err(EvaluateError::NoTrials);
    }
    let env_params = EnvParams {
        max_episode_s: scenario.time_limit_s,
        ..env_params.clone()
    };
    let next = AtomicUsize::new(0);
    let results: Mutex<Vec<Option<Trial>>> = Mutex::new(vec![None; trials]);
    let worker = || -> Result<(), EvaluateError> {
        let mut env = LandingEnv::new(env_params.clone())?;
        let mut pilot =
            make_pilot().map_err(|message| EvaluateError::Pilot { trial: 0, message })?;
        loop {
            let index = next.fetch_add(1, Ordering::Relaxed);
            if index >= trials {
                return Ok(());
            }
            let trial_seed = seed.wrapping_add(index as u64);
            let trial = fly_trial(&mut env, &mut pilot, scenario, index, trial_seed)?;
            results.lock().unwrap_or_else(|e| e.into_inner())[index] = Some(trial);
            progress();
        }
    };
    let threads = threads.clamp(1, trials);
    std::thread::scope(|scope| {
        let handles: Vec<_> = (0..threads).map(|_| scope.spawn(worker)).collect();
        handles
            .into_iter()
            .map(|h| {
                h.join()
                    .unwrap_or_else(|panic| std::panic::resume_unwind(panic))
            })
            .collect::<Result<Vec<()>, _>>()
    })?;
    Ok(results
        .into_inner()
        .unwrap_or_else(|e| e.into_inner())
        .into_iter()
        .flatten()
        .collect())
}

/// Mean and standard deviation (population).
#[derive(Serialize, Clone, Copy, Debug, PartialEq)]
pub struct MeanStd {
    pub mean: Option<f64>,
    pub std: Option<f64>,
}

/// x, y and total.
#[derive(Serialize, Clone, Copy, Debug, PartialEq)]
pub struct Xyz {
    pub x: Option<f64>,
    pub y: Option<f64>,
    pub total: Option<f64>,
}

/// The paper's Tables 3 and 4 for one scenario: what `evaluate --json` prints. Values that have
/// no sample (e.g. a landing distance without a touchdown) are null.
#[derive(Serialize, Clone, Debug, PartialEq)]
pub struct Summary {
    pub scenario: String,
    pub trials: usize,
    pub successes: usize,
    pub success_rate: f64,
    /// Over the trials that touched down (plate or ground).
    pub landing_distance_m: MeanStd,
    /// Mean over trials of each trial's mean over its descent.
    pub distance_error_m: Xyz,
    pub velocity_error_m_s: Xyz,
    /// Over the successful trials, from the UGV's start.
    pub mean_time_to_land_s: Option<f64>,
    /// How the other trials ended: the end reason's name and its count, most frequent first.
    pub failures: Vec<(String, usize)>,
}

fn finite(x: f64) -> Option<f64> {
    x.is_finite().then_some(x)
}

fn mean(values: &[f64]) -> Option<f64> {
    finite(values.iter().sum::<f64>() / values.len() as f64)
}

impl Summary {
    pub fn of(scenario: &str, trials: &[Trial]) -> Self {
        let successes = trials.iter().filter(|t| t.success()).count();
        let distances: Vec<f64> = trials
            .iter()
            .map(|t| t.end.landing_distance_m)
            .filter(|d| d.is_finite())
            .collect();
        let distance_mean = mean(&distances);
        let distance_std = distance_mean.and_then(|m| {
            let var = distances.iter().map(|d| (d - m).powi(2)).sum::<f64>();
            finite((var / distances.len() as f64).sqrt())
        });
        let xyz = |per_trial: &dyn Fn(&Trial) -> [f64; 3]| {
            let all: Vec<[f64; 3]> = trials.iter().map(per_trial).collect();
            let axis = |i: usize| {
                let v: Vec<f64> = all.iter().map(|a| a[i]).filter(|x| x.is_finite()).collect();
                mean(&v)
            };
            Xyz {
                x: axis(0),
                y: axis(1),
                total: axis(2),
            }
        };
        let times: Vec<f64> = trials
            .iter()
            .filter(|t| t.success())
            .map(Trial::duration_s)
            .collect();
        let mut counts = BTreeMap::<String, usize>::new();
        for trial in trials.iter().filter(|t| !t.success()) {
            *counts.entry(serde_name(trial.end.reason)).or_default() += 1;
        }
        // By name, then (a stable sort) the most frequent first.
        let mut failures: Vec<(String, usize)> = counts.into_iter().collect();
        failures.sort_by(|a, b| b.1.cmp(&a.1));
        Summary {
            scenario: scenario.to_string(),
            trials: trials.len(),
            successes,
            success_rate: successes as f64 / trials.len().max(1) as f64,
            landing_distance_m: MeanStd {
                mean: distance_mean,
                std: distance_std,
            },
            distance_error_m: xyz(&Trial::distance_error_m),
            velocity_error_m_s: xyz(&Trial::velocity_error_m_s),
            mean_time_to_land_s: mean(&times),
            failures,
        }
    }

    /// The failures as `reason count, ...` (`-` without any).
    fn failures_text(&self) -> String {
        if self.failures.is_empty() {
            return "-".to_string();
        }
        let parts: Vec<String> = self
            .failures
            .iter()
            .map(|(reason, count)| format!("{reason} {count}"))
            .collect();
        parts.join(", ")
    }

    /// One Markdown table of a suite's scenarios: success, landing distance, time to land and
    /// the failures' reasons per scenario.
    pub fn suite_table(pilot: &str, summaries: &[Summary]) -> String {
        let f = |x: Option<f64>| x.map_or("-".to_string(), |x| format!("{x:.3}"));
        let mut out = format!("Suite - {pilot}\n\n");
        out.push_str(
            "| scenario | trials | success | landing distance m, mean (sigma) | time to land s | failures |\n\
             |---|---|---|---|---|---|\n",
        );
        for s in summaries {
            out.push_str(&format!(
                "| {} | {} | {:.1} % | {} ({}) | {} | {} |\n",
                s.scenario,
                s.trials,
                100.0 * s.success_rate,
                f(s.landing_distance_m.mean),
                f(s.landing_distance_m.std),
                f(s.mean_time_to_land_s),
                s.failures_text()
            ));
        }
        out
    }

    /// Tables 3 and 4 as text.
    pub fn tables(&self, pilot: &str) -> String {
        let f = |x: Option<f64>| x.map_or("-".to_string(), |x| format!("{x:.3}"));
        let d = &self.distance_error_m;
        let v = &self.velocity_error_m_s;
        let mut out = String::new();
        out.push_str(&format!(
            "Scenario {} - {} - {} trials\n\n",
            self.scenario, pilot, self.trials
        ));
        out.push_str("Table 3: mean errors over the descent (UAV - UGV marker, horizontal)\n");
        out.push_str("                      x        y    total\n");
        out.push_str(&format!(
            "distance (m)   {:>8} {:>8} {:>8}\n",
            f(d.x),
            f(d.y),
            f(d.total)
        ));
        out.push_str(&format!(
            "velocity (m/s) {:>8} {:>8} {:>8}\n\n",
            f(v.x),
            f(v.y),
            f(v.total)
        ));
        out.push_str("Table 4: landing\n");
        out.push_str(&format!(
            "landing distance (m)  mean {}  sigma {}\n",
            f(self.landing_distance_m.mean),
            f(self.landing_distance_m.std)
        ));
        out.push_str(&format!(
            "success rate          {:.1} % ({} of {})\n",
            100.0 * self.success_rate,
            self.successes,
            self.trials
        ));
        out.push_str(&format!(
            "mean time to land (s) {}\n",
            f(self.mean_time_to_land_s)
        ));
        out.push_str(&format!("failures              {}\n", self.failures_text()));
        out
    }
}

/// `trials.csv`: one row per trial.
pub fn write_trials_csv(path: &Path, trials: &[Trial]) -> std::io::Result<()> {
    use std::fmt::Write as _;
    let mut text = String::from(
        "trial,seed,outcome,reason,landing_distance_m,landing_forward_m,landing_right_m,\
         duration_s,distance_error_x_m,distance_error_y_m,distance_error_m,\
         velocity_error_x_m_s,velocity_error_y_m_s,velocity_error_m_s\n",
    );
    let reason = |r: EndReason| {
        serde_json::to_value(r)
            .ok()
            .and_then(|v| v.as_str().map(str::to_string))
            .unwrap_or_default()
    };
    for t in trials {
        let [fwd, right] = t.landing_offset_fr_m.unwrap_or([f64::NAN; 2]);
        let d = t.distance_error_m();
        let v = t.velocity_error_m_s();
        let outcome = if t.success() { "success" } else { "failure" };
        let _ = writeln!(
            text,
            "{},{},{},{},{:.4},{:.4},{:.4},{:.2},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4}",
            t.index,
            t.seed,
            outcome,
            reason(t.end.reason),
            t.end.landing_distance_m,
            fwd,
            right,
            t.duration_s(),
            d[0],
            d[1],
            d[2],
            v[0],
            v[1],
            v[2]
        );
    }
    std::fs::write(path, text)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn summary(trials: usize, threads: usize) -> Result<(Vec<Trial>, Summary), EvaluateError> {
        let env = EnvParams::default();
        let make = || Ok(PidPilot::new(PidParams::default(), &env));
        let trials = run_trials(&env, &Scenario::b(), trials, 7, threads, &make, &|| {})?;
        let summary = Summary::of("b", &trials);
        Ok((trials, summary))
    }

    #[test]
    fn results_do_not_depend_on_the_thread_count_and_add_up() {
        let (trials, one) = summary(2, 1).expect("flies");
        let (_, two) = summary(2, 2).expect("flies");
        assert_eq!(one, two);
        assert_eq!(one.trials, 2);
        assert_eq!(trials.iter().map(|t| t.seed).collect::<Vec<_>>(), [7, 8]);
        assert_eq!(one.successes, trials.iter().filter(|t| t.success()).count());
        for t in &trials {
            assert_eq!(t.samples[0].t_s, 0.0);
            assert!(t.samples.windows(2).all(|w| w[1].t_s > w[0].t_s));
            let [x, y, total] = t.distance_error_m();
            assert!(x <= total + 1e-12 && y <= total + 1e-12 && total > 0.0);
        }
        let text = one.tables("PID");
        assert!(
            text.contains("Table 3") && text.contains("success rate"),
            "{text}"
        );
        let json = serde_json::to_value(&one).expect("serialises");
        for key in [
            "scenario",
            "trials",
            "successes",
            "success_rate",
            "landing_distance_m",
            "distance_error_m",
            "velocity_error_m_s",
            "mean_time_to_land_s",
            "failures",
        ] {
            assert!(json.get(key).is_some(), "{key}: {json}");
        }
        assert!(matches!(summary(0, 1), Err(EvaluateError::NoTrials)));
    }

    /// Holds its position: every flight times out.
    struct Hover;

    impl Pilot for Hover {
        fn reset(&mut self) {}
        fn act(&mut self, _env: &LandingEnv, _obs: &[f32]) -> Result<[f32; 3], String> {
            Ok([0.0; 3])
        }
    }

    #[test]
    fn a_trial_ends_at_its_scenarios_time_limit_not_the_training_envs() {
        // The built-in scenarios end where training's episodes do.
        assert_eq!(
            EnvParams::default().max_episode_s,
            Scenario::a().time_limit_s
        );
        let env = EnvParams {
            max_episode_s: 5.0,
            ..EnvParams::default()
        };
        for time_limit_s in [2.0, 8.0] {
            let scenario = Scenario {
                time_limit_s,
                ..Scenario::a()
            };
            let trials = run_trials(&env, &scenario, 1, 3, 1, &|| Ok(Hover), &|| {}).unwrap();
            assert_eq!(trials[0].end.reason, EndReason::Timeout);
            let duration_s = trials[0].duration_s();
            assert!(
                (duration_s - time_limit_s).abs() <= env.control_dt_s() + 1e-9,
                "{duration_s} s against {time_limit_s} s"
            );
        }
    }

    #[test]
    fn a_summary_of_constructed_trials_has_the_right_statistics() {
        let trial = |reason, landing_distance_m, errors: [f64; 2]| Trial {
            index: 0,
            seed: 0,
            end: EpisodeEnd {
                outcome: if reason == EndReason::LandedOnMarker {
                    Outcome::Success
                } else {
                    Outcome::Failure
                },
                reason,
                landing_distance_m,
                t_s: 12.0,
            },
            samples: errors
                .iter()
                .enumerate()
                .map(|(k, &e)| Sample {
                    t_s: k as f64,
                    uav_ned_m: Vector3::zeros(),
                    marker_ned_m: Vector3::zeros(),
                    distance_error_m: Vector2::new(e, -e),
                    velocity_error_m_s: Vector2::new(0.0, e),
                })
                .collect(),
            landing_offset_fr_m: None,
        };
        let trials = [
            trial(EndReason::LandedOnMarker, 0.2, [1.0, 3.0]),
            trial(EndReason::LandedOnGround, 0.6, [2.0, 2.0]),
            trial(EndReason::Timeout, f64::NAN, [0.0, 0.0]),
            trial(EndReason::Timeout, f64::NAN, [0.0, 0.0]),
        ];
        let s = Summary::of("a", &trials);
        assert_eq!((s.successes, s.success_rate), (1, 0.25));
        assert_eq!(s.landing_distance_m.mean, Some(0.4));
        assert!((s.landing_distance_m.std.expect("two") - 0.2).abs() < 1e-12);
        assert_eq!(s.distance_error_m.x, Some(1.0));
        assert!((s.distance_error_m.total.expect("some") - 2f64.sqrt()).abs() < 1e-12);
        assert_eq!(s.velocity_error_m_s.x, Some(0.0));
        assert_eq!(s.mean_time_to_land_s, Some(1.0));
        assert_eq!(
            s.failures,
            [
                ("timeout".to_string(), 2),
                ("landed_on_ground".to_string(), 1)
            ]
        );
        assert!(s
            .tables("PID")
            .contains("failures              timeout 2, landed_on_ground 1"));
        let table = Summary::suite_table("PID", &[s]);
        assert!(
            table.contains(
                "| a | 4 | 25.0 % | 0.400 (0.200) | 1.000 | timeout 2, landed_on_ground 1 |"
            ),
            "{table}"
        );
    }
}
