//! Fan-out throughput of the ideal path on one core: every agent sends one packet, then every
//! agent drains its FIFO. Throughput is in deliveries (copies handed out by `poll_delivery`).
//!
//!     cargo bench -p netemu --bench router -- --warm-up-time 1 --measurement-time 3

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use netemu::{AgentId, Graph, LinkModel, Router, RouterConfig};
use std::hint::black_box;
use std::time::Duration;

/// What radiod routes: a computation packet's payload in a 30-byte inline buffer.
#[derive(Clone, Copy, Debug)]
struct Payload {
    len: u8,
    bytes: [u8; 30],
}

fn round(r: &mut Router<Payload>, ids: &[AgentId], now: Duration) -> u64 {
    let mut delivered = 0;
    for (i, id) in ids.iter().enumerate() {
        let p = Payload {
            len: 30,
            bytes: [i as u8; 30],
        };
        r.handle_packet(now, *id, p).expect("known agent");
    }
    for id in ids {
        while let Some(d) = r.poll_delivery(now, *id).expect("known agent") {
            // Touch the payload so the copy cannot be optimised away.
            black_box(d.payload.bytes[usize::from(d.payload.len) - 1]);
            delivered += 1;
        }
    }
    delivered
}

fn fan_out(c: &mut Criterion) {
    let mut group = c.benchmark_group("ideal_fan_out");
    let cases: Vec<(&str, Graph, Vec<AgentId>)> = {
        let r64 = AgentId::range(1, 64);
        let k16 = AgentId::range(1, 16);
        vec![
            ("ring_64", Graph::ring(&r64).expect("ring"), r64.clone()),
            ("complete_16", Graph::complete(&k16).expect("k16"), k16),
            ("complete_64", Graph::complete(&r64).expect("k64"), r64),
        ]
    };
    for (name, graph, ids) in cases {
        let mut r: Router<Payload> =
            Router::with_graph(RouterConfig::default(), &graph).expect("router");
        let per_round = round(&mut r, &ids, Duration::ZERO);
        assert_eq!(per_round, graph.edge_count() as u64);
        group.throughput(Throughput::Elements(per_round));
        let mut t = 0u64;
        group.bench_function(BenchmarkId::from_parameter(name), |b| {
            b.iter(|| {
                t += 1_000;
                round(&mut r, &ids, Duration::from_nanos(t))
            })
        });
        let _ = black_box(r.stats().unaccounted());
    }
    group.finish();
}

/// For scale: the modelled path (delay, jitter, loss, so every copy goes through the PRNG and
/// the air heap). Throughput is in copies sent; about 10% of them are lost.
fn modelled(c: &mut Criterion) {
    let mut group = c.benchmark_group("modelled_fan_out");
    let ids = AgentId::range(1, 16);
    let graph = Graph::complete(&ids).expect("k16");
    let mut r: Router<Payload> =
        Router::with_graph(RouterConfig::default(), &graph).expect("router");
    for e in graph.edges() {
        let m = LinkModel {
            delay: Duration::from_millis(1),
            jitter: Duration::from_micros(500),
            ..LinkModel::lossy(0.1)
        };
        r.set_link(e, Some(m)).expect("valid model");
    }
    group.throughput(Throughput::Elements(graph.edge_count() as u64));
    let mut t = Duration::ZERO;
    group.bench_function(
        BenchmarkId::from_parameter("complete_16_delay_jitter_loss"),
        |b| {
            b.iter(|| {
                for (i, id) in ids.iter().enumerate() {
                    let p = Payload {
                        len: 30,
                        bytes: [i as u8; 30],
                    };
                    r.handle_packet(t, *id, p).expect("known agent");
                }
                t += Duration::from_millis(2);
                let mut n = 0u64;
                while let Some(d) = r.poll_any(t) {
                    black_box(d.payload.bytes[usize::from(d.payload.len) - 1]);
                    n += 1;
                }
                n
            })
        },
    );
    group.finish();
}

criterion_group!(benches, fan_out, modelled);
criterion_main!(benches);
