"""End-to-end: the real `companion` flying the real `sitl` over real UDP (MAVLink on the onboard
link, the LVSF camera stream), watched from the GCS link with pymavlink.

Policies: `export_random` (a seeded random actor with a full contract) and a *hover* policy made
from it by zeroing its last layer (tanh(0) = 0: it commands zero velocity, so the vehicle holds
over the marker and the failsafe tests see only what they inject). The landing tests fly the
shipped policy, `LANDING_POLICY` or models/land-acl-td3.onnx, and fail if it is missing.
"""

import csv
import json
import os
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import onnx
import pytest
from onnx import numpy_helper
from pymavlink import mavutil

from conftest import COMPANION_BIN, HOLD, LAND, OFFBOARD, REAL_TIME, ROOT, RTL, M, wall, with_metadata
from test_policy import assert_one_error_line, export_random

LANDING_POLICY = os.environ.get("LANDING_POLICY", str(ROOT / "models" / "land-acl-td3.onnx"))


def landing_policy():
    """The policy the landing tests fly; a missing one fails them (the repository ships it)."""
    assert os.path.exists(LANDING_POLICY), f"no policy at {LANDING_POLICY} (LANDING_POLICY names another)"
    return LANDING_POLICY


POSCTL = 3 << 16
# The UGV waits 1.5 m north of home, its plate 0.4 m up, until the UAV reaches 3.5 m (which
# these tests reach only when climbing to reacquire). From 2.5 m the marker is 35 degrees off the
# nadir, well inside the 640x480 camera's 52 degree vertical half-angle (from 1.5 m it would be
# 54 degrees: out of view).
HOVER_ALT_M = "2.5"


@pytest.fixture(scope="module")
def random_policy(tmp_path_factory):
    return export_random(tmp_path_factory.mktemp("policy") / "random.onnx", seed=0)


@pytest.fixture(scope="module")
def hover_policy(random_policy, tmp_path_factory):
    model = onnx.load(str(random_policy))
    last = [t for t in model.graph.initializer if t.dims[0] == 3]
    assert len(last) == 2, "the output layer's weight [3, n] and bias [3]"
    for t in last:
        t.CopyFrom(numpy_helper.from_array(np.zeros(list(t.dims), np.float32), t.name))
    path = tmp_path_factory.mktemp("policy") / "hover.onnx"
    onnx.save(model, str(path))
    return path


class Companion:
    """A running `companion` on sitl instance `instance`: stdout is its summary line, stderr
    goes to a file."""

    def __init__(self, instance, out_dir, policy, *args, camera_port=None, env=None):
        self.dir = out_dir / f"companion-{instance}"
        self.dir.mkdir(parents=True, exist_ok=True)
        self.tlog = self.dir / "companion.tlog"
        self._stderr = open(self.dir / "stderr.txt", "w")
        cmd = [COMPANION_BIN, "--mavlink", f"udpin:127.0.0.1:{14540 + instance}",
               "--camera", f"udp:127.0.0.1:{camera_port or 5600 + instance}",
               "--policy", str(policy), "--marker", str(ROOT / "models" / "marker.png"),
               "--tlog", str(self.tlog), "--log-dir", str(self.dir), *args]
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=self._stderr, text=True,
                                     cwd=ROOT, env={**os.environ, **(env or {})})

    def wait(self, timeout_s):
        try:
            out, _ = self.proc.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            out, _ = self.proc.communicate()
            pytest.fail(f"companion did not exit in {timeout_s:.0f} s; stderr:\n{self.stderr()[-3000:]}")
        self._stderr.close()
        lines = [line for line in out.splitlines() if line.strip()]
        summary = json.loads(lines[-1]) if lines else None
        return self.proc.returncode, summary

    def stderr(self):
        if not self._stderr.closed:
            self._stderr.flush()
        return (self.dir / "stderr.txt").read_text()

    def close(self):
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        if not self._stderr.closed:
            self._stderr.close()


@pytest.fixture
def start_companion(tmp_path):
    started = []

    def start(*args, **kwargs):
        c = Companion(*args, **kwargs)
        started.append(c)
        return c

    yield start
    for c in started:
        c.close()


