//! ONNX export of the actor: a plain MLP description ([`Mlp`], [`Dense`]) that the learners fill
//! from their layers, a reference forward pass in plain Rust, and [`export`], which writes the
//! policy file the companion loads with [`crate::Policy::load`].
//!
//! The file: ONNX IR version 8, opset 17, producer "train"; graph input `obs` `[batch, n]` float
//! (`batch` symbolic, `n` the contract's layout length), output `action` `[batch, 3]` float; one
//! `Gemm` (transB = 1, the weight stored as `[out][in]`) and one activation node per layer;
//! initializers as little-endian `raw_data`; the contract as `metadata_props`. The model is built
//! from tract-onnx's own protobuf types and encoded with prost.

use std::path::{Path, PathBuf};

use crate::{Contract, ACTION_LEN, INPUT_NAME, OUTPUT_NAME};
use prost::Message;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tract_onnx::pb;

/// ONNX IR version written.
pub const IR_VERSION: i64 = 8;
/// ONNX operator set written.
pub const OPSET: i64 = 17;
/// `producer_name` written.
pub const PRODUCER_NAME: &str = "train";

/// The activation after a layer's affine map.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Activation {
    Relu,
    Tanh,
    /// max(x, 0) + slope * min(x, 0).
    LeakyRelu(f32),
    Identity,
}

impl Activation {
    pub fn apply(self, x: f32) -> f32 {
        match self {
            Self::Relu => x.max(0.0),
            Self::Tanh => x.tanh(),
            Self::LeakyRelu(slope) => {
                if x >= 0.0 {
                    x
                } else {
                    slope * x
                }
            }
            Self::Identity => x,
        }
    }
}

/// A fully connected layer: `activation(weight * x + bias)`.
#[derive(Debug, Clone, PartialEq)]
pub struct Dense {
    /// Row-major `[n_out][n_in]` (the layout of candle's and PyTorch's `Linear`).
    pub weight: Vec<f32>,
    /// `n_out` values.
    pub bias: Vec<f32>,
    pub n_in: usize,
    pub n_out: usize,
    pub activation: Activation,
}

/// A multilayer perceptron: the layers in order.
#[derive(Debug, Clone, PartialEq)]
pub struct Mlp {
    pub layers: Vec<Dense>,
}

/// Why an actor cannot be exported.
#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    #[error("layer {layer}: {reason}")]
    Layer { layer: usize, reason: String },
    #[error("network shape: {0}")]
    Shape(String),
    #[error("cannot write {}: {source}", .path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
}

impl Dense {
    /// A layer from its row-major `[n_out][n_in]` weight (the layout of candle's and PyTorch's
    /// `Linear`) and its `n_out` biases, followed by `activation`; checked like an exported one.
    pub fn new(
        weight: Vec<f32>,
        bias: Vec<f32>,
        n_in: usize,
        n_out: usize,
        activation: Activation,
    ) -> Result<Dense, ExportError> {
        let dense = Dense {
            weight,
            bias,
            n_in,
            n_out,
            activation,
        };
        dense.check(0)?;
        Ok(dense)
    }

    fn check(&self, layer: usize) -> Result<(), ExportError> {
        let err = |reason: String| ExportError::Layer { layer, reason };
        if self.n_in == 0 || self.n_out == 0 {
            return Err(err(format!("empty layer {}x{}", self.n_out, self.n_in)));
        }
        if self.weight.len() != self.n_in * self.n_out {
            return Err(err(format!(
                "weight has {} values, [{}][{}] needs {}",
                self.weight.len(),
                self.n_out,
                self.n_in,
                self.n_in * self.n_out
            )));
        }
        if self.bias.len() != self.n_out {
            return Err(err(format!(
                "bias has {} values, needs {}",
                self.bias.len(),
                self.n_out
            )));
        }
        let finite = self.weight.iter().chain(&self.bias).all(|v| v.is_finite());
        let slope_ok = !matches!(self.activation, Activation::LeakyRelu(s) if !s.is_finite());
        if !finite || !slope_ok {
            return Err(err("non-finite parameter".into()));
        }
        Ok(())
    }
}

impl Mlp {
    /// A seeded random MLP: `widths` = [n_in, hidden..., n_out], `hidden` after every layer but
    /// the last, `output` after the last. Weights and biases uniform in +-1/sqrt(n_in) (PyTorch's
    /// `Linear` default). Same seed, same network.
    pub fn seeded(widths: &[usize], hidden: Activation, output: Activation, seed: u64) -> Mlp {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let n_layers = widths.len().saturating_sub(1);
        let layers = widths
            .windows(2)
            .enumerate()
            .map(|(i, w)| {
                let (n_in, n_out) = (w[0], w[1]);
                let bound = 1.0 / (n_in.max(1) as f32).sqrt();
                let mut draw = |n: usize| -> Vec<f32> {
                    (0..n).map(|_| rng.random_range(-bound..=bound)).collect()
                };
                Dense {
                    weight: draw(n_in * n_out),
                    bias: draw(n_out),
                    n_in,
                    n_out,
                    activation: if i + 1 == n_layers { output } else { hidden },
                }
            })
            .collect();
        Mlp { layers }
    }

