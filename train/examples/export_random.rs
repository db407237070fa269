//! Writes a seeded random actor (obs -> 64 -> 64 -> 3, ReLU, ReLU, Tanh) as a policy file with a
//! full contract: the way to smoke-test a pipeline (`companion check`, the companion, pytest)
//! without training. It flies nowhere near a landing.
//!
//! ```sh
//! cargo run -p train --example export_random -- OUT.onnx [--layout lvs9] [--seed S]
//! ```

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::process::ExitCode;

use clap::Parser;
use lvs::layout::ObservationLayout;
use policy::onnx::{export, Activation, Mlp};

#[derive(Debug, Parser)]
#[command(about = "Write a seeded random actor as an ONNX policy file (for smoke tests)")]
struct Args {
    /// Output file.
    out: PathBuf,
    /// Observation layout (lvs9 or lvs9_alt_vel).
    #[arg(long, default_value = "lvs9")]
    layout: String,
    /// Seed of the weights.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Hidden layer widths, comma-separated.
    #[arg(long, default_value = "64,64", value_delimiter = ',')]
    hidden: Vec<usize>,
}

fn run(args: Args) -> anyhow::Result<()> {
    let layout = ObservationLayout::from_name(&args.layout)
        .ok_or_else(|| anyhow::anyhow!("--layout: unknown layout {:?}", args.layout))?;
    // The training env's contract (its camera, control rate and action scale), so the file
    // declares what a trained policy of this layout would.
    let params = train::env::EnvParams {
        layout,
        ..train::env::EnvParams::default()
    };
    let contract = params.contract(BTreeMap::from([
        ("algo".into(), "random".into()),
        ("seed".into(), args.seed.to_string()),
        ("episodes".into(), "0".into()),
        ("preset".into(), "none".into()),
        ("command".into(), command_line()),
    ]));
    let mut widths = vec![layout.n_values()];
    widths.extend(&args.hidden);
    widths.push(3);
    let mlp = Mlp::seeded(&widths, Activation::Relu, Activation::Tanh, args.seed);
    export(&mlp, &contract, &args.out)?;
    println!("{}", args.out.display());
    Ok(())
}

/// How this file was made, without the machine-specific path of the binary.
fn command_line() -> String {
    let args: Vec<String> = std::env::args().skip(1).collect();
    format!(
        "cargo run -p train --example export_random -- {}",
        args.join(" ")
    )
}

fn main() -> ExitCode {
    match run(Args::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("export_random: error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
