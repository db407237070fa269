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
