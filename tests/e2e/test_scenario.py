"""The end-to-end scenario of issue 7, against the real binaries.

Start ``radiod --sim 4`` (recording to a temporary directory), take off all four with crazyctl,
fly a pattern with the Python client, change PID gains in flight, switch one Crazyflie to SGSF,
run the distributed localization, land; then stop radiod and read its MCAP file with the Python
``mcap`` package, checking the topics for poses, setpoints, state, controller changes and
computation.

Binaries: ``RADIOD_BIN`` / ``CRAZYCTL`` or ``target/debug/{radiod,crazyctl}``
(scripts/test-all.sh builds both). Run alone:
``.venv/bin/python -m pytest -q tests/e2e``.
"""

from __future__ import annotations

import json
import os
import subprocess
import time
from collections import Counter
from pathlib import Path

import grpc
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from radiod_client import Fleet, RadiodError
from radiod_client.testing import find_radiod, spawn_radiod
from radiod_client.v1 import computation_pb2

ROOT = Path(__file__).resolve().parents[2]
CFS = ["cf1", "cf2", "cf3", "cf4"]
# The firmware's z gains (table 7.1) with a stiffer kp, written in flight.
Z_GAINS = (-12000.0, -2000.0, -15000.0, 10000.0)


def _crazyctl() -> Path:
    env = os.environ.get("CRAZYCTL")
    if env:
        return Path(env)
    target = os.environ.get("CARGO_TARGET_DIR")
    for base in ([Path(target)] if target else []) + [ROOT / "target"]:
        if (base / "debug" / "crazyctl").is_file():
            return base / "debug" / "crazyctl"
    pytest.skip("crazyctl is not built (cargo build -p crazyctl, or set CRAZYCTL)")


def _ctl(addr: str, *args: str, timeout: float = 180.0) -> str:
    out = subprocess.run(
        [str(_crazyctl()), "--addr", addr, *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env={k: v for k, v in os.environ.items() if not k.startswith("RADIOD_")},
    )
    assert out.returncode == 0, f"crazyctl {args}: exit {out.returncode}\n{out.stderr}"
    return out.stdout


def _poses(fleet: Fleet) -> dict[str, tuple[float, float, float]]:
    batch = fleet.telemetry("all", rate_hz=20).take(1, timeout=10)
    assert batch, "no telemetry"
    return {
        s.cf: (s.pose.position.x, s.pose.position.y, s.pose.position.z) for s in batch[0].states
    }


def test_scenario(tmp_path: Path) -> None:
    if find_radiod() is None:
        pytest.skip("radiod is not built (cargo build -p radiod --bin radiod, or set RADIOD_BIN)")
    crazyctl = _crazyctl()
    assert crazyctl.is_file()
    rec = tmp_path / "recordings"
    with spawn_radiod(sim=4, recording_dir=rec) as daemon:
        addr = daemon.addr
        # Take off all four with crazyctl: it waits until they fly, then releases its lease
        # with HOLD, so they keep hovering for the Python client.
        _ctl(addr, "status", "--wait", "--timeout", "120")
        _ctl(addr, "takeoff", "all", "--height", "0.6")
        status = json.loads(_ctl(addr, "--json", "status"))
        assert [c["state"] for c in status["cfs"]] == ["FLIGHT_STATE_FLYING"] * 4, status

        with Fleet.connect(addr) as fleet, fleet.lease(CFS, end="land") as lease:
            # Fly a pattern: a small square, all four at once, each around its own place.
            start = _poses(fleet)
            # crazyctl returned at FLYING, which means at the height asked for, so the HOLD
            # its lease ended with keeps them there.
            for n in CFS:
                assert abs(start[n][2] - 0.6) < 0.1, (n, start[n])
            for dx, dy in [(0.3, 0.0), (0.3, 0.3), (0.0, 0.3), (0.0, 0.0)]:
                for n in CFS:
                    x, y, z = start[n]
                    lease[n].goto(x + dx, y + dy, z, duration=1.5)
                time.sleep(2.0)
            time.sleep(2.0)  # settle at the start corner
            end = _poses(fleet)
            for n in CFS:
                for a, b in zip(start[n], end[n]):
                    assert abs(a - b) < 0.2, (n, start[n], end[n])

            # Change PID gains in flight (all four), then switch cf4 to SGSF.
            assert fleet.set_pid_gains(CFS, "z", *Z_GAINS) == CFS
            assert lease["cf4"].select_controller("sgsf") == ["cf4"]
            assert fleet["cf4"].controller().active == 3  # CONTROLLER_TYPE_SGSF
            time.sleep(2.0)
            assert all(c.state == 5 for c in fleet.cfs()), fleet.cfs()  # all still FLYING

            # Run the distributed localization over a complete emulated network (or, on a
            # radiod without the Network service, over its configured one: the ring).
            try:
                fleet.set_complete_graph()
            except RadiodError as e:
                if e.code != grpc.StatusCode.UNIMPLEMENTED:
                    raise
            for agent, n in enumerate(CFS):
                lease[n].set_localization_params(
                    step_h=0.01, k1=1.0, k2=1.0, k3=1.0, agent=agent, tdma_slot=agent
                )
            fleet.set_computation_rate(CFS, 100)
            stream = fleet.computation(CFS)
            fleet.set_computation_enabled(CFS, True)
            events = stream.take(40, timeout=15)
            fleet.set_computation_enabled(CFS, False)
            sent = [e for e in events if e.kind == computation_pb2.COMPUTATION_EVENT_KIND_SENT]
            if not sent:
                # Say why: what each vehicle runs, what the network saw, what radiod logged.
                why = [fleet[n].computation() for n in CFS]
                pytest.fail(
                    f"no computation packets in 15 s ({len(events)} events)\n{why}\n"
                    f"{fleet.network_stats()}\n{daemon.log()[-6000:]}"
                )
            assert {e.src for e in sent} <= set(CFS)

            lease.land()
            fleet.wait_state(CFS, ["landed", "ready"], timeout=60)
        assert daemon.stop() == 0, daemon.log()

    files = sorted(rec.glob("*.mcap"))
    assert files, list(rec.iterdir())
    counts: Counter[str] = Counter()
    controller_kinds: dict[str, set[int]] = {}
    gains_written: set[str] = set()
    with open(files[-1], "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _schema, channel, _message, decoded in reader.iter_decoded_messages():
            counts[channel.topic] += 1
            parts = channel.topic.split("/")
            if len(parts) == 4 and parts[3] == "controller":
                controller_kinds.setdefault(parts[2], set()).add(decoded.controller)
                if any(g.index == 2 and g.kp == Z_GAINS[0] for g in decoded.pid_gains):
                    gains_written.add(parts[2])
    for n in CFS:
        for leaf in ["pose", "setpoint", "state", "controller"]:
            assert counts[f"/cf/{n}/{leaf}"] > 0, (n, leaf, counts)
    assert counts["/computation"] > 0, counts
    assert gains_written == set(CFS), controller_kinds
    assert 3 in controller_kinds.get("cf4", set()), controller_kinds  # CONTROLLER_KIND_SGSF
