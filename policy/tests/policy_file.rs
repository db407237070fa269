//! The exported policy file through the companion's runtime: tract's actions equal the plain
//! Rust reference forward pass (which `train` checks against candle's), the contract survives
//! the file, and broken files are refused with the right error.

use std::collections::BTreeMap;
use std::path::PathBuf;

use lvs::layout::ObservationLayout;
use policy::onnx::{export, to_onnx_bytes, Activation, Mlp};
use policy::{Contract, Policy, PolicyError};
use prost::Message;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tract_onnx::pb;

/// The contract training writes (its env's defaults) for `layout`.
fn contract(layout: ObservationLayout) -> Contract {
    Contract {
        layout,
        action_scale_m_s: [2.0, 2.0, 1.0],
        action_fine_scale_m_s: [2.0, 2.0, 1.0],
        action_base: policy::ActionBase::Zero,
        control_rate_hz: 10.0,
        camera_width_px: 640,
        camera_height_px: 480,
        camera_fov_deg: 120.0,
        camera_model: "pinhole".into(),
        marker_side_m: lvs::marker::MARKER_SIDE_M,
        provenance: BTreeMap::from([
            ("algo".into(), "random".into()),
            ("seed".into(), "11".into()),
            (
                "command".into(),
                "cargo test -p policy --test policy_file".into(),
            ),
        ]),
    }
}

fn actor(n_obs: usize, hidden: usize, seed: u64) -> Mlp {
    Mlp::seeded(
        &[n_obs, hidden, hidden, 3],
        Activation::Relu,
        Activation::Tanh,
        seed,
    )
}

struct TempDir(PathBuf);

