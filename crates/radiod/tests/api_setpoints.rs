//! radiod.v1.Flight's velocity setpoints on stock firmware, over gRPC, against one simulated
//! Crazyflie configured as stock (the high-level commander flies it): the session core streams
//! them as the firmware's generic setpoints (port 7), and holds the vehicle when the stream
//! goes quiet; hover (drifting in the heading frame) and full-state setpoints fly too. The
//! thesis side (refused velocities) is in `api_flight.rs`.

// It runs the daemon over the in-process simulated air.
#![cfg(feature = "sim")]

mod common;

use std::time::Duration;

use common::*;
use radiod::config::{ComputationConfig, ControllerConfig, FirmwareKind};
use radiod::fleet::SessionState;
use radiod_api::v1 as pb;
use tonic::Code;

fn options() -> ServerOptions {
    ServerOptions {
        cfs: 1,
        configure: |c| {
            // A loaded test machine can delay the 100 Hz mocap task (as in api_flight.rs).
            c.safety.mocap_stale_ms = 1000;
            c.geofence.max_speed_mps = 1.2;
            for cf in &mut c.crazyflies {
                cf.firmware = FirmwareKind::Stock;
                cf.controller = ControllerConfig::default();
                cf.computation = ComputationConfig::default();
                for b in &mut cf.log {
                    b.period_ms = b.period_ms.max(100);
                }
            }
        },
        ..ServerOptions::default()
    }
}

fn server() -> &'static TestServer {
    shared(options)
}

/// One velocity setpoint for cf1.
fn velocity(lease: &str, v: [f64; 3]) -> pb::StreamSetpointsRequest {
    pb::StreamSetpointsRequest {
        cf: "cf1".to_owned(),
        lease_id: lease.to_owned(),
        setpoint: Some(pb::Setpoint {
            kind: Some(pb::setpoint::Kind::Velocity(pb::VelocitySetpoint {
                velocity: Some(vec3(v[0], v[1], v[2])),
                yaw_rate: 0.0,
            })),
        }),
    }
}

/// Stream `sp` to cf1 20 times a second for `n` messages (the lease in the first), then close.
async fn stream_for(lease: &str, n: usize, sp: pb::setpoint::Kind) -> pb::StreamSetpointsResponse {
    let (tx, rx) = tokio::sync::mpsc::channel(64);
    let call = {
        let mut f = pb::flight_client::FlightClient::new(server().authed().await);
        tokio::spawn(async move {
            f.stream_setpoints(tokio_stream::wrappers::ReceiverStream::new(rx))
                .await
        })
    };
    for i in 0..n {
        let m = pb::StreamSetpointsRequest {
            cf: "cf1".to_owned(),
            lease_id: if i == 0 {
                lease.to_owned()
            } else {
                String::new()
            },
            setpoint: Some(pb::Setpoint { kind: Some(sp) }),
        };
        tx.send(m).await.unwrap();
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    drop(tx);
    call.await.unwrap().unwrap().into_inner()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn stock_velocity_setpoints_fly_and_a_quiet_stream_holds() {
    let _serial = serial().await;
    let s = server();
    let mut f = pb::flight_client::FlightClient::new(s.authed().await);
    // The limit is the config's.
    let g = geofence(&mut f).await;
    assert_eq!(g.max_speed, 1.2);

    let lease = s.lease(&["cf1"], "setpoint test").await;
    f.takeoff(pb::TakeoffRequest {
        target: Some(target(&["cf1"])),
        lease_id: lease.clone(),
        height: 0.6,
        ..Default::default()
    })
    .await
    .unwrap();
    s.wait_state("cf1", Duration::from_secs(20), |s| {
        s == SessionState::Flying
    })
    .await;
    tokio::time::sleep(Duration::from_secs(2)).await;
    let start = s.truth_world("cf1");

    // Too fast for the configured limit: refused before anything moves.
    let r = f
        .stream_setpoints(tokio_stream::iter(vec![velocity(&lease, [1.3, 0.0, 0.0])]))
        .await;
    let e = status(r, "above max_speed");
    assert_eq!(e.code(), Code::InvalidArgument);
    assert!(e.message().contains("max_speed 1.2"), "{}", e.message());

    // 0.3 m/s along +x for 1.5 s, 20 setpoints a second.
    let v = pb::setpoint::Kind::Velocity(pb::VelocitySetpoint {
        velocity: Some(vec3(0.3, 0.0, 0.0)),
        yaw_rate: 0.0,
    });
    let done = stream_for(&lease, 30, v).await;
    assert_eq!(done.received, 30);
    let moved = s.truth_world("cf1");
    assert!(
        moved[0] - start[0] > 0.2,
        "flew along +x: from {start:?} to {moved:?}"
    );
    assert!((moved[1] - start[1]).abs() < 0.2, "{moved:?}");
    // The stream has gone quiet: after its deadline radiod holds the vehicle where it is.
    tokio::time::sleep(Duration::from_secs(2)).await;
    let held = s.truth_world("cf1");
    tokio::time::sleep(Duration::from_secs(1)).await;
    let later = s.truth_world("cf1");
    let drift = ((later[0] - held[0]).powi(2) + (later[1] - held[1]).powi(2)).sqrt();
    assert!(drift < 0.1, "held still: {held:?} then {later:?}");
    let h = s.daemon().session("cf1").unwrap();
    assert_eq!(h.state(), SessionState::Flying);

    // A hover setpoint drifting left (the heading is about +x, so left is +y) at 0.8 m.
    let hover = pb::setpoint::Kind::Hover(pb::HoverSetpoint {
        vx: 0.0,
        vy: 0.3,
        yaw_rate: 0.0,
        z: 0.8,
    });
    stream_for(&lease, 30, hover).await;
    let drifted = s.truth_world("cf1");
    assert!(
        drifted[1] - later[1] > 0.2,
        "drifted along +y: from {later:?} to {drifted:?}"
    );
    assert!(
        (drifted[2] - 0.8).abs() < 0.2,
        "at the hover height: {drifted:?}"
    );

    // A full-state setpoint back at the start: its position is tracked.
    let back = pb::setpoint::Kind::FullState(pb::FullStateSetpoint {
        position: Some(vec3(start[0], start[1], 0.6)),
        velocity: Some(vec3(0.0, 0.0, 0.0)),
        acceleration: Some(vec3(0.0, 0.0, 0.0)),
        orientation: Some(pb::Quaternion {
            x: 0.0,
            y: 0.0,
            z: 0.0,
            w: 1.0,
        }),
        angular_velocity: Some(vec3(0.0, 0.0, 0.0)),
    });
    stream_for(&lease, 80, back).await;
    let at = s.truth_world("cf1");
    let off = ((at[0] - start[0]).powi(2) + (at[1] - start[1]).powi(2)).sqrt();
    assert!(off < 0.2, "back at {start:?}: {at:?}");

    s.land_and_wait("cf1", &lease).await;
}
