//! Observation normalisation for the learners: every value of the (critic's) observation
//! shifted by its running mean and divided by its running standard deviation (Welford's
//! algorithm over every observation the trial has met), as Stable-Baselines3's
//! `VecNormalize(norm_reward=False)`. The replay buffer keeps the raw observations and every
//! mini-batch is normalised with the current statistics, so old transitions follow the
//! statistics as they settle. The exported actor takes raw observations: the normalisation is
//! folded into its first layer ([`ObsNormalizer::fold_into`]), so the policy file and its
//! contract stay as they are.
//!
//! Why: the 3x3 state of a marker seen from 3.5 m is a few hundredths, the rangefinder a few
//! metres; unnormalised, the actor's first layer hardly sees the marker.

use candle_core::{Device, Tensor};

use policy::onnx::Dense;

/// The smallest standard deviation divided by: a value that has barely varied yet is not
/// blown up.
const MIN_STD: f64 = 1e-2;

/// Running mean and variance of each observation value.
#[derive(Debug, Clone, PartialEq)]
pub struct ObsNormalizer {
    count: f64,
    mean: Vec<f64>,
    /// Sum of squared deviations from the mean.
    m2: Vec<f64>,
}

impl ObsNormalizer {
    /// No observation seen yet: the identity (mean 0, std 1) until the first.
    pub fn new(n_values: usize) -> Self {
        Self {
            count: 0.0,
            mean: vec![0.0; n_values],
            m2: vec![0.0; n_values],
        }
    }

    /// Adds one observation (of `n_values` values; extra values are ignored).
    pub fn update(&mut self, obs: &[f32]) {
        self.count += 1.0;
        for ((mean, m2), &x) in self.mean.iter_mut().zip(&mut self.m2).zip(obs) {
            let x = f64::from(x);
            let delta = x - *mean;
            *mean += delta / self.count;
            *m2 += delta * (x - *mean);
        }
    }

    /// Per value: the mean and 1 / std, as used now.
    fn shift_scale(&self) -> (Vec<f32>, Vec<f32>) {
        if self.count == 0.0 {
            return (vec![0.0; self.mean.len()], vec![1.0; self.mean.len()]);
        }
        let scale = self
            .m2
            .iter()
            .map(|m2| (1.0 / (m2 / self.count).sqrt().max(MIN_STD)) as f32)
            .collect();
        (self.mean.iter().map(|&m| m as f32).collect(), scale)
    }

    /// `obs` normalised (its leading values, as many as it has).
    pub fn apply(&self, obs: &[f32]) -> Vec<f32> {
        let (shift, scale) = self.shift_scale();
        obs.iter()
            .zip(shift.iter().zip(&scale))
            .map(|(&x, (&m, &s))| (x - m) * s)
            .collect()
    }

    /// A batch `[N, n]` normalised (its `n` leading values).
    pub fn apply_tensor(&self, batch: &Tensor) -> candle_core::Result<Tensor> {
        let n = batch.dim(1)?;
        let (shift, scale) = self.shift_scale();
        let row = |v: Vec<f32>| Tensor::from_vec(v[..n].to_vec(), (1, n), &Device::Cpu);
        batch
            .broadcast_sub(&row(shift)?)?
            .broadcast_mul(&row(scale)?)
    }

    /// Folds the normalisation into `first`, the first layer of a network that was trained on
    /// normalised inputs: the layer then takes raw inputs and computes the same outputs.
    pub fn fold_into(&self, first: &mut Dense) {
        let (shift, scale) = self.shift_scale();
        for o in 0..first.n_out {
            let row = &mut first.weight[o * first.n_in..(o + 1) * first.n_in];
            let mut bias_shift = 0.0;
            for (i, w) in row.iter_mut().enumerate() {
                *w *= scale[i];
                bias_shift += *w * shift[i];
            }
            first.bias[o] -= bias_shift;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use policy::onnx::Activation;

    #[test]
    fn statistics_are_the_samples_and_folding_keeps_the_layers_output() {
        let mut norm = ObsNormalizer::new(2);
        assert_eq!(
            norm.apply(&[3.0, -1.0]),
            vec![3.0, -1.0],
            "identity at first"
        );
        for x in [[1.0f32, 0.02], [3.0, 0.04], [5.0, 0.06]] {
            norm.update(&x);
        }
        // Means 3 and 0.04; population stds sqrt(8/3) and 0.01633.
        let z = norm.apply(&[5.0, 0.04]);
        assert!((z[0] - 2.0 / (8.0f32 / 3.0).sqrt()).abs() < 1e-5, "{z:?}");
        assert!(z[1].abs() < 1e-5, "{z:?}");
        let t = Tensor::from_vec(vec![5.0f32, 0.04, 1.0, 0.06], (2, 2), &Device::Cpu).unwrap();
        let zt: Vec<Vec<f32>> = norm.apply_tensor(&t).unwrap().to_vec2().unwrap();
        assert_eq!(zt[0], z);
        assert_eq!(zt[1], norm.apply(&[1.0, 0.06]));

        let layer = Dense {
            weight: vec![0.5, -2.0, 1.5, 0.25],
            bias: vec![0.1, -0.3],
            n_in: 2,
            n_out: 2,
            activation: Activation::Relu,
        };
        let mut folded = layer.clone();
        norm.fold_into(&mut folded);
        for x in [[5.0f32, 0.04], [-2.0, 0.5], [0.0, 0.0]] {
            let normalized = norm.apply(&x);
            for o in 0..2 {
                let want: f32 = layer.bias[o]
                    + (0..2)
                        .map(|i| layer.weight[o * 2 + i] * normalized[i])
                        .sum::<f32>();
                let got: f32 =
                    folded.bias[o] + (0..2).map(|i| folded.weight[o * 2 + i] * x[i]).sum::<f32>();
                assert!(
                    (want - got).abs() < 1e-3 * want.abs().max(1.0),
                    "{want} vs {got}"
                );
            }
        }
    }
}