impl TempDir {
    fn new(name: &str) -> Self {
        let dir = std::env::temp_dir().join(format!("policy-{name}-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        Self(dir)
    }
    fn file(&self, name: &str) -> PathBuf {
        self.0.join(name)
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

#[test]
fn tract_matches_the_reference_on_50_seeded_inputs() {
    let dir = TempDir::new("match");
    for (layout, hidden, seed) in [
        (ObservationLayout::Lvs9, 64, 1),
        (ObservationLayout::Lvs9AltVel, 64, 2),
        (ObservationLayout::Lvs9, 256, 3),
    ] {
        let n = layout.n_values();
        let mlp = actor(n, hidden, seed);
        let path = dir.file(&format!("{}-{hidden}.onnx", layout.name()));
        export(&mlp, &contract(layout), &path).unwrap();
        let policy = Policy::load(&path).unwrap();
        assert_eq!(policy.contract(), &contract(layout));
        let mut rng = ChaCha8Rng::seed_from_u64(seed + 100);
        let mut worst_ref = 0.0f32;
        let mut saturated = 0;
        for _ in 0..50 {
            let obs: Vec<f32> = (0..n).map(|_| rng.random_range(-1.0..3.0)).collect();
            let action = policy.act(&obs).unwrap();
            let reference = mlp.forward(&obs);
            worst_ref = worst_ref.max(max_abs_diff(&action, &reference));
            saturated += action.iter().filter(|a| a.abs() > 0.999).count();
        }
        assert!(
            worst_ref <= 1e-5,
            "{path:?}: tract vs reference {worst_ref}"
        );
        assert!(saturated < 50, "the inputs should not saturate every tanh");
    }
}

#[test]
fn a_leaky_relu_network_with_identity_output_exports_too() {
    let dir = TempDir::new("leaky");
    let mlp = Mlp::seeded(
        &[9, 15, 8, 3],
        Activation::LeakyRelu(0.01),
        Activation::Identity,
        5,
    );
    let path = dir.file("leaky.onnx");
    export(&mlp, &contract(ObservationLayout::Lvs9), &path).unwrap();
    let policy = Policy::load(&path).unwrap();
    let obs = [-2.0, 0.5, 1.0, -0.3, 0.0, 0.9, -1.5, 2.5, 0.1];
    let action = policy.act(&obs).unwrap();
    assert!(max_abs_diff(&action, &mlp.forward(&obs)) <= 1e-5);
}

#[test]
fn the_same_network_gives_the_same_file_bit_for_bit() {
    let c = contract(ObservationLayout::Lvs9);
    let a = to_onnx_bytes(&actor(9, 64, 7), &c).unwrap();
    let b = to_onnx_bytes(&actor(9, 64, 7), &c).unwrap();
    assert_eq!(a, b);
    assert_ne!(a, to_onnx_bytes(&actor(9, 64, 8), &c).unwrap());
}

#[test]
fn the_exporter_refuses_a_network_that_breaks_the_contract() {
    let c = contract(ObservationLayout::Lvs9AltVel);
    assert!(to_onnx_bytes(&actor(9, 8, 1), &c).is_err());
    let four_out = Mlp::seeded(&[13, 8, 4], Activation::Relu, Activation::Tanh, 1);
    assert!(to_onnx_bytes(&four_out, &c).is_err());
    let dir = TempDir::new("unwritable");
    let e = export(&actor(13, 8, 1), &c, &dir.file("no/such/dir/p.onnx")).unwrap_err();
    assert!(e.to_string().starts_with("cannot write "), "{e}");
}

/// An exported file, decoded, changed by `edit`, encoded again.
fn edited(
    dir: &TempDir,
    name: &str,
    layout: ObservationLayout,
    edit: impl Fn(&mut pb::ModelProto),
) -> PathBuf {
    let bytes = to_onnx_bytes(&actor(layout.n_values(), 16, 9), &contract(layout)).unwrap();
    let mut model = pb::ModelProto::decode(bytes.as_slice()).unwrap();
    edit(&mut model);
    let path = dir.file(name);
    std::fs::write(&path, model.encode_to_vec()).unwrap();
    path
}

fn set_meta(model: &mut pb::ModelProto, key: &str, value: &str) {
    let entry = model
        .metadata_props
        .iter_mut()
        .find(|e| e.key == key)
        .unwrap();
    entry.value = value.into();
}

#[test]
fn broken_files_are_refused_with_the_right_error() {
    let dir = TempDir::new("refuse");
    // A 13-input network that claims the 9-value layout.
    let wide = edited(&dir, "wide.onnx", ObservationLayout::Lvs9AltVel, |m| {
        set_meta(m, "landing.layout", "lvs9")
    });
    match Policy::load(&wide) {
        Err(e @ PolicyError::Shape { .. }) => {
            let msg = e.to_string();
            assert!(msg.contains("input `obs`"), "{msg}");
            assert!(
                msg.contains("expected [batch, 9] float, found [?, 13] float"),
                "{msg}"
            );
            assert!(msg.contains("wide.onnx"), "{msg}");
        }
        other => panic!("{other:?}"),
    }
    let no_rate = edited(&dir, "no_rate.onnx", ObservationLayout::Lvs9, |m| {
        m.metadata_props
            .retain(|e| e.key != "landing.control_rate_hz")
    });
    match Policy::load(&no_rate) {
        Err(e @ PolicyError::Metadata { .. }) => {
            let msg = e.to_string();
            assert!(
                msg.ends_with("metadata landing.control_rate_hz: missing"),
                "{msg}"
            );
            assert!(msg.contains("no_rate.onnx"), "{msg}");
        }
        other => panic!("{other:?}"),
    }
    let renamed = edited(&dir, "renamed.onnx", ObservationLayout::Lvs9, |m| {
        let g = m.graph.as_mut().unwrap();
        g.output[0].name = "velocity".into();
    });
    assert!(matches!(
        Policy::load(&renamed),
        Err(PolicyError::Shape { .. })
    ));
    let four = edited(&dir, "four.onnx", ObservationLayout::Lvs9, |m| {
        // The last Gemm's weight and bias grown to 4 outputs, the declared output left at 3.
        let g = m.graph.as_mut().unwrap();
        for t in g
            .initializer
            .iter_mut()
            .filter(|t| t.name.starts_with("layer2."))
        {
            let per_row = t.raw_data.len() / t.dims[0] as usize;
            t.dims[0] = 4;
            t.raw_data.extend(vec![0u8; per_row]);
        }
    });
    match Policy::load(&four) {
        Err(e @ PolicyError::Shape { .. }) => assert!(e.to_string().contains("[1, 3]"), "{e}"),
        other => panic!("{other:?}"),
    }
    let good = dir.file("good.onnx");
    export(&actor(9, 64, 4), &contract(ObservationLayout::Lvs9), &good).unwrap();
    let bytes = std::fs::read(&good).unwrap();
    for cut in [1, 10, bytes.len() / 2, bytes.len() - 1] {
        let truncated = dir.file("truncated.onnx");
        std::fs::write(&truncated, &bytes[..cut]).unwrap();
        match Policy::load(&truncated) {
            Err(PolicyError::NotOnnx { .. } | PolicyError::Metadata { .. }) => {}
            other => panic!("cut at {cut}: {other:?}"),
        }
    }
}

#[test]
fn tensors_tract_cannot_hold_and_models_it_panics_on_are_refused_with_one_line_errors() {
    let dir = TempDir::new("tensors");
    let tensor_case = |name: &str, edit: fn(&mut pb::TensorProto)| {
        edited(&dir, name, ObservationLayout::Lvs9, |m| {
            edit(&mut m.graph.as_mut().unwrap().initializer[1])
        })
    };
    let cases: [(&str, fn(&mut pb::TensorProto), &str); 5] = [
        // tract-onnx 0.23 panics (`unimplemented!`) on a string tensor given as raw data.
        (
            "string.onnx",
            |t| t.data_type = 8,
            "data type 8 is not a number type",
        ),
        (
            "short.onnx",
            |t| {
                t.raw_data.pop();
            },
            "holds 16 values, its data 15",
        ),
        (
            "huge.onnx",
            |t| t.dims = vec![1 << 20, 1 << 20],
            "more than the 16777216 values",
        ),
        ("negative.onnx", |t| t.dims = vec![-16], "more than the"),
        (
            "external.onnx",
            |t| {
                t.data_location = Some(1);
                t.raw_data.clear();
            },
            "its data is in another file",
        ),
    ];
    for (name, edit, expected) in cases {
        match Policy::load(&tensor_case(name, edit)) {
            Err(e @ PolicyError::Tensor { .. }) => {
                let msg = e.to_string();
                assert!(msg.contains("tensor `layer0.bias`"), "{msg}");
                assert!(msg.contains(expected), "{name}: {msg}");
                assert!(!msg.contains('\n'), "{msg}");
            }
            other => panic!("{name}: {other:?}"),
        }
    }
    // tract-hir 0.23 indexes past the inputs of a QLinearConv given a Gemm's three: the panic
    // becomes the load error, and the process goes on.
    let qconv = edited(&dir, "qconv.onnx", ObservationLayout::Lvs9, |m| {
        m.graph.as_mut().unwrap().node[0].op_type = "QLinearConv".into()
    });
    for _ in 0..2 {
        match Policy::load(&qconv) {
            Err(e @ PolicyError::Load { .. }) => {
                let msg = e.to_string();
                assert!(msg.contains("tract panicked: index out of bounds"), "{msg}");
                assert!(!msg.contains('\n'), "{msg}");
            }
            other => panic!("{other:?}"),
        }
    }
    assert!(Policy::load(&edited(&dir, "ok.onnx", ObservationLayout::Lvs9, |_| {})).is_ok());
}

#[test]
fn act_refuses_a_wrong_observation_and_a_non_finite_action() {
    let dir = TempDir::new("act");
    let path = dir.file("p.onnx");
    export(&actor(9, 16, 1), &contract(ObservationLayout::Lvs9), &path).unwrap();
    let policy = Policy::load(&path).unwrap();
    match policy.act(&[0.5; 13]) {
        Err(e @ PolicyError::ObsLength { .. }) => {
            assert!(
                e.to_string()
                    .contains("has 13 values, the layout lvs9 needs 9"),
                "{e}"
            )
        }
        other => panic!("{other:?}"),
    }
    let mut obs = [0.5; 9];
    obs[4] = f32::NAN;
    match policy.act(&obs) {
        Err(e @ PolicyError::NonFiniteObs { index: 4, .. }) => {
            assert!(
                e.to_string().contains("value 4 (lvs_4) is not finite"),
                "{e}"
            )
        }
        other => panic!("{other:?}"),
    }
    // A file whose last bias is NaN and whose output is linear: the action is NaN. (Through a
    // Tanh output tract gives about -1 for NaN, so the runtime also refuses NaN observations.)
    let linear = Mlp::seeded(&[9, 16, 3], Activation::Relu, Activation::Identity, 2);
    let bytes = to_onnx_bytes(&linear, &contract(ObservationLayout::Lvs9)).unwrap();
    let mut model = pb::ModelProto::decode(bytes.as_slice()).unwrap();
    let g = model.graph.as_mut().unwrap();
    let bias = g
        .initializer
        .iter_mut()
        .find(|t| t.name == "layer1.bias")
        .unwrap();
    bias.raw_data[..4].copy_from_slice(&f32::NAN.to_le_bytes());
    let nan_path = dir.file("nan.onnx");
    std::fs::write(&nan_path, model.encode_to_vec()).unwrap();
    let nan = Policy::load(&nan_path).unwrap();
    match nan.act(&[0.5; 9]) {
        Err(PolicyError::NonFinite { action, .. }) => assert!(action[0].is_nan()),
        other => panic!("{other:?}"),
    }
    // Same input, same action, bit for bit.
    assert_eq!(
        policy.act(&[0.25; 9]).unwrap(),
        policy.act(&[0.25; 9]).unwrap()
    );
}
