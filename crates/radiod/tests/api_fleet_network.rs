//! The Fleet and Network services over gRPC: their answers, every error code they promise,
//! and a slow WatchFleet reader that loses the oldest events while the fleet goes on.
//!
//! One server (five simulated Crazyflies, a token, the cflib gateway) is shared by the tests
//! here.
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
        gateway: true,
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
    let port = s.gateway_base.unwrap() + 4;
    let uri = format!("udp://127.0.0.1:{port}");
    let before = f
        .get_cf(pb::GetCfRequest { cf: "cf5".into() })
        .await
        .unwrap()
        .into_inner()
        .cf
        .unwrap();
    assert_eq!(before.gateway_uri, uri);
    let lease = s.lease(&["cf5"], "fleet test").await;
    f.remove_cf(pb::RemoveCfRequest {
        cf: "cf5".into(),
        lease_id: lease.clone(),
    })
    .await
    .unwrap();
    assert!(s.daemon().session("cf5").is_err());
    // Its gateway port went with it: nothing holds the port any more.
    drop(std::net::UdpSocket::bind(("127.0.0.1", port)).expect("the port is free"));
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
    // Back on the port it had, with counters from zero.
    assert_eq!(added.gateway_uri, uri);
    assert_eq!(added.gateway.unwrap().datagrams_in, 0);
    s.wait_state("cf5", Duration::from_secs(30), |st| {
        st == SessionState::Ready
    })
    .await;
    let client = tokio::net::UdpSocket::bind("127.0.0.1:0").await.unwrap();
    client.send_to(&[0xFF], ("127.0.0.1", port)).await.unwrap();
    let mut buf = [0u8; 64];
    let (n, _) = tokio::time::timeout(Duration::from_secs(2), client.recv_from(&mut buf))
        .await
        .expect("the re-added Crazyflie's port answers")
        .unwrap();
    assert_eq!(&buf[..n], &[0xF3]);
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

/// Issue 16: the cflib gateway's per-Crazyflie counters are in the Fleet service
/// (`Cf.gateway`), and move with what a client does: a ping, a packet for radiod's own port,
/// a write of a param radiod owns (answered with the vehicle's value, not written).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_gateways_counters_are_in_the_fleet_service() {
    let _serial = serial().await;
    let s = server();
    let mut f = pb::fleet_client::FleetClient::new(s.authed().await);
    let get = |f: &mut pb::fleet_client::FleetClient<Authed>| {
        let mut f = f.clone();
        async move {
            f.get_cf(pb::GetCfRequest { cf: "cf4".into() })
                .await
                .unwrap()
                .into_inner()
                .cf
                .unwrap()
        }
    };
    let cf = get(&mut f).await;
    let port = s.gateway_base.unwrap() + 3;
    assert_eq!(cf.gateway_uri, format!("udp://127.0.0.1:{port}"));
    let before = cf.gateway.expect("served, so counted");
    let report = s.daemon().session("cf4").unwrap().init_report().unwrap();
    let ctrl = report
        .param_toc
        .find("rfw.ctrlType")
        .expect("in the TOC")
        .id;
    let [lo, hi] = ctrl.to_le_bytes();
    let client = tokio::net::UdpSocket::bind("127.0.0.1:0").await.unwrap();
    let mut buf = [0u8; 64];
    let ask = |packet: Vec<u8>| {
        let client = &client;
        async move {
            client.send_to(&packet, ("127.0.0.1", port)).await.unwrap();
        }
    };
    // cflib's ping (port 15 ch 0): echoed, and the client is made.
    ask(vec![0xFC, 0x01]).await;
    // Port 12 is radiod's: refused, with a console notice.
    ask(vec![0xCD, 0, 0, 0, 0]).await;
    // rfw.ctrlType = 0: not written; the reply is the write's, with the vehicle's value.
    ask(vec![0x2E, lo, hi, 0]).await;
    let mut write_reply = None;
    let deadline = tokio::time::Instant::now() + Duration::from_secs(3);
    while write_reply.is_none() {
        let (n, _) = tokio::time::timeout_at(deadline, client.recv_from(&mut buf))
            .await
            .expect("the write is answered")
            .unwrap();
        let p = &buf[..n];
        if p.first().map(|h| h & 0xF3) == Some(0x22) && p.get(1..3) == Some(&[lo, hi][..]) {
            write_reply = Some(p.to_vec());
        }
    }
    let reply = write_reply.unwrap();
    assert_eq!(reply.len(), 4, "id and the u8 value: {reply:02x?}");
    let mut p = pb::params_client::ParamsClient::new(s.authed().await);
    let value = p
        .get_param(pb::GetParamRequest {
            cf: "cf4".into(),
            name: "rfw.ctrlType".into(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        value.value.and_then(|v| v.kind),
        Some(pb::param_value::Kind::Integer(i64::from(reply[3]))),
        "the reply carried the vehicle's value, unchanged: {reply:02x?}"
    );
    assert_ne!(reply[3], 0, "the controller radiod selected is still on");
    let after = get(&mut f).await.gateway.unwrap();
    assert_eq!(after.datagrams_in, before.datagrams_in + 3);
    assert_eq!(after.refused, before.refused + 1);
    assert_eq!(after.params_refused, before.params_refused + 1);
    assert!(after.sent >= before.sent + 3, "{before:?} {after:?}");
    // `clients` is sampled every 100 ms.
    tokio::time::sleep(Duration::from_millis(250)).await;
    assert_eq!(get(&mut f).await.gateway.unwrap().clients, 1);
}