    /// Checks that every layer is well formed and that they chain; returns (n_in, n_out).
    pub fn check(&self) -> Result<(usize, usize), ExportError> {
        let (first, last) = match (self.layers.first(), self.layers.last()) {
            (Some(f), Some(l)) => (f, l),
            _ => return Err(ExportError::Shape("no layers".into())),
        };
        for (i, layer) in self.layers.iter().enumerate() {
            layer.check(i)?;
        }
        for (i, pair) in self.layers.windows(2).enumerate() {
            if pair[0].n_out != pair[1].n_in {
                return Err(ExportError::Shape(format!(
                    "layer {i} gives {} values, layer {} takes {}",
                    pair[0].n_out,
                    i + 1,
                    pair[1].n_in
                )));
            }
        }
        Ok((first.n_in, last.n_out))
    }

    /// The network's output for one input, in plain Rust (the reference the exported file is
    /// tested against).
    ///
    /// # Panics
    /// If `obs` is not as long as the first layer's input.
    pub fn forward(&self, obs: &[f32]) -> Vec<f32> {
        let mut x = obs.to_vec();
        for layer in &self.layers {
            assert_eq!(x.len(), layer.n_in, "Mlp::forward: input length");
            x = layer
                .weight
                .chunks_exact(layer.n_in)
                .zip(&layer.bias)
                .map(|(row, b)| {
                    let dot: f32 = row.iter().zip(&x).map(|(w, v)| w * v).sum();
                    layer.activation.apply(dot + b)
                })
                .collect();
        }
        x
    }
}

/// Writes `mlp` as the policy file at `path` with `contract` in its `metadata_props`. The
/// network must take the contract's layout length and give 3 values.
pub fn export(mlp: &Mlp, contract: &Contract, path: &Path) -> Result<(), ExportError> {
    let bytes = to_onnx_bytes(mlp, contract)?;
    std::fs::write(path, bytes).map_err(|source| ExportError::Io {
        path: path.to_path_buf(),
        source,
    })
}

/// The encoded ONNX model of [`export`].
pub fn to_onnx_bytes(mlp: &Mlp, contract: &Contract) -> Result<Vec<u8>, ExportError> {
    let (n_in, n_out) = mlp.check()?;
    let n_obs = contract.layout.n_values();
    if n_in != n_obs {
        return Err(ExportError::Shape(format!(
            "the network takes {n_in} values, the layout {} has {n_obs}",
            contract.layout.name()
        )));
    }
    if n_out != ACTION_LEN {
        return Err(ExportError::Shape(format!(
            "the network gives {n_out} values, an action has {ACTION_LEN}"
        )));
    }
    Ok(model_proto(mlp, contract, n_obs).encode_to_vec())
}

fn model_proto(mlp: &Mlp, contract: &Contract, n_obs: usize) -> pb::ModelProto {
    let mut nodes = Vec::new();
    let mut initializers = Vec::new();
    let mut x = INPUT_NAME.to_string();
    let last = mlp.layers.len() - 1;
    for (i, layer) in mlp.layers.iter().enumerate() {
        let (w, b) = (format!("layer{i}.weight"), format!("layer{i}.bias"));
        initializers.push(f32_tensor(&w, &[layer.n_out, layer.n_in], &layer.weight));
        initializers.push(f32_tensor(&b, &[layer.n_out], &layer.bias));
        let out = |stage: &str| {
            if i == last {
                OUTPUT_NAME.to_string()
            } else {
                format!("layer{i}.{stage}")
            }
        };
        let activation = match layer.activation {
            Activation::Relu => Some(("Relu", vec![])),
            Activation::Tanh => Some(("Tanh", vec![])),
            Activation::LeakyRelu(slope) => Some(("LeakyRelu", vec![float_attr("alpha", slope)])),
            Activation::Identity => None,
        };
        let gemm_out = if activation.is_some() {
            format!("layer{i}.gemm")
        } else {
            out("gemm")
        };
        nodes.push(pb::NodeProto {
            input: vec![x, w, b],
            output: vec![gemm_out.clone()],
            name: format!("layer{i}.Gemm"),
            op_type: "Gemm".into(),
            attribute: vec![int_attr("transB", 1)],
            ..Default::default()
        });
        x = gemm_out;
        if let Some((op, attribute)) = activation {
            let y = out("act");
            nodes.push(pb::NodeProto {
                input: vec![x],
                output: vec![y.clone()],
                name: format!("layer{i}.{op}"),
                op_type: op.into(),
                attribute,
                ..Default::default()
            });
            x = y;
        }
    }
    let batch = || pb::tensor_shape_proto::Dimension {
        value: Some(pb::tensor_shape_proto::dimension::Value::DimParam(
            "batch".into(),
        )),
        ..Default::default()
    };
    let graph = pb::GraphProto {
        node: nodes,
        name: "actor".into(),
        initializer: initializers,
        input: vec![float_value(INPUT_NAME, batch(), n_obs)],
        output: vec![float_value(OUTPUT_NAME, batch(), ACTION_LEN)],
        ..Default::default()
    };
    pb::ModelProto {
        ir_version: IR_VERSION,
        opset_import: vec![pb::OperatorSetIdProto {
            domain: String::new(),
            version: OPSET,
        }],
        producer_name: PRODUCER_NAME.into(),
        producer_version: env!("CARGO_PKG_VERSION").into(),
        doc_string: "Landing policy actor: obs -> tanh action (north, east, down), \
                     mapped to a local-NED velocity by landing.action_scale_m_s (and \
                     landing.action_fine_scale_m_s where present)"
            .into(),
        graph: Some(graph),
        metadata_props: contract
            .to_metadata()
            .into_iter()
            .map(|(key, value)| pb::StringStringEntryProto { key, value })
            .collect(),
        ..Default::default()
    }
}

