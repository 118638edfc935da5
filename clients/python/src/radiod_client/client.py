"""The synchronous ergonomic API: :class:`Fleet`, :class:`Crazyflie`, :class:`Lease` and
:class:`Stream`.

::

    from radiod_client import Fleet

    with Fleet.connect("localhost:50051") as fleet:
        fleet.wait_ready()
        with fleet.lease("all") as lease:        # KeepAlive runs in the background
            lease.takeoff(height=0.8)
            fleet.wait_state("all", "flying")
            fleet["cf1"].goto(0.5, 0.0, 0.8, duration=2.0)
            lease.land()
        # the lease is released here (and the vehicles land if the block raised)

This is a thin layer over :mod:`radiod_client.aio`: each :class:`Fleet` owns a private event
loop on a daemon thread (``radiod-client-loop``) and runs the asyncio call of the same name
there, blocking until it finishes. So a lease's KeepAlive stream is an asyncio task on that
thread, kept alive while the caller's thread sleeps or computes, and the methods may be called
from several threads at once. The docstrings are the asyncio methods' own (copied by
:func:`_doc`); ``tests/test_api_parity.py`` checks that both APIs have the same calls with the
same parameters.

Every method maps to one RPC of ``radiod.v1``; see the proto files for units (SI, mocap world
frame, z up), validation and error codes. A failed call raises :class:`RadiodError`.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import threading
from collections.abc import AsyncIterable, Callable, Coroutine, Iterable, Sequence
from types import TracebackType
from typing import Any, Generic, TypeVar

import grpc

from radiod_client import Stubs, connect
from radiod_client._util import (
    ControllerName,
    BiasModeName,
    EncodingName,
    EndActionName,
    PidLoopName,
    RadiodError,
    RoutineName,
    TargetLike,
    credentials,
    strip_scheme,
)
from radiod_client.aio import AsyncCrazyflie, AsyncFleet, AsyncLease, AsyncStream, StateLike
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
    recording_pb2,
    setpoint_pb2,
    telemetry_pb2,
)

__all__ = ["Crazyflie", "Fleet", "Lease", "Stream"]

T = TypeVar("T")
F = TypeVar("F", bound=Callable[..., Any])


def _doc(of: Any) -> Callable[[F], F]:
    """Give the decorated method the docstring of ``of``, its asyncio counterpart."""

    def put(f: F) -> F:
        f.__doc__ = of.__doc__
        return f

    return put


class _Loop:
    """A private asyncio event loop running on a daemon thread, for one :class:`Fleet`."""

    def __init__(self) -> None:
        self.loop = asyncio.new_event_loop()
        self._lock = threading.Lock()
        self._closed = False
        self._thread = threading.Thread(
            target=self.loop.run_forever, name="radiod-client-loop", daemon=True
        )
        self._thread.start()

    def run(self, coro: Coroutine[Any, Any, T]) -> T:
        """Run ``coro`` on the loop and block until it finishes; an exception it raises is
        raised here. If the waiting thread is interrupted (Ctrl-C), the call is cancelled. A
        call on a closed Fleet, or one still waiting when it closes, raises
        :class:`RadiodError` with CANCELLED."""
        if threading.current_thread() is self._thread:
            coro.close()
            raise RuntimeError("a blocking radiod_client call was made on its own event loop")
        with self._lock:
            if self._closed:
                coro.close()
                raise _closed()
            fut = asyncio.run_coroutine_threadsafe(coro, self.loop)
        try:
            return fut.result()
        except concurrent.futures.CancelledError:
            raise _closed() from None
        except BaseException:
            fut.cancel()
            raise

    def call(self, fn: Callable[[], T]) -> T:
        """Run a plain function on the loop's thread (grpc.aio creates calls only there)."""

        async def on_loop() -> T:
            return fn()

        return self.run(on_loop())

    def soon(self, fn: Callable[[], object]) -> None:
        """Schedule ``fn`` on the loop without waiting (safe from any thread)."""
        with self._lock:
            if not self._closed:
                self.loop.call_soon_threadsafe(fn)

    def close(self) -> None:
        """Cancel what still runs on the loop (a stream another thread reads, say), then stop
        the loop and its thread."""
        with self._lock:
            if self._closed:
                return
            # From here on run() refuses; what it accepted before is a task by the time
            # cancel_the_rest runs (the loop runs callbacks in order).
            self._closed = True

        async def cancel_the_rest() -> None:
            me = asyncio.current_task()
            rest = [t for t in asyncio.all_tasks() if t is not me]
            for t in rest:
                t.cancel()
            if rest:
                await asyncio.wait(rest, timeout=2.0)

        asyncio.run_coroutine_threadsafe(cancel_the_rest(), self.loop).result(timeout=5.0)
        self.loop.call_soon_threadsafe(self.loop.stop)
        self._thread.join(timeout=5.0)
        if not self._thread.is_alive():
            self.loop.close()


