"""Shared fixtures for the end-to-end tests: start the real `sitl` binary on its own PX4 SITL
instance (so tests never share ports), talk to it with pymavlink over real UDP, and stop it.

Time: `sitl` runs faster than real time (SPEED; the landing tests in REAL_TIME); every timeout
below is in simulated seconds and converted to wall time with `wall()`.
"""

import itertools
import json
import os
import re
import subprocess
import threading
import time
from pathlib import Path

import pytest

os.environ.setdefault("MAVLINK20", "1")  # speak and parse MAVLink 2, as MAVSDK and MAVProxy do
from pymavlink import mavutil  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
SITL_BIN = os.environ.get("SITL_BIN", str(ROOT / "target" / "debug" / "sitl"))
COMPANION_BIN = os.environ.get("COMPANION_BIN", str(ROOT / "target" / "debug" / "companion"))
SPEED = 4.0
# The companion runs on the wall clock, so at SPEED its time per frame weighs four times as much
# in simulated time as on the vehicle (a debug build's 3 ms is 12 ms). The tests that judge how
# well a policy lands fly sitl in real time.
REAL_TIME = 1.0
# Each test takes a fresh PX4 SITL instance (its own ports); concurrent pytest runs start in
# different blocks of 40 so they rarely collide.
_instances = itertools.count(1 + (os.getpid() % 8) * 40)

M = mavutil.mavlink
PX4_MAIN_AUTO, PX4_MAIN_OFFBOARD = 4, 6
SUB_TAKEOFF, SUB_LOITER, SUB_RTL, SUB_LAND = 2, 3, 5, 6
HOLD = (PX4_MAIN_AUTO << 16) | (SUB_LOITER << 24)
TAKEOFF = (PX4_MAIN_AUTO << 16) | (SUB_TAKEOFF << 24)
RTL = (PX4_MAIN_AUTO << 16) | (SUB_RTL << 24)
LAND = (PX4_MAIN_AUTO << 16) | (SUB_LAND << 24)
OFFBOARD = PX4_MAIN_OFFBOARD << 16
VELOCITY_ONLY = 3527  # type_mask: use vx, vy, vz; ignore position, acceleration, yaw, yaw rate


# Scenario a's fields (sitl/src/world/scenario.rs), for tests that need a scenario file of it
# with some fields changed: `scenario_toml(name, time_limit_s=120.0)`.
SCENARIO_A = {
    "ugv_speed_m_s": [0.6, 0.6], "ugv_speed_limits_m_s": [0.2, 1.0], "ugv_accel_m_s2": [0.0, 0.0],
    "ugv_accel_period_s": [5.0, 5.0], "ugv_turn_rate_rad_s": [0.0, 0.0], "ugv_start_north_m": [1.5, 1.5],
    "ugv_start_east_m": [0.0, 0.0], "ugv_start_heading_rad": [0.0, 0.0], "wind_max_speed_m_s": [0.0, 0.0],
    "wind_max_burst_s": 2.0, "wind_gust_force": False, "ugv_start_altitude_m": 3.5, "time_limit_s": 30.0,
    "arena_radius_m": 100.0, "ceiling_m": 15.0, "success_radius_m": 0.8,
}


def scenario_toml(name, **fields):
    """A scenario file's text: scenario a with `fields` changed."""
    def value(v):
        return str(v).lower() if isinstance(v, bool) else str(v)
    return "".join(f'{key} = {value(v)}\n' for key, v in {"name": f'"{name}"', **SCENARIO_A, **fields}.items())


def with_metadata(src, dst, **entries):
    """A copy of policy file `src` at `dst` with these `metadata_props` set (dots as `__`)."""
    import onnx  # only the tests that edit policy files need it

    model = onnx.load(str(src))
    props = {p.key: p for p in model.metadata_props}
    for key, value in entries.items():
        key = key.replace("__", ".")
        if key in props:
            props[key].value = value
        else:
            entry = model.metadata_props.add()
            entry.key, entry.value = key, value
    onnx.save(model, str(dst))
    return dst


def wall(sim_s, speed=SPEED):
    """Wall seconds for `sim_s` simulated seconds at `speed`, with slack for a loaded machine."""
    return sim_s / speed * 1.5 + 1.0


