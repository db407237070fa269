//! The training loop of one trial: episodes in the landing environment, the learner trained at
//! every episode's end (the paper's schedule), tasks from Land-ACL or straight from the
//! Frontier distribution, and one `EpisodeRecord` per episode for the caller to log.
//!
//! Seeds: trial i of a run with seed S uses S + i. From it come, on separate ChaCha streams, the
//! learner's weights and noise, the replay sampling, the curriculum, the episode seeds and the
//! warm-up actions, so the same seed gives the same trial bit for bit.

use crate::env::{EnvError, EnvParams, LandingEnv};
use crate::land_acl::{LandAcl, LandAclConfig, Task, TaskType};
use crate::learner::{Algo, Learner, Schedule};
use crate::replay::ReplayBuffer;
use crate::sac::SacConfig;
use crate::td3::Td3Config;
use rand::{Rng, RngCore, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use sitl::world::{EndReason, Outcome};

/// Where the training tasks come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Curriculum {
    /// Land-ACL (Algorithm 1).
    LandAcl,
    /// No curriculum: every task drawn uniformly from the Frontier ranges (the whole task
    /// distribution, which contains test scenarios a and b): the paper's plain TD3 / SAC.
    None,
}

impl Curriculum {
    /// The command-line name.
    pub fn name(self) -> &'static str {
        match self {
            Curriculum::LandAcl => "land-acl",
            Curriculum::None => "none",
        }
    }
}

/// Names of the presets: `paper` (section 4) and `fast` (ours, measured in the README).
pub const PRESETS: [&str; 2] = ["paper", "fast"];

/// Everything a training run is made of; written to DIR/config.toml. Only the section of the
/// chosen algorithm (`td3` or `sac`) is used.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    /// The algorithm.
    pub algo: Algo,
    /// The curriculum.
    pub curriculum: Curriculum,
    /// The preset the values started from.
    pub preset: String,
    /// Training episodes per trial (paper 4.1: 400).
    pub episodes: usize,
    /// Seed of trial 0; trial i uses seed + i.
    pub seed: u64,
    /// Independent trials (paper 4.1: 10).
    pub trials: usize,
    /// The update schedule and replay buffer.
    #[serde(default)]
    pub schedule: Schedule,
    /// TD3's hyperparameters.
    #[serde(default)]
    pub td3: Td3Config,
    /// SAC's hyperparameters.
    #[serde(default)]
    pub sac: SacConfig,
    /// Land-ACL's parameters.
    #[serde(default)]
    pub land_acl: LandAclConfig,
    /// The environment.
    #[serde(default)]
    pub env: EnvParams,
}

/// Why a run could not be set up or went wrong.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    /// A preset name not in `PRESETS`.
    #[error("unknown preset `{0}` (known: paper, fast)")]
    UnknownPreset(String),
    /// The environment refused its parameters.
    #[error("environment: {0}")]
    Env(#[from] EnvError),
    /// A tensor operation failed.
    #[error("learner: {0}")]
    Candle(#[from] candle_core::Error),
    /// A value that cannot work.
    #[error("{0}")]
    Invalid(String),
}

impl TrainConfig {
    /// The values of preset `name`, for `algo` and `curriculum`.
    pub fn preset(name: &str, algo: Algo, curriculum: Curriculum) -> Result<Self, RunError> {
        let paper = Self {
            algo,
            curriculum,
            preset: name.to_string(),
            episodes: 400,
            seed: 0,
            trials: 1,
            schedule: Schedule::default(),
            td3: Td3Config::default(),
            sac: SacConfig::default(),
            land_acl: LandAclConfig::default(),
            env: EnvParams::default(),
        };
        match name {
            "paper" => Ok(paper),
            "fast" => Ok(Self {
                schedule: Schedule {
                    batch_size: 128,
                    updates_per_step: 1.0,
                    random_steps: 1_000,
                    ..Schedule::default()
                },
                td3: Td3Config {
                    actor_lr: 3e-4,
                    hidden: vec![64, 64],
                    ..Td3Config::default()
                },
                sac: SacConfig {
                    actor_lr: 3e-4,
                    hidden: vec![64, 64],
                    ..SacConfig::default()
                },
                ..paper
            }),
            other => Err(RunError::UnknownPreset(other.to_string())),
        }
    }

    /// Checks what the types cannot.
    pub fn validate(&self) -> Result<(), RunError> {
        let bad = |m: &str| Err(RunError::Invalid(m.to_string()));
        if self.episodes == 0 {
            return bad("episodes must be > 0");
        }
        if self.trials == 0 {
            return bad("trials must be > 0");
        }
        if self.schedule.batch_size == 0 || self.schedule.replay_capacity == 0 {
            return bad("batch_size and replay_capacity must be > 0");
        }
        let hidden = match self.algo {
            Algo::Td3 => &self.td3.hidden,
            Algo::Sac => &self.sac.hidden,
        };
        if hidden.is_empty() || hidden.contains(&0) {
            return bad("hidden layer widths must be at least one, each > 0");
        }
        let acl = &self.land_acl;
        if !(0.0..=1.0).contains(&acl.eta) || !(0.0..=1.0).contains(&acl.xi) || acl.eta >= acl.xi {
            return bad("land_acl: need 0 <= eta < xi <= 1");
        }
        if acl.test_successes > acl.test_episodes {
            return bad("land_acl: test_successes must not exceed test_episodes");
        }
        self.env.validate()?;
        Ok(())
    }
}

/// Training episode, or an episode of a capability test.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Phase {
    /// Exploring, its task from the curriculum.
    Train,
    /// Land-ACL capability test at the critical difficulty, without exploration.
    Test,
}

