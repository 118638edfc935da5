//! Scheduler bench on the simulated radio's timing model, in virtual time.
//!
//! `cargo bench -p radiod --bench scheduler` prints two tables:
//! 1. For 1, 4, 8, 16 and 24 CFs per radio with 100 Hz mocap: the delivered position rate per
//!    CF (at the fake Crazyflies, minimum and mean), mocap-to-air latency p50/p99 (exact radio
//!    clock), telemetry and computation delivery, for three loads: positions only; plus 10 Hz
//!    log downlink per CF; plus 100 Hz computation on a ring (each CF's 30-byte packets
//!    forwarded by a trivial router here to its two neighbours with `send_only`). On a PA
//!    (legacy USB, about 1 ms per settings transfer) and on a Crazyradio 2.0 in inline mode.
//! 2. The daemon's own CPU cost: wall time spent in the scheduler core per action (the core
//!    driven directly against the fake fleet, `std::time::Instant` around `poll_action` and
//!    `handle_result`).

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use crtp::uri::{Address, DataRate, RadioChannel};
use radiod::radio::sim::{
    FakeCf, FakeFleetAir, LinkModel, SimAir, SimDongle, SimRadio, SimRadioConfig,
};
use radiod::radio::{AckReply, Target};
use radiod::scheduler::{
    spawn, Action, ActionResult, CfConfig, CfId, Core, CoreConfig, Position, SchedulerConfig,
};
use tokio_util::sync::CancellationToken;

const RUN: Duration = Duration::from_secs(5);
const WARMUP: Duration = Duration::from_millis(500);
const MOCAP: Duration = Duration::from_millis(10);

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Load {
    Positions,
    Telemetry,
    Ring,
}

impl Load {
    fn name(self) -> &'static str {
        match self {
            Load::Positions => "positions",
            Load::Telemetry => "+10 Hz log",
            Load::Ring => "+100 Hz ring comp",
        }
    }
}

fn target(i: u32) -> Target {
    Target {
        channel: RadioChannel::new(80).unwrap_or(RadioChannel::DEFAULT),
        rate: DataRate::Rate2M,
        address: Address::new(0xE7E7E7E700 | u64::from(i)).unwrap_or(Address::DEFAULT),
    }
}

#[derive(Debug, Default)]
struct Row {
    rate_min: f64,
    rate_mean: f64,
    p50_ms: f64,
    p99_ms: f64,
    log_hz: f64,
    comp_hz: f64,
    comp_dropped: u64,
}

fn quantile(v: &mut [f64], q: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(|a, b| a.total_cmp(b));
    let i = ((q * v.len() as f64).ceil() as usize).clamp(1, v.len()) - 1;
    v[i]
}

