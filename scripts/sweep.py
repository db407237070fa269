"""Trainings as Ray Tune trials: every trial runs the `train` binary with its configuration,
reads its per-episode JSON lines (`train --progress-json`), reports them to Tune (so ASHA can
stop a trial early), and keeps the run directory (policy.onnx, metrics.csv, plots) as the
trial's checkpoint. Local by default (`ray.init()` on this machine); `--address` joins a
cluster started with `ray start --head` (the `train` binary must be at the same path on every
node). Each trial reserves one CPU.

    scripts/sweep --episodes 400 --seeds 1,2,3 --grid td3.actor_lr=1e-4,3e-4 [--asha] --out out/sweep
    scripts/sweep --learners sac:none,td3:none,td3:land-acl --seeds 1,2 --evaluate a,b --out out/t4

With --evaluate, a finished trial also flies its policy with `evaluate` (100 trials from seed
1000 by default) and keeps the summaries as eval-SCENARIO.json in its run directory.

Writes OUT/results.csv (one row per trial: its configuration, last metrics, policy or error),
OUT/best.json (the best trial's configuration and policy, by the metric) and
OUT/best_policy.onnx; Tune's own records are in OUT/tune/.
"""

import argparse
import collections
import csv
import ctypes
import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import ray
from ray import tune
from ray.tune.schedulers import ASHAScheduler

ROOT = Path(__file__).resolve().parent.parent
METRIC = "success_rate_20"


def value(text):
    """A TOML value from the command line: a number or bool where it reads as one, else a string."""
    for cast in (int, float):
        try:
            return cast(text)
        except ValueError:
            pass
    return {"true": True, "false": False}.get(text, text)


def toml_value(v):
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    return json.dumps(str(v))


def config_toml(params):
    """TOML for train --config from {"section.key": value} (nested sections with dots)."""
    sections = collections.defaultdict(dict)
    for dotted, v in params.items():
        section, _, key = dotted.rpartition(".")
        sections[section][key] = v
    lines = [f"{k} = {toml_value(v)}" for k, v in sections.pop("", {}).items()]
    for section, items in sections.items():
        lines.append(f"[{section}]")
        lines += [f"{k} = {toml_value(v)}" for k, v in items.items()]
    return "\n".join(lines) + "\n"


def die_with_parent():
    """In the child: SIGKILL when the Ray worker that started it dies, however it dies."""
    libc = ctypes.CDLL("libc.so.6", use_errno=True)
    libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG


def train_trial(config):
    """One trial: `train` with the trial's seed and parameters, its episodes reported to Tune."""
    trial_dir = Path(tune.get_context().get_trial_dir())
    trial_dir.mkdir(parents=True, exist_ok=True)
    run_dir = trial_dir / "run"
    (trial_dir / "config.toml").write_text(config_toml(config["params"]))
    algo, curriculum = config["learner"].split(":")
    cmd = [config["train_bin"], "--algo", algo, "--curriculum", curriculum,
           "--preset", config["preset"], "--episodes", str(config["episodes"]), "--seed", str(config["seed"]),
           "--config", str(trial_dir / "config.toml"), "--out", str(run_dir), "--progress-json"]
    stderr_path = trial_dir / "train.stderr"
    with open(stderr_path, "w") as stderr:
        # Inside the repository (where it exists on this node) train records its commit in the policy.
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=stderr, text=True, preexec_fn=die_with_parent,
                                cwd=ROOT if ROOT.is_dir() else None)
        try:
            recent = collections.deque(maxlen=20)
            done, metrics = None, {}
            for line in proc.stdout:
                record = json.loads(line)
                if record.get("done"):
                    done = record
                    continue
                if record["phase"] != "train":
                    continue
                recent.append(record["success"])
                metrics = {"episode": record["episode"], METRIC: sum(recent) / len(recent),
                           "return": record["return"], "task_type": record["task_type_after"],
                           "wall_s": record["wall_s"]}
                if record["episode"] < config["episodes"]:
                    tune.report(metrics)
            rc = proc.wait()
        finally:
            if proc.poll() is None:  # Tune stopped the trial: stop its training too
                proc.kill()
                proc.wait()
    if rc != 0 or done is None:
        lines = stderr_path.read_text().strip().splitlines()
        raise RuntimeError(f"train exited with {rc}: {lines[-1] if lines else 'no output'}")
    selected = done.get("selected") or {}
    metrics.update(policy=str(run_dir / "policy.onnx"), selected_episode=selected.get("episode"),
                   validation_landed=selected.get("landed"))
    for scenario in config["evaluate"]:
        summary = evaluate(config, run_dir / "policy.onnx", scenario)
        (run_dir / f"eval-{scenario}.json").write_text(json.dumps(summary) + "\n")
        metrics[f"{scenario}_success_rate"] = summary["success_rate"]
        metrics[f"{scenario}_landing_distance_m"] = summary["landing_distance_m"]["mean"]
    tune.report(metrics, checkpoint=tune.Checkpoint.from_directory(str(run_dir)))


def evaluate(config, policy, scenario):
    """`evaluate --json` of the trial's policy on `scenario`: its summary."""
    cmd = [config["evaluate_bin"], "--policy", str(policy), "--scenario", scenario, "--trials",
           str(config["eval_trials"]), "--seed", str(config["eval_seed"]), "--threads", "1", "--json"]
    run = subprocess.run(cmd, capture_output=True, text=True, preexec_fn=die_with_parent)
    if run.returncode != 0:
        lines = run.stderr.strip().splitlines()
        raise RuntimeError(f"evaluate {scenario} exited with {run.returncode}: {lines[-1] if lines else 'no output'}")
    return json.loads(run.stdout)


