//! Land-ACL (paper section 3.2, Tables 1-2, Algorithm 1): the automatic curriculum.
//!
//! - Task types (Table 1), in order: `Basic` (UGV speed), `Default` (+ acceleration and turn
//!   rate), `Frontier` (+ wind). Their parameter ranges are sitl's `Scenario::basic`,
//!   `Scenario::default_task` and `Scenario::frontier`, or a scenario file's for a wider
//!   Frontier (`TaskSet`); a task U = (v, a, omega, wind) becomes an episode through
//!   `Scenario::with_task`.
//! - The difficulty discriminator DD (Table 2): U's four parameters, each scaled by its largest
//!   value over all types, -> 15 -> 8 -> 1, LeakyReLU, tanh. Its output z is read as the
//!   success probability P = (tanh z + 1) / 2 and trained with binary cross-entropy on P against
//!   the outcome (1 success, 0 failure) over a bounded buffer of the most recent outcomes
//!   (training and test episodes), so it follows the agent's current skill. (Table 2 lists
//!   three inputs; our Frontier tasks have four parameters, so DD has four.)
//! - Algorithm 1, per training episode: draw U uniformly from the current type's ranges,
//!   randomise it (Gaussian, std `randomize_std` of each range's width) and clip it to the
//!   ranges, and accept it when eta < DD(U) < xi; after `max_draws` draws take the last one.
//!   Every `test_every` training episodes the agent flies `test_episodes` episodes at the
//!   type's critical difficulty (the upper end of every range) without exploration; with at
//!   least `test_successes` successes the type switches to the next one.

use crate::file_param::FileParam;
use crate::nets::{adam, Hidden, Net};
use candle_core::{Device, Tensor};
use candle_nn::{AdamW, Optimizer, VarMap};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};
use sitl::world::{EpisodeSpec, Scenario};
use std::collections::VecDeque;

/// Land-ACL's parameters. `Default`: the paper's structure (Table 2, tests every 10 episodes)
/// and our choices where the paper gives no value (documented per field).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, clap::Args)]
#[serde(deny_unknown_fields, default)]
pub struct LandAclConfig {
    /// Lower bound eta of the accepted success probability (paper: not given; 0.1).
    #[arg(long, default_value_t = 0.1)]
    pub eta: f64,
    /// Upper bound xi of the accepted success probability (paper: not given; 0.9).
    #[arg(long, default_value_t = 0.9)]
    pub xi: f64,
    /// Draws before Algorithm 1 gives up and takes the last task.
    #[arg(long, default_value_t = 50)]
    pub max_draws: usize,
    /// Std of the randomisation of a drawn task, as a fraction of each range's width.
    #[arg(long, default_value_t = 0.1)]
    pub randomize_std: f64,
    /// Training episodes between capability tests (paper 3.2.2: 10).
    #[arg(long, default_value_t = 10)]
    pub test_every: usize,
    /// Episodes m of one capability test.
    #[arg(long, default_value_t = 3)]
    pub test_episodes: usize,
    /// Successes k of the m test episodes that pass the test.
    #[arg(long, default_value_t = 2)]
    pub test_successes: usize,
    /// Outcomes the discriminator's buffer keeps (the most recent).
    #[arg(long, default_value_t = 100)]
    pub dd_buffer: usize,
    /// Discriminator learning rate, Adam.
    #[arg(long, default_value_t = 1e-3)]
    pub dd_lr: f64,
    /// Discriminator updates (full buffer) after every outcome.
    #[arg(long, default_value_t = 20)]
    pub dd_updates: usize,
    /// The Frontier task type's scenario, a scenario file (default: the paper's `frontier`):
    /// its four ranges (UGV speed, acceleration, turn rate, wind) are the type's task
    /// parameters, and the rest of it (start pose, gusts, delay, light, exposure, the UGV's top
    /// speed) goes into every Frontier episode. It is also what `--curriculum none` and the
    /// demonstrations draw from.
    #[arg(long, value_parser = ScenarioFile::parse_arg)]
    #[serde(skip_serializing_if = "Option::is_none")]
    pub frontier: Option<ScenarioFile>,
}

/// A scenario file named in the parameters (serialised as its path).
pub type ScenarioFile = FileParam<Scenario>;