def _closed() -> RadiodError:
    return RadiodError("radiod_client", grpc.StatusCode.CANCELLED, "the Fleet is closed")


def _lease(lease: Lease | str | None) -> AsyncLease | str | None:
    return lease._a if isinstance(lease, Lease) else lease


class Stream(Generic[T]):
    __doc__ = AsyncStream.__doc__

    def __init__(self, loop: _Loop, stream: AsyncStream[T]) -> None:
        self._loop = loop
        self._a = stream

    @property
    def dropped(self) -> int:
        """Messages radiod discarded for this stream so far."""
        return self._a.dropped

    def __iter__(self) -> Stream[T]:
        return self

    def __next__(self) -> T:
        try:
            return self._loop.run(self._a.__anext__())
        except StopAsyncIteration:
            raise StopIteration from None

    @_doc(AsyncStream.cancel)
    def cancel(self) -> None:
        # From any thread, also while another thread waits in __next__.
        self._loop.soon(self._a.cancel)

    @_doc(AsyncStream.take)
    def take(self, n: int, timeout: float | None = None) -> list[T]:
        return self._loop.run(self._a.take(n, timeout))

    def __enter__(self) -> Stream[T]:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.cancel()


class Lease:
    __doc__ = AsyncLease.__doc__

    def __init__(self, fleet: Fleet, lease: AsyncLease) -> None:
        self._fleet = fleet
        self._a = lease

    @property
    def info(self) -> lease_pb2.LeaseInfo:
        """The LeaseInfo radiod returned (refreshed by each heartbeat)."""
        return self._a.info

    @property
    def id(self) -> str:
        """The lease id to put in requests."""
        return self._a.id

    @property
    def names(self) -> tuple[str, ...]:
        """The Crazyflies it covers, sorted."""
        return self._a.names

    @property
    def ended(self) -> bool:
        """True once radiod reported the lease ended (see ``info.end_reason``)."""
        return self._a.ended

    @_doc(AsyncLease.covers)
    def covers(self, names: Sequence[str]) -> bool:
        return self._a.covers(names)

    @_doc(AsyncLease.release)
    def release(self, end: EndActionName = "default") -> lease_pb2.LeaseInfo:
        return self._fleet._run(self._a.release(end))

    @_doc(AsyncLease.renew)
    def renew(self) -> lease_pb2.LeaseInfo:
        return self._fleet._run(self._a.renew())

    def __getitem__(self, name: str) -> Crazyflie:
        self._a[name]  # raises KeyError for a name it does not cover
        return Crazyflie(self._fleet, name, lease=self)

    @_doc(AsyncLease.takeoff)
    def takeoff(
        self, height: float = 1.0, duration_s: float | None = None, how: RoutineName = "default"
    ) -> list[str]:
        return self._fleet._run(self._a.takeoff(height, duration_s, how))

    @_doc(AsyncLease.land)
    def land(self, duration_s: float | None = None, how: RoutineName = "default") -> list[str]:
        return self._fleet._run(self._a.land(duration_s, how))

    def __enter__(self) -> Lease:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self._fleet._run(self._a.__aexit__(exc_type, exc, tb))


