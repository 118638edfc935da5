use super::*;
use crate::model::{Bandwidth, GilbertElliott, Loss, RateUnit};
use std::sync::{Arc, Mutex};

const T0: Duration = Duration::ZERO;

fn ms(v: u64) -> Duration {
    Duration::from_millis(v)
}

fn a(v: u16) -> AgentId {
    AgentId(v)
}

fn router(cfg: RouterConfig, edges: &str) -> Router<u32> {
    Router::with_graph(cfg, &Graph::parse_edge_list(edges).unwrap()).unwrap()
}

fn drain(r: &mut Router<u32>, now: Duration, to: AgentId) -> Vec<u32> {
    let mut v = Vec::new();
    while let Some(d) = r.poll_delivery(now, to).unwrap() {
        v.push(d.payload);
    }
    v
}

#[test]
fn fan_out_to_every_out_neighbour_in_fifo_order() {
    let mut r = router(RouterConfig::default(), "1 2\n1 3\n2 1");
    for p in 0..5 {
        r.handle_packet(T0, a(1), p).unwrap();
    }
    assert_eq!(drain(&mut r, T0, a(2)), vec![0, 1, 2, 3, 4]);
    assert_eq!(drain(&mut r, T0, a(3)), vec![0, 1, 2, 3, 4]);
    assert_eq!(drain(&mut r, T0, a(1)), Vec::<u32>::new());
    assert_eq!(r.poll_timeout(), None);
    let s = r.stats();
    assert_eq!(
        (s.packets, s.sent, s.delivered, s.unaccounted()),
        (5, 10, 10, 0)
    );
}

#[test]
fn delivery_carries_source_and_times() {
    let mut r = router(RouterConfig::default(), "1 2");
    r.handle_packet(ms(3), a(1), 9).unwrap();
    let d = r.poll_delivery(ms(5), a(2)).unwrap().unwrap();
    assert_eq!(
        d,
        Delivery {
            from: a(1),
            to: a(2),
            payload: 9,
            sent_at: ms(3),
            delivered_at: ms(5)
        }
    );
    let st = r.edge_stats(Edge::new(1, 2)).unwrap();
    assert_eq!(st.latency.min(), Some(ms(2)));
    assert_eq!(st.latency.max(), Some(ms(2)));
    assert_eq!(st.latency.mean(), Some(ms(2)));
}

#[test]
fn drop_oldest_counts_and_keeps_newest() {
    let cfg = RouterConfig {
        fifo_capacity: 3,
        ..RouterConfig::default()
    };
    let mut r = router(cfg, "1 2");
    for p in 0..5 {
        r.handle_packet(T0, a(1), p).unwrap();
    }
    let st = r.agent_stats(a(2)).unwrap();
    assert_eq!(
        (st.dropped_queue, st.queue_depth, st.queue_depth_max),
        (2, 3, 3)
    );
    assert_eq!(r.edge_stats(Edge::new(1, 2)).unwrap().dropped_queue, 2);
    assert_eq!(drain(&mut r, T0, a(2)), vec![2, 3, 4]);
    assert_eq!(r.stats().unaccounted(), 0);
}

#[test]
fn drop_newest_rejects_arrivals() {
    let cfg = RouterConfig {
        fifo_capacity: 3,
        overflow: OverflowPolicy::DropNewest,
        ..RouterConfig::default()
    };
    let mut r = router(cfg, "1 2");
    for p in 0..5 {
        r.handle_packet(T0, a(1), p).unwrap();
    }
    assert_eq!(r.stats().dropped_queue, 2);
    assert_eq!(drain(&mut r, T0, a(2)), vec![0, 1, 2]);
}

