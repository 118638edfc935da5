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

import json
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

pytest.importorskip("motioncapture", reason="pip install -r tests/requirements.txt")

ROOT = Path(__file__).resolve().parents[3]
EXPECTED = {
    "cf1": ((1.0, 2.0, 0.5), (0.0, 0.0, 0.0, 1.0)),
    "cf2": ((-0.5, 0.25, 1.5), (0.0, 0.0, 0.7071067811865476, 0.7071067811865476)),
}
BUILD_TIMEOUT_S = 900
READY_TIMEOUT_S = 20
CLIENT_TIMEOUT_S = 30

# Runs in a child process: connect, collect bodies over several frames, print them as JSON.
CLIENT = r"""
import json, sys, time
import motioncapture
kind, cfg = sys.argv[1], json.loads(sys.argv[2])
mc = motioncapture.connect(kind, cfg)
seen = {}
deadline = time.time() + float(sys.argv[3])
while time.time() < deadline and len(seen) < 2:
    mc.waitForNextFrame()
    for name, rb in mc.rigidBodies.items():
        q = rb.rotation
        seen[name] = {"pos": [float(v) for v in rb.position],
                      "quat": [float(q.x), float(q.y), float(q.z), float(q.w)]}
print("RESULT " + json.dumps(seen), flush=True)
"""


@pytest.fixture(scope="session")
def emit_bin():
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


def free_port():
    """A port free for both TCP and UDP on 127.0.0.1 (VRPN listens on both)."""
    for _ in range(50):
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as t:
            t.bind(("127.0.0.1", 0))
            port = t.getsockname()[1]
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as u:
                try:
                    u.bind(("127.0.0.1", port))
                except OSError:
                    continue
        return port
    raise RuntimeError("no free port")


class Emitter:
    def __init__(self, exe, args):
        self.proc = subprocess.Popen(
            [str(exe), *args, "--duration-s", "60"],
            stderr=subprocess.PIPE,
            stdout=subprocess.DEVNULL,
            text=True,
        )
        self.lines = []
        self.ready = threading.Event()
        threading.Thread(target=self._read, daemon=True).start()
        if not self.ready.wait(READY_TIMEOUT_S):
            self.stop()
            pytest.fail("emitter did not start:\n" + "".join(self.lines))

    def _read(self):
        for line in self.proc.stderr:
            self.lines.append(line)
            if line.strip() == "ready":
                self.ready.set()

    def stop(self):
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)

    def log(self):
        return "".join(self.lines)


def run_client(kind, cfg, emitter):
    try:
        out = subprocess.run(
            [sys.executable, "-c", CLIENT, kind, json.dumps(cfg), "10"],
            capture_output=True,
            text=True,
            timeout=CLIENT_TIMEOUT_S,
        )
    except subprocess.TimeoutExpired as e:
        pytest.fail(f"motioncapture client hung ({e}); emitter log:\n{emitter.log()}")
    lines = [l for l in out.stdout.splitlines() if l.startswith("RESULT ")]
    assert out.returncode == 0 and lines, (
        f"client failed rc={out.returncode}\nstdout:{out.stdout}\nstderr:{out.stderr}\n"
        f"emitter:\n{emitter.log()}"
    )
    return json.loads(lines[-1][len("RESULT "):])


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
    cmd = free_port()
    data = free_port()
    while data == cmd:
        data = free_port()
    em = Emitter(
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
    em = Emitter(emit_bin, ["--vrpn", f"127.0.0.1:{port}", *extra])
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
