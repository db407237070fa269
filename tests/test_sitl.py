"""End-to-end: `sitl` must look like PX4 SITL to a real MAVLink client (pymavlink over UDP).
The facts checked are PX4 SITL's behaviour as docs/sitl.md describes it."""

import math
import socket
import struct
import subprocess
import time

from pymavlink import mavutil

from conftest import HOLD, LAND, M, OFFBOARD, RTL, SITL_BIN, scenario_toml, wall

# MAV_PARAM_ERROR (pymavlink 2.4.50 has the PARAM_ERROR message but not this enum's names).
MAV_PARAM_ERROR_DOES_NOT_EXIST, MAV_PARAM_ERROR_VALUE_OUT_OF_RANGE, MAV_PARAM_ERROR_TYPE_MISMATCH = 1, 2, 7


def test_heartbeat_is_px4s_on_the_onboard_link(sitl):
    hb = sitl.heartbeat()
    assert hb is not None, "no unsolicited HEARTBEAT on 14540+i"
    assert (hb.get_srcSystem(), hb.get_srcComponent()) == (1, 1)
    assert hb.type == M.MAV_TYPE_QUADROTOR
    assert hb.autopilot == M.MAV_AUTOPILOT_PX4
    assert hb.base_mode == 29, "Hold, disarmed"
    assert hb.custom_mode == HOLD, "boots in AUTO.LOITER"
    assert hb.system_status == M.MAV_STATE_STANDBY
    assert hb.mavlink_version == 3
    assert hb.get_msgbuf()[0] == 0xFD, "PX4 sends MAVLink 2"


def test_telemetry_streams_px4s_messages(sitl):
    assert sitl.heartbeat() is not None
    seen = {}
    deadline = time.monotonic() + wall(2.5)
    while time.monotonic() < deadline:
        m = sitl.mav.recv_match(blocking=True, timeout=0.1)
        if m is not None:
            seen[m.get_type()] = seen.get(m.get_type(), 0) + 1
    for name in ["HEARTBEAT", "SYS_STATUS", "ATTITUDE", "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED",
                 "GLOBAL_POSITION_INT", "ALTITUDE", "DISTANCE_SENSOR", "EXTENDED_SYS_STATE",
                 "HOME_POSITION", "BATTERY_STATUS", "SYSTEM_TIME", "TIMESYNC"]:
        assert name in seen, f"{name} not streamed; saw {sorted(seen)}"
    # 100 Hz attitude vs 30 Hz local position, in simulated time.
    assert seen["ATTITUDE"] > 2.5 * seen["LOCAL_POSITION_NED"]
    status = sitl.recv("SYS_STATUS")
    gyro_accel_mag_gps = 1 | 2 | 4 | 32
    assert status.onboard_control_sensors_health & gyro_accel_mag_gps == gyro_accel_mag_gps
    assert status.onboard_control_sensors_health & M.MAV_SYS_STATUS_PREARM_CHECK, "can arm in Hold"
    landed = sitl.recv("EXTENDED_SYS_STATE")
    assert landed.landed_state == M.MAV_LANDED_STATE_ON_GROUND
    gpos = sitl.recv("GLOBAL_POSITION_INT")
    assert abs(gpos.lat / 1e7 - 47.397742) < 1e-4 and abs(gpos.lon / 1e7 - 8.545594) < 1e-4


def test_timesync_ping_and_requested_messages(sitl):
    assert sitl.heartbeat() is not None
    sitl.mav.mav.timesync_send(0, 123456789)
    ts = sitl.recv("TIMESYNC", condition=lambda m: m.tc1 != 0)
    assert ts is not None and ts.ts1 == 123456789
    sitl.mav.mav.ping_send(42, 7, 0, 0)
    ping = sitl.recv("PING")
    assert ping is not None and (ping.seq, ping.time_usec, ping.target_system) == (7, 42, 255)

    def request(command, *params, expect):
        """PX4 sends the requested message, then the ACK."""
        sitl.mav.mav.command_long_send(1, 1, command, 0, *params, *[0] * (7 - len(params)))
        got = sitl.recv(expect)
        ack = sitl.recv("COMMAND_ACK", condition=lambda m: m.command == command)
        return got, ack

    for msg_id, name in [(148, "AUTOPILOT_VERSION"), (242, "HOME_POSITION")]:
        got, ack = request(M.MAV_CMD_REQUEST_MESSAGE, msg_id, expect=name)
        assert got is not None, name
        assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED, name
    # PROTOCOL_VERSION (300) is served, but pymavlink 2.4.50 no longer decodes it: check the ACK.
    assert sitl.command(M.MAV_CMD_REQUEST_MESSAGE, 300).result == M.MAV_RESULT_ACCEPTED
    version, ack = request(M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1, expect="AUTOPILOT_VERSION")
    assert version.capabilities & 0xE8FF == 0xE8FF and ack.result == M.MAV_RESULT_ACCEPTED
    assert sitl.command(M.MAV_CMD_REQUEST_MESSAGE, 9999).result == M.MAV_RESULT_DENIED


