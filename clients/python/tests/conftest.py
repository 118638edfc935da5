"""A real ``radiod --sim 4`` for the client tests (one per test module, since a fleet takes a few
seconds to come up). Skipped, with the reason, when the binary is not built; scripts/test-all.sh
builds it first."""

from __future__ import annotations

from collections.abc import Iterator
from typing import NoReturn

import grpc
import pytest

from radiod_client import Fleet, RadiodError
from radiod_client.testing import RadiodProcess, find_radiod, spawn_radiod


@pytest.fixture(scope="module")
def radiod() -> Iterator[RadiodProcess]:
    if find_radiod() is None:
        pytest.skip(
            "radiod is not built (cargo build -p radiod --bin radiod, or set RADIOD_BIN)"
        )
    with spawn_radiod(sim=4) as daemon:
        yield daemon


@pytest.fixture()
def fleet(radiod: RadiodProcess) -> Iterator[Fleet]:
    with Fleet.connect(radiod.addr) as f:
        f.wait_ready(timeout=120)
        yield f


def skip_if_unimplemented(e: RadiodError) -> NoReturn:
    """Skip (with the method's name) when radiod does not serve that service yet; any other
    error is re-raised."""
    if e.code == grpc.StatusCode.UNIMPLEMENTED:
        pytest.skip(f"this radiod does not serve {e.method} yet")
    raise e
