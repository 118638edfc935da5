//! Federation over Zenoh between real `radiod --sim` processes on loopback (docs/federation.md):
//! three hosts with disjoint names list each other's vehicles; a command naming two hosts'
//! vehicles is refused, one for another host's goes there; an emergency stop reaches the hosts that fly its targets; a
//! WatchFleet follows the other hosts' vehicles; a name two hosts claim is refused on both until one lets go; a host
//! that is killed, or goes silent, is marked unreachable on the others within the bound; a
//! silent host that wakes up rejoins.
//!
//! The processes run with `--federation-lease-ms 2000` so that the silent-host phase takes
//! about two seconds (a shorter lease risks a loaded test machine missing keep-alives of the
//! hosts that are not stopped); everything runs in one test so that the fleets start once.
#![cfg(all(feature = "sim", feature = "federation"))]

#[path = "common/fed.rs"]
mod fed;

use std::time::{Duration, Instant};

use fed::*;
use radiod_api::v1 as pb;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn three_hosts_share_one_fleet_view_and_notice_a_host_that_vanishes() {
    let dir = tempfile::tempdir().unwrap();
    let a = Host::start(dir.path(), "a", 1, 2, &[]);
    let b = Host::start(dir.path(), "b", 3, 2, &[&a.zenoh]);
    let c = Host::start(dir.path(), "c", 5, 2, &[&a.zenoh, &b.zenoh]);
    let all = [
        ("cf1", "a", true),
        ("cf2", "a", true),
        ("cf3", "b", true),
        ("cf4", "b", true),
        ("cf5", "c", true),
        ("cf6", "c", true),
    ];

    // Every host lists every vehicle, its own as local, the others' as remote and reachable.
    until(
        &[&a, &b, &c],
        Duration::from_secs(60),
        "all six on every host",
        |me, cfs| expect_fleet(cfs, me, &all),
    )
    .await;
    // The remote ones carry their host's published state (READY once connected).
    until(
        &[&a],
        Duration::from_secs(60),
        "states from b and c",
        |_, cfs| {
            cfs.iter()
                .filter(|c| c.federation.as_ref().is_some_and(|f| f.remote))
                .all(|c| {
                    c.state() == pb::FlightState::Ready
                        && c.federation
                            .as_ref()
                            .and_then(|f| f.state_age.as_ref())
                            .is_some()
                })
        },
    )
    .await;
    // A WatchFleet on a follows the other hosts' vehicles too, from its snapshot on.
    let events = std::sync::Arc::new(std::sync::Mutex::new(Vec::<pb::WatchFleetResponse>::new()));
    let mut watch = a
        .fleet()
        .await
        .watch_fleet(pb::WatchFleetRequest::default())
        .await
        .unwrap()
        .into_inner();
    let watcher = tokio::spawn({
        let events = events.clone();
        async move {
            while let Ok(Some(e)) = watch.message().await {
                events.lock().unwrap().push(e);
            }
        }
    });
    let seen = |kind: pb::FleetEventKind, test: &dyn Fn(&pb::Cf) -> bool| {
        events
            .lock()
            .unwrap()
            .iter()
            .any(|e| e.kind() == kind && e.cf.as_ref().is_some_and(test))
    };
    let t0 = Instant::now();
    while !(1..=6).all(|k| {
        seen(pb::FleetEventKind::Snapshot, &|c| {
            c.name == format!("cf{k}")
        })
    }) {
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "{:#?}",
            events.lock().unwrap()
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    assert!(seen(pb::FleetEventKind::Snapshot, &|c| c.name == "cf5"
        && c.federation
            .as_ref()
            .is_some_and(|f| f.remote && f.host == "c")));
    let mut fa = a.fleet().await;
    let got = fa
        .get_cf(pb::GetCfRequest { cf: "cf5".into() })
        .await
        .unwrap()
        .into_inner()
        .cf
        .unwrap();
    assert_eq!(got.federation.unwrap().host, "c");
    // A names-target lists remote ones too; a group selects local ones only.
    let named = fa
        .list_cfs(pb::ListCfsRequest {
            target: names(&["cf4", "cf1"]),
        })
        .await
        .unwrap()
        .into_inner()
        .cfs;
    assert_eq!(
        named.iter().map(|c| c.name.as_str()).collect::<Vec<_>>(),
        ["cf1", "cf4"]
    );

    // A lease or command naming two hosts' vehicles is refused, naming both; one for another
    // host's vehicle goes to it (tests/federation_commands.rs), whose refusal names it.
    let mut lease_a = pb::lease_client::LeaseClient::new(a.channel().await);
    let e = lease_a
        .acquire_lease(pb::AcquireLeaseRequest {
            target: names(&["cf1", "cf5"]),
            holder: "test".into(),
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::FailedPrecondition, "{e:?}");
    assert!(e.message().contains("c: cf5"), "{e:?}");
    let mut flight_a = pb::flight_client::FlightClient::new(a.channel().await);
    let e = flight_a
        .takeoff(pb::TakeoffRequest {
            target: names(&["cf3"]),
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::PermissionDenied, "{e:?}");
    assert!(e.message().contains("radiod host \"b\""), "{e:?}");

    // A fourth host claiming cf1 too: an alarm on a and on d, and neither leases it.
    let d = Host::start(dir.path(), "d", 1, 1, &[&a.zenoh]);
    let conflicted = |cfs: &[pb::Cf]| {
        cfs.iter().any(|c| {
            c.name == "cf1"
                && c.federation
                    .as_ref()
                    .is_some_and(|f| f.claimed_by == ["a", "d"])
                && c.health
                    .as_ref()
                    .is_some_and(|h| h.status() == pb::HealthStatus::Failed)
        })
    };
    until(
        &[&a, &d],
        Duration::from_secs(60),
        "cf1 claimed by a and d",
        |_, cfs| conflicted(cfs),
    )
    .await;
    let mut lease_d = pb::lease_client::LeaseClient::new(d.channel().await);
    for (host, lease) in [("a", &mut lease_a), ("d", &mut lease_d)] {
        let e = lease
            .acquire_lease(pb::AcquireLeaseRequest {
                target: names(&["cf1"]),
                holder: "test".into(),
                ..Default::default()
            })
            .await
            .unwrap_err();
        assert_eq!(e.code(), tonic::Code::FailedPrecondition, "{host}: {e:?}");
        assert!(
            e.message().contains("claimed by radiod hosts a, d"),
            "{host}: {e:?}"
        );
    }
    assert!(a.log_text().contains("cf1 is claimed by radiod hosts a, d"));
    drop(d);
    until(
        &[&a],
        Duration::from_secs(10),
        "the conflict cleared",
        |_, cfs| !conflicted(cfs),
    )
    .await;
    let lease = lease_a
        .acquire_lease(pb::AcquireLeaseRequest {
            target: names(&["cf1"]),
            holder: "test".into(),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner()
        .lease
        .unwrap();
    lease_a
        .release_lease(pb::ReleaseLeaseRequest {
            lease_id: lease.lease_id,
            ..Default::default()
        })
        .await
        .unwrap();

    // b goes silent (SIGSTOP: its sockets stay open, its keep-alives stop): after the lease,
    // a and c mark its vehicles unreachable.
    let mut silent = all;
    silent[2].2 = false;
    silent[3].2 = false;
    b.signal("-STOP");
    let took = until(
        &[&a, &c],
        LEASE + Duration::from_secs(5),
        "b silent",
        |me, cfs| expect_fleet(cfs, me, &silent),
    )
    .await;
    eprintln!("a silent host was marked unreachable after {took:?} (lease {LEASE:?})");
    // Awake again, it rejoins.
    b.signal("-CONT");
    until(
        &[&a, &b, &c],
        Duration::from_secs(30),
        "b back",
        |me, cfs| expect_fleet(cfs, me, &all),
    )
    .await;

    // b's stop outlasted its links' timeout: wait until every host's own vehicles are READY
    // again, so that the stops below are acknowledged (a stop for a vehicle whose link is down
    // is answered as unreachable, rightly).
    until(
        &[&a, &b, &c],
        Duration::from_secs(60),
        "every host's own vehicles ready",
        |_, cfs| {
            cfs.iter()
                .filter(|c| c.federation.as_ref().is_some_and(|f| !f.remote))
                .all(|c| c.state() == pb::FlightState::Ready)
        },
    )
    .await;
    // An emergency stop on a reaches the hosts that fly its targets: a stops cf1, b stops
    // cf3 and c stops cf6, each on its own radio; cf2, cf4 and cf5 stay as they were.
    let stop = |target: Option<pb::Target>| pb::EmergencyStopRequest {
        target,
        reason: "federation test".into(),
    };
    let stopped = flight_a
        .emergency_stop(stop(names(&["cf6", "cf3", "cf1"])))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(stopped.names, ["cf1", "cf3", "cf6"], "{stopped:?}");
    assert!(stopped.unreachable.is_empty(), "{stopped:?}");
    let emergency = |cfs: &[pb::Cf], want: &[&str]| {
        cfs.iter()
            .filter(|c| c.federation.as_ref().is_some_and(|f| !f.remote))
            .all(|c| (c.state() == pb::FlightState::Emergency) == want.contains(&c.name.as_str()))
    };
    until(
        &[&a, &b, &c],
        Duration::from_secs(10),
        "cf1, cf3 and cf6 stopped on their own hosts",
        |_, cfs| emergency(cfs, &["cf1", "cf3", "cf6"]),
    )
    .await;
    let t0 = Instant::now();
    while !seen(pb::FleetEventKind::Updated, &|c| {
        c.name == "cf6" && c.state() == pb::FlightState::Emergency
    }) {
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "{:#?}",
            events.lock().unwrap()
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let b_log = plain(&b.log_text());
    assert!(
        b_log
            .lines()
            .any(|l| l.contains("emergency stop") && l.contains("from=a")),
        "b's log names the asking host:\n{b_log}"
    );
    // A name no host flies is NOT_FOUND, and nothing is stopped for it.
    let e = flight_a
        .emergency_stop(stop(names(&["cf2", "cf9"])))
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::NotFound, "{e:?}");

    // kill -9 of c: a and b agree that cf5 and cf6 are unreachable, and keep them.
    let mut killed = all;
    killed[4].2 = false;
    killed[5].2 = false;
    c.kill();
    let took = until(
        &[&a, &b],
        LEASE + Duration::from_secs(5),
        "c killed",
        |me, cfs| expect_fleet(cfs, me, &killed),
    )
    .await;
    eprintln!("a killed host was marked unreachable after {took:?}");
    let t0 = Instant::now();
    while !seen(pb::FleetEventKind::Updated, &|c| {
        c.name == "cf5" && c.federation.as_ref().is_some_and(|f| !f.reachable)
    }) {
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "{:#?}",
            events.lock().unwrap()
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    watcher.abort();
    let gone = fa
        .get_cf(pb::GetCfRequest { cf: "cf6".into() })
        .await
        .unwrap()
        .into_inner()
        .cf
        .unwrap();
    let issues = gone.health.unwrap().issues;
    assert!(
        issues.iter().any(|i| i.contains("host c unreachable")),
        "{issues:?}"
    );
    // Stopping everything from b now: a and b stop theirs; c's are reported unreachable, not
    // stopped.
    let mut flight_b = pb::flight_client::FlightClient::new(b.channel().await);
    let everything = flight_b
        .emergency_stop(stop(Some(pb::Target {
            selector: Some(pb::target::Selector::All(true)),
        })))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        everything.names,
        ["cf1", "cf2", "cf3", "cf4"],
        "{everything:?}"
    );
    assert_eq!(everything.unreachable, ["cf5", "cf6"], "{everything:?}");
    until(
        &[&a, &b],
        Duration::from_secs(10),
        "all of a's and b's stopped",
        |_, cfs| emergency(cfs, &["cf1", "cf2", "cf3", "cf4"]),
    )
    .await;
    drop(c);
}

/// TLS between hosts (docs/federation.md, "TLS between hosts"), with a CA made at test time:
/// two hosts with certificates of the lab's CA federate over `tls/127.0.0.1` and list each
/// other's vehicles; a third whose certificate is another CA's (it has the lab's CA file, which
/// is no secret) is refused by the listening host's mutual TLS: nobody lists its vehicle nor it
/// theirs, the listening host logs the refused handshake, and the refused host warns that it
/// reached nobody.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn hosts_with_the_labs_certificates_federate_over_tls_and_another_cas_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let (lab, other) = (TestCa::new("lab"), TestCa::new("other"));
    let flags = |ca: &TestCa, stem: &str| {
        let mut f = ca.host_flags(dir.path(), stem, &lab);
        f.push("--no-uwb".to_owned());
        f
    };
    let (fa, fb, fx) = (flags(&lab, "a"), flags(&lab, "b"), flags(&other, "x"));
    let a = Host::start_with(dir.path(), "a", 1, 1, &[], &strs(&fa));
    assert!(a.zenoh.starts_with("tls/127.0.0.1:"), "{}", a.zenoh);
    let b = Host::start_with(dir.path(), "b", 2, 1, &[&a.zenoh], &strs(&fb));
    let both = [("cf1", "a", true), ("cf2", "b", true)];
    let t = until(
        &[&a, &b],
        Duration::from_secs(60),
        "cf1 and cf2 on both TLS hosts",
        |me, cfs| expect_fleet(cfs, me, &both),
    )
    .await;
    eprintln!("two TLS hosts listed each other's vehicles after {t:?}");
    assert!(plain(&a.log_text()).contains("federation: mutual TLS"));

    let x = Host::start_with(dir.path(), "x", 3, 1, &[&a.zenoh], &strs(&fx));
    let t0 = Instant::now();
    while !plain(&x.log_text()).contains("federation: connected to no other host") {
        x.assert_running();
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "x did not warn:\n{}\n--- a\n{}",
            x.log_text(),
            a.log_text()
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    // Zenoh's TLS link logs the refused handshake (at warn, under its own target).
    let a_log = plain(&a.log_text());
    assert!(
        a_log
            .lines()
            .any(|l| l.contains("WARN zenoh_link_tls") && l.contains("UnknownIssuer")),
        "{a_log}"
    );
    // By now x's connection has been refused at least once: the views are as before.
    until(
        &[&a, &b],
        Duration::from_secs(5),
        "x's cf3 on neither",
        |me, cfs| expect_fleet(cfs, me, &both),
    )
    .await;
    until(&[&x], Duration::from_secs(5), "x alone", |me, cfs| {
        expect_fleet(cfs, me, &[("cf3", "x", true)])
    })
    .await;
}

fn strs(v: &[String]) -> Vec<&str> {
    v.iter().map(String::as_str).collect()
}
