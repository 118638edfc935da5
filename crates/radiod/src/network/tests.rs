//! The network task through real schedulers over `FakeFleetAir`, in virtual time.

use std::collections::BTreeMap;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use crtp::uri::{Address, DataRate, RadioChannel};
use tokio::sync::broadcast::error::TryRecvError;
use tokio_util::sync::CancellationToken;

use super::*;
use crate::radio::fake_air::{FakeCf, FakeFleetAir};
use crate::radio::sim::{SimRadio, SimRadioConfig};
use crate::radio::Target;
use crate::scheduler::{self, CfConfig, DownlinkReceiver, SchedulerConfig};

fn ms(n: u64) -> Duration {
    Duration::from_millis(n)
}

fn target(ch: u8, agent: u8) -> Target {
    Target {
        channel: RadioChannel::new(ch).unwrap(),
        rate: DataRate::Rate2M,
        // The fake writes its address's low byte into its packets as `src_agent`.
        address: Address::new(0xE7E7E7E700 | u64::from(agent)).unwrap(),
    }
}

/// One simulated radio with fake Crazyflies for `agents` (CfId = agent), each emitting a
/// computation packet at `rate_hz`.
struct RadioRig {
    sched: SchedulerHandle,
    air: Arc<Mutex<FakeFleetAir>>,
    downlinks: Vec<(u8, DownlinkReceiver)>,
}

async fn radio(ch: u8, agents: &[u8], rate_hz: f64, shutdown: &CancellationToken) -> RadioRig {
    let mut air = FakeFleetAir::new();
    for &a in agents {
        let t = target(ch, a);
        let mut f = FakeCf::new(t.address, t.channel, t.rate);
        f.computation_rate_hz = rate_hz;
        air.add(f);
    }
    let air = air.shared();
    let sim = SimRadio::new(SimRadioConfig::default(), Box::new(air.clone()));
    let (sched, _join) = scheduler::spawn(sim, SchedulerConfig::default(), shutdown.child_token());
    let mut downlinks = Vec::new();
    for &a in agents {
        let rx = sched
            .add_cf(CfId(a.into()), CfConfig::new(target(ch, a)))
            .await
            .unwrap();
        downlinks.push((a, rx));
    }
    RadioRig {
        sched,
        air,
        downlinks,
    }
}

fn routes(rigs: &[&RadioRig]) -> BTreeMap<u8, AgentRoute> {
    let mut m = BTreeMap::new();
    for r in rigs {
        for (a, _) in &r.downlinks {
            m.insert(
                *a,
                AgentRoute {
                    scheduler: r.sched.clone(),
                    cf: CfId((*a).into()),
                },
            );
        }
    }
    m
}

type Counts = Arc<Mutex<BTreeMap<u8, u64>>>;

/// What a session does with a CF's downlink: port 11 channel 1 goes to the network. Counts
/// what the network accepted, per sender.
fn pump(net: &NetworkHandle, rig: &mut RadioRig, submitted: &Counts) {
    for (agent, mut rx) in rig.downlinks.drain(..) {
        let net = net.clone();
        let submitted = submitted.clone();
        tokio::spawn(async move {
            while let Some(f) = rx.recv().await {
                if f.first() == Some(&0xB1) && net.submit(agent, &f).is_ok() {
                    *submitted.lock().unwrap().entry(agent).or_default() += 1;
                }
            }
        });
    }
}

/// `(dst, src) → copies` received by the fakes on `air`.
fn received(air: &Arc<Mutex<FakeFleetAir>>) -> BTreeMap<(u8, u8), u64> {
    let a = air.lock().unwrap();
    let mut m = BTreeMap::new();
    for cf in a.cfs.values() {
        for (_, src) in &cf.computation_received {
            *m.entry((cf.agent, *src)).or_default() += 1;
        }
    }
    m
}

fn set_rate(air: &Arc<Mutex<FakeFleetAir>>, hz: f64) {
    for cf in air.lock().unwrap().cfs.values_mut() {
        cf.computation_rate_hz = hz;
    }
}

fn ring4() -> GraphSpec {
    GraphSpec::from_pairs(&[
        [1, 2],
        [2, 1],
        [2, 3],
        [3, 2],
        [3, 4],
        [4, 3],
        [4, 1],
        [1, 4],
    ])
}

