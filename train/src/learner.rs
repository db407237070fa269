//! What the training loop needs of a learner, for either algorithm: the choice (`Algo`), the
//! update schedule shared by both (the paper's "10 iterations of 5 updates each time the UAV
//! lands", mini-batches from the replay buffer), and `Learner`, an enum over TD3 and SAC.

use std::path::Path;

use crate::nets::{dense, ExportLayerError};
use crate::normalize::ObsNormalizer;
use crate::replay::{Batch, ReplayBuffer};
use crate::sac::{Sac, SacConfig};
use crate::td3::{Exploration, Td3, Td3Config};
use candle_core::Device;
use candle_nn::{Linear, VarMap};
use policy::onnx::{Activation, Mlp};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// The learning algorithm.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum Algo {
    /// Twin delayed DDPG (paper 2.1).
    Td3,
    /// Soft actor-critic, the paper's other baseline.
    Sac,
}

impl Algo {
    /// The lower-case name (`td3`, `sac`).
    pub fn name(self) -> &'static str {
        match self {
            Algo::Td3 => "td3",
            Algo::Sac => "sac",
        }
    }
}

/// When and how much the learner trains, and its replay buffer. `Default` is the paper's
/// (section 4): mini-batches of 16, 10 iterations of 5 updates whenever an episode ends (the UAV
/// landed or failed), a 32,768-transition buffer.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, clap::Args)]
#[serde(deny_unknown_fields, default)]
pub struct Schedule {
    /// Mini-batch size N (paper 4: 16).
    #[arg(long, default_value_t = 16)]
    pub batch_size: usize,
    /// Replay buffer capacity in transitions (paper 4: 32,768).
    #[arg(long, default_value_t = 32_768)]
    pub replay_capacity: usize,
    /// Training iterations at the end of every episode (paper 4: 10).
    #[arg(long, default_value_t = 10)]
    pub iterations_per_episode: usize,
    /// Gradient updates per iteration (paper 4.1: 5).
    #[arg(long, default_value_t = 5)]
    pub updates_per_iteration: usize,
    /// Further updates at the episode's end per environment step it took (paper: 0; a tuned
    /// preset trains in proportion to the data collected).
    #[arg(long, default_value_t = 0.0)]
    pub updates_per_step: f64,
    /// Run the `updates_per_step` updates while the episode flies instead of at its end: the
    /// updates owed for one batch step of the envs run on a second thread beside the next
    /// batch step (paper: no). As many updates, less wall time on more than one core; the
    /// actor acts with every update of the steps before, and a step's updates draw from the
    /// replay buffer as it was before that step.
    #[arg(long, default_value_t = false, action = clap::ArgAction::Set)]
    pub updates_during_episode: bool,
    /// Environment steps at the start of a trial with uniformly random actions instead of the
    /// policy's (paper: none given; 0).
    #[arg(long, default_value_t = 0)]
    pub random_steps: usize,
    /// No update until the replay buffer holds this many transitions (SB3's
    /// `learning_starts`; paper: none given, 0). For a run that starts from a checkpoint
    /// (`--init`) with `--random-steps 0`: its first updates would otherwise draw their
    /// batches from the first few transitions alone.
    #[arg(long, default_value_t = 0)]
    pub learning_starts: usize,
    /// Asymmetric actor-critic (Pinto et al. 2018): the replay buffer also stores the
    /// simulator's true relative state (`LandingEnv::privileged`) and the critics see it beside
    /// the observation; the actor, and so the exported policy, sees the observation only
    /// (paper: no).
    #[arg(long, default_value_t = false, action = clap::ArgAction::Set)]
    pub privileged_critic: bool,
    /// Normalise the observations by their running mean and standard deviation (`normalize`
    /// module; folded into the exported actor's first layer) (paper: no).
    #[arg(long, default_value_t = false, action = clap::ArgAction::Set)]
    pub normalize_observations: bool,
    /// Environments flying episodes side by side, stepped as one batch (`VecEnv`); each
    /// episode's updates follow its end (paper: one env).
    #[arg(long, default_value_t = 1)]
    pub envs: usize,
    /// Threads stepping them (the results do not depend on it; default 1).
    #[arg(long, default_value_t = 1)]
    pub env_threads: usize,
    /// Steps n of the returns the replay buffer stores (`replay::NStep`): the discounted sum
    /// of n rewards, then the bootstrapped value (paper: 1).
    #[arg(long, default_value_t = 1)]
    pub n_step: usize,
    /// Factor on every reward the learner stores (the returns in metrics.csv stay unscaled);
    /// the optimal policy is the same, the critics' targets smaller (paper: 1).
    #[arg(long, default_value_t = 1.0)]
    pub reward_scale: f32,
}

