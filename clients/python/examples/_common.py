"""Shared command line of the examples: ``--addr`` (default ``localhost:50051``, or
``$RADIOD_ADDR``), ``--token`` (or ``$RADIOD_TOKEN``), and ``--spawn`` to start a
``radiod --sim 4`` of its own for the run (see :mod:`radiod_client.testing`)."""

from __future__ import annotations

import argparse
import contextlib
import os
from collections.abc import Iterator

from radiod_client import Fleet
from radiod_client.testing import spawn_radiod


def parser(description: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--addr", default=os.environ.get("RADIOD_ADDR", "localhost:50051"))
    p.add_argument("--token", default=os.environ.get("RADIOD_TOKEN"))
    p.add_argument(
        "--spawn", action="store_true", help="start a radiod --sim 4 for this run"
    )
    return p


@contextlib.contextmanager
def fleet(args: argparse.Namespace) -> Iterator[Fleet]:
    """Connect to radiod (or start one with --spawn) and wait for the fleet."""
    with contextlib.ExitStack() as stack:
        addr: str = args.addr
        if args.spawn:
            addr = stack.enter_context(spawn_radiod(sim=4)).addr
        f = stack.enter_context(Fleet.connect(addr, token=args.token))
        f.wait_ready(timeout=120)
        yield f
