"""The generated radiod.v1 modules under a stable, public name.

``radiod_client.v1.fleet_pb2`` holds the Fleet messages, ``radiod_client.v1.fleet_pb2_grpc`` the
Fleet stub, and so on for every file in ``proto/radiod/v1``. The modules themselves live in
``radiod_client._proto`` (generated, committed, never edited by hand); this module only
re-exports them, so that the generated layout can change without breaking imports.
"""

from radiod_client._proto.radiod.v1 import (
    common_pb2,
    common_pb2_grpc,
    computation_pb2,
    computation_pb2_grpc,
    console_pb2,
    console_pb2_grpc,
    controller_pb2,
    controller_pb2_grpc,
    fault_pb2,
    fault_pb2_grpc,
    fleet_pb2,
    fleet_pb2_grpc,
    flight_pb2,
    flight_pb2_grpc,
    lease_pb2,
    lease_pb2_grpc,
    log_pb2,
    log_pb2_grpc,
    network_pb2,
    network_pb2_grpc,
    params_pb2,
    params_pb2_grpc,
    recording_pb2,
    recording_pb2_grpc,
    setpoint_pb2,
    setpoint_pb2_grpc,
    telemetry_pb2,
    telemetry_pb2_grpc,
)

__all__ = [
    "common_pb2",
    "common_pb2_grpc",
    "computation_pb2",
    "computation_pb2_grpc",
    "console_pb2",
    "console_pb2_grpc",
    "controller_pb2",
    "controller_pb2_grpc",
    "fault_pb2",
    "fault_pb2_grpc",
    "fleet_pb2",
    "fleet_pb2_grpc",
    "flight_pb2",
    "flight_pb2_grpc",
    "lease_pb2",
    "lease_pb2_grpc",
    "log_pb2",
    "log_pb2_grpc",
    "network_pb2",
    "network_pb2_grpc",
    "params_pb2",
    "params_pb2_grpc",
    "recording_pb2",
    "recording_pb2_grpc",
    "setpoint_pb2",
    "setpoint_pb2_grpc",
    "telemetry_pb2",
    "telemetry_pb2_grpc",
]
