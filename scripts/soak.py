#!/usr/bin/env python3
"""Soak bench: a long `radiod --sim N` run, sampling the daemon's RSS, threads and open files.

What runs (docs/BENCHMARKS.md, "Soak"):

- `radiod --sim 16` (recording on) started by this script;
- a pilot client holding a lease on every Crazyflie: takes off, runs the distributed
  localization on the agents the sim configures (the first eight), and flies each vehicle
  round a square of its own (absolute go-tos from where it hovers), for the whole run;
- three subscriber clients, each in a loop: connect (a new channel), open telemetry, fleet
  watch, log, console and computation streams, read them for 10-60 s (seeded), then either
  cancel them and close, or drop the channel without cancelling anything; pause; again;
- every `--interval` seconds a sample from /proc/PID: VmRSS (and its RssAnon and RssFile
  parts), Threads, the entries of fd/, utime+stime; written to the CSV as it is taken.

The vehicles fly on a `--battery-mah` pack (6000 mAh by default) so that the fleet flies the
whole run. To find which part of the load grows, parts can be switched off: `--subscribers N`,
`--ground` (no takeoff, no go-tos), `--no-gotos` (hover), `--no-localization`, `--no-record`.

At the end it fits a least-squares line to each series after `--warmup-minutes` and prints
slope +- standard error, with the bounds:

- RSS: the slope + 2 SE of its anonymous part (RssAnon: the heap and the stacks) under
  `--rss-bound-kb-per-min` (default 16 kB/min, i.e. under 1 MB per hour or 23 MB per day of
  running: a leak per stream, per client or per recorded chunk would be far above it). The
  rest of VmRSS is file pages, the binary's code as the kernel keeps it in memory: it can
  grow only to the binary's size and the kernel takes it back under pressure, so its slope
  says nothing about the daemon (it is fitted and printed too);
- threads and open files: the fitted change over the window (slope x window + 2 SE x window)
  under 1, i.e. not one thread or file more per run.

Exit status 0 when every bound holds, 1 when one does not, 2 when the run itself failed.

    nice -n 5 python scripts/soak.py --radiod target/release/radiod --minutes 60 \
        --csv /tmp/soak.csv
"""

from __future__ import annotations

import argparse
import asyncio
import csv
import json
import math
import os
import platform
import random
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "clients" / "python" / "src"))

from radiod_client import Fleet, RadiodError  # noqa: E402
from radiod_client.aio import AsyncFleet  # noqa: E402
from radiod_client.testing import spawn_radiod  # noqa: E402

CLK_TCK = os.sysconf("SC_CLK_TCK")
# The localization's exchange rate: steady load, below what fills four vehicles' downlink on
# one radio beside telemetry and log blocks (at 100 Hz parameter replies time out there).
COMPUTATION_HZ = 25
# The simulated battery the soak flies on (mAh): the thesis's 240 mAh pack reaches
# battery_warn_v about 4 minutes after takeoff, and the fleet lands; 6000 mAh lasts the hour
# with room to spare (radiod --battery-mah changes the capacity only, not the mass).
SOAK_BATTERY_MAH = 6000.0


# -- /proc -----------------------------------------------------------------------------------


@dataclass
class Sample:
    t_s: float
    rss_kb: int
    # VmRSS's two parts: anonymous memory (the heap, stacks) and file pages (the binary's
    # code and data as they are first touched, which grows towards the text size and stops).
    rss_anon_kb: int
    rss_file_kb: int
    threads: int
    fds: int
    cpu_s: float
    load1: float


def sample(pid: int, t0: float) -> Sample:
    """One reading of the process's memory, threads, open files and CPU time."""
    rss = anon = file = threads = 0
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                rss = int(line.split()[1])
            elif line.startswith("RssAnon:"):
                anon = int(line.split()[1])
            elif line.startswith("RssFile:"):
                file = int(line.split()[1])
            elif line.startswith("Threads:"):
                threads = int(line.split()[1])
    fds = len(os.listdir(f"/proc/{pid}/fd"))
    with open(f"/proc/{pid}/stat") as f:
        # Fields after the command name (which may hold spaces) start after the last ')'.
        rest = f.read().rsplit(")", 1)[1].split()
    cpu = (int(rest[11]) + int(rest[12])) / CLK_TCK  # utime, stime
    return Sample(time.monotonic() - t0, rss, anon, file, threads, fds, cpu,
                  os.getloadavg()[0])