class Crazyflie:
    __doc__ = AsyncCrazyflie.__doc__

    def __init__(self, fleet: Fleet, name: str, lease: Lease | None = None) -> None:
        self.fleet = fleet
        self.name = name
        self._lease = lease
        self._a = AsyncCrazyflie(fleet._a, name, lease._a if lease is not None else None)

    def __repr__(self) -> str:
        return repr(self._a)

    def _run(self, coro: Coroutine[Any, Any, T]) -> T:
        return self.fleet._run(coro)

    @_doc(AsyncCrazyflie.info)
    def info(self) -> fleet_pb2.Cf:
        return self._run(self._a.info())

    @property
    @_doc(vars(AsyncCrazyflie)["state"])
    def state(self) -> common_pb2.FlightState.ValueType:
        return self.info().state

    @_doc(AsyncCrazyflie.takeoff)
    def takeoff(
        self,
        height: float = 1.0,
        duration_s: float | None = None,
        how: RoutineName = "default",
        *,
        lease: Lease | str | None = None,
    ) -> list[str]:
        return self._run(self._a.takeoff(height, duration_s, how, lease=_lease(lease)))

    @_doc(AsyncCrazyflie.land)
    def land(
        self,
        duration_s: float | None = None,
        how: RoutineName = "default",
        *,
        lease: Lease | str | None = None,
    ) -> list[str]:
        return self._run(self._a.land(duration_s, how, lease=_lease(lease)))

    @_doc(AsyncCrazyflie.goto)
    def goto(
        self,
        x: float,
        y: float,
        z: float,
        yaw: float = 0.0,
        duration: float = 2.0,
        *,
        relative: bool = False,
        lease: Lease | str | None = None,
    ) -> None:
        self._run(
            self._a.goto(x, y, z, yaw, duration, relative=relative, lease=_lease(lease))
        )

    @_doc(AsyncCrazyflie.estop)
    def estop(self, reason: str = "") -> flight_pb2.EmergencyStopResponse:
        return self._run(self._a.estop(reason))

    @_doc(AsyncCrazyflie.controller)
    def controller(self) -> controller_pb2.GetControllerResponse:
        return self._run(self._a.controller())

    @_doc(AsyncCrazyflie.set_pid_gains)
    def set_pid_gains(
        self,
        loop: PidLoopName,
        kp: float,
        ki: float,
        kd: float,
        i_limit: float = 0.0,
        *,
        preload: bool = False,
        lease: Lease | str | None = None,
    ) -> list[str]:
        return self._run(
            self._a.set_pid_gains(
                loop, kp, ki, kd, i_limit, preload=preload, lease=_lease(lease)
            )
        )

    @_doc(AsyncCrazyflie.set_sgsf_gains)
    def set_sgsf_gains(
        self, k: Sequence[float], *, preload: bool = False, lease: Lease | str | None = None
    ) -> list[str]:
        return self._run(self._a.set_sgsf_gains(k, preload=preload, lease=_lease(lease)))

    @_doc(AsyncCrazyflie.select_controller)
    def select_controller(
        self,
        kind: ControllerName | controller_pb2.ControllerType.ValueType,
        *,
        lease: Lease | str | None = None,
    ) -> list[str]:
        return self._run(self._a.select_controller(kind, lease=_lease(lease)))

    @_doc(AsyncCrazyflie.set_thrust_controller)
    def set_thrust_controller(self, enabled: bool, *, lease: Lease | str | None = None) -> None:
        self._run(self._a.set_thrust_controller(enabled, lease=_lease(lease)))

    @_doc(AsyncCrazyflie.computation)
    def computation(self) -> computation_pb2.GetComputationResponse:
        return self._run(self._a.computation())

    @_doc(AsyncCrazyflie.set_localization_params)
    def set_localization_params(
        self,
        *,
        step_h: float,
        k1: float,
        k2: float,
        k3: float,
        agent: int,
        tdma_slot: int = 0,
        lease: Lease | str | None = None,
    ) -> None:
        self._run(
            self._a.set_localization_params(
                step_h=step_h,
                k1=k1,
                k2=k2,
                k3=k3,
                agent=agent,
                tdma_slot=tdma_slot,
                lease=_lease(lease),
            )
        )

    @_doc(AsyncCrazyflie.get_param)
    def get_param(self, name: str) -> int | float:
        return self._run(self._a.get_param(name))

    @_doc(AsyncCrazyflie.set_param)
    def set_param(
        self, name: str, value: int | float, *, lease: Lease | str | None = None
    ) -> int | float:
        return self._run(self._a.set_param(name, value, lease=_lease(lease)))

    @_doc(AsyncCrazyflie.telemetry)
    def telemetry(self, rate_hz: int = 10) -> Stream[telemetry_pb2.StreamStateResponse]:
        return self.fleet.telemetry(self.name, rate_hz)

    @_doc(AsyncCrazyflie.log)
    def log(self, variables: Sequence[str], rate_hz: int = 10) -> Stream[log_pb2.SubscribeLogResponse]:
        return self.fleet.log(self.name, variables, rate_hz)

    @_doc(AsyncCrazyflie.console)
    def console(self, backlog_lines: int = 0) -> Stream[console_pb2.StreamConsoleResponse]:
        return self.fleet.console(self.name, backlog_lines)

    @_doc(AsyncCrazyflie.wait_state)
    def wait_state(self, states: Sequence[StateLike] | str, timeout: float = 60.0) -> fleet_pb2.Cf:
        return self._run(self._a.wait_state(states, timeout))


