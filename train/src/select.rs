//! Keeping a trial's best policy: every `every` training episodes (from episode `from` on) the
//! actor is exported, loaded by the policy runtime (the artifact that ships) and flown without
//! exploration on a fixed validation set: `flights` flights shared evenly by the validation
//! `scenarios` (by default the `basic` and `frontier` task types; any scenario `evaluate`
//! takes), their seeds drawn once per trial from its own stream (not the seeds `evaluate`
//! flies). The snapshot that lands most of them, the lowest
//! mean landing distance breaking a tie and the later snapshot a second tie (the one trained
//! longer), becomes the trial's policy instead of its last actor; the last actor is always a
//! candidate. A snapshot's flights stop as soon as it can no longer land as many as the best
//! one before it: the choice is the one all flights would make.
//!
//! The flights run on a thread of their own while training goes on (a lone run leaves the
//! second core idle); they see only the snapshot, so the choice is the same bit for bit
//! whenever they finish.

use crate::env::{EnvParams, LandingEnv};
use crate::evaluate::{fly_trial, EvaluateError, PolicyPilot};
use policy::onnx::Mlp;
use policy::Contract;
use serde::{Deserialize, Serialize};
use sitl::world::Scenario;
use std::path::Path;
use std::sync::mpsc;
use std::thread::JoinHandle;

/// When and on how many flights the actor is validated. `Default`: never; the trial's policy
/// is its last actor (the paper's).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, clap::Args)]
#[serde(deny_unknown_fields, default)]
pub struct Selection {
    /// Validate the actor every this many training episodes and keep the best (0: keep the
    /// last actor; paper: 0).
    #[arg(long = "select-every", default_value_t = 0)]
    pub every: usize,
    /// The first training episode to validate at (earlier actors are not candidates).
    #[arg(long = "select-from", default_value_t = 0)]
    pub from: usize,
    /// Validation flights per snapshot, shared evenly by the validation scenarios (at least
    /// one each).
    #[arg(long = "select-flights", default_value_t = 20)]
    pub flights: usize,
    /// The scenarios the validation flights fly, comma-separated: task types, `a`, `b` or
    /// scenario files, as `evaluate --scenario` takes them; `NAME:N` gives one N flights (a
    /// scenario without randomness, such as `a`, needs one) and the others share the rest.
    #[arg(long = "select-scenarios", value_delimiter = ',', default_values_t = Selection::default().scenarios)]
    pub scenarios: Vec<String>,
}

impl Default for Selection {
    fn default() -> Self {
        Self {
            every: 0,
            from: 0,
            flights: 20,
            scenarios: vec!["basic".into(), "frontier".into()],
        }
    }
}

impl Selection {
    /// The validation scenarios, each with its flights: a `NAME:N` entry's N, the rest shared
    /// evenly by the others (the later ones take the remainder); why not, in one line.
    pub fn validation_set(&self) -> Result<Vec<(Scenario, usize)>, String> {
        let entries: Vec<(&str, Option<usize>)> = self
            .scenarios
            .iter()
            .map(|entry| {
                let counted = entry
                    .rsplit_once(':')
                    .and_then(|(name, n)| Some((name, n.parse::<usize>().ok()?)));
                counted.map_or((entry.as_str(), None), |(name, n)| (name, Some(n)))
            })
            .collect();
        let fixed: usize = entries.iter().filter_map(|(_, n)| *n).sum();
        let shared = entries.iter().filter(|(_, n)| n.is_none()).count();
        if fixed > self.flights || (shared == 0 && fixed != self.flights) {
            return Err(format!(
                "the scenarios' own flights add up to {fixed}, not the {} flights",
                self.flights
            ));
        }
        let rest = self.flights - fixed;
        if entries.iter().any(|(_, n)| *n == Some(0)) || (shared > 0 && rest < shared) {
            return Err(
                "select_flights must give every validation scenario at least one flight".into(),
            );
        }
        let mut k = 0;
        entries
            .into_iter()
            .map(|(name, n)| {
                let flights = n.unwrap_or_else(|| {
                    k += 1;
                    rest / shared + usize::from(k > shared - rest % shared)
                });
                let scenario = Scenario::named_or_file(name).map_err(|e| e.to_string())?;
                Ok((scenario, flights))
            })
            .collect()
    }

    /// Whether the actor after `episodes_done` training episodes is validated.
    pub fn due(&self, episodes_done: usize) -> bool {
        self.every > 0 && episodes_done >= self.from && episodes_done % self.every == 0
    }
}

/// One snapshot's validation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Validation {
    /// Training episodes done when the snapshot was taken.
    pub episode: usize,
    /// Flights that landed on the marker.
    pub landed: usize,
    /// Flights flown: all of the validation set's, or fewer where the snapshot could no
    /// longer land as many as the best one before it (it is then not chosen).
    pub flights: usize,
    /// Mean horizontal distance from the marker over the landed flights, m (NaN: none).
    pub mean_landing_distance_m: f64,
}

