"""A real lens: the shipped fisheye calibrations (cameras/) rendered by sitl and by evaluate's
env, and rectified to the policy's pinhole before the LVS by the env and by the companion. The
shipped policy was trained on the 640x480 pinhole of 120 degrees: the 150-degree fisheye covers
it and the policy lands through it; the 120-degree one (90 degrees high) does not and is refused
with one line."""

import json
import subprocess
import time

from conftest import REAL_TIME, ROOT, wall
from test_companion import landing_policy, start_companion  # noqa: F401 (fixture)
from test_evaluate import EVALUATE_BIN
from test_policy import assert_one_error_line

CAMERAS = ROOT / "cameras"
COVERS = CAMERAS / "fisheye-150.yaml"
TOO_NARROW = CAMERAS / "fisheye-120.yaml"


def evaluate(*args):
    return subprocess.run([EVALUATE_BIN, "--policy", landing_policy(), *args],
                          capture_output=True, text=True, timeout=900)


def test_evaluate_flies_the_pinhole_policy_through_the_fisheye_and_lands():
    run = evaluate("--scenario", "b", "--trials", "4", "--seed", "4242", "--camera-calibration", str(COVERS),
                   "--json")
    assert run.returncode == 0, run.stderr
    summary = json.loads(run.stdout)
    assert summary["successes"] == 4, summary
    assert summary["landing_distance_m"]["mean"] < 0.4, summary


def test_a_lens_that_does_not_cover_the_policys_pinhole_is_refused_with_one_line(start_companion, tmp_path):
    run = evaluate("--trials", "1", "--camera-calibration", str(TOO_NARROW))
    assert_one_error_line(run, str(TOO_NARROW), "120.0 degrees wide", "does not cover", "pinhole of 120.0")
    # The companion refuses it before it looks for the autopilot: no sitl is running.
    c = start_companion(900, tmp_path, landing_policy(), "--camera-calibration", str(TOO_NARROW),
                        env={"RUST_LOG": "off"})
    rc, summary = c.wait(30)
    assert summary is None
    line = assert_one_error_line(subprocess.CompletedProcess([], rc, "", c.stderr()), "--camera-calibration",
                                 "does not cover")
    assert str(TOO_NARROW) in line
    broken = tmp_path / "broken.yaml"
    broken.write_text("image_width: 640\nimage_height: 480\n")
    run = evaluate("--trials", "1", "--camera-calibration", str(broken))
    assert_one_error_line(run, str(broken), "no `camera_matrix.data`")


def test_the_closed_loop_lands_through_the_fisheye(start_sitl, start_companion, tmp_path):
    """sitl renders through the 150-degree fisheye, the companion rectifies its frames to the
    policy's pinhole: the shipped policy lands on the moving UGV of scenario b."""
    s = start_sitl("--once", "--scenario", "b", "--seed", "3", "--camera-calibration", str(COVERS), connect=False,
                   speed=REAL_TIME)
    c = start_companion(s.instance, tmp_path, landing_policy(), "--camera-calibration", str(COVERS))
    rc, summary = c.wait(wall(150, REAL_TIME))
    assert s.proc.wait(timeout=wall(15, REAL_TIME)) == 0
    time.sleep(0.2)
    [event] = s.events
    assert rc == 0 and summary["outcome"] == "landed", (event, summary, c.stderr()[-3000:])
    assert event["outcome"] == "success" and event["landing_distance_m"] <= 0.8, event