fn loc_packet(src: u8, x: f32) -> Vec<u8> {
    let mut p = vec![0xB1, 0x01, src];
    for v in [x, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0f32] {
        p.extend(v.to_le_bytes());
    }
    p
}

#[tokio::test(start_paused = true)]
async fn ring_fans_out_to_both_neighbours_through_the_schedulers() {
    let shutdown = CancellationToken::new();
    let mut rig = radio(80, &[1, 2, 3, 4], 20.0, &shutdown).await;
    let (net, _join) = Network::spawn(
        NetworkOptions::default(),
        ring4(),
        routes(&[&rig]),
        None,
        shutdown.clone(),
    )
    .unwrap();
    let mut live = net.subscribe();
    let submitted = Counts::default();
    pump(&net, &mut rig, &submitted);
    tokio::time::sleep(ms(2000)).await;
    set_rate(&rig.air, 0.0);
    tokio::time::sleep(ms(300)).await;

    let got = received(&rig.air);
    let sent = submitted.lock().unwrap().clone();
    let neighbours = |a: u8| -> [u8; 2] {
        [
            if a == 1 { 4 } else { a - 1 },
            if a == 4 { 1 } else { a + 1 },
        ]
    };
    for a in 1..=4u8 {
        let n = sent.get(&a).copied().unwrap_or(0);
        assert!(n >= 30, "agent {a} sent only {n} packets in 2 s at 20 Hz");
        for d in 1..=4u8 {
            let want = if neighbours(a).contains(&d) { n } else { 0 };
            assert_eq!(got.get(&(d, a)).copied().unwrap_or(0), want, "{a} -> {d}");
        }
    }
    let stats = net.stats().await.unwrap();
    assert_eq!(stats.edges.len(), 8);
    for e in &stats.edges {
        let n = sent[&e.src];
        assert_eq!(
            (e.offered, e.delivered, e.dropped_unreachable),
            (n, n, 0),
            "{e:?}"
        );
        assert_eq!(e.delay.count(), n);
    }
    for a in &stats.agents {
        assert_eq!(a.sent, sent[&a.agent]);
        let [l, r] = neighbours(a.agent);
        assert_eq!(a.received, sent[&l] + sent[&r]);
        assert!(a.reachable);
    }
    assert_eq!(stats.router.unaccounted(), 0);
    // The live trace saw every packet, with the ring neighbours as destinations.
    let mut traced = 0u64;
    loop {
        match live.try_recv() {
            Ok(t) => {
                let mut want = neighbours(t.packet.source_agent).to_vec();
                want.sort_unstable();
                assert_eq!(t.packet.destination_agents, want);
                assert_eq!(t.packet.payload.len(), 30);
                traced += 1;
            }
            Err(TryRecvError::Empty) => break,
            Err(e) => panic!("{e:?}"),
        }
    }
    assert_eq!(traced, sent.values().sum::<u64>());
    shutdown.cancel();
}

