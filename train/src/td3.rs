//! TD3 (Fujimoto et al. 2018; paper section 2.1, eqs. 1-4), cleanrl's `td3_continuous_action.py`
//! read top to bottom: a deterministic actor pi_phi (ReLU hidden layers, tanh output in [-1, 1]),
//! twin critics Q_theta1, Q_theta2 and a target copy of each network.
//!
//! One `update` on a mini-batch:
//! - eq. 1: y = r + d min_i Q'_i(s', clip(pi'(s') + clip(eps, -c, c), -1, 1)),
//!   eps ~ N(0, policy_noise^2) (target policy smoothing), d the transition's discount (gamma;
//!   gamma^n for n-step returns; 0 at a terminal s': `replay`);
//! - eq. 2: both critics minimise the mean of (y - Q_i(s, a))^2;
//! - eq. 3, every `policy_delay` updates: the actor ascends Q_1(s, pi(s)) (minimises its negative
//!   mean), then eq. 4 moves every target towards its network by `tau`.
//!
//! Exploration adds noise of std `exploration_noise` to the actor's output, clipped to [-1, 1]:
//! white Gaussian noise (Fujimoto's) by default, or with `exploration_correlation` rho > 0 an
//! AR(1) process per env, n_t = rho n_(t-1) + sqrt(1 - rho^2) eps_t (a discrete
//! Ornstein-Uhlenbeck process with the same std), so that exploration moves the UAV somewhere
//! instead of averaging out within a few control periods ([`Exploration`]). With
//! `exploration_noise_final` the std falls linearly over the run ([`Td3::anneal`]).
//!
//! With `actor_average_tau > 0` a running average of the actor's weights (Polyak averaging
//! along the training trajectory, as the targets of eq. 4 but slower) is the actor that
//! deploys: a snapshot of it is not the single point of the actor's wandering that the
//! snapshot happened to hit.
//!
//! Learning from demonstrations (TD3+BC, Fujimoto & Gu 2021): given a mini-batch of
//! demonstrated transitions (s_d, a_d) and a weight alpha, the actor instead minimises
//! -lambda mean Q_1(s, pi(s)) + mean (pi(s_d) - a_d)^2 with lambda = alpha / mean |Q_1(s, pi(s))|
//! (lambda not differentiated). alpha = 0 is plain behaviour cloning (MSE), the warm start.

use crate::nets::{adam, first_row, q, row, Hidden, Net};
use crate::replay::Batch;
use candle_core::{Device, Tensor};
use candle_nn::{AdamW, Optimizer, VarMap};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};