async fn scenario(n: u32, load: Load, dongle: SimDongle, loss: LinkModel) -> Row {
    let mut air = FakeFleetAir::new();
    for i in 1..=n {
        let t = target(i);
        let mut f = FakeCf::new(t.address, t.channel, t.rate);
        if load != Load::Positions {
            f.log_rate_hz = 10.0;
        }
        if load == Load::Ring {
            f.computation_rate_hz = 100.0;
        }
        air.add(f);
    }
    let air = air.shared();
    let sim = SimRadio::new(
        SimRadioConfig {
            dongle,
            default_link: loss,
            seed: u64::from(n),
            ..SimRadioConfig::default()
        },
        Box::new(air.clone()),
    );
    let shutdown = CancellationToken::new();
    let (h, join) = spawn(sim, SchedulerConfig::default(), shutdown.clone());
    let log_count = Arc::new(Mutex::new(0u64));
    for i in 1..=n {
        let mut c = CfConfig::new(target(i));
        c.downlink_busy = load != Load::Positions;
        c.send_only_capacity = 16;
        let Ok(mut rx) = h.add_cf(CfId(i), c).await else {
            continue;
        };
        // Telemetry sink and the ring router: computation goes to both neighbours.
        let h2 = h.clone();
        let logs = log_count.clone();
        tokio::spawn(async move {
            let left = if i == 1 { n } else { i - 1 };
            let right = if i == n { 1 } else { i + 1 };
            while let Some(p) = rx.recv().await {
                match p.first().map(|b| b & 0xF3) {
                    Some(0x52) => *logs.lock().unwrap_or_else(|e| e.into_inner()) += 1,
                    Some(0xB1) => {
                        let mut nbs = vec![left];
                        if right != left {
                            nbs.push(right);
                        }
                        for nb in nbs.into_iter().filter(|&nb| nb != i) {
                            let _ = h2.send_only(CfId(nb), &p);
                        }
                    }
                    _ => {}
                }
            }
        });
    }
    // Mocap: frame k at k * 10 ms; x encodes k in mm so the fakes' receptions identify it.
    let h2 = h.clone();
    let start = h.now();
    let mocap = tokio::spawn(async move {
        let mut tick = tokio::time::interval(MOCAP);
        let mut k = 0u32;
        while h2.now() < start + RUN {
            tick.tick().await;
            let t = h2.now();
            let frame: Vec<(CfId, Position)> = (1..=n)
                .map(|i| {
                    (
                        CfId(i),
                        Position {
                            x: k as f32 / 1000.0,
                            y: 0.0,
                            z: 1.0,
                            yaw: 0.0,
                            t_mocap: t,
                        },
                    )
                })
                .collect();
            h2.set_positions(&frame);
            k += 1;
        }
        start
    });
    let start = mocap.await.unwrap_or(Duration::ZERO);
    let st = h.stats_now().await.ok();
    shutdown.cancel();
    let _ = join.await;
    let window = (RUN - WARMUP).as_secs_f64();
    let air = air.lock().unwrap_or_else(|e| e.into_inner());
    let mut rates = Vec::new();
    let mut lat = Vec::new();
    let mut comp = 0u64;
    for i in 1..=n {
        let Some(f) = air.cf(target(i).address) else {
            continue;
        };
        let mut count = 0;
        for p in &f.positions {
            if p.at < start + WARMUP || p.at > start + RUN {
                continue;
            }
            count += 1;
            let k = (p.xyz[0] * 1000.0).round() as u64;
            let t_frame = start + MOCAP * k as u32;
            lat.push((p.at.saturating_sub(t_frame)).as_secs_f64() * 1000.0);
        }
        rates.push(count as f64 / window);
        comp += f
            .computation_received
            .iter()
            .filter(|c| c.0 >= start + WARMUP && c.0 <= start + RUN)
            .count() as u64;
    }
    let logs = *log_count.lock().unwrap_or_else(|e| e.into_inner());
    Row {
        rate_min: rates.iter().copied().fold(f64::INFINITY, f64::min),
        rate_mean: rates.iter().sum::<f64>() / rates.len().max(1) as f64,
        p50_ms: quantile(&mut lat, 0.5),
        p99_ms: quantile(&mut lat, 0.99),
        log_hz: logs as f64 / RUN.as_secs_f64() / f64::from(n),
        comp_hz: comp as f64 / window / f64::from(n),
        comp_dropped: st
            .map(|s| s.cfs.values().map(|c| c.send_only_dropped).sum())
            .unwrap_or(0),
    }
}

/// The core alone, against the fake fleet, with time advanced by the timing model's costs:
/// wall time per action.
fn core_cpu(n: u32, load: Load) -> (u64, f64, f64) {
    let mut core = Core::new(CoreConfig::default());
    let mut air = FakeFleetAir::new();
    for i in 1..=n {
        let t = target(i);
        let mut f = FakeCf::new(t.address, t.channel, t.rate);
        f.log_rate_hz = if load == Load::Positions { 0.0 } else { 10.0 };
        f.computation_rate_hz = if load == Load::Ring { 100.0 } else { 0.0 };
        air.add(f);
        let mut c = CfConfig::new(t);
        c.downlink_busy = load != Load::Positions;
        let _ = core.add_cf(Duration::ZERO, CfId(i), c);
    }
    let mut now = Duration::ZERO;
    let mut next_frame = Duration::ZERO;
    let mut spent = Duration::ZERO;
    let mut samples: Vec<f64> = Vec::new();
    let mut actions = 0u64;
    while now < RUN {
        if now >= next_frame {
            for i in 1..=n {
                let p = Position {
                    x: 0.1,
                    y: 0.2,
                    z: 1.0,
                    yaw: 0.0,
                    t_mocap: now,
                };
                let _ = core.set_position(now, CfId(i), p);
            }
            next_frame += MOCAP;
        }
        let t0 = Instant::now();
        let action = core.poll_action(now);
        let mut d = t0.elapsed();
        let idle = matches!(action, Action::Idle { .. });
        match action {
            Action::Exchange { target, bytes, .. } => {
                now += Duration::from_micros(700);
                let ack = air
                    .uplink(now, target.address, target.channel, target.rate, &bytes)
                    .map(|p| crtp::usb::AckResponse {
                        status: crtp::usb::AckStatus::from_byte(1),
                        payload: p,
                    })
                    .unwrap_or(crtp::usb::AckResponse {
                        status: crtp::usb::AckStatus::from_byte(0),
                        payload: Default::default(),
                    });
                let t1 = Instant::now();
                core.handle_result(
                    now,
                    ActionResult::Exchange(Ok(AckReply {
                        ack,
                        rssi_dbm: None,
                    })),
                );
                while core.poll_event().is_some() {}
                d += t1.elapsed();
                actions += 1;
            }
            Action::Broadcast { target, bytes } => {
                now += Duration::from_micros(350);
                air.broadcast(now, target.channel, target.rate, &bytes, &mut |_| true);
                let t1 = Instant::now();
                core.handle_result(now, ActionResult::Broadcast(Ok(())));
                d += t1.elapsed();
                actions += 1;
            }
            Action::BroadcastPair { target, a, b } => {
                now += Duration::from_micros(450);
                air.broadcast(now, target.channel, target.rate, &a, &mut |_| true);
                air.broadcast(now, target.channel, target.rate, &b, &mut |_| true);
                let t1 = Instant::now();
                core.handle_result(now, ActionResult::Broadcast(Ok(())));
                d += t1.elapsed();
                actions += 1;
            }
            Action::Idle { until } => now = until.min(next_frame).max(now),
        }
        if !idle {
            spent += d;
            samples.push(d.as_secs_f64() * 1e6);
        }
    }
    let per = spent.as_secs_f64() * 1e6 / actions.max(1) as f64;
    (actions, per, quantile(&mut samples, 0.99))
}

