"""Fly a square with four Crazyflies, each around the point where it took off.

Run against a simulated fleet:

    cargo run -p radiod -- --sim 4 &
    python clients/python/examples/fly_square.py          # or: ... fly_square.py --spawn

The four take off together to 0.8 m, fly the four sides of a 0.5 m square (go-tos to corners
offset from where each hovers, so each flies its own square), and land. Leaving the lease's ``with`` block early (Ctrl-C, an
error) releases the lease with LAND.
"""

from __future__ import annotations

import time

from _common import fleet, parser

SIDE_M = 0.5
LEG_S = 2.0
HEIGHT_M = 0.8


def main() -> None:
    args = parser(__doc__ or "").parse_args()
    with fleet(args) as f:
        names = f.names()
        print("fleet:", " ".join(names))
        with f.lease(names, end="land") as lease:
            lease.takeoff(height=HEIGHT_M)
            f.wait_state(names, "flying", timeout=60)
            print("flying")
            first = f.telemetry(names, rate_hz=10).take(1, timeout=5)
            start = {s.cf: s.pose.position for s in first[0].states} if first else {}
            corners = [(SIDE_M, 0.0), (SIDE_M, SIDE_M), (0.0, SIDE_M), (0.0, 0.0)]
            for dx, dy in corners:
                for n in names:
                    p0 = start[n]
                    lease[n].goto(p0.x + dx, p0.y + dy, p0.z, duration=LEG_S)
                time.sleep(LEG_S + 0.5)
                states = f.telemetry(names, rate_hz=10).take(1, timeout=5)
                if states:
                    for s in states[0].states:
                        p = s.pose.position
                        print(f"  {s.cf}: ({p.x:+.2f}, {p.y:+.2f}, {p.z:+.2f})")
            lease.land()
            f.wait_state(names, ["landed", "ready"], timeout=60)
        print("landed")


if __name__ == "__main__":
    main()
