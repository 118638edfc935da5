//! Computation packets across federated hosts (docs/federation.md, "Computation across
//! hosts"): three `radiod --sim 2` processes on loopback with disjoint names and agents (a:
//! cf1–cf2, agents 0–1; b: cf3–cf4, agents 2–3; c: cf5–cf6, agents 4–5), their vehicles
//! standing on one 3 × 2 grid of 0.5 m (`--sim-offset`), each given the lab's agents
//! (`--federation-agents 0,…,5`), so that each builds the same ring 0–1–2–3–4–5–0, three of
//! whose six links (1–2, 3–4, 5–0) cross hosts. The chapter 8 localization runs on it with exact UWB ranges
//! and must converge as on one host (`tests/localization.rs`: every agent within 2 cm of the
//! target, staying there 2 s, in under 10 s after all are heard). Then host c is killed
//! (`kill -9`): a and b count the packets of their edges to c's agents as unreachable, and a
//! and b go on exchanging.
//!
//! It once passed in about half the runs: on a loaded machine the three processes wait for a
//! CPU most of the time, their radios drained less uplink than the vehicles' 100 Hz states and
//! 50 Hz state log needed, and the log took it first (docs/federation.md, "Why the three-host
//! ring stalled"); the hosts now run that log block at 10 Hz. `FEDNET_TRACE=1` prints the
//! estimates' errors every second, `FEDNET_PROBE=1` each vehicle's computation steps,
//! skipped sends and neighbours (its `comp.*` log, twice a second) and each link's downlink
//! rate, `FEDNET_SLACK_S=N` waits N s longer before failing, and `FEDNET_SOLO=1` runs the
//! same six agents on one host instead (the baseline).
//!
//! It prints each edge's delay p50/p99 as the receiving host measures it: local edges from
//! the sender's packet reaching radiod to the receiver's radio, cross-host edges from the
//! sending host's receipt to the owning host's radio (docs/BENCHMARKS.md).
#![cfg(all(feature = "sim", feature = "federation"))]

#[path = "common/fed.rs"]
mod fed;
#[path = "common/settle.rs"]
mod settle;

use std::collections::BTreeMap;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use fed::Host;
use radiod_api::v1 as pb;
use settle::Settle;

/// The UWB target, mocap world frame (z up), inside the grid the vehicles stand on (x 0 to
/// 1 m, y 0 to −0.5 m).
const TARGET: [f64; 3] = [0.6, -0.3, 0.0];
/// As on one host: converged within this long after every agent is heard.
const LIMIT: Duration = Duration::from_secs(10);

/// Extra time to wait, for exploring on a loaded machine (`FEDNET_SLACK_S`).
fn slack() -> Duration {
    Duration::from_secs(
        std::env::var("FEDNET_SLACK_S")
            .ok()
            .and_then(|s| s.parse().ok())
            .unwrap_or(0),
    )
}

/// The agent a stats name stands for: `cfK` is agent K−1 here, `agentN` is another host's.
fn agent_of(name: &str) -> u8 {
    if let Some(k) = name.strip_prefix("cf") {
        k.parse::<u8>().unwrap() - 1
    } else {
        name.strip_prefix("agent").unwrap().parse().unwrap()
    }
}

/// Which host's vehicle an agent is.
fn host_of(agent: u8) -> &'static str {
    match agent {
        0 | 1 => "a",
        2 | 3 => "b",
        _ => "c",
    }
}

/// The embedded config's 50 Hz `state` log block at 10 Hz: the uplink each vehicle needs is
/// then 100 states and 22 log packets a second instead of 162 packets, which three
/// CPU-starved processes on a loaded two-core machine drain (docs/federation.md, "Why the
/// three-host ring stalled"). The ring needs none of the block; `FEDNET_LOG50=1` keeps it
/// at 50 Hz, to see the stall.
fn state_log_at_10_hz(config: &str) -> String {
    if std::env::var_os("FEDNET_LOG50").is_some() {
        return config.to_owned();
    }
    let from = "name = \"state\"\nperiod_ms = 20\n";
    assert!(config.contains(from), "no 50 Hz state block in:\n{config}");
    config.replace(from, "name = \"state\"\nperiod_ms = 100\n")
}

