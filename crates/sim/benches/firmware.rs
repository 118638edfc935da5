//! One simulated second of 1, 10 and 50 hovering vehicles **with the C firmware in the loop**:
//! physics and every sensor at 1 kHz, the firmware's 500 Hz stabilizer step (PID, table 7.1)
//! on each IMU sample, and the ground station's 100 Hz mocap feed through port 12 ch 0
//! ([`sim::firmware::Scenario`]). The real-time factor is simulated seconds per wall second.
//!
//!     cargo bench -p sim --bench firmware -- --warm-up-time 1 --measurement-time 3
//!
//! After criterion's groups (on one thread), one summary line per size for 1, 50, 200 and
//! 1000 vehicles on one thread and on `SIM_BENCH_THREADS` threads (default: the machine's
//! parallelism; `SIM_BENCH_SIZES=1,1000` picks the sizes), each a `rtf` line
//! `scripts/crazyflow-bench.sh` reads. Only the real-time
//! factors, with no criterion groups: `SIM_BENCH_RTF_ONLY=1 cargo bench -p sim --bench firmware`.
//! `SIM_BENCH_FLEET=1` adds a `fleet` line per size and thread count: the same hover through
//! the stock emulation ([`sim::crazyflie::Fleet`], radiod's and cfsim's path: the CRTP side,
//! its commander and two 50 Hz log blocks per vehicle beside the C core).

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use crtp::hlc::{GroupMask, HighLevel};
use crtp::log::{Log, LogVariable};
use crtp::value::LogType;
use crtp::Message;
use sim::crazyflie::fleet::firmware_config_of;
use sim::crazyflie::logging::var_id;
use sim::crazyflie::{Fleet, FleetConfig};
use sim::firmware::{Firmware, FirmwareConfig, Scenario};
use sim::{SimTime, Vec3, WorldConfig};
use std::time::Instant;

