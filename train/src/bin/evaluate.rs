//! `evaluate`: flies seeded trials of a scenario (a, b, any built-in one or a scenario file) in
//! the in-process simulator with an exported ONNX policy (through the companion's policy
//! runtime, tract) or the PID baseline, and prints the paper's Tables 3 and 4 (or one JSON
//! object with `--json`); with `--out DIR` also the landing scatter, the mean trajectory, the
//! error curves and `trials.csv`. `--suite DIR` flies every scenario file of a folder and prints
//! one table.

use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{bail, Context};
use clap::{Parser, ValueEnum};
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use policy::Policy;
use sitl::world::Scenario;
use train::baseline::PidParams;
use train::env::{EnvParams, LandingEnv, LensFile};
use train::evaluate::{
    pid_setup, run_trials, write_trials_csv, PidPilot, Pilot, PolicyPilot, Summary, Trial,
};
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
    /// The PID baseline's velocity at a full command, N,E,D in m/s (default 2,2,1, the env's;
    /// a policy's is in its contract). A UGV faster than 2 m/s needs more.
    #[arg(long, value_delimiter = ',', num_args = 1)]
    action_scale: Option<Vec<f32>>,
    /// The PID baseline's gains and limits from a TOML file (`kp`, `lead_s`, `descent_m_s`,
    /// `centred_radius_m`, `centred_per_m`, `commit_height_m`, `search_speed_m_s`,
    /// `search_height_m`, `lost_after_frames`, `ugv_speed_limit_m_s`; those left out keep their
    /// defaults; `pid/car.toml` is for a car).
    #[arg(long, value_name = "FILE")]
    pid_params: Option<PathBuf>,
    /// The scenario: the test scenarios of paper 4.2, `a` (straight, 0.6 m/s) and `b` (curve,
    /// speed changes, wind), the curriculum's `basic`, `default`, `frontier`, or a scenario
    /// TOML file as sitl takes.
    #[arg(long, default_value = "a", conflicts_with = "suite")]
    scenario: String,
    /// Fly every `*.toml` scenario file of this folder (in name order) and print one table;
    /// with `--out`, each scenario's outputs go to OUT/NAME/.
    #[arg(long)]
    suite: Option<PathBuf>,
    /// Fly with a real lens: an OpenCV / ROS camera_info YAML (plumb_bob or equidistant) of
    /// the policy's image size; each frame is rendered through it and rectified to the
    /// policy's pinhole before the LVS, as the companion's --camera-calibration does.
    #[arg(long, value_name = "FILE")]
    camera_calibration: Option<PathBuf>,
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

