"""crazyflow's real-time factor on the sizes of sim's firmware bench, one line per mode.

Run by scripts/crazyflow-bench.sh inside its own venv (crazyflow 0.4.0 from PyPI, JAX on CPU),
right after `cargo bench -p sim --bench firmware`, so that both are measured on the same machine
under the same load. Each size is measured in crazyflow's modes and the best is its figure:

- `drones`: one world holding N drones, stepped in chunks of one simulated second
  (`Sim.step(n_steps=freq)`, a jitted `lax.scan`) and in chunks of 10 steps;
- `worlds`: N worlds of one drone each (crazyflow's batched mode; no shared scene).

Defaults are crazyflow's: first-principles dynamics, explicit Euler at 500 Hz, its Mellinger
controller; the drones hold a 1 m position setpoint (state control) from the start. The
real-time factor is simulated seconds per wall second, the best of REPS runs after a warm-up
(the warm-up also compiles). Output lines: `crazyflow vehicles=N mode=M chunk=K rtf=X
mean_z_m=Z`, Z the drones' mean height at the end (1 m when they all hold the setpoint).
"""

from __future__ import annotations

import argparse
import os
import time

import jax
import numpy as np
from crazyflow.control import Control
from crazyflow.sim import Sim


def measure(n_worlds: int, n_drones: int, chunk: int, reps: int, freq: int) -> tuple[float, float]:
    sim = Sim(n_worlds=n_worlds, n_drones=n_drones, control=Control.state, freq=freq, device="cpu")
    sim.reset()
    cmd = np.zeros((n_worlds, n_drones, 16), dtype=np.float32)
    cmd[..., 2] = 1.0  # z = 1 m
    cmd[..., 12] = 1.0  # qw: level
    sim.state_control(cmd)
    calls = max(1, freq // chunk)  # one simulated second per run
    # Warm-up: the first call compiles, and so does the second (the first one's output marks
    # the MuJoCo data stale, a static field, so the step is traced again once).
    for _ in range(2 * calls):
        sim.step(chunk)
    jax.block_until_ready(sim.data.states.pos)
    best = float("inf")
    for _ in range(reps):
        t0 = time.perf_counter()
        for _ in range(calls):
            sim.step(chunk)
        jax.block_until_ready(sim.data.states.pos)
        best = min(best, time.perf_counter() - t0)
    # Reported, not enforced: drones packed in one world can collide (crazyflow's grid).
    z = float(np.asarray(sim.data.states.pos)[..., 2].mean())
    sim.close()
    return (calls * chunk / freq) / best, z


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="1,50,200,1000")
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--freq", type=int, default=500, help="crazyflow's step rate (Hz)")
    args = ap.parse_args()
    print(f"crazyflow jax {jax.__version__} devices {jax.devices()} cpus {os.cpu_count()}")
    for n in (int(s) for s in args.sizes.split(",")):
        for mode, worlds, drones, chunk in (
            ("drones", 1, n, args.freq),
            ("drones", 1, n, 10),
            ("worlds", n, 1, args.freq),
        ):
            if mode == "worlds" and n == 1:
                continue  # the same as one world of one drone
            rtf, z = measure(worlds, drones, chunk, args.reps, args.freq)
            print(
                f"crazyflow vehicles={n} mode={mode} chunk={chunk} rtf={rtf:.2f} mean_z_m={z:.2f}",
                flush=True,
            )


if __name__ == "__main__":
    main()