#[test]
fn errors_are_typed_and_change_nothing() {
    let mut r = router(RouterConfig::default(), "1 2");
    assert_eq!(r.handle_packet(T0, a(9), 0), Err(Error::UnknownAgent(a(9))));
    assert_eq!(r.poll_delivery(T0, a(9)), Err(Error::UnknownAgent(a(9))));
    assert_eq!(r.add_edge(Edge::new(1, 1)), Err(Error::SelfLoop(a(1))));
    assert_eq!(
        r.add_edge(Edge::new(1, 2)),
        Err(Error::DuplicateEdge(Edge::new(1, 2)))
    );
    assert_eq!(r.add_edge(Edge::new(1, 7)), Err(Error::UnknownAgent(a(7))));
    assert_eq!(
        r.remove_edge(Edge::new(2, 1)),
        Err(Error::UnknownEdge(Edge::new(2, 1)))
    );
    assert_eq!(r.add_agent(a(1)), Err(Error::DuplicateAgent(a(1))));
    assert!(matches!(
        r.set_link(Edge::new(1, 2), Some(LinkModel::lossy(2.0))),
        Err(Error::InvalidModel(_))
    ));
    assert_eq!(r.link_model(Edge::new(1, 2)), None);
    for bad in [0, MAX_FIFO_CAPACITY + 1, usize::MAX] {
        assert!(Router::<u8>::new(RouterConfig {
            fifo_capacity: bad,
            ..RouterConfig::default()
        })
        .is_err());
        assert!(r.set_fifo_capacity(a(1), bad).is_err());
    }
    r.set_trace_buffer(usize::MAX); // grows on demand, never preallocates
    r.handle_packet(T0, a(1), 0).unwrap();
    assert!(r.poll_trace().is_some());
    let mut small = Router::<u8>::new(RouterConfig {
        max_agents: 2,
        max_edges: 1,
        ..RouterConfig::default()
    })
    .unwrap();
    small.add_agent(a(1)).unwrap();
    small.add_agent(a(2)).unwrap();
    assert_eq!(small.add_agent(a(3)), Err(Error::TooManyAgents { max: 2 }));
    small.add_edge(Edge::new(1, 2)).unwrap();
    assert_eq!(
        small.add_edge(Edge::new(2, 1)),
        Err(Error::TooManyEdges { max: 1 })
    );
    let big = Graph::complete(&AgentId::range(1, 3)).unwrap();
    assert_eq!(small.set_graph(&big), Err(Error::TooManyAgents { max: 2 }));
    assert_eq!(small.graph().edge_count(), 1);
}

#[test]
fn fixed_delay_is_exact_and_poll_timeout_reports_it() {
    let mut r = router(RouterConfig::default(), "1 2");
    r.set_link(Edge::new(1, 2), Some(LinkModel::delay(ms(10))))
        .unwrap();
    r.handle_packet(ms(1), a(1), 1).unwrap();
    r.handle_packet(ms(2), a(1), 2).unwrap();
    assert_eq!(r.poll_timeout(), Some(ms(11)));
    assert_eq!(r.in_flight(), 2);
    assert_eq!(r.poll_delivery(ms(10), a(2)).unwrap(), None);
    let d = r.poll_delivery(ms(11), a(2)).unwrap().unwrap();
    assert_eq!((d.payload, d.sent_at), (1, ms(1)));
    assert_eq!(r.poll_timeout(), Some(ms(12)));
    assert_eq!(r.poll_delivery(ms(11), a(2)).unwrap(), None);
    assert_eq!(drain(&mut r, ms(12), a(2)), vec![2]);
    assert_eq!(r.poll_timeout(), None);
    let st = r.agent_stats(a(2)).unwrap();
    assert_eq!(st.latency.min(), Some(ms(10)));
    assert_eq!(st.latency.max(), Some(ms(10)));
}

#[test]
fn jitter_stays_in_bounds_and_keeps_order_unless_reorder() {
    for reorder in [false, true] {
        let mut r = router(RouterConfig::default(), "1 2");
        let model = LinkModel {
            delay: ms(5),
            jitter: ms(4),
            reorder,
            ..LinkModel::default()
        };
        r.set_link(Edge::new(1, 2), Some(model)).unwrap();
        let mut got = Vec::new();
        let mut t = Duration::ZERO;
        // Deliver everything due before `until`, each at its exact due time.
        let mut run_until = |r: &mut Router<u32>, until: Duration, got: &mut Vec<u32>| {
            while let Some(next) = r.poll_timeout().filter(|n| *n <= until) {
                t = next;
                while let Some(d) = r.poll_delivery(next, a(2)).unwrap() {
                    let lat = d.delivered_at - d.sent_at;
                    // Held behind an earlier packet, a packet still waits at most delay +
                    // jitter: the earlier one was sent before it.
                    assert!(lat >= ms(5) && lat <= ms(9), "{lat:?}");
                    got.push(d.payload);
                }
            }
        };
        for p in 0..200 {
            run_until(&mut r, ms(u64::from(p)), &mut got);
            r.handle_packet(ms(u64::from(p)), a(1), p).unwrap();
        }
        run_until(&mut r, Duration::MAX, &mut got);
        let t = t.as_millis();
        assert!(t >= 199 + 5);
        assert_eq!(got.len(), 200);
        let sorted = got.windows(2).all(|w| w[0] < w[1]);
        assert_eq!(sorted, !reorder, "reorder = {reorder}");
        let st = r.edge_stats(Edge::new(1, 2)).unwrap();
        assert!(st.latency.max().unwrap() > st.latency.min().unwrap());
    }
}