class Gcs:
    """pymavlink on sitl's GCS link (18570+i), with a 1 Hz heartbeat like a ground station."""

    def __init__(self, instance):
        self.mav = mavutil.mavlink_connection(f"udpout:127.0.0.1:{18570 + instance}",
                                              source_system=255, source_component=190)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._beat, daemon=True)
        self._thread.start()

    def _beat(self):
        while not self._stop.is_set():
            self.mav.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            self._stop.wait(0.25)

    def heartbeat(self, condition, sim_timeout_s):
        deadline = time.monotonic() + wall(sim_timeout_s)
        while time.monotonic() < deadline:
            m = self.mav.recv_match(type="HEARTBEAT", blocking=True, timeout=0.1)
            if m is not None and m.get_srcSystem() == 1 and m.get_srcComponent() == 1 and condition(m):
                return m
        return None

    def wait_mode(self, custom_mode, sim_timeout_s):
        return self.heartbeat(lambda m: m.custom_mode == custom_mode, sim_timeout_s)

    def local_position(self, sim_timeout_s=3.0):
        deadline = time.monotonic() + wall(sim_timeout_s)
        while time.monotonic() < deadline:
            m = self.mav.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=0.1)
            if m is not None and m.get_srcSystem() == 1:
                return m
        return None

    def set_mode(self, custom_mode):
        main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
        self.mav.mav.command_long_send(1, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, main, sub, 0, 0, 0, 0)

    def close(self):
        self._stop.set()
        self._thread.join(timeout=1)
        self.mav.close()


@pytest.fixture
def gcs_for():
    opened = []

    def open_(instance):
        g = Gcs(instance)
        opened.append(g)
        return g

    yield open_
    for g in opened:
        g.close()


class CameraRelay:
    """Forwards sitl's camera datagrams to the companion until cut: the camera cable unplugged
    mid-flight, with sitl and its world untouched."""

    def __init__(self, to_port):
        self.rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        # A 640x480 frame is ~300 kB of datagrams in one burst (as test_camera.py's receiver).
        self.rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        self.rx.bind(("127.0.0.1", 0))
        self.rx.settimeout(0.1)
        self.port = self.rx.getsockname()[1]
        self.to = ("127.0.0.1", to_port)
        self.tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.forwarding = threading.Event()
        self.forwarding.set()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        while not self._stop.is_set():
            try:
                data = self.rx.recv(65536)
            except socket.timeout:
                continue
            if self.forwarding.is_set():
                self.tx.sendto(data, self.to)

    def cut(self):
        self.forwarding.clear()

    def close(self):
        self._stop.set()
        self._thread.join(timeout=1)
        self.rx.close()
        self.tx.close()


def tlog_messages(path):
    """(source system, source component, type) of every frame in a tlog."""
    log = mavutil.mavlink_connection(str(path))
    out = []
    while True:
        m = log.recv_match()
        if m is None:
            break
        if m.get_type() != "BAD_DATA":
            out.append((m.get_srcSystem(), m.get_srcComponent(), m.get_type()))
    log.close()
    return out


COMMANDS_AND_SETPOINTS = {"COMMAND_LONG", "COMMAND_INT", "SET_MODE", "SET_POSITION_TARGET_LOCAL_NED",
                          "SET_POSITION_TARGET_GLOBAL_INT", "SET_ATTITUDE_TARGET"}


def test_dry_run_runs_the_pipeline_and_sends_no_setpoint_or_command(start_sitl, start_companion, tmp_path,
                                                                  random_policy):
    sitl_tlog = tmp_path / "sitl.tlog"
    s = start_sitl("--scenario", "a", "--log", str(sitl_tlog), connect=False)
    c = start_companion(s.instance, tmp_path, random_policy, "--dry-run", "--dry-run-s", "4")
    rc, summary = c.wait(wall(40))
    assert rc == 0, c.stderr()[-3000:]
    assert summary["event"] == "companion_summary"
    assert (summary["outcome"], summary["dry_run"]) == ("dry_run", True)
    assert summary["frames_processed"] >= 5, summary
    assert summary["latency"]["median_us"] > 0
    assert summary["armed"] is False
    rates_hz = summary["telemetry_rates_hz"]
    assert 8 <= rates_hz["distance_sensor"] <= 12 and 25 <= rates_hz["local_position_ned"] <= 35, \
        f"a dry run leaves PX4's onboard rates (10 and 30 Hz): {rates_hz}"
    assert "would send this setpoint" in c.stderr()
    time.sleep(0.5)  # sitl flushes its tlog every 250 ms
    s.close()
    seen_by_sitl = {t for (sys_id, comp, t) in tlog_messages(sitl_tlog) if (sys_id, comp) == (1, 191)}
    assert seen_by_sitl == {"HEARTBEAT"}, "only the companion's own heartbeat reached the autopilot"
    ours = {t for (sys_id, comp, t) in tlog_messages(c.tlog) if (sys_id, comp) == (1, 191)}
    assert ours == {"HEARTBEAT"}
    rows = (c.dir / "frames.csv").read_text().splitlines()
    header = rows[0].split(",")
    assert len(rows) - 1 == summary["frames_processed"]
    sent = header.index("sent")
    assert all(r.split(",")[sent] == "0" for r in rows[1:])
    assert all(r.split(",")[header.index("velocity_n_m_s")] != "" for r in rows[1:])
    step, latency = header.index("step_us"), header.index("latency_us")
    assert all(0 < int(r.split(",")[step]) <= int(r.split(",")[latency]) for r in rows[1:]), \
        "the control step is part of each frame's latency"


