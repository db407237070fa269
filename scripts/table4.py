"""Summarises the sweep scripts/table4 ran into DIR (results.csv; each trial's run directory with
eval-a.json, eval-b.json and the training's metrics.csv) as a markdown table: per learner, the
mean and the range over seeds (and b's median). Draws Figure 9 over the seeds into
DIR/figure9.png: each learner's training success rate (10-episode mean per seed; mean +- std
over seeds) and the difficulty discriminator's loss of TD3 + Land-ACL."""

import csv
import json
import math
import statistics
import sys
from collections import defaultdict
from pathlib import Path

from PIL import Image, ImageDraw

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
            "success": [float(r["success"]) for r in rows],
            "dd_loss": [float(r["dd_loss"]) for r in rows],
            "train_success": sum(int(r["success"]) for r in rows) / len(rows),
            "wall_s": float(rows[-1]["wall_s"]) if rows else None,
        })
    presets = sorted({r["preset"] for rs in runs.values() for r in rs})
    print(f"| learner (preset {', '.join(presets)}, seeds) | b: success | b: median success | "
          "b: landing distance m, mean (sigma) | "
          "a: success | training episodes landed | training wall s |")
    print("|---|---|---|---|---|---|---|")
    for key, name in NAMES.items():
        rs = runs.get(key)
        if not rs:
            continue
        seeds = ", ".join(r["seed"] for r in rs)
        dist = [r["b"]["landing_distance_m"]["mean"] for r in rs]
        sigma = [r["b"]["landing_distance_m"]["std"] for r in rs]
        print(f"| {name} ({seeds}) "
              f"| {spread([100 * r['b']['success_rate'] for r in rs], '{:.0f} %')} "
              f"| {statistics.median(100 * r['b']['success_rate'] for r in rs):.0f} % "
              f"| {spread(dist, '{:.3f}')} (sigma {spread(sigma, '{:.3f}')}) "
              f"| {spread([100 * r['a']['success_rate'] for r in rs], '{:.0f} %')} "
              f"| {spread([100 * r['train_success'] for r in rs], '{:.0f} %')} "
              f"| {spread([r['wall_s'] for r in rs], '{:.0f}')} |")
    figure9(out / "figure9.png", runs)


def band(series, window):
    """Per episode: the mean and std over seeds of each seed's `window`-episode trailing mean
    (NaNs skipped)."""
    smoothed = []
    for values in series:
        row = []
        for i in range(len(values)):
            w = [v for v in values[max(0, i + 1 - window):i + 1] if not math.isnan(v)]
            row.append(statistics.fmean(w) if w else math.nan)
        smoothed.append(row)
    out = []
    for i in range(max(map(len, smoothed))):
        xs = [row[i] for row in smoothed if i < len(row) and not math.isnan(row[i])]
        out.append((statistics.fmean(xs), statistics.pstdev(xs)) if xs else (math.nan, math.nan))
    return out


def panel(draw, box, title, y_label, curves, y_range):
    """Line plots with +-std bands in `box` (left, top, right, bottom): `curves` is a list of
    (label, colour, [(mean, std)] per episode); x is the episode."""
    left, top, right, bottom = box
    x0, y0, x1, y1 = left + 60, top + 30, right - 10, bottom - 40
    lo, hi = y_range
    n = max(len(c) for _, _, c in curves)
    x = lambda i: x0 + (x1 - x0) * i / max(1, n - 1)
    y = lambda v: y1 - (y1 - y0) * (min(max(v, lo), hi) - lo) / (hi - lo)
    draw.rectangle((x0, y0, x1, y1), outline="black")
    draw.text((x0, top + 8), title, fill="black")
    draw.text((left + 4, y0 - 14), y_label, fill="black")
    for k in range(5):
        v = lo + (hi - lo) * k / 4
        draw.text((left + 4, y(v) - 6), f"{v:.3g}", fill="black")
        draw.line((x0, y(v), x1, y(v)), fill=(225, 225, 225))
    for k in range(5):
        i = round((n - 1) * k / 4)
        draw.text((x(i) - 10, y1 + 6), str(i + 1), fill="black")
    draw.text(((x0 + x1) // 2 - 20, y1 + 22), "episode", fill="black")
    points = [[(i, m, s) for i, (m, s) in enumerate(curve) if not math.isnan(m)]
              for _, _, curve in curves]
    for (_, colour, _), ps in zip(curves, points):  # the bands under every line
        shade = tuple(int(c + (255 - c) * 0.8) for c in colour)
        for i, m, s in ps:
            draw.line((x(i), y(m - s), x(i), y(m + s)), fill=shade)
    for j, ((label, colour, _), ps) in enumerate(zip(curves, points)):
        if len(ps) > 1:
            draw.line([(x(i), y(m)) for i, m, _ in ps], fill=colour, width=2)
        draw.text((x0 + 10, y0 + 8 + 14 * j), label, fill=colour)


def figure9(path, runs):
    """Figure 9 over the seeds: (a) the training success rate, (b) the DD loss."""
    colours = {("sac", "none"): (200, 120, 0), ("td3", "none"): (0, 90, 200),
               ("td3", "land-acl"): (0, 150, 60)}
    image = Image.new("RGB", (900, 700), "white")
    draw = ImageDraw.Draw(image)
    curves = [(f"{name} ({len(runs[key])} seeds)", colours[key],
               [(100 * m, 100 * s) for m, s in band([r["success"] for r in runs[key]], 10)])
              for key, name in NAMES.items() if key in runs]
    panel(draw, (0, 0, 900, 400), "(a) training success rate, 10-episode mean, mean +- std over seeds",
          "success %", curves, (0, 100))
    acl = runs.get(("td3", "land-acl"))
    if acl:
        loss = band([r["dd_loss"] for r in acl], 1)
        finite = [m + s for m, s in loss if not math.isnan(m)]
        panel(draw, (0, 400, 900, 700), "(b) difficulty discriminator loss (BCE), mean +- std over seeds",
              "loss", [("TD3 + Land-ACL", colours[("td3", "land-acl")], loss)],
              (0, max(finite) if finite else 1))
    image.save(path)


if __name__ == "__main__":
    main()
