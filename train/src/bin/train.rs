//! `train`: trains the landing policy (TD3 or SAC, with Land-ACL or without a curriculum) in
//! the in-process simulator and writes the policy, a checkpoint, the metrics and the plots.
//!
//! Values come from the preset (`--preset`, default `paper`), then `--config FILE` (TOML, the
//! layout of DIR/config.toml), then the flags given on the command line. `train --algo sac
//! --help` lists SAC's flags.

use anyhow::{bail, Context, Result};
use clap::parser::ValueSource;
use clap::{ArgMatches, Args, Command, FromArgMatches};
use indicatif::{ProgressBar, ProgressStyle};
use std::io::Write;
use std::path::PathBuf;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::mpsc;
use std::time::Instant;
use train::land_acl::LandAclConfig;
use train::learner::{Algo, Schedule};
use train::report;
use train::run::{Curriculum, Demos, RunError, TrainConfig, Trial, TrialPolicy, PRESETS};
use train::sac::SacConfig;
use train::select::{Selection, Validation};
use train::td3::Td3Config;

/// What the run is; the hyperparameters follow in their own groups.
#[derive(Debug, Clone, clap::Args)]
struct RunArgs {
    /// The learning algorithm.
    #[arg(long, value_enum, default_value = "td3")]
    algo: Algo,
    /// Where the training tasks come from.
    #[arg(long, value_enum, default_value = "land-acl")]
    curriculum: Curriculum,
    /// Training episodes per trial (paper: 400).
    #[arg(long, default_value_t = 400)]
    episodes: usize,
    /// Seed of trial 0; trial i uses seed + i.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Independent trials, run two at a time (paper: 10).
    #[arg(long, default_value_t = 1)]
    trials: usize,
    /// Output directory (created).
    #[arg(long)]
    out: PathBuf,
    /// Hyperparameter preset: paper (section 4), scratch (ours: from scratch) or fast (ours:
    /// from the PID baseline's demonstrations); docs/training.md.
    #[arg(long, default_value = "paper")]
    preset: String,
    /// TOML file overriding the preset (same layout as DIR/config.toml; not algo, curriculum or
    /// preset, which are flags).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Start from the networks of an earlier run's checkpoint (DIR/checkpoint-trial0.safetensors)
    /// instead of random weights: fine-tuning, e.g. on a wider Frontier (same algorithm,
    /// networks, observation layout and critic).
    #[arg(long)]
    init: Option<PathBuf>,
    /// Also print every episode as a JSON line on stdout (the row of metrics.csv as an object),
    /// and at the end one line {"done": ...} with the policy's path: for schedulers such as
    /// `scripts/sweep`.
    #[arg(long)]
    progress_json: bool,
}

/// The algorithm named on the command line, before clap parses it (the flags differ by
/// algorithm); an unknown name is left for clap to report.
fn algo_in(args: &[String]) -> Algo {
    let mut it = args.iter();
    while let Some(a) = it.next() {
        let value = match a.strip_prefix("--algo=") {
            Some(v) => Some(v.to_string()),
            None if a == "--algo" => it.next().cloned(),
            None => None,
        };
        if let Some(v) = value {
            return if v == "sac" { Algo::Sac } else { Algo::Td3 };
        }
    }
    Algo::Td3
}

fn command(algo: Algo) -> Command {
    let cmd = Command::new("train")
        .about("Train the landing policy (TD3 / SAC, Land-ACL) in the in-process simulator")
        .version(env!("CARGO_PKG_VERSION"));
    let cmd = RunArgs::augment_args(cmd);
    let cmd = Schedule::augment_args(cmd.next_help_heading("Update schedule"));
    let cmd = match algo {
        Algo::Td3 => Td3Config::augment_args(cmd.next_help_heading("TD3")),
        Algo::Sac => SacConfig::augment_args(cmd.next_help_heading("SAC")),
    };
    let cmd = LandAclConfig::augment_args(cmd.next_help_heading("Land-ACL"));
    let cmd = Selection::augment_args(cmd.next_help_heading("Policy selection"));
    Demos::augment_args(cmd.next_help_heading("Demonstrations (PID baseline)"))
}

