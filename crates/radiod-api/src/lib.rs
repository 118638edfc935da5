//! radiod's gRPC API: the message types, tonic service traits (server side) and clients,
//! generated at build time from `proto/radiod/v1/*.proto`, the only schema.
//!
//! Invariants:
//! - Nothing here is written by hand except this file: the generated code lives in OUT_DIR and
//!   never in git, so the crate cannot drift from `proto/`.
//! - [`FILE_DESCRIPTOR_SET`] is the encoded descriptor set of exactly those files plus the
//!   well-known types they import, so a reflection service built from it describes every
//!   service radiod serves.
//!
//! The semantics (units, frames, validation, status codes, the lease model) are documented in
//! the proto comments, which prost copies onto the generated items, and in `docs/api.md`.

/// Package `radiod.v1`.
pub mod v1 {
    // Generated code: its lints are tonic's and prost's business, not ours, so they are
    // silenced here and only here.
    #![allow(
        unreachable_pub,
        missing_debug_implementations,
        clippy::all,
        clippy::pedantic,
        rustdoc::all
    )]
    tonic::include_proto!("radiod.v1");
}

/// The encoded `google.protobuf.FileDescriptorSet` of `radiod.v1` and its imports, for
/// `tonic_reflection::server::Builder::register_encoded_file_descriptor_set`.
pub const FILE_DESCRIPTOR_SET: &[u8] =
    include_bytes!(concat!(env!("OUT_DIR"), "/radiod_v1_descriptor.bin"));

/// Fully qualified names of every service in `radiod.v1`, in the order `docs/api.md` lists them.
/// A test checks this against the descriptor set, so adding a service without listing it here
/// (and so in the server's reflection and health registrations) fails the build's tests.
pub const SERVICE_NAMES: &[&str] = &[
    "radiod.v1.Fleet",
    "radiod.v1.Flight",
    "radiod.v1.Lease",
    "radiod.v1.Controller",
    "radiod.v1.Computation",
    "radiod.v1.Network",
    "radiod.v1.Params",
    "radiod.v1.Log",
    "radiod.v1.Telemetry",
    "radiod.v1.Console",
    "radiod.v1.Recording",
    "radiod.v1.Fault",
];

#[cfg(test)]
mod tests {
    use super::v1;
    use super::{FILE_DESCRIPTOR_SET, SERVICE_NAMES};
    use prost::Message;
    use prost_types::FileDescriptorSet;
    use std::collections::BTreeSet;

    fn descriptor_set() -> FileDescriptorSet {
        FileDescriptorSet::decode(FILE_DESCRIPTOR_SET).expect("descriptor set decodes")
    }

    #[test]
    fn descriptor_set_lists_every_service() {
        let fds = descriptor_set();
        let found: BTreeSet<String> = fds
            .file
            .iter()
            .filter(|f| f.package() == "radiod.v1")
            .flat_map(|f| f.service.iter().map(|s| format!("radiod.v1.{}", s.name())))
            .collect();
        let expected: BTreeSet<String> = SERVICE_NAMES.iter().map(|s| s.to_string()).collect();
        assert_eq!(found, expected);
    }

    #[test]
    fn descriptor_set_includes_imports_for_reflection() {
        // Reflection clients (grpcurl) resolve Timestamp and Duration from the same set, so
        // the well-known types must be in it, not only referenced.
        let fds = descriptor_set();
        let names: BTreeSet<&str> = fds.file.iter().map(|f| f.name()).collect();
        assert!(
            names.contains("google/protobuf/timestamp.proto"),
            "{names:?}"
        );
        assert!(
            names.contains("google/protobuf/duration.proto"),
            "{names:?}"
        );
        assert!(names.contains("radiod/v1/common.proto"), "{names:?}");
    }

    #[test]
    fn every_enum_starts_with_unspecified_zero() {
        for file in descriptor_set()
            .file
            .iter()
            .filter(|f| f.package() == "radiod.v1")
        {
            let nested = file.message_type.iter().flat_map(|m| m.enum_type.iter());
            for e in file.enum_type.iter().chain(nested) {
                let first = &e.value[0];
                assert_eq!(first.number(), 0, "{}", e.name());
                assert!(first.name().ends_with("_UNSPECIFIED"), "{}", e.name());
            }
        }
    }

    #[test]
    fn every_rpc_uses_its_own_request_and_response() {
        // buf's RPC_REQUEST_STANDARD_NAME and RPC_REQUEST_RESPONSE_UNIQUE, checked without buf.
        let mut seen = BTreeSet::new();
        for file in descriptor_set()
            .file
            .iter()
            .filter(|f| f.package() == "radiod.v1")
        {
            for service in &file.service {
                for m in &service.method {
                    let req = format!(".radiod.v1.{}Request", m.name());
                    let resp = format!(".radiod.v1.{}Response", m.name());
                    assert_eq!(m.input_type(), req);
                    assert_eq!(m.output_type(), resp);
                    assert!(seen.insert(req), "{} reused", m.name());
                    assert!(seen.insert(resp), "{} reused", m.name());
                }
            }
        }
    }

