#!/usr/bin/env python3
"""Stream-limits bench: thousands of never-read telemetry streams against `radiod --sim 4`.

Phases (docs/BENCHMARKS.md, "Streams under load"):

1. baseline (`--baseline-s`): the daemon alone with one probe client;
2. load: a child process opens `--streams` StreamState calls spread over `--connections`
   HTTP/2 connections (one TCP connection each), reads none of them, and holds them for
   `--hold-s`; it reports how many radiod accepted and how many it refused, and with which
   status;
3. after: the child is killed with SIGKILL (a client that dies, nothing cancelled), and the
   daemon is watched for `--after-s`;
4. phases 2 and 3 again, `--rounds` times in all.

Throughout, a probe client (its own connection, opened before the load) reads a 50 Hz
telemetry stream: each batch carries, per Crazyflie, the time radiod built it and the time of
the pose the session holds (`pose_time`), both on radiod's clock, so their difference is the
age of the pose the session acts on when the batch was built. RSS and CPU time come from
/proc/PID every second.

It checks the two claims of issue 14: memory returns near its baseline once the heavy client
is gone (RSS after, at the end, within `--rss-slack-mb` or 10 % of the baseline, whichever is
more), and the mocap path does not slow under API load (the age's p99 during the load within
`--age-slack-ms` of the baseline's p99, and its maximum under the 200 ms staleness limit).
Exit status 0 when both hold, 1 when one does not, 2 when the run failed.

    python scripts/streams-bench.py --radiod target/release/radiod
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "clients" / "python" / "src"))

CLK_TCK = os.sysconf("SC_CLK_TCK")
STALE_MS = 200.0  # [safety] mocap_stale_ms's default: the session acts on an older pose


def proc_sample(pid: int) -> tuple[int, float]:
    """(VmRSS in kB, utime + stime in s) of `pid`."""
    rss = 0
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                rss = int(line.split()[1])
    with open(f"/proc/{pid}/stat") as f:
        rest = f.read().rsplit(")", 1)[1].split()
    return rss, (int(rest[11]) + int(rest[12])) / CLK_TCK


def pct(xs: list[float], q: float) -> float:
    if not xs:
        return float("nan")
    s = sorted(xs)
    return s[min(len(s) - 1, int(round(q * (len(s) - 1))))]


# -- the load (a child process, so that it can die like a crashed client) ----------------------


async def load(addr: str, streams: int, connections: int, rate_hz: int, settle_s: float) -> None:
    import grpc

    from radiod_client.v1 import telemetry_pb2, telemetry_pb2_grpc

    channels = [
        # A local subchannel pool per channel: one TCP connection each (grpc shares them
        # between channels to the same address otherwise).
        grpc.aio.insecure_channel(addr, options=[("grpc.use_local_subchannel_pool", 1)])
        for _ in range(connections)
    ]
    for ch in channels:
        await asyncio.wait_for(ch.channel_ready(), 30)
    calls = []
    # Connection by connection, so that the first ones meet the per-connection cap and the
    # later ones the total.
    for i in range(streams):
        stub = telemetry_pb2_grpc.TelemetryStub(channels[i * connections // streams])
        calls.append(stub.StreamState(telemetry_pb2.StreamStateRequest(rate_hz=rate_hz)))
        if i % 50 == 49:
            await asyncio.sleep(0.05)  # let the calls start in order
    # A refused call ends at once with its status; an accepted one stays open.
    await asyncio.sleep(settle_s)
    codes: dict[str, int] = {}
    messages: dict[str, str] = {}
    open_ = 0
    for c in calls:
        if c.done():
            code = (await c.code()).name
            codes[code] = codes.get(code, 0) + 1
            messages.setdefault(code, await c.details() or "")
        else:
            open_ += 1
    print(json.dumps({"open": open_, "ended": codes, "messages": messages}), flush=True)
    # Hold them, never reading, until killed.
    await asyncio.sleep(1e9)


# -- the probe -------------------------------------------------------------------------------


class Probe:
    """Mocap ages from a 50 Hz telemetry stream, tagged with the phase they fell in."""

    def __init__(self, addr: str) -> None:
        from radiod_client import Fleet

        self.fleet = Fleet.connect(addr)
        self.phase = "warmup"
        self.ages: dict[str, list[float]] = {}
        self.lock = threading.Lock()
        self.stream = self.fleet.telemetry(None, 50)
        self.thread = threading.Thread(target=self._run, name="probe", daemon=True)
        self.thread.start()

    def _run(self) -> None:
        for batch in self.stream:
            t = batch.time.seconds + batch.time.nanos * 1e-9
            with self.lock:
                box = self.ages.setdefault(self.phase, [])
                for st in batch.states:
                    if st.HasField("pose_time"):
                        pt = st.pose_time.seconds + st.pose_time.nanos * 1e-9
                        box.append((t - pt) * 1e3)

    def set_phase(self, p: str) -> None:
        with self.lock:
            self.phase = p

    def close(self) -> None:
        self.stream.cancel()
        self.thread.join(timeout=5)
        self.fleet.close()


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--radiod", type=Path, default=ROOT / "target" / "release" / "radiod")
    p.add_argument("--sim", type=int, default=4)
    p.add_argument("--streams", type=int, default=2000)
    p.add_argument("--connections", type=int, default=25)
    p.add_argument("--rate-hz", type=int, default=10, help="each load stream's rate")
    p.add_argument("--baseline-s", type=float, default=30.0)
    p.add_argument("--hold-s", type=float, default=60.0)
    p.add_argument("--after-s", type=float, default=30.0)
    p.add_argument("--rounds", type=int, default=2,
                   help="load and kill this many times (a second round that grows no further "
                        "is the allocator keeping freed memory, not a leak)")
    p.add_argument("--rss-slack-mb", type=float, default=5.0)
    p.add_argument("--age-slack-ms", type=float, default=10.0)
    p.add_argument("--json", type=Path, default=None, help="also write the summary as JSON")
    p.add_argument("--worker", nargs=3, metavar=("ADDR", "STREAMS", "CONNECTIONS"),
                   help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.worker:
        addr, n, k = args.worker
        asyncio.run(load(addr, int(n), int(k), args.rate_hz, 3.0))
        return 0

    from radiod_client.testing import spawn_radiod

    if not args.radiod.is_file():
        print(f"no radiod at {args.radiod}: cargo build --release -p radiod", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory(prefix="radiod-streams-") as tmp, spawn_radiod(
        sim=args.sim, binary=args.radiod, recording_dir=Path(tmp), ready_timeout=120
    ) as d:
        from radiod_client import Fleet

        with Fleet.connect(d.addr) as f:
            f.wait_ready(timeout=120)
        pid = d.process.pid
        probe = Probe(d.addr)
        rows: list[tuple[str, float, int, float]] = []
        stop = threading.Event()
        phase = ["warmup"]

        def sampler() -> None:
            t0 = time.monotonic()
            while not stop.is_set():
                rss, cpu = proc_sample(pid)
                rows.append((phase[0], time.monotonic() - t0, rss, cpu))
                stop.wait(1.0)

        st = threading.Thread(target=sampler, name="sampler", daemon=True)
        time.sleep(5.0)  # the first batches, the allocator's first arenas
        st.start()

        def set_phase(name: str) -> None:
            phase[0] = name
            probe.set_phase(name)

        set_phase("baseline")
        time.sleep(args.baseline_s)
        opened_rounds = []
        for rnd in range(1, args.rounds + 1):
            set_phase(f"load{rnd}")
            child = subprocess.Popen(
                [sys.executable, __file__, "--rate-hz", str(args.rate_hz), "--worker", d.addr,
                 str(args.streams), str(args.connections)],
                stdout=subprocess.PIPE, text=True,
            )
            assert child.stdout is not None
            line = child.stdout.readline()
            if not line:
                stop.set()
                print(f"the load process failed (exit {child.wait()})", file=sys.stderr)
                return 2
            opened_rounds.append(json.loads(line))
            time.sleep(args.hold_s)
            child.send_signal(signal.SIGKILL)
            child.wait()
            set_phase(f"after{rnd}")
            time.sleep(args.after_s)
        stop.set()
        st.join(timeout=5)
        probe.close()
        exited = d.process.poll()

    def phase_rows(name: str) -> list[tuple[str, float, int, float]]:
        return [r for r in rows if r[0] == name]

    def cpu_cores(rs: list[tuple[str, float, int, float]]) -> float:
        return (rs[-1][3] - rs[0][3]) / max(1e-9, rs[-1][1] - rs[0][1]) if len(rs) > 1 else 0.0

    base = phase_rows("baseline")
    rounds = []
    for i, opened in enumerate(opened_rounds, start=1):
        during, after = phase_rows(f"load{i}"), phase_rows(f"after{i}")
        rounds.append({
            "accepted": opened["open"],
            "refused": opened["ended"],
            "refused_messages": opened["messages"],
            "rss_mb_during_max": max(r[2] for r in during) / 1024,
            "rss_mb_after_end": after[-1][2] / 1024,
            "cpu_cores_load": cpu_cores(during),
            "cpu_cores_after": cpu_cores(after),
        })
    ages = dict(probe.ages)

    def age_stats(v: list[float]) -> dict[str, float]:
        return {"n": len(v), "p50": pct(v, 0.5), "p99": pct(v, 0.99), "max": max(v, default=0.0)}

    summary = {
        "streams_asked": args.streams,
        "connections": args.connections,
        "rate_hz": args.rate_hz,
        "rss_mb_baseline": base[-1][2] / 1024,
        "cpu_cores_baseline": cpu_cores(base),
        "rounds": rounds,
        "mocap_age_ms": {k: age_stats(v) for k, v in ages.items() if k != "warmup"},
        "radiod_exit": exited,
        "machine": {"nproc": os.cpu_count(), "load1": os.getloadavg()[0]},
    }
    b_rss = summary["rss_mb_baseline"]
    last = rounds[-1]
    rss_ok = last["rss_mb_after_end"] <= b_rss + max(args.rss_slack_mb, 0.1 * b_rss)
    ab = summary["mocap_age_ms"].get("baseline", {})
    loads = [v for k, v in summary["mocap_age_ms"].items() if k.startswith("load")]
    age_ok = bool(ab and loads) and all(
        al["p99"] <= ab["p99"] + args.age_slack_ms and al["max"] < STALE_MS for al in loads
    )
    summary["rss_ok"] = rss_ok
    summary["age_ok"] = age_ok
    text = json.dumps(summary, indent=2)
    print(text)
    if args.json:
        args.json.write_text(text + "\n")
    return 0 if (rss_ok and age_ok) else 1


if __name__ == "__main__":
    sys.exit(main())