impl Validation {
    /// Whether `self`, validated after `other`, beats it: more landings, then a mean landing
    /// distance no larger.
    pub fn beats(&self, other: &Validation) -> bool {
        match self.landed.cmp(&other.landed) {
            std::cmp::Ordering::Greater => true,
            std::cmp::Ordering::Less => false,
            // NaN (nothing landed) on both sides is a tie too.
            std::cmp::Ordering::Equal => {
                !(self.mean_landing_distance_m > other.mean_landing_distance_m)
            }
        }
    }
}

/// What a trial's validations chose.
#[derive(Debug, Clone)]
pub struct Selected {
    /// Every snapshot's validation and actor, in training order.
    pub snapshots: Vec<(Validation, Mlp)>,
    /// The index in `snapshots` of the best (None: no snapshot was taken).
    pub best: Option<usize>,
}

/// The validation thread of one trial.
pub struct Selector {
    snapshots: mpsc::Sender<(usize, Mlp)>,
    worker: JoinHandle<Result<Selected, EvaluateError>>,
}

impl Selector {
    /// Starts the thread that validates, with the flights of `set` (each scenario with its
    /// number of flights) in `env`, the snapshots sent to it; `seed` fixes the validation
    /// flights. `contract` is the exported policy's.
    pub fn start(
        env: &EnvParams,
        contract: Contract,
        set: Vec<(Scenario, usize)>,
        seed: u64,
    ) -> Result<Self, EvaluateError> {
        let mut env = LandingEnv::new(env.clone())?;
        let (snapshots, received) = mpsc::channel::<(usize, Mlp)>();
        let worker = std::thread::spawn(move || {
            // Scenario k's flights from its own seeds.
            let set: Vec<_> = (0u64..)
                .zip(set)
                .map(|(k, (scenario, n))| (scenario, n, seed ^ (0x5e1ec7 * k)))
                .collect();
            let total: usize = set.iter().map(|(_, n, _)| n).sum();
            let mut selected = Selected {
                snapshots: Vec::new(),
                best: None,
            };
            for (episode, mlp) in received {
                let pilot = |message: String| EvaluateError::Pilot { trial: 0, message };
                let bytes = policy::onnx::to_onnx_bytes(&mlp, &contract)
                    .map_err(|e| pilot(e.to_string()))?;
                let runtime = policy::Policy::from_bytes(&bytes, Path::new("snapshot.onnx"))
                    .map_err(|e| pilot(e.to_string()))?;
                let mut pilot = PolicyPilot(runtime);
                // A snapshot that can no longer land as many flights as the best one so far
                // cannot beat it: its flights stop there.
                let to_beat = selected
                    .best
                    .map_or(0, |best| selected.snapshots[best].0.landed);
                let (mut landed, mut distance_m, mut flown) = (0usize, 0.0, 0usize);
                'flights: for (scenario, n, seed) in &set {
                    for i in 0..*n {
                        if landed + (total - flown) < to_beat {
                            break 'flights;
                        }
                        let trial = fly_trial(
                            &mut env,
                            &mut pilot,
                            scenario,
                            flown,
                            seed.wrapping_add(i as u64),
                        )?;
                        if trial.success() {
                            landed += 1;
                            distance_m += trial.end.landing_distance_m;
                        }
                        flown += 1;
                    }
                }
                let validation = Validation {
                    episode,
                    landed,
                    flights: flown,
                    mean_landing_distance_m: if landed == 0 {
                        f64::NAN
                    } else {
                        distance_m / landed as f64
                    },
                };
                if selected
                    .best
                    .is_none_or(|best| validation.beats(&selected.snapshots[best].0))
                {
                    selected.best = Some(selected.snapshots.len());
                }
                selected.snapshots.push((validation, mlp));
            }
            Ok(selected)
        });
        Ok(Self { snapshots, worker })
    }

    /// Queues the actor after `episode` training episodes for validation.
    pub fn validate(&self, episode: usize, mlp: Mlp) {
        // A worker that stopped has an error, which `finish` returns.
        let _ = self.snapshots.send((episode, mlp));
    }

    /// Waits for the queued validations; what they chose.
    pub fn finish(self) -> Result<Selected, EvaluateError> {
        drop(self.snapshots);
        self.worker
            .join()
            .unwrap_or_else(|panic| std::panic::resume_unwind(panic))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use policy::onnx::{Activation, Dense};
    use sitl::world::Range;

    /// An actor that ignores its observation: the constant action tanh(`bias`).
    fn constant(n_obs: usize, bias: [f32; 3]) -> Mlp {
        let dense = Dense::new(
            vec![0.0; 3 * n_obs],
            bias.to_vec(),
            n_obs,
            3,
            Activation::Tanh,
        );
        Mlp {
            layers: vec![dense.unwrap()],
        }
    }

    #[test]
    fn a_snapshot_that_can_no_longer_beat_the_best_stops_flying_and_the_choice_stands() {
        // A UGV parked under the UAV, and one parked 5 m away: straight down lands on the
        // first only.
        let parked = |north_m: f64| Scenario {
            name: format!("parked {north_m} m"),
            ugv_speed_m_s: Range::fixed(0.0),
            ugv_speed_limits_m_s: Range::new(0.0, 1.0),
            ugv_start_north_m: Range::fixed(north_m),
            ugv_start_east_m: Range::fixed(0.0),
            ugv_start_heading_rad: Range::fixed(0.0),
            ..Scenario::basic()
        };
        let env = EnvParams::default();
        let set = vec![(parked(0.0), 2), (parked(5.0), 2)];
        let selector = Selector::start(&env, env.contract(Default::default()), set, 7).unwrap();
        let n_obs = env.layout.n_values();
        let down = constant(n_obs, [0.0, 0.0, 1.0]);
        // Down and east at tanh(3) x 2 m/s: it lands on neither.
        let astray = constant(n_obs, [0.0, 3.0, 1.0]);
        selector.validate(1, down.clone());
        selector.validate(2, astray);
        selector.validate(3, down);
        let selected = selector.finish().unwrap();
        let flown: Vec<(usize, usize)> = selected
            .snapshots
            .iter()
            .map(|(v, _)| (v.landed, v.flights))
            .collect();
        // The second snapshot stops after its third miss: one flight left cannot make two.
        assert_eq!(flown, [(2, 4), (0, 3), (2, 4)]);
        assert_eq!(selected.best, Some(2), "the later of two equal snapshots");
    }

    fn v(episode: usize, landed: usize, distance_m: f64) -> Validation {
        Validation {
            episode,
            landed,
            flights: 20,
            mean_landing_distance_m: distance_m,
        }
    }

    #[test]
    fn more_landings_win_then_the_closer_landings() {
        assert!(v(2, 12, 0.5).beats(&v(1, 11, 0.1)));
        assert!(!v(2, 11, 0.1).beats(&v(1, 12, 0.5)));
        assert!(v(2, 12, 0.2).beats(&v(1, 12, 0.3)));
        assert!(!v(2, 12, 0.4).beats(&v(1, 12, 0.3)));
        assert!(
            v(2, 12, 0.3).beats(&v(1, 12, 0.3)),
            "a tie goes to the later"
        );
        assert!(v(2, 1, 0.9).beats(&v(1, 0, f64::NAN)));
        assert!(v(2, 0, f64::NAN).beats(&v(1, 0, f64::NAN)));
    }

    #[test]
    fn snapshots_are_due_every_n_episodes_from_the_first_candidate() {
        let s = Selection {
            every: 50,
            from: 100,
            flights: 4,
            ..Selection::default()
        };
        let due: Vec<usize> = (1..=300).filter(|&e| s.due(e)).collect();
        assert_eq!(due, [100, 150, 200, 250, 300]);
        assert!(!(1..=300).any(|e| Selection::default().due(e)));
    }

    #[test]
    fn the_flights_are_shared_by_the_validation_scenarios_the_later_taking_the_rest() {
        let s = |flights, names: &[&str]| Selection {
            flights,
            scenarios: names.iter().map(|n| n.to_string()).collect(),
            ..Selection::default()
        };
        let counts = |s: Selection| -> Vec<(String, usize)> {
            let set = s.validation_set().expect("known scenarios");
            set.into_iter().map(|(sc, n)| (sc.name, n)).collect()
        };
        // The default: as many basic as frontier flights, the odd one frontier.
        assert_eq!(
            counts(s(41, &["basic", "frontier"])),
            [("basic".to_string(), 20), ("frontier".to_string(), 21)]
        );
        assert_eq!(
            counts(s(40, &["basic", "frontier", "b"]))
                .iter()
                .map(|(_, n)| *n)
                .collect::<Vec<_>>(),
            [13, 13, 14]
        );
        let unknown = s(4, &["basic", "nowhere"]).validation_set();
        assert!(unknown.is_err());
        // One flight of scenario a (it has no random element), the rest for b.
        assert_eq!(
            counts(s(41, &["a:1", "b"])),
            [("a".to_string(), 1), ("b".to_string(), 40)]
        );
        assert_eq!(
            counts(s(10, &["basic", "a:3", "frontier"]))
                .iter()
                .map(|(_, n)| *n)
                .collect::<Vec<_>>(),
            [3, 3, 4]
        );
        assert!(s(3, &["a:4", "b"])
            .validation_set()
            .unwrap_err()
            .contains("add up to 4"));
        assert!(
            s(4, &["a:4", "b"]).validation_set().is_err(),
            "b has none left"
        );
        assert!(s(4, &["a:0", "b"]).validation_set().is_err());
        assert!(
            s(40, &["a:1", "b:10"]).validation_set().is_err(),
            "29 flights unused"
        );
    }
}
