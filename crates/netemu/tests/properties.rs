//! Property tests of the router's promises: replay, order, accounting, and graph changes that
//! neither lose nor duplicate packets.

use netemu::{
    AgentId, Bandwidth, DropReason, Edge, GilbertElliott, Graph, LinkModel, Loss, OverflowPolicy,
    Partition, Router, RouterConfig, TraceEvent,
};
use proptest::prelude::*;
use std::collections::{BTreeMap, BTreeSet};
use std::sync::{Arc, Mutex};
use std::time::Duration;

const N: u16 = 6;

#[derive(Debug, Clone)]
enum Op {
    Send {
        from: u16,
        dt_us: u64,
    },
    Poll {
        agent: u16,
        dt_us: u64,
    },
    PollAny {
        dt_us: u64,
    },
    AddEdge {
        src: u16,
        dst: u16,
        model: Option<u8>,
    },
    RemoveEdge {
        src: u16,
        dst: u16,
    },
    SetGraph {
        edges: Vec<(u16, u16)>,
    },
}

fn op(with_graph_changes: bool) -> impl Strategy<Value = Op> {
    let agent = 1..=N;
    let dt = prop_oneof![Just(0u64), 0..5_000u64];
    let base = prop_oneof![
        4 => (agent.clone(), dt.clone()).prop_map(|(from, dt_us)| Op::Send { from, dt_us }),
        3 => (agent.clone(), dt.clone()).prop_map(|(agent, dt_us)| Op::Poll { agent, dt_us }),
        1 => dt.clone().prop_map(|dt_us| Op::PollAny { dt_us }),
    ];
    if !with_graph_changes {
        return base.boxed();
    }
    prop_oneof![
        8 => base,
        1 => (agent.clone(), agent.clone(), proptest::option::of(0u8..4))
            .prop_map(|(src, dst, model)| Op::AddEdge { src, dst, model }),
        1 => (agent.clone(), agent.clone()).prop_map(|(src, dst)| Op::RemoveEdge { src, dst }),
        1 => proptest::collection::vec((agent.clone(), agent), 0..12)
            .prop_map(|edges| Op::SetGraph { edges }),
    ]
    .boxed()
}

/// The link models the tests draw from: anything goes for replay and accounting.
fn any_model(i: u8) -> LinkModel {
    match i % 8 {
        0 => LinkModel::delay(Duration::from_micros(700)),
        1 => LinkModel {
            delay: Duration::from_micros(300),
            jitter: Duration::from_micros(2_000),
            reorder: true,
            ..LinkModel::default()
        },
        2 => LinkModel::lossy(0.3),
        3 => LinkModel {
            loss: Loss::GilbertElliott(GilbertElliott {
                p_good_to_bad: 0.2,
                p_bad_to_good: 0.3,
                loss_good: 0.01,
                loss_bad: 0.8,
            }),
            duplicate: 0.2,
            ..LinkModel::default()
        },
        4 => LinkModel {
            duplicate: 0.5,
            jitter: Duration::from_micros(500),
            ..LinkModel::default()
        },
        5 => LinkModel {
            bandwidth: Some(Bandwidth {
                max_backlog: Duration::from_millis(5),
                ..Bandwidth::packets_per_sec(1_000)
            }),
            ..LinkModel::default()
        },
        6 => LinkModel {
            bandwidth: Some(Bandwidth::bytes_per_sec(4_000, 8)),
            delay: Duration::from_micros(100),
            ..LinkModel::default()
        },
        _ => LinkModel::default(),
    }
}

/// Only models under which order per edge is promised: ideal and fixed delay.
fn ordered_model(i: u8) -> Option<LinkModel> {
    match i % 3 {
        0 => None,
        1 => Some(LinkModel::delay(Duration::from_micros(u64::from(i) * 100))),
        _ => Some(LinkModel::delay(Duration::from_micros(1_500))),
    }
}

fn edges_strategy() -> impl Strategy<Value = Vec<(u16, u16, Option<u8>)>> {
    proptest::collection::vec((1..=N, 1..=N, proptest::option::of(any::<u8>())), 0..30)
}

fn build(
    cfg: RouterConfig,
    edges: &[(u16, u16, Option<u8>)],
    model: fn(u8) -> Option<LinkModel>,
) -> Router<u64> {
    let mut r = Router::new(cfg).unwrap();
    for a in AgentId::range(1, usize::from(N)) {
        r.add_agent(a).unwrap();
    }
    for (s, d, m) in edges {
        // Self-loops and repeats are refused with an error; that is part of the test too.
        let _ = r.add_edge_with(Edge::new(*s, *d), m.and_then(model));
    }
    r
}

