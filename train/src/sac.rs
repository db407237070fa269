//! SAC (Haarnoja et al. 2018, with automatic entropy tuning), cleanrl's
//! `sac_continuous_action.py` read top to bottom: a tanh-squashed Gaussian actor (a ReLU trunk
//! with a mean head and a log-std head), twin critics with targets, and a learned temperature
//! alpha driven towards the target entropy -|A|.
//!
//! One `update` on a mini-batch:
//! - critics: y = r + d (min_i Q'_i(s', a') - alpha log pi(a'|s')), a' ~ pi(.|s'), d the
//!   transition's discount (gamma; gamma^n for n-step returns; 0 at a terminal s': `replay`);
//!   both minimise the mean of (y - Q_i(s, a))^2;
//! - every `policy_frequency` updates, `policy_frequency` times: the actor minimises
//!   alpha log pi(a|s) - min_i Q_i(s, a) with a ~ pi(.|s) reparameterised, and alpha minimises
//!   -alpha (log pi(a|s) + target_entropy);
//! - the targets move towards the critics by `tau` after every update.
//!
//! The deployed policy is the deterministic one, tanh(mean(s)): `deployed_layers`.

use crate::nets::{adam, first_row, q, row, Hidden, Net};
use crate::replay::Batch;
use candle_core::{Device, Tensor, Var};
use candle_nn::{AdamW, Linear, Optimizer, VarMap};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

/// Bounds of the actor's log standard deviation (cleanrl's LOG_STD_MIN / LOG_STD_MAX).
const LOG_STD_MIN: f64 = -5.0;
const LOG_STD_MAX: f64 = 2.0;

/// SAC's hyperparameters. `Default` is the `paper` preset: the paper's shared values (section
/// 4: learning rates, gamma, tau, ReLU, tanh) and cleanrl's for what only SAC has.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, clap::Args)]
#[serde(deny_unknown_fields, default)]
pub struct SacConfig {
    /// Actor learning rate, Adam (paper 4: 1e-4).
    #[arg(long, default_value_t = 1e-4)]
    pub actor_lr: f64,
    /// Critic learning rate, Adam (paper 4: 1e-3).
    #[arg(long, default_value_t = 1e-3)]
    pub critic_lr: f64,
    /// Temperature learning rate, Adam on log alpha (cleanrl: the critic's rate).
    #[arg(long, default_value_t = 1e-3)]
    pub alpha_lr: f64,
    /// Initial temperature alpha (cleanrl starts log alpha at 0: alpha = 1).
    #[arg(long, default_value_t = 1.0)]
    pub initial_alpha: f64,
    /// Discount factor gamma (paper 4: 0.99), put into the transitions as they are stored.
    #[arg(long, default_value_t = 0.99)]
    pub gamma: f64,
    /// Soft target update rate tau (paper 4: 0.005).
    #[arg(long, default_value_t = 0.005)]
    pub tau: f64,
    /// Hidden layer widths of the actor's trunk and of each critic (cleanrl: 256,256).
    #[arg(long, value_delimiter = ',', default_values_t = vec![256usize, 256])]
    pub hidden: Vec<usize>,
    /// Critic updates per burst of actor/alpha updates; the burst has as many (cleanrl: 2).
    #[arg(long, default_value_t = 2)]
    pub policy_frequency: usize,
}

impl Default for SacConfig {
    fn default() -> Self {
        Self {
            actor_lr: 1e-4,
            critic_lr: 1e-3,
            alpha_lr: 1e-3,
            initial_alpha: 1.0,
            gamma: 0.99,
            tau: 0.005,
            hidden: vec![256, 256],
            policy_frequency: 2,
        }
    }
}

/// Losses of one update (actor and alpha only on policy updates).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SacLosses {
    /// Sum of both critics' mean squared TD errors.
    pub critic: f32,
    /// The last actor loss of the burst.
    pub actor: Option<f32>,
    /// The temperature after the update.
    pub alpha: f32,
}