#[tokio::test(start_paused = true)]
async fn packets_cross_radios_and_their_latency_is_measured() {
    let shutdown = CancellationToken::new();
    let mut r0 = radio(80, &[1, 2], 10.0, &shutdown).await;
    let mut r1 = radio(90, &[3], 10.0, &shutdown).await;
    // 1 <-> 3 crosses radios with a 20 ms link; 1 <-> 2 stays on radio 0, ideal.
    let delay = netemu::LinkModel::delay(ms(20));
    let graph = GraphSpec {
        edges: vec![
            EdgeSpec::ideal(1, 2),
            EdgeSpec::ideal(2, 1),
            EdgeSpec {
                src: 1,
                dst: 3,
                model: Some(delay.clone()),
            },
            EdgeSpec {
                src: 3,
                dst: 1,
                model: Some(delay),
            },
        ],
        partitions: Vec::new(),
    };
    let (net, _join) = Network::spawn(
        NetworkOptions::default(),
        graph,
        routes(&[&r0, &r1]),
        None,
        shutdown.clone(),
    )
    .unwrap();
    let submitted = Counts::default();
    pump(&net, &mut r0, &submitted);
    pump(&net, &mut r1, &submitted);
    tokio::time::sleep(ms(1500)).await;
    set_rate(&r0.air, 0.0);
    set_rate(&r1.air, 0.0);
    tokio::time::sleep(ms(300)).await;

    let sent = submitted.lock().unwrap().clone();
    let (g0, g1) = (received(&r0.air), received(&r1.air));
    assert!(sent[&3] >= 10);
    assert_eq!(
        g0.get(&(1, 3)).copied(),
        Some(sent[&3]),
        "radio 1 -> radio 0"
    );
    assert_eq!(
        g1.get(&(3, 1)).copied(),
        Some(sent[&1]),
        "radio 0 -> radio 1"
    );
    assert_eq!(g0.get(&(2, 1)).copied(), Some(sent[&1]));
    assert_eq!(g1.get(&(3, 2)), None, "no edge 2 -> 3");

    let stats = net.stats().await.unwrap();
    let edge = |s: u8, d: u8| {
        stats
            .edges
            .iter()
            .find(|e| (e.src, e.dst) == (s, d))
            .unwrap()
    };
    for (s, d) in [(1, 3), (3, 1)] {
        let e = edge(s, d);
        assert_eq!(e.delay.count(), sent[&s]);
        // Virtual time: submit to send_only is the link's delay, to the histogram's precision.
        let p50 = e.delay.p50().unwrap();
        assert!(p50 >= ms(20) && p50 <= ms(23), "{s}->{d}: {p50:?}");
        assert!(e.delay.max().unwrap() >= ms(20));
    }
    assert_eq!(
        edge(1, 2).delay.max(),
        Some(Duration::ZERO),
        "ideal edge adds nothing"
    );
    shutdown.cancel();
}

#[tokio::test(start_paused = true)]
async fn switching_ring_to_complete_and_back_loses_and_duplicates_nothing() {
    let shutdown = CancellationToken::new();
    let mut rig = radio(80, &[1, 2, 3, 4], 25.0, &shutdown).await;
    let options = NetworkOptions {
        trace_capacity: 1 << 14,
        ..NetworkOptions::default()
    };
    let (net, _join) =
        Network::spawn(options, ring4(), routes(&[&rig]), None, shutdown.clone()).unwrap();
    let mut live = net.subscribe();
    let submitted = Counts::default();
    pump(&net, &mut rig, &submitted);
    tokio::time::sleep(ms(1000)).await;
    let g = net.load_topology(Topology::Complete).await.unwrap();
    assert_eq!(g.edges.len(), 12);
    tokio::time::sleep(ms(1000)).await;
    net.set_graph(ring4()).await.unwrap();
    tokio::time::sleep(ms(1000)).await;
    set_rate(&rig.air, 0.0);
    tokio::time::sleep(ms(300)).await;

    // Expected copies per (dst, src): what the router fanned each packet out to when it was
    // sent, from the live trace (which must not have lagged).
    let mut want: BTreeMap<(u8, u8), u64> = BTreeMap::new();
    let mut traced: BTreeMap<u8, u64> = BTreeMap::new();
    loop {
        match live.try_recv() {
            Ok(t) => {
                *traced.entry(t.packet.source_agent).or_default() += 1;
                for &d in &t.packet.destination_agents {
                    *want.entry((d, t.packet.source_agent)).or_default() += 1;
                }
            }
            Err(TryRecvError::Empty) => break,
            Err(e) => panic!("{e:?}"),
        }
    }
    assert_eq!(
        traced,
        *submitted.lock().unwrap(),
        "every packet routed once"
    );
    // Both graphs were in force: 1 -> 3 is only in the complete one.
    assert!(want.get(&(3, 1)).copied().unwrap_or(0) > 0);
    assert!(want[&(2, 1)] > want[&(3, 1)]);
    assert_eq!(received(&rig.air), want);
    let sched = rig.sched.stats_now().await.unwrap();
    assert!(sched.cfs.values().all(|c| c.send_only_dropped == 0));
    shutdown.cancel();
}

