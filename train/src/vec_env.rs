//! N landing environments stepped as one batch, over a fixed number of threads (EnvPool's
//! batched step, in process): what training steps when it runs more than one env.
//!
//! Every env is a [`LandingEnv`] of the same parameters, reset and stepped on its own; a batch
//! step hands env i action i and gathers the steps in env order. Which thread steps which env
//! changes nothing: an env's episode depends on its spec, seed and actions alone, so a batch
//! step gives what N single envs give, bit for bit (tested).

use sitl::world::EpisodeSpec;

use crate::env::{EnvError, EnvParams, LandingEnv, Step};

/// N envs and the threads that step them.
pub struct VecEnv {
    envs: Vec<LandingEnv>,
    threads: usize,
}

impl VecEnv {
    /// `n` (>= 1) envs of `params`, stepped over `threads` threads (at least 1, at most `n`;
    /// 1 steps them in the caller's thread).
    pub fn new(params: &EnvParams, n: usize, threads: usize) -> Result<Self, EnvError> {
        let envs = (0..n.max(1))
            .map(|_| LandingEnv::new(params.clone()))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Self {
            threads: threads.clamp(1, envs.len()),
            envs,
        })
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
        if self.threads == 1 {
            return self
                .envs
                .iter_mut()
                .zip(actions)
                .map(|(env, &a)| env.step(a))
                .collect();
        }
        let per_thread = self.envs.len().div_ceil(self.threads);
        std::thread::scope(|scope| {
            let handles: Vec<_> = self
                .envs
                .chunks_mut(per_thread)
                .zip(actions.chunks(per_thread))
                .map(|(envs, actions)| {
                    scope.spawn(move || {
                        envs.iter_mut()
                            .zip(actions)
                            .map(|(env, &a)| env.step(a))
                            .collect::<Vec<_>>()
                    })
                })
                .collect();
            handles
                .into_iter()
                .flat_map(|h| match h.join() {
                    Ok(steps) => steps,
                    Err(panic) => std::panic::resume_unwind(panic),
                })
                .collect()
        })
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
