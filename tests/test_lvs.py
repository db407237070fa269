"""End-to-end: frames the simulated camera renders (written by `sitl --save-frames`) go through
`companion detect`, the Landing Vision System a companion computer runs."""

import json
import subprocess
import time

from conftest import COMPANION_BIN, ROOT, wall


def test_companion_detects_the_marker_in_frames_sitl_renders(start_sitl, tmp_path):
    frames = tmp_path / "frames"
    # 2.5 m above home: the parked UGV (1.5 m north) is in view, its marker ~50 px wide at 640x480.
    s = start_sitl("--scenario", "a", "--save-frames", str(frames), "--camera-width", "640",
                   "--camera-height", "480", "--camera-rate-hz", "5")
    s.take_off_to(2.5)
    airborne = set(frames.glob("frame_*.png"))
    time.sleep(wall(3.0))
    hovering = sorted(set(frames.glob("frame_*.png")) - airborne)[:-1]  # the newest may be half-written
    assert len(hovering) >= 5, f"only {len(hovering)} frames saved while hovering"
    out = subprocess.run([COMPANION_BIN, "detect", "--marker", str(ROOT / "models" / "marker.png"),
                          *map(str, hovering)], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    lines = [json.loads(line) for line in out.stdout.splitlines()]
    assert len(lines) == len(hovering)
    found = [line for line in lines if line["detected"]]
    assert len(found) >= 0.9 * len(lines), f"marker found in {len(found)} of {len(lines)} frames"
    for line in found:
        x0, y0, x1, y1 = line["bbox_px"]
        assert 0 <= x0 < x1 <= 640 and 0 <= y0 < y1 <= 480
        # The UGV is ahead (north = image up) of the hovering UAV.
        assert line["center_px"][1] < 240, line
        assert len(line["state"]) == 9
        # An acquisition shows in the state from the next image on; a tracked detection at once.
        assert line["acquired"] or max(line["state"]) > 0, line
    assert found[0]["acquired"] and not found[-1]["acquired"]


def test_companion_detect_reports_unreadable_images_and_a_bad_marker(tmp_path):
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"not a png")
    out = subprocess.run([COMPANION_BIN, "detect", str(bad)], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert out.returncode != 0
    [line] = [json.loads(x) for x in out.stdout.splitlines()]
    assert line["image"] == str(bad) and "error" in line
    out = subprocess.run([COMPANION_BIN, "detect", "--marker", str(bad), str(bad)], capture_output=True, text=True,
                         timeout=60, cwd=ROOT)
    assert out.returncode != 0
    assert out.stderr.count("\n") == 1 and out.stderr.startswith("companion: error: --marker"), out.stderr
    assert "panicked" not in out.stderr
