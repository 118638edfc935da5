//! Commands and leases across federated hosts (docs/federation.md, "Commands and leases across
//! hosts"), between three real `radiod --sim` processes on loopback, one Crazyflie each (a:
//! cf1, b: cf2, c: cf3): a lease and a takeoff sent to a for c's cf3 fly it on c, and its
//! state is seen on a (ListCfs, and a WatchFleet naming cf3) and c; a second client's lease on b is refused by c; a bad lease is
//! refused, naming c; land, renew and release go through a; when b, which forwarded a lease's
//! KeepAlive heartbeats, is killed, c's own expiry ends the lease and lands cf3; when c is killed, a answers
//! its vehicle's commands UNAVAILABLE within the bound. On the way: a parameter written and
//! read through a under c's lease (refused without it), a write naming two hosts' vehicles
//! split (c's part done and a's refused under c's lease alone, both done with a lease per
//! host), a lease naming both refused on a, a setpoint stream opened on a flying cf3 on c (a
//! second client's, on b, refused by c's lease; the first client gone mid-stream, c holds cf3),
//! and the lease listed lab-wide on a and b as c's (and, once b and c are gone, a's list names
//! them unreachable); a console stream opened on a for cf3 brings c's lines and ends
//! UNAVAILABLE, naming c, when c is killed. a and c publish one mocap room
//! (`--sim-mocap-room main`), the one-publisher alarm; b's is its own (`sim-b`), with none.
#![cfg(all(feature = "sim", feature = "federation"))]

#[path = "common/fed.rs"]
mod fed;

use std::time::{Duration, Instant};

use fed::*;
use radiod_api::v1 as pb;
use tonic::transport::Channel;

type Leases = pb::lease_client::LeaseClient<Channel>;
type Flights = pb::flight_client::FlightClient<Channel>;

/// `name`'s state in `cfs`.
fn state_of(cfs: &[pb::Cf], name: &str) -> Option<pb::FlightState> {
    cfs.iter().find(|c| c.name == name).map(|c| c.state())
}

fn secs(s: i64) -> Option<prost_types::Duration> {
    Some(prost_types::Duration {
        seconds: s,
        nanos: 0,
    })
}

async fn acquire(l: &mut Leases, holder: &str, ttl_s: i64) -> Result<pb::LeaseInfo, tonic::Status> {
    acquire_lease(l, &["cf3"], holder, ttl_s).await
}