#[test]
fn bernoulli_loss_rate_is_near_p() {
    let mut r = router(
        RouterConfig {
            seed: 7,
            ..RouterConfig::default()
        },
        "1 2",
    );
    r.set_link(Edge::new(1, 2), Some(LinkModel::lossy(0.3)))
        .unwrap();
    let n = 20_000;
    for p in 0..n {
        r.handle_packet(T0, a(1), p).unwrap();
        let _ = r.poll_delivery(T0, a(2)).unwrap();
    }
    let st = r.edge_stats(Edge::new(1, 2)).unwrap();
    let rate = st.dropped_model as f64 / f64::from(n);
    assert!((rate - 0.3).abs() < 0.015, "loss rate {rate}");
    assert_eq!(st.delivered + st.dropped_model, u64::from(n));
    assert_eq!(r.stats().unaccounted(), 0);
}

#[test]
fn gilbert_elliott_all_bad_loses_everything_once_bad() {
    let mut r = router(RouterConfig::default(), "1 2");
    let ge = GilbertElliott {
        p_good_to_bad: 1.0,
        p_bad_to_good: 0.0,
        loss_good: 0.0,
        loss_bad: 1.0,
    };
    r.set_link(
        Edge::new(1, 2),
        Some(LinkModel {
            loss: Loss::GilbertElliott(ge),
            ..LinkModel::default()
        }),
    )
    .unwrap();
    for p in 0..10 {
        r.handle_packet(T0, a(1), p).unwrap();
    }
    assert_eq!(r.edge_stats(Edge::new(1, 2)).unwrap().dropped_model, 10);
}

#[test]
fn duplication_is_counted_and_delivered() {
    let mut r = router(RouterConfig::default(), "1 2");
    r.set_link(
        Edge::new(1, 2),
        Some(LinkModel {
            duplicate: 1.0,
            ..LinkModel::default()
        }),
    )
    .unwrap();
    for p in 0..3 {
        r.handle_packet(T0, a(1), p).unwrap();
    }
    assert_eq!(drain(&mut r, T0, a(2)), vec![0, 0, 1, 1, 2, 2]);
    let st = r.edge_stats(Edge::new(1, 2)).unwrap();
    assert_eq!((st.sent, st.duplicated, st.delivered), (3, 3, 6));
    assert_eq!(r.agent_stats(a(2)).unwrap().duplicated, 3);
    assert_eq!(r.stats().unaccounted(), 0);

    let mut half = router(RouterConfig::default(), "1 2");
    half.set_link(
        Edge::new(1, 2),
        Some(LinkModel {
            duplicate: 0.25,
            ..LinkModel::default()
        }),
    )
    .unwrap();
    for p in 0..8000 {
        half.handle_packet(T0, a(1), p).unwrap();
        drain(&mut half, T0, a(2));
    }
    let d = half.edge_stats(Edge::new(1, 2)).unwrap().duplicated as f64 / 8000.0;
    assert!((d - 0.25).abs() < 0.02, "dup rate {d}");
}

#[test]
fn bandwidth_cap_spaces_packets() {
    let mut r = router(RouterConfig::default(), "1 2");
    // 100 bytes/s, 30-byte packets: one packet every 300 ms after the first (burst of 30 bytes).
    r.set_packet_len(|_| 30);
    r.set_link(
        Edge::new(1, 2),
        Some(LinkModel {
            bandwidth: Some(Bandwidth {
                unit: RateUnit::Bytes,
                rate: 100,
                burst: 30,
                max_backlog: Duration::from_secs(10),
            }),
            ..LinkModel::default()
        }),
    )
    .unwrap();
    for p in 0..4 {
        r.handle_packet(T0, a(1), p).unwrap();
    }
    let mut arrivals = Vec::new();
    arrivals.extend(r.poll_delivery(T0, a(2)).unwrap().map(|_| T0));
    while let Some(t) = r.poll_timeout() {
        while let Some(d) = r.poll_delivery(t, a(2)).unwrap() {
            arrivals.push(d.delivered_at);
        }
    }
    assert_eq!(arrivals, vec![ms(0), ms(300), ms(600), ms(900)]);
}

