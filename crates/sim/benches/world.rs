//! One simulated second (1000 steps at 1 kHz) of pure physics plus sensors, for 1, 10 and 50
//! vehicles hovering in the air (the expensive path: full RK4, every sensor on), on the thesis
//! profile (`thesis-240mah`) and on `cf2-realistic` (rotor drag and ground effect in every RK4
//! stage, a motor spread): the difference is the new terms' cost. The real-time factor is
//! simulated seconds per wall second: 1 / (time per iteration).
//!
//!     cargo bench -p sim --bench world -- --warm-up-time 1 --measurement-time 3

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use sim::params::{CF2_REALISTIC, THESIS_240MAH};
use sim::powertrain::Powertrain;
use sim::{Profile, RigidBodyState, UwbConfig, Vec3, World, WorldConfig};
use std::hint::black_box;
use std::time::Instant;

const PROFILES: [Profile; 2] = [THESIS_240MAH, CF2_REALISTIC];

fn hovering_world(profile: Profile, n: usize) -> World {
    let cfg = WorldConfig {
        profile,
        vehicle_count: n,
        seed: 1,
        uwb: Some(UwbConfig::default()),
        ..WorldConfig::default()
    };
    let mut w = World::new(cfg).unwrap();
    let pt = Powertrain::new(&cfg.profile);
    for i in 0..n {
        let p = w.truth(i).unwrap().body.position_ned_m;
        w.place_vehicle(i, RigidBodyState::at_rest(Vec3::new(p.x, p.y, -1.0), 0.0))
            .unwrap();
        // The hover command for the loaded voltage (≈ 3.86 V), so every vehicle stays airborne.
        let cmd = pt.hover_command(cfg.profile.mass_kg, 3.8).unwrap();
        w.set_rotor_speeds(i, [pt.steady_state_speed_rad_s(cmd, 3.85); 4])
            .unwrap();
        w.set_motor_commands(i, [cmd; 4]).unwrap();
    }
    w
}

fn one_second(w: &mut World, n: usize) {
    for _ in 0..1000 {
        w.step().unwrap();
        for i in 0..n {
            black_box(w.poll_imu(i).unwrap());
            while let Some(f) = w.poll_mocap(i).unwrap() {
                black_box(f);
            }
            black_box(w.poll_uwb(i).unwrap());
        }
    }
}

fn bench(c: &mut Criterion) {
    let mut g = c.benchmark_group("world_1s_at_1khz");
    for profile in PROFILES {
        for n in [1usize, 10, 50] {
            g.throughput(Throughput::Elements((1000 * n) as u64));
            g.bench_with_input(BenchmarkId::new(profile.name, n), &n, |b, &n| {
                b.iter_batched_ref(
                    || hovering_world(profile, n),
                    |w| one_second(w, n),
                    criterion::BatchSize::LargeInput,
                );
            });
        }
    }
    g.finish();

    // A plain summary line per size, so the real-time factor needs no arithmetic (only under
    // `cargo bench`, not when `cargo test --all-targets` smoke-tests this file). Wall time
    // suffers when the machine is shared (CI, parallel builds): the best run is reported. This
    // thread's CPU time (/proc/thread-self/schedstat, tick-granular, so summed over all runs)
    // does not suffer.
    if !std::env::args().any(|a| a == "--bench") {
        return;
    }
    for (profile, n) in PROFILES
        .into_iter()
        .flat_map(|p| [1usize, 10, 50].map(|n| (p, n)))
    {
        let reps = 2000 / n;
        let mut best_wall = f64::INFINITY;
        let mut cpu_total = 0.0;
        let mut cpu_ok = true;
        for _ in 0..reps {
            let mut w = hovering_world(profile, n);
            let (t0, c0) = (Instant::now(), thread_cpu_s());
            one_second(&mut w, n);
            best_wall = best_wall.min(t0.elapsed().as_secs_f64());
            // Open loop, a motor spread tilts the vehicle; the figure is the airborne path's
            // cost only while every vehicle is still in the air.
            assert!(
                (0..n).all(|i| !w.truth(i).unwrap().grounded),
                "{}: a vehicle landed within the simulated second",
                profile.name
            );
            match (c0, thread_cpu_s()) {
                (Some(a), Some(b)) => cpu_total += b - a,
                _ => cpu_ok = false,
            }
        }
        let cpu = if cpu_ok {
            cpu_total / reps as f64
        } else {
            f64::NAN
        };
        println!(
            "real-time factor, {:<13} {n:>2} vehicle(s): wall (best) {:>6.0}x ({:.3} ms/sim-s), cpu (mean) {:>6.0}x ({:.3} ms/sim-s), {reps} runs",
            profile.name,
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
