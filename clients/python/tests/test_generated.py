"""The committed stubs import inside the package and every message can be built.

This needs no server: it checks the generated layer that the ergonomic client will be built on.
"""

from __future__ import annotations

import importlib
import pkgutil
from types import ModuleType

import grpc
import pytest
from google.protobuf import descriptor_pool
from google.protobuf.message import Message
from google.protobuf.message_factory import GetMessageClass

import radiod_client
from radiod_client import v1
from radiod_client._proto.radiod import v1 as generated

SERVICES = {
    "Fleet",
    "Flight",
    "Lease",
    "Controller",
    "Computation",
    "Network",
    "Params",
    "Log",
    "Telemetry",
    "Console",
    "Recording",
    "Fault",
}


def generated_modules() -> list[ModuleType]:
    names = sorted(m.name for m in pkgutil.iter_modules(generated.__path__))
    return [importlib.import_module(f"{generated.__name__}.{n}") for n in names]


def test_every_generated_module_imports_and_is_reexported() -> None:
    modules = generated_modules()
    assert len(modules) == 2 * 16, [m.__name__ for m in modules]
    for module in modules:
        short = module.__name__.rsplit(".", 1)[1]
        assert getattr(v1, short) is module, short
    assert sorted(v1.__all__) == sorted(m.__name__.rsplit(".", 1)[1] for m in modules)


def pb2_modules() -> list[ModuleType]:
    return [m for m in generated_modules() if m.__name__.endswith("_pb2")]


def all_message_classes() -> list[type[Message]]:
    classes: list[type[Message]] = []
    for module in pb2_modules():
        stack = list(module.DESCRIPTOR.message_types_by_name.values())
        while stack:
            desc = stack.pop()
            if desc.GetOptions().map_entry:
                continue
            classes.append(GetMessageClass(desc))
            stack.extend(desc.nested_types)
    return classes


@pytest.mark.parametrize("cls", all_message_classes(), ids=lambda c: c.DESCRIPTOR.full_name)
def test_every_message_builds_and_round_trips(cls: type[Message]) -> None:
    msg = cls()
    assert cls.FromString(msg.SerializeToString()) == msg


def test_every_service_is_in_the_pool_with_standard_names() -> None:
    pool = descriptor_pool.Default()
    for name in SERVICES:
        service = pool.FindServiceByName(f"radiod.v1.{name}")
        for method in service.methods:
            assert method.input_type.name == f"{method.name}Request"
            assert method.output_type.name == f"{method.name}Response"
            # The request can be built from the stub's module too.
            GetMessageClass(method.input_type)()


def test_each_rpc_request_builds_with_fields() -> None:
    target = v1.common_pb2.Target(names=v1.common_pb2.CfNames(names=["cf1", "cf2"]))
    list_all = v1.fleet_pb2.ListCfsRequest(target=v1.common_pb2.Target(all=True))
    assert list_all.target.WhichOneof("selector") == "all"
    requests: list[Message] = [
        list_all,
        v1.flight_pb2.TakeoffRequest(
            target=target,
            lease_id="l1",
            height=1.0,
            routine=v1.flight_pb2.FLIGHT_ROUTINE_TABLE,
        ),
        v1.flight_pb2.StreamSetpointsRequest(
            cf="cf1",
            setpoint=v1.setpoint_pb2.Setpoint(
                position=v1.setpoint_pb2.PositionSetpoint(
                    position=v1.common_pb2.Vector3(x=0.5, y=0.0, z=1.0), yaw=0.0
                )
            ),
        ),
        v1.flight_pb2.EmergencyStopRequest(target=v1.common_pb2.Target(group="ring")),
        v1.lease_pb2.AcquireLeaseRequest(
            target=target, end_action=v1.lease_pb2.LEASE_END_ACTION_HOLD, holder="pytest"
        ),
        v1.controller_pb2.SetPidGainsRequest(
            target=target,
            lease_id="l1",
            gains=[v1.controller_pb2.PidGains(loop=v1.controller_pb2.PID_LOOP_Z, kp=2.0)],
        ),
        v1.controller_pb2.SetSgsfGainsRequest(
            target=target, matrix=v1.controller_pb2.SgsfMatrix(k=[0.0] * 96)
        ),
        v1.computation_pb2.SetComputationParamsRequest(
            cf="cf1",
            localization=v1.computation_pb2.LocalizationParams(
                step_h=0.01, k1=1.0, k2=1.0, k3=1.0, agent=3, tdma_slot=1
            ),
        ),
        v1.network_pb2.SetEdgeRequest(
            edge=v1.network_pb2.Edge(
                src="cf1",
                dst="cf2",
                model=v1.network_pb2.LinkModel(
                    loss=0.1, burst=v1.network_pb2.GilbertElliott(p_good_to_bad=0.01)
                ),
            )
        ),
        v1.params_pb2.SetParamsRequest(
            target=target,
            assignments=[
                v1.params_pb2.ParamAssignment(
                    name="stabilizer.estimator", value=v1.params_pb2.ParamValue(integer=2)
                )
            ],
        ),
        v1.log_pb2.SubscribeLogRequest(target=target, variables=["pm.vbat"], rate_hz=10),
        v1.telemetry_pb2.StreamStateRequest(rate_hz=20),
        v1.console_pb2.StreamConsoleRequest(backlog_lines=10),
        v1.recording_pb2.StartRecordingRequest(metadata={"run": "1"}),
    ]
    for req in requests:
        assert type(req).FromString(req.SerializeToString()) == req


def test_connect_returns_every_stub_without_a_server() -> None:
    # Channels are lazy, so this needs nothing listening.
    with radiod_client.connect("127.0.0.1:1") as stubs:
        assert isinstance(stubs.channel, grpc.Channel)
        assert {type(getattr(stubs, f.lower())).__name__ for f in SERVICES} == {
            f"{s}Stub" for s in SERVICES
        }


def test_a_call_without_a_server_is_unavailable() -> None:
    with radiod_client.connect("127.0.0.1:1") as stubs:
        with pytest.raises(grpc.RpcError) as err:
            stubs.fleet.ListCfs(v1.fleet_pb2.ListCfsRequest(), timeout=2.0)
        assert err.value.code() in (grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.DEADLINE_EXCEEDED)


def test_connect_aio_builds_stubs() -> None:
    import asyncio

    async def main() -> None:
        async with radiod_client.connect_aio("127.0.0.1:1") as stubs:
            assert isinstance(stubs.channel, grpc.aio.Channel)

    asyncio.run(main())
