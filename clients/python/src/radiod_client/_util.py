"""Pieces shared by the sync (:mod:`radiod_client.client`) and asyncio (:mod:`radiod_client.aio`)
APIs: targets, enum names, errors, credentials, durations."""

from __future__ import annotations

import os
import socket
import sys
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Literal, Union

import grpc
from google.protobuf import duration_pb2

from radiod_client.v1 import (
    common_pb2,
    computation_pb2,
    controller_pb2,
    flight_pb2,
    lease_pb2,
    params_pb2,
)

__all__ = [
    "LeaseRequired",
    "RadiodError",
    "TargetLike",
]

TargetLike = Union[str, Sequence[str], common_pb2.Target, None]
"""What the API accepts as a target: ``"all"`` (or ``None``: every Crazyflie), ``"@group"``, one
name (``"cf1"``), a sequence of names, or a ready ``radiod.v1.Target``."""

ControllerName = Literal["bypass", "pid", "sgsf"]
PidLoopName = Literal[
    "x", "y", "z", "roll", "pitch", "yaw", "roll_rate", "pitch_rate", "yaw_rate"
]
EndActionName = Literal["hold", "land", "default"]
RoutineName = Literal["default", "table", "high_level"]
EncodingName = Literal["f32", "f16", "i16"]
BiasModeName = Literal["off", "own", "shared"]


class RadiodError(Exception):
    """A call to radiod failed: ``code`` is the gRPC status (``grpc.StatusCode.NOT_FOUND``,
    ...), ``details`` radiod's human-readable message. The codes and what they mean per call
    are documented in ``proto/radiod/v1`` and ``docs/api.md``."""

    def __init__(self, method: str, code: grpc.StatusCode, details: str) -> None:
        super().__init__(f"{method}: {code.name}: {details}")
        self.method = method
        self.code = code
        self.details = details


class LeaseRequired(RuntimeError):
    """A commanding call was made on Crazyflies that no lease of this client covers. Open one
    with ``with fleet.lease([...]):`` or pass ``lease=``."""


def rpc_error(method: str, e: grpc.RpcError) -> RadiodError:
    """Turn a grpc error into a :class:`RadiodError`."""
    code = e.code() if hasattr(e, "code") else grpc.StatusCode.UNKNOWN
    details = e.details() if hasattr(e, "details") else str(e)
    return RadiodError(method, code or grpc.StatusCode.UNKNOWN, details or "")


def target(t: TargetLike) -> common_pb2.Target:
    """Build a ``radiod.v1.Target`` from a :data:`TargetLike`."""
    if isinstance(t, common_pb2.Target):
        return t
    if t is None or t == "all":
        return common_pb2.Target(all=True)
    if isinstance(t, str):
        if t.startswith("@"):
            return common_pb2.Target(group=t[1:])
        return common_pb2.Target(names=common_pb2.CfNames(names=[t]))
    return common_pb2.Target(names=common_pb2.CfNames(names=list(t)))


def names_of(t: TargetLike) -> list[str] | None:
    """The names a target lists explicitly, or ``None`` for ``all`` and groups."""
    if isinstance(t, common_pb2.Target):
        if t.WhichOneof("selector") == "names":
            return list(t.names.names)
        return None
    if t is None or t == "all":
        return None
    if isinstance(t, str):
        return None if t.startswith("@") else [t]
    return list(t)


def duration(seconds: float | None) -> duration_pb2.Duration | None:
    """Seconds as a protobuf Duration (``None`` stays unset)."""
    if seconds is None:
        return None
    d = duration_pb2.Duration()
    d.FromNanoseconds(int(round(seconds * 1e9)))
    return d


def seconds(d: duration_pb2.Duration) -> float:
    """A protobuf Duration in seconds."""
    return d.seconds + d.nanos * 1e-9


def holder() -> str:
    """A default lease holder: ``user@host script``."""
    user = os.environ.get("USER") or os.environ.get("LOGNAME") or "python"
    script = Path(sys.argv[0]).name if sys.argv and sys.argv[0] else "python"
    return f"{user}@{socket.gethostname()} {script}"[:128]


def end_action(a: EndActionName) -> lease_pb2.LeaseEndAction.ValueType:
    return {
        "hold": lease_pb2.LEASE_END_ACTION_HOLD,
        "land": lease_pb2.LEASE_END_ACTION_LAND,
        "default": lease_pb2.LEASE_END_ACTION_UNSPECIFIED,
    }[a]