@pytest.mark.parametrize("kind", ["not_onnx", "wrong_shape"])
def test_a_bad_policy_is_refused_before_arming(start_sitl, start_companion, gcs_for, tmp_path, random_policy,
                                               kind):
    if kind == "not_onnx":
        bad = tmp_path / "policy.onnx"
        bad.write_text("this is not a model\n")
        fragment = "not an ONNX model"
    else:
        # A 9-input network that declares the 13-value layout.
        bad = with_metadata(random_policy, tmp_path / "wrong_shape.onnx", landing__layout="lvs9_alt_vel")
        fragment = "13"
    sitl_tlog = tmp_path / "sitl.tlog"
    s = start_sitl("--log", str(sitl_tlog), connect=False)
    gcs = gcs_for(s.instance)
    c = start_companion(s.instance, tmp_path, bad, env={"RUST_LOG": "off"})
    rc, summary = c.wait(wall(20))
    assert summary is None, "no flight, no summary"
    line = assert_one_error_line(subprocess.CompletedProcess([], rc, "", c.stderr()), "--policy", fragment)
    assert str(bad) in line
    assert gcs.heartbeat(lambda m: m.base_mode & 128, sim_timeout_s=2) is None, "never armed"
    time.sleep(0.5)
    s.close()
    assert not [t for (_, _, t) in tlog_messages(sitl_tlog) if t in COMMANDS_AND_SETPOINTS]


def fly_to_offboard(start_sitl, start_companion, gcs_for, tmp_path, policy, *args, camera_port=None,
                    sitl_args=()):
    """sitl + companion (hover altitude), returns them once OFFBOARD shows on the GCS link."""
    s = start_sitl("--scenario", "a", *sitl_args, connect=False)
    gcs = gcs_for(s.instance)
    c = start_companion(s.instance, tmp_path, policy, "--takeoff-alt-m", HOVER_ALT_M, *args,
                        camera_port=camera_port)
    if gcs.wait_mode(OFFBOARD, sim_timeout_s=60) is None:
        c.close()
        pytest.fail(f"never reached OFFBOARD; companion stderr:\n{c.stderr()[-3000:]}")
    return s, gcs, c


def test_camera_stream_cut_mid_flight_engages_the_marker_lost_failsafe(start_sitl, start_companion, gcs_for,
                                                                       tmp_path, hover_policy):
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    companion_camera_port = probe.getsockname()[1]
    probe.close()
    relay = CameraRelay(companion_camera_port)
    try:
        s, gcs, c = fly_to_offboard(start_sitl, start_companion, gcs_for, tmp_path, hover_policy,
                                    "--marker-lost-hold-s", "1", "--marker-lost-abort-s", "4",
                                    camera_port=companion_camera_port,
                                    sitl_args=("--camera-addr", f"127.0.0.1:{relay.port}"))
        # Hovering on the marker: the policy flies, no failsafe yet.
        time.sleep(wall(1.5) - 1.0)
        assert c.proc.poll() is None, c.stderr()[-3000:]
        before = gcs.local_position()
        assert before is not None
        relay.cut()
        # T1 (1 s): hold and climb at 0.5 m/s; T2 (4 s): Land.
        highest_m, landing = -before.z, None
        deadline = time.monotonic() + wall(12)
        while landing is None and time.monotonic() < deadline:
            m = gcs.mav.recv_match(type=["HEARTBEAT", "LOCAL_POSITION_NED"], blocking=True, timeout=0.1)
            if m is None or m.get_srcSystem() != 1:
                continue
            if m.get_type() == "LOCAL_POSITION_NED":
                highest_m = max(highest_m, -m.z)
            elif m.custom_mode == LAND:
                landing = m
        assert landing is not None, "T2 hands over to Land"
        rc, summary = c.wait(wall(10))
    finally:
        relay.close()
    log = c.stderr()
    assert rc != 0 and summary["outcome"] == "marker_lost", (summary, log[-3000:])
    assert "holding and climbing" in log, "T1: hold and climb before T2"
    assert "handed over to Land" in summary["detail"]
    assert highest_m > -before.z + 0.5, f"climbed to reacquire: {-before.z:.2f} -> {highest_m:.2f} m"
    assert summary["frames_processed"] > 0 and summary["detections"] > 0, "flown on the marker before the cut"