fn hovering(n: usize, threads: usize) -> Scenario {
    let cfg = WorldConfig {
        vehicle_count: n,
        seed: 1,
        threads,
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
    if std::env::var_os("SIM_BENCH_RTF_ONLY").is_none() {
        criterion_groups(c);
    }
    // Summary lines only under `cargo bench`, not when `cargo test --all-targets` smoke-tests
    // this file.
    if !std::env::args().any(|a| a == "--bench") {
        return;
    }
    let threads = std::env::var("SIM_BENCH_THREADS")
        .ok()
        .and_then(|s| s.parse::<usize>().ok())
        .or_else(|| std::thread::available_parallelism().ok().map(|n| n.get()))
        .unwrap_or(1);
    println!(
        "load average before: {}",
        std::fs::read_to_string("/proc/loadavg")
            .unwrap_or_default()
            .trim()
    );
    let mut counts = vec![1];
    if threads > 1 {
        counts.push(threads);
    }
    let sizes: Vec<usize> = std::env::var("SIM_BENCH_SIZES")
        .ok()
        .map(|s| s.split(',').filter_map(|n| n.trim().parse().ok()).collect())
        .unwrap_or_else(|| vec![1, 50, 200, 1000]);
    let fleet = std::env::var_os("SIM_BENCH_FLEET").is_some();
    for &n in &sizes {
        for &t in &counts {
            summary(n, t);
            if fleet {
                fleet_summary(n, t);
            }
        }
    }
    println!(
        "load average after: {}",
        std::fs::read_to_string("/proc/loadavg")
            .unwrap_or_default()
            .trim()
    );
}

fn criterion_groups(c: &mut Criterion) {
    let mut g = c.benchmark_group("firmware_in_the_loop_1s");
    for n in [1usize, 10, 50] {
        g.throughput(Throughput::Elements((1000 * n) as u64));
        g.bench_with_input(BenchmarkId::from_parameter(n), &n, |b, &n| {
            b.iter_batched_ref(
                || hovering(n, 1),
                one_second,
                criterion::BatchSize::LargeInput,
            );
        });
    }
    g.finish();
}

/// Best wall time of a few simulated seconds of `n` vehicles on `threads` threads, and the
/// process's CPU time per simulated second (all threads; /proc/self/stat, tick-granular, so
/// summed over the runs). Wall time suffers on a shared machine: the best run is reported.
fn summary(n: usize, threads: usize) {
    let reps = (1000 / n).clamp(3, 200);
    let mut best_wall = f64::INFINITY;
    let mut cpu_total = 0.0;
    let mut cpu_ok = true;
    let mut used = 0;
    let mut alone = 0;
    for _ in 0..reps {
        let mut s = hovering(n, threads);
        used = s.world().threads_used();
        let alone_before = s.world().calls_alone();
        let (t0, c0) = (Instant::now(), process_cpu_s());
        one_second(&mut s);
        best_wall = best_wall.min(t0.elapsed().as_secs_f64());
        alone += s.world().calls_alone() - alone_before;
        match (c0, process_cpu_s()) {
            (Some(a), Some(b)) => cpu_total += b - a,
            _ => cpu_ok = false,
        }
        let t = s.world().truth(n - 1).unwrap().body.position_ned_m;
        assert!(
            (t.z + 1.0).abs() < 0.1,
            "vehicle {} left its hover: {t:?}",
            n - 1
        );
    }
    let cpu = if cpu_ok {
        cpu_total / reps as f64
    } else {
        f64::NAN
    };
    // `alone`: the timed seconds' calls that ran on one thread although `used` > 1 (the
    // helpers missed a call before; sim::world, "Threads"), per run.
    println!(
        "rtf vehicles={n} threads={threads} used={} wall_best={:.2}x ({:.3} ms/sim-s, {:.3} us/vehicle-step) cpu_mean={:.3} ms/sim-s runs={reps} alone_calls_mean={:.1}",
        used,
        1.0 / best_wall,
        best_wall * 1e3,
        best_wall * 1e3 / n as f64,
        cpu * 1e3,
        alone as f64 / reps as f64,
    );
}

/// `n` vehicles of the stock emulation ([`Fleet`], what `radiod --sim` and `cfsim` fly) on
/// `threads` threads, hovering near 1 m after a high-level takeoff, each with two 50 Hz log
/// blocks (the state estimate as radiod's default log asks for it), past the takeoff.
fn hovering_fleet(n: usize, threads: usize) -> Fleet {
    let mut f = Fleet::new(
        FleetConfig {
            world: WorldConfig {
                vehicle_count: n,
                seed: 1,
                threads,
                ..WorldConfig::default()
            },
            ..FleetConfig::default()
        },
        |i| Box::new(Firmware::new(firmware_config_of(i)).unwrap()),
    )
    .unwrap();
    let blocks: [(u8, &[&str]); 2] = [
        (
            1,
            &["stateEstimate.x", "stateEstimate.y", "stateEstimate.z"],
        ),
        (
            2,
            &[
                "stateEstimate.qx",
                "stateEstimate.qy",
                "stateEstimate.qz",
                "stateEstimate.qw",
                "pm.vbat",
            ],
        ),
    ];
    for i in 0..n {
        for (block_id, names) in blocks {
            let variables = names
                .iter()
                .map(|v| LogVariable::toc(var_id(v).unwrap(), LogType::F32))
                .collect();
            for m in [
                Log::CreateBlockV2 {
                    block_id,
                    variables,
                    trailing: Default::default(),
                },
                Log::StartBlock {
                    block_id,
                    period_ms: 20,
                },
            ] {
                f.handle_uplink(i, &Message::Log(m).to_bytes().unwrap())
                    .unwrap();
            }
        }
    }
    // The takeoff starts where each vehicle's estimate is: after the first mocap frames.
    while f.now() < SimTime::from_millis(200) {
        fleet_steps(&mut f);
    }
    let takeoff = Message::HighLevel(HighLevel::Takeoff2 {
        group_mask: GroupMask::ALL,
        height_m: 1.0,
        yaw_rad: 0.0,
        use_current_yaw: false,
        duration_s: 1.0,
    });
    f.broadcast(&takeoff.to_bytes().unwrap());
    while f.now() < SimTime::from_millis(2200) {
        fleet_steps(&mut f);
    }
    f
}

/// Ten steps in one hand-over, then every vehicle's downlink drained (as a ground station
/// polls it).
fn fleet_steps(f: &mut Fleet) {
    f.step_n_with_mocap(10, |_, _, _| {}).unwrap();
    for i in 0..f.len() {
        while f.poll_downlink(i).unwrap().is_some() {}
    }
}

/// As [`summary`], for the stock emulation ([`hovering_fleet`]); a `fleet` line.
fn fleet_summary(n: usize, threads: usize) {
    let reps = (200 / n).clamp(2, 20);
    let mut best_wall = f64::INFINITY;
    let mut cpu_total = 0.0;
    let mut cpu_ok = true;
    let mut used = 0;
    for _ in 0..reps {
        let mut f = hovering_fleet(n, threads);
        used = f.world().threads_used();
        let end = f.now().saturating_add_nanos(1_000_000_000);
        let (t0, c0) = (Instant::now(), process_cpu_s());
        while f.now() < end {
            fleet_steps(&mut f);
        }
        best_wall = best_wall.min(t0.elapsed().as_secs_f64());
        match (c0, process_cpu_s()) {
            (Some(a), Some(b)) => cpu_total += b - a,
            _ => cpu_ok = false,
        }
        // In the air (the stock emulation's takeoff settles within about 0.15 m of 1 m here).
        let off: Vec<usize> = (0..n)
            .filter(|&i| f.world().truth(i).unwrap().body.position_ned_m.z > -0.5)
            .collect();
        if let Some(&i) = off.first() {
            let cf = f.crazyflie(i).unwrap();
            panic!(
                "{} of {n} vehicles are not hovering, the first {i}: {:?} {:?} {:?}",
                off.len(),
                f.world().truth(i).unwrap().body.position_ned_m,
                cf.counters(),
                cf.telemetry().core.mode,
            );
        }
    }
    let cpu = if cpu_ok {
        cpu_total / reps as f64
    } else {
        f64::NAN
    };
    println!(
        "fleet vehicles={n} threads={threads} used={used} wall_best={:.2}x ({:.3} ms/sim-s, {:.3} us/vehicle-step) cpu_mean={:.3} ms/sim-s runs={reps}",
        1.0 / best_wall,
        best_wall * 1e3,
        best_wall * 1e3 / n as f64,
        cpu * 1e3,
    );
}

/// CPU time of this process, every thread (s), if the kernel exposes it.
fn process_cpu_s() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/self/stat").ok()?;
    // After the command name (in parentheses, may hold spaces): utime and stime are fields
    // 14 and 15, i.e. the 12th and 13th after it, in clock ticks (100 per second on Linux).
    let rest = s.get(s.rfind(')')? + 2..)?;
    let mut f = rest.split_whitespace().skip(11);
    let utime: f64 = f.next()?.parse().ok()?;
    let stime: f64 = f.next()?.parse().ok()?;
    Some((utime + stime) / 100.0)
}

criterion_group!(benches, bench);
criterion_main!(benches);
