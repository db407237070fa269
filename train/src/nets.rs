//! Small fully connected networks on candle (CPU, f32), initialised from the caller's seeded
//! RNG so that the same seed gives the same weights, bit for bit (candle's own random init
//! draws from a global generator and is not used). Shared by TD3, SAC and the difficulty
//! discriminator of Land-ACL.

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{Linear, Module, VarMap};
use policy::onnx::{Activation, Dense};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

/// The activation between hidden layers. The output layer is linear; callers squash it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Hidden {
    /// max(0, x): the paper's actor and critics (section 4, "ReLUs for all hidden layers").
    Relu,
    /// max(slope x, x): the difficulty discriminator (Table 2).
    LeakyRelu {
        /// Slope for x < 0 (PyTorch's default is 0.01).
        negative_slope: f64,
    },
}

/// A multilayer perceptron `sizes[0] -> sizes[1] -> ... -> sizes[n]` whose parameters live in a
/// `VarMap` under `PREFIX.l{i}.weight` / `PREFIX.l{i}.bias` (so one safetensors checkpoint holds
/// every network of a learner).
#[derive(Debug, Clone)]
pub struct Net {
    layers: Vec<Linear>,
    vars: Vec<Var>,
    hidden: Hidden,
}

impl Net {
    /// A new network with PyTorch's default `nn.Linear` initialisation (weights and biases
    /// uniform in +-1/sqrt(fan_in)), drawn from `rng`, registered in `varmap` under `prefix`.
    pub fn new(
        varmap: &VarMap,
        prefix: &str,
        sizes: &[usize],
        hidden: Hidden,
        rng: &mut ChaCha8Rng,
        device: &Device,
    ) -> candle_core::Result<Self> {
        if sizes.len() < 2 || sizes.contains(&0) {
            candle_core::bail!(
                "a network needs at least an input and an output size, all > 0: {sizes:?}"
            );
        }
        let mut layers = Vec::with_capacity(sizes.len() - 1);
        let mut vars = Vec::with_capacity(2 * (sizes.len() - 1));
        let mut data = varmap
            .data()
            .lock()
            .map_err(|_| candle_core::Error::Msg("var map lock poisoned".into()))?;
        for (i, pair) in sizes.windows(2).enumerate() {
            let (n_in, n_out) = (pair[0], pair[1]);
            let bound = 1.0 / (n_in as f32).sqrt();
            let mut uniform = |n: usize| -> Vec<f32> {
                (0..n).map(|_| rng.random_range(-bound..bound)).collect()
            };
            let weight = Var::from_tensor(&Tensor::from_vec(
                uniform(n_out * n_in),
                (n_out, n_in),
                device,
            )?)?;
            let bias = Var::from_tensor(&Tensor::from_vec(uniform(n_out), n_out, device)?)?;
            data.insert(format!("{prefix}.l{i}.weight"), weight.clone());
            data.insert(format!("{prefix}.l{i}.bias"), bias.clone());
            layers.push(Linear::new(
                weight.as_tensor().clone(),
                Some(bias.as_tensor().clone()),
            ));
            vars.push(weight);
            vars.push(bias);
        }
        Ok(Self {
            layers,
            vars,
            hidden,
        })
    }

    /// The output for a batch `x` of shape [batch, sizes[0]]: hidden activation after every
    /// layer but the last, which stays linear.
    pub fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let last = self.layers.len() - 1;
        let mut x = x.clone();
        for (i, layer) in self.layers.iter().enumerate() {
            x = layer.forward(&x)?;
            if i < last {
                x = match self.hidden {
                    Hidden::Relu => x.relu()?,
                    Hidden::LeakyRelu { negative_slope } => {
                        candle_nn::ops::leaky_relu(&x, negative_slope)?
                    }
                };
            }
        }
        Ok(x)
    }

    /// The trainable parameters, for an optimiser.
    pub fn vars(&self) -> Vec<Var> {
        self.vars.clone()
    }

    /// The layers, in order (for ONNX export).
    pub fn layers(&self) -> &[Linear] {
        &self.layers
    }

    /// Polyak averaging (paper eq. 4): self <- tau * source + (1 - tau) * self.
    pub fn soft_update_from(&self, source: &Net, tau: f64) -> candle_core::Result<()> {
        for (target, source) in self.vars.iter().zip(&source.vars) {
            let mixed = ((source.as_tensor() * tau)? + (target.as_tensor() * (1.0 - tau))?)?;
            target.set(&mixed)?;
        }
        Ok(())
    }

    /// A copy of `source`'s parameters (target networks start equal to their sources).
    pub fn copy_from(&self, source: &Net) -> candle_core::Result<()> {
        for (target, source) in self.vars.iter().zip(&source.vars) {
            target.set(&source.as_tensor().copy()?)?;
        }
        Ok(())
    }
}

/// Q(s, a) for a batch: a critic sees [s, a] concatenated (TD3's and SAC's critics).
pub fn q(critic: &Net, obs: &Tensor, act: &Tensor) -> candle_core::Result<Tensor> {
    critic.forward(&Tensor::cat(&[obs, act], 1)?)
}