/// A SAC learner.
pub struct Sac {
    config: SacConfig,
    n_act: usize,
    device: Device,
    varmap: VarMap,
    /// ReLU trunk; its last layer is linear and feeds both heads through a ReLU.
    trunk: Net,
    mean_head: Net,
    log_std_head: Net,
    critic1: Net,
    critic2: Net,
    critic1_target: Net,
    critic2_target: Net,
    log_alpha: Var,
    actor_opt: AdamW,
    critic_opt: AdamW,
    alpha_opt: AdamW,
    target_entropy: f64,
    rng: ChaCha8Rng,
    updates: usize,
}

impl Sac {
    /// A new learner whose actor sees `n_obs` values and critics `n_critic_obs` (more with a
    /// privileged critic, `replay` module docs), for `n_act` actions, every weight drawn from
    /// `seed`.
    pub fn new(
        config: SacConfig,
        n_obs: usize,
        n_critic_obs: usize,
        n_act: usize,
        seed: u64,
    ) -> candle_core::Result<Self> {
        if config.hidden.is_empty() {
            candle_core::bail!("SAC needs at least one hidden layer (the heads share the trunk)");
        }
        let device = Device::Cpu;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let varmap = VarMap::new();
        let width = *config.hidden.last().unwrap_or(&1);
        let trunk_sizes = [vec![n_obs], config.hidden.clone()].concat();
        let critic_sizes = [vec![n_critic_obs + n_act], config.hidden.clone(), vec![1]].concat();
        let mut net = |name: &str, sizes: &[usize]| {
            Net::new(&varmap, name, sizes, Hidden::Relu, &mut rng, &device)
        };
        let trunk = net("actor_trunk", &trunk_sizes)?;
        let mean_head = net("actor_mean", &[width, n_act])?;
        let log_std_head = net("actor_log_std", &[width, n_act])?;
        let critic1 = net("critic1", &critic_sizes)?;
        let critic2 = net("critic2", &critic_sizes)?;
        let critic1_target = net("critic1_target", &critic_sizes)?;
        let critic2_target = net("critic2_target", &critic_sizes)?;
        critic1_target.copy_from(&critic1)?;
        critic2_target.copy_from(&critic2)?;
        let log_alpha = Var::from_tensor(&Tensor::new(
            &[config.initial_alpha.max(1e-8).ln() as f32],
            &device,
        )?)?;
        varmap
            .data()
            .lock()
            .map_err(|_| candle_core::Error::Msg("var map lock poisoned".into()))?
            .insert("log_alpha".into(), log_alpha.clone());
        let actor_opt = adam(
            [trunk.vars(), mean_head.vars(), log_std_head.vars()].concat(),
            config.actor_lr,
        )?;
        let critic_opt = adam([critic1.vars(), critic2.vars()].concat(), config.critic_lr)?;
        let alpha_opt = adam(vec![log_alpha.clone()], config.alpha_lr)?;
        Ok(Self {
            target_entropy: -(n_act as f64),
            config,
            n_act,
            device,
            varmap,
            trunk,
            mean_head,
            log_std_head,
            critic1,
            critic2,
            critic1_target,
            critic2_target,
            log_alpha,
            actor_opt,
            critic_opt,
            alpha_opt,
            rng,
            updates: 0,
        })
    }

    /// Mean and log-std of the pre-squash Gaussian for a batch of observations.
    fn gaussian(&self, obs: &Tensor) -> candle_core::Result<(Tensor, Tensor)> {
        let h = self.trunk.forward(obs)?.relu()?;
        let mean = self.mean_head.forward(&h)?;
        let log_std = self.log_std_head.forward(&h)?.tanh()?;
        let log_std = ((log_std + 1.0)? * (0.5 * (LOG_STD_MAX - LOG_STD_MIN)))? + LOG_STD_MIN;
        Ok((mean, log_std?))
    }

    /// A reparameterised sample a = tanh(mean + std * eps) and its log-probability [N, 1].
    fn sample(&mut self, obs: &Tensor) -> candle_core::Result<(Tensor, Tensor)> {
        let (mean, log_std) = self.gaussian(obs)?;
        let n = mean.dim(0)?;
        let eps: Vec<f32> = (0..n * self.n_act)
            .map(|_| StandardNormal.sample(&mut self.rng))
            .collect();
        let eps = Tensor::from_vec(eps, (n, self.n_act), &self.device)?;
        let x = (&mean + (log_std.exp()? * &eps)?)?;
        let a = x.tanh()?;
        // log N(x; mean, std) = -eps^2/2 - log std - log(2 pi)/2, minus the tanh Jacobian.
        let log_normal =
            ((eps.sqr()? * -0.5)? - &log_std)? - 0.5 * (2.0 * std::f64::consts::PI).ln();
        let log_jacobian = ((1.0 - a.sqr()?)? + 1e-6)?.log()?;
        let log_prob = (log_normal? - log_jacobian)?.sum_keepdim(1)?;
        Ok((a, log_prob))
    }