impl Default for LandAclConfig {
    fn default() -> Self {
        Self {
            eta: 0.1,
            xi: 0.9,
            max_draws: 50,
            randomize_std: 0.1,
            test_every: 10,
            test_episodes: 3,
            test_successes: 2,
            dd_buffer: 100,
            dd_lr: 1e-3,
            dd_updates: 20,
            frontier: None,
        }
    }
}

/// A Land-ACL task type (Table 1).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TaskType {
    /// UGV speed only.
    Basic,
    /// + UGV acceleration and turn rate.
    Default,
    /// + wind.
    Frontier,
}

/// The ranges of a task's four parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TaskBounds {
    /// UGV speed, m/s.
    pub v_ugv_m_s: [f64; 2],
    /// UGV acceleration magnitude, m/s^2.
    pub a_ugv_m_s2: [f64; 2],
    /// UGV turn rate, rad/s (signed).
    pub omega_ugv_rad_s: [f64; 2],
    /// Largest wind, m/s.
    pub wind_max_m_s: [f64; 2],
}

impl TaskType {
    /// Every type, easiest first.
    pub const ALL: [TaskType; 3] = [TaskType::Basic, TaskType::Default, TaskType::Frontier];

    /// The lower-case name (`basic`, `default`, `frontier`).
    pub fn name(self) -> &'static str {
        match self {
            TaskType::Basic => "basic",
            TaskType::Default => "default",
            TaskType::Frontier => "frontier",
        }
    }

    /// The next harder type (None after Frontier).
    pub fn next(self) -> Option<TaskType> {
        match self {
            TaskType::Basic => Some(TaskType::Default),
            TaskType::Default => Some(TaskType::Frontier),
            TaskType::Frontier => None,
        }
    }
}

/// The task types' scenarios: `basic` and `default` as in Table 1, `frontier` the paper's or a
/// wider one of the user's (`LandAclConfig::frontier`).
#[derive(Debug, Clone, PartialEq)]
pub struct TaskSet {
    frontier: Scenario,
}

impl TaskSet {
    /// The paper's three types.
    pub fn paper() -> Self {
        Self {
            frontier: Scenario::frontier(),
        }
    }

    /// The types of `config`: its Frontier file's, else the paper's.
    pub fn of(config: &LandAclConfig) -> Self {
        config
            .frontier
            .as_ref()
            .map_or_else(Self::paper, |file| Self {
                frontier: file.value.clone(),
            })
    }

    /// The type's parameter ranges, from its scenario.
    pub fn bounds(&self, task_type: TaskType) -> TaskBounds {
        let of = |s: &Scenario| TaskBounds {
            v_ugv_m_s: s.ugv_speed_m_s.into(),
            a_ugv_m_s2: s.ugv_accel_m_s2.into(),
            omega_ugv_rad_s: s.ugv_turn_rate_rad_s.into(),
            wind_max_m_s: s.wind_max_speed_m_s.into(),
        };
        match task_type {
            TaskType::Basic => of(&Scenario::basic()),
            TaskType::Default => of(&Scenario::default_task()),
            TaskType::Frontier => of(&self.frontier),
        }
    }

    /// The type's critical difficulty: the upper end of every range.
    pub fn critical(&self, task_type: TaskType) -> Task {
        let b = self.bounds(task_type);
        Task {
            v_ugv_m_s: b.v_ugv_m_s[1],
            a_ugv_m_s2: b.a_ugv_m_s2[1],
            omega_ugv_rad_s: b.omega_ugv_rad_s[1],
            wind_max_m_s: b.wind_max_m_s[1],
        }
    }

    /// GetTask of Algorithm 1: a uniform draw from the type's ranges.
    pub fn draw(&self, task_type: TaskType, rng: &mut ChaCha8Rng) -> Task {
        let b = self.bounds(task_type);
        let mut u = |[lo, hi]: [f64; 2]| lo + (hi - lo) * rng.random::<f64>();
        Task {
            v_ugv_m_s: u(b.v_ugv_m_s),
            a_ugv_m_s2: u(b.a_ugv_m_s2),
            omega_ugv_rad_s: u(b.omega_ugv_rad_s),
            wind_max_m_s: u(b.wind_max_m_s),
        }
    }

