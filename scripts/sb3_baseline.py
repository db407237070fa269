#!/usr/bin/env python3
"""Stable-Baselines3's TD3 and SAC on the landing env, side by side with `train`'s learners.

Each SB3 learner trains on the Gymnasium env `UavUgvLanding-v0` with `train`'s `scratch` preset:
the same environment (observation `lvs9_alt_vel`, reward, 30 s episodes, Frontier tasks: what
`train --curriculum none` draws), the same number of training episodes and the scratch preset's
hyperparameters where SB3 has them (learning rate 3e-4, 64x64 networks, batch 128, replay
200,000, 2,000 random warm-up steps, gamma 0.99, tau 0.005, as many updates as env steps at each
episode's end; TD3: exploration N(0, 0.2), policy delay 2, target noise 0.2 clipped at 0.5;
SAC: a learned temperature from 1). `--config FILE.toml`, a `train` configuration, adds its
`[env]` section (e.g. `[env.reward] touchdown_distance_per_m`) and its `[schedule] n_step`
(SB3's `n_steps`). What SB3 does not have, `train`'s privileged critic and pre-tanh penalty,
it goes without: SB3 is plain TD3 and SAC.

Every policy (SB3's, and any `train` policy file given with --policy) then flies the same trials
of scenarios a and b as `evaluate --trials N --seed S` does (trial i: seed S + i), through the
same env, and the script prints one table: success in a and b, landing distance in b, training
wall time and env steps.

    scripts/sb3_baseline --algos td3,sac --seeds 1,2,3 --episodes 1200 --config n3.toml \\
        --out out/sb3 --policy ours-td3-s1=runs/td3_s1/policy.onnx

A learner's run lands in OUT/ALGO_sSEED/ (model.zip, episodes.csv, result.json); a run whose
result.json exists is not trained again. The table goes to OUT/results.md.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
import time
import tomllib
from pathlib import Path

import numpy as np

PRESET = "scratch"


def parse_args(argv):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--algos", default="td3,sac", help="comma-separated: td3, sac (default both)")
    p.add_argument("--seeds", default="1", help="comma-separated training seeds (default 1)")
    p.add_argument("--episodes", type=int, default=1200,
                   help="training episodes per run (default 1200, the scratch runs' budget)")
    p.add_argument("--scenario", default="frontier",
                   help="the training tasks: a scenario name or TOML file (default frontier)")
    p.add_argument("--trials", type=int, default=100, help="evaluation trials per scenario")
    p.add_argument("--eval-seed", type=int, default=1000, help="seed of the first trial")
    p.add_argument("--policy", action="append", default=[], metavar="NAME=FILE",
                   help="also evaluate this policy file from train (repeatable)")
    p.add_argument("--config", type=Path,
                   help="a train configuration TOML: its [env] section and [schedule] n_step")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    p.add_argument("--out", type=Path, default=Path("out/sb3"))
    args = p.parse_args(argv)
    args.algos = [a.strip() for a in args.algos.split(",") if a.strip()]
    bad = [a for a in args.algos if a not in ("td3", "sac")]
    if bad:
        p.error(f"unknown algorithm {bad[0]!r} (known: td3, sac)")
    try:
        args.seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    except ValueError:
        p.error(f"--seeds must be comma-separated integers, not {args.seeds!r}")
    if args.episodes < 1 or args.trials < 1:
        p.error("--episodes and --trials must be >= 1")
    policies = []
    for item in args.policy:
        name, sep, path = item.partition("=")
        if not sep or not name or not Path(path).is_file():
            p.error(f"--policy wants NAME=FILE with an existing file, not {item!r}")
        policies.append((name, Path(path)))
    args.policy = policies
    args.env, args.n_step = {}, 1
    if args.config is not None:
        try:
            config = tomllib.loads(args.config.read_text())
        except (OSError, tomllib.TOMLDecodeError) as error:
            p.error(f"--config {args.config}: {error}")
        args.env = config.get("env", {})
        args.n_step = config.get("schedule", {}).get("n_step", 1)
    return args


def make_model(algo, env, seed, n_step=1):
    """An SB3 learner with the scratch preset's hyperparameters (module docs) and n-step
    returns."""
    from stable_baselines3 import SAC, TD3
    from stable_baselines3.common.noise import NormalActionNoise

    common = dict(
        learning_rate=3e-4, buffer_size=200_000, learning_starts=2_000, batch_size=128,
        tau=0.005, gamma=0.99, train_freq=(1, "episode"), gradient_steps=-1,
        policy_kwargs=dict(net_arch=[64, 64]), n_steps=n_step, seed=seed, device="cpu", verbose=0,
    )
    if algo == "td3":
        noise = NormalActionNoise(np.zeros(3), np.full(3, 0.2))
        return TD3("MlpPolicy", env, action_noise=noise, policy_delay=2,
                   target_policy_noise=0.2, target_noise_clip=0.5, **common)
    return SAC("MlpPolicy", env, ent_coef="auto_1.0", **common)


def episode_counter(episodes, log_path, label):
    """An SB3 callback that records every finished training episode in episodes.csv, prints a
    line every 10 and stops the training after `episodes`."""
    from stable_baselines3.common.callbacks import BaseCallback

    class Episodes(BaseCallback):
        def _on_training_start(self):
            self.done, self.landed, self.steps, self.ret = 0, [], 0, 0.0
            self.file = open(log_path, "w", newline="")
            self.csv = csv.writer(self.file)
            self.csv.writerow(["episode", "steps", "return", "outcome", "reason",
                               "landing_distance_m", "total_steps", "wall_s"])
            self.start = time.monotonic()

        def _on_step(self):
            self.steps += 1
            self.ret += float(self.locals["rewards"][0])
            if not self.locals["dones"][0]:
                return True
            info = self.locals["infos"][0]
            self.done += 1
            self.landed.append(info.get("outcome") == "success")
            wall = time.monotonic() - self.start
            self.csv.writerow([self.done, self.steps, f"{self.ret:.3f}", info.get("outcome"),
                               info.get("reason"), info.get("landing_distance_m"),
                               self.num_timesteps, f"{wall:.1f}"])
            self.steps, self.ret = 0, 0.0
            if self.done % 10 == 0:
                self.file.flush()
                last = self.landed[-20:]
                print(f"{label}: {wall:.0f} s, episode {self.done}/{episodes}, success (last 20) "
                      f"{100 * sum(last) / len(last):.0f} %, {self.num_timesteps} steps",
                      flush=True)
            return self.done < episodes

        def _on_training_end(self):
            self.file.close()

    return Episodes()


def train(algo, seed, args):
    """Trains one SB3 learner (unless its result exists); its result.json."""
    run = args.out / f"{algo}_s{seed}"
    result_path = run / "result.json"
    if result_path.exists():
        return json.loads(result_path.read_text())
    import uav_ugv_landing

    run.mkdir(parents=True, exist_ok=True)
    env = uav_ugv_landing.LandingEnv(scenario=args.scenario, preset=PRESET, env=args.env)
    model = make_model(algo, env, seed, args.n_step)
    counter = episode_counter(args.episodes, run / "episodes.csv", f"sb3-{algo} s{seed}")
    start = time.monotonic()
    # The callback ends the training after the episodes; the step budget is only a bound.
    model.learn(total_timesteps=args.episodes * 300 + 2_000, callback=counter)
    wall_s = time.monotonic() - start
    model.save(run / "model.zip")
    act = lambda obs: model.predict(obs, deterministic=True)[0]  # noqa: E731
    result = {
        "name": f"sb3-{algo}", "seed": seed, "episodes": counter.done,
        "env_steps": int(model.num_timesteps), "wall_s": round(wall_s, 1),
        "training_landed": int(sum(counter.landed)),
        **{sc: evaluate(act, sc, args, None) for sc in ("a", "b")},
    }
    result_path.write_text(json.dumps(result, indent=1) + "\n")
    return result


def evaluate(act, scenario, args, policy_file):
    """Flies `args.trials` trials of `scenario` as `evaluate` does: success rate, and the mean
    and sigma of the touchdowns' distances from the marker."""
    import uav_ugv_landing

    env = uav_ugv_landing.LandingEnv(scenario=scenario, preset=PRESET, policy=policy_file,
                                     env=None if policy_file else args.env)
    successes, distances = 0, []
    for i in range(args.trials):
        obs, _ = env.reset(seed=args.eval_seed + i)
        while True:
            obs, _, terminated, truncated, info = env.step(act(obs))
            if terminated or truncated:
                break
        successes += info["outcome"] == "success"
        if math.isfinite(info["landing_distance_m"]):
            distances.append(info["landing_distance_m"])
    return {
        "trials": args.trials,
        "success": successes / args.trials,
        "distance_mean_m": float(np.mean(distances)) if distances else None,
        "distance_sigma_m": float(np.std(distances)) if distances else None,
    }