    #[test]
    fn every_streamed_response_counts_what_it_dropped() {
        // The API promises that each streamed message carries `uint64 dropped`.
        use prost_types::field_descriptor_proto::{Label, Type};
        let fds = descriptor_set();
        let files: Vec<_> = fds
            .file
            .iter()
            .filter(|f| f.package() == "radiod.v1")
            .collect();
        let message = |full: &str| {
            let short = full.trim_start_matches(".radiod.v1.");
            files
                .iter()
                .flat_map(|f| f.message_type.iter())
                .find(|m| m.name() == short)
                .unwrap_or_else(|| panic!("{full} not found"))
        };
        let mut streams = 0;
        for m in files
            .iter()
            .flat_map(|f| f.service.iter())
            .flat_map(|s| &s.method)
        {
            if !m.server_streaming() {
                continue;
            }
            streams += 1;
            let out = message(m.output_type());
            let dropped = out
                .field
                .iter()
                .find(|f| f.name() == "dropped")
                .unwrap_or_else(|| panic!("{} has no `dropped`", out.name()));
            assert_eq!(dropped.r#type(), Type::Uint64, "{}", out.name());
            assert_eq!(dropped.label(), Label::Optional, "{}", out.name());
        }
        assert_eq!(streams, 6, "server-streaming RPCs");
    }

    #[test]
    fn takeoff_request_round_trips() {
        let req = v1::TakeoffRequest {
            target: Some(v1::Target {
                selector: Some(v1::target::Selector::Names(v1::CfNames {
                    names: vec!["cf1".into(), "cf2".into()],
                })),
            }),
            lease_id: "lease-1".into(),
            height: 1.25,
            duration: Some(prost_types::Duration {
                seconds: 2,
                nanos: 500_000_000,
            }),
            routine: v1::FlightRoutine::Table as i32,
        };
        let bytes = req.encode_to_vec();
        let back = v1::TakeoffRequest::decode(bytes.as_slice()).expect("decodes");
        assert_eq!(back, req);
        assert_eq!(back.routine(), v1::FlightRoutine::Table);
    }

    #[test]
    fn setpoint_oneof_round_trips() {
        let req = v1::StreamSetpointsRequest {
            cf: "cf3".into(),
            lease_id: String::new(),
            setpoint: Some(v1::Setpoint {
                kind: Some(v1::setpoint::Kind::Velocity(v1::VelocitySetpoint {
                    velocity: Some(v1::Vector3 {
                        x: 0.5,
                        y: -0.25,
                        z: 0.0,
                    }),
                    yaw_rate: 0.1,
                })),
            }),
        };
        let back = v1::StreamSetpointsRequest::decode(req.encode_to_vec().as_slice()).unwrap();
        assert_eq!(back, req);
    }

    #[test]
    fn unknown_enum_values_survive_decoding() {
        // A newer server may send a state this client does not know; prost keeps the number,
        // and the typed accessor falls back to UNSPECIFIED instead of failing the message.
        let raw = v1::Cf {
            name: "cf1".into(),
            state: 42,
            ..Default::default()
        };
        let back = v1::Cf::decode(raw.encode_to_vec().as_slice()).unwrap();
        assert_eq!(back.state, 42);
        assert_eq!(back.state(), v1::FlightState::Unspecified);
    }

    #[test]
    fn pid_loop_numbers_are_wire_index_plus_one() {
        // controller.proto promises this mapping to docs/protocol.md's PID index.
        assert_eq!(v1::PidLoop::X as i32 - 1, 0);
        assert_eq!(v1::PidLoop::Roll as i32 - 1, 3);
        assert_eq!(v1::PidLoop::YawRate as i32 - 1, 8);
        assert_eq!(v1::ControllerType::Sgsf as i32 - 1, 2);
        assert_eq!(v1::ComputationType::Localization as i32 - 1, 1);
    }

    #[test]
    fn generated_server_names_match_service_names() {
        // The names the generated servers register under, which health and reflection must
        // use too.
        let generated = [
            v1::fleet_server::SERVICE_NAME,
            v1::flight_server::SERVICE_NAME,
            v1::lease_server::SERVICE_NAME,
            v1::controller_server::SERVICE_NAME,
            v1::computation_server::SERVICE_NAME,
            v1::network_server::SERVICE_NAME,
            v1::params_server::SERVICE_NAME,
            v1::log_server::SERVICE_NAME,
            v1::telemetry_server::SERVICE_NAME,
            v1::console_server::SERVICE_NAME,
            v1::recording_server::SERVICE_NAME,
            v1::fault_server::SERVICE_NAME,
        ];
        assert_eq!(generated, SERVICE_NAMES);
        // And the client half exists for each (crazyctl and tests/ use it).
        let _: Option<v1::lease_client::LeaseClient<tonic::transport::Channel>> = None;
    }
}