    /// The episode of a task of `task_type` and `seed` (start pose, wind draws, ... from the
    /// seed): a Frontier task in the Frontier scenario, a `basic` or `default` one in the
    /// paper's (`Scenario::task`), the four parameters fixed.
    pub fn episode(&self, task_type: TaskType, task: &Task, seed: u64) -> EpisodeSpec {
        let base = match task_type {
            TaskType::Frontier => &self.frontier,
            TaskType::Basic | TaskType::Default => &Scenario::frontier(),
        };
        base.with_task(
            task.v_ugv_m_s,
            task.a_ugv_m_s2,
            task.omega_ugv_rad_s,
            task.wind_max_m_s,
        )
        .sample(seed)
    }

    /// The discriminator's input: each parameter over its largest value in any type (|omega|:
    /// the turn direction flips during the episode anyway).
    pub fn features(&self, task: &Task) -> [f32; 4] {
        let all = TaskType::ALL.map(|t| self.bounds(t));
        let scale = |x: f64, range: fn(&TaskBounds) -> [f64; 2]| {
            let largest = all
                .iter()
                .map(|b| {
                    let [lo, hi] = range(b);
                    lo.abs().max(hi.abs())
                })
                .fold(1e-9, f64::max);
            (x / largest) as f32
        };
        [
            scale(task.v_ugv_m_s, |b| b.v_ugv_m_s),
            scale(task.a_ugv_m_s2, |b| b.a_ugv_m_s2),
            scale(task.omega_ugv_rad_s.abs(), |b| b.omega_ugv_rad_s),
            scale(task.wind_max_m_s, |b| b.wind_max_m_s),
        ]
    }
}

/// A task U = (v_ugv, a_ugv, omega_ugv, wind).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Task {
    /// UGV cruise speed, m/s.
    pub v_ugv_m_s: f64,
    /// UGV acceleration magnitude, m/s^2.
    pub a_ugv_m_s2: f64,
    /// UGV turn rate, rad/s, positive clockwise seen from above.
    pub omega_ugv_rad_s: f64,
    /// Largest wind, m/s.
    pub wind_max_m_s: f64,
}

impl Task {
    /// Randomised by N(0, (std_frac * width)^2) per parameter, then clipped to `bounds`.
    fn randomized(&self, bounds: &TaskBounds, std_frac: f64, rng: &mut ChaCha8Rng) -> Task {
        let mut jitter = |x: f64, [lo, hi]: [f64; 2]| {
            let std = std_frac * (hi - lo);
            let noise = Normal::new(0.0, std.max(0.0))
                .map(|n| n.sample(rng))
                .unwrap_or(0.0);
            (x + noise).clamp(lo, hi)
        };
        Task {
            v_ugv_m_s: jitter(self.v_ugv_m_s, bounds.v_ugv_m_s),
            a_ugv_m_s2: jitter(self.a_ugv_m_s2, bounds.a_ugv_m_s2),
            omega_ugv_rad_s: jitter(self.omega_ugv_rad_s, bounds.omega_ugv_rad_s),
            wind_max_m_s: jitter(self.wind_max_m_s, bounds.wind_max_m_s),
        }
    }
}

/// The difficulty discriminator (Table 2) and its bounded buffer of recent outcomes.
pub struct DifficultyDiscriminator {
    net: Net,
    opt: AdamW,
    outcomes: VecDeque<([f32; 4], bool)>,
    capacity: usize,
    device: Device,
}

/// Table 2's leaky slope (PyTorch's default).
const DD_LEAKY_SLOPE: f64 = 0.01;

impl DifficultyDiscriminator {
    /// A new discriminator, weights from `rng`.
    pub fn new(lr: f64, capacity: usize, rng: &mut ChaCha8Rng) -> candle_core::Result<Self> {
        let device = Device::Cpu;
        let varmap = VarMap::new();
        let hidden = Hidden::LeakyRelu {
            negative_slope: DD_LEAKY_SLOPE,
        };
        let net = Net::new(&varmap, "dd", &[4, 15, 8, 1], hidden, rng, &device)?;
        let opt = adam(net.vars(), lr)?;
        Ok(Self {
            net,
            opt,
            outcomes: VecDeque::new(),
            capacity: capacity.max(1),
            device,
        })
    }

    /// P(success) = (tanh DD(U) + 1) / 2, of a task's features (`TaskSet::features`).
    pub fn probability(&self, features: [f32; 4]) -> candle_core::Result<f32> {
        let x = Tensor::new(&[features], &self.device)?;
        let z = self.net.forward(&x)?.tanh()?;
        Ok((z.flatten_all()?.to_vec1::<f32>()?[0] + 1.0) / 2.0)
    }

