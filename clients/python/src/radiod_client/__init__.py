"""Python client for radiod's gRPC API (package ``radiod.v1``).

Two layers:

- The ergonomic API: :class:`Fleet` (``Fleet.connect(addr, token=None, tls_ca=None)``),
  :class:`Crazyflie`, :class:`Lease` (a context manager that keeps a KeepAlive stream alive in
  the background and releases on exit) and :class:`Stream` (server streams as iterators);
  the same in asyncio as :class:`AsyncFleet`, :class:`AsyncCrazyflie`, :class:`AsyncLease`,
  :class:`AsyncStream`. The asyncio classes are the implementation; the sync ones run them on
  a private event-loop thread per :class:`Fleet`. Failed calls raise :class:`RadiodError`.
- The generated layer: :func:`connect` (and :func:`connect_aio`) open a channel and return the
  stub of every radiod service on it. The messages and stubs are in :mod:`radiod_client.v1`. Units, frames, validation and error codes are documented on every
message and RPC (they are copied from the ``.proto`` comments into the stubs' docstrings) and
in ``docs/api.md``.

Calls that move a vehicle take a ``lease_id`` field in the request (see ``Lease`` in
``lease.proto``). When radiod is configured with client tokens, pass
``metadata=[("authorization", "Bearer <token>")]`` on each call.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from types import TracebackType
from typing import Any

import grpc
import grpc.aio

from radiod_client import v1

__all__ = [
    "AioStubs",
    "AsyncCrazyflie",
    "AsyncFleet",
    "AsyncLease",
    "AsyncStream",
    "Crazyflie",
    "Fleet",
    "Lease",
    "LeaseRequired",
    "RadiodError",
    "Stream",
    "Stubs",
    "connect",
    "connect_aio",
    "v1",
]

# The annotations name the `*AsyncStub` classes, which exist only in the generated .pyi files
# (at run time one stub class serves both channel kinds). `from __future__ import annotations`
# keeps them unevaluated, so they are for type checkers only.


@dataclass(frozen=True)
class Stubs:
    """The stub of every radiod.v1 service, sharing one synchronous channel.

    Closing it (or leaving its ``with`` block) closes the channel, which cancels every call and
    stream still running on it.
    """

    channel: grpc.Channel
    """The channel the stubs share."""
    fleet: v1.fleet_pb2_grpc.FleetStub
    """radiod.v1.Fleet: list, watch, add, remove, reconnect Crazyflies."""
    flight: v1.flight_pb2_grpc.FlightStub
    """radiod.v1.Flight: arm, takeoff, land, go-to, setpoints, local frame, emergency stop."""
    lease: v1.lease_pb2_grpc.LeaseStub
    """radiod.v1.Lease: acquire, renew, keep alive, release control leases."""
    controller: v1.controller_pb2_grpc.ControllerStub
    """radiod.v1.Controller: the on-board controller (CRTP port 10)."""
    computation: v1.computation_pb2_grpc.ComputationStub
    """radiod.v1.Computation: the on-board computation (CRTP port 11) and its traffic."""
    network: v1.network_pb2_grpc.NetworkStub
    """radiod.v1.Network: the emulated agent-to-agent network."""
    params: v1.params_pb2_grpc.ParamsStub
    """radiod.v1.Params: the parameter TOC, get and set."""
    log: v1.log_pb2_grpc.LogStub
    """radiod.v1.Log: the log TOC and variable subscriptions."""
    telemetry: v1.telemetry_pb2_grpc.TelemetryStub
    """radiod.v1.Telemetry: vehicle state streams."""
    console: v1.console_pb2_grpc.ConsoleStub
    """radiod.v1.Console: the Crazyflies' console lines."""
    recording: v1.recording_pb2_grpc.RecordingStub
    """radiod.v1.Recording: MCAP recordings and marks."""
    fault: v1.fault_pb2_grpc.FaultStub
    """radiod.v1.Fault: faults injected into the simulated air (sim only)."""

    def close(self) -> None:
        """Close the channel."""
        self.channel.close()

    def __enter__(self) -> Stubs:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


