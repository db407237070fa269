//! The training loop of one trial: episodes in the landing environment, the learner trained at
//! every episode's end (the paper's schedule), tasks from Land-ACL or straight from the
//! Frontier distribution, and one `EpisodeRecord` per episode for the caller to log.
//!
//! Seeds: trial i of a run with seed S uses S + i. From it come, on separate ChaCha streams, the
//! learner's weights and noise, the replay sampling, the curriculum, the episode seeds, the
//! warm-up actions and the demonstrations' tasks and seeds, so the same seed gives the same
//! trial bit for bit.
//!
//! Learning from demonstrations (`Demos`, TD3 only, off in the `paper` preset): before the
//! first training episode the PID baseline (`baseline`, the pilot of `evaluate --controller
//! pid`) flies `demo_episodes` tasks drawn from the Frontier ranges through the same env, LVS
//! and observation layout; every transition goes into the replay buffer, those of its
//! successful flights also into a demonstration buffer. Then `bc_updates` TD3 updates on the
//! demonstrations whose actor loss is the MSE to the demonstrated action (a behaviour-cloning
//! warm start; the critics learn the demonstrations' values meanwhile), and with `bc_alpha`
//! > 0 every later actor update is TD3+BC's (Fujimoto & Gu 2021) on a demonstration batch.

use std::path::PathBuf;

use crate::baseline::PidParams;
use crate::env::{EnvError, EnvParams, LandingEnv, RewardParams, Step, PRIVILEGED_LEN};
use crate::evaluate::EvaluateError;
use crate::evaluate::{PidPilot, Pilot};
use crate::land_acl::{LandAcl, LandAclConfig, Proposal, Task, TaskSet, TaskType};
use crate::learner::{Algo, BurstLosses, Learner, Schedule};
use crate::nets::ExportLayerError;
use crate::replay::{NStep, ReplayBuffer};
use crate::sac::SacConfig;
use crate::select::{Selection, Selector, Validation};
use crate::td3::{Exploration, Td3Config};
use crate::vec_env::VecEnv;
use lvs::layout::ObservationLayout;
use policy::onnx::Mlp;
use rand::{Rng, RngCore, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use sitl::world::{EndReason, EpisodeEnd, Outcome};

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

/// Names of the presets: `paper` (section 4), `scratch` (ours: learns from scratch, no
/// teacher) and `fast` (ours: learns from the PID baseline's demonstrations).
pub const PRESETS: [&str; 3] = ["paper", "scratch", "fast"];

/// Learning from demonstrations flown by the PID baseline (module docs). `Default`: none (the
/// paper learns from scratch).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, clap::Args)]
#[serde(deny_unknown_fields, default)]
pub struct Demos {
    /// Episodes the PID baseline flies before training, on Frontier tasks, prefilled into the
    /// replay buffer (paper: 0).
    #[arg(long, default_value_t = 0)]
    pub demo_episodes: usize,
    /// Behaviour-cloning warm start: TD3 updates on the successful demonstrations with the
    /// actor's loss the MSE to the demonstrated action; every `policy_delay`-th moves the actor
    /// (paper: 0).
    #[arg(long, default_value_t = 0)]
    pub bc_updates: usize,
    /// TD3+BC's alpha for every actor update of the training (lambda = alpha / mean|Q|, plus
    /// the MSE on a demonstration batch); 0 is plain TD3 (paper: 0; Fujimoto & Gu: 2.5).
    #[arg(long, default_value_t = 0.0)]
    pub bc_alpha: f64,
    /// DAgger (Ross et al. 2011): in every training episode the PID also computes its action
    /// for each observation the learner meets, and the pair joins the demonstrations TD3+BC
    /// clones, so the cloning covers the states the learner's own mistakes lead to (paper: no).
    #[arg(long, default_value_t = false, action = clap::ArgAction::Set)]
    pub relabel: bool,
}

impl Default for Demos {
    fn default() -> Self {
        Self {
            demo_episodes: 0,
            bc_updates: 0,
            bc_alpha: 0.0,
            relabel: false,
        }
    }
}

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
    /// Learning from demonstrations (none in the paper preset).
    #[serde(default)]
    pub demos: Demos,
    /// Keeping the trial's best policy (`select` module; off in the paper preset).
    #[serde(default)]
    pub selection: Selection,
    /// The environment.
    #[serde(default)]
    pub env: EnvParams,
    /// A checkpoint of an earlier run (its `checkpoint-trial<i>.safetensors`) that every
    /// trial's networks (actor, critics and their targets) start from instead of random
    /// weights: fine-tuning on other tasks. It must come from the same algorithm, networks,
    /// observation layout and critic; the optimisers and the replay buffer start empty.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub init: Option<PathBuf>,
}