/// TD3's hyperparameters. `Default` is the paper's `paper` preset (section 4) where the paper
/// gives a value and Fujimoto et al.'s / cleanrl's otherwise.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, clap::Args)]
#[serde(deny_unknown_fields, default)]
pub struct Td3Config {
    /// Actor learning rate, Adam (paper 4: 1e-4).
    #[arg(long, default_value_t = 1e-4)]
    pub actor_lr: f64,
    /// Critic learning rate, Adam (paper 4: 1e-3).
    #[arg(long, default_value_t = 1e-3)]
    pub critic_lr: f64,
    /// Discount factor gamma (paper 4: 0.99), put into the transitions as they are stored.
    #[arg(long, default_value_t = 0.99)]
    pub gamma: f64,
    /// Soft target update rate tau, eq. 4 (paper 4: 0.005).
    #[arg(long, default_value_t = 0.005)]
    pub tau: f64,
    /// Hidden layer widths of the actor and of each critic (the paper gives none; cleanrl: 256,256).
    #[arg(long, value_delimiter = ',', default_values_t = vec![256usize, 256])]
    pub hidden: Vec<usize>,
    /// Critic updates per actor and target update (Fujimoto: 2; paper 2.1: "updated two times").
    #[arg(long, default_value_t = 2)]
    pub policy_delay: usize,
    /// Std of the target policy smoothing noise eps in eq. 1, in action units (Fujimoto: 0.2).
    #[arg(long, default_value_t = 0.2)]
    pub policy_noise: f64,
    /// Clip c of the smoothing noise (Fujimoto: 0.5).
    #[arg(long, default_value_t = 0.5)]
    pub noise_clip: f64,
    /// Std of the Gaussian exploration noise added to the actor's output (Fujimoto: 0.1).
    #[arg(long, default_value_t = 0.1)]
    pub exploration_noise: f64,
    /// Added to the actor's loss: this much times the mean square of its output before the
    /// tanh (0: none, Fujimoto's). An actor pushed into tanh's flat tails gets no gradient
    /// back out of them; the penalty keeps its outputs where the gradient lives.
    #[arg(long, default_value_t = 0.0)]
    pub pre_tanh_penalty: f64,
    /// Correlation rho of the exploration noise from one step to the next, in [0, 1): 0 is
    /// white noise (Fujimoto's); rho decorrelates in about 1 / (1 - rho) steps.
    #[arg(long, default_value_t = 0.0)]
    pub exploration_correlation: f64,
    /// Std of the exploration noise at the end of training: the std falls linearly from
    /// `exploration_noise` at the first episode to this at the last (none: constant,
    /// Fujimoto's). Late in training the critic then learns from touchdowns flown close to
    /// the deterministic actor that deploys, not from ones scattered by the noise.
    #[arg(long)]
    pub exploration_noise_final: Option<f64>,
    /// Rate of the actor's running weight average (0: none, Fujimoto's). After every actor
    /// update the average moves this far towards the actor, as a target network does. The
    /// average is the actor that deploys (exported, validated, flown without exploration);
    /// the actor itself explores and learns. 1 / rate actor updates is its memory.
    #[arg(long, default_value_t = 0.0)]
    pub actor_average_tau: f64,
}

impl Default for Td3Config {
    fn default() -> Self {
        Self {
            actor_lr: 1e-4,
            critic_lr: 1e-3,
            gamma: 0.99,
            tau: 0.005,
            hidden: vec![256, 256],
            policy_delay: 2,
            policy_noise: 0.2,
            noise_clip: 0.5,
            exploration_noise: 0.1,
            pre_tanh_penalty: 0.0,
            exploration_correlation: 0.0,
            exploration_noise_final: None,
            actor_average_tau: 0.0,
        }
    }
}

/// The exploration noise of one env: its state carries over from step to step within an
/// episode; a new episode starts a new one.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Exploration {
    /// The last noise per action component (empty: none drawn yet).
    noise: Vec<f32>,
}

/// Losses of one update (the actor's only when it was updated).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Td3Losses {
    /// Sum of both critics' mean squared TD errors (eq. 2).
    pub critic: f32,
    /// -mean Q_1(s, pi(s)) (eq. 3), on delayed updates.
    pub actor: Option<f32>,
}

/// A TD3 learner: the networks, their targets, the optimisers and its own random stream.
pub struct Td3 {
    config: Td3Config,
    n_act: usize,
    device: Device,
    varmap: VarMap,
    actor: Net,
    actor_target: Net,
    /// The actor's running weight average, with `actor_average_tau > 0`.
    actor_average: Option<Net>,
    critic1: Net,
    critic2: Net,
    critic1_target: Net,
    critic2_target: Net,
    actor_opt: AdamW,
    critic_opt: AdamW,
    rng: ChaCha8Rng,
    updates: usize,
    /// The exploration noise's std now (`Td3::anneal`).
    exploration_std: f64,
}

