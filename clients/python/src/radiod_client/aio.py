"""The asyncio API: :class:`AsyncFleet`, :class:`AsyncCrazyflie`, :class:`AsyncLease` and
:class:`AsyncStream`. This is the one implementation of the ergonomic API: the synchronous
:mod:`radiod_client.client` runs these same calls on a private event loop, so both offer every
call under the same name, parameters and docstring (``tests/test_api_parity.py`` checks it).

::

    async with await AsyncFleet.connect("localhost:50051") as fleet:
        await fleet.wait_ready()
        async with await fleet.lease(["cf1"]) as lease:   # KeepAlive runs in a task
            await lease.takeoff(height=0.8)
            await fleet.wait_state("cf1", "flying")
            await fleet["cf1"].goto(0.0, 0.5, 0.8, duration=2.0)
            await lease.land()
        # the lease is released here (and the vehicles land if the block raised)

Every method maps to one RPC of ``radiod.v1``; see the proto files for units (SI, mocap world
frame, z up), validation and error codes. A failed call raises :class:`RadiodError`.
"""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterable, AsyncIterator, Awaitable, Callable, Iterable, Sequence
from types import TracebackType
from typing import Any, Generic, TypeAlias, TypeVar

import grpc
import grpc.aio

from radiod_client import AioStubs, connect_aio
from radiod_client._util import (
    READY_OR_BEYOND,
    ControllerName,
    BiasModeName,
    EncodingName,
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
    from_param_value,
    holder,
    localization,
    metadata,
    names_of,
    param_value,
    pid_loop,
    routine,
    rpc_error,
    seconds,
    state_encoding,
    bias_mode,
    strip_scheme,
    target,
)
from radiod_client.v1 import (
    common_pb2,
    computation_pb2,
    console_pb2,
    controller_pb2,
    fault_pb2,
    fleet_pb2,
    flight_pb2,
    lease_pb2,
    log_pb2,
    network_pb2,
    params_pb2,
    recording_pb2,
    setpoint_pb2,
    telemetry_pb2,
)

__all__ = ["AsyncCrazyflie", "AsyncFleet", "AsyncLease", "AsyncStream", "StateLike"]

T = TypeVar("T")

StateLike: TypeAlias = "common_pb2.FlightState.ValueType | str"
"""A flight state: a FlightState value or its name without the prefix (``"flying"``)."""


def _state(s: StateLike) -> common_pb2.FlightState.ValueType:
    if isinstance(s, str):
        return common_pb2.FlightState.Value("FLIGHT_STATE_" + s.upper().replace("-", "_"))
    return s