    /// Keeps an outcome of a task of these features (dropping the oldest past the capacity).
    pub fn record(&mut self, features: [f32; 4], success: bool) {
        if self.outcomes.len() == self.capacity {
            self.outcomes.pop_front();
        }
        self.outcomes.push_back((features, success));
    }

    /// `updates` full-buffer Adam steps on the BCE of P; returns the last loss (NaN if empty).
    pub fn train(&mut self, updates: usize) -> candle_core::Result<f32> {
        if self.outcomes.is_empty() {
            return Ok(f32::NAN);
        }
        let n = self.outcomes.len();
        let x: Vec<f32> = self.outcomes.iter().flat_map(|(f, _)| *f).collect();
        let y: Vec<f32> = self
            .outcomes
            .iter()
            .map(|&(_, s)| if s { 1.0 } else { 0.0 })
            .collect();
        let x = Tensor::from_vec(x, (n, 4), &self.device)?;
        let y = Tensor::from_vec(y, (n, 1), &self.device)?;
        let mut loss_value = f32::NAN;
        for _ in 0..updates {
            // P = sigmoid(u) with u = 2 z, so BCE(P, y) = softplus(u) - y u, computed stably as
            // relu(u) + ln(1 + exp(-|u|)) - y u.
            let u = (self.net.forward(&x)? * 2.0)?;
            let softplus = (u.relu()? + ((u.abs()?.neg()?.exp()? + 1.0)?.log()?))?;
            let loss = (softplus - (&u * &y)?)?.mean_all()?;
            self.opt.backward_step(&loss)?;
            loss_value = loss.to_scalar::<f32>()?;
        }
        Ok(loss_value)
    }
}

/// A task proposed by Algorithm 1.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Proposal {
    /// The type it was drawn from.
    pub task_type: TaskType,
    /// The task.
    pub task: Task,
    /// DD's success probability for it.
    pub probability: f32,
    /// Draws it took (max_draws: none was accepted, the last was taken).
    pub draws: usize,
}

/// Algorithm 1's state: the current type, the discriminator and a random stream.
pub struct LandAcl {
    config: LandAclConfig,
    tasks: TaskSet,
    task_type: TaskType,
    dd: DifficultyDiscriminator,
    rng: ChaCha8Rng,
}