/// Sets `table[key]` to the flag's value for every key of `given` set on the command line.
fn override_from_cli(table: &mut toml::Table, given: toml::Value, matches: &ArgMatches) {
    if let toml::Value::Table(given) = given {
        for (key, value) in given {
            if matches.value_source(&key) == Some(ValueSource::CommandLine) {
                table.insert(key, value);
            }
        }
    }
}

fn section<'a>(table: &'a mut toml::Table, key: &str) -> &'a mut toml::Table {
    let entry = table
        .entry(key)
        .or_insert_with(|| toml::Value::Table(toml::Table::new()));
    if !entry.is_table() {
        *entry = toml::Value::Table(toml::Table::new());
    }
    entry.as_table_mut().expect("just made a table")
}

/// The effective configuration: preset, then file, then flags.
fn effective_config(run: &RunArgs, matches: &ArgMatches) -> Result<TrainConfig> {
    let preset = TrainConfig::preset(&run.preset, run.algo, run.curriculum)?;
    let mut table = toml::Table::try_from(&preset).context("serialising the preset")?;
    if let Some(path) = &run.config {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("cannot read config {}", path.display()))?;
        let file: toml::Table = toml::from_str(&text)
            .map_err(|e| anyhow::anyhow!("bad config {}: {}", path.display(), e.message()))?;
        for fixed in ["algo", "curriculum", "preset"] {
            if file.contains_key(fixed) {
                bail!(
                    "bad config {}: `{fixed}` is chosen with --{fixed}, not in the file",
                    path.display()
                );
            }
        }
        train::run::merge(&mut table, file);
    }
    let top = toml::Value::try_from(serde_json::json!({
        "episodes": run.episodes, "seed": run.seed, "trials": run.trials,
    }))?;
    override_from_cli(&mut table, top, matches);
    if let Some(init) = &run.init {
        table.insert(
            "init".into(),
            toml::Value::String(init.display().to_string()),
        );
    }
    let schedule = Schedule::from_arg_matches(matches)?;
    override_from_cli(
        section(&mut table, "schedule"),
        toml::Value::try_from(schedule)?,
        matches,
    );
    match run.algo {
        Algo::Td3 => {
            let td3 = Td3Config::from_arg_matches(matches)?;
            override_from_cli(
                section(&mut table, "td3"),
                toml::Value::try_from(td3)?,
                matches,
            );
        }
        Algo::Sac => {
            let sac = SacConfig::from_arg_matches(matches)?;
            override_from_cli(
                section(&mut table, "sac"),
                toml::Value::try_from(sac)?,
                matches,
            );
        }
    }
    let acl = LandAclConfig::from_arg_matches(matches)?;
    override_from_cli(
        section(&mut table, "land_acl"),
        toml::Value::try_from(acl)?,
        matches,
    );
    let demos = Demos::from_arg_matches(matches)?;
    override_from_cli(
        section(&mut table, "demos"),
        toml::Value::try_from(demos)?,
        matches,
    );
    let selection = Selection::from_arg_matches(matches)?;
    override_from_cli(
        section(&mut table, "selection"),
        toml::Value::try_from(selection)?,
        matches,
    );
    let what = run
        .config
        .as_ref()
        .map_or("configuration".to_string(), |p| {
            format!("config {}", p.display())
        });
    let config: TrainConfig = toml::Value::Table(table)
        .try_into()
        .map_err(|e: toml::de::Error| anyhow::anyhow!("bad {what}: {}", e.message()))?;
    config
        .validate()
        .map_err(|e| anyhow::anyhow!("bad {what}: {e}"))?;
    Ok(config)
}