class Fleet:
    __doc__ = AsyncFleet.__doc__

    def __init__(self, fleet: AsyncFleet, loop: _Loop, stubs: Stubs) -> None:
        self._a = fleet
        self._loop = loop
        self.stubs = stubs
        """The generated (synchronous) stubs, for anything this API does not wrap."""

    @classmethod
    @_doc(AsyncFleet.connect)
    def connect(
        cls,
        addr: str = "localhost:50051",
        token: str | None = None,
        tls_ca: str | bytes | None = None,
        *,
        timeout: float | None = 10.0,
    ) -> Fleet:
        loop = _Loop()
        try:
            fleet = loop.run(AsyncFleet.connect(addr, token, tls_ca, timeout=timeout))
        except BaseException:
            loop.close()
            raise
        return cls(fleet, loop, connect(strip_scheme(addr), credentials=credentials(tls_ca)))

    @_doc(AsyncFleet.close)
    def close(self) -> None:
        try:
            self._run(self._a.close())
        finally:
            self.stubs.close()
            self._loop.close()

    def __enter__(self) -> Fleet:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # -- plumbing ---------------------------------------------------------------------------

    def _run(self, coro: Coroutine[Any, Any, T]) -> T:
        return self._loop.run(coro)

    def _stream(self, make: Callable[[], AsyncStream[T]]) -> Stream[T]:
        return Stream(self._loop, self._loop.call(make))

    # -- fleet ------------------------------------------------------------------------------

    @_doc(AsyncFleet.cfs)
    def cfs(self, which: TargetLike = None) -> list[fleet_pb2.Cf]:
        return self._run(self._a.cfs(which))

    @_doc(AsyncFleet.names)
    def names(self) -> list[str]:
        return self._run(self._a.names())

    def __getitem__(self, name: str) -> Crazyflie:
        return Crazyflie(self, name)

    @_doc(AsyncFleet.cf)
    def cf(self, name: str) -> Crazyflie:
        return Crazyflie(self, name)

    @_doc(AsyncFleet.watch)
    def watch(self, which: TargetLike = None) -> Stream[fleet_pb2.WatchFleetResponse]:
        return self._stream(lambda: self._a.watch(which))

    @_doc(AsyncFleet.wait_state)
    def wait_state(
        self,
        which: TargetLike,
        states: Sequence[StateLike] | str,
        timeout: float = 60.0,
        *,
        fail: Sequence[common_pb2.FlightState.ValueType] = (common_pb2.FLIGHT_STATE_EMERGENCY,),
    ) -> list[fleet_pb2.Cf]:
        return self._run(self._a.wait_state(which, states, timeout, fail=fail))

    @_doc(AsyncFleet.wait_ready)
    def wait_ready(self, which: TargetLike = None, timeout: float = 60.0) -> list[fleet_pb2.Cf]:
        return self._run(self._a.wait_ready(which, timeout))

    # -- leases -----------------------------------------------------------------------------

    @_doc(AsyncFleet.lease)
    def lease(
        self,
        which: TargetLike = "all",
        *,
        ttl: float = 5.0,
        end: EndActionName = "land",
        holder_name: str | None = None,
        preempt: bool = False,
    ) -> Lease:
        a = self._run(
            self._a.lease(which, ttl=ttl, end=end, holder_name=holder_name, preempt=preempt)
        )
        return Lease(self, a)

    @_doc(AsyncFleet.leases)
    def leases(self) -> list[lease_pb2.LeaseInfo]:
        return self._run(self._a.leases())

    # -- flight -----------------------------------------------------------------------------

    @_doc(AsyncFleet.takeoff)
    def takeoff(
        self,
        which: TargetLike,
        height: float = 1.0,
        duration_s: float | None = None,
        how: RoutineName = "default",
        *,
        lease: Lease | str | None = None,
    ) -> list[str]:
        return self._run(self._a.takeoff(which, height, duration_s, how, lease=_lease(lease)))

    @_doc(AsyncFleet.land)
    def land(
        self,
        which: TargetLike,
        duration_s: float | None = None,
        how: RoutineName = "default",
        *,
        lease: Lease | str | None = None,
    ) -> list[str]:
        return self._run(self._a.land(which, duration_s, how, lease=_lease(lease)))

    @_doc(AsyncFleet.estop)
    def estop(self, which: TargetLike = "all", reason: str = "") -> flight_pb2.EmergencyStopResponse:
        return self._run(self._a.estop(which, reason))

    @_doc(AsyncFleet.stream_setpoints)
    def stream_setpoints(
        self,
        setpoints: Iterable[tuple[str, setpoint_pb2.Setpoint]]
        | AsyncIterable[tuple[str, setpoint_pb2.Setpoint]],
        *,
        lease: Lease | str | None = None,
    ) -> flight_pb2.StreamSetpointsResponse:
        return self._run(self._a.stream_setpoints(setpoints, lease=_lease(lease)))

    @_doc(AsyncFleet.geofence)
    def geofence(self) -> flight_pb2.Geofence:
        return self._run(self._a.geofence())

    # -- controller and computation ---------------------------------------------------------

    @_doc(AsyncFleet.set_pid_gains)
    def set_pid_gains(
        self,
        which: TargetLike,
        loop: PidLoopName,
        kp: float,
        ki: float,
        kd: float,
        i_limit: float = 0.0,
        *,
        preload: bool = False,
        lease: Lease | str | None = None,
    ) -> list[str]:
        return self._run(
            self._a.set_pid_gains(
                which, loop, kp, ki, kd, i_limit, preload=preload, lease=_lease(lease)
            )
        )

    @_doc(AsyncFleet.select_controller)
    def select_controller(
        self,
        which: TargetLike,
        kind: ControllerName | controller_pb2.ControllerType.ValueType,
        *,
        lease: Lease | str | None = None,
    ) -> list[str]:
        return self._run(self._a.select_controller(which, kind, lease=_lease(lease)))

    @_doc(AsyncFleet.set_computation_enabled)
    def set_computation_enabled(
        self, which: TargetLike, enabled: bool, *, lease: Lease | str | None = None
    ) -> list[str]:
        return self._run(self._a.set_computation_enabled(which, enabled, lease=_lease(lease)))

    @_doc(AsyncFleet.set_computation_rate)
    def set_computation_rate(
        self, which: TargetLike, rate_hz: int, *, lease: Lease | str | None = None
    ) -> list[str]:
        return self._run(self._a.set_computation_rate(which, rate_hz, lease=_lease(lease)))

    @_doc(AsyncFleet.set_computation_encoding)
    def set_computation_encoding(
        self,
        which: TargetLike,
        encoding: EncodingName | computation_pb2.StateEncoding.ValueType,
        *,
        scale_exp: int | None = None,
        lease: Lease | str | None = None,
    ) -> list[str]:
        return self._run(
            self._a.set_computation_encoding(
                which, encoding, scale_exp=scale_exp, lease=_lease(lease)
            )
        )

    @_doc(AsyncFleet.set_bias_estimation)
    def set_bias_estimation(
        self,
        which: TargetLike,
        mode: BiasModeName | computation_pb2.BiasMode.ValueType,
        *,
        gain: float | None = None,
        hold_s: float | None = None,
        gate_speed_m_s: float | None = None,
        gate_residual_m: float | None = None,
        lease: Lease | str | None = None,
    ) -> list[str]:
        return self._run(
            self._a.set_bias_estimation(
                which,
                mode,
                gain=gain,
                hold_s=hold_s,
                gate_speed_m_s=gate_speed_m_s,
                gate_residual_m=gate_residual_m,
                lease=_lease(lease),
            )
        )

    # -- streams ----------------------------------------------------------------------------

    @_doc(AsyncFleet.telemetry)
    def telemetry(
        self, which: TargetLike = None, rate_hz: int = 10
    ) -> Stream[telemetry_pb2.StreamStateResponse]:
        return self._stream(lambda: self._a.telemetry(which, rate_hz))

    @_doc(AsyncFleet.log)
    def log(
        self, which: TargetLike, variables: Sequence[str], rate_hz: int = 10
    ) -> Stream[log_pb2.SubscribeLogResponse]:
        return self._stream(lambda: self._a.log(which, variables, rate_hz))

    @_doc(AsyncFleet.console)
    def console(
        self, which: TargetLike = None, backlog_lines: int = 0
    ) -> Stream[console_pb2.StreamConsoleResponse]:
        return self._stream(lambda: self._a.console(which, backlog_lines))

    @_doc(AsyncFleet.computation)
    def computation(
        self, which: TargetLike = None, include_network: bool = False
    ) -> Stream[computation_pb2.StreamComputationResponse]:
        return self._stream(lambda: self._a.computation(which, include_network))

    # -- network ----------------------------------------------------------------------------

    @_doc(AsyncFleet.graph)
    def graph(self) -> network_pb2.Graph:
        return self._run(self._a.graph())

    @_doc(AsyncFleet.set_complete_graph)
    def set_complete_graph(
        self, model: network_pb2.LinkModel | None = None, seed: int = 0
    ) -> network_pb2.Graph:
        return self._run(self._a.set_complete_graph(model, seed))

    @_doc(AsyncFleet.network_stats)
    def network_stats(self) -> network_pb2.GetNetworkStatsResponse:
        return self._run(self._a.network_stats())

    # -- recording --------------------------------------------------------------------------

    @_doc(AsyncFleet.recording)
    def recording(self) -> recording_pb2.RecordingInfo | None:
        return self._run(self._a.recording())

    @_doc(AsyncFleet.live_view)
    def live_view(self) -> recording_pb2.LiveViewInfo | None:
        return self._run(self._a.live_view())

    @_doc(AsyncFleet.start_recording)
    def start_recording(
        self, path: str = "", metadata: dict[str, str] | None = None
    ) -> recording_pb2.RecordingInfo:
        return self._run(self._a.start_recording(path, metadata))

    @_doc(AsyncFleet.stop_recording)
    def stop_recording(self) -> recording_pb2.RecordingInfo:
        return self._run(self._a.stop_recording())

    @_doc(AsyncFleet.mark)
    def mark(self, label: str, note: str = "") -> None:
        self._run(self._a.mark(label, note))

    # -- faults (simulated air only) ---------------------------------------------------------

    @_doc(AsyncFleet.inject_faults)
    def inject_faults(self, *specs: str) -> list[fault_pb2.InjectedFault]:
        return self._run(self._a.inject_faults(*specs))

    @_doc(AsyncFleet.faults)
    def faults(self) -> list[fault_pb2.InjectedFault]:
        return self._run(self._a.faults())

    @_doc(AsyncFleet.clear_faults)
    def clear_faults(self) -> int:
        return self._run(self._a.clear_faults())
