"""End-to-end: who the companion listens to. With a signing key it signs everything and drops
unsigned, wrongly signed and replayed frames; it believes only the autopilot it locked onto,
hears the configured ground stations (--gcs, default 255) without acting on them, and drops and
counts everyone else. pymavlink plays the strangers, over real UDP at the companion's port.

Each flight hovers (the hover policy) at 3.5 m, where the UGV starts (so sitl judges an episode
and `--once` exits), until --max-flight-s ends it with Land: a known end (`flight_timeout`) that
a believed fake ON_GROUND (`landed`) or a fake mode (`yielded`) would change."""

import re
import socket
import subprocess
import threading
import time

import pytest
from pymavlink import mavutil

from conftest import M, _instances, wall
from test_companion import hover_policy, random_policy, start_companion  # noqa: F401
from test_policy import assert_one_error_line
from test_signing import KEY, WRONG_KEY, encoder, key_file

FLIGHT_S = "4"
ARDUPILOT_GUIDED = 4


def hover_flight(start_sitl, start_companion, tmp_path, policy, sitl_args=(), companion_args=()):
    s = start_sitl("--once", "--scenario", "a", *sitl_args, connect=False)
    c = start_companion(s.instance, tmp_path, policy, "--takeoff-alt-m", "3.5",
                        "--max-flight-s", FLIGHT_S, *companion_args)
    return s, c


class Stranger:
    """Once the companion has locked onto its autopilot, sends `frames()` (a list of packed
    frames) at the companion's MAVLink port, ROUNDS times 0.05 s apart (well before the flight
    ends), and counts what it sent."""

    ROUNDS = 10

    def __init__(self, companion, port, frames):
        self.companion = companion
        self.out = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}")
        self.frames = frames
        self.sent = 0
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        deadline = time.monotonic() + 60
        while "locked onto the PX4 autopilot" not in self.companion.stderr():
            if time.monotonic() > deadline or self.companion.proc.poll() is not None:
                return
            time.sleep(0.05)
        for _ in range(self.ROUNDS):
            for f in self.frames():
                self.out.write(f)
                self.sent += 1
            time.sleep(0.05)

    def wait(self):
        self._thread.join(timeout=65)
        self.out.close()
        return self.sent


def sitl_signing_totals(sitl, link="onboard"):
    [line] = [line for line in sitl.log_lines("signing totals") if f'link="{link}"' in line]
    return {k: int(v) for k, v in re.findall(r"(\w+)=(\d+)", line)}


def test_a_keyed_companion_flies_a_signing_sitl_and_ignores_unsigned_and_wrongly_signed_commands(
        start_sitl, start_companion, tmp_path, hover_policy):  # noqa: F811
    key = str(key_file(tmp_path))
    s, c = hover_flight(start_sitl, start_companion, tmp_path, hover_policy,
                        sitl_args=("--signing-key", key, "--require-signing"),
                        companion_args=("--signing-key", key))
    unsigned, wrong = encoder(), encoder(WRONG_KEY)
    arm = M.MAV_CMD_COMPONENT_ARM_DISARM
    disarm_companion = lambda mav: mav.command_long_encode(1, 191, arm, 0, 0, 21196, 0, 0, 0, 0, 0).pack(mav)  # noqa: E731
    stranger = Stranger(c, 14540 + s.instance, lambda: [disarm_companion(unsigned), disarm_companion(wrong)])
    sent = stranger.wait()
    rc, summary = c.wait(wall(90))
    assert summary is not None, c.stderr()[-3000:]
    assert summary["outcome"] == "flight_timeout", (summary, c.stderr()[-3000:])
    assert s.proc.wait(timeout=wall(30)) == 0
    signing = summary["link"]["signing"]
    assert signing["accepted"] > 500, "the autopilot's signed telemetry"
    # Every unsigned and wrongly signed frame was the stranger's (half each), none of sitl's.
    assert sent == 2 * Stranger.ROUNDS
    assert signing["unsigned_rejected"] + signing["bad_signature"] == sent, (signing, sent)
    assert signing["unsigned_rejected"] == signing["bad_signature"] == sent // 2
    assert signing["replayed"] == 0
    # sitl accepted the companion's signed frames (the 4 s of OFFBOARD alone are 40 setpoints,
    # besides its heartbeats and commands) and rejected none.
    totals = sitl_signing_totals(s)
    assert totals["accepted"] > 30 and totals["unsigned_rejected"] + totals["bad_signature"] + totals["replayed"] == 0, totals
    assert "frame rejected by signing" in c.stderr()


def test_a_companion_with_another_key_hears_no_autopilot_says_so_and_sends_nothing(start_sitl, start_companion, tmp_path,
                                                                     hover_policy):  # noqa: F811
    config = tmp_path / "flight.toml"
    config.write_text("heartbeat_wait_s = 3.0\n")
    s, c = hover_flight(start_sitl, start_companion, tmp_path, hover_policy,
                        sitl_args=("--signing-key", str(key_file(tmp_path)), "--require-signing"),
                        companion_args=("--signing-passphrase", "not the key", "--config", str(config)))
    rc, summary = c.wait(wall(30))
    assert rc != 0 and summary is None, "no flight, no summary"
    log = c.stderr()
    assert "no PX4 autopilot heartbeat" in log and "frame rejected by signing" in log, log[-3000:]
    # It never locked onto sitl, so it sent sitl nothing (as MAVSDK, silent until its autopilot
    # is heard): sitl's onboard link has no partner.
    assert not [line for line in s.log_lines("partner locked") if 'link="onboard"' in line]