impl Default for Schedule {
    fn default() -> Self {
        Self {
            batch_size: 16,
            replay_capacity: 32_768,
            iterations_per_episode: 10,
            updates_per_iteration: 5,
            updates_per_step: 0.0,
            updates_during_episode: false,
            random_steps: 0,
            learning_starts: 0,
            privileged_critic: false,
            normalize_observations: false,
            envs: 1,
            env_threads: 1,
            n_step: 1,
            reward_scale: 1.0,
        }
    }
}

impl Schedule {
    /// Whether a replay buffer of `replay_len` transitions is trained on (`learning_starts`).
    pub fn learns_from(&self, replay_len: usize) -> bool {
        replay_len >= self.learning_starts
    }

    /// Gradient updates to run after an episode of `episode_steps` steps.
    pub fn updates_after_episode(&self, episode_steps: usize) -> usize {
        let per_step = if self.updates_during_episode {
            0
        } else {
            (self.updates_per_step * episode_steps as f64).round() as usize
        };
        self.iterations_per_episode * self.updates_per_iteration + per_step
    }
}

/// Mean losses over a burst of updates.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct BurstLosses {
    /// Updates run.
    pub updates: usize,
    /// Updates that moved the actor.
    pub actor_updates: usize,
    /// Mean critic loss (NaN without updates).
    pub critic: f32,
    /// Mean actor loss over the updates that moved the actor (NaN without one).
    pub actor: f32,
}

impl BurstLosses {
    /// The losses of this burst and `later` as of one burst.
    pub fn merged(self, later: Self) -> Self {
        let mean = |a: f32, n_a: usize, b: f32, n_b: usize| match (n_a, n_b) {
            (0, 0) => f32::NAN,
            (0, _) => b,
            (_, 0) => a,
            _ => ((a as f64 * n_a as f64 + b as f64 * n_b as f64) / (n_a + n_b) as f64) as f32,
        };
        Self {
            updates: self.updates + later.updates,
            actor_updates: self.actor_updates + later.actor_updates,
            critic: mean(self.critic, self.updates, later.critic, later.updates),
            actor: mean(
                self.actor,
                self.actor_updates,
                later.actor,
                later.actor_updates,
            ),
        }
    }
}

/// The algorithm's learner.
enum Algorithm {
    Td3(Td3),
    Sac(Sac),
}

/// A TD3 or SAC learner, behind the few calls the training loop makes, with the observation
/// normalisation when it has one (`normalize` module docs).
pub struct Learner {
    algorithm: Algorithm,
    normalizer: Option<ObsNormalizer>,
}

impl Learner {
    /// A TD3 learner whose actor sees `n_obs` values and critics `n_critic_obs`.
    pub fn td3(
        config: Td3Config,
        n_obs: usize,
        n_critic_obs: usize,
        n_act: usize,
        seed: u64,
    ) -> candle_core::Result<Self> {
        Ok(Self {
            algorithm: Algorithm::Td3(Td3::new(config, n_obs, n_critic_obs, n_act, seed)?),
            normalizer: None,
        })
    }

    /// A SAC learner whose actor sees `n_obs` values and critics `n_critic_obs`.
    pub fn sac(
        config: SacConfig,
        n_obs: usize,
        n_critic_obs: usize,
        n_act: usize,
        seed: u64,
    ) -> candle_core::Result<Self> {
        Ok(Self {
            algorithm: Algorithm::Sac(Sac::new(config, n_obs, n_critic_obs, n_act, seed)?),
            normalizer: None,
        })
    }

