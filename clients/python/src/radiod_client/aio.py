"""The asyncio API: :class:`AsyncFleet`, :class:`AsyncCrazyflie`, :class:`AsyncLease`,
:class:`AsyncStream`. The same calls as :mod:`radiod_client.client`, awaited::

    async with await AsyncFleet.connect("localhost:50051") as fleet:
        await fleet.wait_ready()
        async with await fleet.lease(["cf1"]) as lease:   # KeepAlive runs in a task
            await lease.takeoff(height=0.8)
            await fleet.wait_state("cf1", "flying")
            await fleet["cf1"].goto(0.0, 0.5, 0.8, duration=2.0)
            await lease.land()
"""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator, Awaitable, Callable, Sequence
from types import TracebackType
from typing import Any, Generic, TypeVar

import grpc
import grpc.aio

from radiod_client import AioStubs, connect_aio
from radiod_client._util import (
    READY_OR_BEYOND,
    ControllerName,
    EndActionName,
    LeaseRequired,
    PidLoopName,
    RadiodError,
    RoutineName,
    TargetLike,
    controller_type,
    credentials,
    duration,
    end_action,
    holder,
    localization,
    metadata,
    names_of,
    pid_loop,
    routine,
    rpc_error,
    strip_scheme,
    target,
)
from radiod_client.v1 import (
    common_pb2,
    computation_pb2,
    console_pb2,
    controller_pb2,
    fleet_pb2,
    flight_pb2,
    lease_pb2,
    log_pb2,
    telemetry_pb2,
)

__all__ = ["AsyncCrazyflie", "AsyncFleet", "AsyncLease", "AsyncStream"]

T = TypeVar("T")


def _state(s: common_pb2.FlightState.ValueType | str) -> common_pb2.FlightState.ValueType:
    if isinstance(s, str):
        return common_pb2.FlightState.Value("FLIGHT_STATE_" + s.upper().replace("-", "_"))
    return s


class AsyncStream(Generic[T]):
    """A server stream as an async iterator; ``dropped`` counts what radiod discarded."""

    def __init__(self, method: str, call: Any) -> None:
        self._method = method
        self._call = call
        self._it: AsyncIterator[T] = call.__aiter__()
        self.dropped = 0
        """Messages radiod discarded for this stream so far."""

    def __aiter__(self) -> AsyncStream[T]:
        return self

    async def __anext__(self) -> T:
        try:
            msg = await self._it.__anext__()
        except grpc.aio.AioRpcError as e:
            if e.code() == grpc.StatusCode.CANCELLED:
                raise StopAsyncIteration from None
            raise rpc_error(self._method, e) from None
        except asyncio.CancelledError:
            raise StopAsyncIteration from None
        self.dropped = int(getattr(msg, "dropped", self.dropped))
        return msg

    def cancel(self) -> None:
        """End the stream."""
        self._call.cancel()

    async def __aenter__(self) -> AsyncStream[T]:
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.cancel()


class AsyncLease:
    """A control lease kept alive by a KeepAlive stream in an asyncio task; ``async with``
    releases it on exit (with LAND if the block raised). See :class:`radiod_client.Lease`."""

    def __init__(self, fleet: AsyncFleet, info: lease_pb2.LeaseInfo) -> None:
        self._fleet = fleet
        self.info = info
        self.id = info.lease_id
        self.names: tuple[str, ...] = tuple(info.names)
        self.ended = False
        self._stop = asyncio.Event()
        self._task = asyncio.create_task(self._keepalive())

    async def _requests(self) -> AsyncIterator[lease_pb2.KeepAliveRequest]:
        ttl = self.info.ttl.seconds + self.info.ttl.nanos * 1e-9 or 5.0
        yield lease_pb2.KeepAliveRequest(lease_id=self.id)
        while True:
            try:
                await asyncio.wait_for(self._stop.wait(), ttl / 3)
                return
            except asyncio.TimeoutError:
                yield lease_pb2.KeepAliveRequest()

    async def _keepalive(self) -> None:
        try:
            call = self._fleet.stubs.lease.KeepAlive(self._requests(), metadata=self._fleet._md)
            async for resp in call:
                self.info = resp.lease
                if resp.ended:
                    break
        except (grpc.aio.AioRpcError, asyncio.CancelledError):
            pass
        finally:
            self.ended = True

    def covers(self, names: Sequence[str]) -> bool:
        """True if this open lease covers every name."""
        return not self.ended and all(n in self.names for n in names)

    async def release(self, end: EndActionName = "default") -> lease_pb2.LeaseInfo:
        """End the lease now (idempotent)."""
        self._fleet._forget(self)
        try:
            r = await self._fleet._unary(
                "ReleaseLease",
                self._fleet.stubs.lease.ReleaseLease,
                lease_pb2.ReleaseLeaseRequest(lease_id=self.id, end_action=end_action(end)),
            )
        finally:
            self._stop.set()
            self._task.cancel()
            try:
                await self._task
            except asyncio.CancelledError:
                pass
            self.ended = True
        info: lease_pb2.LeaseInfo = r.lease
        return info

    def __getitem__(self, name: str) -> AsyncCrazyflie:
        if name not in self.names:
            raise KeyError(f"{name} is not covered by this lease")
        return AsyncCrazyflie(self._fleet, name, lease=self)

    async def takeoff(
        self, height: float = 1.0, duration_s: float | None = None, how: RoutineName = "default"
    ) -> list[str]:
        """Take off every covered Crazyflie."""
        return await self._fleet.takeoff(list(self.names), height, duration_s, how, lease=self)

    async def land(
        self, duration_s: float | None = None, how: RoutineName = "default"
    ) -> list[str]:
        """Land every covered Crazyflie."""
        return await self._fleet.land(list(self.names), duration_s, how, lease=self)

    async def __aenter__(self) -> AsyncLease:
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        try:
            await self.release("land" if exc_type is not None else "default")
        except RadiodError:
            if exc_type is None:
                raise


