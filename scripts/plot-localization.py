#!/usr/bin/env python3
"""Plots the CSVs that `cargo run -p radiod --example localization -- DIR` writes, as the PNGs
docs/localization.md shows.

    python3 -m venv .venv && .venv/bin/pip install -r scripts/requirements-plots.txt
    cargo run -p radiod --release --example localization -- target/localization
    .venv/bin/python scripts/plot-localization.py target/localization docs/img

Errors are distances from each agent's estimate to the true target, metres; the flight figure
shows heights (-z, NED) so that "up" is up.
"""
import csv
import sys
from collections import defaultdict
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only, no display
import matplotlib.pyplot as plt  # noqa: E402

AGENT_COLOURS = ["tab:blue", "tab:orange", "tab:green", "tab:red"]


def read(path):
    """Rows of one scenario CSV as dicts of floats."""
    with open(path, newline="") as f:
        return [{k: float(v) for k, v in r.items()} for r in csv.DictReader(f)]


def worst_error(rows):
    """(t, max over agents of the error) per sampling instant."""
    by_t = defaultdict(float)
    for r in rows:
        by_t[r["t_s"]] = max(by_t[r["t_s"]], r["error"])
    ts = sorted(by_t)
    return ts, [by_t[t] for t in ts]


def per_agent(rows, key):
    out = defaultdict(lambda: ([], []))
    for r in rows:
        t, v = out[int(r["agent"])]
        t.append(r["t_s"])
        v.append(key(r))
    return out


def error_figure(src, names, title, out, shade=None):
    fig, ax = plt.subplots(figsize=(8, 4.2))
    for name, label in names:
        t, e = worst_error(read(src / f"{name}.csv"))
        ax.plot(t, e, label=label, linewidth=1.2)
    ax.axhline(0.02, color="gray", linestyle=":", linewidth=1, label="2 cm")
    if shade:
        ax.axvspan(*shade, color="tab:gray", alpha=0.15, label="partition")
    ax.set_yscale("log")
    ax.set_xlabel("time since the computation was enabled (s)")
    ax.set_ylabel("worst agent's distance to the target (m)")
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def flight_figure(src, name, title, out):
    rows = read(src / f"{name}.csv")
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for agent, (t, h) in sorted(per_agent(rows, lambda r: -r["z"]).items()):
        a1.plot(t, h, color=AGENT_COLOURS[agent % 4], label=f"agent {agent} height")
    for agent, (t, h) in sorted(per_agent(rows, lambda r: -r["z_hat"]).items()):
        a1.plot(t, h, color=AGENT_COLOURS[agent % 4], linestyle="--", linewidth=0.9,
                label=f"agent {agent} estimate of the target's height")
    a1.axhline(0.0, color="black", linewidth=0.8, label="target height")
    a1.set_ylabel("height (m)")
    a1.legend(fontsize=7, ncol=2)
    a1.grid(True, alpha=0.3)
    for agent, (t, e) in sorted(per_agent(rows, lambda r: r["error"]).items()):
        a2.plot(t, e, color=AGENT_COLOURS[agent % 4], label=f"agent {agent}")
    a2.axhline(0.02, color="gray", linestyle=":", linewidth=1, label="2 cm")
    a2.set_yscale("log")
    a2.set_xlabel("time since the computation was enabled (s)")
    a2.set_ylabel("distance to the target (m)")
    a2.grid(True, which="both", alpha=0.3)
    a2.legend(fontsize=8)
    a1.set_title(title)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def main():
    if len(sys.argv) != 3:
        sys.exit("usage: plot-localization.py CSV_DIR OUT_DIR")
    src, dst = Path(sys.argv[1]), Path(sys.argv[2])
    dst.mkdir(parents=True, exist_ok=True)
    error_figure(
        src,
        [("static-exact", "exact ranges"),
         ("static-nobias", "noise 0.1 m, no bias"),
         ("static-bias", "noise 0.1 m, bias +0.3 m")],
        "Static test (8.5.1): four agents on the floor, ring, h = 0.01, 100 Hz",
        dst / "localization-static.png",
    )
    flight_figure(src, "flight-exact",
                  "Flight test (8.5.2), exact ranges: hover at 1 m, agent 0 climbs 0.5 m at 10 s",
                  dst / "localization-flight.png")
    error_figure(
        src,
        [("flight-exact", "exact ranges"),
         ("flight-nobias", "noise 0.1 m, no bias"),
         ("flight-bias", "noise 0.1 m, bias +0.3 m")],
        "Flight test (8.5.2): agent 0 climbs 0.5 m at 10 s",
        dst / "localization-flight-error.png",
    )
    error_figure(
        src,
        [("topology-ring", "ring (eq 8.11)"), ("topology-line", "line"),
         ("topology-star", "star (hub 0)"), ("topology-complete", "complete")],
        "Topology sweep, exact ranges",
        dst / "localization-topologies.png",
    )
    error_figure(
        src,
        [("topology-ring", "ring, ideal links"),
         ("link-50ms-10pct", "ring, 50 ms delay + 10 % loss per edge"),
         ("partition-heals", "ring, {0, 1} cut off from {2, 3} for 2-6 s")],
        "Imperfect networks, exact ranges",
        dst / "localization-network.png",
        shade=(2.0, 6.0),
    )


if __name__ == "__main__":
    main()
