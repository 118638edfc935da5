//! The security model of issue 7, end to end: a remote bind without TLS is refused at startup
//! (by `ServeOptions::from_config` and by the binary, with its exit code and message); a call
//! without the token is UNAUTHENTICATED (the emergency stop too); a second client cannot take
//! a leased Crazyflie but can emergency-stop it; and TLS really is TLS (a client that does not
//! trust the test CA, or speaks plain HTTP/2, gets nowhere).
//!
//! One server (five simulated Crazyflies, TLS with a test CA, a token) is shared by the tests
//! here; cf1 is the leased one, cf5 the one that gets stopped.
// They run the daemon over the in-process simulated air.
#![cfg(feature = "sim")]

mod common;

use std::time::Duration;

use common::*;
use radiod::fleet::SessionState;
use radiod::server::{ServeError, ServeOptions};
use radiod_api::v1 as pb;
use tonic::Code;

const TOKEN: &str = "s3cret-test-token";

fn options() -> ServerOptions {
    ServerOptions {
        // Five, so that cf5 is alone on the second radio's channel: the scheduler also
        // broadcasts an emergency stop on the stopped Crazyflie's channel.
        cfs: 5,
        token: Some(TOKEN.to_owned()),
        tls: true,
        ..ServerOptions::default()
    }
}

fn server() -> &'static TestServer {
    shared(options)
}

#[test]
fn a_remote_bind_without_tls_is_refused_by_the_options() {
    let mut d = radiod::config::DaemonConfig {
        listen: "0.0.0.0:50051".parse().unwrap(),
        token: Some(TOKEN.to_owned()),
        ..Default::default()
    };
    let e = ServeOptions::from_config(&d).unwrap_err();
    assert!(matches!(e, ServeError::RemoteWithoutTls(_)), "{e}");
    assert!(e.to_string().contains("without TLS"), "{e}");

    // With TLS but without a token it is refused too.
    let dir = tempfile::tempdir().unwrap();
    let (cert, key) = TestCa::new().write(dir.path());
    d.tls_cert = Some(cert);
    d.tls_key = Some(key);
    d.token = None;
    let e = ServeOptions::from_config(&d).unwrap_err();
    assert!(matches!(e, ServeError::RemoteWithoutToken(_)), "{e}");
    d.token = Some(TOKEN.to_owned());
    let ok = ServeOptions::from_config(&d).unwrap();
    assert!(ok.tls.is_some());

    // Loopback needs neither.
    let d = radiod::config::DaemonConfig {
        listen: "127.0.0.1:50051".parse().unwrap(),
        ..Default::default()
    };
    assert!(ServeOptions::from_config(&d).is_ok());
}