class AsyncCrazyflie:
    """One Crazyflie (see :class:`radiod_client.Crazyflie`), with awaitable methods."""

    def __init__(self, fleet: AsyncFleet, name: str, lease: AsyncLease | None = None) -> None:
        self.fleet = fleet
        self.name = name
        self._lease = lease

    def _lid(self, lease: AsyncLease | str | None) -> str:
        return self.fleet._lease_id([self.name], lease or self._lease)

    async def info(self) -> fleet_pb2.Cf:
        """This Crazyflie as radiod sees it."""
        r = await self.fleet._unary(
            "GetCf", self.fleet.stubs.fleet.GetCf, fleet_pb2.GetCfRequest(cf=self.name)
        )
        cf: fleet_pb2.Cf = r.cf
        return cf

    async def takeoff(
        self, height: float = 1.0, duration_s: float | None = None, *,
        lease: AsyncLease | str | None = None,
    ) -> list[str]:
        """Take off and hover."""
        return await self.fleet.takeoff(
            self.name, height, duration_s, lease=lease or self._lease
        )

    async def land(
        self, duration_s: float | None = None, *, lease: AsyncLease | str | None = None
    ) -> list[str]:
        """Land where it is."""
        return await self.fleet.land(self.name, duration_s, lease=lease or self._lease)

    async def goto(
        self, x: float, y: float, z: float, yaw: float = 0.0, duration: float = 2.0, *,
        relative: bool = False, lease: AsyncLease | str | None = None,
    ) -> None:
        """Fly straight to (x, y, z) in ``duration`` seconds."""
        await self.fleet._unary(
            "GoTo",
            self.fleet.stubs.flight.GoTo,
            flight_pb2.GoToRequest(
                cf=self.name,
                lease_id=self._lid(lease),
                position=common_pb2.Vector3(x=x, y=y, z=z),
                yaw=yaw,
                duration=_dur(duration),
                relative=relative,
            ),
        )

    async def set_pid_gains(
        self, loop: PidLoopName, kp: float, ki: float, kd: float, i_limit: float = 0.0, *,
        preload: bool = False, lease: AsyncLease | str | None = None,
    ) -> list[str]:
        """Write one PID loop's gains."""
        return await self.fleet.set_pid_gains(
            self.name, loop, kp, ki, kd, i_limit, preload=preload, lease=lease or self._lease
        )

    async def select_controller(
        self, kind: ControllerName, *, lease: AsyncLease | str | None = None
    ) -> list[str]:
        """Switch the active controller."""
        return await self.fleet.select_controller(self.name, kind, lease=lease or self._lease)

    async def set_localization_params(
        self, *, step_h: float, k1: float, k2: float, k3: float, agent: int,
        tdma_slot: int = 0, lease: AsyncLease | str | None = None,
    ) -> None:
        """Set the distributed localization's parameters."""
        await self.fleet._unary(
            "SetComputationParams",
            self.fleet.stubs.computation.SetComputationParams,
            computation_pb2.SetComputationParamsRequest(
                cf=self.name,
                lease_id=self._lid(lease),
                localization=localization(
                    step_h=step_h, k1=k1, k2=k2, k3=k3, agent=agent, tdma_slot=tdma_slot
                ),
            ),
        )

    async def controller(self) -> controller_pb2.GetControllerResponse:
        """The active controller."""
        r: controller_pb2.GetControllerResponse = await self.fleet._unary(
            "GetController",
            self.fleet.stubs.controller.GetController,
            controller_pb2.GetControllerRequest(cf=self.name),
        )
        return r


