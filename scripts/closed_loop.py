"""The closed loop's success rate over seeded flights: for each seed, `sitl --once` and the
companion with a policy over real UDP (as scripts/demo, one flight after the other), then
sitl's verdicts summarised as evaluate's Table 4 (success rate, landing distance), to compare
with `evaluate` on the same scenario. Extra arguments after `--` go to sitl (e.g. faults).

    scripts/closed_loop --scenario b|FILE.toml --flights 20 [--first-seed 0] [--speed 2] [--policy FILE]
        [--out DIR] [--instance I] [--companion-arg=--telemetry-rate-hz=0]
        [-- --link-loss 0.1 --link-latency-ms 50]
"""

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
TARGET = Path(os.environ.get("CARGO_TARGET_DIR", ROOT / "target")) / "release"


def fly(args, seed, out_dir):
    """One flight: returns sitl's episode event and the companion's summary (None if absent)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    with open(out_dir / "events.jsonl", "w") as events, open(out_dir / "sitl.log", "w") as log:
        sitl = subprocess.Popen(
            [str(TARGET / "sitl"), "--once", "--instance", str(args.instance), "--scenario",
             args.scenario, "--seed", str(seed), "--speed", str(args.speed), *args.sitl_args],
            stdout=events, stderr=log)
    companion_stdout = ""
    try:
        with open(out_dir / "companion.stderr", "w") as err:
            companion_stdout = subprocess.run(
                [str(TARGET / "companion"), "--mavlink", f"udpin:127.0.0.1:{14540 + args.instance}",
                 "--camera", f"udp:127.0.0.1:{5600 + args.instance}", "--policy", str(args.policy),
                 "--log-dir", str(out_dir), *args.companion_args],
                stdout=subprocess.PIPE, stderr=err, text=True, timeout=300).stdout
        # An episode the companion left unfinished (it exited in the air) never ends: no verdict.
        sitl.wait(timeout=60)
    except subprocess.TimeoutExpired:  # the companion's or sitl's: no summary or no verdict
        pass
    finally:
        if sitl.poll() is None:
            sitl.kill()
            sitl.wait()
    lines = [json.loads(line) for line in open(out_dir / "events.jsonl") if line.strip()]
    summaries = [json.loads(line) for line in companion_stdout.splitlines() if line.strip()]
    return (lines[-1] if lines else None), (summaries[-1] if summaries else None)


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenario", default="a",
                        help="a scenario sitl takes: a, b, basic, default, frontier or a scenario TOML file")
    parser.add_argument("--flights", type=int, default=10)
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument("--speed", type=float, default=1.0,
                        help="sitl's simulation speed (the companion runs on the wall clock)")
    parser.add_argument("--instance", type=int, default=0,
                        help="PX4 SITL instance (ports), so runs can go side by side")
    parser.add_argument("--policy", type=Path, default=ROOT / "models" / "land-acl-td3.onnx")
    parser.add_argument("--out", type=Path, default=ROOT / "out" / "closed_loop")
    parser.add_argument("--companion-arg", dest="companion_args", action="append", default=[],
                        metavar="ARG", help="one more companion argument (repeat for more), "
                        "e.g. --companion-arg=--telemetry-rate-hz=0")
    parser.add_argument("sitl_args", nargs="*", help="after --: more sitl arguments")
    args = parser.parse_args()
    if args.flights < 1:
        sys.exit("closed_loop: error: --flights must be >= 1")
    for binary in ("sitl", "companion"):
        if not (TARGET / binary).exists():
            sys.exit(f"closed_loop: error: {TARGET / binary} is missing: "
                     "cargo build --release --workspace --bins --locked")
    if not args.policy.is_file():
        sys.exit(f"closed_loop: error: no policy file {args.policy}")
    rows = []
    for seed in range(args.first_seed, args.first_seed + args.flights):
        event, summary = fly(args, seed, args.out / f"seed{seed}")
        outcome = event["outcome"] if event else "no verdict"
        distance = event.get("landing_distance_m") if event else None
        companion = f"{summary['outcome']} ({summary['detail']})" if summary else "no summary"
        print(f"seed {seed}: {outcome} ({event['reason'] if event else '-'}), landing distance "
              f"{'-' if distance is None else f'{distance:.2f} m'}; companion: {companion}",
              flush=True)
        rows.append({"seed": seed, "outcome": outcome, "landing_distance_m": distance,
                     "companion": summary})
    successes = [r for r in rows if r["outcome"] == "success"]
    # As evaluate: over every touchdown, the misses included.
    distances = [r["landing_distance_m"] for r in rows if r["landing_distance_m"] is not None]
    result = {
        "scenario": args.scenario,
        "flights": len(rows),
        "successes": len(successes),
        "success_rate": len(successes) / len(rows),
        "landing_distance_m": {
            "mean": statistics.fmean(distances) if distances else None,
            "std": statistics.pstdev(distances) if distances else None,
        },
        "speed": args.speed,
        "sitl_args": args.sitl_args,
    }
    (args.out / "summary.json").write_text(json.dumps({"summary": result, "flights": rows}, indent=1))
    print(json.dumps(result))


if __name__ == "__main__":
    main()