/// Adam as in the paper (section 4: "the Adam optimizer"): candle's AdamW without weight decay.
pub fn adam(vars: Vec<Var>, learning_rate: f64) -> candle_core::Result<candle_nn::AdamW> {
    use candle_nn::Optimizer;
    candle_nn::AdamW::new(
        vars,
        candle_nn::ParamsAdamW {
            lr: learning_rate,
            weight_decay: 0.0,
            ..Default::default()
        },
    )
}

/// One row of observations as a [1, n] tensor.
pub fn row(values: &[f32], device: &Device) -> candle_core::Result<Tensor> {
    Tensor::from_slice(values, (1, values.len()), device)
}

/// The first row of a [1, n] tensor.
pub fn first_row(t: &Tensor) -> candle_core::Result<Vec<f32>> {
    t.to_dtype(DType::F32)?.squeeze(0)?.to_vec1::<f32>()
}

/// Why a candle layer could not become an exportable one.
#[derive(Debug, thiserror::Error)]
pub enum ExportLayerError {
    #[error("reading a candle tensor: {0}")]
    Candle(#[from] candle_core::Error),
    #[error(transparent)]
    Layer(#[from] policy::onnx::ExportError),
}

/// The exportable layer of a candle `Linear` (weight `[out, in]`, optional bias `[out]`; a
/// missing bias becomes zeros) followed by `activation`.
pub fn dense(linear: &Linear, activation: Activation) -> Result<Dense, ExportLayerError> {
    let weight = linear.weight().to_dtype(DType::F32)?;
    let (n_out, n_in) = weight.dims2()?;
    let weight = weight.flatten_all()?.to_vec1::<f32>()?;
    let bias = match linear.bias() {
        Some(b) => b.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?,
        None => vec![0.0; n_out],
    };
    Ok(Dense::new(weight, bias, n_in, n_out, activation)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use policy::onnx::Mlp;
    use rand::SeedableRng;

    #[test]
    fn same_seed_same_weights_and_soft_update_moves_towards_source() {
        let dev = Device::Cpu;
        let make = |seed| {
            let map = VarMap::new();
            let net = Net::new(
                &map,
                "n",
                &[3, 4, 2],
                Hidden::Relu,
                &mut ChaCha8Rng::seed_from_u64(seed),
                &dev,
            )
            .unwrap();
            (map, net)
        };
        let (_, a) = make(1);
        let (_, b) = make(1);
        let (_, c) = make(2);
        let x = Tensor::new(&[[0.1f32, -0.5, 2.0]], &dev).unwrap();
        let ya = first_row(&a.forward(&x).unwrap()).unwrap();
        assert_eq!(ya, first_row(&b.forward(&x).unwrap()).unwrap());
        assert_ne!(ya, first_row(&c.forward(&x).unwrap()).unwrap());
        let before = c.vars()[0].as_tensor().to_vec2::<f32>().unwrap()[0][0];
        let src = a.vars()[0].as_tensor().to_vec2::<f32>().unwrap()[0][0];
        c.soft_update_from(&a, 0.25).unwrap();
        let after = c.vars()[0].as_tensor().to_vec2::<f32>().unwrap()[0][0];
        assert!((after - (0.25 * src + 0.75 * before)).abs() < 1e-6);
        c.copy_from(&a).unwrap();
        assert_eq!(ya, first_row(&c.forward(&x).unwrap()).unwrap());
    }

    #[test]
    fn dense_matches_candles_own_forward() {
        let mlp = Mlp::seeded(&[5, 4], Activation::Identity, Activation::Identity, 3);
        let l = &mlp.layers[0];
        let dev = Device::Cpu;
        let weight = Tensor::from_vec(l.weight.clone(), (l.n_out, l.n_in), &dev).unwrap();
        let bias = Tensor::from_vec(l.bias.clone(), l.n_out, &dev).unwrap();
        let linear = candle_nn::Linear::new(weight, Some(bias));
        let layer = dense(&linear, Activation::Identity).unwrap();
        assert_eq!(layer, *l);
        let obs = [0.3f32, -1.2, 0.7, 2.0, -0.1];
        let x = Tensor::from_vec(obs.to_vec(), (1, 5), &dev).unwrap();
        let candle_out = linear.forward(&x).unwrap().flatten_all().unwrap();
        let candle_out = candle_out.to_vec1::<f32>().unwrap();
        let ours = Mlp {
            layers: vec![layer],
        }
        .forward(&obs);
        for (a, b) in candle_out.iter().zip(&ours) {
            assert!((a - b).abs() <= 1e-5, "{candle_out:?} vs {ours:?}");
        }
        let no_bias = candle_nn::Linear::new(linear.weight().clone(), None);
        let unbiased = dense(&no_bias, Activation::Relu).unwrap();
        assert_eq!(unbiased.bias, vec![0.0; 4]);
    }
}