    /// The learner with its observations normalised, over `n_critic_obs` values (the actor's
    /// are the leading ones).
    pub fn normalizing(self, n_critic_obs: usize) -> Self {
        Self {
            normalizer: Some(ObsNormalizer::new(n_critic_obs)),
            ..self
        }
    }

    /// Adds an observation (the critic's) to the normalisation's statistics, if it has one.
    pub fn observe(&mut self, critic_obs: &[f32]) {
        if let Some(n) = &mut self.normalizer {
            n.update(critic_obs);
        }
    }

    /// The action in [-1, 1]^n for one observation; exploring (TD3: `explore`'s noise, SAC: a
    /// sample) or not (`None`).
    pub fn act(
        &mut self,
        obs: &[f32],
        explore: Option<&mut Exploration>,
    ) -> candle_core::Result<Vec<f32>> {
        let normalized;
        let obs = match &self.normalizer {
            Some(n) => {
                normalized = n.apply(obs);
                &normalized
            }
            None => obs,
        };
        match &mut self.algorithm {
            Algorithm::Td3(l) => l.act(obs, explore),
            Algorithm::Sac(l) => l.act(obs, explore.is_some()),
        }
    }

    /// Sets what changes over the run for training `progress` (0 at the first episode, 1 at
    /// the last) done: TD3's exploration noise ([`Td3::anneal`]); nothing for SAC.
    pub fn anneal(&mut self, progress: f64) {
        if let Algorithm::Td3(l) = &mut self.algorithm {
            l.anneal(progress);
        }
    }

    /// `batch` as the networks see it: normalised if the learner normalises.
    fn prepare(&self, batch: Batch) -> candle_core::Result<Batch> {
        let Some(n) = &self.normalizer else {
            return Ok(batch);
        };
        Ok(Batch {
            obs: n.apply_tensor(&batch.obs)?,
            next_obs: n.apply_tensor(&batch.next_obs)?,
            critic_obs: n.apply_tensor(&batch.critic_obs)?,
            next_critic_obs: n.apply_tensor(&batch.next_critic_obs)?,
            ..batch
        })
    }

    /// `updates` updates on mini-batches of `batch_size` drawn from `replay` with `rng`. With
    /// `bc = Some((demos, alpha))` (TD3 only) every update also draws a mini-batch of
    /// demonstrations and the actor follows TD3+BC with weight `alpha` (`td3` module docs).
    pub fn train(
        &mut self,
        replay: &ReplayBuffer,
        bc: Option<(&ReplayBuffer, f64)>,
        batch_size: usize,
        updates: usize,
        rng: &mut ChaCha8Rng,
    ) -> candle_core::Result<BurstLosses> {
        let device = Device::Cpu;
        let (mut critic, mut actor, mut n, mut n_actor) = (0f64, 0f64, 0usize, 0usize);
        for _ in 0..updates {
            let Some(batch) = replay.sample(batch_size, rng, &device)? else {
                break;
            };
            let batch = self.prepare(batch)?;
            let demos = match bc {
                Some((demos, alpha)) => match demos.sample(batch_size, rng, &device)? {
                    Some(batch) => Some((self.prepare(batch)?, alpha)),
                    None => None,
                },
                None => None,
            };
            let (c, a) = match &mut self.algorithm {
                Algorithm::Td3(l) => {
                    let losses = l.update(&batch, demos.as_ref().map(|(b, a)| (b, *a)))?;
                    (losses.critic, losses.actor)
                }
                Algorithm::Sac(l) if demos.is_none() => {
                    let losses = l.update(&batch)?;
                    (losses.critic, losses.actor)
                }
                Algorithm::Sac(_) => {
                    candle_core::bail!("learning from demonstrations is implemented for TD3 only")
                }
            };
            critic += c as f64;
            n += 1;
            if let Some(a) = a {
                actor += a as f64;
                n_actor += 1;
            }
        }
        let mean = |sum: f64, k: usize| {
            if k == 0 {
                f32::NAN
            } else {
                (sum / k as f64) as f32
            }
        };
        Ok(BurstLosses {
            updates: n,
            actor_updates: n_actor,
            critic: mean(critic, n),
            actor: mean(actor, n_actor),
        })
    }

