"""`scripts/sweep.py`: trainings as Ray Tune trials on a real local Ray runtime. Two seeds x two
values of a config key: the two valid trials report their episodes and arrive with a policy
file; the two whose value `train` refuses are reported failed with train's own error line."""

import csv
import json
import os
import subprocess
import sys

from conftest import ROOT

TRAIN_BIN = os.environ.get("TRAIN_BIN", str(ROOT / "target" / "debug" / "train"))


def test_a_local_sweep_reports_each_trials_metrics_and_policy_and_a_failed_train_as_failed(tmp_path):
    out = tmp_path / "sweep"
    run = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "sweep.py"), "--train-bin", TRAIN_BIN, "--episodes", "3",
         "--seeds", "1,2", "--grid", "td3.exploration_correlation=0.5,2.0", "--grid", "env.max_episode_s=2",
         "--grid", "selection.flights=2", "--out", str(out)],
        capture_output=True, text=True, timeout=900, cwd=ROOT)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    with open(out / "results.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 4
    ok = [r for r in rows if r["param.td3.exploration_correlation"] == "0.5"]
    bad = [r for r in rows if r["param.td3.exploration_correlation"] == "2.0"]
    assert sorted(r["seed"] for r in ok) == ["1", "2"]
    for r in ok:
        assert r["status"] == "done" and r["episodes"] == "3", r
        assert 0.0 <= float(r["success_rate_20"]) <= 1.0
        assert open(r["policy"], "rb").read(4), r  # the run directory arrived as the checkpoint
    for r in bad:
        assert r["status"] == "error" and "exploration_correlation must be in [0, 1)" in r["error"], r
        assert r["policy"] == ""
    best = json.loads((out / "best.json").read_text())
    assert best["param.td3.exploration_correlation"] == 0.5
    assert (out / "best_policy.onnx").read_bytes() == open(best["policy"], "rb").read()
    assert "4 trials, 2 with a policy, 2 failed" in run.stdout