impl Td3 {
    /// A new learner whose actor sees `n_obs` values and critics `n_critic_obs` (more with a
    /// privileged critic, `replay` module docs), for `n_act` actions, every weight drawn from
    /// `seed`.
    pub fn new(
        config: Td3Config,
        n_obs: usize,
        n_critic_obs: usize,
        n_act: usize,
        seed: u64,
    ) -> candle_core::Result<Self> {
        let device = Device::Cpu;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let varmap = VarMap::new();
        let sizes = |n_in: usize, n_out: usize| {
            let mut s = vec![n_in];
            s.extend(&config.hidden);
            s.push(n_out);
            s
        };
        let mut net = |name: &str, n_in, n_out| {
            Net::new(
                &varmap,
                name,
                &sizes(n_in, n_out),
                Hidden::Relu,
                &mut rng,
                &device,
            )
        };
        let actor = net("actor", n_obs, n_act)?;
        let actor_target = net("actor_target", n_obs, n_act)?;
        let critic1 = net("critic1", n_critic_obs + n_act, 1)?;
        let critic2 = net("critic2", n_critic_obs + n_act, 1)?;
        let critic1_target = net("critic1_target", n_critic_obs + n_act, 1)?;
        let critic2_target = net("critic2_target", n_critic_obs + n_act, 1)?;
        actor_target.copy_from(&actor)?;
        critic1_target.copy_from(&critic1)?;
        critic2_target.copy_from(&critic2)?;
        // A copy of the actor: its initial draws, from a stream of its own, are overwritten,
        // and the learner's stream stays that of a run without it.
        let actor_average = if config.actor_average_tau > 0.0 {
            let average = Net::new(
                &varmap,
                "actor_average",
                &sizes(n_obs, n_act),
                Hidden::Relu,
                &mut ChaCha8Rng::seed_from_u64(0),
                &device,
            )?;
            average.copy_from(&actor)?;
            Some(average)
        } else {
            None
        };
        let exploration_std = config.exploration_noise;
        let actor_opt = adam(actor.vars(), config.actor_lr)?;
        let critic_opt = adam([critic1.vars(), critic2.vars()].concat(), config.critic_lr)?;
        Ok(Self {
            config,
            n_act,
            device,
            varmap,
            actor,
            actor_target,
            actor_average,
            critic1,
            critic2,
            critic1_target,
            critic2_target,
            actor_opt,
            critic_opt,
            rng,
            updates: 0,
            exploration_std,
        })
    }

    /// Sets the exploration noise for training `progress` (0 at the first episode, 1 at the
    /// last) done: `exploration_noise`, falling linearly to `exploration_noise_final`.
    pub fn anneal(&mut self, progress: f64) {
        let c = &self.config;
        if let Some(last) = c.exploration_noise_final {
            let t = progress.clamp(0.0, 1.0);
            self.exploration_std = c.exploration_noise + t * (last - c.exploration_noise);
        }
    }

    /// The action for one observation: tanh(actor) plus the next exploration noise of
    /// `explore`'s env when exploring, else tanh(the deployed actor).
    pub fn act(
        &mut self,
        obs: &[f32],
        explore: Option<&mut Exploration>,
    ) -> candle_core::Result<Vec<f32>> {
        let net = if explore.is_some() {
            &self.actor
        } else {
            self.actor()
        };
        let mut action = first_row(&net.forward(&row(obs, &self.device)?)?.tanh()?)?;
        let std = self.exploration_std as f32;
        if let Some(exploration) = explore.filter(|_| std > 0.0) {
            let noise =
                Normal::new(0.0, std).map_err(|e| candle_core::Error::Msg(e.to_string()))?;
            let rho = self.config.exploration_correlation as f32;
            let fresh = (1.0 - rho * rho).sqrt();
            // The first step of an episode draws from the stationary distribution.
            let first = exploration.noise.is_empty();
            exploration.noise.resize(action.len(), 0.0);
            for (a, n) in action.iter_mut().zip(&mut exploration.noise) {
                let eps = noise.sample(&mut self.rng);
                *n = if first { eps } else { rho * *n + fresh * eps };
                *a = (*a + *n).clamp(-1.0, 1.0);
            }
        }
        Ok(action)
    }