def test_set_message_interval(sitl):
    assert sitl.heartbeat() is not None
    ack = sitl.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, 30, -1)  # ATTITUDE off
    assert ack.result == M.MAV_RESULT_ACCEPTED
    sitl.recv("HEARTBEAT")
    assert sitl.recv("ATTITUDE", sim_timeout_s=1.0) is None, "ATTITUDE still streamed after disabling"
    assert sitl.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, 30, 0).result == M.MAV_RESULT_ACCEPTED
    assert sitl.recv("ATTITUDE", sim_timeout_s=1.0) is not None, "default rate not restored"
    assert sitl.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 100000).result == M.MAV_RESULT_FAILED


def test_refusals_with_px4_result_codes(sitl):
    assert sitl.heartbeat() is not None
    # Arming is denied in Land, with a STATUSTEXT.
    assert sitl.set_mode(LAND).result == M.MAV_RESULT_ACCEPTED, "disarmed: every mode change accepted"
    assert sitl.arm().result == M.MAV_RESULT_TEMPORARILY_REJECTED
    text = sitl.recv("STATUSTEXT", condition=lambda m: m.text.startswith("Arming denied"))
    assert text is not None and text.severity == M.MAV_SEVERITY_CRITICAL
    # Offboard without a setpoint stream: disarmed the switch is accepted, arming is not.
    assert sitl.set_mode(OFFBOARD).result == M.MAV_RESULT_ACCEPTED
    assert sitl.arm().result == M.MAV_RESULT_TEMPORARILY_REJECTED
    assert sitl.set_mode(HOLD).result == M.MAV_RESULT_ACCEPTED
    # Armed in Hold (COM_DISARM_PRFLT disarms after 11 s on the ground: be quick).
    assert sitl.arm().result == M.MAV_RESULT_ACCEPTED
    # A command for another system is ignored: no ACK at all, no effect.
    assert sitl.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196, target_system=42, sim_timeout_s=0.5) is None
    assert sitl.latest("HEARTBEAT").base_mode & 128, "a command for system 42 disarmed us"
    # OFFBOARD without signal is TEMPORARILY_REJECTED.
    assert sitl.set_mode(OFFBOARD).result == M.MAV_RESULT_TEMPORARILY_REJECTED
    assert sitl.wait_mode(HOLD) is not None
    # Unknown to this vehicle: UNSUPPORTED. Unflown modes: DENIED.
    assert sitl.command(M.MAV_CMD_DO_SET_SERVO, 1, 1500).result == M.MAV_RESULT_UNSUPPORTED
    assert sitl.command(M.MAV_CMD_DO_SET_MODE, 1, 5, 0).result == M.MAV_RESULT_DENIED  # ACRO


def test_unsupported_frame_is_refused_with_statustext(sitl):
    assert sitl.heartbeat() is not None
    sitl.send_velocity(1, 0, 0, frame=M.MAV_FRAME_LOCAL_OFFSET_NED)
    text = sitl.recv("STATUSTEXT", condition=lambda m: "unsupported" in m.text)
    assert text is not None and text.text == "coordinate frame 7 unsupported"