    /// The deployed policy's layers in order; ReLU between them and tanh after the last. They
    /// take normalised observations when the learner normalises ([`Learner::policy_mlp`]
    /// folds that in).
    pub fn policy_layers(&self) -> Vec<&Linear> {
        match &self.algorithm {
            Algorithm::Td3(l) => l.actor().layers().iter().collect(),
            Algorithm::Sac(l) => l.deployed_layers(),
        }
    }

    /// The deployed policy as an exportable network on raw observations: ReLU hidden layers,
    /// tanh output, the normalisation folded into the first layer.
    pub fn policy_mlp(&self) -> Result<Mlp, ExportLayerError> {
        let layers = self.policy_layers();
        let last = layers.len().saturating_sub(1);
        let layers = layers
            .iter()
            .enumerate()
            .map(|(i, l)| {
                dense(
                    l,
                    if i == last {
                        Activation::Tanh
                    } else {
                        Activation::Relu
                    },
                )
            })
            .collect::<Result<Vec<_>, _>>()?;
        let mut mlp = Mlp { layers };
        if let (Some(n), Some(first)) = (&self.normalizer, mlp.layers.first_mut()) {
            n.fold_into(first);
        }
        Ok(mlp)
    }

    /// Sets every network to the parameters of checkpoint `path` (as [`Learner::varmap`]
    /// saves it); why not, in one line: a file that cannot be read, a parameter it lacks or
    /// holds in another shape.
    pub fn load(&self, path: &Path) -> Result<(), String> {
        // The first line of candle's message: what follows is its backtrace, if it took one.
        let first_line =
            |e: candle_core::Error| e.to_string().lines().next().unwrap_or_default().to_string();
        let saved = candle_core::safetensors::load(path, &Device::Cpu).map_err(first_line)?;
        let vars = self
            .varmap()
            .data()
            .lock()
            .unwrap_or_else(|e| e.into_inner());
        for (name, var) in vars.iter() {
            let value = saved
                .get(name)
                .ok_or_else(|| format!("it holds no `{name}`"))?;
            if value.dims() != var.dims() {
                return Err(format!(
                    "`{name}` is {:?} there and {:?} here (other networks)",
                    value.dims(),
                    var.dims()
                ));
            }
            var.set(value)
                .map_err(|e| format!("`{name}`: {}", first_line(e)))?;
        }
        Ok(())
    }

    /// Every parameter, for a checkpoint.
    pub fn varmap(&self) -> &VarMap {
        match &self.algorithm {
            Algorithm::Td3(l) => l.varmap(),
            Algorithm::Sac(l) => l.varmap(),
        }
    }
}

#[cfg(test)]
mod tests {
    //! A toy problem: a 1-D point at x in [-1, 1] moves by 0.2 a per step and is paid -|x|; the
    //! best policy drives it to 0. Learning must raise the deterministic return, seeded.
    use super::*;
    use rand::{Rng, SeedableRng};

    const STEPS: usize = 15;

    fn toy_step(x: f32, a: f32) -> (f32, f32) {
        let next = (x + 0.2 * a).clamp(-1.0, 1.0);
        (next, -next.abs())
    }

    /// Mean deterministic return from fixed starts.
    fn evaluate(learner: &mut Learner) -> f32 {
        let starts = [-0.9f32, -0.5, -0.2, 0.3, 0.7, 1.0];
        let mut total = 0.0;
        for &x0 in &starts {
            let mut x = x0;
            for _ in 0..STEPS {
                let a = learner.act(&[x], None).unwrap()[0];
                let (next, r) = toy_step(x, a);
                total += r;
                x = next;
            }
        }
        total / starts.len() as f32
    }

