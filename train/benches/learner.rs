//! Gradient updates per second of TD3 and SAC on one core, by network width and batch size,
//! on a replay buffer of random 9-value observations (the update cost does not depend on the
//! data). `cargo bench -p train --bench learner`.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::time::Instant;
use train::learner::Learner;
use train::replay::ReplayBuffer;
use train::sac::SacConfig;
use train::td3::Td3Config;

fn main() {
    let (n_obs, n_act) = (9, 3);
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let mut replay = ReplayBuffer::new(10_000, n_obs, n_act);
    for _ in 0..10_000 {
        let o: Vec<f32> = (0..n_obs).map(|_| rng.random()).collect();
        let a: Vec<f32> = (0..n_act).map(|_| rng.random_range(-1.0..1.0)).collect();
        replay.push(&o, &a, rng.random(), &o, 0.99);
    }
    println!(
        "{:<5} {:>8} {:>6} {:>12} {:>10}",
        "algo", "hidden", "batch", "updates/s", "us/update"
    );
    for hidden in [vec![64, 64], vec![256, 256]] {
        for batch in [16, 128, 256] {
            for algo in ["td3", "sac"] {
                let mut learner = match algo {
                    "td3" => Learner::td3(
                        Td3Config {
                            hidden: hidden.clone(),
                            ..Default::default()
                        },
                        n_obs,
                        n_obs,
                        n_act,
                        1,
                    ),
                    _ => Learner::sac(
                        SacConfig {
                            hidden: hidden.clone(),
                            ..Default::default()
                        },
                        n_obs,
                        n_obs,
                        n_act,
                        1,
                    ),
                }
                .expect("learner");
                learner
                    .train(&replay, None, batch, 20, &mut rng)
                    .expect("warm-up");
                let updates = 300;
                let t = Instant::now();
                learner
                    .train(&replay, None, batch, updates, &mut rng)
                    .expect("updates");
                let s = t.elapsed().as_secs_f64();
                println!(
                    "{:<5} {:>8} {:>6} {:>12.0} {:>10.0}",
                    algo,
                    format!("{}x{}", hidden[0], hidden[1]),
                    batch,
                    updates as f64 / s,
                    1e6 * s / updates as f64
                );
            }
        }
    }
}