def test_parameters_list_read_set_and_errors(sitl):
    assert sitl.heartbeat() is not None
    sitl.mav.mav.param_request_list_send(1, 1)
    values = {}
    deadline = time.monotonic() + wall(3)
    while time.monotonic() < deadline:
        m = sitl.recv("PARAM_VALUE", 1.0)
        if m is None:
            break
        values[m.param_id] = m
        if len(values) == m.param_count:
            break
    for name in ["MPC_XY_VEL_MAX", "MPC_Z_VEL_MAX_UP", "MPC_Z_VEL_MAX_DN", "MPC_ACC_HOR", "MIS_TAKEOFF_ALT",
                 "COM_OF_LOSS_T", "COM_OBL_RC_ACT", "NAV_RCL_ACT", "COM_DISARM_LAND", "COM_DISARM_PRFLT"]:
        assert name in values, f"{name} missing from PARAM_REQUEST_LIST"
    assert len(values) == next(iter(values.values())).param_count
    nav = values["NAV_RCL_ACT"]
    assert nav.param_type == M.MAV_PARAM_TYPE_INT32
    assert struct.unpack("<i", struct.pack("<f", nav.param_value))[0] == 2, "INT32 travels bytewise"
    assert values["COM_OF_LOSS_T"].param_value == 1.0

    sitl.mav.mav.param_request_read_send(1, 1, b"MIS_TAKEOFF_ALT", -1)
    m = sitl.recv("PARAM_VALUE", condition=lambda m: m.param_id == "MIS_TAKEOFF_ALT")
    assert m is not None and m.param_value == 2.5
    sitl.mav.mav.param_request_read_send(1, 1, b"NO_SUCH_PARAM", -1)
    err = sitl.recv("PARAM_ERROR")
    assert err is not None and err.error == MAV_PARAM_ERROR_DOES_NOT_EXIST

    sitl.mav.mav.param_set_send(1, 1, b"MPC_XY_VEL_MAX", 2.0, M.MAV_PARAM_TYPE_REAL32)
    m = sitl.recv("PARAM_VALUE", condition=lambda m: m.param_id == "MPC_XY_VEL_MAX")
    assert m is not None and m.param_value == 2.0
    sitl.mav.mav.param_set_send(1, 1, b"MPC_XY_VEL_MAX", 2.0, M.MAV_PARAM_TYPE_INT32)
    err = sitl.recv("PARAM_ERROR")
    assert err is not None and err.error == MAV_PARAM_ERROR_TYPE_MISMATCH
    sitl.mav.mav.param_set_send(1, 1, b"MPC_XY_VEL_MAX", 1000.0, M.MAV_PARAM_TYPE_REAL32)
    err = sitl.recv("PARAM_ERROR")
    assert err is not None and err.error == MAV_PARAM_ERROR_VALUE_OUT_OF_RANGE
    sitl.mav.mav.param_request_read_send(1, 1, b"MPC_XY_VEL_MAX", -1)
    m = sitl.recv("PARAM_VALUE", condition=lambda m: m.param_id == "MPC_XY_VEL_MAX")
    assert m.param_value == 2.0, "a refused set must not change the value"


