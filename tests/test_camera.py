"""End-to-end: `sitl`'s downward camera stream over real UDP. The frames are reassembled here by
an independent Python reading of the wire format (the table in mavwire/src/lvsf.rs), so the format
itself is checked, not only the Rust code against itself."""

import socket
import struct
import subprocess
import time
import zlib

from conftest import SITL_BIN, SPEED, wall

# magic, version, pixel format, width, height, fragment index, fragment count, fragment size,
# sequence, timestamp (us), frame size, fragment offset, CRC-32
HEADER = struct.Struct("<4sBBHHHHHIQIII")
assert HEADER.size == 40


class Reassembler:
    """Frames from LVSF datagrams, every field of every datagram checked."""

    def __init__(self):
        self.partial = {}
        self.datagrams = 0

    def push(self, datagram):
        """The frame this datagram completes, as a dict, or None."""
        self.datagrams += 1
        assert len(datagram) >= HEADER.size
        (magic, version, fmt, width, height, index, count, fragment, seq, ts_us, size, offset,
         crc) = HEADER.unpack_from(datagram)
        payload = datagram[HEADER.size:]
        assert (magic, version, fmt) == (b"LVSF", 1, 1), "magic, version 1, GRAY8"
        assert 1 <= width <= 4096 and 1 <= height <= 4096
        assert size == width * height
        assert fragment >= 1 and count == -(-size // fragment)
        assert index < count and offset == index * fragment
        assert len(payload) == min(fragment, size - offset)
        assert zlib.crc32(datagram[:36] + payload) == crc, "CRC-32 of bytes 0..36 and the payload"
        frame = self.partial.setdefault(seq, {"meta": (width, height, ts_us, count, fragment),
                                              "pixels": bytearray(size), "got": set()})
        assert frame["meta"] == (width, height, ts_us, count, fragment), "fragments of one frame agree"
        frame["pixels"][offset:offset + len(payload)] = payload
        frame["got"].add(index)
        if len(frame["got"]) < count:
            return None
        del self.partial[seq]
        return {"seq": seq, "ts_us": ts_us, "width": width, "height": height, "fragments": count,
                "fragment_bytes": fragment, "pixels": bytes(frame["pixels"])}


def receiver(instance):
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
    sock.bind(("127.0.0.1", 5600 + instance))
    sock.settimeout(0.2)
    return sock


def receive_frames(sock, sim_s, at_least=1):
    """Complete frames received within `sim_s` simulated seconds (more wall time if none yet)."""
    r = Reassembler()
    frames = []
    deadline = time.monotonic() + sim_s / SPEED
    hard_deadline = time.monotonic() + wall(sim_s + 5)
    while time.monotonic() < deadline or (len(frames) < at_least and time.monotonic() < hard_deadline):
        try:
            datagram = sock.recv(65536)
        except socket.timeout:
            continue
        frame = r.push(datagram)
        if frame is not None:
            frames.append(frame)
    return frames


def png_size(path):
    """Width, height, bit depth and colour type from a PNG's signature and IHDR chunk."""
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n", "PNG signature"
    length, kind = struct.unpack(">I4s", data[8:16])
    assert (length, kind) == (13, b"IHDR")
    width, height, depth, colour = struct.unpack(">IIBB", data[16:26])
    return width, height, depth, colour


def test_frames_arrive_at_the_camera_rate_in_simulated_time(start_sitl):
    s = start_sitl("--camera-width", "160", "--camera-height", "120", "--camera-rate-hz", "20",
                   connect=False)
    with receiver(s.instance) as sock:
        frames = receive_frames(sock, sim_s=3.0, at_least=20)
    assert len(frames) >= 20, f"{len(frames)} frames"
    for f in frames:
        assert (f["width"], f["height"], f["fragment_bytes"]) == (160, 120, 1400)
        assert f["fragments"] == 14 and len(f["pixels"]) == 160 * 120
    seqs = [f["seq"] for f in frames]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs), "sequence increases"
    # 20 Hz in simulated time, rendered at the first 4 ms physics step at or after each due time.
    pairs = [(a, b) for a, b in zip(frames, frames[1:]) if b["seq"] == a["seq"] + 1]
    assert len(pairs) >= 10
    for a, b in pairs:
        assert 46_000 <= b["ts_us"] - a["ts_us"] <= 54_000, (a["ts_us"], b["ts_us"])
    first, last = frames[0], frames[-1]
    mean_us = (last["ts_us"] - first["ts_us"]) / (last["seq"] - first["seq"])
    assert abs(mean_us - 50_000) < 1_000, mean_us
    # The textured ground, not a constant image.
    pixels = frames[-1]["pixels"]
    assert max(pixels) - min(pixels) > 40
    assert len(set(pixels)) > 30


