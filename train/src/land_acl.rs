//! Land-ACL (paper section 3.2, Tables 1-2, Algorithm 1): the automatic curriculum.
//!
//! - Task types (Table 1), in order: `Basic` (UGV speed), `Default` (+ acceleration and turn
//!   rate), `Frontier` (+ wind). Their parameter ranges are sitl's `Scenario::basic`,
//!   `Scenario::default_task` and `Scenario::frontier`; a task U = (v, a, omega, wind) becomes an
//!   episode through `Scenario::task`.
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
}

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

    /// The type's scenario in sitl.
    pub fn scenario(self) -> Scenario {
        match self {
            TaskType::Basic => Scenario::basic(),
            TaskType::Default => Scenario::default_task(),
            TaskType::Frontier => Scenario::frontier(),
        }
    }

    /// The type's parameter ranges, from its scenario.
    pub fn bounds(self) -> TaskBounds {
        let s = self.scenario();
        TaskBounds {
            v_ugv_m_s: s.ugv_speed_m_s.into(),
            a_ugv_m_s2: s.ugv_accel_m_s2.into(),
            omega_ugv_rad_s: s.ugv_turn_rate_rad_s.into(),
            wind_max_m_s: s.wind_max_speed_m_s.into(),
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

    /// The critical difficulty: the upper end of every range.
    pub fn critical(self) -> Task {
        let b = self.bounds();
        Task {
            v_ugv_m_s: b.v_ugv_m_s[1],
            a_ugv_m_s2: b.a_ugv_m_s2[1],
            omega_ugv_rad_s: b.omega_ugv_rad_s[1],
            wind_max_m_s: b.wind_max_m_s[1],
        }
    }

    /// GetTask of Algorithm 1: a uniform draw from the ranges.
    pub fn draw(self, rng: &mut ChaCha8Rng) -> Task {
        let b = self.bounds();
        let mut u = |[lo, hi]: [f64; 2]| lo + (hi - lo) * rng.random::<f64>();
        Task {
            v_ugv_m_s: u(b.v_ugv_m_s),
            a_ugv_m_s2: u(b.a_ugv_m_s2),
            omega_ugv_rad_s: u(b.omega_ugv_rad_s),
            wind_max_m_s: u(b.wind_max_m_s),
        }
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
    /// The episode this task and `seed` give (start pose, wind draws, ... from the seed).
    pub fn episode(&self, seed: u64) -> EpisodeSpec {
        Scenario::task(
            self.v_ugv_m_s,
            self.a_ugv_m_s2,
            self.omega_ugv_rad_s,
            self.wind_max_m_s,
        )
        .sample(seed)
    }

    /// The discriminator's input: each parameter over its largest value in any type (|omega|:
    /// the turn direction flips during the episode anyway).
    pub fn features(&self) -> [f32; 4] {
        let f = TaskType::Frontier.bounds();
        let scale = |x: f64, [lo, hi]: [f64; 2]| (x / lo.abs().max(hi.abs()).max(1e-9)) as f32;
        [
            scale(self.v_ugv_m_s, f.v_ugv_m_s),
            scale(self.a_ugv_m_s2, f.a_ugv_m_s2),
            scale(self.omega_ugv_rad_s.abs(), f.omega_ugv_rad_s),
            scale(self.wind_max_m_s, f.wind_max_m_s),
        ]
    }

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

    /// P(success) = (tanh DD(U) + 1) / 2.
    pub fn probability(&self, task: &Task) -> candle_core::Result<f32> {
        let x = Tensor::new(&[task.features()], &self.device)?;
        let z = self.net.forward(&x)?.tanh()?;
        Ok((z.flatten_all()?.to_vec1::<f32>()?[0] + 1.0) / 2.0)
    }

    /// Keeps an outcome (dropping the oldest past the capacity).
    pub fn record(&mut self, task: &Task, success: bool) {
        if self.outcomes.len() == self.capacity {
            self.outcomes.pop_front();
        }
        self.outcomes.push_back((task.features(), success));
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
        let bounds = self.task_type.bounds();
        let draws = self.config.max_draws.max(1);
        let mut last = None;
        for k in 1..=draws {
            let task = self.task_type.draw(&mut self.rng).randomized(
                &bounds,
                self.config.randomize_std,
                &mut self.rng,
            );
            let p = self.dd.probability(&task)?;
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

    /// Records an outcome and trains DD on the recent ones; returns its loss.
    pub fn record(&mut self, task: &Task, success: bool) -> candle_core::Result<f32> {
        self.dd.record(task, success);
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
        self.task_type.critical()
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

    /// The discriminator.
    pub fn discriminator(&self) -> &DifficultyDiscriminator {
        &self.dd
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn task_types_follow_sitl_ranges_and_critical_is_the_upper_end() {
        let basic = TaskType::Basic.bounds();
        assert_eq!(basic.v_ugv_m_s, [0.2, 1.0]);
        assert_eq!(basic.a_ugv_m_s2, [0.0, 0.0]);
        assert_eq!(TaskType::Frontier.critical().wind_max_m_s, 0.3);
        assert_eq!(TaskType::Default.critical().omega_ugv_rad_s, 0.3);
        let spec = TaskType::Default.critical().episode(5);
        assert_eq!(spec.ugv_speed_m_s, 1.0);
        assert_eq!(spec.ugv_accel_max_m_s2, 0.2);
        assert_eq!(spec.wind.max_speed_m_s, 0.0);
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        for _ in 0..100 {
            let t = TaskType::Default.draw(&mut rng).randomized(
                &TaskType::Default.bounds(),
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
        for i in 0..200 {
            let v = 0.2 + 0.8 * (i as f64 / 199.0);
            dd.record(
                &Task {
                    v_ugv_m_s: v,
                    a_ugv_m_s2: 0.0,
                    omega_ugv_rad_s: 0.0,
                    wind_max_m_s: 0.0,
                },
                v < 0.6,
            );
        }
        let first = dd.train(1).unwrap();
        let last = dd.train(300).unwrap();
        assert!(last < 0.5 * first, "loss {first} -> {last}");
        let p = |v| {
            dd.probability(&Task {
                v_ugv_m_s: v,
                a_ugv_m_s2: 0.0,
                omega_ugv_rad_s: 0.0,
                wind_max_m_s: 0.0,
            })
            .unwrap()
        };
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
        assert_eq!(acl.test_task(), TaskType::Default.critical());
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
}