fn main() {
    // `cargo bench` passes `--bench`; `cargo test --all-targets` runs this binary without it,
    // and then a short smoke run checks that it works without spending CI time.
    let full = std::env::args().any(|a| a == "--bench");
    let Ok(rt) = tokio::runtime::Builder::new_current_thread()
        .enable_time()
        .start_paused(true)
        .build()
    else {
        eprintln!("could not build a tokio runtime");
        return;
    };
    let lossy = LinkModel {
        packet_loss: 0.10,
        ack_loss: 0.05,
    };
    if !full {
        let r = rt.block_on(scenario(4, Load::Ring, SimDongle::Cr2Inline, lossy));
        println!("smoke run (use `cargo bench` for the tables): 4 CFs, ring, lossy: {r:?}");
        assert!(r.rate_min > 50.0, "position rate collapsed");
        return;
    }
    println!("radiod scheduler bench: 100 Hz mocap, {RUN:?} virtual per run ({WARMUP:?} warm-up), all CFs on one channel, StockPacked positions, no loss");
    println!();
    println!(
        "| dongle | load | CFs | pos rate min/mean (Hz) | latency p50 / p99 (ms) | log rx (Hz/CF) | comp rx (Hz/CF, want 200) | send-only dropped |"
    );
    println!("|---|---|---|---|---|---|---|---|");
    let mut runs = Vec::new();
    for dongle in [SimDongle::Pa, SimDongle::Cr2Inline] {
        for load in [Load::Positions, Load::Telemetry, Load::Ring] {
            for n in [1u32, 4, 8, 16, 24] {
                runs.push((dongle, load, n, LinkModel::default()));
            }
        }
    }
    for dongle in [SimDongle::Pa, SimDongle::Cr2Inline] {
        for (load, n) in [(Load::Telemetry, 24), (Load::Ring, 4)] {
            runs.push((dongle, load, n, lossy));
        }
    }
    {
        for (dongle, load, n, loss) in runs {
            {
                let r = rt.block_on(scenario(n, load, dongle, loss));
                let comp = if load == Load::Ring && n > 1 {
                    format!("{:.0}", r.comp_hz)
                } else {
                    "-".to_owned()
                };
                let log = if load == Load::Positions {
                    "-".to_owned()
                } else {
                    format!("{:.1}", r.log_hz)
                };
                let lossy = if loss.packet_loss > 0.0 {
                    ", 10 % loss + 5 % ack loss"
                } else {
                    ""
                };
                println!(
                    "| {} | {}{lossy} | {n} | {:.1} / {:.1} | {:.2} / {:.2} | {log} | {comp} | {} |",
                    match dongle {
                        SimDongle::Pa => "PA",
                        _ => "2.0 inline",
                    },
                    load.name(),
                    r.rate_min,
                    r.rate_mean,
                    r.p50_ms,
                    r.p99_ms,
                    r.comp_dropped,
                );
            }
        }
    }
    println!();
    println!("core CPU per action (wall clock, this machine):");
    println!();
    println!("| load | CFs | actions | mean (µs) | p99 (µs) |");
    println!("|---|---|---|---|---|");
    for load in [Load::Positions, Load::Telemetry, Load::Ring] {
        for n in [4u32, 24] {
            let (a, mean, p99) = core_cpu(n, load);
            println!("| {} | {n} | {a} | {mean:.2} | {p99:.1} |", load.name());
        }
    }
}