/// The commit checked out when training starts (the code a run after a rebuild trains with),
/// with "+dirty" when tracked files differ from it.
fn git_commit() -> Option<String> {
    let git = |args: &[&str]| std::process::Command::new("git").args(args).output().ok();
    let head = git(&["rev-parse", "HEAD"]).filter(|o| o.status.success())?;
    let head = String::from_utf8_lossy(&head.stdout).trim().to_string();
    let clean = git(&["diff", "--quiet", "HEAD"]).is_some_and(|o| o.status.success());
    Some(if clean { head } else { format!("{head}+dirty") })
}

/// What a finished trial hands back.
struct TrialResult {
    index: usize,
    policy: TrialPolicy,
}

fn main() {
    // candle splits every matrix product over RAYON_NUM_THREADS threads (default: every core);
    // for these small networks one thread is 3-4x faster (`cargo bench -p train --bench
    // learner`), and the cores go to the trials and the envs instead. Set before any thread
    // exists; a user's own setting wins.
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        std::env::set_var("RAYON_NUM_THREADS", "1");
    }
    if let Err(e) = run() {
        let chain: Vec<String> = e.chain().map(|c| c.to_string()).collect();
        eprintln!("error: {}", chain.join(": ").replace('\n', " "));
        std::process::exit(1);
    }
}