    /// One TD3 update on `batch` (eqs. 1-4); with `bc = Some((demos, alpha))` the delayed actor
    /// update is TD3+BC's on the demonstrations' mini-batch (module docs; alpha 0: pure MSE).
    pub fn update(
        &mut self,
        batch: &Batch,
        bc: Option<(&Batch, f64)>,
    ) -> candle_core::Result<Td3Losses> {
        let c = &self.config;
        // Eq. 1: the smoothed target action and the clipped double-Q target.
        let n = batch.obs.dim(0)?;
        let noise = Normal::new(0.0, c.policy_noise as f32)
            .map_err(|e| candle_core::Error::Msg(e.to_string()))?;
        let eps: Vec<f32> = (0..n * self.n_act)
            .map(|_| {
                noise
                    .sample(&mut self.rng)
                    .clamp(-c.noise_clip as f32, c.noise_clip as f32)
            })
            .collect();
        let eps = Tensor::from_vec(eps, (n, self.n_act), &self.device)?;
        let next_act =
            (self.actor_target.forward(&batch.next_obs)?.tanh()? + eps)?.clamp(-1f32, 1f32)?;
        let q1_next = q(&self.critic1_target, &batch.next_critic_obs, &next_act)?;
        let q2_next = q(&self.critic2_target, &batch.next_critic_obs, &next_act)?;
        let y = (&batch.reward + (q1_next.minimum(&q2_next)? * &batch.discount)?)?.detach();
        // Eq. 2: both critics regress onto y.
        let q1 = q(&self.critic1, &batch.critic_obs, &batch.act)?;
        let q2 = q(&self.critic2, &batch.critic_obs, &batch.act)?;
        let critic_loss = ((&q1 - &y)?.sqr()?.mean_all()? + (&q2 - &y)?.sqr()?.mean_all()?)?;
        self.critic_opt.backward_step(&critic_loss)?;
        self.updates += 1;
        let mut losses = Td3Losses {
            critic: critic_loss.to_scalar::<f32>()?,
            actor: None,
        };
        // Eq. 3 and 4, delayed.
        if self.updates.checked_rem(self.config.policy_delay.max(1)) == Some(0) {
            let pre_tanh = self.actor.forward(&batch.obs)?;
            let pi = pre_tanh.tanh()?;
            let q_pi = q(&self.critic1, &batch.critic_obs, &pi)?;
            let actor_loss = match bc {
                None => q_pi.mean_all()?.neg()?,
                Some((demos, alpha)) => {
                    let lambda =
                        alpha / (q_pi.abs()?.mean_all()?.to_scalar::<f32>()? as f64 + 1e-6);
                    let pi_demo = self.actor.forward(&demos.obs)?.tanh()?;
                    let bc_loss = (pi_demo - &demos.act)?.sqr()?.mean_all()?;
                    ((q_pi.mean_all()? * -lambda)? + bc_loss)?
                }
            };
            let actor_loss = if c.pre_tanh_penalty > 0.0 {
                (actor_loss + (pre_tanh.sqr()?.mean_all()? * c.pre_tanh_penalty)?)?
            } else {
                actor_loss
            };
            self.actor_opt.backward_step(&actor_loss)?;
            losses.actor = Some(actor_loss.to_scalar::<f32>()?);
            let tau = self.config.tau;
            self.actor_target.soft_update_from(&self.actor, tau)?;
            self.critic1_target.soft_update_from(&self.critic1, tau)?;
            self.critic2_target.soft_update_from(&self.critic2, tau)?;
            if let Some(average) = &self.actor_average {
                average.soft_update_from(&self.actor, self.config.actor_average_tau)?;
            }
        }
        Ok(losses)
    }

    /// The deployed actor (the running average, if any): its layers, the last one to be
    /// squashed by tanh.
    pub fn actor(&self) -> &Net {
        self.actor_average.as_ref().unwrap_or(&self.actor)
    }

    /// Every network's parameters (actor, critics, targets), for a safetensors checkpoint.
    pub fn varmap(&self) -> &VarMap {
        &self.varmap
    }

