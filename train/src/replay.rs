//! The replay buffer B of TD3 and SAC: a fixed-capacity ring of transitions (s, a, r, s', done),
//! the oldest overwritten first, sampled uniformly with the learner's seeded RNG into candle
//! tensors.
//!
//! For an asymmetric actor-critic (Pinto et al. 2018) a stored observation is the critic's: the
//! actor's observation followed by privileged values only the simulator knows; a batch hands
//! the actor its leading `n_actor_obs` columns and the critics all of them.

use candle_core::{Device, Tensor};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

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
    done: Vec<f32>,
    /// Where the next transition goes.
    next: usize,
    len: usize,
}

/// A sampled mini-batch: the actor's `obs` and `next_obs` [N, n_actor_obs], the critics'
/// `critic_obs` and `next_critic_obs` [N, n_obs] (the same tensors without privileged values),
/// `act` [N, n_act], `reward` [N, 1], `done` [N, 1] (1.0 where s' is terminal, so no bootstrap
/// from it).
#[derive(Debug, Clone)]
pub struct Batch {
    pub obs: Tensor,
    pub next_obs: Tensor,
    pub critic_obs: Tensor,
    pub next_critic_obs: Tensor,
    pub act: Tensor,
    pub reward: Tensor,
    pub done: Tensor,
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
            done: vec![0.0; capacity],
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
    /// critic's (all `n_obs` values). `done` marks a terminal s'
    /// (success, crash): a time limit is not terminal for the value target, and the caller says so.
    ///
    /// # Panics
    /// If a slice does not have the buffer's width (a programming error, not user input).
    pub fn push(&mut self, obs: &[f32], act: &[f32], reward: f32, next_obs: &[f32], done: bool) {
        assert_eq!(obs.len(), self.n_obs, "observation width");
        assert_eq!(next_obs.len(), self.n_obs, "next observation width");
        assert_eq!(act.len(), self.n_act, "action width");
        let i = self.next;
        self.obs[i * self.n_obs..(i + 1) * self.n_obs].copy_from_slice(obs);
        self.next_obs[i * self.n_obs..(i + 1) * self.n_obs].copy_from_slice(next_obs);
        self.act[i * self.n_act..(i + 1) * self.n_act].copy_from_slice(act);
        self.reward[i] = reward;
        self.done[i] = if done { 1.0 } else { 0.0 };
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
        let mut done = Vec::with_capacity(batch_size);
        for _ in 0..batch_size {
            let i = rng.random_range(0..self.len);
            obs.extend_from_slice(&self.obs[i * no..(i + 1) * no]);
            next_obs.extend_from_slice(&self.next_obs[i * no..(i + 1) * no]);
            act.extend_from_slice(&self.act[i * na..(i + 1) * na]);
            reward.push(self.reward[i]);
            done.push(self.done[i]);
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
            done: Tensor::from_vec(done, (batch_size, 1), device)?,
        }))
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
            buffer.push(&[x, x], &[x], x, &[x + 1.0, x + 1.0], k == 4);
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
            let d: Vec<f32> = batch.done.flatten_all().unwrap().to_vec1().unwrap();
            (r, o, d)
        };
        let (r, o, d) = draw(7);
        // Only the last three transitions (2, 3, 4) survive; each row stays consistent.
        assert!(r.iter().all(|&x| (2.0..=4.0).contains(&x)));
        for ((&x, row), &done) in r.iter().zip(&o).zip(&d) {
            assert_eq!(row, &vec![x, x]);
            assert_eq!(done, if x == 4.0 { 1.0 } else { 0.0 });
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
                false,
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
}