/// The suite's scenario files, in name order, each with its name (the file's stem).
fn suite(dir: &Path) -> anyhow::Result<Vec<(String, Scenario)>> {
    let entries = std::fs::read_dir(dir)
        .with_context(|| format!("--suite {}: cannot read the folder", dir.display()))?;
    let mut paths = Vec::new();
    for entry in entries {
        let path = entry
            .with_context(|| format!("--suite {}", dir.display()))?
            .path();
        if path.extension().is_some_and(|e| e == "toml") {
            paths.push(path);
        }
    }
    paths.sort();
    if paths.is_empty() {
        bail!("--suite {}: no *.toml scenario file in it", dir.display());
    }
    paths
        .into_iter()
        .map(|path| {
            let name = path
                .file_stem()
                .map_or_else(String::new, |s| s.to_string_lossy().into_owned());
            Ok((name, Scenario::load(&path).context("--suite")?))
        })
        .collect()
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

/// Who flies the trials: the PID baseline or a policy file (checked and its contract read).
enum Flyer {
    Pid { env: EnvParams, pid: PidParams },
    Policy { path: PathBuf, env: EnvParams },
}

impl Flyer {
    fn of(cli: &Cli) -> anyhow::Result<Self> {
        let mut flyer = Self::without_lens(cli)?;
        if let Some(path) = &cli.camera_calibration {
            let (Flyer::Pid { env, .. } | Flyer::Policy { env, .. }) = &mut flyer;
            env.camera_calibration =
                Some(LensFile::load(path).map_err(|e| anyhow::anyhow!("{e}"))?);
            // The lens's rectification checked once, before any trial.
            LandingEnv::new(env.clone()).map_err(|e| anyhow::anyhow!("{e}"))?;
        }
        Ok(flyer)
    }

    fn without_lens(cli: &Cli) -> anyhow::Result<Self> {
        match (&cli.policy, cli.controller) {
            (_, Some(Controller::Pid)) => {
                let (env, pid) = pid_setup(cli.action_scale.as_deref(), cli.pid_params.as_deref())
                    .map_err(anyhow::Error::msg)?;
                Ok(Flyer::Pid { env, pid })
            }
            (Some(_), None) if cli.action_scale.is_some() => {
                bail!("--action-scale is the PID baseline's: a policy's is in its contract")
            }
            (Some(_), None) if cli.pid_params.is_some() => {
                bail!("--pid-params is the PID baseline's (--controller pid)")
            }
            (Some(path), None) => {
                // Loaded once here to check it and read its contract; each thread loads its
                // own. PolicyError's one line already names the file and the cause.
                let policy = Policy::load(path).map_err(|e| anyhow::anyhow!("{e}"))?;
                let env = EnvParams::from_contract(policy.contract())
                    .with_context(|| format!("{}: contract", path.display()))?;
                Ok(Flyer::Policy {
                    path: path.clone(),
                    env,
                })
            }
            (None, None) => bail!("give --policy FILE.onnx or --controller pid"),
        }
    }

    fn name(&self) -> String {
        match self {
            Flyer::Pid { .. } => "PID baseline".to_string(),
            Flyer::Policy { path, .. } => format!("policy {}", path.display()),
        }
    }

    /// The trials of `scenario`, with a tick per finished trial.
    fn fly(
        &self,
        cli: &Cli,
        scenario: &Scenario,
        tick: &(dyn Fn() + Sync),
    ) -> anyhow::Result<Vec<Trial>> {
        match self {
            Flyer::Pid { env, pid } => {
                let make = || Ok(PidPilot::new(pid.clone(), env));
                trials(cli, env, scenario, &make, tick)
            }
            Flyer::Policy { path, env } => {
                let make = || {
                    Policy::load(path)
                        .map(PolicyPilot)
                        .map_err(|e| e.to_string())
                };
                trials(cli, env, scenario, &make, tick)
            }
        }
    }
}

/// `cli.trials` trials of `scenario` from `cli.seed` on `cli.threads`, each pilot from `make`.
fn trials<P: Pilot>(
    cli: &Cli,
    env: &EnvParams,
    scenario: &Scenario,
    make: &(dyn Fn() -> Result<P, String> + Sync),
    tick: &(dyn Fn() + Sync),
) -> anyhow::Result<Vec<Trial>> {
    Ok(run_trials(
        env,
        scenario,
        cli.trials,
        cli.seed,
        cli.threads,
        make,
        tick,
    )?)
}

fn run(cli: Cli) -> anyhow::Result<()> {
    let scenarios = match &cli.suite {
        Some(dir) => suite(dir)?,
        None => vec![(
            cli.scenario.clone(),
            Scenario::named_or_file(&cli.scenario).context("--scenario")?,
        )],
    };
    if cli.trials == 0 {
        bail!("--trials must be at least 1");
    }
    let flyer = Flyer::of(&cli)?;
    let out_dir = |name: &str| {
        cli.out.as_ref().map(|dir| match cli.suite {
            Some(_) => dir.join(name),
            None => dir.clone(),
        })
    };
    for (name, _) in &scenarios {
        if let Some(dir) = out_dir(name) {
            prepare_out(&dir)?;
        }
    }
    let bar = progress_bar(cli.trials * scenarios.len(), cli.json);
    let tick = || bar.inc(1);
    let mut summaries = Vec::with_capacity(scenarios.len());
    for (name, scenario) in &scenarios {
        let trials = flyer.fly(&cli, scenario, &tick)?;
        if let Some(dir) = out_dir(name) {
            write_outputs(&dir, &trials, scenario.success_radius_m)?;
        }
        summaries.push(Summary::of(name, &trials));
    }
    bar.finish_and_clear();
    match (cli.suite.is_some(), cli.json) {
        (false, true) => println!("{}", serde_json::to_string(&summaries[0])?),
        (false, false) => print!("{}", summaries[0].tables(&flyer.name())),
        (true, true) => println!("{}", serde_json::to_string(&summaries)?),
        (true, false) => print!("{}", Summary::suite_table(&flyer.name(), &summaries)),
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
