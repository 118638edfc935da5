"""The thesis's chapter-8 experiment: four Crazyflies run the distributed localization on board
(port 11), exchanging estimates over radiod's emulated network (a complete graph), while
hovering; their estimates of the target's position are streamed and plotted to a PNG.

Run against a simulated fleet:

    cargo run -p radiod -- --sim 4 &
    python clients/python/examples/localization.py --out localization.png   # or add --spawn

Needs the Computation and Network services, and matplotlib.
"""

from __future__ import annotations

import threading
import time
from collections import defaultdict

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

import grpc  # noqa: E402

from _common import fleet, parser  # noqa: E402
from radiod_client import RadiodError  # noqa: E402
from radiod_client.v1 import computation_pb2  # noqa: E402

# Localization parameters (thesis chapter 8): integration step and gains.
STEP_H = 0.01
K1, K2, K3 = 1.0, 1.0, 1.0  # docs/localization.md: eq. 8.9 with h = 0.01 at 100 Hz


def main() -> None:
    p = parser(__doc__ or "")
    p.add_argument("--out", default="localization.png")
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--rate-hz", type=int, default=100)
    args = p.parse_args()
    estimates: dict[str, list[tuple[float, float, float, float]]] = defaultdict(list)
    with fleet(args) as f:
        names = f.names()
        try:
            f.set_complete_graph()
        except RadiodError as e:
            if e.code != grpc.StatusCode.UNIMPLEMENTED:
                raise
            print("this radiod has no Network service: using its configured network")
        with f.lease(names, end="land") as lease:
            lease.takeoff(height=0.8)
            f.wait_state(names, "flying", timeout=60)
            for agent, n in enumerate(names):
                lease[n].set_localization_params(
                    step_h=STEP_H, k1=K1, k2=K2, k3=K3, agent=agent, tdma_slot=agent % 8
                )
            f.set_computation_rate(names, args.rate_hz)
            stream = f.computation(names)
            t0 = time.monotonic()

            def collect() -> None:
                for ev in stream:
                    if ev.kind != computation_pb2.COMPUTATION_EVENT_KIND_SENT:
                        continue
                    if ev.WhichOneof("data") != "localization":
                        continue
                    e = ev.localization.estimate
                    estimates[ev.src].append((time.monotonic() - t0, e.x, e.y, e.z))

            reader = threading.Thread(target=collect, daemon=True)
            reader.start()
            f.set_computation_enabled(names, True)
            time.sleep(args.seconds)
            f.set_computation_enabled(names, False)
            stream.cancel()
            reader.join(timeout=2.0)
            stats = f.network_stats()
            lease.land()
            f.wait_state(names, ["landed", "ready"], timeout=60)
    for a in stats.agents:
        print(f"  {a.name}: sent {a.sent}, received {a.received}")
    if not estimates:
        raise SystemExit("no localization estimates arrived")
    fig, axes = plt.subplots(3, 1, figsize=(7, 7), sharex=True)
    for n, rows in sorted(estimates.items()):
        t = [r[0] for r in rows]
        for i, ax in enumerate(axes):
            ax.plot(t, [r[i + 1] for r in rows], label=n)
    for ax, label in zip(axes, ["x (m)", "y (m)", "z (m)"]):
        ax.set_ylabel(f"estimate {label}")
        ax.grid(True, alpha=0.3)
    axes[0].legend(ncol=len(estimates))
    axes[-1].set_xlabel("time (s)")
    fig.suptitle("distributed localization: each agent's estimate of the target")
    fig.tight_layout()
    fig.savefig(args.out, dpi=120)
    total = sum(len(v) for v in estimates.values())
    print(f"{total} estimates from {len(estimates)} agents; wrote {args.out}")


if __name__ == "__main__":
    main()
