//! The replay buffer B of TD3 and SAC: a fixed-capacity ring of transitions (s, a, r, s',
//! discount), the oldest overwritten first, sampled uniformly with the learner's seeded RNG into
//! candle tensors. A transition's discount is the factor on the value bootstrapped from s':
//! gamma for one step, gamma^m for the m-step transitions `NStep` folds an episode into, 0 when
//! s' is terminal.
//!
//! For an asymmetric actor-critic (Pinto et al. 2018) a stored observation is the critic's: the
//! actor's observation followed by privileged values only the simulator knows; a batch hands
//! the actor its leading `n_actor_obs` columns and the critics all of them.

use candle_core::{Device, Tensor};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use std::collections::VecDeque;

/// A fixed-capacity ring of transitions stored flat (row-major) as f32.
#[derive(Debug, Clone)]
pub struct ReplayBuffer {
    capacity: usize,
    /// Width of a stored (critic) observation.
    n_obs: usize,
    /// Its leading columns the actor sees.
    n_actor_obs: usize,
    n_act: usize,
    obs: Vec<f32>,
    act: Vec<f32>,
    reward: Vec<f32>,
    next_obs: Vec<f32>,
    discount: Vec<f32>,
    /// Where the next transition goes.
    next: usize,
    len: usize,
}

/// A sampled mini-batch: the actor's `obs` and `next_obs` [N, n_actor_obs], the critics'
/// `critic_obs` and `next_critic_obs` [N, n_obs] (the same tensors without privileged values),
/// `act` [N, n_act], `reward` [N, 1], `discount` [N, 1] (the factor on the value of s'; 0
/// where s' is terminal).
#[derive(Debug, Clone)]
pub struct Batch {
    pub obs: Tensor,
    pub next_obs: Tensor,
    pub critic_obs: Tensor,
    pub next_critic_obs: Tensor,
    pub act: Tensor,
    pub reward: Tensor,
    pub discount: Tensor,
}

impl ReplayBuffer {
    /// An empty buffer for `capacity` transitions (> 0) whose actor and critics see the same
    /// `n_obs` values.
    pub fn new(capacity: usize, n_obs: usize, n_act: usize) -> Self {
        Self::asymmetric(capacity, n_obs, n_obs, n_act)
    }

    /// An empty buffer whose stored observations have `n_obs` values of which the actor sees
    /// the first `n_actor_obs` (<= n_obs).
    pub fn asymmetric(capacity: usize, n_actor_obs: usize, n_obs: usize, n_act: usize) -> Self {
        let capacity = capacity.max(1);
        Self {
            capacity,
            n_obs,
            n_actor_obs: n_actor_obs.min(n_obs),
            n_act,
            obs: vec![0.0; capacity * n_obs],
            act: vec![0.0; capacity * n_act],
            reward: vec![0.0; capacity],
            next_obs: vec![0.0; capacity * n_obs],
            discount: vec![0.0; capacity],
            next: 0,
            len: 0,
        }
    }

    /// Transitions held.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Whether none is held.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Capacity in transitions.
    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// Stores one transition, overwriting the oldest when full; `obs` and `next_obs` are the
    /// critic's (all `n_obs` values). `discount` is the factor on the value of s': 0 for a
    /// terminal s' (success, crash), gamma^m after m steps otherwise (a time limit is not
    /// terminal for the value target: the caller says so).
    ///
    /// # Panics
    /// If a slice does not have the buffer's width (a programming error, not user input).
    pub fn push(&mut self, obs: &[f32], act: &[f32], reward: f32, next_obs: &[f32], discount: f32) {
        assert_eq!(obs.len(), self.n_obs, "observation width");
        assert_eq!(next_obs.len(), self.n_obs, "next observation width");
        assert_eq!(act.len(), self.n_act, "action width");
        let i = self.next;
        self.obs[i * self.n_obs..(i + 1) * self.n_obs].copy_from_slice(obs);
        self.next_obs[i * self.n_obs..(i + 1) * self.n_obs].copy_from_slice(next_obs);
        self.act[i * self.n_act..(i + 1) * self.n_act].copy_from_slice(act);
        self.reward[i] = reward;
        self.discount[i] = discount;
        self.next = (i + 1) % self.capacity;
        self.len = (self.len + 1).min(self.capacity);
    }