def parse(argv):
    p = argparse.ArgumentParser(prog="sweep", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--learners", default="td3:land-acl",
                   help="comma-separated ALGO:CURRICULUM (td3|sac : land-acl|none), a grid axis")
    p.add_argument("--preset", default="scratch")
    p.add_argument("--episodes", type=int, default=400)
    p.add_argument("--seeds", default="1", help="comma-separated seeds, one trial each (a grid axis)")
    p.add_argument("--grid", action="append", default=[], metavar="KEY=V1,V2",
                   help="a grid axis over a train config key (section.key, e.g. td3.actor_lr=1e-4,3e-4)")
    p.add_argument("--uniform", action="append", default=[], metavar="KEY=LOW:HIGH",
                   help="a key drawn uniformly in [LOW, HIGH] per sample")
    p.add_argument("--samples", type=int, default=1, help="Tune's num_samples: draws of the search space")
    p.add_argument("--asha", action="store_true", help=f"stop poor trials early (ASHA on {METRIC})")
    p.add_argument("--address", help="a Ray cluster's address (default: a local Ray on this machine)")
    p.add_argument("--evaluate", default="", help="scenarios each finished trial's policy flies, e.g. a,b")
    p.add_argument("--eval-trials", type=int, default=100)
    p.add_argument("--eval-seed", type=int, default=1000)
    p.add_argument("--train-bin", default=str(ROOT / "target" / "release" / "train"),
                   help="the train binary (evaluate is taken from the same folder)")
    p.add_argument("--out", default="out/sweep")
    args = p.parse_args(argv)
    try:
        args.seeds = [int(s) for s in args.seeds.split(",")]
        args.learners = args.learners.split(",")
        for learner in args.learners:
            algo, curriculum = learner.split(":")
            if algo not in ("td3", "sac") or curriculum not in ("land-acl", "none"):
                raise ValueError(f"learner {learner}")
        args.evaluate = [s for s in args.evaluate.split(",") if s]
        grid = {k: [value(v) for v in vs.split(",")] for k, vs in (g.split("=", 1) for g in args.grid)}
        uniform = {k: tuple(float(x) for x in r.split(":")) for k, r in (u.split("=", 1) for u in args.uniform)}
    except ValueError as e:
        p.error(f"bad search space ({e}): use --learners td3:land-acl,sac:none --seeds 1,2 "
                "--grid KEY=V1,V2 --uniform KEY=LOW:HIGH")
    for binary in [args.train_bin] + ([str(Path(args.train_bin).parent / "evaluate")] if args.evaluate else []):
        if not os.access(binary, os.X_OK):
            p.error(f"no binary at {binary} (cargo build --release --workspace --bins)")
    args.space = {**{k: tune.grid_search(v) for k, v in grid.items()},
                  **{k: tune.uniform(lo, hi) for k, (lo, hi) in uniform.items()}}
    return args


def main(argv):
    args = parse(argv)
    out = Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    if args.address is None:
        # A local Ray starts its workers at nice 15; any other work on the machine then starves
        # the trainings, and their actors miss Ray's health checks and fail. The trainings are
        # the work: give them the usual priority.
        os.environ.setdefault("RAY_worker_niceness", "0")
    ray.init(address=args.address, include_dashboard=False, log_to_driver=False)
    train_bin = Path(args.train_bin).resolve()
    config = {"train_bin": str(train_bin), "evaluate_bin": str(train_bin.parent / "evaluate"),
              "learner": tune.grid_search(args.learners), "preset": args.preset, "episodes": args.episodes,
              "seed": tune.grid_search(args.seeds), "params": args.space, "evaluate": args.evaluate,
              "eval_trials": args.eval_trials, "eval_seed": args.eval_seed}
    scheduler = ASHAScheduler(max_t=args.episodes, grace_period=max(1, args.episodes // 4)) if args.asha else None
    tuner = tune.Tuner(
        tune.with_resources(train_trial, {"cpu": 1}),
        param_space=config,
        tune_config=tune.TuneConfig(metric=METRIC, mode="max", scheduler=scheduler, num_samples=args.samples),
        run_config=tune.RunConfig(name="tune", storage_path=str(out), verbose=1,
                                  failure_config=tune.FailureConfig(max_failures=0)),
    )
    results = tuner.fit()
    rows = []
    for r in results:
        params = {f"param.{k}": v for k, v in r.config["params"].items()}
        metrics = r.metrics or {}
        policy = Path(r.checkpoint.path) / "policy.onnx" if r.checkpoint else None
        algo, curriculum = r.config["learner"].split(":")
        evaluated = {k: v for k, v in metrics.items() if k.endswith(("_success_rate", "_landing_distance_m"))}
        rows.append({"trial": r.path and Path(r.path).name, "algo": algo, "curriculum": curriculum,
                     "seed": r.config["seed"], **params,
                     "status": "error" if r.error else ("done" if policy else "stopped early"),
                     "episodes": metrics.get("episode"), METRIC: metrics.get(METRIC),
                     "validation_landed": metrics.get("validation_landed"), **evaluated,
                     "policy": str(policy) if policy else "", "error": str(r.error).strip().splitlines()[-1] if r.error else ""})
    keys = list(dict.fromkeys(k for row in rows for k in row))
    with open(out / "results.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)
    finished = [row for row in rows if row["policy"]]
    if finished:
        best = max(finished, key=lambda row: (row[METRIC] or 0.0, row["validation_landed"] or 0))
        shutil.copy(best["policy"], out / "best_policy.onnx")
        (out / "best.json").write_text(json.dumps(best, indent=2) + "\n")
    failed = sum(row["status"] == "error" for row in rows)
    print(f"sweep: {len(rows)} trials, {len(finished)} with a policy, {failed} failed: {out}/results.csv")
    ray.shutdown()
    return 1 if failed == len(rows) else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