def test_takeoff_offboard_velocity_failsafe_land_and_auto_disarm(start_sitl, tmp_path):
    """The whole PX4 offboard workflow a companion computer relies on. Scenario a of 120 s: its
    30 s from the UGV's start can end a slow run's return and landing before the touchdown."""
    scenario = tmp_path / "a-120s.toml"
    scenario.write_text(scenario_toml("a-120s", time_limit_s=120.0))
    sitl = start_sitl("--scenario", str(scenario), "--seed", "0")
    start = sitl.take_off_to(3.5)
    # Stream first, then switch: PX4 refuses OFFBOARD without a fresh setpoint stream.
    sitl.stream_velocity(1.0, 0.0, 0.0)
    time.sleep(wall(0.5))
    ack = sitl.set_mode(OFFBOARD)
    assert ack.result == M.MAV_RESULT_ACCEPTED
    assert sitl.wait_mode(OFFBOARD) is not None
    hb = sitl.latest("HEARTBEAT")
    assert hb.base_mode == 145, "OFFBOARD armed"
    # Track 1 m/s north within 0.1 m/s after 4 s.
    time.sleep(wall(4.0) - 1.0)
    p = sitl.latest("LOCAL_POSITION_NED")
    assert abs(p.vx - 1.0) < 0.1 and abs(p.vy) < 0.1 and abs(p.vz) < 0.1, p
    assert p.x > start.x + 2.0
    assert abs(-p.z - 3.5) < 0.3, "altitude held while flying a horizontal velocity"

    # Stop streaming: after COM_OF_LOSS_T (x the speed factor in SITL) the failsafe
    # (NAV_RCL_ACT = Return) engages and says so.
    sitl.stop_streaming()
    text = sitl.recv("STATUSTEXT", sim_timeout_s=6.0, condition=lambda m: m.text.startswith("Failsafe"))
    assert text is not None, "no failsafe after the stream stopped"
    assert sitl.wait_mode(RTL) is not None
    assert sitl.latest("HEARTBEAT").system_status == M.MAV_STATE_CRITICAL

    # Land: LAND is always accepted; landed_state goes LANDING -> ON_GROUND; then auto-disarm.
    assert sitl.command(M.MAV_CMD_NAV_LAND).result == M.MAV_RESULT_ACCEPTED
    assert sitl.wait_mode(LAND) is not None
    state = sitl.recv("EXTENDED_SYS_STATE", condition=lambda m: m.landed_state == M.MAV_LANDED_STATE_LANDING)
    assert state is not None
    disarm = sitl.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0)
    assert disarm.result == M.MAV_RESULT_TEMPORARILY_REJECTED, "normal disarm is denied in the air"
    landed = sitl.recv("EXTENDED_SYS_STATE", sim_timeout_s=15,
                       condition=lambda m: m.landed_state == M.MAV_LANDED_STATE_ON_GROUND)
    assert landed is not None, "never landed"
    assert sitl.wait_armed(False, sim_timeout_s=4.0) is not None, "no auto-disarm after COM_DISARM_LAND"
    # The UGV had started (3.5 m reached); touching the ground is a failed episode.
    event = sitl.wait_event(2.0)
    assert event is not None and event["event"] == "episode_end"
    assert (event["outcome"], event["reason"]) == ("failure", "landed_on_ground")


def test_param_changes_flight_behaviour(start_sitl):
    s = start_sitl("--scenario", "a", "--param", "MIS_TAKEOFF_ALT=3.0")
    assert s.heartbeat() is not None
    s.mav.mav.param_set_send(1, 1, b"MPC_XY_VEL_MAX", 2.0, M.MAV_PARAM_TYPE_REAL32)
    assert s.recv("PARAM_VALUE", condition=lambda m: m.param_id == "MPC_XY_VEL_MAX") is not None
    # NaN altitude: MIS_TAKEOFF_ALT (3.0 m, set on the command line).
    assert s.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, math.nan).result == 0
    assert s.arm().result == M.MAV_RESULT_ACCEPTED
    assert s.wait_mode(HOLD, sim_timeout_s=10) is not None
    assert s.local_position(lambda m: abs(-m.z - 3.0) < 0.15, sim_timeout_s=5) is not None
    s.stream_velocity(6.0, 0.0, 0.0)
    time.sleep(wall(0.5))
    assert s.set_mode(OFFBOARD).result == M.MAV_RESULT_ACCEPTED
    time.sleep(wall(5.0) - 1.0)
    s.drain()
    speeds = [math.hypot(p.vx, p.vy) for p in (s.local_position() for _ in range(10))]
    assert max(speeds) < 2.15, f"MPC_XY_VEL_MAX=2 not respected: {speeds}"
    assert min(speeds) > 1.8, f"should fly at the limit: {speeds}"


def test_body_frame_velocity_is_rotated_by_yaw(sitl):
    sitl.take_off_to(3.0)

    def send_for(sim_s, *args, **kwargs):
        deadline = time.monotonic() + wall(sim_s) - 1.0
        while time.monotonic() < deadline:
            sitl.send_velocity(*args, **kwargs)
            time.sleep(0.05)

    # Turn east while hovering (LOCAL_NED, velocity + yaw: mask 2503), then fly "forward" in
    # BODY_NED (velocity + yaw rate: mask 1479): PX4 rotates body velocity by the yaw.
    send_for(0.5, 0, 0, 0, type_mask=2503, yaw=math.pi / 2)
    assert sitl.set_mode(OFFBOARD).result == M.MAV_RESULT_ACCEPTED
    send_for(4.0, 0, 0, 0, type_mask=2503, yaw=math.pi / 2)
    att = sitl.latest("ATTITUDE")
    assert abs(att.yaw - math.pi / 2) < 0.1, "did not turn to the yaw setpoint"
    send_for(4.0, 1.0, 0.0, 0.0, frame=M.MAV_FRAME_BODY_NED, type_mask=1479)
    p = sitl.latest("LOCAL_POSITION_NED")
    assert abs(p.vy - 1.0) < 0.15 and abs(p.vx) < 0.15, f"body forward should be east: {p}"


