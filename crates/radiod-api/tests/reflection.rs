//! Serves tonic-reflection from `FILE_DESCRIPTOR_SET` on a loopback port and asks it what a
//! reflection client (grpcurl) would: the list of services, and the file that defines one of
//! them together with its imports.

use radiod_api::{FILE_DESCRIPTOR_SET, SERVICE_NAMES};
use std::collections::BTreeSet;
use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
use tonic_reflection::pb::v1::server_reflection_request::MessageRequest;
use tonic_reflection::pb::v1::server_reflection_response::MessageResponse;
use tonic_reflection::pb::v1::{ServerReflectionRequest, ServerReflectionResponse};

async fn ask(
    client: &mut ServerReflectionClient<tonic::transport::Channel>,
    request: MessageRequest,
) -> MessageResponse {
    let req = ServerReflectionRequest {
        host: String::new(),
        message_request: Some(request),
    };
    let mut responses = client
        .server_reflection_info(tokio_stream::iter([req]))
        .await
        .expect("reflection call")
        .into_inner();
    let ServerReflectionResponse {
        message_response, ..
    } = responses
        .message()
        .await
        .expect("stream ok")
        .expect("one response");
    message_response.expect("a message response")
}

#[tokio::test]
async fn reflection_lists_every_service_and_resolves_imports() {
    let reflection = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(FILE_DESCRIPTOR_SET)
        .build_v1()
        .expect("reflection accepts the descriptor set");

    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let server = tokio::spawn(
        tonic::transport::Server::builder()
            .add_service(reflection)
            .serve_with_incoming(tokio_stream::wrappers::TcpListenerStream::new(listener)),
    );

    let channel = tonic::transport::Endpoint::from_shared(format!("http://{addr}"))
        .unwrap()
        .connect()
        .await
        .expect("connect");
    let mut client = ServerReflectionClient::new(channel);

    let MessageResponse::ListServicesResponse(list) =
        ask(&mut client, MessageRequest::ListServices(String::new())).await
    else {
        panic!("expected a service list");
    };
    let listed: BTreeSet<String> = list.service.into_iter().map(|s| s.name).collect();
    // Reflection lists itself as well.
    let mut expected: BTreeSet<String> = SERVICE_NAMES.iter().map(|s| s.to_string()).collect();
    expected.insert("grpc.reflection.v1.ServerReflection".into());
    assert_eq!(listed, expected);

    // grpcurl's `describe radiod.v1.Flight` asks for the file defining the symbol, then for
    // each of its imports by file name, transitively. Every one must resolve, or the client
    // cannot describe the types.
    let mut pending = vec![MessageRequest::FileContainingSymbol(
        "radiod.v1.Flight".into(),
    )];
    let mut resolved = BTreeSet::new();
    while let Some(request) = pending.pop() {
        let MessageResponse::FileDescriptorResponse(files) = ask(&mut client, request).await else {
            panic!("expected file descriptors");
        };
        for bytes in &files.file_descriptor_proto {
            use prost::Message;
            let file = prost_types::FileDescriptorProto::decode(bytes.as_slice())
                .expect("file descriptor decodes");
            if resolved.insert(file.name().to_string()) {
                for dep in &file.dependency {
                    if !resolved.contains(dep) {
                        pending.push(MessageRequest::FileByFilename(dep.clone()));
                    }
                }
            }
        }
    }
    for needed in [
        "radiod/v1/flight.proto",
        "radiod/v1/common.proto",
        "radiod/v1/setpoint.proto",
        "google/protobuf/duration.proto",
    ] {
        assert!(
            resolved.contains(needed),
            "{needed} missing from {resolved:?}"
        );
    }

    server.abort();
}
