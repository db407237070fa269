#!/usr/bin/env python3
"""Top view of a flight from a sitl tlog: the UAV (system 1) and the UGV (system 2) from their
LOCAL_POSITION_NED (north up, east right, metres from home), written as an SVG (no plotting
library needed).

    plot_flight.py FLIGHT.tlog OUT.svg
"""

import os
import sys

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402


def tracks(path):
    log = mavutil.mavlink_connection(path)
    out = {1: [], 2: []}
    while True:
        m = log.recv_match(type="LOCAL_POSITION_NED")
        if m is None:
            return out
        track = out.get(m.get_srcSystem())
        if track is not None and (not track or (m.x, m.y) != track[-1]):
            track.append((m.x, m.y))


def svg(tracks_by_system, size_px=640, margin_px=40):
    points = [p for t in tracks_by_system.values() for p in t] or [(0.0, 0.0)]
    n0, n1 = min(p[0] for p in points), max(p[0] for p in points)
    e0, e1 = min(p[1] for p in points), max(p[1] for p in points)
    span = max(n1 - n0, e1 - e0, 1.0)
    k = (size_px - 2 * margin_px) / span

    def xy(p):  # east -> x, north -> up
        return margin_px + (p[1] - e0) * k, size_px - margin_px - (p[0] - n0) * k

    parts = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{size_px}" height="{size_px}">',
             '<rect width="100%" height="100%" fill="white"/>',
             f'<text x="{margin_px}" y="24" font-family="sans-serif" font-size="14">top view, north up, '
             f'{span:.1f} m across</text>']
    for system, colour, name in [(2, "#d95f02", "UGV"), (1, "#1b9e77", "UAV")]:
        t = tracks_by_system[system]
        if not t:
            continue
        path = " ".join(f"{x:.1f},{y:.1f}" for x, y in map(xy, t))
        parts.append(f'<polyline points="{path}" fill="none" stroke="{colour}" stroke-width="2"/>')
        x, y = xy(t[-1])
        parts.append(f'<circle cx="{x:.1f}" cy="{y:.1f}" r="4" fill="{colour}"/>')
        parts.append(f'<text x="{x + 6:.1f}" y="{y - 6:.1f}" font-family="sans-serif" font-size="12" '
                     f'fill="{colour}">{name}</text>')
    parts.append("</svg>")
    return "\n".join(parts) + "\n"


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit("usage: plot_flight.py FLIGHT.tlog OUT.svg")
    t = tracks(sys.argv[1])
    if not t[1]:
        sys.exit(f"plot_flight: no UAV position in {sys.argv[1]}")
    with open(sys.argv[2], "w") as f:
        f.write(svg(t))
    print(f"trajectory plot: {sys.argv[2]} ({len(t[1])} UAV and {len(t[2])} UGV positions)")