def test_malformed_datagrams_and_foreign_messages_do_not_disturb(sitl):
    assert sitl.heartbeat() is not None
    sitl.mav.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)  # lock the partner on us
    time.sleep(0.2)
    port = 14580 + sitl.instance
    junk = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    frame = sitl.mav.mav.heartbeat_encode(6, 8, 0, 0, 0).pack(sitl.mav.mav)
    for payload in [b"", b"\xfd", frame[:-3], bytes(range(256)) * 4, b"\xfd" * 300, frame[:5] + b"\x00" * 40]:
        junk.sendto(payload, ("127.0.0.1", port))
    junk.close()
    assert sitl.proc.poll() is None, "sitl died on malformed input"
    assert sitl.heartbeat() is not None, "no heartbeat after malformed input"
    # A MAVLink 1 frame is parsed too (the ACK goes to the locked partner, our connection).
    arm = sitl.mav.mav.command_long_encode(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    junk = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    junk.sendto(arm.pack(sitl.mav.mav, force_mavlink1=True), ("127.0.0.1", port))
    junk.close()
    ack = sitl.recv("COMMAND_ACK")
    assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED
    assert sitl.wait_armed(True) is not None


def test_ugv_is_a_second_system_on_the_gcs_link(sitl):
    gcs = mavutil.mavlink_connection(f"udpout:127.0.0.1:{18570 + sitl.instance}", source_system=255,
                                     source_component=190)
    try:
        seen = {}
        deadline = time.monotonic() + wall(4)
        wanted = {(1, "HEARTBEAT"), (2, "HEARTBEAT"), (2, "GLOBAL_POSITION_INT")}
        while time.monotonic() < deadline and not wanted <= set(seen):
            gcs.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            m = gcs.recv_match(type=["HEARTBEAT", "GLOBAL_POSITION_INT"], blocking=True, timeout=0.2)
            if m is not None:
                seen[(m.get_srcSystem(), m.get_type())] = m
        assert (1, "HEARTBEAT") in seen, "the UAV on the GCS link"
        ugv = seen.get((2, "HEARTBEAT"))
        assert ugv is not None and ugv.type == M.MAV_TYPE_GROUND_ROVER
        assert (2, "GLOBAL_POSITION_INT") in seen
    finally:
        gcs.close()


def test_tlog_is_readable_by_pymavlink(start_sitl, tmp_path):
    log = tmp_path / "flight.tlog"
    s = start_sitl("--log", str(log))
    assert s.heartbeat() is not None
    s.mav.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
    assert s.command(M.MAV_CMD_REQUEST_MESSAGE, 148).result == M.MAV_RESULT_ACCEPTED
    time.sleep(0.5)
    s.close()
    reader = mavutil.mavlink_connection(str(log))
    sources = set()
    types = set()
    while True:
        m = reader.recv_match()
        if m is None:
            break
        sources.add(m.get_srcSystem())
        types.add(m.get_type())
    assert {1, 255} <= sources, "tlog must hold traffic in both directions"
    assert {"HEARTBEAT", "COMMAND_LONG", "COMMAND_ACK", "AUTOPILOT_VERSION"} <= types


def test_bad_command_lines_fail_with_one_clear_line(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("this is = not [ toml")
    cases = [
        ["--scenario", str(bad)],
        ["--scenario", "no-such-scenario"],
        ["--speed", "0"],
        ["--param", "NO_SUCH=1"],
        ["--param", "MPC_XY_VEL_MAX=1000"],
    ]
    for args in cases:
        r = subprocess.run([SITL_BIN, "--instance", "199", *args], capture_output=True, text=True, timeout=20)
        assert r.returncode != 0, args
        lines = [line for line in r.stderr.splitlines() if line.strip()]
        assert len(lines) == 1 and lines[0].startswith("sitl: error:"), (args, r.stderr)
        assert "panicked" not in r.stderr
