//! Decode and encode throughput over a mix of the packets a swarm ground station handles most:
//! setpoints and positions going up, log data and computation traffic coming down.
//!
//!     cargo bench -p crtp --bench codec

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use crtp::{Direction, Message};
use std::hint::black_box;

fn packets() -> Vec<(&'static str, Direction, Vec<u8>)> {
    let hex = |s: &str| -> Vec<u8> {
        (0..s.len())
            .step_by(2)
            .map(|i| u8::from_str_radix(&s[i..i + 2], 16).unwrap())
            .collect()
    };
    let mut thesis_setpoint = vec![0xC1];
    for v in [1.0f32, -0.5, -1.0, 0.25] {
        thesis_setpoint.extend_from_slice(&v.to_le_bytes());
    }
    thesis_setpoint.extend_from_slice(&50000u16.to_le_bytes());
    thesis_setpoint.push(0);
    let mut comp = vec![0xB1, 0x01, 0x02];
    for v in [0.1f32, 0.2, -0.3, 0.0, 0.01, -0.02, 1.7] {
        comp.extend_from_slice(&v.to_le_bytes());
    }
    let mut position = vec![0x7C, 0x07];
    for v in [1.0f32, 2.0, 0.5, 90.0] {
        position.extend_from_slice(&v.to_le_bytes());
    }
    vec![
        (
            "rpyt",
            Direction::Uplink,
            hex("3c0000803f000000c00000000050c3"),
        ),
        ("generic_position", Direction::Uplink, position),
        (
            "extpos_packed_4",
            Direction::Uplink,
            hex("6e01e8030000f40102d0070000f40103b80b0000f40104a00f0000f401"),
        ),
        (
            "log_data",
            Direction::Downlink,
            hex("5201102700cdcccc3dcdcc4c3e9a99993e0000803f"),
        ),
        (
            "param_read_reply",
            Direction::Downlink,
            hex("2d0500000000c03f"),
        ),
        ("thesis_setpoint", Direction::Uplink, thesis_setpoint),
        ("computation_data", Direction::Downlink, comp),
        ("null", Direction::Downlink, hex("f3")),
    ]
}

fn bench(c: &mut Criterion) {
    let pkts = packets();
    let mut g = c.benchmark_group("decode");
    g.throughput(Throughput::Elements(1));
    for (name, dir, bytes) in &pkts {
        assert!(Message::decode(*dir, bytes).is_ok(), "{name} must decode");
        g.bench_with_input(BenchmarkId::from_parameter(name), bytes, |b, bytes| {
            b.iter(|| Message::decode(*dir, black_box(bytes)))
        });
    }
    g.finish();

    let mut g = c.benchmark_group("encode");
    g.throughput(Throughput::Elements(1));
    for (name, dir, bytes) in &pkts {
        let msg = Message::decode(*dir, bytes).unwrap();
        g.bench_with_input(BenchmarkId::from_parameter(name), &msg, |b, msg| {
            b.iter(|| black_box(msg).to_bytes())
        });
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
