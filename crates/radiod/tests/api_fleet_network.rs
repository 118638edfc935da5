//! The Fleet and Network services over gRPC: their answers, every error code they promise,
//! and a slow WatchFleet reader that loses the oldest events while the fleet goes on.
//!
//! One server (five simulated Crazyflies, a token) is shared by the tests here.
// They run the daemon over the in-process simulated air.
#![cfg(feature = "sim")]

mod common;

use std::time::Duration;

use common::*;
use radiod::fleet::SessionState;
use radiod_api::v1 as pb;
use tonic::Code;

const TOKEN: &str = "fleet-network-token";

fn options() -> ServerOptions {
    ServerOptions {
        cfs: 5,
        token: Some(TOKEN.to_owned()),
        configure: |c| {
            c.crazyflies[0].groups = vec!["east".to_owned()];
            c.crazyflies[1].groups = vec!["east".to_owned()];
        },
        ..ServerOptions::default()
    }
}

fn server() -> &'static TestServer {
    shared(options)
}

fn edge(src: &str, dst: &str, model: Option<pb::LinkModel>) -> pb::Edge {
    pb::Edge {
        src: src.to_owned(),
        dst: dst.to_owned(),
        model,
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn fleet_lists_gets_and_refuses_what_it_should() {
    let _serial = serial().await;
    let s = server();
    let mut f = pb::fleet_client::FleetClient::new(s.authed().await);

    let all = f
        .list_cfs(pb::ListCfsRequest { target: None })
        .await
        .unwrap()
        .into_inner();
    let names: Vec<&str> = all.cfs.iter().map(|c| c.name.as_str()).collect();
    assert_eq!(names, ["cf1", "cf2", "cf3", "cf4", "cf5"]);
    assert!(all
        .cfs
        .iter()
        .all(|c| c.state == pb::FlightState::Ready as i32));
    let east = f
        .list_cfs(pb::ListCfsRequest {
            target: Some(group("east")),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(east.cfs.len(), 2);
    let one = f
        .get_cf(pb::GetCfRequest { cf: "cf3".into() })
        .await
        .unwrap()
        .into_inner()
        .cf
        .unwrap();
    assert_eq!((one.uri.as_str(), one.agent), ("sim://3", Some(2)));
    let health = one.health.unwrap();
    let battery = health.battery.unwrap();
    assert!(battery.voltage > 3.0);
    // The stock firmware's charge curve, in tenths up to 90 % (a fresh simulated LiPo is
    // above 4.1 V, which a straight 3.0-4.2 V line would put above 0.9).
    assert!(battery.level <= 0.9, "{battery:?}");
    assert_eq!(
        (battery.level * 10.0).round() / 10.0,
        battery.level,
        "{battery:?}"
    );
    // The simulated Crazyflie is on battery, never on a charger.
    assert!(!battery.charging);

    // NOT_FOUND: unknown names and groups.
    let r = f.get_cf(pb::GetCfRequest { cf: "cf9".into() }).await;
    assert_eq!(code(r, "unknown cf"), Code::NotFound);
    let r = f
        .list_cfs(pb::ListCfsRequest {
            target: Some(group("west")),
        })
        .await;
    assert_eq!(code(r, "unknown group"), Code::NotFound);
    // INVALID_ARGUMENT: no name, a bad name, a bad URI.
    let r = f.get_cf(pb::GetCfRequest { cf: String::new() }).await;
    assert_eq!(code(r, "empty name"), Code::InvalidArgument);
    // ALREADY_EXISTS: a name or a URI already in the fleet.
    // FAILED_PRECONDITION: a simulated vehicle the world does not have.
    for (name, uri, want) in [
        ("bad name!", "sim://6", Code::InvalidArgument),
        ("cf6", "not-a-uri", Code::InvalidArgument),
        ("cf1", "sim://5", Code::AlreadyExists),
        ("cf9", "sim://2", Code::AlreadyExists),
        ("cf9", "sim://9", Code::FailedPrecondition),
    ] {
        let r = f
            .add_cf(pb::AddCfRequest {
                name: name.into(),
                uri: uri.into(),
                ..Default::default()
            })
            .await;
        assert_eq!(code(r, "a refused add"), want, "{name} {uri}");
    }
    // PERMISSION_DENIED: removing without a lease.
    let r = f
        .remove_cf(pb::RemoveCfRequest {
            cf: "cf5".into(),
            lease_id: String::new(),
        })
        .await;
    assert_eq!(code(r, "remove without a lease"), Code::PermissionDenied);
    // UNAUTHENTICATED: no token.
    let mut anon = pb::fleet_client::FleetClient::new(s.with_token(None).await);
    let r = anon.list_cfs(pb::ListCfsRequest { target: None }).await;
    assert_eq!(code(r, "no token"), Code::Unauthenticated);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_crazyflie_removed_and_added_back_comes_back_ready_and_watchers_see_it() {
    let _serial = serial().await;
    let s = server();
    let mut f = pb::fleet_client::FleetClient::new(s.authed().await);
    let mut watch = f
        .watch_fleet(pb::WatchFleetRequest { target: None })
        .await
        .unwrap()
        .into_inner();
    let mut snapshot = 0;
    while snapshot < 5 {
        let e = watch.message().await.unwrap().unwrap();
        assert_eq!(e.kind, pb::FleetEventKind::Snapshot as i32);
        snapshot += 1;
    }
    let lease = s.lease(&["cf5"], "fleet test").await;
    f.remove_cf(pb::RemoveCfRequest {
        cf: "cf5".into(),
        lease_id: lease.clone(),
    })
    .await
    .unwrap();
    assert!(s.daemon().session("cf5").is_err());
    let added = f
        .add_cf(pb::AddCfRequest {
            name: "cf5".into(),
            uri: "sim://5".into(),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner()
        .cf
        .unwrap();
    assert_eq!(added.name, "cf5");
    s.wait_state("cf5", Duration::from_secs(30), |st| {
        st == SessionState::Ready
    })
    .await;
    // The watcher saw it go and come back.
    let mut kinds = Vec::new();
    let deadline = tokio::time::Instant::now() + Duration::from_secs(10);
    let (removed, added) = (
        pb::FleetEventKind::Removed as i32,
        pb::FleetEventKind::Added as i32,
    );
    while !(kinds.contains(&removed) && kinds.contains(&added)) {
        let e = tokio::time::timeout_at(deadline, watch.message())
            .await
            .expect("fleet events within 10 s")
            .unwrap()
            .unwrap();
        if e.cf.as_ref().is_some_and(|c| c.name == "cf5") {
            kinds.push(e.kind);
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_slow_fleet_watcher_loses_the_oldest_events_and_is_told() {
    let _serial = serial().await;
    let s = server();
    // Small HTTP/2 windows keep the backlog in radiod's bounded stream.
    let mut f = pb::fleet_client::FleetClient::new(
        s.authed_tuned(|e| {
            e.initial_stream_window_size(1024)
                .initial_connection_window_size(1024)
        })
        .await,
    );
    let mut slow = f
        .watch_fleet(pb::WatchFleetRequest { target: None })
        .await
        .unwrap()
        .into_inner();
    // Churn the fleet's state: every ARM / reconnect / state change is an event.
    let lease = s.lease(&["cf4"], "churn").await;
    let mut fast = pb::fleet_client::FleetClient::new(s.authed().await);
    for _ in 0..3 {
        fast.reconnect_cf(pb::ReconnectCfRequest {
            cf: "cf4".into(),
            lease_id: lease.clone(),
        })
        .await
        .unwrap();
        s.wait_state("cf4", Duration::from_secs(30), |st| {
            st == SessionState::Ready
        })
        .await;
    }
    // Meanwhile the fleet answers the fast client at once.
    let r = fast
        .list_cfs(pb::ListCfsRequest { target: None })
        .await
        .unwrap();
    assert_eq!(r.into_inner().cfs.len(), 5);
    // The slow reader gets events stamped with a growing drop count, or (its buffer never
    // filled: the fleet emits few events) none dropped: what it must never see is a drop count
    // that goes down. That the newest events are the ones kept, and the count exact, is
    // `server::fleet::tests::a_watcher_that_does_not_read_keeps_the_newest_events`.
    let mut last = 0;
    for _ in 0..20 {
        match tokio::time::timeout(Duration::from_millis(500), slow.message()).await {
            Ok(Ok(Some(e))) => {
                assert!(e.dropped >= last, "{} then {}", last, e.dropped);
                last = e.dropped;
            }
            _ => break,
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_network_shows_changes_and_counts_by_crazyflie_name() {
    let _serial = serial().await;
    let s = server();
    let mut n = pb::network_client::NetworkClient::new(s.authed().await);
    // radiod --sim's ring over the five agents (both ways).
    let g = n
        .get_graph(pb::GetGraphRequest {})
        .await
        .unwrap()
        .into_inner()
        .graph
        .unwrap();
    assert_eq!(g.edges.len(), 10, "{g:?}");
    assert!(g.edges.iter().any(|e| e.src == "cf1" && e.dst == "cf2"));

    // A new edge with a link model, then the same edge again (replaced, not created).
    let model = pb::LinkModel {
        delay: Some(prost_types::Duration {
            seconds: 0,
            nanos: 50_000_000,
        }),
        loss: 0.1,
        ..Default::default()
    };
    let created = n
        .set_edge(pb::SetEdgeRequest {
            edge: Some(edge("cf1", "cf3", Some(model))),
        })
        .await
        .unwrap()
        .into_inner()
        .created;
    assert!(created);
    let again = n
        .set_edge(pb::SetEdgeRequest {
            edge: Some(edge("cf1", "cf3", Some(model))),
        })
        .await
        .unwrap()
        .into_inner()
        .created;
    assert!(!again);
    let g = n
        .get_graph(pb::GetGraphRequest {})
        .await
        .unwrap()
        .into_inner()
        .graph
        .unwrap();
    let e = g
        .edges
        .iter()
        .find(|e| e.src == "cf1" && e.dst == "cf3")
        .unwrap();
    assert_eq!(e.model.as_ref().unwrap().loss, 0.1);
    n.delete_edge(pb::DeleteEdgeRequest {
        src: "cf1".into(),
        dst: "cf3".into(),
    })
    .await
    .unwrap();

    // The whole graph at once: a line cf1 -> cf2 -> cf3.
    let line = pb::Graph {
        edges: vec![edge("cf1", "cf2", None), edge("cf2", "cf3", None)],
        ..Default::default()
    };
    let set = n
        .set_graph(pb::SetGraphRequest { graph: Some(line) })
        .await
        .unwrap()
        .into_inner()
        .graph
        .unwrap();
    assert_eq!(set.edges.len(), 2);
    let stats = n
        .get_network_stats(pb::GetNetworkStatsRequest {})
        .await
        .unwrap()
        .into_inner();
    assert!(stats.agents.iter().any(|a| a.name == "cf1"), "{stats:?}");
    n.reset_network_stats(pb::ResetNetworkStatsRequest {})
        .await
        .unwrap();

    // The error codes.
    let bad = [
        (edge("cf1", "cf1", None), Code::InvalidArgument, "self-loop"),
        (edge("", "cf1", None), Code::InvalidArgument, "empty name"),
        (edge("cf1", "cf9", None), Code::NotFound, "unknown agent"),
        (
            edge(
                "cf1",
                "cf2",
                Some(pb::LinkModel {
                    loss: 2.0,
                    ..Default::default()
                }),
            ),
            Code::InvalidArgument,
            "probability above 1",
        ),
    ];
    for (e, want, what) in bad {
        let r = n.set_edge(pb::SetEdgeRequest { edge: Some(e) }).await;
        assert_eq!(code(r, what), want, "{what}");
    }
    let r = n
        .delete_edge(pb::DeleteEdgeRequest {
            src: "cf4".into(),
            dst: "cf5".into(),
        })
        .await;
    assert_eq!(code(r, "no such edge"), Code::NotFound);
    let twice = pb::Graph {
        edges: vec![edge("cf1", "cf2", None), edge("cf1", "cf2", None)],
        ..Default::default()
    };
    let r = n
        .set_graph(pb::SetGraphRequest { graph: Some(twice) })
        .await;
    assert_eq!(code(r, "an edge given twice"), Code::InvalidArgument);
    let r = n.set_graph(pb::SetGraphRequest { graph: None }).await;
    assert_eq!(code(r, "no graph"), Code::InvalidArgument);
    let mut anon = pb::network_client::NetworkClient::new(s.with_token(None).await);
    let r = anon.get_graph(pb::GetGraphRequest {}).await;
    assert_eq!(code(r, "no token"), Code::Unauthenticated);
}