fn run() -> Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let matches = match command(algo_in(&args)).try_get_matches_from(&args) {
        Ok(m) => m,
        Err(e) if !e.use_stderr() => e.exit(),
        Err(e) => {
            let text = e.to_string();
            eprintln!("{}", text.lines().next().unwrap_or("error: bad arguments"));
            std::process::exit(2);
        }
    };
    let run = RunArgs::from_arg_matches(&matches)?;
    let commit = git_commit();
    if !PRESETS.contains(&run.preset.as_str()) {
        bail!(RunError::UnknownPreset(run.preset.clone()));
    }
    let config = effective_config(&run, &matches)?;
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "warn".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    let out = &run.out;
    std::fs::create_dir_all(out)
        .with_context(|| format!("cannot create output directory {}", out.display()))?;
    let config_text = toml::to_string(&config).context("serialising the configuration")?;
    std::fs::write(out.join("config.toml"), &config_text)
        .with_context(|| format!("cannot write to output directory {}", out.display()))?;
    tracing::info!(target: "train", "effective configuration:\n{config_text}");
    eprintln!(
        "train: {} + {}, preset {}, {} episodes x {} trials, seed {} -> {}",
        config.algo.name(),
        config.curriculum.name(),
        config.preset,
        config.episodes,
        config.trials,
        config.seed,
        out.display()
    );

    let started = Instant::now();
    let bar = ProgressBar::new((config.episodes * config.trials) as u64);
    bar.set_style(
        ProgressStyle::with_template(
            "{elapsed_precise} [{bar:40}] {pos}/{len} episodes, eta {eta} {msg}",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let (tx, rx) = mpsc::channel();
    let next_trial = AtomicUsize::new(0);
    let workers = config.trials.min(2);
    let mut rows = Vec::new();
    // Rows as they arrive, to follow a long run; rewritten in trial order at the end.
    let metrics_path = out.join("metrics.csv");
    let mut live = std::io::BufWriter::new(
        std::fs::File::create(&metrics_path)
            .with_context(|| format!("cannot write {}", metrics_path.display()))?,
    );
    writeln!(live, "{}", report::METRICS_HEADER)?;
    let results: Vec<Result<Vec<TrialResult>>> = std::thread::scope(|scope| {
        let handles: Vec<_> = (0..workers)
            .map(|_| {
                let tx = tx.clone();
                let (config, next_trial) = (&config, &next_trial);
                scope.spawn(move || -> Result<Vec<TrialResult>> {
                    let mut done = Vec::new();
                    loop {
                        let index = next_trial.fetch_add(1, Ordering::SeqCst);
                        if index >= config.trials {
                            return Ok(done);
                        }
                        let mut trial = Trial::new(config, index)?;
                        while !trial.finished() {
                            for record in trial.next_episode()? {
                                if tx.send(record).is_err() {
                                    bail!("the main thread stopped listening");
                                }
                            }
                        }
                        let checkpoint = out.join(format!("checkpoint-trial{index}.safetensors"));
                        trial
                            .learner()
                            .varmap()
                            .save(&checkpoint)
                            .with_context(|| {
                                format!("cannot write checkpoint {}", checkpoint.display())
                            })?;
                        done.push(TrialResult {
                            index,
                            policy: trial.into_policy()?,
                        });
                    }
                })
            })
            .collect();
        drop(tx);
        let mut successes = std::collections::VecDeque::new();
        let (mut episodes, mut steps) = (0usize, 0usize);
        // The bar draws only on a terminal; a redirected run prints a line every 10 episodes.
        let lines = !std::io::IsTerminal::is_terminal(&std::io::stderr());
        for record in rx {
            let wall_s = started.elapsed().as_secs_f64();
            steps += record.steps;
            if record.phase == train::run::Phase::Train {
                bar.inc(1);
                episodes += 1;
                successes.push_back(record.success);
                if successes.len() > 20 {
                    successes.pop_front();
                }
                let rate = successes.iter().filter(|&&s| s).count() as f64 / successes.len() as f64;
                let progress = format!(
                    "{}, success (last 20) {:.0} %, {:.0} steps/s",
                    record.task_type_after.name(),
                    100.0 * rate,
                    steps as f64 / wall_s.max(1e-9)
                );
                if lines && episodes % 10 == 0 {
                    eprintln!(
                        "train: {:.0} s, episode {episodes}/{}, {progress}",
                        wall_s,
                        config.episodes * config.trials
                    );
                }
                bar.set_message(progress);
            }
            tracing::info!(
                target: "train",
                trial = record.trial,
                episode = record.episode,
                phase = record.phase.name(),
                task_type = record.task_type.name(),
                v_ugv_m_s = record.task.v_ugv_m_s,
                a_ugv_m_s2 = record.task.a_ugv_m_s2,
                omega_ugv_rad_s = record.task.omega_ugv_rad_s,
                wind_max_m_s = record.task.wind_max_m_s,
                p = record.probability,
                draws = record.draws,
                success = record.success,
                dd_loss = record.dd_loss,
                "episode"
            );
            writeln!(live, "{}", report::metrics_row(&record, wall_s))
                .and_then(|_| live.flush())
                .with_context(|| format!("cannot write {}", metrics_path.display()))?;
            if run.progress_json {
                let mut stdout = std::io::stdout().lock();
                writeln!(stdout, "{}", report::progress_json(&record, wall_s))
                    .and_then(|_| stdout.flush())
                    .context("cannot write the progress to stdout")?;
            }
            rows.push((record, wall_s));
        }
        Ok::<_, anyhow::Error>(
            handles
                .into_iter()
                .map(|h| {
                    h.join()
                        .unwrap_or_else(|_| Err(anyhow::anyhow!("a trial thread panicked")))
                })
                .collect(),
        )
    })?;
    drop(live);
    bar.finish();
    let mut trials: Vec<TrialResult> = Vec::new();
    for r in results {
        trials.extend(r?);
    }
    rows.sort_by_key(|(r, _)| r.trial);
    report::write_metrics(&metrics_path, &rows)?;
    trials.sort_by_key(|t| t.index);
    let best = best_trial(&trials).unwrap_or_else(|| report::best_trial(&rows, config.trials));
    let policy = trials
        .iter()
        .find(|t| t.index == best)
        .ok_or_else(|| anyhow::anyhow!("trial {best} did not finish"))?;
    let mut provenance = std::collections::BTreeMap::new();
    provenance.insert("algo".to_string(), config.algo.name().to_string());
    provenance.insert(
        "curriculum".to_string(),
        config.curriculum.name().to_string(),
    );
    provenance.insert("preset".to_string(), config.preset.clone());
    provenance.insert(
        "seed".to_string(),
        config.seed.wrapping_add(best as u64).to_string(),
    );
    provenance.insert("episodes".to_string(), config.episodes.to_string());
    provenance.insert("trial".to_string(), format!("{best} of {}", config.trials));
    if let Some(chosen) = &policy.policy.chosen {
        provenance.insert("selected".to_string(), describe(chosen));
    }
    provenance.insert("command".to_string(), args.join(" "));
    if let Some(commit) = commit {
        provenance.insert("git_commit".to_string(), commit);
    }
    let contract = config.env.contract(provenance);
    let policy_path = out.join("policy.onnx");
    policy::onnx::export(&policy.policy.mlp, &contract, &policy_path)
        .with_context(|| format!("cannot write {}", policy_path.display()))?;
    if config.selection.every > 0 {
        write_selection(out, &trials, &contract, &config)?;
    }
    report::plot_learning_curve(&out.join("learning_curve.png"), &rows, config.trials)?;
    report::plot_dd_loss(&out.join("dd_loss.png"), &rows, config.trials)?;
    let summary = report::summary(&rows);
    if run.progress_json {
        let done = serde_json::json!({
            "done": true,
            "policy": policy_path,
            "trial": best,
            "wall_s": started.elapsed().as_secs_f64(),
            "selected": policy.policy.chosen.map(|c| serde_json::json!({
                "episode": c.episode,
                "landed": c.landed,
                "flights": c.flights,
                "mean_landing_distance_m": c.mean_landing_distance_m.is_finite().then_some(c.mean_landing_distance_m),
            })),
        });
        println!("{done}");
    }
    let chosen = policy
        .policy
        .chosen
        .as_ref()
        .map_or(String::new(), |c| format!(" ({})", describe(c)));
    eprintln!(
        "train: done in {:.0} s; {}; policy of trial {best}{chosen}: {}",
        started.elapsed().as_secs_f64(),
        summary,
        policy_path.display()
    );
    Ok(())
}

/// A policy selection's records: every validated snapshot as
/// DIR/snapshots/trial<i>-episode<N>.onnx (its provenance says which, instead of the chosen
/// one's), and DIR/selection.csv.
fn write_selection(
    out: &std::path::Path,
    trials: &[TrialResult],
    contract: &policy::Contract,
    config: &TrainConfig,
) -> Result<()> {
    let dir = out.join("snapshots");
    std::fs::create_dir_all(&dir).with_context(|| format!("cannot create {}", dir.display()))?;
    for t in trials {
        let mut snapshot = contract.clone();
        let provenance = &mut snapshot.provenance;
        provenance.remove("selected");
        let seed = config.seed.wrapping_add(t.index as u64);
        provenance.insert("seed".to_string(), seed.to_string());
        provenance.insert(
            "trial".to_string(),
            format!("{} of {}", t.index, config.trials),
        );
        for (v, mlp) in &t.policy.snapshots {
            snapshot
                .provenance
                .insert("snapshot".to_string(), describe(v));
            let path = dir.join(format!("trial{}-episode{:05}.onnx", t.index, v.episode));
            policy::onnx::export(mlp, &snapshot, &path)
                .with_context(|| format!("cannot write {}", path.display()))?;
        }
    }
    let policies: Vec<_> = trials.iter().map(|t| (t.index, &t.policy)).collect();
    report::write_selection(&out.join("selection.csv"), &policies)?;
    Ok(())
}

/// With a policy selection, the trial whose chosen snapshot is the best (the highest index on
/// a tie).
fn best_trial(trials: &[TrialResult]) -> Option<usize> {
    let mut best: Option<(usize, Validation)> = None;
    for t in trials {
        if let Some(v) = t.policy.chosen {
            if best.as_ref().is_none_or(|(_, b)| v.beats(b)) {
                best = Some((t.index, v));
            }
        }
    }
    best.map(|(index, _)| index)
}

/// "the actor after episode 950: 19 of 20 validation flights landed, 0.12 m".
fn describe(v: &Validation) -> String {
    format!(
        "the actor after episode {}: {} of {} validation flights landed, {:.2} m",
        v.episode, v.landed, v.flights, v.mean_landing_distance_m
    )
}