/// Why a run could not be set up or went wrong.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    /// A preset name not in `PRESETS`.
    #[error("unknown preset `{0}` (known: paper, scratch, fast)")]
    UnknownPreset(String),
    /// The environment refused its parameters.
    #[error("environment: {0}")]
    Env(#[from] EnvError),
    /// A tensor operation failed.
    #[error("learner: {0}")]
    Candle(#[from] candle_core::Error),
    /// The actor could not be exported.
    #[error("export: {0}")]
    Export(#[from] ExportLayerError),
    /// A validation flight of the policy selection failed.
    #[error("policy selection: {0}")]
    Selection(#[from] EvaluateError),
    /// The checkpoint to start from could not be loaded.
    #[error("cannot start from checkpoint {path}: {reason}")]
    Init { path: PathBuf, reason: String },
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
            demos: Demos::default(),
            selection: Selection::default(),
            env: EnvParams::default(),
            init: None,
        };
        match name {
            "paper" => Ok(paper),
            // From scratch, no teacher: the observation the companion builds from the LVS and
            // PX4's telemetry over the last three frames, eqs. 5-6 plus a progress reward and a
            // touchdown-distance term, a privileged critic, the usual off-policy schedule (one
            // update per env step, run beside the env, on batches of 128 after a random
            // warm-up) instead of the paper's 50 updates per episode on batches of 16, 3-step
            // returns, and a penalty that keeps the actor out of tanh's tails: the best of the
            // variants measured in docs/training.md (normalised observations and 20 s episodes
            // did worse); the policy is the best of the actors validated every 50 episodes from
            // the 500th on 41 flights of the test scenarios' conditions (one of a, which has no
            // random element, and 40 of b, seeds of the trial's own).
            "scratch" => Ok(Self {
                schedule: Schedule {
                    batch_size: 128,
                    replay_capacity: 200_000,
                    iterations_per_episode: 0,
                    updates_per_step: 1.0,
                    random_steps: 2_000,
                    privileged_critic: true,
                    n_step: 3,
                    updates_during_episode: true,
                    ..Schedule::default()
                },
                td3: Td3Config {
                    actor_lr: 3e-4,
                    critic_lr: 3e-4,
                    hidden: vec![64, 64],
                    exploration_noise: 0.2,
                    pre_tanh_penalty: 1.0,
                    ..Td3Config::default()
                },
                selection: Selection {
                    every: 50,
                    from: 500,
                    flights: 41,
                    scenarios: vec!["a:1".into(), "b".into()],
                },
                sac: SacConfig {
                    actor_lr: 3e-4,
                    critic_lr: 3e-4,
                    hidden: vec![64, 64],
                    ..SacConfig::default()
                },
                env: EnvParams {
                    layout: ObservationLayout::Lvs9AltVelHistory,
                    reward: RewardParams {
                        progress_per_m: 10.0,
                        touchdown_distance_per_m: 50.0,
                        ..RewardParams::default()
                    },
                    ..EnvParams::default()
                },
                ..paper
            }),
            "fast" => Ok(Self {
                schedule: Schedule {
                    batch_size: 128,
                    updates_per_step: 1.0,
                    // The demonstrations replace TD3's random warm-up.
                    random_steps: if algo == Algo::Td3 { 0 } else { 1_000 },
                    ..Schedule::default()
                },
                td3: Td3Config {
                    actor_lr: 3e-4,
                    hidden: vec![64, 64],
                    ..Td3Config::default()
                },
                // TD3 starts from the PID's demonstrations, cloned, keeps TD3+BC's pull
                // towards them and has the PID relabel its flights (the only combination that
                // landed, README); SAC gets the demonstrations in its replay buffer only.
                demos: match algo {
                    Algo::Td3 => Demos {
                        demo_episodes: 30,
                        bc_updates: 2_000,
                        bc_alpha: 2.5,
                        relabel: true,
                    },
                    Algo::Sac => Demos {
                        demo_episodes: 30,
                        ..Demos::default()
                    },
                },
                sac: SacConfig {
                    actor_lr: 3e-4,
                    hidden: vec![64, 64],
                    ..SacConfig::default()
                },
                // The policy sees the marker's track as the PID steers on it (the 3x3 state
                // and the velocity alone: 26 % in scenario b, README).
                env: EnvParams {
                    layout: ObservationLayout::Lvs9Track,
                    ..EnvParams::default()
                },
                ..paper
            }),
            other => Err(RunError::UnknownPreset(other.to_string())),
        }
    }

    /// The chosen algorithm's discount factor.
    pub fn gamma(&self) -> f64 {
        match self.algo {
            Algo::Td3 => self.td3.gamma,
            Algo::Sac => self.sac.gamma,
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
        if self.init.is_some() && self.schedule.normalize_observations {
            return bad("init: a checkpoint holds no observation normalisation to start from");
        }
        if self.schedule.envs == 0 || self.schedule.env_threads == 0 {
            return bad("envs and env_threads must be > 0");
        }
        if self.schedule.n_step == 0 {
            return bad("n_step must be > 0");
        }
        let scale = self.schedule.reward_scale;
        if !(scale.is_finite() && scale > 0.0) {
            return bad("reward_scale must be a number > 0");
        }
        if !(0.0..1.0).contains(&self.td3.exploration_correlation) {
            return bad("td3: exploration_correlation must be in [0, 1)");
        }
        let penalty = self.td3.pre_tanh_penalty;
        if !(penalty.is_finite() && penalty >= 0.0) {
            return bad("td3: pre_tanh_penalty must be a number >= 0");
        }
        let noise = [
            Some(self.td3.exploration_noise),
            self.td3.exploration_noise_final,
        ];
        if noise
            .into_iter()
            .flatten()
            .any(|std| !(std.is_finite() && std >= 0.0))
        {
            return bad("td3: exploration_noise and exploration_noise_final must be numbers >= 0");
        }
        if !(0.0..=1.0).contains(&self.td3.actor_average_tau) {
            return bad("td3: actor_average_tau must be in [0, 1]");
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
        let demos = &self.demos;
        if !(demos.bc_alpha.is_finite() && demos.bc_alpha >= 0.0) {
            return bad("demos: bc_alpha must be a number >= 0");
        }
        let learns_from_demos = demos.bc_updates > 0 || demos.bc_alpha > 0.0;
        if learns_from_demos && self.algo != Algo::Td3 {
            return bad("demos: bc_updates and bc_alpha are implemented for td3 only");
        }
        if demos.relabel && demos.bc_alpha == 0.0 {
            return bad("demos: relabel needs bc_alpha > 0 (the relabelled actions are cloned)");
        }
        if learns_from_demos && demos.demo_episodes == 0 {
            return bad("demos: bc_updates and bc_alpha need demo_episodes > 0");
        }
        if self.selection.every > 0 {
            if self.selection.scenarios.is_empty() {
                return bad("selection: no validation scenario");
            }
            self.selection
                .validation_set()
                .map_err(|e| RunError::Invalid(format!("selection: {e}")))?;
        }
        self.env.validate()?;
        Ok(())
    }
}

/// A finished trial's policy.
#[derive(Debug, Clone)]
pub struct TrialPolicy {
    /// The exported actor: the chosen snapshot's with a selection, else the last.
    pub mlp: Mlp,
    /// Every snapshot's validation and actor (empty without a selection).
    pub snapshots: Vec<(Validation, Mlp)>,
    /// The chosen snapshot's validation (None without a selection).
    pub chosen: Option<Validation>,
}

/// `over` merged into `base`, tables recursively: how a configuration file, the command line
/// or the Python package's keyword arguments override a preset.
pub fn merge(base: &mut toml::Table, over: toml::Table) {
    for (key, value) in over {
        match (base.get_mut(&key), value) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => merge(b, o),
            (_, value) => {
                base.insert(key, value);
            }
        }
    }
}

/// Training episode, or an episode of a capability test.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Phase {
    /// Exploring, its task from the curriculum.
    Train,
    /// Land-ACL capability test at the critical difficulty, without exploration.
    Test,
    /// A demonstration flown by the PID baseline before training.
    Demo,
}

impl Phase {
    /// `train` or `test`.
    pub fn name(self) -> &'static str {
        match self {
            Phase::Train => "train",
            Phase::Test => "test",
            Phase::Demo => "demo",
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
    /// Mean critic loss of its updates: those after it and, with `updates_during_episode`,
    /// those run in flight since the training episode before it ended (NaN for tests).
    pub critic_loss: f32,
    /// Mean actor loss of the same updates (NaN for tests or without an actor update).
    pub actor_loss: f32,
    /// Task type after this episode (a passed test moves it on).
    pub task_type_after: TaskType,
}

/// An episode in flight in one of the trial's envs.
struct Slot {
    phase: Phase,
    /// The task and where it came from (a probability of NaN: no curriculum).
    proposal: Proposal,
    obs: Vec<f32>,
    critic_obs: Vec<f32>,
    /// The exploration noise of this episode (TD3).
    exploration: Exploration,
    episode_return: f32,
    steps: usize,
}

/// What a transition stored in the replay buffer holds beside its observation and action.
struct Stored {
    /// The critic's observation after the step.
    next_critic_obs: Vec<f32>,
    /// The step's reward, scaled by `reward_scale`.
    reward: f32,
    /// The one-step transition's discount: gamma, 0 if the step ended in a terminal state.
    discount: f32,
}

/// ChaCha stream ids of a trial's random consumers.
const STREAM_REPLAY: u64 = 1;
const STREAM_CURRICULUM_TASKS: u64 = 2;
const STREAM_EPISODES: u64 = 3;
const STREAM_WARMUP: u64 = 4;
const STREAM_DEMOS: u64 = 5;
const STREAM_SELECTION: u64 = 6;

fn stream(seed: u64, id: u64) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(id);
    rng
}

/// One trial's running state. Its `envs` fly one episode each at a time: a slot that ends
/// starts the next episode (a capability test's, else a training episode's) at once; while a
/// test is under way no training episode starts. With one env this is the paper's loop:
/// an episode, its updates, every `test_every` episodes a test.
pub struct Trial {
    config: TrainConfig,
    index: usize,
    envs: VecEnv,
    slots: Vec<Option<Slot>>,
    learner: Learner,
    replay: ReplayBuffer,
    /// Each env's episode so far, folded into the replay's n-step transitions.
    returns: Vec<NStep>,
    acl: Option<LandAcl>,
    /// The task types episodes are drawn from (Land-ACL's, or the Frontier's without it).
    tasks: TaskSet,
    replay_rng: ChaCha8Rng,
    task_rng: ChaCha8Rng,
    episode_rng: ChaCha8Rng,
    warmup_rng: ChaCha8Rng,
    /// The successful demonstrations and the relabelled states (empty without them).
    demos: ReplayBuffer,
    /// The PID baseline of each env: the demonstrator and the relabeller.
    pids: Vec<PidPilot>,
    demos_flown: bool,
    steps_done: usize,
    /// Updates owed to the training steps flown, not yet run (`updates_during_episode`).
    updates_owed: f64,
    /// The losses of the updates run in flight since the last training episode ended.
    in_flight_losses: BurstLosses,
    /// Training episodes started and ended.
    episodes_started: usize,
    episodes_done: usize,
    /// Test episodes of the current capability test still to start, and those ended.
    tests_to_start: usize,
    test_records: Vec<EpisodeRecord>,
    /// The validation of the snapshots (None without a selection).
    selector: Option<Selector>,
}

impl Trial {
    /// Trial `index` of `config` (seed = config.seed + index).
    pub fn new(config: &TrainConfig, index: usize) -> Result<Self, RunError> {
        config.validate()?;
        let seed = config.seed.wrapping_add(index as u64);
        let schedule = &config.schedule;
        let envs = VecEnv::new(&config.env, schedule.envs, schedule.env_threads)?;
        let n_obs = envs.env(0).n_obs();
        let n_critic_obs = n_obs
            + if schedule.privileged_critic {
                PRIVILEGED_LEN
            } else {
                0
            };
        let mut learner = match config.algo {
            Algo::Td3 => Learner::td3(config.td3.clone(), n_obs, n_critic_obs, 3, seed)?,
            Algo::Sac => Learner::sac(config.sac.clone(), n_obs, n_critic_obs, 3, seed)?,
        };
        if let Some(path) = &config.init {
            learner.load(path).map_err(|reason| RunError::Init {
                path: path.clone(),
                reason,
            })?;
        }
        if schedule.normalize_observations {
            learner = learner.normalizing(n_critic_obs);
        }
        let acl = match config.curriculum {
            Curriculum::LandAcl => Some(LandAcl::new(
                config.land_acl.clone(),
                stream(seed, STREAM_CURRICULUM_TASKS).next_u64(),
            )?),
            Curriculum::None => None,
        };
        let buffer = || ReplayBuffer::asymmetric(schedule.replay_capacity, n_obs, n_critic_obs, 3);
        let selection = &config.selection;
        let selector = if selection.every > 0 {
            Some(Selector::start(
                &config.env,
                config.env.contract(Default::default()),
                selection
                    .validation_set()
                    .map_err(|e| RunError::Invalid(format!("selection: {e}")))?,
                stream(seed, STREAM_SELECTION).next_u64(),
            )?)
        } else {
            None
        };
        Ok(Self {
            config: config.clone(),
            index,
            slots: (0..envs.len()).map(|_| None).collect(),
            pids: (0..envs.len())
                .map(|_| PidPilot::new(PidParams::default(), &config.env))
                .collect(),
            returns: (0..envs.len())
                .map(|_| NStep::new(schedule.n_step, config.gamma() as f32))
                .collect(),
            envs,
            learner,
            replay: buffer(),
            acl,
            tasks: TaskSet::of(&config.land_acl),
            replay_rng: stream(seed, STREAM_REPLAY),
            task_rng: stream(seed, STREAM_CURRICULUM_TASKS),
            episode_rng: stream(seed, STREAM_EPISODES),
            warmup_rng: stream(seed, STREAM_WARMUP),
            demos: buffer(),
            demos_flown: false,
            steps_done: 0,
            updates_owed: 0.0,
            in_flight_losses: BurstLosses::default(),
            episodes_started: 0,
            episodes_done: 0,
            tests_to_start: 0,
            test_records: Vec::new(),
            selector,
        })
    }

    /// The finished trial's policy: the best validated snapshot with a selection (the last
    /// actor is always a candidate), else the last actor.
    pub fn into_policy(self) -> Result<TrialPolicy, RunError> {
        let last = self.learner.policy_mlp()?;
        let Some(selector) = self.selector else {
            return Ok(TrialPolicy {
                mlp: last,
                snapshots: Vec::new(),
                chosen: None,
            });
        };
        let selected = selector.finish()?;
        let (chosen, mlp) = match selected.best.map(|i| &selected.snapshots[i]) {
            Some((validation, mlp)) => (Some(*validation), mlp.clone()),
            None => (None, last),
        };
        Ok(TrialPolicy {
            mlp,
            snapshots: selected.snapshots,
            chosen,
        })
    }

    /// Whether every training episode, and the test after the last, is done.
    pub fn finished(&self) -> bool {
        self.episodes_done >= self.config.episodes
            && self.tests_to_start == 0
            && self.slots.iter().all(Option::is_none)
    }

    /// The learner.
    pub fn learner(&self) -> &Learner {
        &self.learner
    }

    /// The environment (its parameters make the policy's contract).
    pub fn env(&self) -> &LandingEnv {
        self.envs.env(0)
    }

    /// What the critics see of env `i` now: `obs`, then the privileged state with a
    /// privileged critic.
    fn critic_obs(&self, i: usize, obs: &[f32]) -> Vec<f32> {
        let mut critic_obs = obs.to_vec();
        if self.config.schedule.privileged_critic {
            critic_obs.extend_from_slice(&self.envs.env(i).privileged());
        }
        critic_obs
    }

    /// Adds env `i`'s `step`, flown with `action` from `critic_obs`, to its episode's n-step
    /// returns (which store the transitions it completes in the replay buffer) and its next
    /// observation to the normalisation's statistics; the one-step transition's rest.
    fn store(&mut self, i: usize, critic_obs: &[f32], action: &[f32; 3], step: &Step) -> Stored {
        let next_critic_obs = self.critic_obs(i, &step.obs);
        self.learner.observe(&next_critic_obs);
        // A timeout is no terminal state: the value target still bootstraps from it.
        let terminal = step.end.is_some_and(|e| e.reason != EndReason::Timeout);
        let reward = step.reward * self.config.schedule.reward_scale;
        self.returns[i].push(
            &mut self.replay,
            critic_obs,
            action,
            reward,
            &next_critic_obs,
            step.end.is_some().then_some(terminal),
        );
        Stored {
            reward,
            discount: if terminal {
                0.0
            } else {
                self.config.gamma() as f32
            },
            next_critic_obs,
        }
    }

    /// Starts an episode of the proposed task in env `i`.
    fn start(&mut self, i: usize, phase: Phase, proposal: Proposal) {
        let seed = self.episode_rng.next_u64();
        let episode = self.tasks.episode(proposal.task_type, &proposal.task, seed);
        let obs = self.envs.reset(i, &episode, seed);
        let critic_obs = self.critic_obs(i, &obs);
        self.learner.observe(&critic_obs);
        self.pids[i].reset();
        self.slots[i] = Some(Slot {
            phase,
            proposal,
            obs,
            critic_obs,
            exploration: Exploration::default(),
            episode_return: 0.0,
            steps: 0,
        });
    }

    /// Starts the next episode in every idle env: a test's while one is due, else a training
    /// episode's while episodes are left and no test is under way.
    fn start_episodes(&mut self) -> Result<(), RunError> {
        for i in 0..self.slots.len() {
            if self.slots[i].is_some() {
                continue;
            }
            if self.tests_to_start > 0 {
                let acl = self.acl.as_ref().ok_or_else(|| no_curriculum())?;
                let task = acl.test_task();
                let proposal = Proposal {
                    task_type: acl.task_type(),
                    probability: acl.probability(&task)?,
                    task,
                    draws: 0,
                };
                self.tests_to_start -= 1;
                self.start(i, Phase::Test, proposal);
            } else if self.test_records.is_empty()
                && !self.test_under_way()
                && self.episodes_started < self.config.episodes
            {
                let proposal = match &mut self.acl {
                    Some(acl) => acl.propose()?,
                    None => Proposal {
                        task_type: TaskType::Frontier,
                        task: self.tasks.draw(TaskType::Frontier, &mut self.task_rng),
                        probability: f32::NAN,
                        draws: 0,
                    },
                };
                self.episodes_started += 1;
                self.start(i, Phase::Train, proposal);
            }
        }
        Ok(())
    }

    /// Whether a test episode is in flight.
    fn test_under_way(&self) -> bool {
        self.slots
            .iter()
            .flatten()
            .any(|slot| slot.phase == Phase::Test)
    }

    /// Steps every env in flight until at least one episode ends; the records of those that
    /// ended (a training episode's after its updates; a test's once the whole test is done).
    /// The first call also flies the demonstrations, if any. Empty once finished.
    pub fn next_episode(&mut self) -> Result<Vec<EpisodeRecord>, RunError> {
        let mut records = if self.demos_flown {
            Vec::new()
        } else {
            self.demos_flown = true;
            self.learn_from_demonstrations()?
        };
        loop {
            self.start_episodes()?;
            if self.slots.iter().all(Option::is_none) {
                return Ok(records);
            }
            let relabel = self.config.demos.relabel;
            let mut actions = Vec::with_capacity(self.slots.len());
            let mut labels = Vec::with_capacity(self.slots.len());
            let mut training_steps = 0;
            for i in 0..self.slots.len() {
                let Some(slot) = &mut self.slots[i] else {
                    // An idle env's step changes nothing.
                    actions.push([0.0; 3]);
                    labels.push(None);
                    continue;
                };
                let explore = slot.phase == Phase::Train;
                let label = if explore && relabel {
                    let pid = &mut self.pids[i];
                    Some(
                        pid.act(self.envs.env(i), &slot.obs)
                            .map_err(RunError::Invalid)?,
                    )
                } else {
                    None
                };
                let action = if explore && self.steps_done < self.config.schedule.random_steps {
                    [0; 3].map(|_| self.warmup_rng.random_range(-1.0f32..=1.0))
                } else {
                    let exploration = explore.then_some(&mut slot.exploration);
                    let a = self.learner.act(&slot.obs, exploration)?;
                    [a[0], a[1], a[2]]
                };
                if explore {
                    self.steps_done += 1;
                    training_steps += 1;
                }
                actions.push(action);
                labels.push(label);
            }
            let steps = self.step_envs(&actions, training_steps)?;
            for (i, (step, (action, label))) in steps
                .into_iter()
                .zip(actions.iter().zip(labels))
                .enumerate()
            {
                let Some(mut slot) = self.slots[i].take() else {
                    continue;
                };
                let stored = self.store(i, &slot.critic_obs, action, &step);
                if let Some(label) = label {
                    self.demos.push(
                        &slot.critic_obs,
                        &label,
                        stored.reward,
                        &stored.next_critic_obs,
                        stored.discount,
                    );
                }
                slot.episode_return += step.reward;
                slot.steps += 1;
                slot.obs = step.obs;
                slot.critic_obs = stored.next_critic_obs;
                match step.end {
                    Some(end) => records.extend(self.finish(slot, &end)?),
                    None => self.slots[i] = Some(slot),
                }
            }
            if !records.is_empty() {
                return Ok(records);
            }
        }
    }

    /// One batch step of the envs with `actions`; beside it, on a second thread, the updates
    /// owed for `training_steps` with `updates_during_episode`.
    fn step_envs(
        &mut self,
        actions: &[[f32; 3]],
        training_steps: usize,
    ) -> Result<Vec<Step>, RunError> {
        let schedule = &self.config.schedule;
        if !schedule.updates_during_episode {
            return Ok(self.envs.step(actions));
        }
        if schedule.learns_from(self.replay.len()) {
            self.updates_owed += schedule.updates_per_step * training_steps as f64;
        }
        let updates = self.updates_owed.floor();
        self.updates_owed -= updates;
        let batch_size = schedule.batch_size;
        let Self {
            envs,
            learner,
            replay,
            demos,
            replay_rng,
            config,
            ..
        } = self;
        let bc = cloning(demos, config.demos.bc_alpha);
        let (steps, losses) = std::thread::scope(|scope| {
            let learning =
                scope.spawn(|| learner.train(replay, bc, batch_size, updates as usize, replay_rng));
            let steps = envs.step(actions);
            (steps, learning.join())
        });
        let losses = losses.unwrap_or_else(|panic| std::panic::resume_unwind(panic))?;
        self.in_flight_losses = self.in_flight_losses.merged(losses);
        Ok(steps)
    }

    /// The end of `slot`'s episode: a training episode's updates and record, or a test
    /// episode's outcome (and the test's records once its last episode ended).
    fn finish(&mut self, slot: Slot, end: &EpisodeEnd) -> Result<Vec<EpisodeRecord>, RunError> {
        let proposal = slot.proposal;
        let success = end.outcome == Outcome::Success;
        let mut record = EpisodeRecord {
            trial: self.index,
            episode: self.episodes_done,
            phase: slot.phase,
            task_type: proposal.task_type,
            task: proposal.task,
            probability: proposal.probability,
            draws: proposal.draws,
            episode_return: slot.episode_return,
            success,
            reason: end.reason,
            landing_distance_m: end.landing_distance_m,
            steps: slot.steps,
            dd_loss: f32::NAN,
            critic_loss: f32::NAN,
            actor_loss: f32::NAN,
            task_type_after: proposal.task_type,
        };
        if slot.phase == Phase::Test {
            let acl = self.acl.as_mut().ok_or_else(no_curriculum)?;
            record.dd_loss = acl.record(&proposal.task, success)?;
            self.test_records.push(record);
            if self.tests_to_start > 0 || self.test_under_way() {
                return Ok(Vec::new());
            }
            let acl = self.acl.as_mut().ok_or_else(no_curriculum)?;
            let successes = self.test_records.iter().filter(|r| r.success).count();
            acl.finish_test(successes);
            let after = acl.task_type();
            let mut records = std::mem::take(&mut self.test_records);
            for r in &mut records {
                r.task_type_after = after;
            }
            return Ok(records);
        }
        let updates = if self.config.schedule.learns_from(self.replay.len()) {
            self.config.schedule.updates_after_episode(slot.steps)
        } else {
            0
        };
        let losses = self.learner.train(
            &self.replay,
            cloning(&self.demos, self.config.demos.bc_alpha),
            self.config.schedule.batch_size,
            updates,
            &mut self.replay_rng,
        )?;
        let losses = std::mem::take(&mut self.in_flight_losses).merged(losses);
        if let Some(acl) = &mut self.acl {
            record.dd_loss = acl.record(&proposal.task, success)?;
        }
        self.episodes_done += 1;
        self.learner
            .anneal(self.episodes_done as f64 / self.config.episodes as f64);
        record.episode = self.episodes_done;
        record.critic_loss = losses.critic;
        record.actor_loss = losses.actor;
        if let Some(selector) = &self.selector {
            let done = self.episodes_done;
            if self.config.selection.due(done) || done == self.config.episodes {
                selector.validate(done, self.learner.policy_mlp()?);
            }
        }
        if self
            .acl
            .as_ref()
            .is_some_and(|acl| acl.test_due(self.episodes_done))
        {
            self.tests_to_start = self.config.land_acl.test_episodes;
        }
        Ok(vec![record])
    }

    /// The demonstrations and the behaviour-cloning warm start (module docs), flown by the
    /// PID in env 0; a record per demonstration (phase `demo`, episode 0, the warm start's
    /// losses on the last one).
    fn learn_from_demonstrations(&mut self) -> Result<Vec<EpisodeRecord>, RunError> {
        let n = self.config.demos.demo_episodes;
        if n == 0 {
            return Ok(Vec::new());
        }
        let mut rng = stream(
            self.config.seed.wrapping_add(self.index as u64),
            STREAM_DEMOS,
        );
        let mut records = Vec::with_capacity(n);
        let task_type_after = self
            .acl
            .as_ref()
            .map_or(TaskType::Frontier, |a| a.task_type());
        for _ in 0..n {
            let task = self.tasks.draw(TaskType::Frontier, &mut rng);
            let seed = rng.next_u64();
            let episode = self.tasks.episode(TaskType::Frontier, &task, seed);
            let mut obs = self.envs.reset(0, &episode, seed);
            let mut critic_obs = self.critic_obs(0, &obs);
            self.learner.observe(&critic_obs);
            self.pids[0].reset();
            let mut flown = Vec::new();
            let (mut episode_return, mut steps) = (0f32, 0usize);
            // The episode can end in the take-off, before any control step.
            let mut end = self.envs.env(0).world().episode_end();
            while end.is_none() {
                let action = self.pids[0]
                    .act(self.envs.env(0), &obs)
                    .map_err(RunError::Invalid)?;
                let step = self.envs.env_mut(0).step(action);
                let stored = self.store(0, &critic_obs, &action, &step);
                flown.push((
                    critic_obs,
                    action,
                    stored.reward,
                    stored.next_critic_obs.clone(),
                    stored.discount,
                ));
                episode_return += step.reward;
                steps += 1;
                obs = step.obs;
                critic_obs = stored.next_critic_obs;
                end = step.end;
            }
            let end =
                end.ok_or_else(|| RunError::Invalid("episode ended without an end".into()))?;
            if end.outcome == Outcome::Success {
                for (obs, action, reward, next_obs, discount) in &flown {
                    self.demos.push(obs, action, *reward, next_obs, *discount);
                }
            }
            records.push(EpisodeRecord {
                trial: self.index,
                episode: 0,
                phase: Phase::Demo,
                task_type: TaskType::Frontier,
                task,
                probability: f32::NAN,
                draws: 0,
                episode_return,
                success: end.outcome == Outcome::Success,
                reason: end.reason,
                landing_distance_m: end.landing_distance_m,
                steps,
                dd_loss: f32::NAN,
                critic_loss: f32::NAN,
                actor_loss: f32::NAN,
                task_type_after,
            });
        }
        let updates = self.config.demos.bc_updates;
        if updates > 0 && !self.demos.is_empty() {
            let losses = self.learner.train(
                &self.demos,
                Some((&self.demos, 0.0)),
                self.config.schedule.batch_size,
                updates,
                &mut self.replay_rng,
            )?;
            if let Some(last) = records.last_mut() {
                last.critic_loss = losses.critic;
                last.actor_loss = losses.actor;
            }
        }
        Ok(records)
    }
}

/// The demonstrations TD3+BC clones with weight `alpha`, if it clones any.
fn cloning(demos: &ReplayBuffer, alpha: f64) -> Option<(&ReplayBuffer, f64)> {
    (alpha > 0.0 && !demos.is_empty()).then_some((demos, alpha))
}

fn no_curriculum() -> RunError {
    RunError::Invalid("a capability test without a curriculum".into())
}
