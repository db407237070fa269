"""End-to-end: the faults `sitl` injects (pymavlink as the peer, the camera stream read by the
independent Python reassembler of test_camera.py): seeded datagram loss, wall-clock latency,
dropped camera frames and a frozen camera, each counted in the episode JSON line."""

import re
import socket
import threading
import time

from conftest import SPEED, M, wall
from test_camera import Reassembler, receiver

SMALL_CAMERA = ["--camera-width", "64", "--camera-height", "48"]


def count_for(s, types, sim_s):
    """How many messages of each type in `types` arrive in `sim_s` simulated seconds, and the
    simulated time they span (from ATTITUDE's time_boot_ms)."""
    counts = {t: 0 for t in types}
    boot_ms = []
    deadline = time.monotonic() + sim_s / SPEED
    while time.monotonic() < deadline:
        m = s.mav.recv_match(type=list(types) + ["ATTITUDE"], blocking=True, timeout=0.1)
        if m is None or m.get_srcSystem() != 1:
            continue
        if m.get_type() == "ATTITUDE":
            boot_ms.append(m.time_boot_ms)
        if m.get_type() in counts:
            counts[m.get_type()] += 1
    return counts, (max(boot_ms) - min(boot_ms)) / 1e3 if boot_ms else 0.0


def test_with_30_percent_loss_heartbeats_and_ping_round_trips_arrive_at_the_expected_rates(start_sitl):
    loss = 0.3
    s = start_sitl("--link-loss", str(loss), "--seed", "3", "--no-camera")
    assert s.heartbeat(sim_timeout_s=10) is not None
    s.drain()
    counts, span_s = count_for(s, ["HEARTBEAT"], 40.0)
    assert span_s > 30.0, span_s
    rate = counts["HEARTBEAT"] / span_s  # HEARTBEAT is 1 Hz
    assert 0.5 <= rate <= 0.88, f"{counts['HEARTBEAT']} heartbeats in {span_s:.1f} s"
    # A PING and its reply each cross the link once: (1 - P)^2 of them come back.
    # Read while sending: a socket buffer left full of telemetry would drop replies.
    replies = set()

    def read_for(wall_s):
        deadline = time.monotonic() + wall_s
        while time.monotonic() < deadline:
            m = s.mav.recv_match(type="PING", blocking=True, timeout=0.01)
            if m is not None and m.target_system == 255:
                replies.add(m.seq)

    s.drain()
    for seq in range(200):
        s.mav.mav.ping_send(seq, seq, 0, 0)
        read_for(0.01)
    read_for(wall(2))
    assert 0.35 <= len(replies) / 200 <= 0.63, f"{len(replies)} of 200 pings answered"


def test_a_command_round_trip_takes_at_least_twice_the_latency(start_sitl):
    latency_s = 0.25
    s = start_sitl("--link-latency-ms", str(latency_s * 1e3), "--no-camera")
    assert s.heartbeat(sim_timeout_s=10) is not None
    for _ in range(3):
        s.drain()
        sent = time.monotonic()
        s.mav.mav.command_long_send(1, 1, M.MAV_CMD_REQUEST_MESSAGE, 0, 242, 0, 0, 0, 0, 0, 0)
        ack = s.recv("COMMAND_ACK", 8.0, lambda m: m.command == M.MAV_CMD_REQUEST_MESSAGE)
        round_trip_s = time.monotonic() - sent
        assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED
        assert 2 * latency_s <= round_trip_s <= 2 * latency_s + 0.5, round_trip_s


class FrameLog:
    """Every complete camera frame received while the test runs, in a thread."""

    def __init__(self, instance):
        self.sock = receiver(instance)
        self.frames = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        r = Reassembler()
        while not self._stop.is_set():
            try:
                frame = r.push(self.sock.recv(65536))
            except socket.timeout:
                continue
            if frame is not None:
                self.frames.append(frame)

    def stop(self):
        self._stop.set()
        self._thread.join(timeout=2)
        self.sock.close()


def fly_one_episode(s):
    """Take off to 4 m (the UGV starts at 3.5 m), land beside it, and let `sitl --once` exit."""
    s.take_off_to(4.0)
    assert s.command(M.MAV_CMD_NAV_LAND).result == M.MAV_RESULT_ACCEPTED
    assert s.proc.wait(timeout=wall(40)) == 0
    time.sleep(0.3)
    [event] = s.events
    return event


def camera_totals(s):
    [line] = s.log_lines("camera stream ends")
    return {k: int(v) for k, v in re.findall(r"(\w+)=(\d+)", line)}


def test_dropped_camera_frames_are_sequence_gaps_and_are_counted(start_sitl):
    s = start_sitl("--once", "--camera-drop", "0.3", "--seed", "5", *SMALL_CAMERA)
    frames = FrameLog(s.instance)
    try:
        event = fly_one_episode(s)
    finally:
        frames.stop()
    totals = camera_totals(s)
    received = [f["seq"] for f in frames.frames]
    assert len(received) == len(set(received)), "a fresh frame arrived twice"
    assert totals["frames"] > 300
    assert 0.2 <= totals["dropped"] / totals["frames"] <= 0.4, totals
    assert totals["frames"] - len(received) == totals["dropped"], "every gap is a counted drop"
    camera = event["faults"]["camera"]
    assert 0 < camera["dropped"] <= totals["dropped"] and camera["frames"] <= totals["frames"]
    assert camera["frozen"] == 0 and camera["not_sent"] == 0
    assert event["faults"]["onboard"]["dropped_in"] == event["faults"]["onboard"]["dropped_out"] == 0


def test_a_frozen_camera_resends_its_last_frame_with_the_same_sequence_and_timestamp(start_sitl):
    freeze_s = 1.0
    s = start_sitl("--once", "--camera-freeze-s", str(freeze_s), "--camera-freeze-after-s", "0.5",
                   *SMALL_CAMERA)
    frames = FrameLog(s.instance)
    try:
        event = fly_one_episode(s)
    finally:
        frames.stop()
    by_seq = {}
    for f in frames.frames:
        by_seq.setdefault(f["seq"], []).append(f)
    repeated = {seq: fs for seq, fs in by_seq.items() if len(fs) > 1}
    assert len(repeated) == 1, f"one frozen frame, not {sorted(repeated)}"
    [(seq, copies)] = repeated.items()
    assert all((c["ts_us"], c["pixels"]) == (copies[0]["ts_us"], copies[0]["pixels"]) for c in copies)
    # 30 frames per simulated second: the frame itself, then a resend at each due time.
    assert abs((len(copies) - 1) - freeze_s * 30) <= 1, len(copies)
    fresh = sorted(by_seq)
    assert fresh == list(range(fresh[0], fresh[-1] + 1)), "numbering goes on after the freeze"
    after = by_seq[seq + 1][0]["ts_us"] - copies[0]["ts_us"]
    assert after >= freeze_s * 1e6, "the next fresh frame is from after the freeze"
    assert event["faults"]["camera"]["frozen"] == len(copies) - 1 == camera_totals(s)["frozen"]