class Sitl:
    """A running `sitl` and a pymavlink connection on its onboard link."""

    def __init__(self, instance, args, log_path, connect=True, signing_key=None, speed=SPEED):
        self.instance = instance
        self.log_path = log_path
        self.events = []
        self._log = open(log_path, "w")
        cmd = [SITL_BIN, "--instance", str(instance), "--speed", str(speed), *args]
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=self._log, text=True)
        threading.Thread(target=self._read_events, daemon=True).start()
        self.mav = None
        self.setpoint = None
        self._streaming = threading.Event()
        self._stop = threading.Event()
        self._streamer = threading.Thread(target=self._stream, daemon=True)
        if connect:
            try:
                self.mav = mavutil.mavlink_connection(
                    f"udpin:127.0.0.1:{14540 + instance}", source_system=255, source_component=190
                )
            except OSError:
                self.close()  # never leave the sitl process behind
                raise
            if signing_key is not None:
                # Sign everything sent; accept only correctly signed frames (refuse unsigned).
                self.mav.setup_signing(signing_key, sign_outgoing=True,
                                       allow_unsigned_callback=lambda _mav, _msg_id: False)
            self._streamer.start()

    def _read_events(self):
        for line in self.proc.stdout:
            self.events.append(json.loads(line))

    # --- receiving -----------------------------------------------------------------------
    def recv(self, types, sim_timeout_s=5.0, condition=None):
        """The next message of `types` (a name or list) satisfying `condition`, or None."""
        deadline = time.monotonic() + wall(sim_timeout_s)
        while time.monotonic() < deadline:
            m = self.mav.recv_match(type=types, blocking=True, timeout=0.1)
            if m is not None and m.get_srcSystem() == 1 and (condition is None or condition(m)):
                return m
        return None

    def drain(self):
        """Drop what is queued, so the next message read is current (the socket buffers ~1 s)."""
        while self.mav.recv_match(blocking=False) is not None:
            pass

    def latest(self, types, sim_timeout_s=2.0):
        """A message of `types` sent after this call."""
        self.drain()
        return self.recv(types, sim_timeout_s)

    def heartbeat(self, sim_timeout_s=3.0, condition=None):
        return self.recv("HEARTBEAT", sim_timeout_s, condition)

    def wait_mode(self, custom_mode, sim_timeout_s=5.0):
        return self.heartbeat(sim_timeout_s, lambda m: m.custom_mode == custom_mode)

    def wait_armed(self, armed, sim_timeout_s=5.0):
        return self.heartbeat(sim_timeout_s, lambda m: bool(m.base_mode & 128) == armed)

    def local_position(self, condition=None, sim_timeout_s=5.0):
        return self.recv("LOCAL_POSITION_NED", sim_timeout_s, condition)

    # --- sending -------------------------------------------------------------------------
    def command(self, command, *params, target_system=1, sim_timeout_s=3.0):
        """COMMAND_LONG; returns the COMMAND_ACK for it, or None. Drains first: a socket buffer
        left full of telemetry (~1 s of it at SPEED) would make the kernel drop the ACK."""
        self.drain()
        p = list(params) + [0.0] * (7 - len(params))
        self.mav.mav.command_long_send(target_system, 1, command, 0, *p)
        return self.recv("COMMAND_ACK", sim_timeout_s, lambda m: m.command == command)

    def set_mode(self, custom_mode):
        main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
        return self.command(M.MAV_CMD_DO_SET_MODE, 1, main, sub)

    def arm(self, force=False):
        return self.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, 21196 if force else 0)

    def takeoff(self, altitude_m):
        home = self.recv("HOME_POSITION", 5.0)
        assert home is not None, "no HOME_POSITION"
        return self.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, float("nan"), float("nan"), float("nan"),
                            home.altitude / 1000.0 + altitude_m)

    def send_velocity(self, vx, vy, vz, frame=M.MAV_FRAME_LOCAL_NED, type_mask=VELOCITY_ONLY, yaw=0.0,
                      target_system=1):
        self.mav.mav.set_position_target_local_ned_send(
            0, target_system, 1, frame, type_mask, 0, 0, 0, vx, vy, vz, 0, 0, 0, yaw, 0)

    def stream_velocity(self, vx, vy, vz):
        """Stream a velocity setpoint at 20 Hz wall time (PX4 wants > 2 Hz) until stopped."""
        self.setpoint = (vx, vy, vz)
        self._streaming.set()

    def stop_streaming(self):
        self._streaming.clear()

    def _stream(self):
        """Like a real client: a 1 Hz HEARTBEAT (this also locks sitl's partner onto us), and the
        setpoint stream while one is set."""
        last_heartbeat = 0.0
        while not self._stop.is_set():
            if time.monotonic() - last_heartbeat >= 1.0:
                self.mav.mav.heartbeat_send(M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
                last_heartbeat = time.monotonic()
            if self._streaming.is_set() and self.setpoint is not None:
                self.send_velocity(*self.setpoint)
            time.sleep(0.05)

    def take_off_to(self, altitude_m):
        """Arm, take off to `altitude_m` above home, and wait for Hold at that altitude."""
        assert self.heartbeat() is not None
        ack = self.takeoff(altitude_m)
        assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED
        ack = self.arm()
        assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED, ack
        assert self.wait_mode(HOLD, sim_timeout_s=altitude_m / 1.5 + 10) is not None, "takeoff did not finish"
        p = self.local_position(lambda m: abs(-m.z - altitude_m) < 0.15, sim_timeout_s=10)
        assert p is not None, "did not settle at the takeoff altitude"
        return p

    def log_lines(self, containing):
        """The lines of sitl's log (stderr) that contain `containing`, colour codes removed."""
        self._log.flush()
        text = re.sub(r"\x1b\[[0-9;]*m", "", Path(self.log_path).read_text())
        return [line for line in text.splitlines() if containing in line]

    def wait_event(self, sim_timeout_s):
        deadline = time.monotonic() + wall(sim_timeout_s)
        while time.monotonic() < deadline and not self.events:
            time.sleep(0.05)
        return self.events[0] if self.events else None

    def close(self):
        self._stop.set()
        if self._streamer.is_alive():
            self._streamer.join(timeout=1)
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
        if self.mav is not None:
            self.mav.close()
        self._log.close()


@pytest.fixture
def start_sitl(tmp_path):
    """Factory: start_sitl(*args) -> Sitl on a fresh instance; all are stopped at teardown."""
    started = []

    def start(*args, connect=True, signing_key=None, speed=SPEED):
        instance = next(_instances)
        s = Sitl(instance, list(args), tmp_path / f"sitl-{instance}.log", connect, signing_key, speed)
        started.append(s)
        return s

    yield start
    for s in started:
        s.close()


@pytest.fixture
def sitl(start_sitl):
    """A `sitl` in scenario a, seed 0."""
    return start_sitl("--scenario", "a", "--seed", "0")
