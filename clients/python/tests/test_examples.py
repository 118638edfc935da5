"""The examples run end to end, each against a ``radiod --sim 4`` of its own (``--spawn``), and
do what they say: the square is flown and landed, the step response's plot has both curves'
samples, the localization run produces estimates from every agent."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from radiod_client.testing import find_radiod

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def _run(name: str, *args: str) -> str:
    if find_radiod() is None:
        pytest.skip("radiod is not built (cargo build -p radiod --bin radiod, or set RADIOD_BIN)")
    pytest.importorskip("matplotlib")
    out = subprocess.run(
        [sys.executable, str(EXAMPLES / name), "--spawn", *args],
        capture_output=True,
        text=True,
        timeout=300,
        env={k: v for k, v in os.environ.items() if k not in ("RADIOD_ADDR", "RADIOD_TOKEN")},
        cwd=EXAMPLES,
    )
    assert out.returncode == 0, f"{name}: exit {out.returncode}\n{out.stdout}\n{out.stderr}"
    return out.stdout


def test_fly_square() -> None:
    out = _run("fly_square.py")
    assert "flying" in out and out.rstrip().endswith("landed"), out


def test_step_response(tmp_path: Path) -> None:
    png = tmp_path / "step.png"
    out = _run("step_response.py", "--out", str(png), "--seconds", "3")
    assert png.stat().st_size > 10_000, out
    samples = int(out.split()[0])
    assert samples > 100, out  # 50 Hz for 4 s


def test_localization(tmp_path: Path) -> None:
    png = tmp_path / "loc.png"
    out = _run("localization.py", "--out", str(png), "--seconds", "4")
    assert png.stat().st_size > 10_000, out
    assert "from 4 agents" in out, out