fn f32_tensor(name: &str, dims: &[usize], values: &[f32]) -> pb::TensorProto {
    pb::TensorProto {
        dims: dims.iter().map(|&d| d as i64).collect(),
        data_type: pb::tensor_proto::DataType::Float as i32,
        name: name.into(),
        raw_data: values.iter().flat_map(|v| v.to_le_bytes()).collect(),
        ..Default::default()
    }
}

fn float_value(
    name: &str,
    batch: pb::tensor_shape_proto::Dimension,
    width: usize,
) -> pb::ValueInfoProto {
    let width = pb::tensor_shape_proto::Dimension {
        value: Some(pb::tensor_shape_proto::dimension::Value::DimValue(
            width as i64,
        )),
        ..Default::default()
    };
    pb::ValueInfoProto {
        name: name.into(),
        r#type: Some(pb::TypeProto {
            value: Some(pb::type_proto::Value::TensorType(pb::type_proto::Tensor {
                elem_type: pb::tensor_proto::DataType::Float as i32,
                shape: Some(pb::TensorShapeProto {
                    dim: vec![batch, width],
                }),
            })),
            ..Default::default()
        }),
        ..Default::default()
    }
}

fn int_attr(name: &str, i: i64) -> pb::AttributeProto {
    pb::AttributeProto {
        name: name.into(),
        r#type: pb::attribute_proto::AttributeType::Int as i32,
        i,
        ..Default::default()
    }
}

fn float_attr(name: &str, f: f32) -> pb::AttributeProto {
    pb::AttributeProto {
        name: name.into(),
        r#type: pb::attribute_proto::AttributeType::Float as i32,
        f,
        ..Default::default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn malformed_networks_are_refused() {
        let good = Mlp::seeded(&[9, 8, 3], Activation::Relu, Activation::Tanh, 1);
        assert_eq!(good.check().unwrap(), (9, 3));
        let mut short = good.clone();
        short.layers[1].bias.pop();
        assert!(matches!(
            short.check(),
            Err(ExportError::Layer { layer: 1, .. })
        ));
        let mut unchained = good.clone();
        unchained.layers[1] =
            Mlp::seeded(&[7, 3], Activation::Relu, Activation::Tanh, 1).layers[0].clone();
        assert!(matches!(unchained.check(), Err(ExportError::Shape(_))));
        let mut nan = good.clone();
        nan.layers[0].weight[3] = f32::NAN;
        assert!(matches!(
            nan.check(),
            Err(ExportError::Layer { layer: 0, .. })
        ));
        assert!(Mlp { layers: vec![] }.check().is_err());
    }

    #[test]
    fn seeded_networks_repeat_bit_for_bit() {
        let a = Mlp::seeded(&[9, 64, 3], Activation::Relu, Activation::Tanh, 42);
        let b = Mlp::seeded(&[9, 64, 3], Activation::Relu, Activation::Tanh, 42);
        let c = Mlp::seeded(&[9, 64, 3], Activation::Relu, Activation::Tanh, 43);
        assert_eq!(a, b);
        assert_ne!(a, c);
        assert_eq!(a.layers[0].activation, Activation::Relu);
        assert_eq!(a.layers[1].activation, Activation::Tanh);
    }
}