def test_a_bad_signing_key_file_is_one_error_line(start_companion, tmp_path, hover_policy):  # noqa: F811
    bad = tmp_path / "bad.key"
    bad.write_text("00" * 31 + "\n")
    c = start_companion(0, tmp_path, hover_policy, "--signing-key", str(bad), env={"RUST_LOG": "off"})
    rc, summary = c.wait(30)
    assert summary is None
    assert_one_error_line(subprocess.CompletedProcess([], rc, "", c.stderr()), "signing key file", "64 hex digits")


def stranger_frames(mav):
    """What another system (42) sends: a heartbeat of another autopilot in another mode, a
    position far away, ON_GROUND, and a disarm command at the companion."""
    return [
        mav.heartbeat_encode(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_ARDUPILOTMEGA, 129, ARDUPILOT_GUIDED,
                             M.MAV_STATE_ACTIVE).pack(mav),
        mav.local_position_ned_encode(0, 500.0, 500.0, 50.0, 0, 0, 0).pack(mav),
        mav.extended_sys_state_encode(M.MAV_VTOL_STATE_UNDEFINED, M.MAV_LANDED_STATE_ON_GROUND).pack(mav),
        mav.command_long_encode(1, 191, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 21196, 0, 0, 0, 0, 0).pack(mav),
    ]


def test_strangers_and_spoofers_do_not_change_what_the_companion_does_and_are_counted(start_sitl, start_companion, tmp_path,
                                                                       hover_policy):  # noqa: F811
    stranger_mav = mavutil.mavlink.MAVLink(None, srcSystem=42, srcComponent=1)
    gcs_mav = mavutil.mavlink.MAVLink(None, srcSystem=250, srcComponent=190)
    s, c = hover_flight(start_sitl, start_companion, tmp_path, hover_policy, companion_args=("--gcs", "250"))
    port = 14540 + s.instance
    stranger = Stranger(c, port, lambda: stranger_frames(stranger_mav))
    # The autopilot's own ids (1/1) from another address: a spoof, not the autopilot.
    spoof_mav = mavutil.mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    spoofer = Stranger(c, port, lambda: stranger_frames(spoof_mav))
    # The configured ground station says ON_GROUND too, and commands the companion: heard, not believed.
    gcs = Stranger(c, port, lambda: stranger_frames(gcs_mav)[2:])
    rc, summary = c.wait(wall(90))
    sent, gcs_sent = stranger.wait() + spoofer.wait(), gcs.wait()
    assert summary is not None, c.stderr()[-3000:]
    assert summary["outcome"] == "flight_timeout", (summary, c.stderr()[-3000:])
    assert summary["armed"] is True, "nobody disarmed it (sitl disarms after the Land it is handed to)"
    link = summary["link"]
    assert sent == 2 * 4 * Stranger.ROUNDS and link["dropped_foreign"] == sent, (link, sent)
    assert link["from_ground_stations"] == gcs_sent and link["ground_station_commands"] == gcs_sent // 2, link
    assert link["signing"] is None
    log = c.stderr()
    assert "message from another system or component dropped" in log
    # Rate-limited: the 1st, 2nd, 4th... drop at info level, not one line per message.
    assert log.count("message from another system or component dropped") <= sent.bit_length() + 1
    assert s.proc.wait(timeout=wall(30)) == 0
    assert len(s.events) == 1, "sitl judged the episode the companion handed over to Land"


def test_pymavlink_as_the_autopilot_verifies_every_frame_the_keyed_companion_signs(start_companion, tmp_path,
                                                                                    hover_policy):  # noqa: F811
    """An independent implementation checks the companion's signatures: pymavlink plays the PX4
    autopilot with the same key, its signed heartbeats lock the companion on, and every frame the
    companion sends back must pass pymavlink's signature check (none unsigned, none bad)."""
    instance = next(_instances)
    c = start_companion(instance, tmp_path, hover_policy, "--signing-key", str(key_file(tmp_path)),
                        env={"RUST_LOG": "info"})
    px4 = mavutil.mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    px4.signing.secret_key = KEY
    px4.signing.sign_outgoing = True
    px4.signing.link_id = 1
    px4.signing.timestamp = int((time.time() - 1420070400) * 1e5)
    px4.robust_parsing = True
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(0.1)
    verified, errors = [], []
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline and len(verified) < 3:
        heartbeat = px4.heartbeat_encode(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, 29, 0x0304_0000,
                                         M.MAV_STATE_STANDBY)
        sock.sendto(heartbeat.pack(px4), ("127.0.0.1", 14540 + instance))
        try:
            data = sock.recv(4096)
        except socket.timeout:
            continue
        try:
            for m in px4.parse_buffer(data) or []:
                if m.get_type() != "BAD_DATA":
                    verified.append(m.get_type())
        except Exception as e:  # pymavlink raises on a frame whose signature fails
            errors.append(str(e))
    sock.close()
    c.close()
    assert verified and "HEARTBEAT" in verified, (verified, errors, c.stderr()[-2000:])
    assert not errors, errors
    assert px4.signing.goodsig_count >= len(verified)
    assert px4.signing.badsig_count == 0 and px4.signing.reject_count == 0