/// Waits until `name` is in one of `want` on every host of `hosts`; panics after `within` with
/// the states last seen and the logs.
async fn until_state(hosts: &[&Host], name: &str, want: &[pb::FlightState], within: Duration) {
    let t0 = Instant::now();
    let mut clients = Vec::new();
    for h in hosts {
        clients.push(h.fleet().await);
    }
    loop {
        let mut seen = Vec::new();
        for (h, c) in hosts.iter().zip(clients.iter_mut()) {
            h.assert_running();
            seen.push((h.name, state_of(&list(c).await, name)));
        }
        if seen
            .iter()
            .all(|(_, s)| s.is_some_and(|s| want.contains(&s)))
        {
            return;
        }
        if t0.elapsed() > within {
            let logs: String = hosts
                .iter()
                .map(|h| format!("--- {}\n{}", h.name, h.log_text()))
                .collect();
            panic!("{name} not {want:?} within {within:?}: {seen:?}\n{logs}");
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

/// The rooms `h` publishes, with their counters and alarms.
async fn publishers(h: &Host) -> Vec<pb::MocapPublisher> {
    h.fleet()
        .await
        .list_cfs(pb::ListCfsRequest::default())
        .await
        .unwrap()
        .into_inner()
        .mocap_publishers
}

async fn takeoff(f: &mut Flights, lease_id: &str) -> Result<pb::TakeoffResponse, tonic::Status> {
    f.takeoff(pb::TakeoffRequest {
        target: names(&["cf3"]),
        lease_id: lease_id.into(),
        height: 0.5,
        ..Default::default()
    })
    .await
    .map(|r| r.into_inner())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn commands_for_another_hosts_vehicle_go_to_its_owner_under_the_owners_lease() {
    use pb::FlightState as S;
    let dir = tempfile::tempdir().unwrap();
    // a and c name one room for their simulated mocap; b's is its own (`sim-b`).
    let shared = ["--no-uwb", "--sim-mocap-room", "main"];
    let a = Host::start_with(dir.path(), "a", 1, 1, &[], &shared);
    let b = Host::start(dir.path(), "b", 2, 1, &[&a.zenoh]);
    let c = Host::start_with(dir.path(), "c", 3, 1, &[&a.zenoh, &b.zenoh], &shared);
    until(
        &[&a, &b, &c],
        Duration::from_secs(60),
        "cf1 and cf3 READY on every host",
        |_, cfs| {
            cfs.len() == 3
                && state_of(cfs, "cf1") == Some(S::Ready)
                && state_of(cfs, "cf3") == Some(S::Ready)
        },
    )
    .await;

    // Two hosts publishing room "main" are an alarm on a, with a's publisher counters; b's
    // simulated world is a room of its own and raises none (docs/federation.md, "One
    // publisher per room").
    let t0 = Instant::now();
    let publisher = loop {
        let p = publishers(&a).await;
        if p.first()
            .is_some_and(|p| p.conflict_hosts.len() == 2 && p.published > 0)
        {
            break p;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "{p:?}\n{}",
            a.log_text()
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    };
    assert_eq!(publisher.len(), 1, "{publisher:?}");
    assert_eq!(publisher[0].room, "main");
    assert_eq!(publisher[0].conflict_hosts, ["a", "c"]);
    assert!(
        plain(&a.log_text()).contains("room main's mocap is published by radiod hosts a, c"),
        "{}",
        a.log_text()
    );
    // b, whose room nobody else publishes, has no alarm of its own (it logs a and c's, as
    // every host that sees it does).
    let own = publishers(&b).await;
    assert_eq!(own.len(), 1, "{own:?}");
    assert_eq!(own[0].room, "sim-b");
    assert!(own[0].conflict_hosts.is_empty(), "{own:?}");
    for h in [&a, &b, &c] {
        let log = plain(&h.log_text());
        assert!(!log.contains("room sim-"), "{}: {log}", h.name);
    }

    // A lease for c's cf3 acquired on a is c's: a second client on b is refused by c.
    let mut lease_a = Leases::new(a.channel().await);
    let mut lease_b = Leases::new(b.channel().await);
    let lease = acquire(&mut lease_a, "alice via a", 60).await.unwrap();
    assert_eq!(lease.names, ["cf3"]);
    let e = acquire(&mut lease_b, "bob via b", 10).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::FailedPrecondition, "{e:?}");
    assert!(e.message().contains("radiod host \"c\""), "{e:?}");
    assert!(e.message().contains("alice via a"), "{e:?}");

    // A parameter written and read through a for cf3: c checks the lease and its vehicle
    // holds the value; without the lease c refuses, naming itself.
    let mut params_a = pb::params_client::ParamsClient::new(a.channel().await);
    let vtoff = |lease_id: &str| pb::SetParamRequest {
        cf: "cf3".into(),
        lease_id: lease_id.into(),
        assignment: Some(pb::ParamAssignment {
            name: "hlCommander.vtoff".into(),
            value: Some(pb::ParamValue {
                kind: Some(pb::param_value::Kind::Real(0.7)),
            }),
        }),
    };
    let e = params_a.set_param(vtoff("")).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::PermissionDenied, "{e:?}");
    assert!(e.message().contains("radiod host \"c\""), "{e:?}");
    let echoed = params_a
        .set_param(vtoff(&lease.lease_id))
        .await
        .unwrap()
        .into_inner()
        .value;
    let got = params_a
        .get_param(pb::GetParamRequest {
            cf: "cf3".into(),
            name: "hlCommander.vtoff".into(),
        })
        .await
        .unwrap()
        .into_inner()
        .value;
    let written = Some(pb::ParamValue {
        kind: Some(pb::param_value::Kind::Real(f64::from(0.7f32))),
    });
    assert_eq!((echoed, got), (written, written));

    // A write naming vehicles of two hosts is split, one part per host. Under c's lease
    // only, c's part is done and a's refused: the error says which (docs/federation.md,
    // "Several hosts' vehicles in one request").
    let write = |lease_id: &str, value: f64| pb::SetParamsRequest {
        target: names(&["cf1", "cf3"]),
        lease_id: lease_id.into(),
        assignments: vec![pb::ParamAssignment {
            name: "hlCommander.vtoff".into(),
            value: Some(pb::ParamValue {
                kind: Some(pb::param_value::Kind::Real(value)),
            }),
        }],
    };
    let e = params_a
        .set_params(write(&lease.lease_id, 0.6))
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::PermissionDenied, "{e:?}");
    assert!(
        e.message()
            .contains("done for cf3 (radiod host \"c\"); failed for cf1 (this host)"),
        "{e:?}"
    );
    // With a lease per host, comma-separated, both parts are done.
    let mine = acquire_lease(&mut lease_a, &["cf1"], "alice via a", 60)
        .await
        .unwrap();
    let both = format!("{},{}", mine.lease_id, lease.lease_id);
    let r = params_a
        .set_params(write(&both, 0.65))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(r.names, ["cf1", "cf3"]);
    for cf in ["cf1", "cf3"] {
        let got = params_a
            .get_param(pb::GetParamRequest {
                cf: cf.into(),
                name: "hlCommander.vtoff".into(),
            })
            .await
            .unwrap()
            .into_inner()
            .value;
        let want = pb::ParamValue {
            kind: Some(pb::param_value::Kind::Real(f64::from(0.65f32))),
        };
        assert_eq!(got, Some(want), "{cf}");
    }
    lease_a
        .release_lease(pb::ReleaseLeaseRequest {
            lease_id: mine.lease_id.clone(),
            ..Default::default()
        })
        .await
        .unwrap();
    // A lease naming two hosts' vehicles is still refused, saying how to hold both.
    let e = lease_a
        .acquire_lease(pb::AcquireLeaseRequest {
            target: names(&["cf1", "cf3"]),
            holder: "alice via a".into(),
            ttl: secs(60),
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::FailedPrecondition, "{e:?}");
    assert!(e.message().contains("c: cf3"), "{e:?}");

    // A bad lease is refused by c, naming it; the right one flies cf3.
    let mut flight_a = Flights::new(a.channel().await);
    let e = takeoff(&mut flight_a, "not-a-lease").await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::PermissionDenied, "{e:?}");
    assert!(e.message().contains("radiod host \"c\""), "{e:?}");
    // A watch on a naming cf3 follows it there (what `crazyctl takeoff --wait` reads).
    let mut watch = a
        .fleet()
        .await
        .watch_fleet(pb::WatchFleetRequest {
            target: names(&["cf3"]),
        })
        .await
        .unwrap()
        .into_inner();
    let r = takeoff(&mut flight_a, &lease.lease_id).await.unwrap();
    assert_eq!(r.names, ["cf3"]);
    until_state(&[&a, &c], "cf3", &[S::Flying], Duration::from_secs(60)).await;
    let watched = tokio::time::timeout(Duration::from_secs(10), async {
        let mut seen = Vec::new();
        while let Some(ev) = watch.message().await.unwrap() {
            let cf = ev.cf.clone().unwrap_or_default();
            seen.push((ev.kind(), cf.name.clone(), cf.state()));
            if cf.state() == S::Flying {
                break;
            }
        }
        seen
    })
    .await
    .expect("the watch on a saw cf3 FLYING");
    assert_eq!(
        watched.first().map(|e| (e.0, e.1.as_str())),
        Some((pb::FleetEventKind::Snapshot, "cf3")),
        "{watched:?}"
    );

    // A setpoint stream opened on a for c's cf3 is flown on c: cf3's pose there follows it.
    // A second client, on b, without c's lease, is refused by c as on one host; when the
    // first client goes mid-stream, c holds cf3 where it was sent, as a broken local stream.
    let mut state_c = pb::telemetry_client::TelemetryClient::new(c.channel().await)
        .stream_state(pb::StreamStateRequest {
            target: names(&["cf3"]),
            rate_hz: 20,
        })
        .await
        .unwrap()
        .into_inner();
    let position = |r: pb::StreamStateResponse| {
        r.states
            .into_iter()
            .find(|s| s.cf == "cf3")
            .and_then(|s| s.pose)
            .and_then(|p| p.position)
            .unwrap()
    };
    let start = position(state_c.message().await.unwrap().unwrap());
    let goal = pb::Vector3 {
        x: start.x + 0.3,
        ..start
    };
    let to = |p: pb::Vector3, lease_id: &str| pb::StreamSetpointsRequest {
        cf: "cf3".into(),
        lease_id: lease_id.into(),
        setpoint: Some(pb::Setpoint {
            kind: Some(pb::setpoint::Kind::Position(pb::PositionSetpoint {
                position: Some(p),
                yaw: 0.0,
            })),
        }),
    };
    let e = Flights::new(b.channel().await)
        .stream_setpoints(tokio_stream::iter([to(goal, "")]))
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::PermissionDenied, "{e:?}");
    assert!(e.message().contains("radiod host \"c\""), "{e:?}");
    let (sp_tx, sp_rx) = tokio::sync::mpsc::channel(8);
    let streamer = {
        let ch = a.channel().await;
        tokio::spawn(async move {
            Flights::new(ch)
                .stream_setpoints(tokio_stream::wrappers::ReceiverStream::new(sp_rx))
                .await
        })
    };
    let t0 = Instant::now();
    let mut seen = Vec::new();
    loop {
        if sp_tx.send(to(goal, &lease.lease_id)).await.is_err() {
            panic!(
                "the stream on a ended: {:?}\n--- a\n{}\n--- c\n{}",
                streamer.await,
                a.log_text(),
                c.log_text()
            );
        }
        let p = position(state_c.message().await.unwrap().unwrap());
        seen.push(p.x);
        if (p.x - goal.x).abs() < 0.05 && (p.y - goal.y).abs() < 0.05 {
            break;
        }
        assert!(
            !streamer.is_finished() && t0.elapsed() < Duration::from_secs(20),
            "cf3 did not follow the stream to {goal:?}: x {seen:?}\n{:?}\n--- a\n{}\n--- c\n{}",
            streamer.is_finished(),
            a.log_text(),
            c.log_text()
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    eprintln!(
        "cf3 followed the stream forwarded from a in {:?}",
        t0.elapsed()
    );
    // The client goes mid-stream (its call dropped; tonic's client ends the request body, so
    // a sees what a local stream would, and c ends the stream as a local one's end).
    streamer.abort();
    let t0 = Instant::now();
    while !plain(&c.log_text()).contains("a forwarded setpoint stream ended") {
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "c did not end the stream\n--- a\n{}\n--- c\n{}",
            a.log_text(),
            c.log_text()
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    drop(sp_tx);
    // Held where it was sent: still FLYING, still there a second later.
    tokio::time::sleep(Duration::from_secs(1)).await;
    // Read on a fresh stream: the first one's buffer still holds the states of the second
    // gone, from before the hold settled.
    drop(state_c);
    let held = position(
        pb::telemetry_client::TelemetryClient::new(c.channel().await)
            .stream_state(pb::StreamStateRequest {
                target: names(&["cf3"]),
                rate_hz: 20,
            })
            .await
            .unwrap()
            .into_inner()
            .message()
            .await
            .unwrap()
            .unwrap(),
    );
    assert!(
        (held.x - goal.x).abs() < 0.1 && (held.z - goal.z).abs() < 0.1,
        "{held:?} vs {goal:?}"
    );
    until_state(&[&c], "cf3", &[S::Flying], Duration::from_secs(5)).await;

    // Renew and land through a; a's own lease table never held it.
    lease_a
        .renew_lease(pb::RenewLeaseRequest {
            lease_id: lease.lease_id.clone(),
        })
        .await
        .unwrap();
    // Listed lab-wide, on a and on b, as c's (a's own table never held it).
    for l in [&mut lease_a, &mut lease_b] {
        let r = l
            .list_leases(pb::ListLeasesRequest {})
            .await
            .unwrap()
            .into_inner();
        let got: Vec<_> = r
            .leases
            .iter()
            .map(|l| {
                (
                    l.host.as_str(),
                    l.names.clone(),
                    l.holder.as_str(),
                    l.lease_id.as_str(),
                )
            })
            .collect();
        assert_eq!(
            got,
            [("c", vec!["cf3".to_owned()], "alice via a", "")],
            "{r:?}"
        );
        assert!(r.unreachable_hosts.is_empty(), "{r:?}");
    }
    flight_a
        .land(pb::LandRequest {
            target: names(&["cf3"]),
            lease_id: lease.lease_id.clone(),
            ..Default::default()
        })
        .await
        .unwrap();
    until_state(&[&a, &c], "cf3", &[S::Landed], Duration::from_secs(60)).await;
    let ended = lease_a
        .release_lease(pb::ReleaseLeaseRequest {
            lease_id: lease.lease_id.clone(),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner()
        .lease
        .unwrap();
    assert_eq!(ended.end_reason(), pb::LeaseEndReason::Released);

    // b leases cf3 (1 s TTL, land at the end), keeps it alive with a KeepAlive stream (each
    // heartbeat a renewal forwarded to c), flies it, and is killed: c's expiry ends the lease
    // and lands cf3.
    let lease = acquire(&mut lease_b, "bob via b", 1).await.unwrap();
    let beat = pb::KeepAliveRequest {
        lease_id: lease.lease_id.clone(),
    };
    let (hb, rx) = tokio::sync::mpsc::channel(4);
    hb.send(beat.clone()).await.unwrap();
    let mut kept = lease_b
        .keep_alive(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await
        .unwrap()
        .into_inner();
    let first = kept.message().await.unwrap().unwrap();
    assert!(!first.ended, "{first:?}");
    let beats = tokio::spawn(async move {
        loop {
            tokio::time::sleep(Duration::from_millis(250)).await;
            if hb.send(beat.clone()).await.is_err() {
                break;
            }
        }
    });
    let mut flight_b = Flights::new(b.channel().await);
    takeoff(&mut flight_b, &lease.lease_id).await.unwrap();
    until_state(&[&c], "cf3", &[S::Flying], Duration::from_secs(60)).await;
    b.signal("-KILL");
    until(
        &[&c],
        Duration::from_secs(30),
        "cf3 landed by c when b's lease expired",
        |_, cfs| {
            matches!(state_of(cfs, "cf3"), Some(S::Landing | S::Landed))
                && cfs.iter().all(|x| x.lease_holder.is_empty())
        },
    )
    .await;
    beats.abort();
    assert!(
        c.log_text().contains("served a forwarded command"),
        "{}",
        c.log_text()
    );

    // A console stream opened on a for c's cf3 is served by c: its boot banner arrives as
    // backlog; when c is killed the stream ends UNAVAILABLE, naming c.
    let mut console_a = pb::console_client::ConsoleClient::new(a.channel().await)
        .stream_console(pb::StreamConsoleRequest {
            target: names(&["cf3"]),
            backlog_lines: 5,
        })
        .await
        .unwrap()
        .into_inner();
    let line = tokio::time::timeout(Duration::from_secs(10), console_a.message())
        .await
        .expect("a line of cf3's console through a")
        .unwrap()
        .unwrap();
    assert_eq!((line.cf.as_str(), line.backlog), ("cf3", true), "{line:?}");

    // c is killed: a answers for cf3 UNAVAILABLE, naming c, within the bound.
    c.signal("-KILL");
    let ended = tokio::time::timeout(Duration::from_secs(10), async {
        loop {
            match console_a.message().await {
                Ok(Some(_)) => continue,
                Ok(None) => panic!("the console stream ended OK when c was killed"),
                Err(e) => break e,
            }
        }
    })
    .await
    .expect("the console stream ended after c was killed");
    assert_eq!(ended.code(), tonic::Code::Unavailable, "{ended:?}");
    assert!(ended.message().contains("radiod host \"c\""), "{ended:?}");
    let t0 = Instant::now();
    let e = acquire(&mut lease_a, "alice via a", 10).await.unwrap_err();
    let took = t0.elapsed();
    assert_eq!(e.code(), tonic::Code::Unavailable, "{e:?}");
    assert!(e.message().contains("radiod host \"c\""), "{e:?}");
    eprintln!("a answered for the killed owner's vehicle after {took:?}");
    // The forwarded call's timeout (2 s) plus a wide margin for a loaded machine: never hangs.
    assert!(took < Duration::from_secs(10), "{took:?}");
    // a's lease list says whose leases it could not get: b's and c's.
    let r = lease_a
        .list_leases(pb::ListLeasesRequest {})
        .await
        .unwrap()
        .into_inner();
    assert_eq!(r.unreachable_hosts, ["b", "c"], "{r:?}");
    assert!(r.leases.is_empty(), "{r:?}");
}

/// A radiod that refuses its flags (here `--no-uwb` twice) fails the wait for it with its exit
/// status and log as soon as it has exited, not with `Host::fleet`'s "did not serve within 60
/// s" a minute later.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[should_panic(expected = "x exited (exit status: ")]
async fn a_host_that_refuses_its_flags_fails_the_wait_for_it_with_its_exit_status() {
    let dir = tempfile::tempdir().unwrap();
    let h = Host::start_with(dir.path(), "x", 1, 1, &[], &["--no-uwb", "--no-uwb"]);
    h.fleet().await;
}

/// The cost of forwarding, measured (docs/BENCHMARKS.md, "Across federated hosts"): N
/// `GetComputation` calls for c's cf3 sent to a (forwarded to c over Zenoh) against the same
/// call sent to c itself, one after the other in turn so that both see the same load; p50,
/// p99 and max of each. Not a test: `cargo test -p radiod --test federation_commands --
/// --ignored --nocapture measure_forwarded_command_latency` (`FEDCMD_N`, default 500).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[ignore = "a measurement: run by hand, on an idle machine"]
async fn measure_forwarded_command_latency() {
    let n: usize = std::env::var("FEDCMD_N")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(500);
    let dir = tempfile::tempdir().unwrap();
    let a = Host::start(dir.path(), "a", 1, 1, &[]);
    let c = Host::start(dir.path(), "c", 3, 1, &[&a.zenoh]);
    until(
        &[&a, &c],
        Duration::from_secs(60),
        "cf3 READY on a and c",
        |_, cfs| cfs.len() == 2 && state_of(cfs, "cf3") == Some(pb::FlightState::Ready),
    )
    .await;
    let mut via_a = pb::computation_client::ComputationClient::new(a.channel().await);
    let mut on_c = pb::computation_client::ComputationClient::new(c.channel().await);
    let ask = || pb::GetComputationRequest { cf: "cf3".into() };
    // Warm-up: connections, Zenoh routes, the service's first call.
    for _ in 0..20 {
        via_a.get_computation(ask()).await.unwrap();
        on_c.get_computation(ask()).await.unwrap();
    }
    let (mut forwarded, mut direct) = (Vec::with_capacity(n), Vec::with_capacity(n));
    for _ in 0..n {
        let t = Instant::now();
        let far = via_a.get_computation(ask()).await.unwrap().into_inner();
        forwarded.push(t.elapsed());
        let t = Instant::now();
        let near = on_c.get_computation(ask()).await.unwrap().into_inner();
        direct.push(t.elapsed());
        assert_eq!(far, near);
    }
    let stats = |v: &mut Vec<Duration>| {
        v.sort();
        let q = |p: f64| v[((v.len() - 1) as f64 * p).round() as usize].as_secs_f64() * 1e3;
        format!(
            "p50 {:.3} ms, p99 {:.3} ms, max {:.3} ms",
            q(0.5),
            q(0.99),
            q(1.0)
        )
    };
    println!("{n} GetComputation for c's cf3:");
    println!("  sent to a, forwarded to c: {}", stats(&mut forwarded));
    println!("  sent to c directly:        {}", stats(&mut direct));
}