#[test]
fn bandwidth_backlog_drops_are_model_drops() {
    let mut r = router(RouterConfig::default(), "1 2");
    r.set_link(
        Edge::new(1, 2),
        Some(LinkModel {
            bandwidth: Some(Bandwidth {
                max_backlog: ms(50),
                ..Bandwidth::packets_per_sec(100)
            }),
            ..LinkModel::default()
        }),
    )
    .unwrap();
    for p in 0..10 {
        r.handle_packet(T0, a(1), p).unwrap();
    }
    // Departures at 0, 10, ..., 50 ms fit; the other four would wait too long.
    assert_eq!(r.edge_stats(Edge::new(1, 2)).unwrap().dropped_model, 4);
    assert_eq!(r.stats().unaccounted(), 0);
}

#[test]
fn partition_cuts_only_inside_its_window() {
    let mut r = router(RouterConfig::default(), "1 2\n2 1\n2 3\n3 2");
    let id = r
        .schedule_partition(Partition {
            agents: [a(3)].into_iter().collect(),
            start: ms(10),
            end: ms(20),
        })
        .unwrap();
    for t in [5, 10, 15, 19, 20, 25] {
        r.handle_packet(ms(t), a(2), t as u32).unwrap();
    }
    // Agent 1 is on the same side as 2: gets everything; agent 3 misses [10, 20).
    assert_eq!(drain(&mut r, ms(30), a(1)), vec![5, 10, 15, 19, 20, 25]);
    assert_eq!(drain(&mut r, ms(30), a(3)), vec![5, 20, 25]);
    assert_eq!(r.edge_stats(Edge::new(2, 3)).unwrap().dropped_model, 3);
    // Expired partitions are forgotten.
    assert_eq!(r.cancel_partition(id), Err(Error::UnknownPartition(0)));
    let id2 = r
        .schedule_partition(Partition {
            agents: [a(1)].into_iter().collect(),
            start: ms(40),
            end: ms(50),
        })
        .unwrap();
    r.cancel_partition(id2).unwrap();
    r.handle_packet(ms(45), a(2), 45).unwrap();
    assert_eq!(drain(&mut r, ms(45), a(1)), vec![45]);
    assert!(r
        .schedule_partition(Partition {
            agents: [a(9)].into_iter().collect(),
            start: T0,
            end: ms(1),
        })
        .is_err());
}

#[test]
fn in_flight_cap_drops_and_counts() {
    let cfg = RouterConfig {
        max_in_flight: 2,
        ..RouterConfig::default()
    };
    let mut r = router(cfg, "1 2");
    r.set_link(Edge::new(1, 2), Some(LinkModel::delay(ms(1))))
        .unwrap();
    for p in 0..5 {
        r.handle_packet(T0, a(1), p).unwrap();
    }
    assert_eq!(r.in_flight(), 2);
    assert_eq!(r.stats().dropped_in_flight, 3);
    assert_eq!(r.edge_stats(Edge::new(1, 2)).unwrap().dropped_in_flight, 3);
    assert_eq!(drain(&mut r, ms(1), a(2)), vec![0, 1]);
}

#[test]
fn removed_edge_still_delivers_what_it_carried() {
    let mut r = router(RouterConfig::default(), "1 2\n1 3");
    r.set_link(Edge::new(1, 2), Some(LinkModel::delay(ms(5))))
        .unwrap();
    r.handle_packet(T0, a(1), 1).unwrap();
    r.remove_edge(Edge::new(1, 2)).unwrap();
    r.remove_edge(Edge::new(1, 3)).unwrap();
    // Reuse the freed slots for new edges: old packets must not touch their counters.
    r.add_edge(Edge::new(2, 3)).unwrap();
    r.add_edge(Edge::new(3, 2)).unwrap();
    r.handle_packet(ms(1), a(1), 2).unwrap(); // no out-neighbours now
    assert_eq!(drain(&mut r, ms(1), a(3)), vec![1]);
    assert_eq!(drain(&mut r, ms(5), a(2)), vec![1]);
    for e in [Edge::new(2, 3), Edge::new(3, 2)] {
        assert_eq!(r.edge_stats(e).unwrap(), &EdgeStats::default());
    }
    let s = r.stats();
    assert_eq!(
        (s.packets, s.sent, s.delivered, s.unaccounted()),
        (2, 2, 2, 0)
    );
}

