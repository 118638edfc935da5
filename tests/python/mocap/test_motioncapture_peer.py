"""Real-peer test: libmotioncapture's Python bindings (`motioncapture` on PyPI) read the poses
that `crates/mocap`'s emitter streams over NatNet and over VRPN.

The emitter (`cargo run -p mocap --example emit`) serves two rigid bodies with fixed poses:
cf1 at (1.0, 2.0, 0.5) with identity orientation, cf2 at (-0.5, 0.25, 1.5) yawed +90 deg.
Everything runs on 127.0.0.1. libmotioncapture's calls block without a timeout (its NatNet
constructor waits forever for SERVERINFO), so the client side runs in a child Python process
under a hard timeout: a hang fails the test instead of stalling the run.

NatNet runs unicast: SERVERINFO says "not multicast", and libmotioncapture then binds its data
socket to 0.0.0.0:<data port from SERVERINFO>, where the emitter sends frames. Multicast is not
exercised: it needs a multicast route, which a loopback-only sandbox need not have.
"""

import os
import subprocess
import time
from pathlib import Path

import pytest

pytest.importorskip("motioncapture", reason="pip install -r tests/requirements.txt")
from peers import LoggedProcess, free_port, free_port_pair, run_motioncapture  # noqa: E402

ROOT = Path(__file__).resolve().parents[3]
EXPECTED = {
    "cf1": ((1.0, 2.0, 0.5), (0.0, 0.0, 0.0, 1.0)),
    "cf2": ((-0.5, 0.25, 1.5), (0.0, 0.0, 0.7071067811865476, 0.7071067811865476)),
}
BUILD_TIMEOUT_S = 900
READY_TIMEOUT_S = 20


@pytest.fixture(scope="session")
def emit_bin():
    path = os.environ.get("MOCAP_EMIT")
    if path:
        return Path(path)
    target = Path(os.environ.get("CARGO_TARGET_DIR", ROOT / "target"))
    subprocess.run(
        ["cargo", "build", "-q", "-p", "mocap", "--example", "emit"],
        cwd=ROOT,
        check=True,
        timeout=BUILD_TIMEOUT_S,
    )
    exe = target / "debug" / "examples" / "emit"
    assert exe.exists(), exe
    return exe


def start_emitter(exe, args):
    return LoggedProcess([exe, *args, "--duration-s", "60"], "ready", READY_TIMEOUT_S, "emitter")


def run_client(kind, cfg, emitter):
    return run_motioncapture(kind, cfg, emitter, want=len(EXPECTED), seconds=10)["bodies"]


def check_bodies(seen):
    assert set(seen) == set(EXPECTED), seen
    for name, (pos, quat) in EXPECTED.items():
        got = seen[name]
        assert got["pos"] == pytest.approx(pos, abs=1e-6), name
        q = got["quat"]
        # q and -q are the same rotation.
        if sum(a * b for a, b in zip(q, quat)) < 0:
            q = [-v for v in q]
        assert q == pytest.approx(quat, abs=1e-6), name


@pytest.mark.parametrize("version", ["3.0", "3.1", "4.0", "4.1"])
def test_natnet_unicast(emit_bin, version):
    cmd, data = free_port_pair()
    em = start_emitter(
        emit_bin,
        ["--natnet", f"127.0.0.1:{cmd}", "--natnet-data-port", str(data),
         "--natnet-version", version],
    )
    try:
        seen = run_client(
            "optitrack",
            {"hostname": "127.0.0.1", "port_command": str(cmd), "interface_ip": "127.0.0.1"},
            em,
        )
        check_bodies(seen)
        assert "natnet: client 127.0.0.1" in em.log()
        # The real client's own packets (NAT_CONNECT, NAT_REQUEST_MODELDEF) all decoded.
        assert "bad command" not in em.log(), em.log()
    finally:
        em.stop()


def wait_for(em, text, timeout_s=3.0):
    deadline = time.time() + timeout_s
    while text not in em.log() and time.time() < deadline:
        time.sleep(0.05)
    return text in em.log()


@pytest.mark.parametrize(
    "style,prefix,extra,log_line",
    [
        ("udp-then-tcp-callback", "", [], "vrpn: called back"),
        # As real VRPN servers do: tracker reports over UDP to the port the client announced.
        ("udp-then-tcp-callback, reports over udp", "", ["--vrpn-udp"], "vrpn: called back"),
        ("tcp-only", "tcp://", [], "vrpn: accepted"),
    ],
)
def test_vrpn(emit_bin, style, prefix, extra, log_line):
    port = free_port()
    em = start_emitter(emit_bin, ["--vrpn", f"127.0.0.1:{port}", *extra])
    try:
        seen = run_client("vrpn", {"hostname": f"{prefix}127.0.0.1:{port}"}, em)
        check_bodies(seen)
        assert wait_for(em, log_line), f"{style}: connection style not used\n{em.log()}"
        assert "cookie ok" in em.log()
        # The client has exited, so the emitter logs the session's counters on close: every
        # message the real client sent (its name tables, pings) decoded and none was refused.
        assert wait_for(em, " closed: "), em.log()
        closed = [l for l in em.log().splitlines() if " closed: " in l][-1]
        assert "rejected=0" in closed and "unknown_type=0" in closed, closed
        if extra:
            assert "udp_sent=0" not in closed, closed
    finally:
        em.stop()
