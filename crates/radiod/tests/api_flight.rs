//! radiod.v1.Flight, Controller and Computation over gRPC, against a simulated fleet of five
//! thesis-firmware Crazyflies (on two simulated radios) in real time. One server is shared by
//! every test here; each test commands its own Crazyflie (cf1: a flight; cf2: the controller;
//! cf3: errors on the ground; cf4: the computation; cf5: a flight under a slow stream, then the
//! emergency stop), and [`serial`] runs them one at a time. cf5 is alone on its radio's
//! channel, which matters: the scheduler also broadcasts an emergency stop on the stopped
//! Crazyflie's channel, and a broadcast reaches every vehicle there.
// They run the daemon over the in-process simulated air.
#![cfg(feature = "sim")]

mod common;

use std::time::Duration;

use common::*;
use radiod::fleet::SessionState;
use radiod_api::v1 as pb;
use tonic::Code;

fn options() -> ServerOptions {
    ServerOptions {
        cfs: 5,
        // UWB ranging on: the localization computation steps (and sends) only with ranges.
        daemon: |d| d.sim.world.uwb = Some(sim::UwbConfig::default()),
        configure: |c| {
            // A loaded test machine can delay the 100 Hz mocap task; landing on a 200 ms gap
            // would end a flight that has nothing wrong with it.
            c.safety.mocap_stale_ms = 1000;
            for cf in &mut c.crazyflies {
                // Each vehicle's downlink (one packet per ack, log data, computation packets and
                // every reply in one bounded queue) must not saturate, or replies are lost
                // (a lost thrust-control reply lands a vehicle mid-takeoff): a slower state log
                // and computation than the thesis's.
                cf.computation.rate_hz = 20;
                for b in &mut cf.log {
                    b.period_ms = b.period_ms.max(100);
                }
                if cf.name == "cf3" || cf.name == "cf4" {
                    cf.groups.push("east".to_owned());
                }
            }
        },
        ..ServerOptions::default()
    }
}

fn server() -> &'static TestServer {
    shared(options)
}

type Flight = pb::flight_client::FlightClient<Authed>;
type Controller = pb::controller_client::ControllerClient<Authed>;
type Computation = pb::computation_client::ComputationClient<Authed>;

async fn flight() -> Flight {
    pb::flight_client::FlightClient::new(server().authed().await)
}

fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
    a.iter()
        .zip(&b)
        .map(|(x, y)| (x - y) * (x - y))
        .sum::<f64>()
        .sqrt()
}

fn secs(s: f64) -> Option<prost_types::Duration> {
    Some(prost_types::Duration {
        seconds: s.trunc() as i64,
        nanos: (s.fract() * 1e9) as i32,
    })
}

fn takeoff(name: &str, lease: &str, height: f64) -> pb::TakeoffRequest {
    pb::TakeoffRequest {
        target: Some(target(&[name])),
        lease_id: lease.to_owned(),
        height,
        ..Default::default()
    }
}

fn go_to(name: &str, lease: &str, p: pb::Vector3, duration_s: f64) -> pb::GoToRequest {
    pb::GoToRequest {
        cf: name.to_owned(),
        lease_id: lease.to_owned(),
        position: Some(p),
        duration: secs(duration_s),
        ..Default::default()
    }
}

fn position_setpoint(name: &str, lease: &str, p: pb::Vector3) -> pb::StreamSetpointsRequest {
    pb::StreamSetpointsRequest {
        cf: name.to_owned(),
        lease_id: lease.to_owned(),
        setpoint: Some(pb::Setpoint {
            kind: Some(pb::setpoint::Kind::Position(pb::PositionSetpoint {
                position: Some(p),
                yaw: 0.0,
            })),
        }),
    }
}

/// The next message of a stream, within 5 s.
async fn next<T>(s: &mut tonic::Streaming<T>) -> T {
    tokio::time::timeout(Duration::from_secs(5), s.message())
        .await
        .expect("the stream answers within 5 s")
        .expect("an OK message")
        .expect("the stream goes on")
}