    /// The hyperparameters.
    pub fn config(&self) -> &Td3Config {
        &self.config
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::replay::ReplayBuffer;
    use rand::Rng;

    /// A demonstrator on a 2-D observation: a = (0.8 x0, -0.5 x1, 0.3).
    fn demonstrated(obs: &[f32]) -> [f32; 3] {
        [0.8 * obs[0], -0.5 * obs[1], 0.3]
    }

    fn demos(seed: u64) -> ReplayBuffer {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut buffer = ReplayBuffer::new(512, 2, 3);
        for _ in 0..512 {
            let obs = [
                rng.random_range(-1.0f32..1.0),
                rng.random_range(-1.0f32..1.0),
            ];
            let next = [
                rng.random_range(-1.0f32..1.0),
                rng.random_range(-1.0f32..1.0),
            ];
            buffer.push(&obs, &demonstrated(&obs), -1.0, &next, 0.99);
        }
        buffer
    }

    /// Mean squared distance of the deterministic actor from the demonstrator on fixed probes.
    fn distance(td3: &mut Td3) -> f32 {
        let probes = [
            [-0.9f32, 0.4],
            [-0.3, -0.7],
            [0.0, 0.0],
            [0.5, 0.9],
            [0.8, -0.2],
        ];
        let mut sum = 0.0;
        for p in &probes {
            let a = td3.act(p, None).unwrap();
            sum += a
                .iter()
                .zip(demonstrated(p))
                .map(|(a, d)| (a - d).powi(2))
                .sum::<f32>();
        }
        sum / probes.len() as f32
    }

    /// `updates` updates on the demonstrations with TD3+BC weight `alpha` (None: plain TD3);
    /// the distance before and after, and the actor's outputs at a probe.
    /// `actor_average_tau`: the deployed actor's averaging rate.
    fn clone_demos(
        alpha: Option<f64>,
        updates: usize,
        seed: u64,
        actor_average_tau: f64,
    ) -> (f32, f32, Vec<f32>) {
        let config = Td3Config {
            actor_lr: 1e-3,
            hidden: vec![32, 32],
            actor_average_tau,
            ..Td3Config::default()
        };
        let mut td3 = Td3::new(config, 2, 2, 3, seed).unwrap();
        let buffer = demos(7);
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let before = distance(&mut td3);
        for _ in 0..updates {
            let batch = buffer.sample(64, &mut rng, &Device::Cpu).unwrap().unwrap();
            let demo = buffer.sample(64, &mut rng, &Device::Cpu).unwrap().unwrap();
            td3.update(&batch, alpha.map(|a| (&demo, a))).unwrap();
        }
        let after = distance(&mut td3);
        (before, after, td3.act(&[0.2, -0.4], None).unwrap())
    }

    #[test]
    fn behaviour_cloning_moves_the_actor_to_the_demonstrations() {
        let (before, after, _) = clone_demos(Some(0.0), 600, 1, 0.0);
        assert!(
            after < 0.1 * before && after < 0.01,
            "before {before}, after {after}"
        );
    }

    #[test]
    fn td3_bc_stays_nearer_the_demonstrations_than_td3() {
        // The toy's reward says nothing about the action, so plain TD3 follows an arbitrary
        // critic; TD3+BC's MSE term keeps pulling towards the demonstrated actions.
        let (_, td3, _) = clone_demos(None, 600, 1, 0.0);
        let (_, td3_bc, _) = clone_demos(Some(2.5), 600, 1, 0.0);
        let (_, td3_bc_light, _) = clone_demos(Some(0.25), 600, 1, 0.0);
        assert!(td3_bc < td3, "TD3+BC {td3_bc}, TD3 {td3}");
        assert!(
            td3_bc_light < td3_bc,
            "less Q weight, nearer: {td3_bc_light} vs {td3_bc}"
        );
    }

    #[test]
    fn learning_from_demonstrations_repeats_bit_for_bit() {
        let a = clone_demos(Some(2.5), 20, 3, 0.0);
        let b = clone_demos(Some(2.5), 20, 3, 0.0);
        assert_eq!(a.2, b.2);
        assert_eq!(a.1.to_bits(), b.1.to_bits());
        assert_ne!(
            a.2,
            clone_demos(Some(2.5), 20, 4, 0.0).2,
            "another seed, other weights"
        );
    }

    #[test]
    fn the_deployed_actor_is_the_running_average_of_the_actor() {
        // Rate 1: the average is the actor, and the training is the same bit for bit.
        let plain = clone_demos(Some(0.0), 50, 1, 0.0);
        assert_eq!(clone_demos(Some(0.0), 50, 1, 1.0), plain);
        // A rate too small to move it: the deployed actor is the initial one, while the actor
        // itself has learned the demonstrations (the behaviour cloning test, 600 updates).
        let (before, after, _) = clone_demos(Some(0.0), 600, 1, 1e-9);
        assert!(
            (after - before).abs() < 1e-4 * before,
            "{before} -> {after}"
        );
        let (_, slow, _) = clone_demos(Some(0.0), 600, 1, 0.01);
        assert!(slow < before && slow > clone_demos(Some(0.0), 600, 1, 0.0).1);
    }

    /// The noise added to a fixed observation's action over `steps` exploring steps, at
    /// training `progress` with `final_std` the exploration's last std.
    fn exploration_noise(
        correlation: f64,
        steps: usize,
        final_std: Option<f64>,
        progress: f64,
    ) -> Vec<f32> {
        let config = Td3Config {
            hidden: vec![8],
            exploration_noise: 0.1,
            exploration_correlation: correlation,
            exploration_noise_final: final_std,
            ..Td3Config::default()
        };
        let mut td3 = Td3::new(config, 2, 2, 1, 5).unwrap();
        td3.anneal(progress);
        let obs = [0.1, -0.2];
        let mean = td3.act(&obs, None).unwrap()[0];
        let mut exploration = Exploration::default();
        (0..steps)
            .map(|_| td3.act(&obs, Some(&mut exploration)).unwrap()[0] - mean)
            .collect()
    }

    #[test]
    fn correlated_exploration_keeps_its_std_and_carries_over_from_step_to_step() {
        for rho in [0.0f32, 0.9] {
            let noise = exploration_noise(f64::from(rho), 20_000, None, 1.0);
            let n = noise.len() as f32;
            let std = (noise.iter().map(|v| v * v).sum::<f32>() / n).sqrt();
            let lag1 = noise.windows(2).map(|w| w[0] * w[1]).sum::<f32>() / (n * std * std);
            assert!((std - 0.1).abs() < 0.01, "rho {rho}: std {std}");
            assert!(
                (lag1 - rho).abs() < 0.05,
                "rho {rho}: lag-1 correlation {lag1}"
            );
        }
    }

    #[test]
    fn annealed_exploration_falls_linearly_to_its_last_std() {
        for (progress, want) in [(0.0, 0.1f32), (0.5, 0.075), (1.0, 0.05), (2.0, 0.05)] {
            let noise = exploration_noise(0.0, 20_000, Some(0.05), progress);
            let std = (noise.iter().map(|v| v * v).sum::<f32>() / noise.len() as f32).sqrt();
            assert!((std - want).abs() < 0.004, "progress {progress}: std {std}");
        }
    }

    #[test]
    fn the_pre_tanh_penalty_keeps_the_actor_out_of_tanhs_tails() {
        // One state whose reward is the action: the critic learns Q = a, and the actor chases
        // a -> 1, deeper and deeper into tanh's flat tail unless the penalty holds it back.
        let act_after_training = |pre_tanh_penalty: f64| {
            let config = Td3Config {
                hidden: vec![16],
                actor_lr: 1e-2,
                critic_lr: 1e-2,
                pre_tanh_penalty,
                ..Td3Config::default()
            };
            let mut td3 = Td3::new(config, 1, 1, 1, 3).unwrap();
            let mut replay = ReplayBuffer::new(1_000, 1, 1);
            let mut rng = ChaCha8Rng::seed_from_u64(3);
            for _ in 0..500 {
                let a: f32 = rng.random_range(-1.0..1.0);
                replay.push(&[0.5], &[a], a, &[0.5], 0.0);
            }
            for _ in 0..600 {
                let batch = replay.sample(64, &mut rng, &Device::Cpu).unwrap().unwrap();
                td3.update(&batch, None).unwrap();
            }
            td3.act(&[0.5], None).unwrap()[0]
        };
        let free = act_after_training(0.0);
        let penalised = act_after_training(1.0);
        assert!(
            free > 0.99,
            "without the penalty the actor saturates: {free}"
        );
        assert!((0.1..0.8).contains(&penalised), "with it: {penalised}");
    }
}