    /// `batch_size` transitions drawn uniformly with replacement (None while empty).
    pub fn sample(
        &self,
        batch_size: usize,
        rng: &mut ChaCha8Rng,
        device: &Device,
    ) -> candle_core::Result<Option<Batch>> {
        if self.len == 0 || batch_size == 0 {
            return Ok(None);
        }
        let (no, na) = (self.n_obs, self.n_act);
        let mut obs = Vec::with_capacity(batch_size * no);
        let mut next_obs = Vec::with_capacity(batch_size * no);
        let mut act = Vec::with_capacity(batch_size * na);
        let mut reward = Vec::with_capacity(batch_size);
        let mut discount = Vec::with_capacity(batch_size);
        for _ in 0..batch_size {
            let i = rng.random_range(0..self.len);
            obs.extend_from_slice(&self.obs[i * no..(i + 1) * no]);
            next_obs.extend_from_slice(&self.next_obs[i * no..(i + 1) * no]);
            act.extend_from_slice(&self.act[i * na..(i + 1) * na]);
            reward.push(self.reward[i]);
            discount.push(self.discount[i]);
        }
        let critic_obs = Tensor::from_vec(obs, (batch_size, no), device)?;
        let next_critic_obs = Tensor::from_vec(next_obs, (batch_size, no), device)?;
        let actor_part = |t: &Tensor| -> candle_core::Result<Tensor> {
            if self.n_actor_obs == no {
                Ok(t.clone())
            } else {
                t.narrow(1, 0, self.n_actor_obs)?.contiguous()
            }
        };
        Ok(Some(Batch {
            obs: actor_part(&critic_obs)?,
            next_obs: actor_part(&next_critic_obs)?,
            critic_obs,
            next_critic_obs,
            act: Tensor::from_vec(act, (batch_size, na), device)?,
            reward: Tensor::from_vec(reward, (batch_size, 1), device)?,
            discount: Tensor::from_vec(discount, (batch_size, 1), device)?,
        }))
    }
}

/// Folds one episode's steps into n-step transitions (Sutton & Barto 7.1; uncorrected, as in
/// Rainbow and D4PG): from s_t, a_t the discounted sum of the next m rewards, s_{t+m} and
/// gamma^m, with m = n except in the episode's last n - 1 steps, which end at its last state.
/// A success's +100 reaches the critic's target of the state n - 1 steps before it in one
/// update instead of n - 1. With n = 1 these are the one-step transitions, bit for bit.
#[derive(Debug, Clone)]
pub struct NStep {
    n: usize,
    gamma: f32,
    /// The episode's last steps whose transitions are not complete: (s, a, r).
    pending: VecDeque<(Vec<f32>, Vec<f32>, f32)>,
}

impl NStep {
    /// An accumulator of `n` (>= 1) steps discounted by `gamma`.
    pub fn new(n: usize, gamma: f32) -> Self {
        Self {
            n: n.max(1),
            gamma,
            pending: VecDeque::with_capacity(n.max(1)),
        }
    }

    /// Adds the step from `obs` with `act`, paid `reward`, to `next_obs`, and stores in `replay`
    /// every transition it completes. `end` is None while the episode goes on and
    /// `Some(terminal)` on its last step: then every pending transition is stored, ending at
    /// `next_obs` (no bootstrap if `terminal`).
    pub fn push(
        &mut self,
        replay: &mut ReplayBuffer,
        obs: &[f32],
        act: &[f32],
        reward: f32,
        next_obs: &[f32],
        end: Option<bool>,
    ) {
        self.pending.push_back((obs.to_vec(), act.to_vec(), reward));
        match end {
            None if self.pending.len() == self.n => self.store_front(replay, next_obs, false),
            None => {}
            Some(terminal) => {
                while !self.pending.is_empty() {
                    self.store_front(replay, next_obs, terminal);
                }
            }
        }
    }

