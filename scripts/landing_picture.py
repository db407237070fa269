#!/usr/bin/env python3
"""The picture of a landing: for each camera frame the companion saved (`--frames-every`), the
frame as received with the LVS's marker box, the 3x3 state the policy saw, and the top view of
both vehicles' tracks from sitl's tlog up to that moment (north up, equal axes). Writes an
animated GIF of the whole flight and a PNG of one moment of the descent.

    landing_picture.py FLIGHT.tlog LOG_DIR OUT.gif OUT.png

LOG_DIR is the companion's --log-dir (frames.csv and frames/SEQ.png).
"""

import csv
import os
import sys
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")
from PIL import Image, ImageDraw  # noqa: E402
from pymavlink import mavutil  # noqa: E402

UAV, UGV = (27, 158, 119), (217, 95, 2)
BOX, HOT = (0, 220, 0), (200, 0, 0)
PANEL_PX = 240
CAPTION_PX = 22
# The GIF's palette: 40 greys for the camera, and the drawing's colours.
PALETTE = Image.new("P", (1, 1))
PALETTE.putpalette([c for g in range(40) for c in (g * 255 // 39,) * 3] + [c for rgb in (UAV, UGV, BOX, HOT) for c in rgb])


def tracks(path):
    """{system: [(t_s, north_m, east_m)]} of the UAV (1) and the UGV (2)."""
    log = mavutil.mavlink_connection(str(path))
    out = {1: [], 2: []}
    while True:
        m = log.recv_match(type="LOCAL_POSITION_NED")
        if m is None:
            return out
        track = out.get(m.get_srcSystem())
        if track is not None:
            track.append((m.time_boot_ms / 1000.0, m.x, m.y))


def rows(log_dir):
    """frames.csv's rows whose image was saved, in order."""
    with open(log_dir / "frames.csv") as f:
        saved = [r for r in csv.DictReader(f) if (log_dir / "frames" / f"{int(r['frame_seq']):06}.png").exists()]
    return saved


def number(row, key):
    v = row.get(key, "")
    return float(v) if v not in ("", None) else None


def camera_panel(log_dir, row):
    image = Image.open(log_dir / "frames" / f"{int(row['frame_seq']):06}.png").convert("RGB")
    scale = PANEL_PX / image.height
    image = image.resize((round(image.width * scale), PANEL_PX))
    draw = ImageDraw.Draw(image)
    corners = [(number(row, f"corner_{i}_x_px"), number(row, f"corner_{i}_y_px")) for i in range(4)]
    if row["detected"] == "1" and all(x is not None for x, _ in corners):
        pts = [(x * scale, y * scale) for x, y in corners]
        draw.line(pts + pts[:1], fill=BOX, width=2)
        cx, cy = number(row, "center_x_px") * scale, number(row, "center_y_px") * scale
        draw.ellipse((cx - 3, cy - 3, cx + 3, cy + 3), fill=BOX)
    return image


def state_panel(row):
    """The 3x3 state (obs_0..obs_8, row 0 at the image top) as grey cells with their values."""
    panel = Image.new("RGB", (PANEL_PX, PANEL_PX), "white")
    draw = ImageDraw.Draw(panel)
    cell = (PANEL_PX - 20) // 3
    for i in range(9):
        v = max(0.0, min(1.0, number(row, f"obs_{i}") or 0.0))
        x0, y0 = 10 + (i % 3) * cell, 10 + (i // 3) * cell
        grey = round(255 * (1 - v))
        draw.rectangle((x0, y0, x0 + cell - 2, y0 + cell - 2), fill=(grey, grey, grey), outline=(160, 160, 160))
        draw.text((x0 + cell / 2 - 12, y0 + cell / 2 - 6), f"{v:.2f}", fill=HOT if v > 0.5 else (0, 0, 0))
    return panel


def top_panel(all_tracks, t_s):
    """Both tracks up to t_s on axes fitted to the whole flight, equal in north and east."""
    panel = Image.new("RGB", (PANEL_PX, PANEL_PX), "white")
    draw = ImageDraw.Draw(panel)
    points = [(n, e) for t in all_tracks.values() for (_, n, e) in t] or [(0.0, 0.0)]
    n0, n1 = min(p[0] for p in points), max(p[0] for p in points)
    e0, e1 = min(p[1] for p in points), max(p[1] for p in points)
    span = max(n1 - n0, e1 - e0, 1.0) * 1.1
    nc, ec = (n0 + n1) / 2, (e0 + e1) / 2
    k = (PANEL_PX - 20) / span

    def xy(n, e):  # east -> right, north -> up
        return PANEL_PX / 2 + (e - ec) * k, PANEL_PX / 2 - (n - nc) * k

    for system, colour in [(2, UGV), (1, UAV)]:
        past = [xy(n, e) for (t, n, e) in all_tracks[system] if t <= t_s]
        if len(past) > 1:
            draw.line(past, fill=colour, width=2)
        if past:
            x, y = past[-1]
            draw.ellipse((x - 4, y - 4, x + 4, y + 4), fill=colour)
    draw.text((6, 4), f"top view, {span:.1f} m across", fill=(0, 0, 0))
    draw.text((6, PANEL_PX - 14), "UAV", fill=UAV)
    draw.text((40, PANEL_PX - 14), "UGV", fill=UGV)
    return panel


def compose(log_dir, all_tracks, row, t0_s):
    panels = [camera_panel(log_dir, row), state_panel(row), top_panel(all_tracks, float(row["t_s"]))]
    width = sum(p.width for p in panels)
    frame = Image.new("RGB", (width, PANEL_PX + CAPTION_PX), "white")
    x = 0
    for p in panels:
        frame.paste(p, (x, CAPTION_PX))
        x += p.width
    draw = ImageDraw.Draw(frame)
    seen = "marker found" if row["detected"] == "1" else "marker not found"
    draw.text((6, 5), f"t = {float(row['t_s']) - t0_s:4.1f} s   {row['phase']}   {seen}", fill=(0, 0, 0))
    draw.text((panels[0].width + 6, 5), "3x3 state (policy input)", fill=(0, 0, 0))
    return frame


def main(argv):
    if len(argv) != 5:
        sys.exit("usage: landing_picture.py FLIGHT.tlog LOG_DIR OUT.gif OUT.png")
    tlog, log_dir, gif, png = Path(argv[1]), Path(argv[2]), Path(argv[3]), Path(argv[4])
    all_tracks = tracks(tlog)
    if not all_tracks[1]:
        sys.exit(f"landing_picture: no UAV position in {tlog}")
    saved = rows(log_dir)
    if not saved:
        sys.exit(f"landing_picture: no saved frames in {log_dir}/frames (companion --frames-every N)")
    t0_s = float(saved[0]["t_s"])
    frames = [compose(log_dir, all_tracks, r, t0_s) for r in saved]
    period_ms = round(1000 * (float(saved[-1]["t_s"]) - t0_s) / max(1, len(saved) - 1)) or 100
    # Hold the last frame (the touchdown) for two seconds; 48 colours keep the camera's noise
    # from making the GIF megabytes.
    durations = [period_ms] * (len(frames) - 1) + [2000]
    palette = [f.quantize(palette=PALETTE, dither=Image.Dither.NONE) for f in frames]
    palette[0].save(gif, save_all=True, append_images=palette[1:], duration=durations, loop=0, optimize=True)
    found = [i for i, r in enumerate(saved) if r["detected"] == "1"]
    moment = found[len(found) * 2 // 3] if found else len(saved) // 2
    frames[moment].save(png)
    print(f"landing picture: {gif} ({len(frames)} frames), {png}")


if __name__ == "__main__":
    main(sys.argv)
