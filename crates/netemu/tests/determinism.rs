//! A golden replay: one fixed scenario exercising every link model, hashed field by field. The
//! hash must never change, on any platform or toolchain: if it does, a seed no longer replays
//! the runs recorded with it. Change the constant only on purpose, and say why in the commit.

use netemu::{
    AgentId, Bandwidth, DropReason, GilbertElliott, Graph, LinkModel, Loss, Partition, Router,
    RouterConfig, TraceEvent,
};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

struct Fnv(u64);
impl Fnv {
    fn eat(&mut self, v: u64) {
        for b in v.to_le_bytes() {
            self.0 ^= u64::from(b);
            self.0 = self.0.wrapping_mul(0x0000_0100_0000_01B3);
        }
    }
}

fn reason_code(r: DropReason) -> u64 {
    match r {
        DropReason::QueueFull => 1,
        DropReason::Loss => 2,
        DropReason::Partition => 3,
        DropReason::Backlog => 4,
        DropReason::InFlightLimit => 5,
    }
}

fn scenario(seed: u64) -> (u64, u64) {
    let ids = AgentId::range(1, 6);
    let mut r: Router<u32> = Router::with_graph(
        RouterConfig {
            seed,
            fifo_capacity: 3,
            max_in_flight: 90,
            ..RouterConfig::default()
        },
        &Graph::complete(&ids).unwrap(),
    )
    .unwrap();
    r.set_packet_len(|_| 30);
    let models = [
        LinkModel::delay(Duration::from_millis(3)),
        LinkModel {
            delay: Duration::from_millis(1),
            jitter: Duration::from_millis(4),
            reorder: true,
            ..LinkModel::lossy(0.1)
        },
        LinkModel {
            loss: Loss::GilbertElliott(GilbertElliott {
                p_good_to_bad: 0.1,
                p_bad_to_good: 0.4,
                loss_good: 0.02,
                loss_bad: 0.7,
            }),
            duplicate: 0.1,
            jitter: Duration::from_micros(800),
            ..LinkModel::default()
        },
        LinkModel {
            bandwidth: Some(Bandwidth {
                max_backlog: Duration::from_millis(100),
                ..Bandwidth::bytes_per_sec(6_000, 60)
            }),
            ..LinkModel::default()
        },
    ];
    let edges: Vec<_> = r.graph().edges().collect();
    for (i, e) in edges.iter().enumerate() {
        if i % 5 != 4 {
            r.set_link(*e, Some(models[i % 4].clone())).unwrap();
        }
    }
    r.schedule_partition(Partition {
        agents: [AgentId(2), AgentId(5)].into_iter().collect(),
        start: Duration::from_millis(300),
        end: Duration::from_millis(450),
    })
    .unwrap();
    let hash = Arc::new(AtomicU64::new(0xCBF2_9CE4_8422_2325u64));
    let sink = hash.clone();
    r.set_trace(Some(Box::new(move |e: &TraceEvent<'_, u32>| {
        let mut h = Fnv(sink.load(Ordering::Relaxed));
        let ns = |d: Duration| d.as_nanos() as u64;
        match *e {
            TraceEvent::Sent {
                at,
                from,
                to,
                payload,
            } => {
                h.eat(1);
                h.eat(ns(at));
                h.eat(u64::from(from.0));
                for a in to {
                    h.eat(u64::from(a.0));
                }
                h.eat(u64::from(*payload));
            }
            TraceEvent::Duplicated { at, edge } => {
                h.eat(2);
                h.eat(ns(at));
                h.eat(u64::from(edge.src.0) << 16 | u64::from(edge.dst.0));
            }
            TraceEvent::Dropped {
                at,
                edge,
                reason,
                payload,
            } => {
                h.eat(3);
                h.eat(ns(at));
                h.eat(u64::from(edge.src.0) << 16 | u64::from(edge.dst.0));
                h.eat(reason_code(reason));
                h.eat(u64::from(*payload));
            }
            TraceEvent::Delivered {
                at,
                edge,
                sent_at,
                payload,
            } => {
                h.eat(4);
                h.eat(ns(at));
                h.eat(u64::from(edge.src.0) << 16 | u64::from(edge.dst.0));
                h.eat(ns(sent_at));
                h.eat(u64::from(*payload));
            }
        }
        sink.store(h.0, Ordering::Relaxed);
    })));
    let mut payload = 0u32;
    for step in 0..1000u64 {
        let now = Duration::from_millis(step);
        for a in &ids {
            if (step + u64::from(a.0)) % 3 == 0 {
                r.handle_packet(now, *a, payload).unwrap();
                payload += 1;
            }
        }
        if step % 2 == 0 {
            while r.poll_any(now).is_some() {}
        }
    }
    while let Some(t) = r.poll_timeout() {
        while r.poll_any(t).is_some() {}
    }
    while r.poll_any(Duration::MAX).is_some() {}
    (hash.load(Ordering::Relaxed), r.stats().delivered)
}

#[test]
fn golden_trace_hash() {
    let (h, delivered) = scenario(0x5EED);
    assert_eq!(scenario(0x5EED), (h, delivered));
    assert_ne!(
        scenario(0x5EEE).0,
        h,
        "a different seed should give a different run"
    );
    println!("golden hash {h:#018x}, {delivered} deliveries");
    assert_eq!((h, delivered), (GOLDEN_HASH, GOLDEN_DELIVERED));
}

const GOLDEN_HASH: u64 = 0x7692_036b_91e0_befd;
const GOLDEN_DELIVERED: u64 = 6406;
