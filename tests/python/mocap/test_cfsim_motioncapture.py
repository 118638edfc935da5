"""Real-peer test: libmotioncapture's Python bindings (`motioncapture` on PyPI) read the
simulated fleet's poses from `cfsim --natnet/--vrpn`.

cfsim streams every vehicle's mocap pose (the world's mocap model: true pose, noise,
latency, dropouts) as rigid bodies cf1..cfN in the z-up convention (x forward, y left, z up).
The vehicles sit on the floor on cfsim's grid (spacing 0.5 m; vehicle i at NED
(row * 0.5, col * 0.5, 0) with two columns for three vehicles), which in z up is
(row * 0.5, -col * 0.5, 0), level, yaw 0.

As in test_motioncapture_peer.py, libmotioncapture's calls block without a timeout, so the
client runs in a child Python process under a hard timeout, and everything is on 127.0.0.1.
NatNet is unicast (cfsim sends frames to <client ip>:<data port from SERVERINFO>, where
libmotioncapture binds its data socket).
"""

import json
import os
import socket
import subprocess
import sys
import threading
from pathlib import Path

import pytest

pytest.importorskip("motioncapture", reason="pip install -r tests/requirements.txt")

ROOT = Path(__file__).resolve().parents[3]
COUNT = 3
SPACING_M = 0.5
COLUMNS = 2  # ceil(sqrt(COUNT)): the world's grid
# cfsim's mocap noise is 0.5 mm and 0.2 deg sigma: 1 cm and 0.05 rad are far outside it.
POS_TOL_M = 0.01
BUILD_TIMEOUT_S = 900
READY_TIMEOUT_S = 30
CLIENT_TIMEOUT_S = 30

# Runs in a child process: connect, collect bodies over several frames, print them as JSON.
CLIENT = r"""
import json, sys, time
import motioncapture
kind, cfg, want = sys.argv[1], json.loads(sys.argv[2]), int(sys.argv[4])
mc = motioncapture.connect(kind, cfg)
seen = {}
frames = 0
deadline = time.time() + float(sys.argv[3])
while time.time() < deadline and (len(seen) < want or frames < 20):
    mc.waitForNextFrame()
    frames += 1
    for name, rb in mc.rigidBodies.items():
        q = rb.rotation
        seen[name] = {"pos": [float(v) for v in rb.position],
                      "quat": [float(q.x), float(q.y), float(q.z), float(q.w)]}
print("RESULT " + json.dumps({"bodies": seen, "frames": frames}), flush=True)
"""


def expected_zup(i):
    row, col = divmod(i, COLUMNS)
    return (row * SPACING_M, -col * SPACING_M, 0.0)


@pytest.fixture(scope="session")
def cfsim_bin():
    target = Path(os.environ.get("CARGO_TARGET_DIR", ROOT / "target"))
    subprocess.run(
        ["cargo", "build", "-q", "--release", "-p", "sim", "--bin", "cfsim"],
        cwd=ROOT,
        check=True,
        timeout=BUILD_TIMEOUT_S,
    )
    exe = target / "release" / "cfsim"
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


def free_udp_base(n):
    """`n` consecutive free UDP ports on 127.0.0.1 (cfsim's CRTP sockets)."""
    for _ in range(50):
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind(("127.0.0.1", 0))
            base = s.getsockname()[1]
        if base + n > 65535:
            continue
        held = []
        try:
            for p in range(base, base + n):
                u = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                held.append(u)
                u.bind(("127.0.0.1", p))
            return base
        except OSError:
            continue
        finally:
            for u in held:
                u.close()
    raise RuntimeError("no free port range")


class Cfsim:
    def __init__(self, exe, args):
        self.proc = subprocess.Popen(
            [str(exe), "--count", str(COUNT), "--spacing", str(SPACING_M),
             "--base-port", str(free_udp_base(COUNT)), *args],
            stderr=subprocess.PIPE,
            stdout=subprocess.DEVNULL,
            text=True,
        )
        self.lines = []
        self.ready = threading.Event()
        threading.Thread(target=self._read, daemon=True).start()
        if not self.ready.wait(READY_TIMEOUT_S):
            self.stop()
            pytest.fail("cfsim did not start:\n" + "".join(self.lines))

    def _read(self):
        for line in self.proc.stderr:
            self.lines.append(line)
            if line.strip() == "cfsim: ready":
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


def run_client(kind, cfg, sim):
    try:
        out = subprocess.run(
            [sys.executable, "-c", CLIENT, kind, json.dumps(cfg), "15", str(COUNT)],
            capture_output=True,
            text=True,
            timeout=CLIENT_TIMEOUT_S,
        )
    except subprocess.TimeoutExpired as e:
        pytest.fail(f"motioncapture client hung ({e}); cfsim log:\n{sim.log()}")
    lines = [l for l in out.stdout.splitlines() if l.startswith("RESULT ")]
    assert out.returncode == 0 and lines, (
        f"client failed rc={out.returncode}\nstdout:{out.stdout}\nstderr:{out.stderr}\n"
        f"cfsim:\n{sim.log()}"
    )
    return json.loads(lines[-1][len("RESULT "):])


def check_fleet(result):
    seen = result["bodies"]
    assert set(seen) == {f"cf{i + 1}" for i in range(COUNT)}, seen
    assert result["frames"] >= 20, result
    for i in range(COUNT):
        got = seen[f"cf{i + 1}"]
        assert got["pos"] == pytest.approx(expected_zup(i), abs=POS_TOL_M), (i, got)
        # Level, yaw 0: the identity rotation (q and -q are the same).
        w = abs(got["quat"][3])
        assert w == pytest.approx(1.0, abs=1e-3), (i, got)


def test_natnet(cfsim_bin):
    cmd = free_port()
    data = free_port()
    while data == cmd:
        data = free_port()
    sim = Cfsim(cfsim_bin, ["--natnet", f"127.0.0.1:{cmd}", "--natnet-data-port", str(data)])
    try:
        result = run_client(
            "optitrack",
            {"hostname": "127.0.0.1", "port_command": str(cmd), "interface_ip": "127.0.0.1"},
            sim,
        )
        check_fleet(result)
        assert "cfsim: natnet client 127.0.0.1" in sim.log()
        # The real client's own packets (NAT_CONNECT, NAT_REQUEST_MODELDEF) all decoded.
        assert "bad command" not in sim.log(), sim.log()
    finally:
        sim.stop()


@pytest.mark.parametrize(
    "style,prefix,log_line",
    [
        ("udp-then-tcp-callback", "", "cfsim: vrpn: called back"),
        ("tcp-only", "tcp://", "cfsim: vrpn: accepted"),
    ],
)
def test_vrpn(cfsim_bin, style, prefix, log_line):
    port = free_port()
    sim = Cfsim(cfsim_bin, ["--vrpn", f"127.0.0.1:{port}"])
    try:
        result = run_client("vrpn", {"hostname": f"{prefix}127.0.0.1:{port}"}, sim)
        check_fleet(result)
        assert log_line in sim.log(), f"{style}: connection style not used\n{sim.log()}"
        assert "cookie ok" in sim.log(), sim.log()
    finally:
        sim.stop()
