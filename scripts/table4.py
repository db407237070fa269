"""Summarises the sweep scripts/table4 ran into DIR (results.csv; each trial's run directory with
eval-a.json, eval-b.json and the training's metrics.csv) as a markdown table: per learner, the
mean and the range over seeds."""

import csv
import json
import statistics
import sys
from collections import defaultdict
from pathlib import Path

NAMES = {("sac", "none"): "SAC", ("td3", "none"): "TD3", ("td3", "land-acl"): "TD3 + Land-ACL"}


def spread(values, fmt):
    values = [v for v in values if v is not None]
    if not values:
        return "-"
    mean, low, high = (fmt.format(v) for v in (statistics.fmean(values), min(values), max(values)))
    return mean if low == high else f"{mean} ({low}-{high})"


def main():
    out = Path(sys.argv[1])
    runs = defaultdict(list)
    with open(out / "results.csv") as f:
        trials = list(csv.DictReader(f))
    for t in trials:
        if not t["policy"]:
            print(f"table4: {t['algo']} + {t['curriculum']}, seed {t['seed']}: {t['status']} {t['error']}",
                  file=sys.stderr)
            continue
        run = Path(t["policy"]).parent
        a = json.loads((run / "eval-a.json").read_text())
        b = json.loads((run / "eval-b.json").read_text())
        with open(run / "metrics.csv") as f:
            rows = [r for r in csv.DictReader(f) if r["phase"] == "train"]
        config = (run / "config.toml").read_text()
        preset = next((line.split("=", 1)[1].strip().strip('"') for line in config.splitlines()
                       if line.startswith("preset")), "?")
        runs[(t["algo"], t["curriculum"])].append({
            "seed": t["seed"], "a": a, "b": b, "preset": preset,
            "train_success": sum(int(r["success"]) for r in rows) / len(rows),
            "wall_s": float(rows[-1]["wall_s"]) if rows else None,
        })
    presets = sorted({r["preset"] for rs in runs.values() for r in rs})
    print(f"| learner (preset {', '.join(presets)}, seeds) | b: success | "
          "b: landing distance m, mean (sigma) | "
          "a: success | training episodes landed | training wall s |")
    print("|---|---|---|---|---|---|")
    for key, name in NAMES.items():
        rs = runs.get(key)
        if not rs:
            continue
        seeds = ", ".join(r["seed"] for r in rs)
        dist = [r["b"]["landing_distance_m"]["mean"] for r in rs]
        sigma = [r["b"]["landing_distance_m"]["std"] for r in rs]
        print(f"| {name} ({seeds}) "
              f"| {spread([100 * r['b']['success_rate'] for r in rs], '{:.0f} %')} "
              f"| {spread(dist, '{:.3f}')} (sigma {spread(sigma, '{:.3f}')}) "
              f"| {spread([100 * r['a']['success_rate'] for r in rs], '{:.0f} %')} "
              f"| {spread([100 * r['train_success'] for r in rs], '{:.0f} %')} "
              f"| {spread([r['wall_s'] for r in rs], '{:.0f}')} |")


if __name__ == "__main__":
    main()
