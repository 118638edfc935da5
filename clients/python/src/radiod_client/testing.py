"""Run a real ``radiod --sim N`` for tests and examples.

::

    from radiod_client.testing import find_radiod, spawn_radiod

    with spawn_radiod(sim=4, recording_dir=tmp) as daemon:
        with Fleet.connect(daemon.addr) as fleet:
            ...

The binary is ``$RADIOD_BIN`` if set, else ``$CARGO_TARGET_DIR/debug/radiod``, else
``target/debug/radiod`` under the repository root (found by walking up from this file and
from the working directory). Build it with ``cargo build -p radiod --bin radiod``.
"""

from __future__ import annotations

import os
import socket
import subprocess
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType

import grpc

__all__ = ["RadiodProcess", "find_radiod", "free_port", "spawn_radiod"]


def find_radiod() -> Path | None:
    """The radiod binary to run, or ``None`` if it is not built."""
    env = os.environ.get("RADIOD_BIN")
    if env:
        p = Path(env)
        return p if p.is_file() else None
    candidates: list[Path] = []
    target = os.environ.get("CARGO_TARGET_DIR")
    if target:
        candidates.append(Path(target) / "debug" / "radiod")
    for start in (Path(__file__).resolve(), Path.cwd().resolve()):
        for d in [start, *start.parents]:
            if (d / "Cargo.toml").is_file() and (d / "crates").is_dir():
                candidates.append(d / "target" / "debug" / "radiod")
                break
    for c in candidates:
        if c.is_file():
            return c
    return None


def free_port() -> int:
    """A TCP port that was free on 127.0.0.1 a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


@dataclass
class RadiodProcess:
    """A running radiod. Stop it with :meth:`stop` (SIGTERM, which finishes the recording)."""

    process: subprocess.Popen[bytes]
    addr: str
    recording_dir: Path
    log_path: Path
    _tmp: tempfile.TemporaryDirectory[str] | None = field(default=None, repr=False)

    def stop(self, timeout: float = 20.0) -> int:
        """SIGTERM, wait, and return the exit code (SIGKILL after ``timeout`` seconds)."""
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
        return self.process.returncode

    def log(self) -> str:
        """What radiod printed so far."""
        try:
            return self.log_path.read_text(errors="replace")
        except OSError:
            return ""

    def recordings(self) -> list[Path]:
        """The .mcap files in the recording directory, oldest first."""
        return sorted(self.recording_dir.glob("*.mcap"), key=lambda p: p.stat().st_mtime)

    def __enter__(self) -> RadiodProcess:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()
        if self._tmp is not None:
            self._tmp.cleanup()


def spawn_radiod(
    sim: int = 4,
    *,
    binary: Path | None = None,
    recording_dir: Path | None = None,
    record: bool = True,
    token: str | None = None,
    seed: int = 1,
    extra_args: list[str] | None = None,
    ready_timeout: float = 60.0,
) -> RadiodProcess:
    """Start ``radiod --sim N`` on a free loopback port and wait until it serves gRPC.

    Raises FileNotFoundError when the binary is not built, RuntimeError when radiod exits or
    does not answer within ``ready_timeout`` seconds (with its log in the message).
    """
    exe = binary or find_radiod()
    if exe is None:
        raise FileNotFoundError(
            "radiod is not built: run `cargo build -p radiod --bin radiod` or set RADIOD_BIN"
        )
    tmp: tempfile.TemporaryDirectory[str] | None = None
    if recording_dir is None:
        tmp = tempfile.TemporaryDirectory(prefix="radiod-test-")
        recording_dir = Path(tmp.name)
    recording_dir.mkdir(parents=True, exist_ok=True)
    port = free_port()
    addr = f"127.0.0.1:{port}"
    args = [
        str(exe),
        "--sim",
        str(sim),
        "--listen",
        addr,
        "--recording-dir",
        str(recording_dir),
        "--seed",
        str(seed),
    ]
    if not record:
        args.append("--no-record")
    if token:
        args += ["--token", token]
    args += extra_args or []
    log_path = recording_dir / "radiod.log"
    log = open(log_path, "wb")  # noqa: SIM115 (the process owns it until it exits)
    env = dict(os.environ)
    env.pop("RADIOD_TOKEN", None)
    env.pop("RADIOD_LISTEN", None)
    proc = subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT, env=env)
    log.close()
    daemon = RadiodProcess(proc, addr, recording_dir, log_path, tmp)
    deadline = time.monotonic() + ready_timeout
    channel = grpc.insecure_channel(addr)
    try:
        while True:
            if proc.poll() is not None:
                raise RuntimeError(f"radiod exited with {proc.returncode}:\n{daemon.log()}")
            try:
                grpc.channel_ready_future(channel).result(timeout=0.5)
                break
            except grpc.FutureTimeoutError:
                if time.monotonic() > deadline:
                    daemon.stop()
                    raise RuntimeError(
                        f"radiod did not serve on {addr} within {ready_timeout} s:\n{daemon.log()}"
                    ) from None
    finally:
        channel.close()
    return daemon