#[test]
fn set_graph_keeps_common_edges_and_their_models() {
    let mut r = router(RouterConfig::default(), "1 2\n2 3");
    r.set_link(Edge::new(1, 2), Some(LinkModel::delay(ms(1))))
        .unwrap();
    r.handle_packet(T0, a(1), 0).unwrap();
    let g = Graph::parse_edge_list("1 2\n3 4").unwrap();
    r.set_graph(&g).unwrap();
    assert_eq!(r.graph(), {
        let mut want = g.clone();
        want.add_agent(a(3));
        want
    });
    assert_eq!(
        r.link_model(Edge::new(1, 2)),
        Some(&LinkModel::delay(ms(1)))
    );
    assert_eq!(r.edge_stats(Edge::new(1, 2)).unwrap().sent, 1);
    assert!(!r.has_edge(Edge::new(2, 3)));
    r.upsert_edge(Edge::new(1, 2), None).unwrap();
    assert_eq!(r.link_model(Edge::new(1, 2)), None);
    r.upsert_edge(Edge::new(4, 1), Some(LinkModel::lossy(0.5)))
        .unwrap();
    assert!(r.link_model(Edge::new(4, 1)).is_some());
}

#[test]
fn poll_any_is_round_robin_by_id() {
    let mut r = router(RouterConfig::default(), "1 2\n1 3\n1 4");
    for p in 0..2 {
        r.handle_packet(T0, a(1), p).unwrap();
    }
    let got: Vec<(u16, u32)> = std::iter::from_fn(|| r.poll_any(T0))
        .map(|d| (d.to.0, d.payload))
        .collect();
    assert_eq!(got, vec![(2, 0), (3, 0), (4, 0), (2, 1), (3, 1), (4, 1)]);
}

#[test]
fn time_never_goes_backwards() {
    let mut r = router(RouterConfig::default(), "1 2");
    r.set_link(Edge::new(1, 2), Some(LinkModel::delay(ms(10))))
        .unwrap();
    r.handle_packet(ms(100), a(1), 1).unwrap();
    // An earlier `now` is taken as 100 ms: the packet was sent at 100 and is due at 110.
    r.handle_packet(ms(50), a(1), 2).unwrap();
    assert_eq!(r.poll_delivery(ms(60), a(2)).unwrap(), None);
    let d = r.poll_delivery(ms(110), a(2)).unwrap().unwrap();
    assert_eq!(d.sent_at, ms(100));
}

#[test]
fn trace_sees_sends_drops_duplicates_and_deliveries() {
    #[derive(Debug, PartialEq)]
    enum Ev {
        Sent(u16, Vec<u16>, u32),
        Dup(Edge),
        Drop(Edge, DropReason, u32),
        Del(Edge, u32),
    }
    let log = Arc::new(Mutex::new(Vec::new()));
    let sink = log.clone();
    let mut r = router(
        RouterConfig {
            fifo_capacity: 1,
            ..RouterConfig::default()
        },
        "1 2\n1 3",
    );
    r.set_link(
        Edge::new(1, 3),
        Some(LinkModel {
            duplicate: 1.0,
            ..LinkModel::default()
        }),
    )
    .unwrap();
    r.set_trace(Some(Box::new(move |e: &TraceEvent<'_, u32>| {
        sink.lock().unwrap().push(match *e {
            TraceEvent::Sent {
                from, to, payload, ..
            } => Ev::Sent(from.0, to.iter().map(|a| a.0).collect(), *payload),
            TraceEvent::Duplicated { edge, .. } => Ev::Dup(edge),
            TraceEvent::Dropped {
                edge,
                reason,
                payload,
                ..
            } => Ev::Drop(edge, reason, *payload),
            TraceEvent::Delivered { edge, payload, .. } => Ev::Del(edge, *payload),
        })
    })));
    r.handle_packet(T0, a(1), 5).unwrap();
    assert_eq!(
        r.poll_delivery(T0, a(2)).unwrap().map(|d| d.payload),
        Some(5)
    );
    let e12 = Edge::new(1, 2);
    let e13 = Edge::new(1, 3);
    assert_eq!(
        *log.lock().unwrap(),
        vec![
            Ev::Sent(1, vec![2, 3], 5),
            Ev::Dup(e13),
            // FIFO of 3 holds one: the first copy is evicted by its duplicate.
            Ev::Drop(e13, DropReason::QueueFull, 5),
            Ev::Del(e12, 5),
        ]
    );
    r.set_trace(None);
    r.handle_packet(T0, a(1), 6).unwrap();
    assert_eq!(log.lock().unwrap().len(), 4);
}

