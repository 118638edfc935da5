//! One simulated second of 1, 10 and 50 hovering vehicles **with the C firmware in the loop**:
//! physics and every sensor at 1 kHz, the firmware's 500 Hz stabilizer step (PID, table 7.1)
//! on each IMU sample, and the ground station's 100 Hz mocap feed through port 12 ch 0
//! ([`sim::firmware::Scenario`]). The real-time factor is simulated seconds per wall second.
//!
//!     cargo bench -p sim --bench firmware -- --warm-up-time 1 --measurement-time 3

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use sim::firmware::{FirmwareConfig, Scenario};
use sim::{SimTime, Vec3, WorldConfig};
use std::time::Instant;

fn hovering(n: usize) -> Scenario {
    let cfg = WorldConfig {
        vehicle_count: n,
        seed: 1,
        ..WorldConfig::default()
    };
    let mut s = Scenario::new(cfg, |_| FirmwareConfig::default()).unwrap();
    for i in 0..n {
        let p = s.world().truth(i).unwrap().body.position_ned_m;
        s.start_hovering(i, Vec3::new(p.x, p.y, -1.0)).unwrap();
    }
    // Past the start (first position packet, motors on) so the timed second is steady hover.
    s.run_until(SimTime::from_millis(200)).unwrap();
    s
}

fn one_second(s: &mut Scenario) {
    let end = s.now().saturating_add_nanos(1_000_000_000);
    s.run_until(end).unwrap();
}

fn bench(c: &mut Criterion) {
    let mut g = c.benchmark_group("firmware_in_the_loop_1s");
    for n in [1usize, 10, 50] {
        g.throughput(Throughput::Elements((1000 * n) as u64));
        g.bench_with_input(BenchmarkId::from_parameter(n), &n, |b, &n| {
            b.iter_batched_ref(|| hovering(n), one_second, criterion::BatchSize::LargeInput);
        });
    }
    g.finish();

    // Summary lines (only under `cargo bench`), as in benches/world.rs: best wall time, and
    // this thread's CPU time, which a loaded machine does not inflate.
    if !std::env::args().any(|a| a == "--bench") {
        return;
    }
    for n in [1usize, 10, 50] {
        let reps = (1000 / n).max(10);
        let mut best_wall = f64::INFINITY;
        let mut cpu_total = 0.0;
        let mut cpu_ok = true;
        for _ in 0..reps {
            let mut s = hovering(n);
            let (t0, c0) = (Instant::now(), thread_cpu_s());
            one_second(&mut s);
            best_wall = best_wall.min(t0.elapsed().as_secs_f64());
            match (c0, thread_cpu_s()) {
                (Some(a), Some(b)) => cpu_total += b - a,
                _ => cpu_ok = false,
            }
            let t = s.world().truth(0).unwrap().body.position_ned_m;
            assert!((t.z + 1.0).abs() < 0.1, "vehicle 0 left its hover: {t:?}");
        }
        let cpu = if cpu_ok {
            cpu_total / reps as f64
        } else {
            f64::NAN
        };
        println!(
            "firmware-in-the-loop real-time factor, {n:>2} vehicle(s): wall (best) {:>6.0}x ({:.3} ms/sim-s), cpu (mean) {:>6.0}x ({:.3} ms/sim-s), {reps} runs",
            1.0 / best_wall,
            best_wall * 1e3,
            1.0 / cpu,
            cpu * 1e3
        );
    }
}

/// CPU time of this thread (s), if the kernel exposes it.
fn thread_cpu_s() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/thread-self/schedstat").ok()?;
    let ns: f64 = s.split_whitespace().next()?.parse().ok()?;
    Some(ns * 1e-9)
}

criterion_group!(benches, bench);
criterion_main!(benches);