_dur = duration


class AsyncFleet:
    """A ``grpc.aio`` connection to radiod. Create with ``await AsyncFleet.connect(...)``."""

    def __init__(self, stubs: AioStubs, token: str | None = None) -> None:
        self.stubs = stubs
        self._md = metadata(token)
        self._leases: list[AsyncLease] = []

    @classmethod
    async def connect(
        cls,
        addr: str = "localhost:50051",
        token: str | None = None,
        tls_ca: str | bytes | None = None,
        *,
        timeout: float | None = 10.0,
    ) -> AsyncFleet:
        """Connect (see :meth:`radiod_client.Fleet.connect`)."""
        stubs = connect_aio(strip_scheme(addr), credentials=credentials(tls_ca))
        if timeout is not None:
            try:
                await asyncio.wait_for(stubs.channel.channel_ready(), timeout)
            except asyncio.TimeoutError:
                await stubs.close()
                raise RadiodError(
                    "connect", grpc.StatusCode.UNAVAILABLE, f"radiod at {addr} did not answer"
                ) from None
        return cls(stubs, token)

    async def close(self) -> None:
        """Release this client's leases and close the channel."""
        for lease in list(self._leases):
            try:
                await lease.release()
            except RadiodError:
                pass
        await self.stubs.close()

    async def __aenter__(self) -> AsyncFleet:
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        await self.close()

    async def _unary(self, method: str, fn: Callable[..., Awaitable[T]], req: object) -> T:
        try:
            return await fn(req, metadata=self._md)
        except grpc.aio.AioRpcError as e:
            raise rpc_error(method, e) from None

    def _stream(self, method: str, fn: Callable[..., Any], req: object) -> AsyncStream[Any]:
        return AsyncStream(method, fn(req, metadata=self._md))

    def _forget(self, lease: AsyncLease) -> None:
        if lease in self._leases:
            self._leases.remove(lease)

    def _lease_id(self, names: Sequence[str] | None, lease: AsyncLease | str | None) -> str:
        if isinstance(lease, str):
            return lease
        if lease is not None:
            return lease.id
        for candidate in self._leases:
            if names is not None and candidate.covers(names):
                return candidate.id
        if names is None and len(self._leases) == 1 and not self._leases[0].ended:
            return self._leases[0].id
        raise LeaseRequired("no open lease covers the target: use `async with await fleet.lease(...)`")

    def __getitem__(self, name: str) -> AsyncCrazyflie:
        return AsyncCrazyflie(self, name)

    async def cfs(self, which: TargetLike = None) -> list[fleet_pb2.Cf]:
        """The Crazyflies, sorted by name."""
        r = await self._unary(
            "ListCfs", self.stubs.fleet.ListCfs, fleet_pb2.ListCfsRequest(target=target(which))
        )
        return list(r.cfs)

    def watch(self, which: TargetLike = None) -> AsyncStream[fleet_pb2.WatchFleetResponse]:
        """Fleet events."""
        return self._stream(
            "WatchFleet", self.stubs.fleet.WatchFleet, fleet_pb2.WatchFleetRequest(target=target(which))
        )

    async def wait_state(
        self,
        which: TargetLike,
        states: Sequence[common_pb2.FlightState.ValueType | str] | str,
        timeout: float = 60.0,
    ) -> list[fleet_pb2.Cf]:
        """Wait until every targeted Crazyflie is in one of ``states`` (TimeoutError after
        ``timeout`` seconds; RadiodError if one enters EMERGENCY)."""
        wanted = {_state(states)} if isinstance(states, str) else {_state(s) for s in states}
        current = {c.name: c for c in await self.cfs(which)}
        stream = self.watch(which)

        async def run() -> list[fleet_pb2.Cf]:
            while True:
                for c in current.values():
                    if c.state == common_pb2.FLIGHT_STATE_EMERGENCY:
                        raise RadiodError(
                            "wait_state", grpc.StatusCode.FAILED_PRECONDITION, f"{c.name} is EMERGENCY"
                        )
                if current and all(c.state in wanted for c in current.values()):
                    return sorted(current.values(), key=lambda c: c.name)
                ev = await stream.__anext__()
                if ev.kind == fleet_pb2.FLEET_EVENT_KIND_REMOVED:
                    current.pop(ev.cf.name, None)
                else:
                    current[ev.cf.name] = ev.cf

        try:
            return await asyncio.wait_for(run(), timeout)
        finally:
            stream.cancel()

    async def wait_ready(self, which: TargetLike = None, timeout: float = 60.0) -> list[fleet_pb2.Cf]:
        """Wait until every targeted Crazyflie has connected and initialised."""
        return await self.wait_state(which, list(READY_OR_BEYOND), timeout)

    async def lease(
        self, which: TargetLike = "all", *, ttl: float = 5.0, end: EndActionName = "land",
        holder_name: str | None = None, preempt: bool = False,
    ) -> AsyncLease:
        """Acquire a control lease (``async with await fleet.lease(...)``)."""
        r = await self._unary(
            "AcquireLease",
            self.stubs.lease.AcquireLease,
            lease_pb2.AcquireLeaseRequest(
                target=target(which), ttl=duration(ttl), end_action=end_action(end),
                holder=holder_name or holder(), preempt=preempt,
            ),
        )
        lease = AsyncLease(self, r.lease)
        self._leases.append(lease)
        return lease

    async def takeoff(
        self, which: TargetLike, height: float = 1.0, duration_s: float | None = None,
        how: RoutineName = "default", *, lease: AsyncLease | str | None = None,
    ) -> list[str]:
        """Take off (returns once each started the routine)."""
        r = await self._unary(
            "Takeoff",
            self.stubs.flight.Takeoff,
            flight_pb2.TakeoffRequest(
                target=target(which), lease_id=self._lease_id(names_of(which), lease),
                height=height, duration=duration(duration_s), routine=routine(how),
            ),
        )
        return list(r.names)

    async def land(
        self, which: TargetLike, duration_s: float | None = None, how: RoutineName = "default",
        *, lease: AsyncLease | str | None = None,
    ) -> list[str]:
        """Land (returns once each started the routine)."""
        r = await self._unary(
            "Land",
            self.stubs.flight.Land,
            flight_pb2.LandRequest(
                target=target(which), lease_id=self._lease_id(names_of(which), lease),
                duration=duration(duration_s), routine=routine(how),
            ),
        )
        return list(r.names)

    async def estop(self, which: TargetLike = "all", reason: str = "") -> flight_pb2.EmergencyStopResponse:
        """Emergency stop (no lease needed)."""
        r: flight_pb2.EmergencyStopResponse = await self._unary(
            "EmergencyStop",
            self.stubs.flight.EmergencyStop,
            flight_pb2.EmergencyStopRequest(target=target(which), reason=reason),
        )
        return r

    async def set_pid_gains(
        self, which: TargetLike, loop: PidLoopName, kp: float, ki: float, kd: float,
        i_limit: float = 0.0, *, preload: bool = False, lease: AsyncLease | str | None = None,
    ) -> list[str]:
        """Write one PID loop's gains."""
        r = await self._unary(
            "SetPidGains",
            self.stubs.controller.SetPidGains,
            controller_pb2.SetPidGainsRequest(
                target=target(which), lease_id=self._lease_id(names_of(which), lease),
                gains=[controller_pb2.PidGains(loop=pid_loop(loop), kp=kp, ki=ki, kd=kd, i_limit=i_limit)],
                preload=preload,
            ),
        )
        return list(r.names)

    async def select_controller(
        self, which: TargetLike, kind: ControllerName, *, lease: AsyncLease | str | None = None
    ) -> list[str]:
        """Switch the active controller."""
        r = await self._unary(
            "SelectController",
            self.stubs.controller.SelectController,
            controller_pb2.SelectControllerRequest(
                target=target(which), lease_id=self._lease_id(names_of(which), lease),
                type=controller_type(kind),
            ),
        )
        return list(r.names)

    def telemetry(self, which: TargetLike = None, rate_hz: int = 10) -> AsyncStream[telemetry_pb2.StreamStateResponse]:
        """State batches at ``rate_hz``."""
        return self._stream(
            "StreamState", self.stubs.telemetry.StreamState,
            telemetry_pb2.StreamStateRequest(target=target(which), rate_hz=rate_hz),
        )

    def log(self, which: TargetLike, variables: Sequence[str], rate_hz: int = 10) -> AsyncStream[log_pb2.SubscribeLogResponse]:
        """Log samples."""
        return self._stream(
            "SubscribeLog", self.stubs.log.SubscribeLog,
            log_pb2.SubscribeLogRequest(target=target(which), variables=list(variables), rate_hz=rate_hz),
        )

    def console(self, which: TargetLike = None, backlog_lines: int = 0) -> AsyncStream[console_pb2.StreamConsoleResponse]:
        """Console lines."""
        return self._stream(
            "StreamConsole", self.stubs.console.StreamConsole,
            console_pb2.StreamConsoleRequest(target=target(which), backlog_lines=backlog_lines),
        )

    def computation(self, which: TargetLike = None, include_network: bool = False) -> AsyncStream[computation_pb2.StreamComputationResponse]:
        """Computation traffic."""
        return self._stream(
            "StreamComputation", self.stubs.computation.StreamComputation,
            computation_pb2.StreamComputationRequest(target=target(which), include_network=include_network),
        )