    /// Trains for `episodes` toy episodes; returns the deterministic return before and after and
    /// the final policy's actions at a few points (for determinism checks).
    fn run(mut learner: Learner, episodes: usize, seed: u64) -> (f32, f32, Vec<f32>) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut replay = ReplayBuffer::new(10_000, 1, 1);
        let before = evaluate(&mut learner);
        for _ in 0..episodes {
            let mut x: f32 = rng.random_range(-1.0..1.0);
            let mut exploration = Exploration::default();
            for _ in 0..STEPS {
                let a = learner.act(&[x], Some(&mut exploration)).unwrap()[0];
                let (next, r) = toy_step(x, a);
                replay.push(&[x], &[a], r, &[next], 0.99);
                x = next;
            }
            learner.train(&replay, None, 64, 30, &mut rng).unwrap();
        }
        let after = evaluate(&mut learner);
        let probe = [-0.8f32, 0.0, 0.8]
            .iter()
            .map(|&x| learner.act(&[x], None).unwrap()[0])
            .collect();
        (before, after, probe)
    }

    fn td3() -> Learner {
        let config = Td3Config {
            actor_lr: 1e-3,
            hidden: vec![32, 32],
            ..Td3Config::default()
        };
        Learner::td3(config, 1, 1, 1, 3).unwrap()
    }

    fn sac() -> Learner {
        let config = SacConfig {
            actor_lr: 1e-3,
            hidden: vec![32, 32],
            initial_alpha: 0.1,
            ..SacConfig::default()
        };
        Learner::sac(config, 1, 1, 1, 3).unwrap()
    }

    #[test]
    fn td3_learns_the_toy_problem() {
        let (before, after, probe) = run(td3(), 40, 1);
        // Optimal is about -0.9 (the mean start distance shrinking 0.2 a step); sitting still ~ -8.
        assert!(
            after > -2.0 && after > before + 1.0,
            "before {before}, after {after}"
        );
        assert!(
            probe[0] > 0.5 && probe[2] < -0.5,
            "moves towards 0: {probe:?}"
        );
    }

    #[test]
    fn sac_learns_the_toy_problem() {
        let (before, after, probe) = run(sac(), 40, 1);
        assert!(
            after > -2.0 && after > before + 1.0,
            "before {before}, after {after}"
        );
        assert!(
            probe[0] > 0.5 && probe[2] < -0.5,
            "moves towards 0: {probe:?}"
        );
    }

    #[test]
    fn same_seed_same_run_bit_for_bit() {
        for make in [td3 as fn() -> Learner, sac] {
            let a = run(make(), 3, 9);
            let b = run(make(), 3, 9);
            assert_eq!(a.2, b.2);
            assert_eq!(a.1.to_bits(), b.1.to_bits());
            let c = run(make(), 3, 10);
            assert_ne!(a.2, c.2, "another seed draws other batches");
        }
    }

    #[test]
    fn exported_policy_is_the_deterministic_actor() {
        for mut learner in [td3(), sac()] {
            let mlp = learner.policy_mlp().unwrap();
            for x in [-0.7f32, 0.1, 0.9] {
                let want = learner.act(&[x], None).unwrap();
                let got = mlp.forward(&[x]);
                assert_eq!(got.len(), 1);
                assert!((got[0] - want[0]).abs() < 1e-5, "{got:?} vs {want:?}");
            }
        }
    }

    #[test]
    fn schedule_counts_the_papers_updates() {
        let paper = Schedule::default();
        assert_eq!(paper.updates_after_episode(300), 50);
        let more = Schedule {
            updates_per_step: 0.5,
            ..paper
        };
        assert_eq!(more.updates_after_episode(300), 200);
        let during = Schedule {
            updates_during_episode: true,
            ..more
        };
        assert_eq!(
            during.updates_after_episode(300),
            50,
            "the rest ran in flight"
        );
    }

    #[test]
    fn merged_losses_weigh_each_burst_by_its_updates() {
        let a = BurstLosses {
            updates: 3,
            actor_updates: 1,
            critic: 1.0,
            actor: 4.0,
        };
        let b = BurstLosses {
            updates: 1,
            actor_updates: 0,
            critic: 5.0,
            actor: f32::NAN,
        };
        let m = a.merged(b);
        assert_eq!((m.updates, m.actor_updates), (4, 1));
        assert_eq!((m.critic, m.actor), (2.0, 4.0));
        let none = BurstLosses::default().merged(BurstLosses::default());
        assert!(none.critic.is_nan() && none.actor.is_nan());
    }
}