def test_a_frozen_camera_is_no_fresh_frame_and_engages_the_marker_lost_failsafe(start_sitl, start_companion,
                                                                              tmp_path):
    """sitl freezes its camera 1 s into the landing: it resends its last frame (same sequence
    number, timestamp and pixels) at the frame rate. The companion must not take a resent frame
    for a new one: it processes no frame twice, flies on without fresh frames only for T1, then
    hands over to Land (T2), and both programs report it."""
    s = start_sitl("--once", "--scenario", "a", "--seed", "0", "--camera-freeze-s", "60",
                   "--camera-freeze-after-s", "1", connect=False)
    c = start_companion(s.instance, tmp_path, landing_policy(), "--marker-lost-hold-s", "1",
                        "--marker-lost-abort-s", "4")
    rc, summary = c.wait(wall(120))
    assert s.proc.wait(timeout=wall(60)) == 0, "sitl judged the episode (the Land) and exited"
    time.sleep(0.2)
    [event] = s.events
    log = c.stderr()
    assert rc != 0 and summary["outcome"] in ("marker_lost", "marker_not_found"), (summary, log[-3000:])
    assert "handed over to Land" in summary["detail"], summary
    assert event["faults"]["camera"]["frozen"] > 10, event["faults"]
    with open(c.dir / "frames.csv") as f:
        sequences = [int(row["frame_seq"]) for row in csv.DictReader(f)]
    assert sequences and all(a < b for a, b in zip(sequences, sequences[1:])), \
        "no frame processed twice: the resent frames were not taken for fresh ones"


def test_sitl_killed_the_companion_reports_the_lost_link_and_exits_non_zero(start_sitl, start_companion, gcs_for,
                                                                           tmp_path, hover_policy):
    s, gcs, c = fly_to_offboard(start_sitl, start_companion, gcs_for, tmp_path, hover_policy)
    s.proc.kill()
    started = time.monotonic()
    rc, summary = c.wait(15)
    assert rc != 0
    assert summary["outcome"] == "link_lost", summary
    assert "nothing heard" in summary["detail"]
    assert time.monotonic() - started < 3.0 + 5.0, "the watchdog's 3 s, and the exit"
    assert "companion: error: link_lost" in c.stderr()


def test_companion_killed_sitl_reaches_px4s_offboard_loss_failsafe_and_says_so(start_sitl, start_companion,
                                                                             gcs_for, tmp_path, hover_policy):
    """The link cut from the other side: the companion dies mid-OFFBOARD, its setpoints stop,
    and after COM_OF_LOSS_T PX4's failsafe (NAV_RCL_ACT: Return) takes over and says so."""
    s, gcs, c = fly_to_offboard(start_sitl, start_companion, gcs_for, tmp_path, hover_policy)
    c.proc.kill()
    text = None
    deadline = time.monotonic() + wall(6)
    while text is None and time.monotonic() < deadline:
        m = gcs.mav.recv_match(type="STATUSTEXT", blocking=True, timeout=0.1)
        if m is not None and m.get_srcSystem() == 1 and m.text.startswith("Failsafe"):
            text = m
    assert text is not None, "sitl announced no failsafe after the setpoints stopped"
    assert gcs.wait_mode(RTL, sim_timeout_s=3) is not None, "NAV_RCL_ACT: Return"


@pytest.mark.parametrize("mode", [HOLD, POSCTL], ids=["hold", "posctl"])
def test_a_gcs_mode_change_is_respected(start_sitl, start_companion, gcs_for, tmp_path, hover_policy, mode):
    s, gcs, c = fly_to_offboard(start_sitl, start_companion, gcs_for, tmp_path, hover_policy)
    gcs.set_mode(mode)
    rc, summary = c.wait(wall(10))
    assert rc != 0 and summary["outcome"] == "yielded", summary
    assert "does not switch back" in summary["detail"]
    # The companion is gone and never fought the switch: the mode stays the GCS's.
    assert gcs.wait_mode(mode, sim_timeout_s=2) is not None
    assert gcs.heartbeat(lambda m: m.custom_mode != mode, sim_timeout_s=3) is None


