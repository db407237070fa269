//! `evaluate`: flies seeded trials of scenario a or b in the in-process simulator with an
//! exported ONNX policy (through the companion's policy runtime, tract) or the PID baseline,
//! and prints the paper's Tables 3 and 4 (or one JSON object with `--json`); with `--out DIR`
//! also the landing scatter, the mean trajectory, the error curves and `trials.csv`.

use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{bail, Context};
use clap::{Parser, ValueEnum};
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use policy::Policy;
use sitl::world::Scenario;
use train::baseline::PidParams;
use train::env::EnvParams;
use train::evaluate::{run_trials, write_trials_csv, PidPilot, PolicyPilot, Summary, Trial};
use train::plots;

#[derive(Debug, Clone, Copy, ValueEnum)]
enum Controller {
    /// The classical baseline: PID on the marker's image position through the same LVS.
    Pid,
}

#[derive(Debug, Parser)]
#[command(
    version,
    about = "Evaluate a landing policy (or the PID baseline) on seeded trials of scenario a or b"
)]
struct Cli {
    /// The policy to fly (ONNX, with its contract in metadata_props).
    #[arg(
        long,
        conflicts_with = "controller",
        required_unless_present = "controller"
    )]
    policy: Option<PathBuf>,
    /// A built-in controller instead of a policy.
    #[arg(long, value_enum)]
    controller: Option<Controller>,
    /// The test scenario (paper 4.2): `a` (straight, 0.6 m/s) or `b` (curve, speed changes,
    /// wind).
    #[arg(long, default_value = "a")]
    scenario: String,
    /// Number of trials; trial i uses seed S + i.
    #[arg(long, default_value_t = 100)]
    trials: usize,
    /// Seed S of the first trial.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Worker threads (the results do not depend on it).
    #[arg(long, default_value_t = 2)]
    threads: usize,
    /// Print exactly one JSON object (the summary) on stdout, nothing else.
    #[arg(long)]
    json: bool,
    /// Also write landing_scatter.png, mean_trajectory.png, errors.png and trials.csv here.
    #[arg(long)]
    out: Option<PathBuf>,
}

fn scenario(name: &str) -> anyhow::Result<Scenario> {
    match name {
        "a" => Ok(Scenario::a()),
        "b" => Ok(Scenario::b()),
        other => bail!("unknown scenario `{other}` (evaluate flies the test scenarios a and b)"),
    }
}

/// Creates `dir` and checks a file can be written in it, before any trial flies.
fn prepare_out(dir: &Path) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir)
        .with_context(|| format!("--out {}: cannot create the folder", dir.display()))?;
    let probe = dir.join(".evaluate-write-test");
    std::fs::write(&probe, b"")
        .with_context(|| format!("--out {}: cannot write in the folder", dir.display()))?;
    let _ = std::fs::remove_file(probe);
    Ok(())
}

fn progress_bar(trials: usize, hidden: bool) -> ProgressBar {
    if hidden || !std::io::stderr().is_terminal() {
        return ProgressBar::with_draw_target(Some(trials as u64), ProgressDrawTarget::hidden());
    }
    let bar = ProgressBar::new(trials as u64);
    if let Ok(style) = ProgressStyle::with_template(
        "{prefix} [{bar:40}] {pos}/{len} trials, {elapsed} (eta {eta})",
    ) {
        bar.set_style(style.progress_chars("=> "));
    }
    bar.set_prefix("evaluate");
    bar
}

fn write_outputs(dir: &Path, trials: &[Trial], success_radius_m: f64) -> anyhow::Result<()> {
    write_trials_csv(&dir.join("trials.csv"), trials)
        .with_context(|| format!("cannot write {}", dir.join("trials.csv").display()))?;
    plots::landing_scatter(&dir.join("landing_scatter.png"), trials, success_radius_m)?;
    plots::mean_trajectory(&dir.join("mean_trajectory.png"), trials)?;
    plots::errors(&dir.join("errors.png"), trials)?;
    Ok(())
}

fn run(cli: Cli) -> anyhow::Result<()> {
    let scenario = scenario(&cli.scenario)?;
    if cli.trials == 0 {
        bail!("--trials must be at least 1");
    }
    if let Some(dir) = &cli.out {
        prepare_out(dir)?;
    }
    let bar = progress_bar(cli.trials, cli.json);
    let tick = || bar.inc(1);
    let (pilot_name, trials) = match (&cli.policy, cli.controller) {
        (_, Some(Controller::Pid)) => {
            let env = EnvParams::default();
            let pid = PidParams::default();
            let make = || Ok(PidPilot::new(pid.clone(), &env));
            let trials = run_trials(
                &env,
                &scenario,
                cli.trials,
                cli.seed,
                cli.threads,
                &make,
                &tick,
            )?;
            ("PID baseline".to_string(), trials)
        }
        (Some(path), None) => {
            // Loaded once here to check it and read its contract; each thread loads its own.
            // PolicyError's one line already names the file and the cause.
            let policy = Policy::load(path).map_err(|e| anyhow::anyhow!("{e}"))?;
            let env = EnvParams::from_contract(policy.contract())
                .with_context(|| format!("{}: contract", path.display()))?;
            let make = || {
                Policy::load(path)
                    .map(PolicyPilot)
                    .map_err(|e| e.to_string())
            };
            let trials = run_trials(
                &env,
                &scenario,
                cli.trials,
                cli.seed,
                cli.threads,
                &make,
                &tick,
            )?;
            (format!("policy {}", path.display()), trials)
        }
        (None, None) => bail!("give --policy FILE.onnx or --controller pid"),
    };
    bar.finish_and_clear();
    let summary = Summary::of(&cli.scenario, &trials);
    if cli.json {
        println!("{}", serde_json::to_string(&summary)?);
    } else {
        print!("{}", summary.tables(&pilot_name));
    }
    if let Some(dir) = &cli.out {
        write_outputs(dir, &trials, scenario.success_radius_m)?;
    }
    Ok(())
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("evaluate: error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