# -- the fit ---------------------------------------------------------------------------------


@dataclass
class Fit:
    slope: float  # per minute
    se: float  # standard error of the slope, per minute
    n: int


def fit(ts_min: list[float], ys: list[float]) -> Fit:
    """Ordinary least squares y = a + b t; b and its standard error."""
    n = len(ts_min)
    if n < 3:
        return Fit(float("nan"), float("nan"), n)
    mt = sum(ts_min) / n
    my = sum(ys) / n
    sxx = sum((t - mt) ** 2 for t in ts_min)
    if sxx == 0:
        return Fit(float("nan"), float("nan"), n)
    b = sum((t - mt) * (y - my) for t, y in zip(ts_min, ys)) / sxx
    a = my - b * mt
    resid = sum((y - a - b * t) ** 2 for t, y in zip(ts_min, ys))
    se = math.sqrt(resid / (n - 2) / sxx)
    return Fit(b, se, n)


# -- clients ---------------------------------------------------------------------------------


@dataclass
class Counters:
    lock: threading.Lock = field(default_factory=threading.Lock)
    cycles: int = 0
    dropped_channels: int = 0
    messages: int = 0
    errors: list[str] = field(default_factory=list)
    laps: int = 0

    def error(self, who: str, e: BaseException) -> None:
        with self.lock:
            if len(self.errors) < 50:
                self.errors.append(f"{who}: {type(e).__name__}: {e}")


async def count(stream, box: list[int]) -> None:  # type: ignore[no-untyped-def]
    async for _ in stream:
        box[0] += 1


async def subscriber(
    idx: int, addr: str, names: list[str], stop: threading.Event, c: Counters, seed: int
) -> None:
    rng = random.Random(seed * 1000 + idx)
    while not stop.is_set():
        hold = rng.uniform(10.0, 60.0)
        pick = rng.sample(names, k=min(4, len(names)))
        try:
            fleet = await AsyncFleet.connect(addr, timeout=10.0)
        except Exception as e:  # noqa: BLE001 (counted; the loop goes on)
            c.error(f"subscriber {idx} connect", e)
            await asyncio.sleep(1.0)
            continue
        streams = [
            fleet.telemetry(None, 10),
            fleet.watch(None),
            fleet.log(pick, ["pm.vbat", "stabilizer.roll"], 10),
            fleet.console(None, 8),
            fleet.computation(None, True),
        ]
        box = [0]
        tasks = [asyncio.ensure_future(count(s, box)) for s in streams]
        deadline = time.monotonic() + hold
        while time.monotonic() < deadline and not stop.is_set():
            await asyncio.sleep(0.5)
        vanish = rng.random() < 0.5
        if not vanish:
            for s in streams:
                s.cancel()
        for t in tasks:
            t.cancel()
        for t in tasks:
            try:
                await t
            except asyncio.CancelledError:
                pass
            except RadiodError as e:
                c.error(f"subscriber {idx} stream", e)
        try:
            await fleet.close()
        except Exception as e:  # noqa: BLE001
            c.error(f"subscriber {idx} close", e)
        with c.lock:
            c.cycles += 1
            c.dropped_channels += int(vanish)
            c.messages += box[0]
        await asyncio.sleep(rng.uniform(0.5, 5.0))


def retry(c: Counters, what: str, call, attempts: int = 5, fatal: bool = True) -> None:  # type: ignore[no-untyped-def]
    """A configuration call the run needs, tried a bounded number of times (a busy machine can
    make a parameter write time out); the last failure is raised if `fatal`."""
    for i in range(attempts):
        try:
            call()
            return
        except RadiodError as e:
            c.error(f"pilot {what} (attempt {i + 1})", e)
            if i == attempts - 1:
                if fatal:
                    raise
                return
            time.sleep(1.0)


