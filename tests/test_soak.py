"""The soak (scripts/soak) in small: a few consecutive episodes with one `sitl` and a fresh
`companion` per episode, the shipped policy, debug binaries. Three episodes are too few for the
soak's own memory check (the least-squares slope of sitl's RSS over the second half of a long
run, docs/reliability.md): here sitl's RSS must stay within a bound that any leak per frame or
per message breaks (a leaked 640x480 frame is 300 kB, and an episode streams hundreds)."""

import json
import os
import subprocess
import sys

from conftest import COMPANION_BIN, ROOT, SITL_BIN, SPEED


# sitl's resident set may grow by at most this much from the first episode to the last, kB.
MAX_RSS_GROWTH_KB = 8 * 1024


def test_consecutive_episodes_are_all_reported_without_a_leak_or_stuck_state(tmp_path):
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
    rss = [e["sitl_rss_kb"] for e in episodes]
    assert all(r > 0 for r in rss)
    assert max(rss) - rss[0] <= MAX_RSS_GROWTH_KB, f"sitl's RSS per episode, kB: {rss}"
    assert json.loads((out / "summary.json").read_text()) == summary
    assert (out / "episodes.csv").read_text().count("\n") == 4
