"""End-to-end: MAVLink 2 signing in `sitl`, with pymavlink's signing as the independent peer.
sitl signs everything it sends (link id 1 on the onboard link); with --require-signing it drops
and counts unsigned, wrongly signed and replayed frames."""

import hashlib
import re
import subprocess
import time

from pymavlink import mavutil

from conftest import M, SITL_BIN, wall

KEY = bytes(range(32))
WRONG_KEY = bytes(32 - i for i in range(32))
ONBOARD_LINK_ID = 1


def key_file(tmp_path, key=KEY):
    path = tmp_path / "signing.key"
    path.write_text(key.hex() + "\n")
    return path


def encoder(key=None, link_id=0):
    """A pymavlink encoder of our own (255/190), signing with `key` if given."""
    mav = mavutil.mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    if key is not None:
        mav.signing.secret_key = key
        mav.signing.sign_outgoing = True
        mav.signing.link_id = link_id
        mav.signing.timestamp = int((time.time() - 1420070400) * 1e5)
    return mav


def command_bytes(mav, command, *params):
    p = list(params) + [0.0] * (7 - len(params))
    return mav.command_long_encode(1, 1, command, 0, *p).pack(mav)


def ack_for(sitl, command, sim_timeout_s=2.0):
    return sitl.recv("COMMAND_ACK", sim_timeout_s, lambda m: m.command == command)


def signing_counts(sitl, link="onboard", sim_timeout_s=4.0, condition=lambda c: True):
    """The last `signing counts` log line of `link` as a dict, once `condition` holds."""
    deadline = time.monotonic() + wall(sim_timeout_s)
    counts = None
    while time.monotonic() < deadline:
        lines = [line for line in sitl.log_lines("signing counts") if f'link="{link}"' in line]
        if lines:
            counts = {k: int(v) for k, v in re.findall(r"(\w+)=(\d+)", lines[-1])}
            if condition(counts):
                return counts
        time.sleep(0.1)
    return counts


def test_signed_commands_are_acked_and_everything_sitl_sends_is_signed(start_sitl, tmp_path):
    s = start_sitl("--signing-key", str(key_file(tmp_path)), "--require-signing", signing_key=KEY)
    hb = s.heartbeat()
    assert hb is not None, "no correctly signed HEARTBEAT"
    buf = hb.get_msgbuf()
    assert buf[2] & 1, "the signed incompatibility flag"
    assert buf[-13] == ONBOARD_LINK_ID
    ack = s.command(M.MAV_CMD_REQUEST_MESSAGE, 242)
    assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED
    assert s.takeoff(2.0).result == M.MAV_RESULT_ACCEPTED
    assert s.arm().result == M.MAV_RESULT_ACCEPTED
    assert s.wait_armed(True) is not None
    signing = s.mav.mav.signing
    assert signing.goodsig_count > 50
    # pymavlink counts a frame that fails its check as badsig, an unsigned one as reject.
    assert (signing.badsig_count, signing.reject_count) == (0, 0)


def test_unsigned_wrongly_signed_and_replayed_commands_have_no_effect_and_are_counted(start_sitl, tmp_path):
    s = start_sitl("--signing-key", str(key_file(tmp_path)), "--require-signing", signing_key=KEY)
    assert s.heartbeat() is not None
    s.drain()
    # Unsigned: ARM would be accepted if it got through.
    s.mav.write(command_bytes(encoder(), M.MAV_CMD_COMPONENT_ARM_DISARM, 1, 21196))
    assert ack_for(s, M.MAV_CMD_COMPONENT_ARM_DISARM) is None
    # Signed with another key.
    s.mav.write(command_bytes(encoder(WRONG_KEY), M.MAV_CMD_NAV_TAKEOFF))
    assert ack_for(s, M.MAV_CMD_NAV_TAKEOFF) is None
    # Correctly signed, then the same bytes again: a replay.
    signed = command_bytes(encoder(KEY, link_id=7), M.MAV_CMD_REQUEST_MESSAGE, 242)
    s.mav.write(signed)
    assert ack_for(s, M.MAV_CMD_REQUEST_MESSAGE) is not None
    s.mav.write(signed)
    assert ack_for(s, M.MAV_CMD_REQUEST_MESSAGE) is None, "a replayed command was answered"
    hb = s.heartbeat()
    assert hb is not None and not hb.base_mode & 128, "the unsigned ARM armed the vehicle"
    counts = signing_counts(s, condition=lambda c: c["replayed"] >= 1)
    assert counts is not None, "no 'signing counts' line in the log"
    assert (counts["unsigned_rejected"], counts["bad_signature"], counts["replayed"]) == (1, 1, 1), counts
    assert counts["accepted"] > 0 and counts["unsigned_accepted"] == 0


def test_the_passphrase_key_is_mavproxys_and_without_require_unsigned_still_works(start_sitl):
    passphrase = "correct horse battery staple"
    key = hashlib.sha256(passphrase.encode("ascii")).digest()  # MAVProxy's `signing setup`
    s = start_sitl("--signing-passphrase", passphrase, signing_key=key)
    assert s.heartbeat() is not None, "sitl's frames do not verify with the passphrase's key"
    assert s.command(M.MAV_CMD_REQUEST_MESSAGE, 242).result == M.MAV_RESULT_ACCEPTED
    s.drain()
    s.mav.write(command_bytes(encoder(), M.MAV_CMD_REQUEST_MESSAGE, 148))
    assert ack_for(s, M.MAV_CMD_REQUEST_MESSAGE) is not None, "unsigned is accepted without --require-signing"
    s.mav.write(command_bytes(encoder(WRONG_KEY), M.MAV_CMD_NAV_TAKEOFF))
    assert ack_for(s, M.MAV_CMD_NAV_TAKEOFF) is None, "a wrong signature is never accepted"


def test_a_bad_key_file_or_require_without_a_key_is_one_error_line(tmp_path):
    bad = tmp_path / "bad.key"
    bad.write_text("not a key\n")
    short = tmp_path / "short.key"
    short.write_text(KEY.hex()[:-2])
    for args, expected in [
        (["--signing-key", str(bad)], "64 hex digits"),
        (["--signing-key", str(short)], "64 hex digits"),
        (["--signing-key", str(tmp_path / "missing.key")], "cannot read the signing key file"),
        (["--require-signing"], "--require-signing needs"),
    ]:
        run = subprocess.run([SITL_BIN, "--instance", "39", *args], capture_output=True, text=True, timeout=10)
        assert run.returncode != 0, args
        lines = run.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("sitl: error:") and expected in lines[0], run.stderr
