"""End-to-end: hostile input while the companion flies the shipped policy's landing with sitl.
From takeoff until the companion exits, a seeded sender floods every port of both programs:
random bytes, and valid MAVLink that is hostile: commands, setpoints and mode changes for
another system or component, absurd parameter values (NaN, infinite, out of range) for sitl,
and for the companion a stranger's and a spoofer's (the autopilot's ids from another address)
heartbeats in other modes, ON_GROUND, far-away positions and disarm commands; the companion's
camera port gets random bytes and broken LVSF headers. The flight must be unaffected or fail
safe: both programs survive and report, the offboard stream never lapses, nothing believed."""

import os
import random
import socket
import struct
import threading
import time

import pytest
from pymavlink import mavutil

from conftest import M, wall
from test_companion import landing_policy, start_companion  # noqa: F401

# What the companion's own supervisor ends a flight with; anything else (yielded to a fake mode,
# landed_not_disarmed after a fake ON_GROUND, link_lost, bad_action) would mean hostile input
# changed what it did.
SUPERVISOR_OUTCOMES = {"landed", "marker_lost", "marker_not_found", "altitude_limit", "distance_limit",
                       "flight_timeout"}
POSCTL_ARMED = (209, 3 << 16)  # base_mode, custom_mode
NAN, INF = float("nan"), float("inf")


def hostile_to_sitl(mav, rng):
    """Valid frames for sitl that must change nothing: other targets, absurd parameters."""
    other_system, other_component = rng.choice([(2, 1), (7, 1), (1, 99)])
    return [
        mav.command_long_encode(other_system, other_component, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 21196,
                                0, 0, 0, 0, 0).pack(mav),
        mav.command_long_encode(other_system, other_component, M.MAV_CMD_NAV_LAND, 0, 0, 0, 0, 0, 0, 0, 0).pack(mav),
        mav.set_position_target_local_ned_encode(0, other_system, other_component, M.MAV_FRAME_LOCAL_NED, 3527,
                                                 0, 0, 0, rng.choice([NAN, 1e30, -50.0]), 40.0, -30.0,
                                                 0, 0, 0, 0, 0).pack(mav),
        # SET_MODE names no component: only another system is another target.
        mav.set_mode_encode(rng.choice([2, 7]), 1, 6 << 16).pack(mav),
        mav.param_set_encode(1, 1, b"MPC_XY_VEL_MAX", rng.choice([NAN, INF, 1e30, -5.0, 21.0]),
                             M.MAV_PARAM_TYPE_REAL32).pack(mav),
        mav.param_set_encode(1, 1, b"MPC_Z_VEL_MAX_DN", rng.choice([NAN, -INF, 1e9]),
                             M.MAV_PARAM_TYPE_REAL32).pack(mav),
        mav.heartbeat_encode(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0).pack(mav),
    ]


def hostile_to_companion(mav, rng):
    """Valid frames for the companion that must not be believed (from a stranger or a spoofer)."""
    return [
        mav.heartbeat_encode(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, *POSCTL_ARMED, M.MAV_STATE_ACTIVE).pack(mav),
        mav.extended_sys_state_encode(M.MAV_VTOL_STATE_UNDEFINED, M.MAV_LANDED_STATE_ON_GROUND).pack(mav),
        mav.local_position_ned_encode(rng.randrange(1 << 31), rng.choice([NAN, 1e30, 500.0]), 500.0, -90.0,
                                      NAN, 0, 0).pack(mav),
        mav.distance_sensor_encode(0, 10, 1500, 0, 0, 0, 0, 0).pack(mav),
        mav.command_long_encode(1, 191, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 21196, 0, 0, 0, 0, 0).pack(mav),
    ]


class Flood:
    """Sends, every 5 ms until stopped, to each target: random datagrams and the hostile frames.
    Starts once `ready()` holds (the companion is taking off: sitl's onboard link is locked
    onto it, so the flood cannot take its place)."""

    def __init__(self, instance, ready, seed):
        self.rng = random.Random(seed)
        self.instance = instance
        self.ready = ready
        self.sent = {"companion": 0, "camera": 0, "sitl": 0}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _random_bytes(self):
        return bytes(self.rng.randrange(256) for _ in range(self.rng.randrange(1, 300)))

    def _run(self):
        while not self.ready():
            if self._stop.wait(0.05):
                return
        i = self.instance
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        stranger = mavutil.mavlink.MAVLink(None, srcSystem=42, srcComponent=1)
        spoofer = mavutil.mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        gcs = mavutil.mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        targets = {"companion": [("127.0.0.1", 14540 + i)], "camera": [("127.0.0.1", 5600 + i)],
                   "sitl": [("127.0.0.1", 14580 + i), ("127.0.0.1", 18570 + i)]}

        def send(kind, data):
            for addr in targets[kind]:
                try:
                    sock.sendto(data, addr)
                    self.sent[kind] += 1
                except OSError:
                    pass  # ICMP unreachable after a program exited

        while not self._stop.is_set():
            send("companion", self._random_bytes())
            for f in hostile_to_companion(self.rng.choice([stranger, spoofer]), self.rng):
                send("companion", f)
            lvsf = b"LVSF" + struct.pack("<BBHH", 1, 1, 640, 480) + self._random_bytes()
            send("camera", self.rng.choice([lvsf, self._random_bytes()]))
            send("sitl", self._random_bytes())
            for f in self.rng.sample(hostile_to_sitl(self.rng.choice([stranger, gcs]), self.rng), 3):
                send("sitl", f)
            time.sleep(0.005)
        sock.close()

    def stop(self):
        self._stop.set()
        self._thread.join(timeout=5)
        return self.sent


def test_hostile_input_while_flying_changes_nothing_or_fails_safe_and_both_programs_report(
        start_sitl, start_companion, tmp_path):  # noqa: F811
    s = start_sitl("--once", "--scenario", "a", "--seed", "0", connect=False)
    c = start_companion(s.instance, tmp_path, landing_policy())
    flood = Flood(s.instance, lambda: "to=Takeoff" in c.stderr(), seed=6)
    try:
        rc, summary = c.wait(wall(150))
    finally:
        sent = flood.stop()
    log = c.stderr()
    assert summary is not None, (rc, log[-3000:])
    assert min(sent.values()) > 300, f"the flood ran through the flight: {sent}"
    assert summary["outcome"] in SUPERVISOR_OUTCOMES, (summary, log[-3000:])
    link = summary["link"]
    assert link["dropped_foreign"] > 300 and link["malformed"] > 100, link
    assert link["from_ground_stations"] == 0, "the flood's 255 only spoke to sitl"
    assert s.proc.wait(timeout=wall(40)) == 0, "sitl survived, judged the episode and exited (--once)"
    [event] = s.events
    assert event["reason"] not in ("loss_of_control", "left_arena"), event
    if summary["outcome"] == "landed":
        assert event["reason"].startswith("landed_"), ("the touchdown the companion saw was real", event)
    sitl_log = "\n".join(s.log_lines(""))
    assert "offboard signal lost" not in sitl_log, "the setpoint stream never lapsed"
    assert "panicked" not in sitl_log and "panicked" not in log
    # Nothing the flood sent to sitl was acted on: no mode change but the companion's and the
    # failsafe's, and every absurd parameter refused.
    modes = [line.split("text=Mode: ")[1] for line in s.log_lines("text=Mode: ")]
    assert set(modes) <= {"AUTO.TAKEOFF", "AUTO.LOITER", "OFFBOARD", "AUTO.LAND"}, modes
