"""The soak (scripts/soak) in small: a few consecutive episodes with one `sitl` and a fresh
`companion` per episode, the shipped policy, debug binaries. The 200-episode run and its
figures are in the README (Soak)."""

import json
import os
import subprocess
import sys

from conftest import COMPANION_BIN, ROOT, SITL_BIN, SPEED


def test_consecutive_episodes_are_all_reported_with_no_memory_growth_or_stuck_state(tmp_path):
    out = tmp_path / "soak"
    env = {**os.environ, "SITL_BIN": SITL_BIN, "COMPANION_BIN": COMPANION_BIN}
    result = subprocess.run([sys.executable, str(ROOT / "scripts" / "soak"), "--episodes", "3",
                             "--speed", str(SPEED), "--debug", "--instance", str(300 + os.getpid() % 20),
                             "--out", str(out)], capture_output=True, text=True, env=env, timeout=300)
    lines = result.stdout.strip().splitlines()
    assert lines, result.stderr
    summary = json.loads(lines[-1])
    assert result.returncode == 0 and summary["ok"], (summary, result.stderr[-2000:])
    assert summary["reported"] == 3
    episodes = [json.loads(line) for line in lines[:-1]]
    assert [e["episode"] for e in episodes] == [0, 1, 2]
    assert all(e["companion_outcome"] for e in episodes), "every companion reported"
    assert all(e["sitl_rss_kb"] > 0 for e in episodes)
    assert json.loads((out / "summary.json").read_text()) == summary
    assert (out / "episodes.csv").read_text().count("\n") == 4