@dataclass
class Parts:
    """Which parts of the load run (each switch turns one off, to find what grows)."""

    fly: bool = True
    gotos: bool = True
    localization: bool = True


def pilot(addr: str, stop: threading.Event, flying: threading.Event, c: Counters,
          parts: Parts) -> None:
    """Take off, start the localization, fly squares until told to stop, land (each step
    only if `parts` has it)."""
    side = 0.3
    corners = [(side, 0.0), (side, side), (0.0, side), (0.0, 0.0)]
    with Fleet.connect(addr) as f:
        f.wait_ready(timeout=300)
        cfs = f.cfs()
        names = [cf.name for cf in cfs]
        agents = [cf for cf in cfs if cf.HasField("agent")] if parts.localization else []
        with f.lease(names, end="land") as lease:
            home = {}
            if parts.fly:
                lease.takeoff(height=0.8)
                f.wait_state(names, "flying", timeout=120)
                # Each vehicle's square starts where it hovers (absolute go-tos: relative ones
                # are taken from the measured pose, so a long run of them would drift).
                batch = f.telemetry(None, 10).take(1, timeout=10)
                if not batch:
                    raise RuntimeError("no telemetry batch after takeoff")
                home = {
                    st.cf: (st.pose.position.x, st.pose.position.y) for st in batch[0].states
                }
            for cf in agents:
                retry(c, f"localization params {cf.name}", lambda cf=cf: lease[cf.name]
                      .set_localization_params(step_h=0.01, k1=1.0, k2=1.0, k3=1.0,
                                               agent=cf.agent, tdma_slot=cf.agent % 8))
            an = [cf.name for cf in agents]
            if an:
                retry(c, "computation rate", lambda: f.set_computation_rate(an, COMPUTATION_HZ, lease=lease))
                retry(c, "computation on", lambda: f.set_computation_enabled(an, True, lease=lease))
            flying.set()
            if not (parts.fly and parts.gotos):
                stop.wait()
            leg = 0
            while not stop.is_set():
                dx, dy = corners[leg % 4]
                for n in names:
                    x0, y0 = home[n]
                    try:
                        lease[n].goto(x0 + dx, y0 + dy, 0.8, duration=2.0)
                    except RadiodError as e:
                        c.error(f"pilot goto {n}", e)
                leg += 1
                if leg % 4 == 0:
                    with c.lock:
                        c.laps += 1
                stop.wait(2.5)
            if an:
                retry(c, "computation off",
                      lambda: f.set_computation_enabled(an, False, lease=lease), fatal=False)
            if parts.fly:
                lease.land()
                f.wait_state(names, ["landed", "ready"], timeout=120)