#[test]
fn the_binary_refuses_a_remote_bind_without_tls_and_says_why() {
    let dir = tempfile::tempdir().unwrap();
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_radiod"))
        .args(["--sim", "1", "--listen", "0.0.0.0:0", "--no-record"])
        // With a token, the missing TLS is what is left to refuse.
        .args(["--token", TOKEN])
        .arg("--recording-dir")
        .arg(dir.path())
        .env_remove("RADIOD_TOKEN")
        .env_remove("RADIOD_LISTEN")
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2), "{out:?}");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("refusing to listen on 0.0.0.0:0 without TLS"),
        "{stderr}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn calls_without_the_token_are_unauthenticated() {
    let _serial = serial().await;
    let s = server();
    for token in [None, Some("wrong")] {
        let mut f = pb::flight_client::FlightClient::new(s.with_token(token).await);
        let r = f.get_geofence(pb::GetGeofenceRequest {}).await;
        assert_eq!(code(r, "geofence without a token"), Code::Unauthenticated);
        // The emergency stop needs the token like everything else.
        let r = f
            .emergency_stop(pb::EmergencyStopRequest {
                target: Some(target(&["cf1"])),
                reason: "no token".to_owned(),
            })
            .await;
        assert_eq!(code(r, "estop without a token"), Code::Unauthenticated);
        let mut l = pb::lease_client::LeaseClient::new(s.with_token(token).await);
        let r = l
            .acquire_lease(pb::AcquireLeaseRequest {
                target: Some(target(&["cf1"])),
                holder: "intruder".to_owned(),
                ..Default::default()
            })
            .await;
        assert_eq!(code(r, "lease without a token"), Code::Unauthenticated);
        let mut c = pb::controller_client::ControllerClient::new(s.with_token(token).await);
        let r = c
            .get_controller(pb::GetControllerRequest {
                cf: "cf1".to_owned(),
            })
            .await;
        assert_eq!(code(r, "controller without a token"), Code::Unauthenticated);
    }
    assert_ne!(
        s.daemon().session("cf1").unwrap().state(),
        SessionState::Emergency
    );
    // The health service stays open, so probes need no token.
    let mut h = tonic_health::pb::health_client::HealthClient::new(s.channel().await);
    let r = h
        .check(tonic_health::pb::HealthCheckRequest {
            service: "radiod.v1.Flight".to_owned(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        r.status,
        tonic_health::pb::health_check_response::ServingStatus::Serving as i32
    );
    // With the token it works.
    let mut f = pb::flight_client::FlightClient::new(s.authed().await);
    f.get_geofence(pb::GetGeofenceRequest {}).await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_second_client_cannot_take_a_leased_crazyflie() {
    let _serial = serial().await;
    let s = server();
    let lease = s.lease(&["cf1"], "first client").await;
    let mut second = pb::lease_client::LeaseClient::new(s.authed().await);
    let e = status(
        second
            .acquire_lease(pb::AcquireLeaseRequest {
                target: Some(target(&["cf1", "cf2"])),
                holder: "second client".to_owned(),
                ..Default::default()
            })
            .await,
        "a leased CF",
    );
    assert_eq!(e.code(), Code::FailedPrecondition);
    assert!(e.message().contains("first client"), "{}", e.message());
    // All or nothing: cf2 was not taken either.
    assert_eq!(s.api.lease_holder("cf2"), "");
    // Without the lease, the second client cannot command cf1.
    let mut f = pb::flight_client::FlightClient::new(s.authed().await);
    for id in ["", "lease-not-mine"] {
        let r = f
            .takeoff(pb::TakeoffRequest {
                target: Some(target(&["cf1"])),
                lease_id: id.to_owned(),
                height: 0.5,
                ..Default::default()
            })
            .await;
        assert_eq!(code(r, "takeoff without the lease"), Code::PermissionDenied);
    }
    assert_eq!(
        s.daemon().session("cf1").unwrap().state(),
        SessionState::Ready
    );
    let mut first = pb::lease_client::LeaseClient::new(s.authed().await);
    first
        .release_lease(pb::ReleaseLeaseRequest {
            lease_id: lease,
            ..Default::default()
        })
        .await
        .unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn emergency_stop_works_from_a_second_client() {
    let _serial = serial().await;
    let s = server();
    let lease = s.lease(&["cf5"], "pilot").await;
    let mut pilot = pb::flight_client::FlightClient::new(s.authed().await);
    pilot
        .takeoff(pb::TakeoffRequest {
            target: Some(target(&["cf5"])),
            lease_id: lease,
            height: 0.5,
            ..Default::default()
        })
        .await
        .unwrap();
    s.wait_state("cf5", Duration::from_secs(20), |s| {
        s == SessionState::Flying
    })
    .await;
    tokio::time::sleep(Duration::from_secs(1)).await;
    assert!(s.truth_world("cf5")[2] > 0.3);

    // Another client, with the token but no lease, stops it.
    let mut bystander = pb::flight_client::FlightClient::new(s.authed().await);
    let r = bystander
        .emergency_stop(pb::EmergencyStopRequest {
            target: Some(target(&["cf5"])),
            reason: "bystander saw something".to_owned(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(r.names, vec!["cf5".to_owned()]);
    s.wait_state("cf5", Duration::from_secs(2), |s| {
        s == SessionState::Emergency
    })
    .await;
    tokio::time::sleep(Duration::from_secs(2)).await;
    assert!(s.truth_world("cf5")[2] < 0.1, "cf5 is down");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tls_is_really_tls() {
    let _serial = serial().await;
    let s = server();
    assert!(s.ca_pem.is_some());
    // The test CA's client works (every other test here goes over it too).
    let mut f = pb::flight_client::FlightClient::new(s.authed().await);
    f.get_geofence(pb::GetGeofenceRequest {}).await.unwrap();

    // Plain HTTP/2 to the TLS port gets no answer.
    let plain = tonic::transport::Endpoint::from_shared(format!("http://{}", s.addr))
        .unwrap()
        .connect_timeout(Duration::from_secs(2))
        .timeout(Duration::from_secs(2));
    if let Ok(ch) = plain.connect().await {
        let mut f = pb::flight_client::FlightClient::with_interceptor(ch, Bearer::new(Some(TOKEN)));
        assert!(f.get_geofence(pb::GetGeofenceRequest {}).await.is_err());
    }

    // A client that trusts another CA does not get through the handshake.
    let stranger = TestCa::new();
    let tls = tonic::transport::ClientTlsConfig::new()
        .ca_certificate(tonic::transport::Certificate::from_pem(&stranger.ca_pem))
        .domain_name("localhost");
    let ep =
        tonic::transport::Endpoint::from_shared(format!("https://localhost:{}", s.addr.port()))
            .unwrap()
            .tls_config(tls)
            .unwrap()
            .connect_timeout(Duration::from_secs(2));
    match ep.connect().await {
        Err(_) => {}
        Ok(ch) => {
            let mut f =
                pb::flight_client::FlightClient::with_interceptor(ch, Bearer::new(Some(TOKEN)));
            assert!(f.get_geofence(pb::GetGeofenceRequest {}).await.is_err());
        }
    }
}

/// A server of its own with small limits: 2 streams per connection, 3 in total, and a short
/// handshake timeout.
fn limited() -> OwnServer {
    start_own(ServerOptions {
        cfs: 1,
        ready: false,
        limits: radiod::config::ServerLimits {
            max_streams_per_connection: 2,
            max_streams_total: 3,
            handshake_timeout_ms: 300,
            ..Default::default()
        },
        ..Default::default()
    })
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn streams_over_the_caps_are_resource_exhausted_and_a_closed_one_frees_its_place() {
    let s = limited();
    let open = |c: tonic::transport::Channel| async move {
        let mut t = pb::telemetry_client::TelemetryClient::new(c);
        t.stream_state(pb::StreamStateRequest {
            target: None,
            rate_hz: 1,
        })
        .await
    };
    let (a, b) = (s.channel().await, s.channel().await);
    let a1 = open(a.clone()).await.expect("first stream");
    let _a2 = open(a.clone()).await.expect("second stream");
    let e = status(open(a.clone()).await, "a third stream on one connection");
    assert_eq!(e.code(), Code::ResourceExhausted);
    assert!(e.message().contains("max_streams_per_connection"), "{e:?}");
    // Another connection has room of its own, up to the total.
    let _b1 = open(b.clone())
        .await
        .expect("a stream on another connection");
    let e = status(open(b.clone()).await, "a fourth stream in total");
    assert_eq!(e.code(), Code::ResourceExhausted);
    assert!(e.message().contains("max_streams_total"), "{e:?}");
    // A stream the client drops frees its place once the server sees it go.
    drop(a1);
    let mut reopened = None;
    for _ in 0..100 {
        match open(b.clone()).await {
            Ok(r) => {
                reopened = Some(r);
                break;
            }
            Err(e) => assert_eq!(e.code(), Code::ResourceExhausted, "{e:?}"),
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    assert!(
        reopened.is_some(),
        "the dropped stream's place was never freed"
    );
    s.stop();
}

/// `StreamSetpoints` is a stream too: while a client holds its two, a server stream on the
/// same connection is over the per-connection cap (it took no permit, and a client could hold
/// any number).
///
/// The two calls send nothing: tonic's client sends a call's headers before its first message,
/// so the server's handler runs, and takes its permit, at once (the server's count reaches 2
/// with no message sent). The test waits for that count before it opens anything else. An
/// earlier version probed with telemetry streams it opened and dropped meanwhile; a dropped
/// probe keeps its place until the server sees the reset, so a setpoint call arriving then is
/// refused and ends, and the probes after it find room: the likely cause of that version's
/// failures (most runs), which this one does not race.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn setpoint_streams_count_against_the_stream_caps() {
    let s = limited();
    let a = s.channel().await;
    let mut senders = Vec::new();
    let mut calls = Vec::new();
    for _ in 0..2 {
        // Request streams that stay open (nothing sent, never half-closed).
        let (tx, rx) = tokio::sync::mpsc::channel::<pb::StreamSetpointsRequest>(1);
        senders.push(tx);
        let mut f = pb::flight_client::FlightClient::new(a.clone());
        calls.push(tokio::spawn(async move {
            f.stream_setpoints(tokio_stream::wrappers::ReceiverStream::new(rx))
                .await
        }));
    }
    // Bounded so that a regression fails instead of hanging; no claim about speed.
    let mut held = false;
    for _ in 0..1000 {
        if s.api.streams.open() == 2 {
            held = true;
            break;
        }
        if let Some(i) = calls.iter().position(|c| c.is_finished()) {
            let r = calls.remove(i).await.unwrap();
            panic!("an idle setpoint call ended before the server held both: {r:?}");
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    assert!(
        held,
        "two open StreamSetpoints calls hold {} places after 10 s",
        s.api.streams.open()
    );
    let mut t = pb::telemetry_client::TelemetryClient::new(a.clone());
    let e = status(
        t.stream_state(pb::StreamStateRequest {
            target: None,
            rate_hz: 1,
        })
        .await,
        "a server stream beside two setpoint streams",
    );
    assert_eq!(e.code(), Code::ResourceExhausted, "{e:?}");
    assert!(e.message().contains("max_streams_per_connection"), "{e:?}");
    // A third setpoint stream is refused the same way, with nothing started.
    let mut f = pb::flight_client::FlightClient::new(a.clone());
    let e = status(
        f.stream_setpoints(tokio_stream::pending::<pb::StreamSetpointsRequest>())
            .await,
        "a third stream on one connection",
    );
    assert_eq!(e.code(), Code::ResourceExhausted, "{e:?}");
    assert!(e.message().contains("max_streams_per_connection"), "{e:?}");
    assert!(calls.iter().all(|c| !c.is_finished()), "a held call ended");
    // Half-closing one returns it, and frees its place.
    senders.pop();
    let r = calls.pop().unwrap().await.unwrap();
    assert!(r.is_ok(), "{r:?}");
    let mut freed = false;
    for _ in 0..1000 {
        if s.api.streams.open() == 1 {
            freed = true;
            break;
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    assert!(
        freed,
        "the finished setpoint stream's place was never freed"
    );
    let open = t
        .stream_state(pb::StreamStateRequest {
            target: None,
            rate_hz: 1,
        })
        .await;
    assert!(
        open.is_ok(),
        "the freed place was refused: {:?}",
        open.err()
    );
    drop(open);
    drop(senders);
    s.stop();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_connection_that_never_speaks_http2_is_closed_after_the_handshake_timeout() {
    use tokio::io::AsyncReadExt;
    let s = limited();
    let mut idle = tokio::net::TcpStream::connect(s.addr).await.unwrap();
    let mut buf = [0u8; 64];
    // Bounded so that a regression fails instead of hanging; no claim about speed.
    let closed = tokio::time::timeout(Duration::from_secs(30), async {
        loop {
            match idle.read(&mut buf).await {
                Ok(0) | Err(_) => return,
                Ok(_) => {}
            }
        }
    })
    .await;
    assert!(
        closed.is_ok(),
        "the idle connection is still open after 30 s"
    );
    // The server still serves a client that speaks.
    let mut f = pb::flight_client::FlightClient::new(s.channel().await);
    f.get_geofence(pb::GetGeofenceRequest {}).await.unwrap();
    s.stop();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_request_over_the_size_limit_is_refused() {
    let s = limited();
    let mut f = pb::flight_client::FlightClient::new(s.channel().await);
    let e = status(
        f.emergency_stop(pb::EmergencyStopRequest {
            target: None,
            reason: "x".repeat(2 << 20),
        })
        .await,
        "a 2 MiB request",
    );
    assert_eq!(e.code(), Code::OutOfRange, "{e:?}");
    s.stop();
}