class AsyncStream(Generic[T]):
    """A server stream. Iterating yields each message; it ends when the stream ends or after
    :meth:`cancel`. ``dropped`` is the count of messages radiod discarded because this client
    read too slowly (from the newest message). Use it as a context manager to cancel on exit.
    """

    def __init__(self, method: str, call: Any) -> None:
        self._method = method
        self._call = call
        self._it: AsyncIterator[T] = call.__aiter__()
        self._cancelled = False
        self.dropped = 0
        """Messages radiod discarded for this stream so far."""

    def __aiter__(self) -> AsyncStream[T]:
        return self

    async def __anext__(self) -> T:
        try:
            msg = await self._it.__anext__()
        except grpc.aio.AioRpcError as e:
            if self._cancelled and e.code() == grpc.StatusCode.CANCELLED:
                raise StopAsyncIteration from None
            raise rpc_error(self._method, e) from None
        except asyncio.CancelledError:
            # grpc.aio reports a call cancelled here as the read being cancelled; a task
            # cancelled from outside is not ours to swallow.
            if self._cancelled:
                raise StopAsyncIteration from None
            raise
        self.dropped = int(getattr(msg, "dropped", self.dropped))
        return msg

    def cancel(self) -> None:
        """End the stream (radiod frees what it held for it, e.g. log blocks)."""
        self._cancelled = True
        self._call.cancel()

    async def take(self, n: int, timeout: float | None = None) -> list[T]:
        """The next ``n`` messages (fewer if the stream ends or ``timeout`` seconds pass),
        then cancel the stream."""
        out: list[T] = []

        async def collect() -> None:
            async for msg in self:
                out.append(msg)
                if len(out) >= n:
                    return

        try:
            await asyncio.wait_for(collect(), timeout)
        except asyncio.TimeoutError:
            pass
        finally:
            self.cancel()
        return out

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
    """A control lease on a fixed set of Crazyflies (``lease.proto``).

    While open, a ``Lease.KeepAlive`` stream is kept alive in the background, heartbeating
    every ttl/3, so radiod ends the lease within one TTL if this process dies. Leaving the
    ``with`` block releases it: normally with the lease's own end action; when the block
    raised, with LAND (a script that failed should not leave vehicles in the air).

    Commanding methods on the lease address every Crazyflie it covers; ``lease["cf1"]`` is a
    Crazyflie bound to it.
    """

    def __init__(self, fleet: AsyncFleet, info: lease_pb2.LeaseInfo) -> None:
        self._fleet = fleet
        self.info = info
        """The LeaseInfo radiod returned (refreshed by each heartbeat)."""
        self.id = info.lease_id
        """The lease id to put in requests."""
        self.names: tuple[str, ...] = tuple(info.names)
        """The Crazyflies it covers, sorted."""
        self.ended = False
        """True once radiod reported the lease ended (see ``info.end_reason``)."""
        self._stop = asyncio.Event()
        self._task = asyncio.get_running_loop().create_task(
            self._keepalive(), name=f"radiod-lease-{self.id[:8]}"
        )

    async def _requests(self) -> AsyncIterator[lease_pb2.KeepAliveRequest]:
        ttl = seconds(self.info.ttl) or 5.0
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
            # Cancelled on release, or the server went away: either way the lease is over
            # (radiod applies the end action).
            pass
        finally:
            self.ended = True

    def covers(self, names: Sequence[str]) -> bool:
        """True if every name is covered by this (still open) lease."""
        return not self.ended and all(n in self.names for n in names)

    async def release(self, end: EndActionName = "default") -> lease_pb2.LeaseInfo:
        """End the lease now, with its own end action (``"default"``) or the one given.
        Idempotent."""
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

    async def renew(self) -> lease_pb2.LeaseInfo:
        """Push the expiry out by one TTL now (the KeepAlive stream does this on its own)."""
        r = await self._fleet._unary(
            "RenewLease",
            self._fleet.stubs.lease.RenewLease,
            lease_pb2.RenewLeaseRequest(lease_id=self.id),
        )
        info: lease_pb2.LeaseInfo = r.lease
        return info

    def __getitem__(self, name: str) -> AsyncCrazyflie:
        if name not in self.names:
            raise KeyError(f"{name} is not covered by this lease ({', '.join(self.names)})")
        return AsyncCrazyflie(self._fleet, name, lease=self)

    async def takeoff(
        self, height: float = 1.0, duration_s: float | None = None, how: RoutineName = "default"
    ) -> list[str]:
        """Take off every covered Crazyflie (see the fleet's ``takeoff``)."""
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
    """One Crazyflie, by name. Reading methods need no lease; commanding ones use ``lease``
    (given here or per call) or else any open lease of the fleet that covers this Crazyflie,
    and raise :class:`LeaseRequired` if there is none."""

    def __init__(self, fleet: AsyncFleet, name: str, lease: AsyncLease | None = None) -> None:
        self.fleet = fleet
        self.name = name
        self._lease = lease

    def __repr__(self) -> str:
        return f"Crazyflie({self.name!r})"

    async def _lid(self, lease: AsyncLease | str | None) -> str:
        return await self.fleet._lease_id([self.name], lease or self._lease)

    async def info(self) -> fleet_pb2.Cf:
        """This Crazyflie as radiod sees it (state, health, lease holder)."""
        r = await self.fleet._unary(
            "GetCf", self.fleet.stubs.fleet.GetCf, fleet_pb2.GetCfRequest(cf=self.name)
        )
        cf: fleet_pb2.Cf = r.cf
        return cf

    async def _get_state(self) -> common_pb2.FlightState.ValueType:
        return (await self.info()).state

    @property
    def state(self) -> Awaitable[common_pb2.FlightState.ValueType]:
        """The session state now (in asyncio: ``await cf.state``)."""
        return self._get_state()

    async def takeoff(
        self,
        height: float = 1.0,
        duration_s: float | None = None,
        how: RoutineName = "default",
        *,
        lease: AsyncLease | str | None = None,
    ) -> list[str]:
        """Climb ``height`` metres and hover; returns once the routine started."""
        return await self.fleet.takeoff(
            self.name, height, duration_s, how, lease=lease or self._lease
        )

    async def land(
        self,
        duration_s: float | None = None,
        how: RoutineName = "default",
        *,
        lease: AsyncLease | str | None = None,
    ) -> list[str]:
        """Land where it is; returns once the routine started."""
        return await self.fleet.land(self.name, duration_s, how, lease=lease or self._lease)

    async def goto(
        self,
        x: float,
        y: float,
        z: float,
        yaw: float = 0.0,
        duration: float = 2.0,
        *,
        relative: bool = False,
        lease: AsyncLease | str | None = None,
    ) -> None:
        """Fly straight to (x, y, z) in ``duration`` seconds (mocap world frame, z up,
        metres; offsets with ``relative``). Returns at once."""
        await self.fleet._unary(
            "GoTo",
            self.fleet.stubs.flight.GoTo,
            flight_pb2.GoToRequest(
                cf=self.name,
                lease_id=await self._lid(lease),
                position=common_pb2.Vector3(x=x, y=y, z=z),
                yaw=yaw,
                duration=_dur(duration),
                relative=relative,
            ),
        )

    async def estop(self, reason: str = "") -> flight_pb2.EmergencyStopResponse:
        """Stop the motors now (no lease needed)."""
        return await self.fleet.estop(self.name, reason)

    async def controller(self) -> controller_pb2.GetControllerResponse:
        """The active controller and the thrust controller's state."""
        r: controller_pb2.GetControllerResponse = await self.fleet._unary(
            "GetController",
            self.fleet.stubs.controller.GetController,
            controller_pb2.GetControllerRequest(cf=self.name),
        )
        return r

    async def set_pid_gains(
        self,
        loop: PidLoopName,
        kp: float,
        ki: float,
        kd: float,
        i_limit: float = 0.0,
        *,
        preload: bool = False,
        lease: AsyncLease | str | None = None,
    ) -> list[str]:
        """Write one PID loop's gains (firmware units; see controller.proto)."""
        return await self.fleet.set_pid_gains(
            self.name, loop, kp, ki, kd, i_limit, preload=preload, lease=lease or self._lease
        )

    async def set_sgsf_gains(
        self, k: Sequence[float], *, preload: bool = False, lease: AsyncLease | str | None = None
    ) -> list[str]:
        """Write the 4x24 SGSF matrix, row-major (96 values)."""
        r = await self.fleet._unary(
            "SetSgsfGains",
            self.fleet.stubs.controller.SetSgsfGains,
            controller_pb2.SetSgsfGainsRequest(
                target=target(self.name),
                lease_id=await self._lid(lease),
                matrix=controller_pb2.SgsfMatrix(k=list(k)),
                preload=preload,
            ),
        )
        return list(r.names)

    async def select_controller(
        self,
        kind: ControllerName | controller_pb2.ControllerType.ValueType,
        *,
        lease: AsyncLease | str | None = None,
    ) -> list[str]:
        """Switch the active controller (``"pid"``, ``"sgsf"`` or ``"bypass"``)."""
        return await self.fleet.select_controller(self.name, kind, lease=lease or self._lease)

    async def set_thrust_controller(
        self, enabled: bool, *, lease: AsyncLease | str | None = None
    ) -> None:
        """Turn the thrust controller on or off."""
        await self.fleet._unary(
            "SetThrustController",
            self.fleet.stubs.controller.SetThrustController,
            controller_pb2.SetThrustControllerRequest(
                target=target(self.name), lease_id=await self._lid(lease), enabled=enabled
            ),
        )

    async def computation(self) -> computation_pb2.GetComputationResponse:
        """The installed computation, whether it runs, its rate and parameters."""
        r: computation_pb2.GetComputationResponse = await self.fleet._unary(
            "GetComputation",
            self.fleet.stubs.computation.GetComputation,
            computation_pb2.GetComputationRequest(cf=self.name),
        )
        return r

    async def set_localization_params(
        self,
        *,
        step_h: float,
        k1: float,
        k2: float,
        k3: float,
        agent: int,
        tdma_slot: int = 0,
        lease: AsyncLease | str | None = None,
    ) -> None:
        """Set the distributed localization's parameters (see docs/localization.md)."""
        await self.fleet._unary(
            "SetComputationParams",
            self.fleet.stubs.computation.SetComputationParams,
            computation_pb2.SetComputationParamsRequest(
                cf=self.name,
                lease_id=await self._lid(lease),
                localization=localization(
                    step_h=step_h, k1=k1, k2=k2, k3=k3, agent=agent, tdma_slot=tdma_slot
                ),
            ),
        )

    async def get_param(self, name: str) -> int | float:
        """Read a parameter ("group.name"), fresh from the Crazyflie."""
        r = await self.fleet._unary(
            "GetParam",
            self.fleet.stubs.params.GetParam,
            params_pb2.GetParamRequest(cf=self.name, name=name),
        )
        return from_param_value(r.value)

    async def set_param(
        self, name: str, value: int | float, *, lease: AsyncLease | str | None = None
    ) -> int | float:
        """Write a parameter; returns the value the firmware holds afterwards."""
        r = await self.fleet._unary(
            "SetParam",
            self.fleet.stubs.params.SetParam,
            params_pb2.SetParamRequest(
                cf=self.name,
                lease_id=await self._lid(lease),
                assignment=params_pb2.ParamAssignment(name=name, value=param_value(value)),
            ),
        )
        return from_param_value(r.value)

    def telemetry(self, rate_hz: int = 10) -> AsyncStream[telemetry_pb2.StreamStateResponse]:
        """This Crazyflie's state at ``rate_hz``."""
        return self.fleet.telemetry(self.name, rate_hz)

    def log(
        self, variables: Sequence[str], rate_hz: int = 10
    ) -> AsyncStream[log_pb2.SubscribeLogResponse]:
        """Subscribe to log variables."""
        return self.fleet.log(self.name, variables, rate_hz)

    def console(self, backlog_lines: int = 0) -> AsyncStream[console_pb2.StreamConsoleResponse]:
        """This Crazyflie's console lines."""
        return self.fleet.console(self.name, backlog_lines)

    async def wait_state(
        self, states: Sequence[StateLike] | str, timeout: float = 60.0
    ) -> fleet_pb2.Cf:
        """Wait until this Crazyflie is in one of ``states``; returns it."""
        return (await self.fleet.wait_state(self.name, states, timeout))[0]


