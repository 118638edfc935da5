"""What the real-peer tests share: free loopback ports, a child process that logs to stderr
and says when it is ready, and libmotioncapture's client run under a hard timeout.

Importable from any test below tests/python: pytest puts this folder on `sys.path` for its
conftest.py.
"""

import json
import socket
import subprocess
import sys
import threading

import pytest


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


def free_port_pair():
    """Two different ports from `free_port` (NatNet's command and data ports)."""
    cmd = free_port()
    data = free_port()
    while data == cmd:
        data = free_port()
    return cmd, data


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


class LoggedProcess:
    """A child process whose stderr is kept (for failure messages); it is ready once it
    prints `ready_line` on stderr, and the test fails if that takes over `timeout_s`."""

    def __init__(self, args, ready_line, timeout_s, what):
        self.proc = subprocess.Popen(
            [str(a) for a in args],
            stderr=subprocess.PIPE,
            stdout=subprocess.DEVNULL,
            text=True,
        )
        self.lines = []
        self.ready = threading.Event()
        self._ready_line = ready_line
        threading.Thread(target=self._read, daemon=True).start()
        if not self.ready.wait(timeout_s):
            self.stop()
            pytest.fail(f"{what} did not start:\n" + self.log())

    def _read(self):
        for line in self.proc.stderr:
            self.lines.append(line)
            if line.strip() == self._ready_line:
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


# Runs in a child process: connect, collect bodies until `want` are seen over at least
# `min_frames` frames (or the time is up), print them as JSON.
_MOTIONCAPTURE_CLIENT = r"""
import json, sys, time
import motioncapture
kind, cfg = sys.argv[1], json.loads(sys.argv[2])
seconds, want, min_frames = float(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5])
mc = motioncapture.connect(kind, cfg)
seen = {}
frames = 0
deadline = time.time() + seconds
while time.time() < deadline and (len(seen) < want or frames < min_frames):
    mc.waitForNextFrame()
    frames += 1
    for name, rb in mc.rigidBodies.items():
        q = rb.rotation
        seen[name] = {"pos": [float(v) for v in rb.position],
                      "quat": [float(q.x), float(q.y), float(q.z), float(q.w)]}
print("RESULT " + json.dumps({"bodies": seen, "frames": frames}), flush=True)
"""


def run_motioncapture(kind, cfg, peer, want, seconds, min_frames=0, timeout_s=30):
    """libmotioncapture's `kind` client against `peer` (a LoggedProcess). Its calls block
    without a timeout (the NatNet constructor waits forever for SERVERINFO), so it runs in a
    child Python under `timeout_s`: a hang fails the test instead of stalling the run.

    Returns {"bodies": {name: {"pos", "quat"}}, "frames": n}."""
    args = [kind, json.dumps(cfg), str(seconds), str(want), str(min_frames)]
    try:
        out = subprocess.run(
            [sys.executable, "-c", _MOTIONCAPTURE_CLIENT, *args],
            capture_output=True,
            text=True,
            timeout=timeout_s,
        )
    except subprocess.TimeoutExpired as e:
        pytest.fail(f"motioncapture client hung ({e}); peer log:\n{peer.log()}")
    lines = [l for l in out.stdout.splitlines() if l.startswith("RESULT ")]
    assert out.returncode == 0 and lines, (
        f"client failed rc={out.returncode}\nstdout:{out.stdout}\nstderr:{out.stderr}\n"
        f"peer:\n{peer.log()}"
    )
    return json.loads(lines[-1][len("RESULT "):])