/// An owned copy of a trace event, to compare runs.
#[derive(Debug, Clone, PartialEq, Eq)]
enum Rec {
    Sent(Duration, u16, Vec<u16>, u64),
    Dup(Duration, Edge),
    Drop(Duration, Edge, DropReason, u64),
    Del(Duration, Edge, Duration, u64),
}

fn record(log: &Arc<Mutex<Vec<Rec>>>) -> netemu::TraceHook<u64> {
    let log = log.clone();
    Box::new(move |e: &TraceEvent<'_, u64>| {
        log.lock().unwrap().push(match *e {
            TraceEvent::Sent {
                at,
                from,
                to,
                payload,
            } => Rec::Sent(at, from.0, to.iter().map(|a| a.0).collect(), *payload),
            TraceEvent::Duplicated { at, edge } => Rec::Dup(at, edge),
            TraceEvent::Dropped {
                at,
                edge,
                reason,
                payload,
            } => Rec::Drop(at, edge, reason, *payload),
            TraceEvent::Delivered {
                at,
                edge,
                sent_at,
                payload,
            } => Rec::Del(at, edge, sent_at, *payload),
        })
    })
}

/// Runs the ops; returns every delivery as (to, from, payload, at).
fn run(
    r: &mut Router<u64>,
    ops: &[Op],
    model: fn(u8) -> Option<LinkModel>,
) -> Vec<(u16, u16, u64, Duration)> {
    let mut now = Duration::ZERO;
    step(r, ops, model, &mut now)
}

/// Like [`run`], carrying the clock across calls. Payloads count up from the clock in µs × 1000,
/// so within one call they grow with send order (callers that need more send themselves).
fn step(
    r: &mut Router<u64>,
    ops: &[Op],
    model: fn(u8) -> Option<LinkModel>,
    now: &mut Duration,
) -> Vec<(u16, u16, u64, Duration)> {
    let mut next_payload = now.as_micros() as u64 * 1_000;
    let mut out = Vec::new();
    for op in ops {
        match op {
            Op::Send { from, dt_us } => {
                *now += Duration::from_micros(*dt_us);
                r.handle_packet(*now, AgentId(*from), next_payload).unwrap();
                next_payload += 1;
            }
            Op::Poll { agent, dt_us } => {
                *now += Duration::from_micros(*dt_us);
                while let Some(d) = r.poll_delivery(*now, AgentId(*agent)).unwrap() {
                    out.push((d.to.0, d.from.0, d.payload, d.delivered_at));
                }
            }
            Op::PollAny { dt_us } => {
                *now += Duration::from_micros(*dt_us);
                if let Some(d) = r.poll_any(*now) {
                    out.push((d.to.0, d.from.0, d.payload, d.delivered_at));
                }
            }
            Op::AddEdge { src, dst, model: m } => {
                let _ = r.upsert_edge(Edge::new(*src, *dst), m.and_then(model));
            }
            Op::RemoveEdge { src, dst } => {
                let _ = r.remove_edge(Edge::new(*src, *dst));
            }
            Op::SetGraph { edges } => {
                let mut g = Graph::with_agents(AgentId::range(1, usize::from(N)));
                for (s, d) in edges {
                    let _ = g.add_edge(Edge::new(*s, *d));
                }
                r.set_graph(&g).unwrap();
            }
        }
    }
    out
}

/// Drains everything left, in time order, at each packet's due time.
fn drain_all(r: &mut Router<u64>, out: &mut Vec<(u16, u16, u64, Duration)>) {
    loop {
        while let Some(d) = r.poll_any(Duration::ZERO) {
            out.push((d.to.0, d.from.0, d.payload, d.delivered_at));
        }
        match r.poll_timeout() {
            Some(t) => {
                while let Some(d) = r.poll_any(t) {
                    out.push((d.to.0, d.from.0, d.payload, d.delivered_at));
                }
            }
            None => break,
        }
    }
}