impl Phase {
    /// `train` or `test`.
    pub fn name(self) -> &'static str {
        match self {
            Phase::Train => "train",
            Phase::Test => "test",
        }
    }
}

/// One episode as logged.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeRecord {
    /// Trial index.
    pub trial: usize,
    /// Training episodes done when it ended (a test carries the episode it followed).
    pub episode: usize,
    /// Training or test.
    pub phase: Phase,
    /// The task type it was drawn from (Frontier without a curriculum).
    pub task_type: TaskType,
    /// The task flown.
    pub task: Task,
    /// DD's success probability for it (NaN without a curriculum).
    pub probability: f32,
    /// Draws Algorithm 1 needed (0 without a curriculum).
    pub draws: usize,
    /// Undiscounted return.
    pub episode_return: f32,
    /// Landed on the marker.
    pub success: bool,
    /// Why it ended.
    pub reason: EndReason,
    /// Horizontal distance from the marker at touchdown, m (NaN without one).
    pub landing_distance_m: f64,
    /// Control steps flown.
    pub steps: usize,
    /// DD's loss after learning this outcome (NaN without a curriculum).
    pub dd_loss: f32,
    /// Mean critic loss of the updates after it (NaN for tests).
    pub critic_loss: f32,
    /// Mean actor loss of the updates after it (NaN for tests or without an actor update).
    pub actor_loss: f32,
    /// Task type after this episode (a passed test moves it on).
    pub task_type_after: TaskType,
}

/// The end of one flown episode.
struct Flight {
    episode_return: f32,
    success: bool,
    reason: EndReason,
    landing_distance_m: f64,
    steps: usize,
}

/// ChaCha stream ids of a trial's random consumers.
const STREAM_REPLAY: u64 = 1;
const STREAM_CURRICULUM_TASKS: u64 = 2;
const STREAM_EPISODES: u64 = 3;
const STREAM_WARMUP: u64 = 4;

fn stream(seed: u64, id: u64) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(id);
    rng
}

/// One trial's running state.
pub struct Trial {
    config: TrainConfig,
    index: usize,
    env: LandingEnv,
    learner: Learner,
    replay: ReplayBuffer,
    acl: Option<LandAcl>,
    replay_rng: ChaCha8Rng,
    task_rng: ChaCha8Rng,
    episode_rng: ChaCha8Rng,
    warmup_rng: ChaCha8Rng,
    steps_done: usize,
    episodes_done: usize,
}

impl Trial {
    /// Trial `index` of `config` (seed = config.seed + index).
    pub fn new(config: &TrainConfig, index: usize) -> Result<Self, RunError> {
        config.validate()?;
        let seed = config.seed.wrapping_add(index as u64);
        let env = LandingEnv::new(config.env.clone())?;
        let n_obs = env.n_obs();
        let learner = match config.algo {
            Algo::Td3 => Learner::td3(config.td3.clone(), n_obs, 3, seed)?,
            Algo::Sac => Learner::sac(config.sac.clone(), n_obs, 3, seed)?,
        };
        let acl = match config.curriculum {
            Curriculum::LandAcl => Some(LandAcl::new(
                config.land_acl.clone(),
                stream(seed, STREAM_CURRICULUM_TASKS).next_u64(),
            )?),
            Curriculum::None => None,
        };
        Ok(Self {
            config: config.clone(),
            index,
            env,
            learner,
            replay: ReplayBuffer::new(config.schedule.replay_capacity, n_obs, 3),
            acl,
            replay_rng: stream(seed, STREAM_REPLAY),
            task_rng: stream(seed, STREAM_CURRICULUM_TASKS),
            episode_rng: stream(seed, STREAM_EPISODES),
            warmup_rng: stream(seed, STREAM_WARMUP),
            steps_done: 0,
            episodes_done: 0,
        })
    }

    /// Whether every training episode is done.
    pub fn finished(&self) -> bool {
        self.episodes_done >= self.config.episodes
    }

    /// The learner.
    pub fn learner(&self) -> &Learner {
        &self.learner
    }