async fn stats(h: &Host) -> BTreeMap<(u8, u8), pb::EdgeStats> {
    let mut n = pb::network_client::NetworkClient::new(h.channel().await);
    n.get_network_stats(pb::GetNetworkStatsRequest {})
        .await
        .unwrap()
        .into_inner()
        .edges
        .into_iter()
        .map(|e| ((agent_of(&e.src), agent_of(&e.dst)), e))
        .collect()
}

/// The edge from agent 1 (a's cf2) to agent 2 (b's cf3), as `h` counts it.
async fn edge_1_2(h: &Host) -> pb::EdgeStats {
    stats(h).await.remove(&(1, 2)).unwrap()
}

fn ms(d: Option<&prost_types::Duration>) -> f64 {
    d.map_or(f64::NAN, |d| {
        d.seconds as f64 * 1e3 + f64::from(d.nanos) / 1e6
    })
}

/// Follows every host's own agents' estimates (what each sends, as each host's
/// StreamComputation reports it) into `latest`.
async fn follow(h: &Host, latest: Arc<Mutex<BTreeMap<u8, [f64; 3]>>>) {
    let mut c = pb::computation_client::ComputationClient::new(h.channel().await);
    let mut stream = c
        .stream_computation(pb::StreamComputationRequest {
            target: None,
            include_network: false,
        })
        .await
        .unwrap()
        .into_inner();
    tokio::spawn(async move {
        while let Ok(Some(m)) = stream.message().await {
            if let Some(pb::stream_computation_response::Data::Localization(l)) = m.data {
                if let (Ok(a), Some(e)) = (u8::try_from(l.src_agent), l.estimate) {
                    latest.lock().unwrap().insert(a, [e.x, e.y, e.z]);
                }
            }
        }
    });
}