#[tokio::test(start_paused = true)]
async fn a_full_input_queue_drops_and_counts() {
    let shutdown = CancellationToken::new();
    let options = NetworkOptions {
        input_capacity: 4,
        extra_agents: [1, 2].into(),
        ..NetworkOptions::default()
    };
    let (net, _join) = Network::spawn(
        options,
        GraphSpec::from_pairs(&[[1, 2]]),
        BTreeMap::new(),
        None,
        shutdown.clone(),
    )
    .unwrap();
    // No await between the submits: the task cannot drain the queue meanwhile.
    let results: Vec<_> = (0..10)
        .map(|i| net.submit(1, &loc_packet(1, i as f32)))
        .collect();
    assert_eq!(results.iter().filter(|r| r.is_ok()).count(), 4);
    assert!(results[4..].iter().all(|r| *r == Err(SubmitError::Full)));
    assert_eq!(net.input_dropped(), 6);
    let stats = net.stats().await.unwrap();
    assert_eq!(stats.input_dropped, 6);
    assert_eq!(stats.agents[0].sent, 4);
    // Agent 2 has no scheduler slot: its copies are counted as unreachable.
    assert_eq!(stats.edges[0].offered, 4);
    assert_eq!(stats.edges[0].dropped_unreachable, 4);
    assert!(!stats.agents[1].reachable);
    assert_eq!(net.submit(1, &[]), Err(SubmitError::Length(0)));
    assert_eq!(net.submit(1, &[0xB1; 33]), Err(SubmitError::Length(33)));
    shutdown.cancel();
}

#[tokio::test(start_paused = true)]
async fn a_delayed_link_wakes_the_task_at_poll_timeout() {
    let shutdown = CancellationToken::new();
    // Agent 2 is a fake CF that emits nothing; agent 1 is only a sender.
    let rig = radio(80, &[2], 0.0, &shutdown).await;
    let options = NetworkOptions {
        extra_agents: [1].into(),
        ..NetworkOptions::default()
    };
    let graph = GraphSpec {
        edges: vec![EdgeSpec {
            src: 1,
            dst: 2,
            model: Some(netemu::LinkModel::delay(ms(50))),
        }],
        partitions: Vec::new(),
    };
    let (net, _join) =
        Network::spawn(options, graph, routes(&[&rig]), None, shutdown.clone()).unwrap();
    tokio::time::sleep(ms(100)).await;
    let t0 = rig.sched.now();
    net.submit(1, &loc_packet(1, 0.5)).unwrap();
    // Nothing else happens: no input, no command. Only the router's timeout can wake it.
    tokio::time::sleep(ms(49)).await;
    assert!(received(&rig.air).is_empty(), "delivered before the delay");
    tokio::time::sleep(ms(30)).await;
    let at = {
        let a = rig.air.lock().unwrap();
        let cf = a.cfs.values().next().unwrap();
        assert_eq!(cf.computation_received.len(), 1);
        cf.computation_received[0].0
    };
    // On the air within a few scheduler cycles after the delay.
    assert!(at >= t0 + ms(50) && at < t0 + ms(60), "{:?}", at - t0);
    let s = net.stats().await.unwrap();
    assert_eq!(s.added_latency.max(), Some(ms(50)));
    shutdown.cancel();
}

#[tokio::test(start_paused = true)]
async fn refused_packets_are_counted_and_not_routed() {
    let shutdown = CancellationToken::new();
    let options = NetworkOptions {
        extra_agents: [1, 2].into(),
        ..NetworkOptions::default()
    };
    let (net, _join) = Network::spawn(
        options,
        GraphSpec::from_pairs(&[[1, 2]]),
        BTreeMap::new(),
        None,
        shutdown.clone(),
    )
    .unwrap();
    let mut nan = loc_packet(1, f32::NAN);
    let good = loc_packet(1, 1.0);
    let mut wrong_port = good.clone();
    wrong_port[0] = 0xA1;
    let mut short = good.clone();
    short.pop();
    for p in [&good, &wrong_port, &short, &loc_packet(2, 1.0)] {
        net.submit(1, p).unwrap();
    }
    nan[2] = 1;
    net.submit(1, &nan).unwrap();
    net.submit(9, &loc_packet(9, 1.0)).unwrap(); // unknown agent
    let s = net.stats().await.unwrap();
    let a1 = s.agents.iter().find(|a| a.agent == 1).unwrap();
    assert_eq!((a1.sent, a1.rejected), (1, 4));
    assert_eq!(s.agents.iter().find(|a| a.agent == 9).unwrap().rejected, 1);
    assert_eq!(s.router.packets, 1);
    shutdown.cancel();
}