#[test]
fn histogram_quantiles_through_router() {
    let mut r = router(RouterConfig::default(), "1 2");
    for i in 0..100u64 {
        r.handle_packet(Duration::from_micros(i * 1000), a(1), 0)
            .unwrap();
        // 99 packets wait 0, one waits 5 ms.
        let wait = if i == 50 { 5_000 } else { 0 };
        r.poll_delivery(Duration::from_micros(i * 1000 + wait), a(2))
            .unwrap();
    }
    let l = &r.agent_stats(a(2)).unwrap().latency;
    assert_eq!(l.p50(), Some(Duration::from_micros(1)));
    assert_eq!(l.p99(), Some(Duration::from_micros(1)));
    assert_eq!(l.quantile(1.0), Some(ms(5)));
}

#[test]
fn trace_buffer_drops_oldest_and_counts() {
    let mut r = router(RouterConfig::default(), "1 2");
    r.set_trace_buffer(3);
    r.handle_packet(ms(1), a(1), 10).unwrap();
    r.handle_packet(ms(2), a(1), 11).unwrap();
    assert!(r.poll_delivery(ms(3), a(2)).unwrap().is_some());
    assert!(r.poll_delivery(ms(3), a(2)).unwrap().is_some());
    // Four events into a buffer of three: the first send is gone, and counted.
    assert_eq!(r.stats().trace_dropped, 1);
    let recs: Vec<_> = std::iter::from_fn(|| r.poll_trace()).collect();
    let e = Edge::new(1, 2);
    assert_eq!(
        recs,
        vec![
            TraceRecord::Sent {
                at: ms(2),
                from: a(1),
                to: vec![a(2)],
                payload: 11
            },
            TraceRecord::Delivered {
                at: ms(3),
                edge: e,
                sent_at: ms(1),
                payload: 10
            },
            TraceRecord::Delivered {
                at: ms(3),
                edge: e,
                sent_at: ms(2),
                payload: 11
            },
        ]
    );
    r.set_trace_buffer(0);
    r.handle_packet(ms(4), a(1), 12).unwrap();
    assert_eq!(r.poll_trace(), None);
}

#[test]
fn per_agent_fifo_capacity_shrinks_by_policy() {
    for (policy, kept) in [
        (OverflowPolicy::DropOldest, vec![3, 4]),
        (OverflowPolicy::DropNewest, vec![0, 1]),
    ] {
        let cfg = RouterConfig {
            overflow: policy,
            ..RouterConfig::default()
        };
        let mut r = router(cfg, "1 2\n1 3");
        for p in 0..5 {
            r.handle_packet(T0, a(1), p).unwrap();
        }
        r.set_fifo_capacity(a(2), 2).unwrap();
        assert_eq!(r.agent_stats(a(2)).unwrap().dropped_queue, 3);
        assert_eq!(drain(&mut r, T0, a(2)), kept);
        assert_eq!(drain(&mut r, T0, a(3)).len(), 5);
        for p in 0..5 {
            r.handle_packet(T0, a(1), p).unwrap();
        }
        assert_eq!(r.queued(a(2)).unwrap(), 2);
        assert_eq!(r.stats().unaccounted(), 0);
        assert!(r.set_fifo_capacity(a(2), 0).is_err());
        assert_eq!(r.set_fifo_capacity(a(9), 1), Err(Error::UnknownAgent(a(9))));
    }
}

#[test]
fn router_is_send() {
    fn send<T: Send>() {}
    send::<Router<[u8; 30]>>();
}