def routine(r: RoutineName) -> flight_pb2.FlightRoutine.ValueType:
    return {
        "default": flight_pb2.FLIGHT_ROUTINE_UNSPECIFIED,
        "table": flight_pb2.FLIGHT_ROUTINE_TABLE,
        "high_level": flight_pb2.FLIGHT_ROUTINE_HIGH_LEVEL,
    }[r]


def controller_type(
    c: ControllerName | controller_pb2.ControllerType.ValueType,
) -> controller_pb2.ControllerType.ValueType:
    if isinstance(c, str):
        return {
            "bypass": controller_pb2.CONTROLLER_TYPE_BYPASS,
            "pid": controller_pb2.CONTROLLER_TYPE_PID,
            "sgsf": controller_pb2.CONTROLLER_TYPE_SGSF,
        }[c]
    return c


def state_encoding(
    e: EncodingName | computation_pb2.StateEncoding.ValueType,
) -> computation_pb2.StateEncoding.ValueType:
    if isinstance(e, str):
        return computation_pb2.StateEncoding.Value("STATE_ENCODING_" + e.upper())
    return e


def bias_mode(
    m: BiasModeName | computation_pb2.BiasMode.ValueType,
) -> computation_pb2.BiasMode.ValueType:
    if isinstance(m, str):
        return computation_pb2.BiasMode.Value("BIAS_MODE_" + m.upper())
    return m


def pid_loop(
    name: PidLoopName | controller_pb2.PidLoop.ValueType,
) -> controller_pb2.PidLoop.ValueType:
    if isinstance(name, str):
        return controller_pb2.PidLoop.Value("PID_LOOP_" + name.upper())
    return name


def pid_gains(
    gains: Iterable[tuple[PidLoopName, float, float, float, float]],
) -> list[controller_pb2.PidGains]:
    """``(loop, kp, ki, kd, i_limit)`` tuples as messages."""
    return [
        controller_pb2.PidGains(loop=pid_loop(lp), kp=kp, ki=ki, kd=kd, i_limit=il)
        for lp, kp, ki, kd, il in gains
    ]


def localization(
    *, step_h: float, k1: float, k2: float, k3: float, agent: int, tdma_slot: int = 0
) -> computation_pb2.LocalizationParams:
    return computation_pb2.LocalizationParams(
        step_h=step_h, k1=k1, k2=k2, k3=k3, agent=agent, tdma_slot=tdma_slot
    )


def param_value(value: int | float) -> params_pb2.ParamValue:
    """An int as ``integer`` (or ``unsigned`` above the int64 range), a float as ``real``."""
    if isinstance(value, bool):
        return params_pb2.ParamValue(integer=int(value))
    if isinstance(value, int):
        if value > 2**63 - 1:
            return params_pb2.ParamValue(unsigned=value)
        return params_pb2.ParamValue(integer=value)
    return params_pb2.ParamValue(real=float(value))


def from_param_value(v: params_pb2.ParamValue) -> int | float:
    kind = v.WhichOneof("kind")
    if kind == "integer":
        return v.integer
    if kind == "unsigned":
        return v.unsigned
    return v.real


def credentials(tls_ca: str | os.PathLike[str] | bytes | None) -> grpc.ChannelCredentials | None:
    """TLS credentials trusting the CA in ``tls_ca`` (a PEM path or PEM bytes)."""
    if tls_ca is None:
        return None
    pem = tls_ca if isinstance(tls_ca, bytes) else Path(tls_ca).read_bytes()
    return grpc.ssl_channel_credentials(root_certificates=pem)


def metadata(token: str | None) -> tuple[tuple[str, str], ...]:
    return (("authorization", f"Bearer {token}"),) if token else ()


def strip_scheme(addr: str) -> str:
    """grpc wants ``host:port``; accept crazyctl's ``http://host:port`` too."""
    for prefix in ("http://", "https://", "grpc://"):
        if addr.startswith(prefix):
            return addr[len(prefix) :]
    return addr


AIRBORNE = frozenset(
    {
        common_pb2.FLIGHT_STATE_TAKING_OFF,
        common_pb2.FLIGHT_STATE_FLYING,
        common_pb2.FLIGHT_STATE_LANDING,
    }
)
READY_OR_BEYOND = frozenset(
    {
        common_pb2.FLIGHT_STATE_READY,
        common_pb2.FLIGHT_STATE_TAKING_OFF,
        common_pb2.FLIGHT_STATE_FLYING,
        common_pb2.FLIGHT_STATE_LANDING,
        common_pb2.FLIGHT_STATE_LANDED,
    }
)
ON_GROUND = frozenset({common_pb2.FLIGHT_STATE_READY, common_pb2.FLIGHT_STATE_LANDED})
