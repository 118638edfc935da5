#!/usr/bin/env python3
"""Plots the CSVs that `cargo run -p sim --release --example thesis_report -- --out docs/img`
writes, as the PNGs docs/sim.md shows.

    python3 -m venv .venv && .venv/bin/pip install -r scripts/requirements-plots.txt
    .venv/bin/python scripts/plots.py docs/img

Positions are NED as the firmware sees them; the z plots show height (-z) so that "up" is up.
"""
import csv
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only, no display
import matplotlib.pyplot as plt  # noqa: E402

AXES = {"x": 1, "y": 2, "z": 3}
STYLES = {
    "pid": ("PID (table 7.1)", "tab:blue", "-"),
    "sgsf": ("SGSF as printed", "tab:red", "-"),
    "sgsf_half": ("SGSF, x/y gains halved", "tab:orange", "-"),
    "pid_gyro": ("PID, gyro-only attitude (diagnostic)", "tab:blue", ":"),
    "sgsf_half_gyro": ("SGSF halved, gyro-only attitude (diagnostic)", "tab:orange", ":"),
    "pid_380mah": ("PID, thesis-380mah (+3.3 g)", "tab:cyan", "--"),
    "pid_380mah_trim240": ("PID, thesis-380mah with the 240 mAh trim", "tab:gray", "--"),
}


def read(path):
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    return {k: [float(r[k]) if r[k] != "" else float("nan") for r in rows] for k in rows[0]}


def step_figure(d, axis):
    fig, ax = plt.subplots(figsize=(8, 4.2))
    sign = -1.0 if axis == "z" else 1.0
    col = f"{axis}_m"
    target = None
    for name, (label, color, ls) in STYLES.items():
        p = d / f"step_{name}_{axis}.csv"
        if not p.exists():
            continue
        r = read(p)
        # The step is where the target first changes (3 s, or 10 s for the long-hover runs).
        t0 = next(t for t, g in zip(r["t_s"], r["target_m"]) if g != r["target_m"][0])
        t = [v - t0 for v in r["t_s"]]
        ax.plot(t, [sign * v for v in r[col]], color=color, ls=ls, lw=1.3, label=label)
        target = (t, [sign * v for v in r["target_m"]])
    if target:
        ax.plot(*target, color="tab:green", lw=1.0, ls="--", label="setpoint")
    ax.set_xlim(-0.5, 10)
    lo, hi = (0.8, 1.7) if axis == "z" else (-0.3, 1.3)
    ax.set_ylim(lo, hi)
    ax.set_xlabel("time since the step (s)")
    ax.set_ylabel("height -z (m)" if axis == "z" else f"{axis} (m, NED)")
    ax.set_title(f"0.5 m step in {axis}: C firmware in the loop, thesis-240mah")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    fig.savefig(d / f"step_{axis}.png", dpi=110)
    plt.close(fig)


def hover_figure(d):
    r = read(d / "step_pid_x.csv")
    fig, axs = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
    t = r["t_s"]
    n = sum(1 for v in t if v < 3.0)
    for k, c in (("x_m", "tab:blue"), ("y_m", "tab:orange")):
        axs[0].plot(t[:n], [v * 100 for v in r[k][:n]], color=c, label=k[0])
    axs[0].plot(t[:n], [(v + 1.0) * 100 for v in r["z_m"][:n]], color="tab:green", label="z + 1 m")
    axs[0].set_ylabel("error (cm)")
    axs[0].legend(fontsize=8)
    axs[0].grid(alpha=0.3)
    axs[0].set_title("PID hover at 1 m (first 3 s of the x-step run), default sensor noise")
    for k, c in (("roll_deg", "tab:blue"), ("pitch_deg", "tab:orange")):
        axs[1].plot(t[:n], r[k][:n], color=c, label=k.split("_")[0])
    axs[1].set_ylabel("attitude (deg)")
    axs[1].set_xlabel("time (s)")
    axs[1].legend(fontsize=8)
    axs[1].grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(d / "hover.png", dpi=110)
    plt.close(fig)


def discharge_figure(d):
    fig, axs = plt.subplots(3, 1, figsize=(8, 7.5), sharex=True)
    for name, label, color in (
        ("scale", "eq 5.2 scale (thesis)", "tab:green"),
        ("stock", "stock remap (figure 5.3a)", "tab:purple"),
        ("none", "no compensation", "tab:red"),
    ):
        p = d / f"discharge_{name}.csv"
        if not p.exists():
            continue
        r = read(p)
        axs[0].plot(r["t_s"], [-v for v in r["z_m"]], color=color, label=label)
        axs[1].plot(r["t_s"], r["battery_v"], color=color, label=label)
        axs[2].plot(r["t_s"], r["z_thrust"], color=color, lw=0.6, label=label)
    axs[0].set_ylabel("height (m)")
    axs[0].set_title("Hover through a 4.1 -> 3.2 V discharge (10x speed-up), PID")
    axs[1].set_ylabel("battery (V, loaded)")
    axs[2].set_ylabel("z loop output (units)")
    axs[2].set_xlabel("simulated time (s)")
    for a in axs:
        a.grid(alpha=0.3)
        a.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(d / "thrust_compensation.png", dpi=110)
    plt.close(fig)


def fig_5_3(d):
    p = d / "fig_5_3.csv"
    if not p.exists():
        return
    with open(p, newline="") as f:
        rows = list(csv.DictReader(f))
    fig, axs = plt.subplots(1, 2, figsize=(9, 4), sharey=True)
    titles = {"stock": "(a) stock remap", "scale": "(b) eq 5.2 scale"}
    colors = {"3.2": "tab:red", "3.7": "tab:green", "4.1": "tab:blue"}
    for ax, method in zip(axs, ("stock", "scale")):
        for v, c in colors.items():
            pts = [r for r in rows if r["method"] == method and r["battery_v"] == v]
            x = [int(r["command"]) / 65535 for r in pts]
            y = [int(r["motor_command"]) / 65535 for r in pts]
            ax.plot(x, y, color=c, label=f"{v} V")
        ax.plot([0, 1], [0, 1], color="0.6", lw=0.8, ls=":")
        ax.set_title(titles[method])
        ax.set_xlabel("commanded thrust (fraction)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    axs[0].set_ylabel("motor command (fraction)")
    fig.suptitle("Figure 5.3 through the C core: thrust compensation against battery voltage")
    fig.tight_layout()
    fig.savefig(d / "fig_5_3.png", dpi=110)
    plt.close(fig)


def main():
    d = Path(sys.argv[1] if len(sys.argv) > 1 else "docs/img")
    for axis in AXES:
        step_figure(d, axis)
    hover_figure(d)
    discharge_figure(d)
    fig_5_3(d)
    print("wrote", ", ".join(sorted(p.name for p in d.glob("*.png"))))


if __name__ == "__main__":
    main()