/// Wait until `name` is within `tol` metres of `goal` (world frame); panics after `within`.
async fn wait_near(name: &str, goal: [f64; 3], tol: f64, within: Duration) {
    let until = tokio::time::Instant::now() + within;
    loop {
        let at = server().truth_world(name);
        if dist(at, goal) < tol {
            return;
        }
        assert!(
            tokio::time::Instant::now() < until,
            "{name} at {at:?}, not within {tol} m of {goal:?} after {within:?}"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

/// Take `name` off to `height` and wait until it flies.
async fn fly(f: &mut Flight, name: &str, lease: &str, height: f64) {
    let r = f.takeoff(takeoff(name, lease, height)).await.unwrap();
    assert_eq!(r.into_inner().names, vec![name.to_owned()]);
    server()
        .wait_state(name, Duration::from_secs(20), |s| s == SessionState::Flying)
        .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn takeoff_go_to_stream_and_land_with_a_lease() {
    let _serial = serial().await;
    let s = server();
    let mut f = flight().await;
    let lease = s.lease(&["cf1"], "flight test").await;
    fly(&mut f, "cf1", &lease, 0.6).await;
    // FLYING means at the height (common.proto), not at the table's hand-over at 0.3 m.
    let at = s.truth_world("cf1");
    assert!((at[2] - 0.6).abs() < 0.1, "FLYING at {at:?}");
    // The table hands over to closed loop with some overshoot: let it settle.
    tokio::time::sleep(Duration::from_secs(4)).await;
    let start = s.truth_world("cf1");
    assert!(
        (0.3..1.3).contains(&start[2]),
        "hovers (the table overshoots 0.6 m a little): {start:?}"
    );

    // What would drop a flying vehicle is refused before anything is written.
    let mut ctl: Controller = pb::controller_client::ControllerClient::new(s.authed().await);
    let bypass = pb::SelectControllerRequest {
        target: Some(target(&["cf1"])),
        lease_id: lease.clone(),
        r#type: pb::ControllerType::Bypass as i32,
    };
    assert_eq!(
        code(ctl.select_controller(bypass).await, "BYPASS in flight"),
        Code::FailedPrecondition
    );
    let thrust_off = pb::SetThrustControllerRequest {
        target: Some(target(&["cf1"])),
        lease_id: lease.clone(),
        enabled: false,
    };
    assert_eq!(
        code(
            ctl.set_thrust_controller(thrust_off).await,
            "thrust controller off in flight"
        ),
        Code::FailedPrecondition
    );

    // Requests that fail validation change nothing.
    let nan = go_to("cf1", &lease, vec3(f64::NAN, 0.0, 1.0), 2.0);
    assert_eq!(code(f.go_to(nan).await, "NaN goal"), Code::InvalidArgument);
    let high = go_to("cf1", &lease, vec3(start[0], start[1], 3.0), 5.0);
    let e = status(f.go_to(high).await, "goal above the geofence");
    assert_eq!(e.code(), Code::InvalidArgument);
    assert!(e.message().contains("max z = 2.5"), "{}", e.message());
    let fast = go_to("cf1", &lease, vec3(start[0] + 1.5, start[1], 0.8), 0.2);
    let e = status(f.go_to(fast).await, "too fast");
    assert_eq!(e.code(), Code::InvalidArgument);
    assert!(e.message().contains("max_speed"), "{}", e.message());
    let ghost = go_to("nobody", &lease, vec3(0.0, 0.0, 1.0), 2.0);
    assert_eq!(code(f.go_to(ghost).await, "unknown CF"), Code::NotFound);
    let unleased = go_to("cf1", "", vec3(start[0], start[1], 0.8), 2.0);
    assert_eq!(
        code(f.go_to(unleased).await, "no lease"),
        Code::PermissionDenied
    );
    let forged = go_to("cf1", "lease-0000", vec3(start[0], start[1], 0.8), 2.0);
    assert_eq!(
        code(f.go_to(forged).await, "bad lease"),
        Code::PermissionDenied
    );

    // A go-to arrives after its duration.
    let goal = [start[0] + 0.4, start[1] - 0.3, 0.9];
    f.go_to(go_to("cf1", &lease, vec3(goal[0], goal[1], goal[2]), 2.0))
        .await
        .unwrap();
    wait_near("cf1", goal, 0.2, Duration::from_secs(10)).await;
    assert_eq!(
        s.daemon().session("cf1").unwrap().state(),
        SessionState::Flying
    );

    // Streamed position setpoints: back towards the start, 20 per second.
    let (tx, rx) = tokio::sync::mpsc::channel(64);
    let call = {
        let mut f = flight().await;
        tokio::spawn(async move {
            f.stream_setpoints(tokio_stream::wrappers::ReceiverStream::new(rx))
                .await
        })
    };
    let back = [start[0], start[1], 0.7];
    // 40 steps along the line, then 30 more at the end so the vehicle catches up before the
    // stream closes (after which radiod holds it wherever it is).
    for i in 1..=70 {
        let k = (f64::from(i) / 40.0).min(1.0);
        let p = [0, 1, 2].map(|j| goal[j] + (back[j] - goal[j]) * k);
        // The lease only in the first message; later ones reuse it.
        let l = if i == 1 { lease.as_str() } else { "" };
        tx.send(position_setpoint("cf1", l, vec3(p[0], p[1], p[2])))
            .await
            .unwrap();
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    drop(tx);
    let done = call.await.unwrap().unwrap().into_inner();
    assert_eq!(done.received, 70);
    wait_near("cf1", back, 0.2, Duration::from_secs(6)).await;

    // What the thesis commander cannot take ends the stream with a clear status.
    let velocity = pb::StreamSetpointsRequest {
        cf: "cf1".to_owned(),
        lease_id: lease.clone(),
        setpoint: Some(pb::Setpoint {
            kind: Some(pb::setpoint::Kind::Velocity(pb::VelocitySetpoint {
                velocity: Some(vec3(0.1, 0.0, 0.0)),
                yaw_rate: 0.0,
            })),
        }),
    };
    let r = f.stream_setpoints(tokio_stream::iter(vec![velocity])).await;
    let e = status(r, "velocity on the thesis firmware");
    assert_eq!(e.code(), Code::FailedPrecondition);
    assert!(e.message().contains("velocity"), "{}", e.message());
    let r = f
        .stream_setpoints(tokio_stream::iter(vec![position_setpoint(
            "cf1",
            &lease,
            vec3(0.0, f64::INFINITY, 1.0),
        )]))
        .await;
    assert_eq!(code(r, "infinite setpoint"), Code::InvalidArgument);
    let r = f
        .stream_setpoints(tokio_stream::iter(vec![position_setpoint(
            "cf1",
            &lease,
            vec3(0.0, 2.5, 1.0),
        )]))
        .await;
    assert_eq!(code(r, "setpoint outside"), Code::InvalidArgument);

    // Land, and landing a landed Crazyflie is refused.
    s.land_and_wait("cf1", &lease).await;
    let land = pb::LandRequest {
        target: Some(target(&["cf1"])),
        lease_id: lease.clone(),
        ..Default::default()
    };
    assert!(s.truth_world("cf1")[2] < 0.1);
    let e = status(f.land(land).await, "landing a landed CF");
    assert_eq!(e.code(), Code::FailedPrecondition);
    assert!(e.message().contains("Landed"), "{}", e.message());

    // A HOLD lease that ends mid-takeoff (the client went away) leaves the vehicle to finish
    // its takeoff and hover at its height, not wherever the climb had got to.
    let mut leases = pb::lease_client::LeaseClient::new(s.authed().await);
    let release = pb::ReleaseLeaseRequest {
        lease_id: lease.clone(),
        end_action: pb::LeaseEndAction::Hold as i32,
    };
    leases.release_lease(release).await.unwrap();
    let hold = s.lease(&["cf1"], "hold test").await;
    f.takeoff(takeoff("cf1", &hold, 0.7)).await.unwrap();
    let release = pb::ReleaseLeaseRequest {
        lease_id: hold,
        end_action: pb::LeaseEndAction::Hold as i32,
    };
    leases.release_lease(release).await.unwrap();
    assert_eq!(
        s.daemon().session("cf1").unwrap().state(),
        SessionState::TakingOff
    );
    server()
        .wait_state("cf1", Duration::from_secs(20), |s| {
            s == SessionState::Flying
        })
        .await;
    // It arrived, and it holds the takeoff height (not a point of the climb): the table's
    // final base thrust overshoots this vehicle, so the truth is still settling above it.
    let at = s.truth_world("cf1");
    assert!((at[2] - 0.7).abs() < 0.1, "FLYING at {at:?}");
    tokio::time::sleep(Duration::from_secs(1)).await;
    let h = s.daemon().session("cf1").unwrap();
    assert_eq!(h.state(), SessionState::Flying);
    let sp = h.status().borrow().setpoint.expect("a setpoint");
    assert!((sp.pos_m[2] + 0.7).abs() < 1e-3, "holds {sp:?}");
    // A go-to whose lease ends (HOLD) stops where its path had got to.
    let lease = s.lease(&["cf1"], "flight test").await;
    let from = s.truth_world("cf1");
    let goal = [from[0] + 0.6, from[1], 0.7];
    f.go_to(go_to("cf1", &lease, vec3(goal[0], goal[1], goal[2]), 4.0))
        .await
        .unwrap();
    tokio::time::sleep(Duration::from_secs(1)).await;
    let release = pb::ReleaseLeaseRequest {
        lease_id: lease,
        end_action: pb::LeaseEndAction::Hold as i32,
    };
    leases.release_lease(release).await.unwrap();
    tokio::time::sleep(Duration::from_millis(200)).await;
    let stopped = h.status().borrow().setpoint.expect("a setpoint");
    tokio::time::sleep(Duration::from_secs(1)).await;
    let later = h.status().borrow().setpoint.expect("a setpoint");
    assert_eq!(
        stopped.pos_m, later.pos_m,
        "the go-to went on after its lease ended"
    );
    let done = f64::from(stopped.pos_m[0]) - from[0];
    assert!(
        (0.05..0.45).contains(&done),
        "stopped {done} m along a 0.6 m path"
    );

    let lease = s.lease(&["cf1"], "flight test").await;
    s.land_and_wait("cf1", &lease).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn flight_requests_on_the_ground_fail_with_the_right_code() {
    let _serial = serial().await;
    let s = server();
    let mut f = flight().await;
    let lease = s.lease(&["cf3"], "ground test").await;

    let geofence = geofence(&mut f).await;
    assert_eq!(geofence.max.unwrap().z, 2.5);
    assert!(geofence.max_speed > 0.0);

    let e = status(
        f.takeoff(takeoff("cf3", &lease, f64::NAN)).await,
        "NaN height",
    );
    assert_eq!(e.code(), Code::InvalidArgument);
    let e = status(f.takeoff(takeoff("cf3", &lease, 4.0)).await, "too high");
    assert_eq!(e.code(), Code::InvalidArgument);
    assert!(e.message().contains("max z = 2.5"), "{}", e.message());
    let e = status(f.takeoff(takeoff("cf9", &lease, 0.5)).await, "unknown");
    assert_eq!(e.code(), Code::NotFound);
    // A 500 kB name (under the 1 MiB request limit) is NOT_FOUND with a short message (it
    // used to be echoed whole into the trailer; at 1 MB the client refused that trailer as
    // RESOURCE_EXHAUSTED).
    let huge = "n".repeat(500_000);
    let e = status(
        f.takeoff(takeoff(&huge, &lease, 0.5)).await,
        "a 500 kB name",
    );
    assert_eq!(e.code(), Code::NotFound);
    assert!(e.message().len() < 200, "{} bytes", e.message().len());
    // Bad numbers and durations are refused before the state is looked at.
    let mut far_yaw = go_to("cf3", &lease, vec3(0.0, 0.0, 0.5), 2.0);
    far_yaw.yaw = 1e300;
    let e = status(f.go_to(far_yaw).await, "yaw 1e300");
    assert_eq!(e.code(), Code::InvalidArgument);
    assert!(e.message().contains("yaw"), "{}", e.message());
    let mut bad_nanos = go_to("cf3", &lease, vec3(0.0, 0.0, 0.5), 2.0);
    bad_nanos.duration = Some(prost_types::Duration {
        seconds: 1,
        nanos: 2_000_000_000,
    });
    let e = status(f.go_to(bad_nanos).await, "nanos 2e9");
    assert_eq!(e.code(), Code::InvalidArgument);
    assert!(e.message().contains("nanos"), "{}", e.message());
    // The ttl is checked before who holds cf3.
    let mut l = pb::lease_client::LeaseClient::new(s.authed().await);
    let e = status(
        l.acquire_lease(pb::AcquireLeaseRequest {
            target: Some(target(&["cf3"])),
            holder: "bad ttl".to_owned(),
            ttl: Some(prost_types::Duration {
                seconds: 1,
                nanos: 2_000_000_000,
            }),
            ..Default::default()
        })
        .await,
        "ttl nanos 2e9",
    );
    assert_eq!(e.code(), Code::InvalidArgument);
    let e = status(f.takeoff(takeoff("cf3", "", 0.5)).await, "no lease");
    assert_eq!(e.code(), Code::PermissionDenied);
    // The group holds cf3 and cf4; the lease covers only cf3: nothing moves.
    let mut group_takeoff = takeoff("cf3", &lease, 0.5);
    group_takeoff.target = Some(group("east"));
    let e = status(f.takeoff(group_takeoff).await, "lease short of the group");
    assert_eq!(e.code(), Code::PermissionDenied);
    assert!(e.message().contains("cf4"), "{}", e.message());
    let mut hlc = takeoff("cf3", &lease, 0.5);
    hlc.routine = pb::FlightRoutine::HighLevel as i32;
    let e = status(f.takeoff(hlc).await, "HLC on thesis firmware");
    assert_eq!(e.code(), Code::FailedPrecondition);
    let mut slow = takeoff("cf3", &lease, 0.5);
    slow.duration = secs(45.0);
    assert_eq!(
        code(f.takeoff(slow).await, "duration"),
        Code::InvalidArgument
    );
    assert_eq!(
        s.daemon().session("cf3").unwrap().state(),
        SessionState::Ready
    );

    let land = pb::LandRequest {
        target: Some(target(&["cf3"])),
        lease_id: lease.clone(),
        ..Default::default()
    };
    let e = status(f.land(land).await, "landing a grounded CF");
    assert_eq!(e.code(), Code::FailedPrecondition);
    let e = status(
        f.go_to(go_to("cf3", &lease, vec3(0.0, 0.0, 1.0), 2.0))
            .await,
        "go-to on the ground",
    );
    assert_eq!(e.code(), Code::FailedPrecondition);
    let r = f
        .stream_setpoints(tokio_stream::iter(vec![position_setpoint(
            "cf3",
            &lease,
            vec3(0.0, 0.0, 1.0),
        )]))
        .await;
    assert_eq!(code(r, "setpoint on the ground"), Code::FailedPrecondition);
    let r = f
        .stream_setpoints(tokio_stream::iter(vec![position_setpoint(
            "cf3",
            "",
            vec3(0.0, 0.0, 1.0),
        )]))
        .await;
    assert_eq!(code(r, "setpoint without lease"), Code::PermissionDenied);
    let empty = pb::EmergencyStopRequest::default();
    assert_eq!(
        code(f.emergency_stop(empty).await, "estop without target"),
        Code::InvalidArgument
    );
    let nobody = pb::EmergencyStopRequest {
        target: Some(target(&["nobody"])),
        reason: String::new(),
    };
    assert_eq!(
        code(f.emergency_stop(nobody).await, "estop unknown"),
        Code::NotFound
    );

    // The local frame on and off, with an explicit origin and without.
    for (enabled, origin) in [
        (true, None),
        (true, Some(vec3(0.5, 0.5, 0.0))),
        (false, None),
    ] {
        let r = f
            .set_local_frame(pb::SetLocalFrameRequest {
                target: Some(target(&["cf3"])),
                lease_id: lease.clone(),
                enabled,
                origin,
            })
            .await
            .unwrap();
        assert_eq!(r.into_inner().names, vec!["cf3".to_owned()]);
        // The session publishes its status right after it answers.
        let h = s.daemon().session("cf3").unwrap();
        let mut st = h.status();
        tokio::time::timeout(
            Duration::from_secs(1),
            st.wait_for(|st| st.local_origin.is_some() == enabled),
        )
        .await
        .expect("the local origin follows")
        .expect("session running");
    }
    let nan_origin = pb::SetLocalFrameRequest {
        target: Some(target(&["cf3"])),
        lease_id: lease.clone(),
        enabled: true,
        origin: Some(vec3(f64::NAN, 0.0, 0.0)),
    };
    assert_eq!(
        code(f.set_local_frame(nan_origin).await, "NaN origin"),
        Code::InvalidArgument
    );

    // Arming a grounded Crazyflie needs the lease, like every call that moves it.
    let r = f
        .arm(pb::ArmRequest {
            target: Some(target(&["cf3"])),
            lease_id: String::new(),
            armed: true,
        })
        .await;
    assert_eq!(code(r, "arm without a lease"), Code::PermissionDenied);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn controller_gains_and_switching() {
    let _serial = serial().await;
    let s = server();
    let mut c: Controller = pb::controller_client::ControllerClient::new(s.authed().await);
    let lease = s.lease(&["cf2"], "controller test").await;
    // Every accepted change goes on the recording.
    s.daemon().recording().start(None).await.unwrap();
    let get = |c: &mut Controller| {
        let mut c = c.clone();
        async move {
            c.get_controller(pb::GetControllerRequest {
                cf: "cf2".to_owned(),
            })
            .await
            .unwrap()
            .into_inner()
        }
    };
    let g = get(&mut c).await;
    assert_eq!(g.active, pb::ControllerType::Pid as i32);
    assert_eq!(
        g.thrust_controller_enabled,
        Some(false),
        "startup turns it off"
    );

    let z_gains = pb::SetPidGainsRequest {
        target: Some(target(&["cf2"])),
        lease_id: lease.clone(),
        gains: vec![pb::PidGains {
            r#loop: pb::PidLoop::Z as i32,
            kp: 2.0,
            ki: 0.5,
            kd: 0.0,
            i_limit: 1.0,
        }],
        preload: false,
    };
    let r = c.set_pid_gains(z_gains.clone()).await.unwrap();
    assert_eq!(r.into_inner().names, vec!["cf2".to_owned()]);
    let mut nan = z_gains.clone();
    nan.gains[0].kd = f64::NAN;
    assert_eq!(
        code(c.set_pid_gains(nan).await, "NaN gain"),
        Code::InvalidArgument
    );
    let mut unleased = z_gains.clone();
    unleased.lease_id = String::new();
    assert_eq!(
        code(c.set_pid_gains(unleased).await, "no lease"),
        Code::PermissionDenied
    );
    let mut unknown = z_gains.clone();
    unknown.target = Some(target(&["cf7"]));
    assert_eq!(
        code(c.set_pid_gains(unknown).await, "unknown CF"),
        Code::NotFound
    );

    // The thesis SGSF matrix, loaded before the switch, then the switch.
    let k = radiod::config::defaults::sgsf_thesis();
    let matrix: Vec<f64> = k
        .k_s
        .iter()
        .zip(&k.k_i)
        .flat_map(|(s, i)| s.iter().chain(i).copied())
        .collect();
    let sgsf = pb::SetSgsfGainsRequest {
        target: Some(target(&["cf2"])),
        lease_id: lease.clone(),
        matrix: Some(pb::SgsfMatrix { k: matrix.clone() }),
        preload: false,
    };
    assert_eq!(
        code(c.set_sgsf_gains(sgsf.clone()).await, "SGSF while PID"),
        Code::FailedPrecondition
    );
    let mut short = sgsf.clone();
    short.preload = true;
    short.matrix = Some(pb::SgsfMatrix {
        k: matrix[..95].to_vec(),
    });
    assert_eq!(
        code(c.set_sgsf_gains(short).await, "95 values"),
        Code::InvalidArgument
    );
    let mut preload = sgsf.clone();
    preload.preload = true;
    c.set_sgsf_gains(preload).await.unwrap();
    let select = |t: pb::ControllerType| pb::SelectControllerRequest {
        target: Some(target(&["cf2"])),
        lease_id: lease.clone(),
        r#type: t as i32,
    };
    assert_eq!(
        code(
            c.select_controller(select(pb::ControllerType::Unspecified))
                .await,
            "unspecified controller"
        ),
        Code::InvalidArgument
    );
    c.select_controller(select(pb::ControllerType::Sgsf))
        .await
        .unwrap();
    assert_eq!(get(&mut c).await.active, pb::ControllerType::Sgsf as i32);
    c.set_sgsf_gains(sgsf).await.unwrap();

    // PID gains while SGSF is active are refused, unless preloaded.
    let e = status(c.set_pid_gains(z_gains.clone()).await, "PID while SGSF");
    assert_eq!(e.code(), Code::FailedPrecondition);
    assert!(e.message().contains("Sgsf"), "{}", e.message());
    let mut preload = z_gains;
    preload.preload = true;
    c.set_pid_gains(preload).await.unwrap();
    c.select_controller(select(pb::ControllerType::Pid))
        .await
        .unwrap();
    assert_eq!(get(&mut c).await.active, pb::ControllerType::Pid as i32);

    for enabled in [true, false] {
        c.set_thrust_controller(pb::SetThrustControllerRequest {
            target: Some(target(&["cf2"])),
            lease_id: lease.clone(),
            enabled,
        })
        .await
        .unwrap();
        assert_eq!(get(&mut c).await.thrust_controller_enabled, Some(enabled));
    }
    let unknown = pb::GetControllerRequest {
        cf: "cf8".to_owned(),
    };
    assert_eq!(
        code(c.get_controller(unknown).await, "unknown"),
        Code::NotFound
    );

    // Two PID writes, two SGSF writes, two switches and two thrust-controller changes.
    let info = s
        .daemon()
        .recording()
        .stop()
        .await
        .unwrap()
        .expect("a file");
    let bytes = std::fs::read(&info.path).unwrap();
    let changes = mcap::MessageStream::new(&bytes)
        .unwrap()
        .filter_map(Result::ok)
        .filter(|m| m.channel.topic == "/cf/cf2/controller")
        .count();
    assert_eq!(changes, 8, "controller changes recorded");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn computation_settings() {
    let _serial = serial().await;
    let s = server();
    let mut c: Computation = pb::computation_client::ComputationClient::new(s.authed().await);
    let lease = s.lease(&["cf4"], "computation test").await;
    let get = |c: &Computation| {
        let mut c = c.clone();
        async move {
            c.get_computation(pb::GetComputationRequest {
                cf: "cf4".to_owned(),
            })
            .await
            .unwrap()
            .into_inner()
        }
    };
    let g = get(&c).await;
    assert_eq!(g.r#type, pb::ComputationType::Localization as i32);
    assert!(g.enabled);
    let params = g.localization.expect("the startup wrote the parameters");
    assert_eq!(params.agent, 3, "cf4 is agent 3 in Config::sim");

    let rate = |hz: u32| pb::SetComputationRateRequest {
        target: Some(target(&["cf4"])),
        lease_id: lease.clone(),
        rate_hz: hz,
    };
    for bad in [0, 1001] {
        assert_eq!(
            code(c.set_computation_rate(rate(bad)).await, "rate"),
            Code::InvalidArgument
        );
    }
    c.set_computation_rate(rate(50)).await.unwrap();
    assert_eq!(get(&c).await.rate_hz, 50);
    c.set_computation_rate(rate(g.rate_hz)).await.unwrap();

    let set = |p: pb::LocalizationParams| pb::SetComputationParamsRequest {
        cf: "cf4".to_owned(),
        lease_id: lease.clone(),
        params: Some(pb::set_computation_params_request::Params::Localization(p)),
    };
    let e = status(
        c.set_computation_params(set(pb::LocalizationParams { agent: 0, ..params }))
            .await,
        "cf1's agent number",
    );
    assert_eq!(e.code(), Code::InvalidArgument);
    assert!(e.message().contains("cf1"), "{}", e.message());
    assert_eq!(
        code(
            c.set_computation_params(set(pb::LocalizationParams {
                step_h: f64::NAN,
                ..params
            }))
            .await,
            "NaN step"
        ),
        Code::InvalidArgument
    );
    let tuned = pb::LocalizationParams {
        k1: params.k1 * 2.0,
        ..params
    };
    c.set_computation_params(set(tuned)).await.unwrap();
    assert_eq!(get(&c).await.localization, Some(tuned));
    let mut unleased = set(params);
    unleased.lease_id = String::new();
    assert_eq!(
        code(c.set_computation_params(unleased).await, "no lease"),
        Code::PermissionDenied
    );
    c.set_computation_params(set(params)).await.unwrap();

    for enabled in [false, true] {
        c.set_computation_enabled(pb::SetComputationEnabledRequest {
            target: Some(target(&["cf4"])),
            lease_id: lease.clone(),
            enabled,
        })
        .await
        .unwrap();
        assert_eq!(get(&c).await.enabled, enabled);
    }
    let g = get(&c).await;
    encoding_settings(&mut c, &lease, g).await;

    let unknown = pb::StreamComputationRequest {
        target: Some(target(&["cf12"])),
        include_network: false,
    };
    assert_eq!(
        code(c.stream_computation(unknown).await, "unknown"),
        Code::NotFound
    );
}

/// The encoding part of `computation_settings` (cf4 under `lease`, `g` its state now): bad
/// requests are refused, and a switch to float16 shows in what the vehicle then sends.
async fn encoding_settings(c: &mut Computation, lease: &str, g: pb::GetComputationResponse) {
    assert_eq!(
        (g.encoding, g.scale_exp),
        (pb::StateEncoding::F32 as i32, 0),
        "the startup wrote the config's encoding"
    );
    let set =
        |encoding: pb::StateEncoding, scale_exp: Option<i32>| pb::SetComputationEncodingRequest {
            target: Some(target(&["cf4"])),
            lease_id: lease.to_owned(),
            encoding: encoding as i32,
            scale_exp,
        };
    for (bad, what) in [
        (set(pb::StateEncoding::Unspecified, None), "no encoding"),
        (
            set(pb::StateEncoding::F16, Some(-12)),
            "an exponent for f16",
        ),
        (set(pb::StateEncoding::I16, Some(9)), "an exponent above 8"),
        (
            set(pb::StateEncoding::I16, Some(-25)),
            "an exponent below -24",
        ),
    ] {
        assert_eq!(
            code(c.set_computation_encoding(bad).await, what),
            Code::InvalidArgument,
            "{what}"
        );
    }
    let mut unleased = set(pb::StateEncoding::F16, None);
    unleased.lease_id = String::new();
    assert_eq!(
        code(c.set_computation_encoding(unleased).await, "no lease"),
        Code::PermissionDenied
    );
    let now = |c: &mut Computation| {
        let mut c = c.clone();
        async move {
            let g = c
                .get_computation(pb::GetComputationRequest {
                    cf: "cf4".to_owned(),
                })
                .await
                .unwrap()
                .into_inner();
            (g.encoding, g.scale_exp)
        }
    };
    let r = c
        .set_computation_encoding(set(pb::StateEncoding::I16, None))
        .await
        .unwrap();
    assert_eq!(r.into_inner().names, ["cf4"]);
    assert_eq!(
        now(c).await,
        (pb::StateEncoding::I16 as i32, -12),
        "the default step"
    );

    // float32 values of the estimate are almost never exact in float16 (13 low mantissa bits
    // zero); float16 ones always are.
    let f16_exact = |v: f64| (v as f32).to_bits() & 0x1fff == 0;
    let sent = |c: &mut Computation| {
        let mut c = c.clone();
        async move {
            let mut s = c
                .stream_computation(pb::StreamComputationRequest {
                    target: Some(target(&["cf4"])),
                    include_network: false,
                })
                .await
                .unwrap()
                .into_inner();
            let mut values = Vec::new();
            while values.len() < 60 {
                let m = next(&mut s).await;
                if let (Some(pb::stream_computation_response::Data::Localization(l)), true) =
                    (m.data, m.src == "cf4")
                {
                    let e = l.estimate.unwrap();
                    values.extend([e.x, e.y, e.z]);
                }
            }
            values
        }
    };
    c.set_computation_encoding(set(pb::StateEncoding::F32, None))
        .await
        .unwrap();
    assert_eq!(now(c).await, (pb::StateEncoding::F32 as i32, 0));
    let before = sent(c).await;
    assert!(
        before.iter().any(|v| !f16_exact(*v)),
        "float32 traffic: {before:?}"
    );
    c.set_computation_encoding(set(pb::StateEncoding::F16, None))
        .await
        .unwrap();
    assert_eq!(now(c).await, (pb::StateEncoding::F16 as i32, 0));
    // The first packets may have left before the switch.
    let after = sent(c).await;
    assert!(
        after[30..].iter().all(|v| f16_exact(*v)),
        "float16 traffic: {after:?}"
    );
    c.set_computation_encoding(set(pb::StateEncoding::F32, None))
        .await
        .unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_slow_computation_reader_loses_the_oldest_while_the_fleet_flies_then_estop() {
    let _serial = serial().await;
    let s = server();
    let mut f = flight().await;
    let lease = s.lease(&["cf5"], "slow reader").await;
    fly(&mut f, "cf5", &lease, 0.5).await;

    let mut c: Computation = pb::computation_client::ComputationClient::new(s.authed().await);
    // Small HTTP/2 windows: what the slow reader does not read piles up in radiod's bounded
    // stream, not in the transport's buffers.
    let mut slow_client: Computation = pb::computation_client::ComputationClient::new(
        s.authed_tuned(|e| {
            e.initial_stream_window_size(Some(4096))
                .initial_connection_window_size(Some(65_535))
        })
        .await,
    );
    let mut slow = slow_client
        .stream_computation(pb::StreamComputationRequest::default())
        .await
        .unwrap()
        .into_inner();
    let mut fast = c
        .stream_computation(pb::StreamComputationRequest {
            target: Some(target(&["cf5"])),
            include_network: false,
        })
        .await
        .unwrap()
        .into_inner();
    // The fast reader keeps up meanwhile and loses nothing.
    let reader = tokio::spawn(async move {
        let mut n = 0u64;
        let mut dropped = 0;
        let until = tokio::time::Instant::now() + Duration::from_secs(10);
        while tokio::time::Instant::now() < until {
            let Ok(Ok(Some(m))) =
                tokio::time::timeout(Duration::from_secs(2), fast.message()).await
            else {
                break;
            };
            assert_eq!(m.src, "cf5");
            dropped = m.dropped;
            n += 1;
        }
        (n, dropped)
    });
    tokio::time::sleep(Duration::from_secs(12)).await;
    // What the transport already held was stamped before the drops: read through it.
    let mut first = 0;
    for _ in 0..3000 {
        let m = next(&mut slow).await;
        assert!(matches!(
            m.data,
            Some(pb::stream_computation_response::Data::Localization(_))
        ));
        first = m.dropped;
        if first > 0 {
            break;
        }
    }
    assert!(
        first > 0,
        "a reader that slept 12 s has lost the oldest (dropped = 0 after 3000 messages)"
    );
    tokio::time::sleep(Duration::from_secs(10)).await;
    let mut later = first;
    for _ in 0..3000 {
        later = next(&mut slow).await.dropped;
        if later > first {
            break;
        }
    }
    assert!(later > first, "dropped grows: {later} > {first}");
    let (n, fast_dropped) = reader.await.unwrap();
    assert!(n > 100, "the fast reader got {n} messages");
    assert_eq!(fast_dropped, 0);
    // Meanwhile cf5 kept flying where it was told.
    assert_eq!(
        s.daemon().session("cf5").unwrap().state(),
        SessionState::Flying
    );
    let at = s.truth_world("cf5");
    assert!((at[2] - 0.5).abs() < 0.2, "cf5 still hovers: {at:?}");
    drop(slow);

    // The emergency stop needs no lease and is idempotent.
    let stop = pb::EmergencyStopRequest {
        target: Some(target(&["cf5"])),
        reason: "test".to_owned(),
    };
    let mut other = flight().await;
    let r = other
        .emergency_stop(stop.clone())
        .await
        .unwrap()
        .into_inner();
    assert_eq!(r.names, vec!["cf5".to_owned()]);
    assert!(r.unreachable.is_empty());
    s.wait_state("cf5", Duration::from_secs(2), |s| {
        s == SessionState::Emergency
    })
    .await;
    other.emergency_stop(stop).await.unwrap();
    tokio::time::sleep(Duration::from_secs(2)).await;
    assert!(s.truth_world("cf5")[2] < 0.1, "cf5 fell");
    let land = pb::LandRequest {
        target: Some(target(&["cf5"])),
        lease_id: lease,
        ..Default::default()
    };
    assert_eq!(
        code(f.land(land).await, "landing a stopped CF"),
        Code::FailedPrecondition
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_lost_link_is_unavailable() {
    let _serial = serial().await;
    // A server of its own: a Crazyflie that never answers (and the emergency stop radiod keeps
    // sending it) costs its radio air time the other tests' vehicles need.
    let s = &start(ServerOptions {
        cfs: 1,
        ..ServerOptions::default()
    })
    .await;
    // A Crazyflie on the simulated radio at an address no vehicle answers: it never connects.
    let mut cf = s.daemon().fleet().crazyflie_config("cf1").unwrap();
    cf.name = "ghost".to_owned();
    cf.uri = "radio://0/80/2M/E7E7E7E7AA".parse().unwrap();
    cf.radio = Some("sim0".to_owned());
    cf.agent = None;
    cf.computation = radiod::config::ComputationConfig::default();
    s.daemon().add_cf(cf).await.unwrap();
    s.wait_state("ghost", Duration::from_secs(10), |s| {
        s == SessionState::Lost
    })
    .await;
    let lease = s.lease(&["ghost"], "lost test").await;

    let mut f: Flight = pb::flight_client::FlightClient::new(s.authed().await);
    let e = status(f.takeoff(takeoff("ghost", &lease, 0.5)).await, "lost");
    assert_eq!(e.code(), Code::Unavailable);
    let mut c: Controller = pb::controller_client::ControllerClient::new(s.authed().await);
    let r = c
        .get_controller(pb::GetControllerRequest {
            cf: "ghost".to_owned(),
        })
        .await;
    assert_eq!(code(r, "controller of a lost CF"), Code::Unavailable);
    let mut k: Computation = pb::computation_client::ComputationClient::new(s.authed().await);
    let r = k
        .set_computation_rate(pb::SetComputationRateRequest {
            target: Some(target(&["ghost"])),
            lease_id: lease.clone(),
            rate_hz: 10,
        })
        .await;
    assert_eq!(code(r, "computation of a lost CF"), Code::Unavailable);
    // The emergency stop still answers OK and says the stop is pending.
    let r = f
        .emergency_stop(pb::EmergencyStopRequest {
            target: Some(target(&["ghost"])),
            reason: String::new(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(r.unreachable, vec!["ghost".to_owned()]);
    s.stop();
}
