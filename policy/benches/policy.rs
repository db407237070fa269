//! Latency of one `Policy::act` (tract, model optimised once at load) on one core, for the
//! paper-sized actor (9 -> 64 -> 64 -> 3) and a 256-wide one (9 -> 256 -> 256 -> 3), both
//! exported by `policy::onnx::export` and loaded from disk as the flight loads them. Prints the
//! median, p90, p99 and max over many calls after a warm-up.
//!
//! `cargo bench --workspace --bench policy`

use std::collections::BTreeMap;
use std::hint::black_box;
use std::time::Instant;

use lvs::layout::ObservationLayout;
use policy::onnx::{export, Activation, Mlp};
use policy::{Contract, Policy};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const WARM_UP_CALLS: usize = 2_000;
const CALLS: usize = 50_000;

fn main() {
    let dir = std::env::temp_dir().join(format!("policy-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    let layout = ObservationLayout::Lvs9;
    // The training env's defaults (`train::env::EnvParams`).
    let contract = Contract {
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
        provenance: BTreeMap::new(),
    };
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let inputs: Vec<Vec<f32>> = (0..1024)
        .map(|_| {
            (0..layout.n_values())
                .map(|_| rng.random_range(0.0..1.0))
                .collect()
        })
        .collect();
    for hidden in [64, 256] {
        let mlp = Mlp::seeded(
            &[layout.n_values(), hidden, hidden, 3],
            Activation::Relu,
            Activation::Tanh,
            1,
        );
        let path = dir.join(format!("actor-{hidden}.onnx"));
        export(&mlp, &contract, &path).expect("export");
        let policy = Policy::load(&path).expect("load");
        for obs in inputs.iter().cycle().take(WARM_UP_CALLS) {
            black_box(policy.act(obs).expect("act"));
        }
        let mut ns: Vec<f64> = inputs
            .iter()
            .cycle()
            .take(CALLS)
            .map(|obs| {
                let t0 = Instant::now();
                black_box(policy.act(black_box(obs)).expect("act"));
                t0.elapsed().as_secs_f64() * 1e9
            })
            .collect();
        ns.sort_by(f64::total_cmp);
        let q = |p: f64| ns[((ns.len() - 1) as f64 * p).round() as usize] / 1e3;
        println!(
            "policy act, 9 -> {hidden} -> {hidden} -> 3, {CALLS} calls: median {:.1} us, p90 {:.1} us, \
             p99 {:.1} us, max {:.1} us",
            q(0.5),
            q(0.9),
            q(0.99),
            q(1.0)
        );
    }
    std::fs::remove_dir_all(&dir).expect("remove temp dir");
}
