//! N landing environments stepped as one batch, over a fixed number of threads (EnvPool's
//! batched step, in process): what training steps when it runs more than one env.
//!
//! Every env is a [`LandingEnv`] of the same parameters, reset and stepped on its own; a batch
//! step hands env i action i and gathers the steps in env order. The threads are a pool that
//! lives as long as the `VecEnv` (spawning threads on every step costs more than it gains on
//! this machine), and each takes the next env not yet stepped, so that a slow env (one that
//! runs an acquisition) holds up no other. Which thread steps which env changes nothing: an
//! env's episode depends on its spec, seed and actions alone, so a batch step gives what N
//! single envs give, bit for bit (tested). The envs share one copy of the camera's textures.

use rayon::prelude::*;
use sitl::world::EpisodeSpec;

use crate::env::{EnvError, EnvParams, LandingEnv, Step};

/// N envs and the threads that step them.
pub struct VecEnv {
    envs: Vec<LandingEnv>,
    /// None: the envs are stepped in the caller's thread.
    pool: Option<rayon::ThreadPool>,
}

impl VecEnv {
    /// `n` (>= 1) envs of `params`, stepped over `threads` threads (at least 1, at most `n`;
    /// 1 steps them in the caller's thread).
    pub fn new(params: &EnvParams, n: usize, threads: usize) -> Result<Self, EnvError> {
        // Clones: one copy of the camera's textures for the batch.
        let first = LandingEnv::new(params.clone())?;
        let envs = vec![first; n.max(1)];
        let threads = threads.clamp(1, envs.len());
        let pool = if threads == 1 {
            None
        } else {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .thread_name(|i| format!("env-{i}"))
                .build()
                .map_err(|e| EnvError::Threads(e.to_string()))?;
            Some(pool)
        };
        Ok(Self { envs, pool })
    }

    /// The number of envs.
    pub fn len(&self) -> usize {
        self.envs.len()
    }

    /// Always false: a `VecEnv` holds at least one env.
    pub fn is_empty(&self) -> bool {
        self.envs.is_empty()
    }

    /// Env `i`.
    pub fn env(&self, i: usize) -> &LandingEnv {
        &self.envs[i]
    }

    /// Env `i`, mutably (to reset it, or to read its frame).
    pub fn env_mut(&mut self, i: usize) -> &mut LandingEnv {
        &mut self.envs[i]
    }

    /// Resets env `i` to `spec` and `seed`; its first observation.
    pub fn reset(&mut self, i: usize, spec: &EpisodeSpec, seed: u64) -> Vec<f32> {
        self.envs[i].reset(spec, seed)
    }

    /// One control step of every env, env i with `actions[i]` (an env whose episode has ended
    /// returns its end again, as [`LandingEnv::step`]).
    ///
    /// # Panics
    /// If `actions` does not hold one action per env (a programming error).
    pub fn step(&mut self, actions: &[[f32; 3]]) -> Vec<Step> {
        assert_eq!(actions.len(), self.envs.len(), "one action per env");
        let envs = &mut self.envs;
        match &self.pool {
            None => envs
                .iter_mut()
                .zip(actions)
                .map(|(env, &a)| env.step(a))
                .collect(),
            // One task per env (rayon keeps the order of a collect).
            Some(pool) => pool.install(|| {
                envs.par_iter_mut()
                    .with_max_len(1)
                    .zip(actions.par_iter())
                    .map(|(env, &a)| env.step(a))
                    .collect()
            }),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use sitl::world::Scenario;

    /// A deterministic action that varies with the env, the step and the observation.
    fn action(i: usize, k: usize, obs: &[f32]) -> [f32; 3] {
        let phase = (i * 7 + k) as f32 * 0.3;
        [0.6 * phase.sin(), 0.6 * phase.cos(), 0.9 + 0.1 * obs[4]]
    }

    #[test]
    fn a_batch_step_equals_n_single_envs_bit_for_bit() {
        let params = EnvParams::default();
        let n = 3;
        let specs: Vec<(EpisodeSpec, u64)> = (0..n as u64)
            .map(|i| (Scenario::frontier().sample(20 + i), 20 + i))
            .collect();
        let mut batch = VecEnv::new(&params, n, 2).expect("valid");
        let mut singles: Vec<LandingEnv> = (0..n)
            .map(|_| LandingEnv::new(params.clone()).expect("valid"))
            .collect();
        let mut obs = Vec::new();
        for (i, (spec, seed)) in specs.iter().enumerate() {
            let first = batch.reset(i, spec, *seed);
            assert_eq!(first, singles[i].reset(spec, *seed));
            obs.push(first);
        }
        let mut ended = 0;
        for k in 0..60 {
            let actions: Vec<[f32; 3]> = (0..n).map(|i| action(i, k, &obs[i])).collect();
            let steps = batch.step(&actions);
            for (i, step) in steps.iter().enumerate() {
                // As text: bit for bit, and a NaN landing distance equals itself.
                let single = singles[i].step(actions[i]);
                assert_eq!(
                    format!("{step:?}"),
                    format!("{single:?}"),
                    "env {i}, step {k}"
                );
                obs[i] = step.obs.clone();
                ended += usize::from(step.done);
            }
        }
        assert!(ended > 0, "some episodes end within the steps compared");
    }
}
