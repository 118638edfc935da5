"""Log and plot a step response: cf1 hovers at 0.6 m, its height setpoint steps up by 0.3 m,
and ``stateEstimate.z`` and ``ctrltarget.z`` are logged at 50 Hz and plotted to a PNG.

Run against a simulated fleet:

    cargo run -p radiod -- --sim 4 &
    python clients/python/examples/step_response.py --out step.png     # or add --spawn

Needs matplotlib (``pip install matplotlib``).
"""

from __future__ import annotations

import threading
import time

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from _common import fleet, parser  # noqa: E402

CF = "cf1"
VARS = ["stateEstimate.z", "ctrltarget.z"]
STEP_M = 0.3


def main() -> None:
    p = parser(__doc__ or "")
    p.add_argument("--out", default="step_response.png")
    p.add_argument("--seconds", type=float, default=6.0)
    args = p.parse_args()
    with fleet(args) as f, f.lease([CF], end="land") as lease:
        lease.takeoff(height=0.6)
        f.wait_state(CF, "flying", timeout=60)
        time.sleep(2.0)  # settle
        stream = f.log(CF, VARS, rate_hz=50)
        samples: list[tuple[float, float, float]] = []

        def collect() -> None:
            for s in stream:
                samples.append((s.firmware_time_ms / 1e3, s.values[VARS[0]], s.values[VARS[1]]))

        reader = threading.Thread(target=collect, daemon=True)
        reader.start()
        time.sleep(1.0)
        t_step = samples[-1][0] if samples else 0.0
        here = f.telemetry(CF, rate_hz=20).take(1, timeout=5)[0].states[0].pose.position
        # A fast ramp rather than a true step: go-tos are bounded by the geofence's max_speed.
        lease[CF].goto(here.x, here.y, here.z + STEP_M, duration=1.0)
        time.sleep(args.seconds)
        stream.cancel()
        reader.join(timeout=2.0)
        lease.land()
        f.wait_state(CF, ["landed", "ready"], timeout=60)
    if not samples:
        raise SystemExit("no log samples arrived")
    t0 = samples[0][0]
    t = [s[0] - t0 for s in samples]
    plt.figure(figsize=(7, 4))
    plt.plot(t, [s[1] for s in samples], label="stateEstimate.z (m)")
    plt.plot(t, [s[2] for s in samples], "--", label="ctrltarget.z (m)")
    plt.axvline(t_step - t0, color="grey", lw=0.8)
    plt.xlabel("time (s)")
    plt.ylabel("height (m)")
    plt.title(f"{CF}: {STEP_M} m height step")
    plt.legend()
    plt.grid(True, alpha=0.3)
    plt.tight_layout()
    plt.savefig(args.out, dpi=120)
    print(f"{len(samples)} samples (radiod dropped {stream.dropped}); wrote {args.out}")


if __name__ == "__main__":
    main()