/// Exploration (`FEDNET_PROBE=1`): each vehicle's computation steps, skipped sends and
/// neighbours, twice a second, from its own log.
async fn probe(h: &Host) {
    let mut l = pb::log_client::LogClient::new(h.channel().await);
    let req = pb::SubscribeLogRequest {
        target: Some(pb::Target {
            selector: Some(pb::target::Selector::All(true)),
        }),
        variables: ["comp.steps", "comp.txSkipped", "comp.neighbours"]
            .map(String::from)
            .to_vec(),
        rate_hz: 2,
    };
    let name = h.name;
    tokio::spawn(async move {
        // The vehicles' TOCs come a moment after the host serves.
        let mut stream = loop {
            match l.subscribe_log(req.clone()).await {
                Ok(s) => break s.into_inner(),
                Err(_) => tokio::time::sleep(Duration::from_millis(200)).await,
            }
        };
        while let Ok(Some(m)) = stream.message().await {
            println!(
                "probe {name} {} t {} {:?}",
                m.cf, m.firmware_time_ms, m.values
            );
        }
    });
    let mut f = h.fleet().await;
    tokio::spawn(async move {
        loop {
            tokio::time::sleep(Duration::from_secs(1)).await;
            let Ok(cfs) = f.list_cfs(pb::ListCfsRequest::default()).await else {
                return;
            };
            for c in cfs.into_inner().cfs {
                let remote = c.federation.as_ref().is_some_and(|f| f.remote);
                if let (false, Some(l)) = (remote, c.health.and_then(|h| h.link)) {
                    println!(
                        "link {name} {} ack {:.3} downlink {:.1} Hz",
                        c.name, l.ack_rate, l.downlink_rate_hz
                    );
                }
            }
        }
    });
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_localization_on_a_ring_across_three_hosts_converges_and_a_killed_host_is_counted_lost()
{
    let dir = tempfile::tempdir().unwrap();
    let target = format!("{},{},{}", TARGET[0], TARGET[1], TARGET[2]);
    let extra = [
        "--federation-agents",
        "0,1,2,3,4,5",
        "--uwb-exact",
        "--uwb-target",
        &target,
    ];
    let on = |offset: &'static str| {
        let mut e = extra.to_vec();
        e.extend(["--sim-offset", offset]);
        e
    };
    if std::env::var_os("FEDNET_SOLO").is_some() {
        // Exploration: the six on one host, same flags.
        let solo = Host::start_with(dir.path(), "solo", 1, 6, &[], &on("0,0,0"));
        drop(solo.fleet().await);
        let latest = Arc::new(Mutex::new(BTreeMap::new()));
        follow(&solo, latest.clone()).await;
        let t = Instant::now();
        let mut settle = Settle::new(6, TARGET);
        while t.elapsed() < Duration::from_secs(40) {
            tokio::time::sleep(Duration::from_millis(20)).await;
            let snapshot = latest.lock().unwrap().clone();
            if let Some(took) = settle.observe(t.elapsed(), &snapshot) {
                println!("solo: within 2 cm {took:?} after all were heard");
                return;
            }
            if t.elapsed().as_millis() % 1000 < 20 {
                let errs: Vec<String> = snapshot
                    .iter()
                    .map(|(a, e)| format!("{a}:{:.3}", settle::dist(*e, TARGET)))
                    .collect();
                println!("solo {:?} errors {errs:?}", t.elapsed());
            }
        }
        panic!("solo: not converged\n{}", solo.log_text());
    }
    let start = |name, first, connect: &[&str], offset| {
        Host::start_edited(
            dir.path(),
            name,
            first,
            2,
            connect,
            &on(offset),
            state_log_at_10_hz,
        )
    };
    let a = start("a", 1, &[], "0,0,0");
    let b = start("b", 3, &[&a.zenoh], "0.5,0,0");
    let c = start("c", 5, &[&a.zenoh, &b.zenoh], "1,0,0");
    let hosts = [&a, &b, &c];
    for h in hosts {
        // Waits until it serves.
        drop(h.fleet().await);
    }
    let latest = Arc::new(Mutex::new(BTreeMap::new()));
    for h in hosts {
        follow(h, latest.clone()).await;
        if std::env::var_os("FEDNET_PROBE").is_some() {
            probe(h).await;
        }
    }
    let logs = || -> String {
        hosts
            .iter()
            .map(|h| format!("--- {}\n{}", h.name, h.log_text()))
            .collect()
    };

    // The same criterion as on one host, on the real clock.
    let t = Instant::now();
    let mut settle = Settle::new(6, TARGET);
    let took = loop {
        tokio::time::sleep(Duration::from_millis(20)).await;
        let now = t.elapsed();
        let snapshot = latest.lock().unwrap().clone();
        if let Some(took) = settle.observe(now, &snapshot) {
            break took;
        }
        if std::env::var_os("FEDNET_TRACE").is_some() && now.as_millis() % 1000 < 20 {
            let errs: Vec<String> = snapshot
                .iter()
                .map(|(a, e)| format!("{a}:{:.3}", settle::dist(*e, TARGET)))
                .collect();
            println!("{now:?} errors {errs:?}");
        }
        assert!(
            now < Duration::from_secs(60),
            "not every agent heard within 60 s: {snapshot:?}\n{}",
            logs()
        );
        if settle.since_heard(now) >= LIMIT + Duration::from_secs(4) + slack() {
            for h in hosts {
                let mut n = pb::network_client::NetworkClient::new(h.channel().await);
                let all = n
                    .get_network_stats(pb::GetNetworkStatsRequest {})
                    .await
                    .unwrap()
                    .into_inner();
                for a in all.agents {
                    println!(
                        "{} agent {}: sent {} received {} rejected {}",
                        h.name, a.name, a.sent, a.received, a.rejected
                    );
                }
                for ((s, d), e) in stats(h).await {
                    println!(
                        "{} {s}->{d}: offered {} forwarded {} delivered {} unreachable {} \
                         p50 {:.3} ms p99 {:.3} ms",
                        h.name,
                        e.offered,
                        e.forwarded,
                        e.delivered,
                        e.dropped_unreachable,
                        ms(e.delay_p50.as_ref()),
                        ms(e.delay_p99.as_ref())
                    );
                }
            }
            panic!("not within 2 cm: {snapshot:?}\n{}", logs());
        }
    };
    println!("across three hosts: all six within 2 cm {took:?} after all were heard");

    // Every ring edge carried: on the sending host, a cross-host copy is forwarded; on the
    // receiving host it is delivered, as a local one is. Copies a host sent before the
    // owner's subscriber was there (the hosts start one after another) are counted
    // unreachable, rightly; once all are up nothing more is: the counts half a second apart.
    let ring: Vec<(u8, u8)> = (0..6u8)
        .flat_map(|i| [(i, (i + 1) % 6), ((i + 1) % 6, i)])
        .collect();
    let snapshot = || async {
        let all: BTreeMap<&str, BTreeMap<(u8, u8), pb::EdgeStats>> = [
            ("a", stats(&a).await),
            ("b", stats(&b).await),
            ("c", stats(&c).await),
        ]
        .into_iter()
        .collect();
        all
    };
    let earlier = snapshot().await;
    tokio::time::sleep(Duration::from_millis(500)).await;
    let by_host = snapshot().await;
    println!("edge     kind        delivered  p50 ms   p99 ms   (on the receiving host)");
    for &(s, d) in &ring {
        let (hs, hd) = (host_of(s), host_of(d));
        let sent = &by_host[hs][&(s, d)];
        let got = &by_host[hd][&(s, d)];
        let (sent_before, got_before) = (&earlier[hs][&(s, d)], &earlier[hd][&(s, d)]);
        assert!(got.delivered > 100, "{s}->{d} on {hd}: {got:?}");
        assert!(
            got.delivered > got_before.delivered,
            "{s}->{d} on {hd}: {got:?}"
        );
        assert_eq!(got.dropped_unreachable, 0, "{s}->{d} on {hd}: {got:?}");
        let kind = if hs == hd {
            assert!(sent.delivered > 100, "{sent:?}");
            "local"
        } else {
            assert!(sent.forwarded > 100, "{s}->{d} on {hs}: {sent:?}");
            assert!(
                sent.forwarded > sent_before.forwarded,
                "{s}->{d} on {hs}: {sent:?}"
            );
            assert_eq!(
                sent.dropped_unreachable, sent_before.dropped_unreachable,
                "{s}->{d} on {hs}: lost with every host up: {sent:?}"
            );
            assert_eq!(sent.delivered, 0, "{s}->{d} on {hs}: {sent:?}");
            "cross-host"
        };
        println!(
            "{s}->{d}     {kind:<10}  {:>9}  {:>7.3}  {:>7.3}",
            got.delivered,
            ms(got.delay_p50.as_ref()),
            ms(got.delay_p99.as_ref())
        );
    }

    assert!(took < LIMIT, "within 2 cm only after {took:?}");

    // The lab's graph as a reads it (another host's agent by its Crazyflie's name, which
    // that host's states carry) is set back on a as it is; `agent<n>` names it too; a name
    // that is no agent of the lab is refused.
    let mut net_a = pb::network_client::NetworkClient::new(a.channel().await);
    let graph = net_a
        .get_graph(pb::GetGraphRequest {})
        .await
        .unwrap()
        .into_inner()
        .graph
        .unwrap();
    assert!(
        graph.edges.iter().any(|e| e.src == "cf1" && e.dst == "cf6"),
        "{graph:?}"
    );
    assert!(
        !graph.edges.iter().any(|e| e.dst.starts_with("agent")),
        "{graph:?}"
    );
    // The same edge set again by either name replaces it (not new); an unknown name is
    // NOT_FOUND, saying so.
    let edge_to = |dst: &str| {
        let mut e = graph
            .edges
            .iter()
            .find(|e| e.src == "cf1" && e.dst == "cf6")
            .unwrap()
            .clone();
        e.dst = dst.to_owned();
        pb::SetEdgeRequest { edge: Some(e) }
    };
    for dst in ["cf6", "agent5"] {
        let r = net_a.set_edge(edge_to(dst)).await.unwrap().into_inner();
        assert!(!r.created, "{dst}: {r:?}");
    }
    let e = net_a.set_edge(edge_to("cf42")).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::NotFound, "{e:?}");
    assert!(e.message().contains("\"cf42\" is not an agent"), "{e:?}");
    let set = net_a
        .set_graph(pb::SetGraphRequest {
            graph: Some(graph.clone()),
        })
        .await
        .unwrap()
        .into_inner()
        .graph
        .unwrap();
    assert_eq!(set.edges, graph.edges);
    let mut stranger = graph.clone();
    stranger.edges[0].dst = "agent9".to_owned();
    let refused = net_a
        .set_graph(pb::SetGraphRequest {
            graph: Some(stranger),
        })
        .await
        .unwrap_err();
    assert_eq!(refused.code(), tonic::Code::NotFound, "{refused:?}");

    // Host c vanishes: a's edge 0->5 and b's 3->4 now count what they would have sent as
    // unreachable, while a and b still exchange.
    let before_a = stats(&a).await;
    let before_b = stats(&b).await;
    c.signal("-9");
    let t = Instant::now();
    loop {
        tokio::time::sleep(Duration::from_millis(50)).await;
        let (now_a, now_b) = (stats(&a).await, stats(&b).await);
        let lost_a = now_a[&(0, 5)].dropped_unreachable;
        let lost_b = now_b[&(3, 4)].dropped_unreachable;
        let alive = now_a[&(1, 2)].forwarded > before_a[&(1, 2)].forwarded + 10
            && now_b[&(2, 1)].forwarded > before_b[&(2, 1)].forwarded + 10;
        if lost_a > 10 && lost_b > 10 && alive {
            println!(
                "after kill -9 of c: a counts {lost_a} lost on 0->5, b {lost_b} on 3->4, \
                 {:?} after the kill",
                t.elapsed()
            );
            // Nothing more that a sends to b is counted lost.
            assert_eq!(
                now_a[&(1, 2)].dropped_unreachable,
                before_a[&(1, 2)].dropped_unreachable
            );
            break;
        }
        assert!(
            t.elapsed() < Duration::from_secs(10),
            "the lost edges were not counted: a {:?}, b {:?}\n{}",
            now_a.get(&(0, 5)),
            now_b.get(&(3, 4)),
            logs()
        );
    }

    // b's cf3 (agent 2) removed at run time: b ends agent 2's subscription, and a counts its
    // edge 1->2 unreachable. Added again (Fleet.AddCf with its agent): b subscribes again,
    // and the edge carries with nothing more lost, delivered on b.
    let mut fleet_b = b.fleet().await;
    let mut leases_b = pb::lease_client::LeaseClient::new(b.channel().await);
    let lease = fed::acquire_lease(&mut leases_b, &["cf3"], "the test", 30)
        .await
        .unwrap();
    fleet_b
        .remove_cf(pb::RemoveCfRequest {
            cf: "cf3".into(),
            lease_id: lease.lease_id,
        })
        .await
        .unwrap();
    let t = Instant::now();
    let lost = edge_1_2(&a).await.dropped_unreachable;
    while edge_1_2(&a).await.dropped_unreachable < lost + 10 {
        assert!(
            t.elapsed() < Duration::from_secs(10),
            "a's edge 1->2 not unreachable after b removed cf3: {:?}\n{}",
            edge_1_2(&a).await,
            logs()
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    println!(
        "cf3 removed on b: a's edge 1->2 unreachable after {:?}",
        t.elapsed()
    );
    fleet_b
        .add_cf(pb::AddCfRequest {
            name: "cf3".into(),
            // `--sim-first 3`: b's vehicles keep their sim:// slots 1 and 2.
            uri: "sim://1".into(),
            agent: Some(2),
            ..Default::default()
        })
        .await
        .unwrap();
    let t = Instant::now();
    let delivered = edge_1_2(&b).await.delivered;
    loop {
        let (sent, got) = (edge_1_2(&a).await, edge_1_2(&b).await);
        if got.delivered > delivered + 10 {
            let settled = sent.dropped_unreachable;
            tokio::time::sleep(Duration::from_millis(300)).await;
            let (later, got_later) = (edge_1_2(&a).await, edge_1_2(&b).await);
            assert_eq!(later.dropped_unreachable, settled, "{later:?}");
            assert!(later.forwarded > sent.forwarded, "{later:?}");
            assert!(got_later.delivered > got.delivered, "{got_later:?}");
            println!(
                "cf3 added again on b: 1->2 delivered after {:?}",
                t.elapsed()
            );
            break;
        }
        assert!(
            t.elapsed() < Duration::from_secs(10),
            "a's edge 1->2 did not carry again after b added cf3: a {sent:?}, b {got:?}\n{}",
            logs()
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}
