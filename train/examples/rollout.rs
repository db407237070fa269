//! Flies one episode of a scenario with the actions read from stdin (a JSON array of three
//! numbers per line) and prints the reset's observation, then each step, as JSON lines: the
//! Rust reference that the Python package's env (`python/`) is compared with bit for bit.
//!
//! ```sh
//! echo '[0.2, 0.0, 0.5]' | cargo run --release --example rollout -- --scenario a --seed 3
//! ```

use std::io::{BufRead, Write};
use std::process::ExitCode;

use clap::Parser;
use sitl::world::Scenario;
use train::env::LandingEnv;
use train::learner::Algo;
use train::run::{Curriculum, TrainConfig};

#[derive(Debug, Parser)]
#[command(about = "One episode with the actions of stdin, each step as a JSON line")]
struct Args {
    /// A built-in scenario (a, b, basic, default, frontier).
    #[arg(long, default_value = "frontier")]
    scenario: String,
    /// The episode's seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// The train preset whose env this is.
    #[arg(long, default_value = "scratch")]
    preset: String,
}

fn run(args: &Args) -> Result<(), String> {
    let params = TrainConfig::preset(&args.preset, Algo::Td3, Curriculum::LandAcl)
        .map_err(|e| e.to_string())?
        .env;
    let scenario = Scenario::by_name(&args.scenario).map_err(|e| e.to_string())?;
    let mut env = LandingEnv::new(params).map_err(|e| e.to_string())?;
    let obs = env.reset(&scenario.sample(args.seed), args.seed);
    let mut out = std::io::stdout().lock();
    let line = |out: &mut std::io::StdoutLock, value: serde_json::Value| {
        writeln!(out, "{value}").map_err(|e| e.to_string())
    };
    line(&mut out, serde_json::json!({ "obs": obs }))?;
    for text in std::io::stdin().lock().lines() {
        let text = text.map_err(|e| e.to_string())?;
        let action: [f32; 3] =
            serde_json::from_str(&text).map_err(|e| format!("bad action `{text}`: {e}"))?;
        let step = env.step(action);
        let reason = step
            .end
            .map(|e| serde_json::to_value(e.reason).unwrap_or_default());
        line(
            &mut out,
            serde_json::json!({ "obs": step.obs, "reward": step.reward, "done": step.done, "reason": reason }),
        )?;
    }
    Ok(())
}

fn main() -> ExitCode {
    match run(&Args::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("rollout: {e}");
            ExitCode::FAILURE
        }
    }
}