@dataclass(frozen=True)
class AioStubs:
    """The stub of every radiod.v1 service, sharing one ``grpc.aio`` channel: unary methods
    return awaitables, server streams async iterators.

    Use with ``async with``, or ``await stubs.close()``.
    """

    channel: grpc.aio.Channel
    """The channel the stubs share."""
    fleet: v1.fleet_pb2_grpc.FleetAsyncStub
    """radiod.v1.Fleet: list, watch, add, remove, reconnect Crazyflies."""
    flight: v1.flight_pb2_grpc.FlightAsyncStub
    """radiod.v1.Flight: arm, takeoff, land, go-to, setpoints, local frame, emergency stop."""
    lease: v1.lease_pb2_grpc.LeaseAsyncStub
    """radiod.v1.Lease: acquire, renew, keep alive, release control leases."""
    controller: v1.controller_pb2_grpc.ControllerAsyncStub
    """radiod.v1.Controller: the on-board controller (CRTP port 10)."""
    computation: v1.computation_pb2_grpc.ComputationAsyncStub
    """radiod.v1.Computation: the on-board computation (CRTP port 11) and its traffic."""
    network: v1.network_pb2_grpc.NetworkAsyncStub
    """radiod.v1.Network: the emulated agent-to-agent network."""
    params: v1.params_pb2_grpc.ParamsAsyncStub
    """radiod.v1.Params: the parameter TOC, get and set."""
    log: v1.log_pb2_grpc.LogAsyncStub
    """radiod.v1.Log: the log TOC and variable subscriptions."""
    telemetry: v1.telemetry_pb2_grpc.TelemetryAsyncStub
    """radiod.v1.Telemetry: vehicle state streams."""
    console: v1.console_pb2_grpc.ConsoleAsyncStub
    """radiod.v1.Console: the Crazyflies' console lines."""
    recording: v1.recording_pb2_grpc.RecordingAsyncStub
    """radiod.v1.Recording: MCAP recordings and marks."""
    fault: v1.fault_pb2_grpc.FaultAsyncStub
    """radiod.v1.Fault: faults injected into the simulated air (sim only)."""

    async def close(self) -> None:
        """Close the channel."""
        await self.channel.close()

    async def __aenter__(self) -> AioStubs:
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        await self.close()


def _stub_kwargs(channel: Any) -> dict[str, Any]:
    return dict(
        fleet=v1.fleet_pb2_grpc.FleetStub(channel),
        flight=v1.flight_pb2_grpc.FlightStub(channel),
        lease=v1.lease_pb2_grpc.LeaseStub(channel),
        controller=v1.controller_pb2_grpc.ControllerStub(channel),
        computation=v1.computation_pb2_grpc.ComputationStub(channel),
        network=v1.network_pb2_grpc.NetworkStub(channel),
        params=v1.params_pb2_grpc.ParamsStub(channel),
        log=v1.log_pb2_grpc.LogStub(channel),
        telemetry=v1.telemetry_pb2_grpc.TelemetryStub(channel),
        console=v1.console_pb2_grpc.ConsoleStub(channel),
        recording=v1.recording_pb2_grpc.RecordingStub(channel),
        fault=v1.fault_pb2_grpc.FaultStub(channel),
    )


def connect(
    addr: str,
    *,
    credentials: grpc.ChannelCredentials | None = None,
    options: Sequence[tuple[str, Any]] = (),
) -> Stubs:
    """Open a channel to radiod and return the stub of every service on it.

    The channel connects lazily: this never blocks and never fails for an unreachable
    server; the first call does (with ``grpc.StatusCode.UNAVAILABLE``). Use
    ``grpc.channel_ready_future(stubs.channel).result(timeout=...)`` to wait for the server.

    Args:
        addr: ``host:port`` of radiod's gRPC listener, e.g. ``"localhost:50051"``.
        credentials: TLS credentials; ``None`` opens a plaintext channel, which is what
            radiod serves on a lab network.
        options: gRPC channel options, passed through.

    Returns:
        The stubs; use them as a context manager to close the channel.
    """
    if credentials is None:
        channel = grpc.insecure_channel(addr, options=list(options))
    else:
        channel = grpc.secure_channel(addr, credentials, options=list(options))
    return Stubs(channel=channel, **_stub_kwargs(channel))


def connect_aio(
    addr: str,
    *,
    credentials: grpc.ChannelCredentials | None = None,
    options: Sequence[tuple[str, Any]] = (),
) -> AioStubs:
    """Like :func:`connect`, over a ``grpc.aio`` channel: every stub method returns an
    awaitable (unary) or an async iterator (server stream).

    Must be called with an event loop running (inside ``async def``); use the result with
    ``async with``.
    """
    if credentials is None:
        channel = grpc.aio.insecure_channel(addr, options=list(options))
    else:
        channel = grpc.aio.secure_channel(addr, credentials, options=list(options))
    return AioStubs(channel=channel, **_stub_kwargs(channel))


# The ergonomic layer is built on the stubs above, so it is imported last.
from radiod_client._util import LeaseRequired, RadiodError  # noqa: E402
from radiod_client.aio import AsyncCrazyflie, AsyncFleet, AsyncLease, AsyncStream  # noqa: E402
from radiod_client.client import Crazyflie, Fleet, Lease, Stream  # noqa: E402
