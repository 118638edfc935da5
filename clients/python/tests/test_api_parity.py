"""The synchronous API (``radiod_client.client``) and the asyncio one (``radiod_client.aio``)
offer the same calls: the same public names on each class, with the same parameters (names,
kinds, defaults, annotations up to the ``Async`` prefix), the same docstrings, and a plain
method wherever the asyncio one is a coroutine. Needs no radiod."""

from __future__ import annotations

import inspect
import re
from typing import Any

import pytest

from radiod_client import (
    AsyncCrazyflie,
    AsyncFleet,
    AsyncLease,
    AsyncStream,
    Crazyflie,
    Fleet,
    Lease,
    Stream,
)

PAIRS = [(Fleet, AsyncFleet), (Crazyflie, AsyncCrazyflie), (Lease, AsyncLease), (Stream, AsyncStream)]

# Protocol methods that differ by design: the asyncio side has the `a` forms.
PROTOCOL = {
    "__enter__": "__aenter__",
    "__exit__": "__aexit__",
    "__iter__": "__aiter__",
    "__next__": "__anext__",
    "__getitem__": "__getitem__",
}

# Attributes the asyncio classes set in __init__ and the sync ones expose as properties.
ASYNC_INSTANCE_ATTRIBUTES = {
    AsyncLease: {"info", "id", "names", "ended"},
    AsyncStream: {"dropped"},
}


def _public(cls: type) -> dict[str, Any]:
    return {
        name: member
        for klass in reversed(cls.__mro__[:-1])
        for name, member in vars(klass).items()
        if not name.startswith("_")
    }


def _sync_name(annotation: Any) -> str:
    text = annotation if isinstance(annotation, str) else inspect.formatannotation(annotation)
    text = re.sub(r"\bAsync(Fleet|Crazyflie|Lease|Stream)\b", r"\1", text)
    return re.sub(r"^Awaitable\[(.*)\]$", r"\1", text)


def _unwrap(member: Any) -> Any:
    if isinstance(member, (classmethod, staticmethod)):
        return member.__func__
    if isinstance(member, property):
        return member.fget
    return member


@pytest.mark.parametrize("sync, aio", PAIRS, ids=[s.__name__ for s, _ in PAIRS])
def test_same_public_names_and_class_docs(sync: type, aio: type) -> None:
    extra_attributes = ASYNC_INSTANCE_ATTRIBUTES.get(aio, set())
    assert set(_public(sync)) == set(_public(aio)) | extra_attributes
    assert sync.__doc__ and sync.__doc__ == aio.__doc__
    for s, a in PROTOCOL.items():
        assert hasattr(sync, s) == hasattr(aio, a), (sync.__name__, s)


@pytest.mark.parametrize("sync, aio", PAIRS, ids=[s.__name__ for s, _ in PAIRS])
def test_same_signatures_docstrings_and_blocking_kind(sync: type, aio: type) -> None:
    aio_members = _public(aio)
    for name, member in _public(sync).items():
        if name not in aio_members:
            continue  # an instance attribute on the asyncio side (checked above)
        other = aio_members[name]
        where = f"{sync.__name__}.{name}"
        assert isinstance(member, property) == isinstance(other, property), where
        assert isinstance(member, classmethod) == isinstance(other, classmethod), where
        s_fn, a_fn = _unwrap(member), _unwrap(other)
        assert inspect.getdoc(s_fn), f"{where} has no docstring"
        assert inspect.getdoc(s_fn) == inspect.getdoc(a_fn), where
        assert not inspect.iscoroutinefunction(s_fn), f"{where} must not be async"
        s_sig, a_sig = inspect.signature(s_fn), inspect.signature(a_fn)
        assert [
            (p.name, p.kind, p.default, _sync_name(p.annotation))
            for p in s_sig.parameters.values()
        ] == [
            (p.name, p.kind, p.default, _sync_name(p.annotation))
            for p in a_sig.parameters.values()
        ], where
        assert _sync_name(s_sig.return_annotation) == _sync_name(a_sig.return_annotation), where


def test_every_call_of_the_old_sync_api_is_still_there() -> None:
    # The sync API had these before it became a layer over the asyncio one; none may go.
    assert {
        "cfs", "names", "cf", "watch", "wait_state", "wait_ready", "lease", "leases",
        "takeoff", "land", "estop", "stream_setpoints", "geofence", "set_pid_gains",
        "select_controller", "set_computation_enabled", "set_computation_rate", "telemetry",
        "log", "console", "computation", "graph", "set_complete_graph", "network_stats",
        "recording", "start_recording", "stop_recording", "mark", "connect", "close",
    } <= set(_public(Fleet))
    assert {
        "info", "state", "takeoff", "land", "goto", "estop", "controller", "set_pid_gains",
        "set_sgsf_gains", "select_controller", "set_thrust_controller", "computation",
        "set_localization_params", "get_param", "set_param", "telemetry", "log", "console",
        "wait_state",
    } <= set(_public(Crazyflie))
    assert {"covers", "release", "renew", "takeoff", "land", "info", "id", "names", "ended"} <= set(
        _public(Lease)
    )
    assert {"cancel", "take", "dropped"} <= set(_public(Stream))


def test_the_live_view_has_a_call_on_both_sides() -> None:
    # GetRecording's `live_view`, added after the calls above.
    assert "live_view" in _public(Fleet) and "live_view" in _public(AsyncFleet)