#[tokio::test(start_paused = true)]
async fn control_calls_refuse_bad_input_and_change_nothing() {
    let shutdown = CancellationToken::new();
    let options = NetworkOptions {
        extra_agents: [1, 2, 3, 4].into(),
        ..NetworkOptions::default()
    };
    let (net, _join) =
        Network::spawn(options, ring4(), BTreeMap::new(), None, shutdown.clone()).unwrap();
    let before = net.graph().await.unwrap();
    assert_eq!(before.edges.len(), 8);
    assert_eq!(before.agents, [1, 2, 3, 4]);

    let bad_loss = netemu::LinkModel::lossy(1.5);
    let cases = [
        (
            GraphSpec::from_pairs(&[[1, 2], [2, 2]]),
            NetworkError::SelfLoop(2),
        ),
        (
            GraphSpec::from_pairs(&[[1, 2], [1, 7]]),
            NetworkError::UnknownAgent(7),
        ),
        (
            GraphSpec::from_pairs(&[[1, 2], [1, 2]]),
            NetworkError::DuplicateEdge { src: 1, dst: 2 },
        ),
        (
            GraphSpec {
                edges: vec![EdgeSpec {
                    src: 1,
                    dst: 2,
                    model: Some(bad_loss.clone()),
                }],
                partitions: Vec::new(),
            },
            NetworkError::InvalidModel {
                src: 1,
                dst: 2,
                reason: "loss probability must be in [0, 1]",
            },
        ),
    ];
    for (spec, err) in cases {
        assert_eq!(net.set_graph(spec).await, Err(err));
    }
    assert_eq!(
        net.delete_edge(1, 3).await,
        Err(NetworkError::UnknownEdge { src: 1, dst: 3 })
    );
    assert!(matches!(
        net.set_link(1, 2, Some(bad_loss)).await,
        Err(NetworkError::InvalidModel { .. })
    ));
    assert_eq!(
        net.set_edge(EdgeSpec::ideal(3, 3)).await,
        Err(NetworkError::SelfLoop(3))
    );
    assert_eq!(
        net.load_topology(Topology::Grid { columns: 3 })
            .await
            .map(|_| ()),
        Err(NetworkError::InvalidTopology(
            "a grid of 3 columns needs a multiple of 3 agents, there are 4".to_owned()
        ))
    );
    assert_eq!(net.graph().await.unwrap().edges, before.edges);

    // And the good ones.
    assert_eq!(net.set_edge(EdgeSpec::ideal(1, 3)).await, Ok(true));
    let lossy = netemu::LinkModel::lossy(0.1);
    assert_eq!(
        net.set_edge(EdgeSpec {
            src: 1,
            dst: 3,
            model: Some(lossy.clone())
        })
        .await,
        Ok(false)
    );
    let g = net.graph().await.unwrap();
    let e13 = g.edges.iter().find(|e| (e.src, e.dst) == (1, 3)).unwrap();
    assert_eq!(e13.model, Some(lossy));
    net.delete_edge(1, 3).await.unwrap();
    let star = net
        .load_topology(Topology::Star { hub: Some(3) })
        .await
        .unwrap();
    assert_eq!(star.edges.len(), 6);
    assert!(star.edges.iter().all(|e| e.src == 3 || e.dst == 3));
    let positions = BTreeMap::from([
        (1, [0.0, 0.0, 0.0]),
        (2, [1.0, 0.0, 0.0]),
        (3, [5.0, 0.0, 0.0]),
        (4, [6.0, 0.0, 0.0]),
    ]);
    let knn = net
        .load_topology(Topology::Knn {
            k: 1,
            positions_m: positions,
        })
        .await
        .unwrap();
    let pairs: Vec<(u8, u8)> = knn.edges.iter().map(|e| (e.src, e.dst)).collect();
    assert_eq!(pairs, [(1, 2), (2, 1), (3, 4), (4, 3)]);
    let log = net.startup_log().await.unwrap();
    assert!(log.contains("adjacency"), "{log}");
    shutdown.cancel();
}