    /// Stores the oldest pending step's transition to `next_obs`, over all pending rewards.
    fn store_front(&mut self, replay: &mut ReplayBuffer, next_obs: &[f32], terminal: bool) {
        let (mut sum, mut factor) = (0.0f32, 1.0f32);
        for (_, _, reward) in &self.pending {
            sum += factor * reward;
            factor *= self.gamma;
        }
        let discount = if terminal { 0.0 } else { factor };
        if let Some((obs, act, _)) = self.pending.pop_front() {
            replay.push(&obs, &act, sum, next_obs, discount);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn ring_overwrites_oldest_and_sampling_is_seeded() {
        let mut buffer = ReplayBuffer::new(3, 2, 1);
        assert!(buffer.is_empty());
        for k in 0..5 {
            let x = k as f32;
            buffer.push(
                &[x, x],
                &[x],
                x,
                &[x + 1.0, x + 1.0],
                if k == 4 { 0.0 } else { 0.99 },
            );
        }
        assert_eq!(buffer.len(), 3);
        let dev = Device::Cpu;
        let draw = |seed| {
            let batch = buffer
                .sample(64, &mut ChaCha8Rng::seed_from_u64(seed), &dev)
                .unwrap()
                .unwrap();
            let r: Vec<f32> = batch.reward.flatten_all().unwrap().to_vec1().unwrap();
            let o: Vec<Vec<f32>> = batch.obs.to_vec2().unwrap();
            let d: Vec<f32> = batch.discount.flatten_all().unwrap().to_vec1().unwrap();
            (r, o, d)
        };
        let (r, o, d) = draw(7);
        // Only the last three transitions (2, 3, 4) survive; each row stays consistent.
        assert!(r.iter().all(|&x| (2.0..=4.0).contains(&x)));
        for ((&x, row), &discount) in r.iter().zip(&o).zip(&d) {
            assert_eq!(row, &vec![x, x]);
            assert_eq!(discount, if x == 4.0 { 0.0 } else { 0.99 });
        }
        for x in [2.0, 3.0, 4.0] {
            assert!(r.contains(&x), "uniform draw should hit {x}");
        }
        assert_eq!(draw(7).0, r);
        assert_ne!(draw(8).0, r);
    }

    #[test]
    fn an_asymmetric_batch_gives_the_actor_its_leading_columns_and_the_critics_all() {
        let mut buffer = ReplayBuffer::asymmetric(8, 2, 3, 1);
        for k in 0..4 {
            let x = k as f32;
            buffer.push(
                &[x, x + 0.5, -x],
                &[x],
                x,
                &[x + 1.0, x + 1.5, -x - 1.0],
                0.99,
            );
        }
        let batch = buffer
            .sample(16, &mut ChaCha8Rng::seed_from_u64(1), &Device::Cpu)
            .unwrap()
            .unwrap();
        let actor: Vec<Vec<f32>> = batch.obs.to_vec2().unwrap();
        let critic: Vec<Vec<f32>> = batch.critic_obs.to_vec2().unwrap();
        let next_actor: Vec<Vec<f32>> = batch.next_obs.to_vec2().unwrap();
        let r: Vec<f32> = batch.reward.flatten_all().unwrap().to_vec1().unwrap();
        for (((a, c), n), x) in actor.iter().zip(&critic).zip(&next_actor).zip(&r) {
            assert_eq!(a, &vec![*x, x + 0.5]);
            assert_eq!(c, &vec![*x, x + 0.5, -x]);
            assert_eq!(n, &vec![x + 1.0, x + 1.5]);
        }
    }

    /// Every stored transition by its observation's first value: (reward, next obs' first
    /// value, discount).
    fn stored(buffer: &ReplayBuffer) -> Vec<(f32, f32, f32, f32)> {
        let batch = buffer
            .sample(512, &mut ChaCha8Rng::seed_from_u64(1), &Device::Cpu)
            .unwrap()
            .unwrap();
        let column = |t: &Tensor| -> Vec<f32> {
            t.narrow(1, 0, 1)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1()
                .unwrap()
        };
        let (o, n) = (column(&batch.obs), column(&batch.next_obs));
        let r = column(&batch.reward);
        let d = column(&batch.discount);
        let mut rows: Vec<_> = (0..o.len()).map(|i| (o[i], r[i], n[i], d[i])).collect();
        rows.sort_by(|a, b| a.partial_cmp(b).unwrap());
        rows.dedup();
        rows
    }

    /// An episode of `rewards.len()` steps from state 0 to state k (state k + 1 after step k).
    fn episode(n: usize, rewards: &[f32], terminal: bool) -> ReplayBuffer {
        let mut buffer = ReplayBuffer::new(64, 1, 1);
        let mut nstep = NStep::new(n, 0.5);
        for (k, &reward) in rewards.iter().enumerate() {
            let last = k + 1 == rewards.len();
            let (s, next) = (k as f32, k as f32 + 1.0);
            nstep.push(
                &mut buffer,
                &[s],
                &[0.0],
                reward,
                &[next],
                last.then_some(terminal),
            );
        }
        buffer
    }

    #[test]
    fn n_step_transitions_sum_the_discounted_rewards_and_bootstrap_after_them() {
        // Three steps per transition, gamma 0.5: from state 0, 1 + 0.5 * 2 + 0.25 * 4 = 3 to
        // state 3 with discount 0.125; the last two steps end at the last state (5), and a
        // terminal end bootstraps nothing.
        let rewards = [1.0, 2.0, 4.0, 8.0, 16.0];
        assert_eq!(
            stored(&episode(3, &rewards, true)),
            vec![
                (0.0, 3.0, 3.0, 0.125),
                (1.0, 6.0, 4.0, 0.125),
                (2.0, 12.0, 5.0, 0.0),
                (3.0, 16.0, 5.0, 0.0),
                (4.0, 16.0, 5.0, 0.0),
            ]
        );
        // A time limit is no terminal state: the short transitions bootstrap, gamma^m.
        let timed_out = stored(&episode(3, &rewards, false));
        let discounts: Vec<f32> = timed_out.iter().map(|row| row.3).collect();
        assert_eq!(discounts, vec![0.125, 0.125, 0.125, 0.25, 0.5]);
    }

    #[test]
    fn one_step_transitions_are_the_steps_themselves() {
        let rewards = [1.0, -2.0, 3.0];
        assert_eq!(
            stored(&episode(1, &rewards, true)),
            vec![
                (0.0, 1.0, 1.0, 0.5),
                (1.0, -2.0, 2.0, 0.5),
                (2.0, 3.0, 3.0, 0.0)
            ]
        );
    }
}