def test_default_frames_are_640x480_and_big_fragments_work(start_sitl):
    s = start_sitl(connect=False)
    with receiver(s.instance) as sock:
        frames = receive_frames(sock, sim_s=1.0, at_least=3)
    assert frames and all((f["width"], f["height"], f["fragments"]) == (640, 480, 220) for f in frames)
    s = start_sitl("--camera-fragment-bytes", "60000", "--camera-width", "320", "--camera-height", "240",
                   connect=False)
    with receiver(s.instance) as sock:
        frames = receive_frames(sock, sim_s=1.0, at_least=3)
    assert frames and all((f["width"], f["height"], f["fragments"]) == (320, 240, 2) for f in frames)


def test_camera_addr_sends_elsewhere_and_no_camera_sends_nothing(start_sitl):
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    s = start_sitl("--camera-addr", f"127.0.0.1:{port}", connect=False)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    # A 640x480 frame is 300 kB of datagrams: more than the default receive buffer holds.
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
    sock.bind(("127.0.0.1", port))
    sock.settimeout(0.2)
    with sock, receiver(s.instance) as default:
        assert receive_frames(sock, sim_s=1.0, at_least=1), "frames at --camera-addr"
        default.settimeout(0.5)
        try:
            default.recv(65536)
            assert False, "nothing at the default port"
        except socket.timeout:
            pass
    s = start_sitl("--no-camera", connect=False)
    with receiver(s.instance) as sock:
        sock.settimeout(wall(1.5))
        try:
            sock.recv(65536)
            assert False, "--no-camera sends no frames"
        except socket.timeout:
            pass
    assert s.proc.poll() is None


def test_no_receiver_does_not_disturb_the_simulation(sitl):
    # Nobody listens on 5600+i: frames go nowhere, MAVLink carries on.
    assert sitl.heartbeat() is not None
    time.sleep(wall(2.0) - 1.0)
    assert sitl.proc.poll() is None
    assert sitl.heartbeat() is not None
    position = sitl.local_position()
    assert position is not None and abs(position.z) < 0.2


def test_save_frames_writes_readable_pngs_named_by_sequence(start_sitl, tmp_path):
    out = tmp_path / "frames" / "run"  # created, parents too
    s = start_sitl("--camera-width", "96", "--camera-height", "64", "--save-frames", str(out),
                   connect=False)
    with receiver(s.instance) as sock:
        frames = receive_frames(sock, sim_s=1.5, at_least=5)
    assert frames
    for f in frames:
        path = out / f"frame_{f['seq']:06d}.png"
        for _ in range(20):  # written right after the frame was sent
            if path.exists():
                break
            time.sleep(0.05)
        assert png_size(path) == (96, 64, 8, 0), "8-bit grayscale"
    names = sorted(p.name for p in out.iterdir())
    assert names[0] == "frame_000000.png"
    assert names == [f"frame_{k:06d}.png" for k in range(len(names))], "every frame, in sequence"


def test_bad_camera_arguments_fail_with_one_clear_line(tmp_path):
    a_file = tmp_path / "a_file"
    a_file.write_text("not a directory")
    for args, expect in [
        (["--save-frames", str(a_file / "frames")], "cannot create the --save-frames directory"),
        (["--camera-width", "0"], "image size 0x480"),
        (["--camera-fov-deg", "190"], "field of view"),
        (["--camera-addr", "nonsense"], "--camera-addr nonsense"),
        (["--camera-fragment-bytes", "0"], "fragment size 0"),
        (["--camera-marker", str(tmp_path / "missing.png")], "cannot read the marker image"),
        (["--no-camera", "--save-frames", str(tmp_path)], "cannot be used with"),
    ]:
        run = subprocess.run([SITL_BIN, "--instance", "199", *args], capture_output=True, text=True,
                             timeout=20)
        assert run.returncode != 0, args
        lines = [line for line in run.stderr.splitlines() if "error" in line]
        assert lines and expect in lines[0], (args, run.stderr)
