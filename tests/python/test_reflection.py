"""gRPC server reflection of a running radiod, as the tools labs use ask for it.

radiod serves both protocol versions: `grpc.reflection.v1` (grpcurl, current grpc tools) and
`grpc.reflection.v1alpha` (Python's `grpcio-reflection`, older grpcurl, Postman, evans).

- v1alpha is asked through `grpcio-reflection`'s own client, `ProtoReflectionDescriptorDatabase`,
  feeding a `DescriptorPool`: the path a Python tool takes.
- v1 has no Python client of its own; its messages are the v1alpha ones under another package
  name (the same fields and numbers), so the test sends v1alpha's request messages to the v1
  method path and resolves every file and import by name, as grpcurl does.

The expected services come from the committed Python stubs (protoc's output for `proto/`), not
from radiod. Needs the radiod binary (`cargo build -p radiod --bin radiod`, or `$RADIOD_BIN`).
Run alone: `.venv/bin/python -m pytest -q tests/python/test_reflection.py`.
"""

import importlib
import pkgutil

import grpc
import pytest
from google.protobuf import descriptor_pb2
from google.protobuf.descriptor_database import DescriptorDatabase
from google.protobuf.descriptor_pool import DescriptorPool
from grpc_reflection.v1alpha import reflection_pb2
from grpc_reflection.v1alpha.proto_reflection_descriptor_database import (
    ProtoReflectionDescriptorDatabase,
)

import radiod_client._proto.radiod.v1 as stubs
from radiod_client.testing import find_radiod, spawn_radiod

pytestmark = pytest.mark.skipif(
    find_radiod() is None, reason="radiod is not built (cargo build -p radiod --bin radiod)"
)

V1_METHOD = "/grpc.reflection.v1.ServerReflection/ServerReflectionInfo"
V1ALPHA_METHOD = "/grpc.reflection.v1alpha.ServerReflection/ServerReflectionInfo"
OTHER_SERVICES = {
    "grpc.health.v1.Health",
    "grpc.reflection.v1.ServerReflection",
    "grpc.reflection.v1alpha.ServerReflection",
}


def _stub_services():
    """Every radiod service in the committed stubs: full name -> its ServiceDescriptor."""
    services = {}
    for info in pkgutil.iter_modules(stubs.__path__):
        if not info.name.endswith("_pb2"):
            continue
        module = importlib.import_module(f"{stubs.__name__}.{info.name}")
        for service in module.DESCRIPTOR.services_by_name.values():
            services[service.full_name] = service
    return services


RADIOD_SERVICES = _stub_services()


@pytest.fixture(scope="module")
def daemon():
    # A token, so the test also shows reflection stays open: tools discover the API before
    # they are given credentials, and the schema is no secret (every radiod call needs it).
    with spawn_radiod(sim=1, record=False, token="reflection-test-token") as d:
        yield d


@pytest.fixture()
def channel(daemon):
    with grpc.insecure_channel(daemon.addr) as ch:
        grpc.channel_ready_future(ch).result(timeout=30)
        yield ch


def _ask(channel, method, request):
    """One reflection request on `method`; the one response, checked for an error."""
    call = channel.stream_stream(
        method,
        request_serializer=reflection_pb2.ServerReflectionRequest.SerializeToString,
        response_deserializer=reflection_pb2.ServerReflectionResponse.FromString,
    )
    (response,) = list(call(iter([request]), timeout=10))
    assert not response.HasField("error_response"), (method, request, response.error_response)
    return response


def _assert_service_matches(found, expected):
    """A service resolved from reflection has the stub's methods, types and streaming."""
    assert found.full_name == expected.full_name
    def shape(service):
        return {
            m.name: (
                m.input_type.full_name,
                m.output_type.full_name,
                m.client_streaming,
                m.server_streaming,
            )
            for m in service.methods
        }

    assert shape(found) == shape(expected), expected.full_name
    # Every message field resolved, imports included (google.protobuf.Duration, radiod.v1's
    # shared Target): a tool can build and print any request.
    for m in found.methods:
        for message in (m.input_type, m.output_type):
            for field in message.fields:
                if field.type == field.TYPE_MESSAGE:
                    assert field.message_type.full_name, (message.full_name, field.name)