def policy_file_result(name, path, args):
    import uav_ugv_landing

    policy = uav_ugv_landing.Policy(path)
    return {"name": name, "seed": None, "policy": str(path),
            **{sc: evaluate(policy, sc, args, path) for sc in ("a", "b")}}


def table(results):
    def pct(x):
        return f"{100 * x:.0f} %"

    def metres(r):
        m, s = r["distance_mean_m"], r["distance_sigma_m"]
        return "-" if m is None else f"{m:.3f} ({s:.3f})"

    rows = ["| learner | seed | a: success | b: success | b: landing distance m, mean (sigma) "
            "| training episodes landed | env steps | training wall s |",
            "|---|---|---|---|---|---|---|---|"]
    for r in results:
        rows.append("| {} | {} | {} | {} | {} | {} | {} | {} |".format(
            r["name"], r["seed"] if r["seed"] is not None else "-", pct(r["a"]["success"]),
            pct(r["b"]["success"]), metres(r["b"]), r.get("training_landed", "-"),
            r.get("env_steps", "-"), r.get("wall_s", "-")))
    return "\n".join(rows)


def main(argv=None):
    args = parse_args(sys.argv[1:] if argv is None else argv)
    try:
        import torch
        import uav_ugv_landing  # noqa: F401
    except ImportError as error:
        sys.exit(f"sb3_baseline: {error} (run it through scripts/sb3_baseline, which makes its venv)")
    torch.set_num_threads(args.threads)
    args.out.mkdir(parents=True, exist_ok=True)
    results = [policy_file_result(name, path, args) for name, path in args.policy]
    results += [train(algo, seed, args) for algo in args.algos for seed in args.seeds]
    text = table(results)
    (args.out / "results.md").write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