    /// The action for one observation: a sample when `explore`, else tanh(mean).
    pub fn act(&mut self, obs: &[f32], explore: bool) -> candle_core::Result<Vec<f32>> {
        let obs = row(obs, &self.device)?;
        if explore {
            first_row(&self.sample(&obs)?.0)
        } else {
            first_row(&self.gaussian(&obs)?.0.tanh()?)
        }
    }

    /// The temperature alpha.
    pub fn alpha(&self) -> candle_core::Result<f32> {
        self.log_alpha
            .as_tensor()
            .exp()?
            .squeeze(0)?
            .to_scalar::<f32>()
    }

    /// One SAC update on `batch`.
    pub fn update(&mut self, batch: &Batch) -> candle_core::Result<SacLosses> {
        let alpha = self.alpha()? as f64;
        let tau = self.config.tau;
        let (next_act, next_log_prob) = self.sample(&batch.next_obs)?;
        let q_next = q(&self.critic1_target, &batch.next_critic_obs, &next_act)?.minimum(&q(
            &self.critic2_target,
            &batch.next_critic_obs,
            &next_act,
        )?)?;
        let soft_v = (q_next - (next_log_prob * alpha)?)?;
        let y = (&batch.reward + (soft_v * &batch.discount)?)?.detach();
        let q1 = q(&self.critic1, &batch.critic_obs, &batch.act)?;
        let q2 = q(&self.critic2, &batch.critic_obs, &batch.act)?;
        let critic_loss = ((&q1 - &y)?.sqr()?.mean_all()? + (&q2 - &y)?.sqr()?.mean_all()?)?;
        self.critic_opt.backward_step(&critic_loss)?;
        self.updates += 1;
        let mut actor = None;
        let every = self.config.policy_frequency.max(1);
        if self.updates.checked_rem(every) == Some(0) {
            for _ in 0..every {
                let alpha = self.alpha()? as f64;
                let (a, log_prob) = self.sample(&batch.obs)?;
                let q_pi = q(&self.critic1, &batch.critic_obs, &a)?.minimum(&q(
                    &self.critic2,
                    &batch.critic_obs,
                    &a,
                )?)?;
                let actor_loss = ((&log_prob * alpha)? - q_pi)?.mean_all()?;
                self.actor_opt.backward_step(&actor_loss)?;
                actor = Some(actor_loss.to_scalar::<f32>()?);
                let entropy_gap = (log_prob.detach() + self.target_entropy)?;
                let alpha_loss = (self
                    .log_alpha
                    .as_tensor()
                    .exp()?
                    .broadcast_mul(&entropy_gap)?
                    .neg()?)
                .mean_all()?;
                self.alpha_opt.backward_step(&alpha_loss)?;
            }
        }
        self.critic1_target.soft_update_from(&self.critic1, tau)?;
        self.critic2_target.soft_update_from(&self.critic2, tau)?;
        Ok(SacLosses {
            critic: critic_loss.to_scalar::<f32>()?,
            actor,
            alpha: self.alpha()?,
        })
    }

    /// The deterministic policy's layers, in order: the trunk (ReLU after each, including its
    /// last) then the mean head, to be squashed by tanh.
    pub fn deployed_layers(&self) -> Vec<&Linear> {
        self.trunk
            .layers()
            .iter()
            .chain(self.mean_head.layers())
            .collect()
    }

    /// Every parameter (actor, critics, targets, log alpha), for a safetensors checkpoint.
    pub fn varmap(&self) -> &VarMap {
        &self.varmap
    }

    /// The hyperparameters.
    pub fn config(&self) -> &SacConfig {
        &self.config
    }
}