_dur = duration


class AsyncFleet:
    """A connection to radiod and the fleet it serves. Create with :meth:`connect`; use as a
    context manager (or call :meth:`close`)."""

    def __init__(self, stubs: AioStubs, token: str | None = None) -> None:
        self.stubs = stubs
        """The generated stubs, for anything this API does not wrap."""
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
        """Connect to radiod at ``addr`` (``host:port``; ``http://`` is accepted). ``token``
        is sent as ``authorization: Bearer``; ``tls_ca`` (a PEM path or bytes) turns TLS on.
        Waits up to ``timeout`` seconds for the channel (``None``: connect lazily) and raises
        :class:`RadiodError` with UNAVAILABLE if radiod does not answer."""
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

    # -- plumbing ---------------------------------------------------------------------------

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

    async def _lease_id(
        self, names: Sequence[str] | None, lease: AsyncLease | str | None
    ) -> str:
        if isinstance(lease, str):
            return lease
        if lease is not None:
            return lease.id
        # "all" or a group: the lease must cover every current Crazyflie.
        wanted = names if names is not None else (await self.names() if self._leases else [])
        for candidate in self._leases:
            if candidate.covers(wanted):
                return candidate.id
        raise LeaseRequired(
            f"no open lease covers {', '.join(names) if names else 'the target'}: "
            "use `with fleet.lease([...]):` or pass lease="
        )

    # -- fleet ------------------------------------------------------------------------------

    async def cfs(self, which: TargetLike = None) -> list[fleet_pb2.Cf]:
        """The Crazyflies (all, or a target), sorted by name."""
        r = await self._unary(
            "ListCfs", self.stubs.fleet.ListCfs, fleet_pb2.ListCfsRequest(target=target(which))
        )
        return list(r.cfs)

    async def names(self) -> list[str]:
        """Every Crazyflie's name, sorted."""
        return [c.name for c in await self.cfs()]

    def __getitem__(self, name: str) -> AsyncCrazyflie:
        return AsyncCrazyflie(self, name)

    def cf(self, name: str) -> AsyncCrazyflie:
        """The Crazyflie called ``name`` (not checked until a call is made)."""
        return AsyncCrazyflie(self, name)

    def watch(self, which: TargetLike = None) -> AsyncStream[fleet_pb2.WatchFleetResponse]:
        """Fleet events: a SNAPSHOT per Crazyflie, then ADDED/UPDATED/REMOVED."""
        return self._stream(
            "WatchFleet",
            self.stubs.fleet.WatchFleet,
            fleet_pb2.WatchFleetRequest(target=target(which)),
        )

    async def wait_state(
        self,
        which: TargetLike,
        states: Sequence[StateLike] | str,
        timeout: float = 60.0,
        *,
        fail: Sequence[common_pb2.FlightState.ValueType] = (common_pb2.FLIGHT_STATE_EMERGENCY,),
    ) -> list[fleet_pb2.Cf]:
        """Wait until every targeted Crazyflie is in one of ``states`` (names like
        ``"flying"`` or FlightState values). Raises :class:`TimeoutError` after ``timeout``
        seconds, and :class:`RadiodError` (FAILED_PRECONDITION) if one enters a ``fail``
        state."""
        wanted = {_state(states)} if isinstance(states, str) else {_state(s) for s in states}
        current = {c.name: c for c in await self.cfs(which)}
        stream = self.watch(which)

        async def run() -> list[fleet_pb2.Cf]:
            while True:
                bad = [c for c in current.values() if c.state in fail]
                if bad:
                    raise RadiodError(
                        "wait_state",
                        grpc.StatusCode.FAILED_PRECONDITION,
                        f"{bad[0].name} is {common_pb2.FlightState.Name(bad[0].state)}",
                    )
                if current and all(c.state in wanted for c in current.values()):
                    return sorted(current.values(), key=lambda c: c.name)
                try:
                    ev = await stream.__anext__()
                except StopAsyncIteration:
                    raise asyncio.TimeoutError from None
                if ev.kind == fleet_pb2.FLEET_EVENT_KIND_REMOVED:
                    current.pop(ev.cf.name, None)
                else:
                    current[ev.cf.name] = ev.cf

        try:
            return await asyncio.wait_for(run(), timeout)
        except asyncio.TimeoutError:
            waiting = [
                f"{c.name}={common_pb2.FlightState.Name(c.state)}"
                for c in current.values()
                if c.state not in wanted
            ]
            raise TimeoutError(f"after {timeout} s still waiting for {', '.join(waiting)}") from None
        finally:
            stream.cancel()

    async def wait_ready(self, which: TargetLike = None, timeout: float = 60.0) -> list[fleet_pb2.Cf]:
        """Wait until every targeted Crazyflie has connected and initialised."""
        return await self.wait_state(which, list(READY_OR_BEYOND), timeout)

    # -- leases -----------------------------------------------------------------------------

    async def lease(
        self,
        which: TargetLike = "all",
        *,
        ttl: float = 5.0,
        end: EndActionName = "land",
        holder_name: str | None = None,
        preempt: bool = False,
    ) -> AsyncLease:
        """Acquire a control lease (use it as a context manager). ``end`` is what radiod does
        to airborne vehicles when the lease ends without an explicit action (expiry, broken
        stream): ``"land"`` (the default here), ``"hold"`` or the server's default."""
        r = await self._unary(
            "AcquireLease",
            self.stubs.lease.AcquireLease,
            lease_pb2.AcquireLeaseRequest(
                target=target(which),
                ttl=duration(ttl),
                end_action=end_action(end),
                holder=holder_name or holder(),
                preempt=preempt,
            ),
        )
        lease = AsyncLease(self, r.lease)
        self._leases.append(lease)
        return lease

    async def leases(self) -> list[lease_pb2.LeaseInfo]:
        """The leases in force (ids blanked), oldest first."""
        r = await self._unary(
            "ListLeases", self.stubs.lease.ListLeases, lease_pb2.ListLeasesRequest()
        )
        return list(r.leases)

    # -- flight -----------------------------------------------------------------------------

    async def takeoff(
        self,
        which: TargetLike,
        height: float = 1.0,
        duration_s: float | None = None,
        how: RoutineName = "default",
        *,
        lease: AsyncLease | str | None = None,
    ) -> list[str]:
        """Take off to ``height`` metres above where each stands; returns the names once
        each started the routine (wait with ``wait_state(..., "flying")``)."""
        r = await self._unary(
            "Takeoff",
            self.stubs.flight.Takeoff,
            flight_pb2.TakeoffRequest(
                target=target(which),
                lease_id=await self._lease_id(names_of(which), lease),
                height=height,
                duration=duration(duration_s),
                routine=routine(how),
            ),
        )
        return list(r.names)

    async def land(
        self,
        which: TargetLike,
        duration_s: float | None = None,
        how: RoutineName = "default",
        *,
        lease: AsyncLease | str | None = None,
    ) -> list[str]:
        """Land where they are; returns once each started the routine."""
        r = await self._unary(
            "Land",
            self.stubs.flight.Land,
            flight_pb2.LandRequest(
                target=target(which),
                lease_id=await self._lease_id(names_of(which), lease),
                duration=duration(duration_s),
                routine=routine(how),
            ),
        )
        return list(r.names)

    async def estop(
        self, which: TargetLike = "all", reason: str = ""
    ) -> flight_pb2.EmergencyStopResponse:
        """Emergency stop: motors off now. Needs no lease."""
        r: flight_pb2.EmergencyStopResponse = await self._unary(
            "EmergencyStop",
            self.stubs.flight.EmergencyStop,
            flight_pb2.EmergencyStopRequest(target=target(which), reason=reason),
        )
        return r

    async def stream_setpoints(
        self,
        setpoints: Iterable[tuple[str, setpoint_pb2.Setpoint]]
        | AsyncIterable[tuple[str, setpoint_pb2.Setpoint]],
        *,
        lease: AsyncLease | str | None = None,
    ) -> flight_pb2.StreamSetpointsResponse:
        """Send ``(cf, setpoint)`` pairs until the iterable ends (the caller paces it: a
        plain iterator may block between items, it is read on a worker thread); returns
        radiod's counts."""
        seen: set[str] = set()

        async def pairs() -> AsyncIterator[tuple[str, setpoint_pb2.Setpoint]]:
            if isinstance(setpoints, AsyncIterable):
                async for pair in setpoints:
                    yield pair
                return
            it = iter(setpoints)

            def pull() -> tuple[str, setpoint_pb2.Setpoint] | None:
                return next(it, None)

            loop = asyncio.get_running_loop()
            while (item := await loop.run_in_executor(None, pull)) is not None:
                yield item

        async def requests() -> AsyncIterator[flight_pb2.StreamSetpointsRequest]:
            async for cf, sp in pairs():
                lid = ""
                if cf not in seen:
                    lid = await self._lease_id([cf], lease)
                    seen.add(cf)
                yield flight_pb2.StreamSetpointsRequest(cf=cf, lease_id=lid, setpoint=sp)

        r: flight_pb2.StreamSetpointsResponse = await self._unary(
            "StreamSetpoints", self.stubs.flight.StreamSetpoints, requests()
        )
        return r

    async def geofence(self) -> flight_pb2.Geofence:
        """The box every position must stay in, and the speed limit."""
        r = await self._unary(
            "GetGeofence", self.stubs.flight.GetGeofence, flight_pb2.GetGeofenceRequest()
        )
        g: flight_pb2.Geofence = r.geofence
        return g

    # -- controller and computation ---------------------------------------------------------

    async def set_pid_gains(
        self,
        which: TargetLike,
        loop: PidLoopName,
        kp: float,
        ki: float,
        kd: float,
        i_limit: float = 0.0,
        *,
        preload: bool = False,
        lease: AsyncLease | str | None = None,
    ) -> list[str]:
        """Write one PID loop's gains on every targeted Crazyflie."""
        r = await self._unary(
            "SetPidGains",
            self.stubs.controller.SetPidGains,
            controller_pb2.SetPidGainsRequest(
                target=target(which),
                lease_id=await self._lease_id(names_of(which), lease),
                gains=[
                    controller_pb2.PidGains(
                        loop=pid_loop(loop), kp=kp, ki=ki, kd=kd, i_limit=i_limit
                    )
                ],
                preload=preload,
            ),
        )
        return list(r.names)

    async def select_controller(
        self,
        which: TargetLike,
        kind: ControllerName | controller_pb2.ControllerType.ValueType,
        *,
        lease: AsyncLease | str | None = None,
    ) -> list[str]:
        """Switch the active controller on every targeted Crazyflie."""
        r = await self._unary(
            "SelectController",
            self.stubs.controller.SelectController,
            controller_pb2.SelectControllerRequest(
                target=target(which),
                lease_id=await self._lease_id(names_of(which), lease),
                type=controller_type(kind),
            ),
        )
        return list(r.names)

    async def set_computation_enabled(
        self, which: TargetLike, enabled: bool, *, lease: AsyncLease | str | None = None
    ) -> list[str]:
        """Start or stop the on-board computation."""
        r = await self._unary(
            "SetComputationEnabled",
            self.stubs.computation.SetComputationEnabled,
            computation_pb2.SetComputationEnabledRequest(
                target=target(which),
                lease_id=await self._lease_id(names_of(which), lease),
                enabled=enabled,
            ),
        )
        return list(r.names)

    async def set_computation_rate(
        self, which: TargetLike, rate_hz: int, *, lease: AsyncLease | str | None = None
    ) -> list[str]:
        """Set the computation's step rate, Hz."""
        r = await self._unary(
            "SetComputationRate",
            self.stubs.computation.SetComputationRate,
            computation_pb2.SetComputationRateRequest(
                target=target(which),
                lease_id=await self._lease_id(names_of(which), lease),
                rate_hz=rate_hz,
            ),
        )
        return list(r.names)

    async def set_computation_encoding(
        self,
        which: TargetLike,
        encoding: EncodingName | computation_pb2.StateEncoding.ValueType,
        *,
        scale_exp: int | None = None,
        lease: AsyncLease | str | None = None,
    ) -> list[str]:
        """Set how the localization's state goes on the wire: ``"f32"`` (one packet per
        state), ``"f16"`` or ``"i16"`` (16-bit, both ring neighbours' states in one packet;
        ``scale_exp``, i16 only: a step of 2**scale_exp, -24 to 8, default -12)."""
        r = await self._unary(
            "SetComputationEncoding",
            self.stubs.computation.SetComputationEncoding,
            computation_pb2.SetComputationEncodingRequest(
                target=target(which),
                lease_id=await self._lease_id(names_of(which), lease),
                encoding=state_encoding(encoding),
                scale_exp=scale_exp,
            ),
        )
        return list(r.names)

    async def set_bias_estimation(
        self,
        which: TargetLike,
        mode: BiasModeName | computation_pb2.BiasMode.ValueType,
        *,
        gain: float | None = None,
        hold_s: float | None = None,
        gate_speed_m_s: float | None = None,
        gate_residual_m: float | None = None,
        lease: AsyncLease | str | None = None,
    ) -> list[str]:
        """Set the localization's on-board range-bias estimation: ``"off"``, ``"own"``
        (each agent its own bias) or ``"shared"`` (one for all agents; set it on every
        agent). ``gain`` in (0, 10] and ``hold_s`` (the bias stays at 0 this long after each
        enable, 0 to 60 s) default to radiod's schedule. The gain's gate, each value 0 to 10
        and 0 turning its factor off: ``gate_speed_m_s`` on the estimate's speed (default: no
        speed factor) and ``gate_residual_m`` on the range residual (default 0.4 m); each one
        not given is radiod's default. None of these goes with ``"off"``. Each vehicle logs its
        estimate as ``comp.bias``."""
        r = await self._unary(
            "SetBiasEstimation",
            self.stubs.computation.SetBiasEstimation,
            computation_pb2.SetBiasEstimationRequest(
                target=target(which),
                lease_id=await self._lease_id(names_of(which), lease),
                mode=bias_mode(mode),
                gain=gain,
                hold_s=hold_s,
                gate_speed_m_s=gate_speed_m_s,
                gate_residual_m=gate_residual_m,
            ),
        )
        return list(r.names)

    # -- streams ----------------------------------------------------------------------------

    def telemetry(
        self, which: TargetLike = None, rate_hz: int = 10
    ) -> AsyncStream[telemetry_pb2.StreamStateResponse]:
        """State batches (pose, velocity, attitude, battery, setpoint, link) at ``rate_hz``."""
        return self._stream(
            "StreamState",
            self.stubs.telemetry.StreamState,
            telemetry_pb2.StreamStateRequest(target=target(which), rate_hz=rate_hz),
        )

    def log(
        self, which: TargetLike, variables: Sequence[str], rate_hz: int = 10
    ) -> AsyncStream[log_pb2.SubscribeLogResponse]:
        """Log samples of ``variables`` ("group.name") at ``rate_hz``."""
        return self._stream(
            "SubscribeLog",
            self.stubs.log.SubscribeLog,
            log_pb2.SubscribeLogRequest(
                target=target(which), variables=list(variables), rate_hz=rate_hz
            ),
        )

    def console(
        self, which: TargetLike = None, backlog_lines: int = 0
    ) -> AsyncStream[console_pb2.StreamConsoleResponse]:
        """Console lines."""
        return self._stream(
            "StreamConsole",
            self.stubs.console.StreamConsole,
            console_pb2.StreamConsoleRequest(target=target(which), backlog_lines=backlog_lines),
        )

    def computation(
        self, which: TargetLike = None, include_network: bool = False
    ) -> AsyncStream[computation_pb2.StreamComputationResponse]:
        """Computation traffic (and, with ``include_network``, deliveries and drops)."""
        return self._stream(
            "StreamComputation",
            self.stubs.computation.StreamComputation,
            computation_pb2.StreamComputationRequest(
                target=target(which), include_network=include_network
            ),
        )

    # -- network ----------------------------------------------------------------------------

    async def graph(self) -> network_pb2.Graph:
        """The emulated network's graph."""
        r = await self._unary(
            "GetGraph", self.stubs.network.GetGraph, network_pb2.GetGraphRequest()
        )
        g: network_pb2.Graph = r.graph
        return g

    async def set_complete_graph(
        self, model: network_pb2.LinkModel | None = None, seed: int = 0
    ) -> network_pb2.Graph:
        """Replace the graph with a complete one over every Crazyflie."""
        names = await self.names()
        edges = [
            network_pb2.Edge(src=s, dst=d, model=model or network_pb2.LinkModel())
            for s in names
            for d in names
            if s != d
        ]
        r = await self._unary(
            "SetGraph",
            self.stubs.network.SetGraph,
            network_pb2.SetGraphRequest(graph=network_pb2.Graph(edges=edges, seed=seed)),
        )
        g: network_pb2.Graph = r.graph
        return g

    async def network_stats(self) -> network_pb2.GetNetworkStatsResponse:
        """Per-edge and per-agent counters."""
        r: network_pb2.GetNetworkStatsResponse = await self._unary(
            "GetNetworkStats",
            self.stubs.network.GetNetworkStats,
            network_pb2.GetNetworkStatsRequest(),
        )
        return r

    # -- recording --------------------------------------------------------------------------

    async def recording(self) -> recording_pb2.RecordingInfo | None:
        """The current or last recording, or ``None``."""
        r = await self._unary(
            "GetRecording", self.stubs.recording.GetRecording, recording_pb2.GetRecordingRequest()
        )
        return r.recording if r.HasField("recording") else None

    async def live_view(self) -> recording_pb2.LiveViewInfo | None:
        """The live Foxglove view: its ``url``, the viewers connected (``clients``), the
        messages ``published``, the events ``dropped`` because its queue was full, the frames
        dropped for slow viewers (``viewer_dropped``, and each viewer's own in ``viewers``),
        the connections ``refused`` over ``max_viewers``; ``None`` when it is off
        (``[daemon.live_view]``, ``radiod --live-view``)."""
        r = await self._unary(
            "GetRecording", self.stubs.recording.GetRecording, recording_pb2.GetRecordingRequest()
        )
        return r.live_view if r.HasField("live_view") else None

    async def start_recording(
        self, path: str = "", metadata: dict[str, str] | None = None
    ) -> recording_pb2.RecordingInfo:
        """Start recording to ``path`` (relative to radiod's recording directory)."""
        r = await self._unary(
            "StartRecording",
            self.stubs.recording.StartRecording,
            recording_pb2.StartRecordingRequest(path=path, metadata=metadata or {}),
        )
        info: recording_pb2.RecordingInfo = r.recording
        return info

    async def stop_recording(self) -> recording_pb2.RecordingInfo:
        """Stop the recording and close the file."""
        r = await self._unary(
            "StopRecording",
            self.stubs.recording.StopRecording,
            recording_pb2.StopRecordingRequest(),
        )
        info: recording_pb2.RecordingInfo = r.recording
        return info

    async def mark(self, label: str, note: str = "") -> None:
        """Add a mark to the running recording."""
        await self._unary(
            "AddMark",
            self.stubs.recording.AddMark,
            recording_pb2.AddMarkRequest(label=label, note=note),
        )

    # -- faults (simulated air only) ---------------------------------------------------------

    async def inject_faults(self, *specs: str) -> list[fault_pb2.InjectedFault]:
        """Inject faults into the simulated air, each in the short form of docs/faults.md
        (e.g. ``"mocap-cut:cf2@0s+2s"``), their times counted from now. All or nothing.
        A daemon on real radios refuses (``FAILED_PRECONDITION``)."""
        r: fault_pb2.InjectFaultsResponse = await self._unary(
            "InjectFaults",
            self.stubs.fault.InjectFaults,
            fault_pb2.InjectFaultsRequest(specs=list(specs)),
        )
        return list(r.faults)

    async def faults(self) -> list[fault_pb2.InjectedFault]:
        """Every fault the simulated air holds, pending or active, in injection order."""
        r: fault_pb2.ListFaultsResponse = await self._unary(
            "ListFaults", self.stubs.fault.ListFaults, fault_pb2.ListFaultsRequest()
        )
        return list(r.faults)

    async def clear_faults(self) -> int:
        """Drop every fault (cuts, losses and sags end at once); returns how many."""
        r: fault_pb2.ClearFaultsResponse = await self._unary(
            "ClearFaults", self.stubs.fault.ClearFaults, fault_pb2.ClearFaultsRequest()
        )
        return int(r.cleared)