#[tokio::test(start_paused = true)]
async fn a_partition_drops_across_the_cut_then_heals() {
    let shutdown = CancellationToken::new();
    let options = NetworkOptions {
        extra_agents: [1, 2].into(),
        ..NetworkOptions::default()
    };
    let graph = GraphSpec {
        edges: vec![EdgeSpec::ideal(1, 2)],
        partitions: vec![PartitionSpec {
            agents: [netemu::AgentId(1)].into(),
            start_after: ms(100),
            duration: ms(100),
        }],
    };
    let (net, _join) =
        Network::spawn(options, graph, BTreeMap::new(), None, shutdown.clone()).unwrap();
    for _ in 0..30 {
        net.submit(1, &loc_packet(1, 0.0)).unwrap();
        tokio::time::sleep(ms(10)).await;
    }
    let s = net.stats().await.unwrap();
    let e = &s.edges[0];
    assert_eq!(e.offered, 30);
    // 10 of the 30 were sent inside [100, 200) ms.
    assert_eq!(e.dropped_partition, 10);
    assert_eq!(e.dropped_unreachable, 20);
    shutdown.cancel();
}

#[tokio::test(start_paused = true)]
async fn agents_can_be_removed_and_set_again() {
    let shutdown = CancellationToken::new();
    let rig = radio(80, &[2], 0.0, &shutdown).await;
    let options = NetworkOptions {
        extra_agents: [1].into(),
        ..NetworkOptions::default()
    };
    let (net, _join) = Network::spawn(
        options,
        GraphSpec::from_pairs(&[[1, 2]]),
        routes(&[&rig]),
        None,
        shutdown.clone(),
    )
    .unwrap();
    net.submit(1, &loc_packet(1, 0.0)).unwrap();
    net.remove_agent(2).await.unwrap();
    net.submit(1, &loc_packet(1, 0.0)).unwrap();
    let route = routes(&[&rig]).remove(&2).unwrap();
    net.set_agent(2, route).await.unwrap();
    net.submit(1, &loc_packet(1, 0.0)).unwrap();
    let s = net.stats().await.unwrap();
    assert_eq!(
        (s.edges[0].delivered, s.edges[0].dropped_unreachable),
        (2, 1)
    );
    assert_eq!(
        net.remove_agent(42).await,
        Err(NetworkError::UnknownAgent(42))
    );
    net.reset_stats().await.unwrap();
    let s = net.stats().await.unwrap();
    assert_eq!(s.edges[0].offered, 0);
    assert_eq!(s.added_latency.count(), 0);
    shutdown.cancel();
}

#[tokio::test(start_paused = true)]
async fn spawn_from_config_builds_the_configured_ring_with_links() {
    let shutdown = CancellationToken::new();
    let mut config = Config::sim(4);
    let agents = config.agents();
    config.network.default_link = Some(netemu::LinkModel::delay(ms(5)));
    config.network.edge_link.push(config::EdgeLink {
        from: agents[1],
        to: agents[2],
        both_ways: true,
        link: Some(netemu::LinkModel::lossy(0.25)),
    });
    let (net, _join) = Network::spawn_from_config(
        &config,
        NetworkOptions::default(),
        BTreeMap::new(),
        None,
        None,
        shutdown.clone(),
    )
    .unwrap();
    let g = net.graph().await.unwrap();
    assert_eq!(g.agents, agents);
    assert_eq!(g.edges.len(), 8, "ring of 4, both ways");
    for e in &g.edges {
        let m = e.model.as_ref().unwrap();
        if (e.src, e.dst) == (agents[1], agents[2]) || (e.src, e.dst) == (agents[2], agents[1]) {
            assert_eq!(m.loss, netemu::Loss::Bernoulli(0.25));
        } else {
            assert_eq!(m.delay, ms(5));
        }
    }
    config.network.topology = Some(config::Topology::Knn);
    let err = Network::spawn_from_config(
        &config,
        NetworkOptions::default(),
        BTreeMap::new(),
        None,
        None,
        shutdown.clone(),
    )
    .unwrap_err();
    assert!(matches!(err, NetworkError::Config(_)));
    shutdown.cancel();
}
