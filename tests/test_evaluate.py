"""`evaluate` on any scenario: a scenario file, and a suite folder of them in one table."""

import json
import os
import shutil
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
EVALUATE_BIN = os.environ.get("EVALUATE_BIN", str(ROOT / "target" / "debug" / "evaluate"))
SHIPPED = ROOT / "models" / "land-acl-td3.onnx"
SUITE = ROOT / "scenarios"


def evaluate(*args, check=True):
    return subprocess.run([EVALUATE_BIN, "--policy", str(SHIPPED), "--trials", "1", "--seed", "77", *args],
                          capture_output=True, text=True, timeout=900, check=check)


def test_a_suite_flies_every_scenario_file_as_evaluate_flies_each_alone(tmp_path):
    suite = tmp_path / "suite"
    suite.mkdir()
    for name in ("gusty", "b-late"):
        shutil.copy(SUITE / f"{name}.toml", suite)
    (suite / "notes.txt").write_text("not a scenario\n")
    summaries = json.loads(evaluate("--suite", str(suite), "--json").stdout)
    assert [s["scenario"] for s in summaries] == ["b-late", "gusty"]
    for summary in summaries:
        alone = json.loads(evaluate("--scenario", str(suite / f"{summary['scenario']}.toml"), "--json").stdout)
        assert {**alone, "scenario": summary["scenario"]} == summary
        assert sum(count for _, count in summary["failures"]) == summary["trials"] - summary["successes"]
    table = evaluate("--suite", str(suite), "--out", str(tmp_path / "out")).stdout
    rows = [line for line in table.splitlines() if line.startswith("| b-late") or line.startswith("| gusty")]
    assert len(rows) == 2, table
    assert (tmp_path / "out" / "gusty" / "trials.csv").is_file()


def test_bad_scenarios_and_suites_are_refused_with_one_line(tmp_path):
    (tmp_path / "broken.toml").write_text("name = \n")
    for args, message in [
        (["--scenario", "nowhere.toml"], "unknown scenario `nowhere.toml`"),
        (["--suite", str(tmp_path / "missing")], "cannot read the folder"),
        (["--suite", str(tmp_path)], "broken.toml: line 1"),
    ]:
        run = evaluate(*args, check=False)
        assert run.returncode == 1, run
        lines = run.stderr.strip().splitlines()
        assert len(lines) == 1 and message in lines[0], run.stderr
    for scale in ["1,2", "2,2,0", "2,2,x"]:
        run = subprocess.run([EVALUATE_BIN, "--controller", "pid", "--action-scale", scale, "--trials", "1"],
                             capture_output=True, text=True, timeout=60)
        assert run.returncode != 0, run
        lines = run.stderr.strip().splitlines()
        assert lines and "--action-scale" in lines[0], run.stderr


def test_the_pid_baseline_lands_on_a_car_with_a_larger_action_scale_and_the_car_gains():
    # A UGV at 2-4.5 m/s outruns 2 m/s commands.
    def pid(*extra, trials=1):
        run = subprocess.run([EVALUATE_BIN, "--controller", "pid", "--scenario", str(SUITE / "fast.toml"),
                              "--trials", str(trials), "--seed", "5100", "--json", *extra],
                             capture_output=True, text=True, timeout=900, check=True)
        return json.loads(run.stdout)
    slow, quick = pid(), pid("--action-scale", "5,5,1")
    assert slow["successes"] == 0 and dict(slow["failures"]) == {"timeout": 1}, slow
    # It stays nearer the UGV, but its track believes the UGV at 1.5 m/s at most.
    assert quick["distance_error_m"]["total"] < 0.6 * slow["distance_error_m"]["total"], (quick, slow)
    assert quick["successes"] == 0, quick
    # The car's gains (the track's bound at 5 m/s) land on it.
    car = pid("--action-scale", "5,5,1", "--pid-params", str(ROOT / "pid" / "car.toml"), trials=5)
    assert car["successes"] == 5 and car["landing_distance_m"]["mean"] < 0.3, car
    run = evaluate("--action-scale", "5,5,1", check=False)
    assert run.returncode == 1 and "in its contract" in run.stderr, run.stderr


def test_the_pid_baseline_flies_the_gains_of_a_params_file(tmp_path):
    def pid(*extra, check=True):
        return subprocess.run([EVALUATE_BIN, "--controller", "pid", "--scenario", "b", "--trials", "1",
                               "--seed", "1000", "--json", *extra],
                              capture_output=True, text=True, timeout=900, check=check)
    brisk = tmp_path / "brisk.toml"
    brisk.write_text("kp = 3.0\ncentred_radius_m = 0.4\ndescent_m_s = 1.0\n")
    default, tuned = json.loads(pid().stdout), json.loads(pid("--pid-params", str(brisk)).stdout)
    assert default["successes"] == tuned["successes"] == 1, (default, tuned)
    # A 1 m/s descent instead of 0.6 m/s: down sooner.
    assert tuned["mean_time_to_land_s"] < 0.8 * default["mean_time_to_land_s"], (tuned, default)
    (tmp_path / "typo.toml").write_text("kp = 3.0\nkpp = 1.0\n")
    for args, message in [
        (["--pid-params", str(tmp_path / "typo.toml")], "unknown field `kpp`"),
        (["--pid-params", str(tmp_path / "missing.toml")], "cannot read"),
    ]:
        run = pid(*args, check=False)
        lines = run.stderr.strip().splitlines()
        assert run.returncode == 1 and len(lines) == 1 and message in lines[0], run.stderr
    run = evaluate("--pid-params", str(brisk), check=False)
    assert run.returncode == 1 and "--controller pid" in run.stderr, run.stderr