fn any_model_opt(i: u8) -> Option<LinkModel> {
    Some(any_model(i))
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 128, ..ProptestConfig::default() })]

    #[test]
    fn same_seed_same_trace(
        seed in any::<u64>(),
        edges in edges_strategy(),
        ops in proptest::collection::vec(op(true), 0..200),
        small_fifo in any::<bool>(),
    ) {
        let cfg = RouterConfig {
            seed,
            fifo_capacity: if small_fifo { 2 } else { 64 },
            overflow: if small_fifo { OverflowPolicy::DropNewest } else { OverflowPolicy::DropOldest },
            max_in_flight: 16,
            ..RouterConfig::default()
        };
        let mut results = Vec::new();
        for _ in 0..2 {
            let log = Arc::new(Mutex::new(Vec::new()));
            let mut r = build(cfg.clone(), &edges, any_model_opt);
            r.set_trace(Some(record(&log)));
            r.schedule_partition(Partition {
                agents: [AgentId(1), AgentId(2)].into_iter().collect(),
                start: Duration::from_millis(20),
                end: Duration::from_millis(60),
            }).unwrap();
            let mut out = run(&mut r, &ops, any_model_opt);
            drain_all(&mut r, &mut out);
            let trace = log.lock().unwrap().clone();
            results.push((out, trace, r.stats()));
        }
        prop_assert_eq!(&results[0], &results[1]);
    }

    #[test]
    fn fifo_order_per_edge_on_ideal_and_fixed_delay(
        seed in any::<u64>(),
        edges in edges_strategy(),
        ops in proptest::collection::vec(op(false), 0..300),
        cap in 1usize..8,
        drop_oldest in any::<bool>(),
    ) {
        let cfg = RouterConfig {
            seed,
            fifo_capacity: cap,
            overflow: if drop_oldest { OverflowPolicy::DropOldest } else { OverflowPolicy::DropNewest },
            ..RouterConfig::default()
        };
        let mut r = build(cfg, &edges, ordered_model);
        let mut out = run(&mut r, &ops, ordered_model);
        // No edge was removed, so every edge balances on its own, with its queue depth.
        let s = r.stats();
        let mut waiting = 0;
        for (e, st) in r.all_edge_stats() {
            prop_assert_eq!(
                st.sent + st.duplicated,
                st.delivered + st.dropped_queue + st.dropped_model + st.dropped_in_flight
                    + st.queued as u64,
                "edge {}", e
            );
            prop_assert!(st.queued <= st.queued_max);
            waiting += st.queued;
        }
        prop_assert_eq!(waiting, s.in_flight + s.queued);
        drain_all(&mut r, &mut out);
        prop_assert!(r.all_edge_stats().all(|(_, st)| st.queued == 0));
        // Payloads grow with send order, so per (src, dst) they must arrive increasing.
        let mut last: BTreeMap<(u16, u16), u64> = BTreeMap::new();
        for (to, from, p, _) in out {
            if let Some(prev) = last.insert((from, to), p) {
                prop_assert!(prev < p, "{from}->{to}: {prev} then {p}");
            }
        }
    }

    #[test]
    fn every_packet_is_accounted_for(
        seed in any::<u64>(),
        edges in edges_strategy(),
        ops in proptest::collection::vec(op(true), 0..300),
        cap in 1usize..6,
        in_flight in 1usize..32,
    ) {
        let cfg = RouterConfig {
            seed,
            fifo_capacity: cap,
            max_in_flight: in_flight,
            ..RouterConfig::default()
        };
        let mut r = build(cfg, &edges, any_model_opt);
        // Fan-out as the test sees it: out-degree of the sender at each send.
        let mut expected_sent = 0u64;
        let mut delivered = 0u64;
        let mut now = Duration::ZERO;
        for (i, op) in ops.iter().enumerate() {
            match op {
                Op::Send { from, dt_us } => {
                    now += Duration::from_micros(*dt_us);
                    expected_sent += r.graph().out_neighbours(AgentId(*from)).count() as u64;
                    r.handle_packet(now, AgentId(*from), i as u64).unwrap();
                }
                other => delivered += step(&mut r, std::slice::from_ref(other), any_model_opt, &mut now).len() as u64,
            }
            let s = r.stats();
            prop_assert_eq!(s.unaccounted(), 0);
            prop_assert_eq!(s.sent, expected_sent);
            prop_assert_eq!(s.delivered, delivered);
            let per_agent: u64 = r.agents().map(|a| r.agent_stats(a).unwrap().delivered).sum();
            prop_assert_eq!(per_agent, delivered);
            for a in r.agents() {
                let st = r.agent_stats(a).unwrap();
                prop_assert_eq!(
                    st.addressed + st.duplicated,
                    st.delivered + st.dropped_queue + st.dropped_model + st.dropped_in_flight
                        + st.queue_depth as u64 + st.in_flight as u64,
                    "agent {}", a
                );
            }
        }
        let mut rest = Vec::new();
        drain_all(&mut r, &mut rest);
        let s = r.stats();
        prop_assert_eq!(s.unaccounted(), 0);
        prop_assert_eq!((s.in_flight, s.queued), (0, 0));
        prop_assert_eq!(
            s.sent + s.duplicated,
            s.delivered + s.dropped_queue + s.dropped_model + s.dropped_in_flight
        );
        for (_, e) in r.all_edge_stats() {
            // Edges that lived through the whole run balance on their own; a re-added edge
            // starts from zero, and what its predecessor carried is no longer its business.
            prop_assert!(e.delivered + e.dropped_queue + e.dropped_model + e.dropped_in_flight <= e.sent + e.duplicated);
        }
    }

    #[test]
    fn graph_changes_lose_and_duplicate_nothing(
        seed in any::<u64>(),
        edges in edges_strategy(),
        ops in proptest::collection::vec(op(true), 0..300),
    ) {
        // No lossy model and room for everything: every copy fanned out must arrive once.
        let cfg = RouterConfig { seed, fifo_capacity: 1024, ..RouterConfig::default() };
        let mut r = build(cfg, &edges, ordered_model);
        let mut expected: BTreeSet<(u16, u64)> = BTreeSet::new();
        let mut got: Vec<(u16, u16, u64, Duration)> = Vec::new();
        let mut now = Duration::ZERO;
        for (i, op) in ops.iter().enumerate() {
            if let Op::Send { from, dt_us } = op {
                now += Duration::from_micros(*dt_us);
                for dst in r.graph().out_neighbours(AgentId(*from)) {
                    expected.insert((dst.0, i as u64));
                }
                r.handle_packet(now, AgentId(*from), i as u64).unwrap();
            } else {
                got.extend(step(&mut r, std::slice::from_ref(op), ordered_model, &mut now));
            }
        }
        drain_all(&mut r, &mut got);
        let got_keys: Vec<(u16, u64)> = got.iter().map(|(to, _, p, _)| (*to, *p)).collect();
        let got_set: BTreeSet<(u16, u64)> = got_keys.iter().copied().collect();
        prop_assert_eq!(got_keys.len(), got_set.len(), "a packet was delivered twice");
        prop_assert_eq!(got_set, expected);
        let s = r.stats();
        prop_assert_eq!(s.dropped_queue + s.dropped_model + s.dropped_in_flight, 0);
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 512, ..ProptestConfig::default() })]

    /// Loaders never panic, whatever the text: they return a graph or a positioned error.
    #[test]
    fn loaders_never_panic(text in "[0-9 ,\\->#\\n\u{e9}x]{0,80}", first in any::<u16>()) {
        let _ = Graph::parse_edge_list(&text);
        let _ = Graph::parse_adjacency(&text, first);
    }

    #[test]
    fn loaders_never_panic_on_any_string(text in any::<String>()) {
        let _ = Graph::parse_edge_list(&text);
        let _ = Graph::parse_adjacency(&text, 1);
    }

    /// Whatever is printed parses back to the same graph.
    #[test]
    fn adjacency_print_parse_round_trip(edges in edges_strategy()) {
        let mut g = Graph::with_agents(AgentId::range(1, usize::from(N)));
        for (s, d, _) in edges {
            let _ = g.add_edge(Edge::new(s, d));
        }
        let text = g.display_matrix().to_string();
        prop_assert_eq!(Graph::parse_adjacency(&text, 1).unwrap(), g.clone());
        let list: String = g.edges().map(|e| format!("{e}\n")).collect();
        let back = Graph::parse_edge_list(&list).unwrap();
        prop_assert_eq!(back.edges().collect::<Vec<_>>(), g.edges().collect::<Vec<_>>());
        // Rows of L sum to zero.
        for row in g.laplacian() {
            prop_assert_eq!(row.iter().sum::<i64>(), 0);
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 128, ..ProptestConfig::default() })]

    /// With every kind of model but no graph change, each edge balances on its own, including
    /// copies in its custody (air or FIFO).
    #[test]
    fn per_edge_accounting_under_any_model(
        seed in any::<u64>(),
        edges in edges_strategy(),
        ops in proptest::collection::vec(op(false), 0..300),
        cap in 1usize..6,
        in_flight in 1usize..32,
    ) {
        let cfg = RouterConfig { seed, fifo_capacity: cap, max_in_flight: in_flight, ..RouterConfig::default() };
        let mut r = build(cfg, &edges, any_model_opt);
        let _ = run(&mut r, &ops, any_model_opt);
        let s = r.stats();
        let mut waiting = 0;
        for (e, st) in r.all_edge_stats() {
            prop_assert_eq!(
                st.sent + st.duplicated,
                st.delivered + st.dropped_queue + st.dropped_model + st.dropped_in_flight
                    + st.queued as u64,
                "edge {}", e
            );
            waiting += st.queued;
        }
        prop_assert_eq!(waiting, s.in_flight + s.queued);
    }
}
