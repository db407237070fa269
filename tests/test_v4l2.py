"""The companion's V4L2 camera source (`--camera v4l2:/dev/video0`) against a real kernel driver:
Debian's kernel with its `vivid` test driver as /dev/video0 (a 640x480 webcam showing a test
pattern), booted under qemu with the real sitl and companion binaries (`scripts/v4l2_vm`, which
fetches the kernel once; qemu-system-x86 must be installed, as .ci/run does). One boot runs
both flights of the dry run: a policy whose camera the device cannot match is refused at
preflight, and the shipped policy's dry run streams and processes the device's frames."""

import json
import subprocess

import onnx

from conftest import COMPANION_BIN, ROOT, SITL_BIN

SCRIPT = """\
./sitl --scenario a > /dev/null 2> sitl.err &
run() {
  ./companion --mavlink udpin:127.0.0.1:14540 --camera v4l2:/dev/video0 --policy "$1" \\
    --marker marker.png --dry-run --dry-run-s 5 > out.txt 2> err.txt
  echo "exit $?"
  grep -c 'V4L2 capture streaming' err.txt
  tail -1 err.txt
  tail -1 out.txt
}
echo "== small"; run small.onnx
echo "== shipped"; run land-acl-td3.onnx
"""


def test_the_companion_streams_a_v4l2_camera_and_refuses_one_its_policy_was_not_trained_for(tmp_path):
    shipped = ROOT / "models" / "land-acl-td3.onnx"
    small = onnx.load(str(shipped))
    for entry in small.metadata_props:
        if entry.key in ("landing.camera_width_px", "landing.camera_height_px"):
            entry.value = {"landing.camera_width_px": "320", "landing.camera_height_px": "240"}[entry.key]
    onnx.save(small, str(tmp_path / "small.onnx"))
    script = tmp_path / "script.sh"
    script.write_text(SCRIPT)
    out = subprocess.run([str(ROOT / "scripts" / "v4l2_vm"), str(script), SITL_BIN, COMPANION_BIN,
                          str(shipped), str(ROOT / "models" / "marker.png"), str(tmp_path / "small.onnx")],
                         capture_output=True, text=True, timeout=900)
    assert out.returncode == 0, out.stderr + out.stdout[-2000:]
    sections = dict(part.split("\n", 1) for part in out.stdout.split("== ")[1:])

    # vivid's webcam has no 320x240 mode: it gives the nearest (320x180), the preflight refuses.
    exit_line, streaming, last_err = sections["small"].splitlines()[:3]
    assert exit_line == "exit 1", sections["small"]
    assert streaming == "1", sections["small"]
    assert "the policy was trained on 320x240 frames, the camera sends 320x180" in last_err, last_err

    exit_line, streaming, _, summary_line = sections["shipped"].splitlines()[:4]
    assert exit_line == "exit 0", sections["shipped"]
    assert streaming == "1", sections["shipped"]
    summary = json.loads(summary_line)
    assert (summary["outcome"], summary["dry_run"]) == ("dry_run", True), summary
    # 5 s of dry run (plus the preflight's frame check) at the 10 Hz asked; the emulated CPU
    # processes fewer, the newest each time.
    assert summary["frames_received"] >= 30, summary
    assert summary["frames_processed"] >= 5, summary
    assert summary["detections"] == 0, "vivid shows a test pattern, not the marker"
    assert summary["messages_sent"] > 0 and summary["armed"] is False, summary
