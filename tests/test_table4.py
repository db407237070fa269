"""`scripts/table4.py` on a real sweep (`scripts/sweep.py` on a local Ray runtime): SAC, TD3 and
TD3 + Land-ACL, two seeds each, a few episodes, every policy flown on scenarios a and b. The
table has one row per learner over its two seeds, and Figure 9 is drawn over them."""

import os
import subprocess
import sys

from PIL import Image

from conftest import ROOT

TRAIN_BIN = os.environ.get("TRAIN_BIN", str(ROOT / "target" / "debug" / "train"))


def test_table4_summarises_three_learners_over_their_seeds_and_draws_figure_9(tmp_path):
    out = tmp_path / "table4"
    sweep = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "sweep.py"), "--train-bin", TRAIN_BIN,
         "--learners", "sac:none,td3:none,td3:land-acl", "--seeds", "1,2", "--episodes", "3",
         "--grid", "env.max_episode_s=2", "--evaluate", "a,b", "--eval-trials", "2", "--out", str(out)],
        capture_output=True, text=True, timeout=900, cwd=ROOT)
    assert sweep.returncode == 0, sweep.stdout[-3000:] + sweep.stderr[-3000:]
    table = subprocess.run([sys.executable, str(ROOT / "scripts" / "table4.py"), str(out)],
                           capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert table.returncode == 0, table.stderr[-3000:]
    rows = [line for line in table.stdout.splitlines() if line.startswith("| ") and "(1, 2)" in line]
    assert [row.split(" (")[0] for row in rows] == ["| SAC", "| TD3", "| TD3 + Land-ACL"], table.stdout
    for row in rows:
        cells = [c.strip() for c in row.strip("|").split("|")]
        assert len(cells) == 7, row
        assert cells[1].endswith("%") and cells[2].endswith("%"), row
    with Image.open(out / "figure9.png") as figure:
        assert figure.size == (900, 700)
        assert len(figure.getcolors(1 << 16)) > 4  # axes, text and three learners' colours