# -- the run ---------------------------------------------------------------------------------


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--minutes", type=float, default=60.0, help="length of the sampled run")
    p.add_argument("--csv", required=True, type=Path, help="where to write the samples")
    p.add_argument("--radiod", type=Path, default=ROOT / "target" / "release" / "radiod")
    p.add_argument("--sim", type=int, default=16)
    p.add_argument("--interval", type=float, default=10.0, help="seconds between samples")
    p.add_argument("--warmup-minutes", type=float, default=None,
                   help="left out of the fit (default: 10%% of the run, at most 5 min)")
    p.add_argument("--rss-bound-kb-per-min", type=float, default=16.0)
    p.add_argument("--recording-dir", type=Path, default=None,
                   help="where radiod records (default: a temporary directory, removed)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--no-record", action="store_true",
                   help="run without the recording (a control run, to see what it costs)")
    p.add_argument("--json", type=Path, default=None, help="also write the summary as JSON")
    # Parts switched off one at a time, to find which one grows (docs/BENCHMARKS.md, "Soak").
    p.add_argument("--subscribers", type=int, default=3,
                   help="subscriber clients (0: none)")
    p.add_argument("--ground", action="store_true",
                   help="the fleet stays on the ground: no takeoff and no go-tos (the "
                        "lease and the localization still run)")
    p.add_argument("--no-gotos", action="store_true",
                   help="the fleet takes off and hovers: no go-tos")
    p.add_argument("--no-localization", action="store_true",
                   help="no localization parameters, no computation")
    p.add_argument("--profile", default=None,
                   help="radiod's simulated vehicle profile (default: radiod's own)")
    p.add_argument("--battery-mah", type=float, default=SOAK_BATTERY_MAH,
                   help="the simulated battery's capacity (radiod --battery-mah; default "
                        f"{SOAK_BATTERY_MAH:.0f}, so the fleet flies the whole run; 0: the "
                        "profile's own)")
    args = p.parse_args()
    parts = Parts(fly=not args.ground, gotos=not args.no_gotos,
                  localization=not args.no_localization)
    extra: list[str] = []
    if args.profile:
        extra += ["--profile", args.profile]
    if args.battery_mah > 0:
        extra += ["--battery-mah", f"{args.battery_mah:g}"]
    warmup = args.warmup_minutes
    if warmup is None:
        warmup = min(5.0, args.minutes * 0.1)
    if not args.radiod.is_file():
        print(f"no radiod at {args.radiod}: cargo build --release -p radiod", file=sys.stderr)
        return 2

    tmp = None
    rec_dir = args.recording_dir
    if rec_dir is None:
        tmp = tempfile.TemporaryDirectory(prefix="radiod-soak-")
        rec_dir = Path(tmp.name)
    c = Counters()
    stop = threading.Event()
    flying = threading.Event()
    samples: list[Sample] = []
    args.csv.parent.mkdir(parents=True, exist_ok=True)
    with spawn_radiod(sim=args.sim, binary=args.radiod, recording_dir=rec_dir,
                      record=not args.no_record, seed=args.seed, ready_timeout=120,
                      extra_args=extra) as d:
        pid = d.process.pid
        t0 = time.monotonic()
        pilot_err: list[BaseException] = []

        def run_pilot() -> None:
            try:
                pilot(d.addr, stop, flying, c, parts)
            except BaseException as e:  # noqa: BLE001 (reported below)
                pilot_err.append(e)
                flying.set()

        pt = threading.Thread(target=run_pilot, name="pilot")
        pt.start()
        flying.wait(timeout=600)
        if pilot_err or not flying.is_set():
            stop.set()
            pt.join(timeout=180)
            print(f"the pilot failed: {pilot_err}\n{d.log()[-4000:]}", file=sys.stderr)
            return 2
        with Fleet.connect(d.addr) as f:
            names = f.names()

        def run_sub(i: int) -> None:
            asyncio.run(subscriber(i, d.addr, names, stop, c, args.seed))

        subs = [threading.Thread(target=run_sub, args=(i,), name=f"sub{i}")
                for i in range(args.subscribers)]
        for s in subs:
            s.start()
        t0 = time.monotonic()
        end = t0 + args.minutes * 60.0
        with open(args.csv, "w", newline="") as out:
            w = csv.writer(out)
            w.writerow(["t_s", "rss_kb", "rss_anon_kb", "rss_file_kb", "threads", "fds",
                        "cpu_s", "load1",
                        "client_cycles", "laps"])
            while True:
                if d.process.poll() is not None:
                    print(f"radiod exited with {d.process.returncode}:\n{d.log()[-4000:]}",
                          file=sys.stderr)
                    stop.set()
                    return 2
                s = sample(pid, t0)
                samples.append(s)
                with c.lock:
                    cycles, laps = c.cycles, c.laps
                w.writerow([f"{s.t_s:.1f}", s.rss_kb, s.rss_anon_kb, s.rss_file_kb,
                            s.threads, s.fds, f"{s.cpu_s:.2f}",
                            f"{s.load1:.2f}", cycles, laps])
                out.flush()
                now = time.monotonic()
                if now >= end or pilot_err:
                    break
                time.sleep(min(args.interval, max(0.0, end - now)))
        stop.set()
        for s in subs:
            s.join(timeout=120)
        pt.join(timeout=180)
        recordings = [(r.name, r.stat().st_size) for r in d.recordings()]
        code = d.stop()
    if tmp is not None:
        tmp.cleanup()

    win = [s for s in samples if s.t_s >= warmup * 60.0]
    tm = [s.t_s / 60.0 for s in win]
    span = (tm[-1] - tm[0]) if len(tm) > 1 else 0.0
    rss = fit(tm, [s.rss_kb for s in win])
    anon = fit(tm, [s.rss_anon_kb for s in win])
    file = fit(tm, [s.rss_file_kb for s in win])
    thr = fit(tm, [s.threads for s in win])
    fds = fit(tm, [s.fds for s in win])
    cpu = (samples[-1].cpu_s - samples[0].cpu_s) / max(1e-9, samples[-1].t_s - samples[0].t_s)
    rss_ok = anon.slope + 2 * anon.se < args.rss_bound_kb_per_min
    thr_ok = (thr.slope + 2 * thr.se) * span < 1.0
    fds_ok = (fds.slope + 2 * fds.se) * span < 1.0
    summary = {
        "minutes": args.minutes,
        "sim": args.sim,
        "record": not args.no_record,
        "parts": {"fly": parts.fly, "gotos": parts.gotos, "localization": parts.localization,
                  "subscribers": args.subscribers},
        "radiod_args": extra,
        "samples": len(samples),
        "warmup_minutes": warmup,
        "rss_kb": {"start": samples[0].rss_kb, "after_warmup": win[0].rss_kb if win else None,
                   "end": samples[-1].rss_kb, "max": max(s.rss_kb for s in samples),
                   "slope_kb_per_min": rss.slope, "se_kb_per_min": rss.se,
                   "bound_kb_per_min": args.rss_bound_kb_per_min,
                   "ok": rss_ok, "bound_on": "rss_anon_kb"},
        "rss_anon_kb": {"start": samples[0].rss_anon_kb, "end": samples[-1].rss_anon_kb,
                        "slope_kb_per_min": anon.slope, "se_kb_per_min": anon.se},
        "rss_file_kb": {"start": samples[0].rss_file_kb, "end": samples[-1].rss_file_kb,
                        "slope_kb_per_min": file.slope, "se_kb_per_min": file.se},
        "threads": {"min": min(s.threads for s in win), "max": max(s.threads for s in win),
                    "slope_per_min": thr.slope, "se_per_min": thr.se, "ok": thr_ok},
        "fds": {"min": min(s.fds for s in win), "max": max(s.fds for s in win),
                "slope_per_min": fds.slope, "se_per_min": fds.se, "ok": fds_ok},
        "cpu_cores": cpu,
        "load1": {"min": min(s.load1 for s in samples), "max": max(s.load1 for s in samples),
                  "mean": sum(s.load1 for s in samples) / len(samples)},
        "client_cycles": c.cycles,
        "client_channels_dropped": c.dropped_channels,
        "client_messages": c.messages,
        "laps": c.laps,
        "client_errors": c.errors,
        "recordings": recordings,
        "radiod_exit": code,
        "machine": {"nproc": os.cpu_count(), "cpu": cpu_model(), "kernel": platform.release()},
    }
    text = json.dumps(summary, indent=2)
    print(text)
    if args.json:
        args.json.write_text(text + "\n")
    print(
        f"RSS {samples[0].rss_kb / 1024:.1f} -> {samples[-1].rss_kb / 1024:.1f} MB, "
        f"slope {rss.slope:+.2f} +- {rss.se:.2f} kB/min: anonymous {anon.slope:+.2f} +- "
        f"{anon.se:.2f} (bound {args.rss_bound_kb_per_min}: {'ok' if rss_ok else 'FAIL'}), "
        f"file {file.slope:+.2f} +- {file.se:.2f}; threads {summary['threads']['min']}-"
        f"{summary['threads']['max']} ({'ok' if thr_ok else 'FAIL'}); fds "
        f"{summary['fds']['min']}-{summary['fds']['max']} ({'ok' if fds_ok else 'FAIL'})"
    )
    if pilot_err:
        print(f"the pilot failed: {pilot_err[0]!r}", file=sys.stderr)
        return 2
    return 0 if (rss_ok and thr_ok and fds_ok) else 1


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


if __name__ == "__main__":
    sys.exit(main())
