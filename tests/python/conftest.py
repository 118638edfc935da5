"""Shared fixtures for the real-peer conformance tests (helpers that are not fixtures are in
peers.py).

`crazyctl` is the bridge to the Rust codec: `crazyctl crtp decode --json` turns bytes into
our typed messages, and `crazyctl crtp encode -` turns messages back into bytes. cflib (from
PyPI) is the independent peer: its own packers produce the bytes we compare against.
"""

import json
import os
import subprocess
from pathlib import Path
from types import SimpleNamespace

import pytest

ROOT = Path(__file__).resolve().parents[2]


def _crazyctl_path():
    path = os.environ.get("CRAZYCTL")
    if path:
        return path
    built = ROOT / "target" / "debug" / "crazyctl"
    if not built.exists():
        subprocess.run(
            ["cargo", "build", "-q", "-p", "crazyctl"], cwd=ROOT, check=True
        )
    return str(built)


class Codec:
    """Calls crazyctl in batches: one process per call, many packets per process."""

    def __init__(self, exe):
        self.exe = exe

    def decode(self, packets, direction="up"):
        """Decode a list of byte strings; returns the JSON view of each."""
        args = [self.exe, "crtp", "decode", "--json", "--direction", direction]
        args += [p.hex() for p in packets]
        out = subprocess.run(args, capture_output=True, text=True)
        assert out.returncode == 0, out.stderr
        return [json.loads(line) for line in out.stdout.splitlines()]

    def decode_one(self, packet, direction="up"):
        return self.decode([packet], direction)[0]

    def decode_error(self, packet, direction="up"):
        """Decode a packet that must be rejected; returns (exit code, stderr)."""
        args = [self.exe, "crtp", "decode", "--direction", direction, packet.hex()]
        out = subprocess.run(args, capture_output=True, text=True)
        return out.returncode, out.stderr

    def encode(self, messages):
        """Encode a list of message dicts (our serde form); returns bytes for each."""
        stdin = "\n".join(json.dumps(m) for m in messages) + "\n"
        out = subprocess.run(
            [self.exe, "crtp", "encode", "-"], input=stdin, capture_output=True, text=True
        )
        assert out.returncode == 0, out.stderr
        return [bytes.fromhex(line) for line in out.stdout.splitlines()]

    def encode_one(self, message):
        return self.encode([message])[0]


@pytest.fixture(scope="session")
def cfsim_exe():
    """The simulator binary `cfsim`: `$CFSIM` (scripts/test-all.sh sets it to the debug build,
    whose `sim` crate is optimised), else built once per session (release)."""
    path = os.environ.get("CFSIM")
    if path:
        return Path(path)
    target = Path(os.environ.get("CARGO_TARGET_DIR", ROOT / "target"))
    subprocess.run(
        ["cargo", "build", "-q", "--release", "-p", "sim", "--bin", "cfsim"],
        cwd=ROOT,
        check=True,
        timeout=900,
    )
    exe = target / "release" / "cfsim"
    assert exe.exists(), exe
    return exe


@pytest.fixture(scope="session")
def codec():
    return Codec(_crazyctl_path())


class Recorder:
    """Stands in for cflib's Crazyflie object: records every packet a cflib packer sends.

    Only the attributes the packers touch exist; anything else raises, so a cflib change that
    needs more of the Crazyflie shows up as a clear failure here.
    """

    def __init__(self, protocol_version=12):
        self.sent = []
        self.platform = SimpleNamespace(get_protocol_version=lambda: protocol_version)
        self.callbacks = []
        # cflib's Caller: services register for disconnect notifications.
        self.disconnected = SimpleNamespace(add_callback=lambda cb: None)

    def send_packet(self, pk, expected_reply=(), resend=False, timeout=0.2):
        self.sent.append(bytes([pk.header]) + bytes(pk.data))

    def add_port_callback(self, port, cb):
        self.callbacks.append((port, cb))

    def is_called_by_incoming_handler_thread(self):
        return False

    def take(self):
        """The packets sent since the last call."""
        out, self.sent = self.sent, []
        return out


@pytest.fixture
def recorder():
    return Recorder()