    /// The environment (its parameters make the policy's contract).
    pub fn env(&self) -> &LandingEnv {
        &self.env
    }

    /// Flies one episode of `task`, storing its transitions; explores when `explore`.
    fn fly(&mut self, task: &Task, explore: bool) -> Result<Flight, RunError> {
        let seed = self.episode_rng.next_u64();
        let mut obs = self.env.reset(&task.episode(seed), seed);
        let (mut episode_return, mut steps) = (0f32, 0usize);
        // The episode can end in the take-off, before any control step.
        let mut end = self.env.world().episode_end();
        while end.is_none() {
            let action: Vec<f32> = if explore && self.steps_done < self.config.schedule.random_steps
            {
                (0..3)
                    .map(|_| self.warmup_rng.random_range(-1.0f32..=1.0))
                    .collect()
            } else {
                self.learner.act(&obs, explore)?
            };
            let step = self.env.step([action[0], action[1], action[2]]);
            // A timeout is no terminal state: the value target still bootstraps from it.
            let terminal = step.end.is_some_and(|e| e.reason != EndReason::Timeout);
            self.replay
                .push(&obs, &action, step.reward, &step.obs, terminal);
            episode_return += step.reward;
            steps += 1;
            if explore {
                self.steps_done += 1;
            }
            obs = step.obs;
            end = step.end;
        }
        let end = end.ok_or_else(|| RunError::Invalid("episode ended without an end".into()))?;
        Ok(Flight {
            episode_return,
            success: end.outcome == Outcome::Success,
            reason: end.reason,
            landing_distance_m: end.landing_distance_m,
            steps,
        })
    }

    /// One training episode, then the updates, then (when due) a capability test; returns
    /// the training episode's record and those of the test episodes.
    pub fn next_episode(&mut self) -> Result<Vec<EpisodeRecord>, RunError> {
        let (task_type, task, probability, draws) = match &mut self.acl {
            Some(acl) => {
                let p = acl.propose()?;
                (p.task_type, p.task, p.probability, p.draws)
            }
            None => (
                TaskType::Frontier,
                TaskType::Frontier.draw(&mut self.task_rng),
                f32::NAN,
                0,
            ),
        };
        let flight = self.fly(&task, true)?;
        let updates = self.config.schedule.updates_after_episode(flight.steps);
        let losses = self.learner.train(
            &self.replay,
            self.config.schedule.batch_size,
            updates,
            &mut self.replay_rng,
        )?;
        let dd_loss = match &mut self.acl {
            Some(acl) => acl.record(&task, flight.success)?,
            None => f32::NAN,
        };
        self.episodes_done += 1;
        let mut records = vec![EpisodeRecord {
            trial: self.index,
            episode: self.episodes_done,
            phase: Phase::Train,
            task_type,
            task,
            probability,
            draws,
            episode_return: flight.episode_return,
            success: flight.success,
            reason: flight.reason,
            landing_distance_m: flight.landing_distance_m,
            steps: flight.steps,
            dd_loss,
            critic_loss: losses.critic,
            actor_loss: losses.actor,
            task_type_after: task_type,
        }];
        let test_due = self
            .acl
            .as_ref()
            .is_some_and(|acl| acl.test_due(self.episodes_done));
        if test_due {
            records.extend(self.capability_test()?);
        }
        Ok(records)
    }

    /// A Land-ACL capability test: `test_episodes` flights at the critical difficulty.
    fn capability_test(&mut self) -> Result<Vec<EpisodeRecord>, RunError> {
        let (task_type, task, m) = match &self.acl {
            Some(acl) => (acl.task_type(), acl.test_task(), acl.config().test_episodes),
            None => return Ok(Vec::new()),
        };
        let mut records = Vec::with_capacity(m);
        for _ in 0..m {
            let flight = self.fly(&task, false)?;
            let acl = self
                .acl
                .as_mut()
                .ok_or_else(|| RunError::Invalid("no curriculum".into()))?;
            let probability = acl.discriminator().probability(&task)?;
            let dd_loss = acl.record(&task, flight.success)?;
            records.push(EpisodeRecord {
                trial: self.index,
                episode: self.episodes_done,
                phase: Phase::Test,
                task_type,
                task,
                probability,
                draws: 0,
                episode_return: flight.episode_return,
                success: flight.success,
                reason: flight.reason,
                landing_distance_m: flight.landing_distance_m,
                steps: flight.steps,
                dd_loss,
                critic_loss: f32::NAN,
                actor_loss: f32::NAN,
                task_type_after: task_type,
            });
        }
        let successes = records.iter().filter(|r| r.success).count();
        if let Some(acl) = self.acl.as_mut() {
            acl.finish_test(successes);
            let after = acl.task_type();
            for r in &mut records {
                r.task_type_after = after;
            }
        }
        Ok(records)
    }
}