impl LandAcl {
    /// A curriculum starting at `Basic`, seeded.
    pub fn new(config: LandAclConfig, seed: u64) -> candle_core::Result<Self> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let dd = DifficultyDiscriminator::new(config.dd_lr, config.dd_buffer, &mut rng)?;
        Ok(Self {
            tasks: TaskSet::of(&config),
            config,
            task_type: TaskType::Basic,
            dd,
            rng,
        })
    }

    /// The current task type.
    pub fn task_type(&self) -> TaskType {
        self.task_type
    }

    /// The parameters.
    pub fn config(&self) -> &LandAclConfig {
        &self.config
    }

    /// Lines 6-21 of Algorithm 1: draw, randomise, clip, filter by DD.
    pub fn propose(&mut self) -> candle_core::Result<Proposal> {
        let bounds = self.tasks.bounds(self.task_type);
        let draws = self.config.max_draws.max(1);
        let mut last = None;
        for k in 1..=draws {
            let task = self.tasks.draw(self.task_type, &mut self.rng).randomized(
                &bounds,
                self.config.randomize_std,
                &mut self.rng,
            );
            let p = self.probability(&task)?;
            let proposal = Proposal {
                task_type: self.task_type,
                task,
                probability: p,
                draws: k,
            };
            if (p as f64) > self.config.eta && (p as f64) < self.config.xi {
                return Ok(proposal);
            }
            last = Some(proposal);
        }
        Ok(last.expect("at least one draw"))
    }

    /// DD's success probability for `task`.
    pub fn probability(&self, task: &Task) -> candle_core::Result<f32> {
        self.dd.probability(self.tasks.features(task))
    }

    /// Records an outcome and trains DD on the recent ones; returns its loss.
    pub fn record(&mut self, task: &Task, success: bool) -> candle_core::Result<f32> {
        self.dd.record(self.tasks.features(task), success);
        self.dd.train(self.config.dd_updates)
    }

    /// Whether a capability test is due after `episodes_done` training episodes.
    pub fn test_due(&self, episodes_done: usize) -> bool {
        self.config.test_every > 0
            && episodes_done > 0
            && episodes_done.checked_rem(self.config.test_every) == Some(0)
    }

    /// The test task: the current type's critical difficulty.
    pub fn test_task(&self) -> Task {
        self.tasks.critical(self.task_type)
    }

    /// Scores a capability test of `successes` successes; moves to the next type when passed.
    /// Returns whether it passed.
    pub fn finish_test(&mut self, successes: usize) -> bool {
        let passed = successes >= self.config.test_successes;
        if passed {
            if let Some(next) = self.task_type.next() {
                self.task_type = next;
            }
        }
        passed
    }

    /// The task types it draws from.
    pub fn tasks(&self) -> &TaskSet {
        &self.tasks
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    #[test]
    fn task_types_follow_sitl_ranges_and_critical_is_the_upper_end() {
        let tasks = TaskSet::paper();
        let basic = tasks.bounds(TaskType::Basic);
        assert_eq!(basic.v_ugv_m_s, [0.2, 1.0]);
        assert_eq!(basic.a_ugv_m_s2, [0.0, 0.0]);
        assert_eq!(tasks.critical(TaskType::Frontier).wind_max_m_s, 0.3);
        assert_eq!(tasks.critical(TaskType::Default).omega_ugv_rad_s, 0.3);
        let critical = tasks.critical(TaskType::Default);
        let spec = tasks.episode(TaskType::Default, &critical, 5);
        assert_eq!(spec.ugv_speed_m_s, 1.0);
        assert_eq!(spec.ugv_accel_max_m_s2, 0.2);
        assert_eq!(spec.wind.max_speed_m_s, 0.0);
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        for _ in 0..100 {
            let t = tasks.draw(TaskType::Default, &mut rng).randomized(
                &tasks.bounds(TaskType::Default),
                0.5,
                &mut rng,
            );
            assert!(
                (0.2..=1.0).contains(&t.v_ugv_m_s) && (-0.3..=0.3).contains(&t.omega_ugv_rad_s)
            );
            assert_eq!(t.wind_max_m_s, 0.0);
        }
    }

    #[test]
    fn discriminator_learns_that_fast_ugvs_fail() {
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let mut dd = DifficultyDiscriminator::new(1e-2, 200, &mut rng).unwrap();
        let features = |v| {
            TaskSet::paper().features(&Task {
                v_ugv_m_s: v,
                a_ugv_m_s2: 0.0,
                omega_ugv_rad_s: 0.0,
                wind_max_m_s: 0.0,
            })
        };
        for i in 0..200 {
            let v = 0.2 + 0.8 * (i as f64 / 199.0);
            dd.record(features(v), v < 0.6);
        }
        let first = dd.train(1).unwrap();
        let last = dd.train(300).unwrap();
        assert!(last < 0.5 * first, "loss {first} -> {last}");
        let p = |v| dd.probability(features(v)).unwrap();
        assert!(
            p(0.3) > 0.8 && p(0.9) < 0.2,
            "P(0.3) {} P(0.9) {}",
            p(0.3),
            p(0.9)
        );
    }

    #[test]
    fn algorithm_1_filters_by_probability_and_switches_on_a_passed_test() {
        let config = LandAclConfig {
            dd_lr: 1e-2,
            ..LandAclConfig::default()
        };
        let mut acl = LandAcl::new(config, 3).unwrap();
        // Teach DD that every slow UGV succeeds and every fast one fails: accepted tasks must then
        // sit where DD is unsure, in (eta, xi).
        for i in 0..100 {
            let v = 0.2 + 0.8 * (i as f64 / 99.0);
            acl.record(
                &Task {
                    v_ugv_m_s: v,
                    a_ugv_m_s2: 0.0,
                    omega_ugv_rad_s: 0.0,
                    wind_max_m_s: 0.0,
                },
                v < 0.6,
            )
            .unwrap();
        }
        for _ in 0..20 {
            let p = acl.propose().unwrap();
            if p.draws < acl.config().max_draws {
                assert!(p.probability > 0.1 && p.probability < 0.9);
            }
            assert_eq!(p.task_type, TaskType::Basic);
        }
        assert!(!acl.test_due(9) && acl.test_due(10));
        assert!(!acl.finish_test(1));
        assert_eq!(acl.task_type(), TaskType::Basic);
        assert!(acl.finish_test(2));
        assert_eq!(acl.task_type(), TaskType::Default);
        assert_eq!(acl.test_task(), acl.tasks().critical(TaskType::Default));
        acl.finish_test(3);
        acl.finish_test(3);
        assert_eq!(acl.task_type(), TaskType::Frontier);
    }

    #[test]
    fn same_seed_same_proposals() {
        let run = |seed| {
            let mut acl = LandAcl::new(LandAclConfig::default(), seed).unwrap();
            (0..5)
                .map(|_| acl.propose().unwrap().task.v_ugv_m_s.to_bits())
                .collect::<Vec<_>>()
        };
        assert_eq!(run(4), run(4));
        assert_ne!(run(4), run(5));
    }

    #[test]
    fn the_papers_task_set_gives_every_type_the_frontier_episode_of_before() {
        let tasks = TaskSet::paper();
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        for t in TaskType::ALL {
            let task = tasks.draw(t, &mut rng);
            let (v, a, w, wind) = (
                task.v_ugv_m_s,
                task.a_ugv_m_s2,
                task.omega_ugv_rad_s,
                task.wind_max_m_s,
            );
            assert_eq!(
                tasks.episode(t, &task, 11),
                Scenario::task(v, a, w, wind).sample(11)
            );
        }
    }

    #[test]
    fn every_frontier_file_of_the_repository_loads() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../curriculum");
        let mut names = Vec::new();
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            let config = LandAclConfig {
                frontier: Some(ScenarioFile::load(&path).unwrap()),
                ..LandAclConfig::default()
            };
            let tasks = TaskSet::of(&config);
            let task = tasks.critical(TaskType::Frontier);
            assert!(tasks.episode(TaskType::Frontier, &task, 1).time_limit_s > 0.0);
            names.push(path.file_name().unwrap().to_string_lossy().into_owned());
        }
        names.sort();
        assert_eq!(
            names,
            [
                "frontier-car.toml",
                "frontier-speed.toml",
                "frontier-suite.toml",
                "frontier-wide.toml"
            ]
        );
    }

    #[test]
    fn a_frontier_file_widens_the_frontier_alone() {
        let wide = Path::new(env!("CARGO_MANIFEST_DIR")).join("../curriculum/frontier-wide.toml");
        let config = LandAclConfig {
            frontier: Some(ScenarioFile::load(&wide).unwrap()),
            ..LandAclConfig::default()
        };
        let tasks = TaskSet::of(&config);
        assert_eq!(tasks.bounds(TaskType::Frontier).v_ugv_m_s, [0.2, 4.5]);
        assert_eq!(tasks.bounds(TaskType::Frontier).wind_max_m_s, [0.0, 3.0]);
        assert_eq!(tasks.critical(TaskType::Frontier).a_ugv_m_s2, 0.5);
        assert_eq!(
            tasks.bounds(TaskType::Basic),
            TaskSet::paper().bounds(TaskType::Basic)
        );
        // A Frontier episode is the file's, with the task's four parameters.
        let task = tasks.critical(TaskType::Frontier);
        let spec = tasks.episode(TaskType::Frontier, &task, 3);
        assert_eq!(spec.ugv_speed_m_s, 4.5);
        assert_eq!(spec.ugv_top_speed_m_s, Some(5.0));
        assert_eq!(spec.time_limit_s, 60.0);
        assert_eq!(spec.setpoint_delay_s, 0.1);
        // A basic one stays the paper's.
        let basic = tasks.critical(TaskType::Basic);
        let spec = tasks.episode(TaskType::Basic, &basic, 3);
        assert_eq!(spec.time_limit_s, Scenario::frontier().time_limit_s);
        // The discriminator's inputs are scaled by the widest type: the file's 4.5 m/s is 1.
        assert_eq!(tasks.features(&task)[0], 1.0);
        assert_eq!(tasks.features(&basic)[0], (1.0 / 4.5) as f32);
        // The parameters name the file and read it back.
        let text = toml::to_string(&config).unwrap();
        assert!(text.contains("frontier-wide.toml"), "{text}");
        assert_eq!(toml::from_str::<LandAclConfig>(&text).unwrap(), config);
        let missing = toml::from_str::<LandAclConfig>("frontier = \"nowhere.toml\"").unwrap_err();
        assert!(missing.to_string().contains("nowhere.toml"), "{missing}");
    }
}