@pytest.mark.parametrize("scenario", ["a", "b"])
def test_the_policy_lands_on_the_moving_ugv(start_sitl, start_companion, tmp_path, scenario):
    """The closed loop over real UDP, in real time, lands the shipped policy on the moving UGV in
    every seeded flight (evaluate: 100 % in a and b), and both programs report it: the companion exits 0
    with outcome `landed`, sitl's verdict is a landing on the marker within 0.8 m. The policy
    flies every control period from its first sight of the marker on, through the switch to
    OFFBOARD (waiting there for PX4's 1 Hz heartbeat would leave up to a second unflown)."""
    for seed in (0, 1, 2):
        s = start_sitl("--once", "--scenario", scenario, "--seed", str(seed), connect=False, speed=REAL_TIME)
        run_dir = tmp_path / f"seed{seed}"
        run_dir.mkdir()
        c = start_companion(s.instance, run_dir, landing_policy())
        rc, summary = c.wait(wall(150, REAL_TIME))
        assert s.proc.wait(timeout=wall(15, REAL_TIME)) == 0
        time.sleep(0.2)
        [event] = s.events
        flight = f"scenario {scenario} seed {seed}: {event}, companion {rc} {summary}"
        assert rc == 0 and summary["outcome"] == "landed", (flight, c.stderr()[-3000:])
        assert event["outcome"] == "success" and event["reason"] == "landed_on_marker", flight
        assert event["landing_distance_m"] <= 0.8, flight
        rates_hz = summary["telemetry_rates_hz"]
        assert min(rates_hz.values()) >= 45, f"the flight asked for 50 Hz and got {rates_hz}"
        with open(c.dir / "frames.csv") as f:
            rows = list(csv.DictReader(f))
        first_seen = next(i for i, r in enumerate(rows) if r["detected"] == "1")
        frame_t_s = [float(r["frame_t_s"]) for r in rows[first_seen:]]
        gap_s = max(b - a for a, b in zip(frame_t_s, frame_t_s[1:]))
        assert gap_s <= 0.3, f"{flight}: {gap_s:.2f} s between two flown frames (period 0.1 s)"


def test_the_landing_picture_draws_the_saved_frames_with_their_marker_box(start_sitl, start_companion, tmp_path):
    """`--frames-every 3` saves every third processed frame under the row's frame_seq, frames.csv
    carries the marker's corners around its centre, and scripts/landing_picture.py draws a GIF of
    every saved frame and a PNG from them."""
    s = start_sitl("--once", "--scenario", "a", "--seed", "0", "--log", str(tmp_path / "flight.tlog"),
                   connect=False)
    c = start_companion(s.instance, tmp_path, landing_policy(), "--frames-every", "3")
    rc, summary = c.wait(wall(150))
    assert s.proc.wait(timeout=wall(15)) == 0 and rc == 0, c.stderr()[-3000:]
    with open(c.dir / "frames.csv") as f:
        rows = list(csv.DictReader(f))
    saved = sorted(p.name for p in (c.dir / "frames").iterdir())
    assert saved == [f"{int(r['frame_seq']):06}.png" for r in rows[::3]]
    found = [r for r in rows if r["detected"] == "1"]
    assert len(found) > 10
    for r in found:
        xs = [float(r[f"corner_{i}_x_px"]) for i in range(4)]
        ys = [float(r[f"corner_{i}_y_px"]) for i in range(4)]
        assert min(xs) < float(r["center_x_px"]) < max(xs) and min(ys) < float(r["center_y_px"]) < max(ys), r
    assert all(r["corner_0_x_px"] == "" for r in rows if r["detected"] == "0")
    gif, png = tmp_path / "landing.gif", tmp_path / "landing.png"
    subprocess.run([sys.executable, str(ROOT / "scripts" / "landing_picture.py"), str(tmp_path / "flight.tlog"),
                    str(c.dir), str(gif), str(png)], check=True, cwd=ROOT)
    from PIL import Image
    with Image.open(gif) as animation:
        assert animation.n_frames == len(saved)
        assert animation.size == Image.open(png).size
        assert animation.size[0] > 3 * 240