def test_the_stubs_name_every_radiod_service():
    # Guards the expectations below: twelve radiod.v1 services (proto/radiod/v1).
    assert len(RADIOD_SERVICES) == 12, sorted(RADIOD_SERVICES)
    assert all(name.startswith("radiod.v1.") for name in RADIOD_SERVICES)


def test_v1alpha_through_grpcio_reflection_lists_and_resolves_every_service(channel):
    database = ProtoReflectionDescriptorDatabase(channel)
    listed = set(database.get_services())
    assert listed == set(RADIOD_SERVICES) | OTHER_SERVICES
    pool = DescriptorPool(database)
    for name, expected in sorted(RADIOD_SERVICES.items()):
        _assert_service_matches(pool.FindServiceByName(name), expected)
    assert pool.FindServiceByName("grpc.health.v1.Health").methods_by_name["Check"]


def test_v1_lists_and_resolves_every_service_by_file_and_import(channel):
    listed = _ask(channel, V1_METHOD, reflection_pb2.ServerReflectionRequest(list_services=""))
    assert {s.name for s in listed.list_services_response.service} == (
        set(RADIOD_SERVICES) | OTHER_SERVICES
    )
    # grpcurl's `describe`: the file that defines the symbol, then each import by file name,
    # transitively, until the types resolve.
    database = DescriptorDatabase()
    for name in sorted(RADIOD_SERVICES):
        pending = [reflection_pb2.ServerReflectionRequest(file_containing_symbol=name)]
        while pending:
            response = _ask(channel, V1_METHOD, pending.pop())
            files = response.file_descriptor_response.file_descriptor_proto
            assert files, name
            for raw in files:
                proto = descriptor_pb2.FileDescriptorProto.FromString(raw)
                try:
                    database.FindFileByName(proto.name)
                    continue
                except KeyError:
                    database.Add(proto)
                pending += [
                    reflection_pb2.ServerReflectionRequest(file_by_filename=dep)
                    for dep in proto.dependency
                ]
    pool = DescriptorPool(database)
    for name, expected in sorted(RADIOD_SERVICES.items()):
        _assert_service_matches(pool.FindServiceByName(name), expected)
    assert _has_file(database, "google/protobuf/duration.proto")


def _has_file(database, name):
    try:
        database.FindFileByName(name)
        return True
    except KeyError:
        return False


def test_both_versions_answer_an_unknown_symbol_with_not_found(channel):
    # tonic-reflection ends the stream with the status rather than sending an error_response
    # message; grpcurl reports either the same way. (grpcio-reflection's database then raises
    # grpc.RpcError, not KeyError, for a name the server does not know.)
    for method in (V1_METHOD, V1ALPHA_METHOD):
        call = channel.stream_stream(
            method,
            request_serializer=reflection_pb2.ServerReflectionRequest.SerializeToString,
            response_deserializer=reflection_pb2.ServerReflectionResponse.FromString,
        )
        request = reflection_pb2.ServerReflectionRequest(file_containing_symbol="radiod.v1.Nope")
        try:
            (response,) = list(call(iter([request]), timeout=10))
        except grpc.RpcError as e:
            assert e.code() == grpc.StatusCode.NOT_FOUND, (method, e)
            assert "radiod.v1.Nope" in e.details(), (method, e)
        else:
            assert response.HasField("error_response"), method
            assert response.error_response.error_code == grpc.StatusCode.NOT_FOUND.value[0]


def test_radiod_services_still_need_the_token(channel):
    # Reflection is open; the services it describes are not.
    from radiod_client._proto.radiod.v1 import fleet_pb2, fleet_pb2_grpc

    with pytest.raises(grpc.RpcError) as e:
        fleet_pb2_grpc.FleetStub(channel).ListCfs(fleet_pb2.ListCfsRequest(), timeout=10)
    assert e.value.code() == grpc.StatusCode.UNAUTHENTICATED
