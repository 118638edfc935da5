//! Scheduler bench on the simulated radio's timing model, in virtual time.
//!
//! `cargo bench -p radiod --bench scheduler` prints two tables (`-- FILTER` runs only the
//! rows whose label, e.g. `PA ring 4`, contains FILTER; several filters are or-ed):
//! 1. For 1, 4, 8, 16, 24 (and, without the ring, 32 and 48) CFs per radio with 100 Hz mocap: the delivered position rate per
//!    CF (at the fake Crazyflies, minimum and mean), mocap-to-air latency p50/p99 (exact radio
//!    clock), telemetry and computation delivery, for three loads: positions only; plus 10 Hz
//!    log downlink per CF; plus 100 Hz computation on a ring, routed by the real
//!    `netemu::Router` (ideal edges, as in the thesis) to each CF's two neighbours with
//!    `send_only`. With the router's added latency (wall clock, from the computation packet
//!    leaving the CF's downlink receiver to `send_only` having put it in the destination's
//!    slot), how long a routed copy then waits for its destination's exchange (virtual time),
//!    where the air time went per 10 ms, what each CF's exchanges carried per 10 ms (packed
//!    pairs, lone packed states, other packets, null polls with and without data, and the
//!    acks that brought nothing), log and computation for the least CF beside the mean (the
//!    targets are per CF), and the process's CPU time per radio operation
//!    (the runtime is single-threaded, so thread CPU time covers the scheduler task and core,
//!    the simulated radio, the router, the downlink sinks, the mocap feeder and the fake fleet;
//!    the time inside the fake fleet is shown next to it). On a PA (legacy USB, 1 ms per
//!    settings transfer) and on a Crazyradio 2.0 in inline mode.
//! 2. The scheduler core alone: wall time per action in `poll_action` + `handle_result` (+
//!    draining events), driven directly against the fake fleet with the same timing model,
//!    and the ring's routing cost per delivered packet (`Router::handle_packet`, `poll_any`,
//!    `Core::send_only`).

use std::collections::{BTreeMap, VecDeque};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use crtp::safelink::Frame;
use crtp::thesis::{compact_state, pack_states, split_telemetry, StateEncoding};
use crtp::uri::{Address, DataRate, RadioChannel};
use netemu::{AgentId, Graph, Router, RouterConfig};
use radiod::radio::fake_air::{FakeCf, FakeFleetAir};
use radiod::radio::sim::{Air, RadioLoss, SimDongle, SimRadio, SimRadioConfig, SimTiming};
use radiod::radio::{AckReply, Target};
use radiod::scheduler::{
    spawn, Action, ActionResult, CfConfig, CfId, CfStats, Core, CoreConfig, Event, Position,
    SchedulerConfig, SchedulerStats,
};
use tokio::sync::mpsc;
use tokio_util::sync::CancellationToken;

const RUN: Duration = Duration::from_secs(5);
const WARMUP: Duration = Duration::from_millis(500);
const MOCAP: Duration = Duration::from_millis(10);
/// Computation packets on their way from the CFs' downlink receivers to the router task; when
/// full a packet is dropped and counted (the scheduler never waits on the router).
const ROUTER_INBOX: usize = 1024;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Load {
    Positions,
    Telemetry,
    Ring,
    /// The ring with each CF sending its state as a binary16 compact state (port 11 ch 3):
    /// the router hands each copy on as a one-item packed packet and the scheduler merges
    /// both neighbours' into one exchange.
    PackedRing,
    /// [`Load::PackedRing`] with each CF's log inside its states (port 11 opcode 5): a
    /// 12-byte telemetry record on one state in ten, instead of a 10 Hz port 5 packet.
    PackedRingTelemetry,
}

impl Load {
    fn ring(self) -> bool {
        matches!(
            self,
            Load::Ring | Load::PackedRing | Load::PackedRingTelemetry
        )
    }
}

/// What a CF receives for a computation packet it sent: a compact state becomes a one-item
/// packed packet (as radiod's network hands it on, after the session has taken out a
/// telemetry record), anything else goes unchanged.
fn delivery(packet: Frame) -> Frame {
    let state = split_telemetry(&packet).and_then(|s| s.state);
    let state = state.as_deref().unwrap_or(&packet);
    match compact_state(state).map(|(e, s)| pack_states(e, &[s])) {
        Some(Ok(p)) => p,
        _ => packet,
    }
}

impl Load {
    fn name(self) -> &'static str {
        match self {
            Load::Positions => "positions",
            Load::Telemetry => "+10 Hz log",
            Load::Ring => "+100 Hz ring comp",
            Load::PackedRing => "+100 Hz ring comp, packed f16",
            Load::PackedRingTelemetry => "+100 Hz ring comp, packed f16, log in the state",
        }
    }

    fn short(self) -> &'static str {
        match self {
            Load::Positions => "positions",
            Load::Telemetry => "log",
            Load::Ring => "ring",
            Load::PackedRing => "packed",
            Load::PackedRingTelemetry => "packed+tel",
        }
    }
}

fn dongle_name(d: SimDongle) -> &'static str {
    match d {
        SimDongle::Pa => "PA",
        _ => "2.0 inline",
    }
}

fn target(i: u32) -> Target {
    Target {
        channel: RadioChannel::new(80).unwrap_or(RadioChannel::DEFAULT),
        rate: DataRate::Rate2M,
        address: Address::new(0xE7E7E7E700 | u64::from(i)).unwrap_or(Address::DEFAULT),
    }
}

fn ring_router(n: u32) -> Option<Router<Frame>> {
    let ids = AgentId::range(1, n as usize);
    let graph = Graph::ring(&ids).ok()?;
    Router::with_graph(RouterConfig::default(), &graph).ok()
}

/// Where the air time went, in ms per 10 ms, from the timing model and the scheduler's
/// counters over the measured window.
#[derive(Debug, Default, Clone, Copy)]
struct AirTime {
    control_ms: f64,
    exchange_ms: f64,
    broadcast_ms: f64,
}

impl AirTime {
    fn from(
        a: &SchedulerStats,
        b: &SchedulerStats,
        dongle: SimDongle,
        window: Duration,
    ) -> AirTime {
        let t = SimTiming::default();
        let per10 = 0.01 / window.as_secs_f64() * 1000.0;
        let (ra, rb) = (&a.radio, &b.radio);
        let ct = rb.control_transfers.saturating_sub(ra.control_transfers) as f64;
        let ex = rb.exchanges.saturating_sub(ra.exchanges) as f64;
        let not_acked = |s: &SchedulerStats| s.cfs.values().map(|c| c.not_acked).sum::<u64>();
        let lost = not_acked(b).saturating_sub(not_acked(a)) as f64;
        let pairs = rb.broadcast_pairs.saturating_sub(ra.broadcast_pairs) as f64;
        let transfers = rb.broadcasts.saturating_sub(ra.broadcasts) as f64;
        let (ct_cost, pair_cost) = match dongle {
            SimDongle::Cr2Inline => (0.0, 2.0 * t.broadcast.as_secs_f64()),
            _ => (
                t.control_transfer_pa.as_secs_f64(),
                t.broadcast_pair.as_secs_f64(),
            ),
        };
        AirTime {
            control_ms: ct * ct_cost * per10,
            exchange_ms: (ex * t.exchange.as_secs_f64()
                + lost * t.exchange_lost_extra.as_secs_f64())
                * per10,
            broadcast_ms: ((transfers - pairs) * t.broadcast.as_secs_f64() + pairs * pair_cost)
                * per10,
        }
    }

    fn idle_ms(&self) -> f64 {
        (10.0 - self.control_ms - self.exchange_ms - self.broadcast_ms).max(0.0)
    }
}

#[derive(Debug, Default)]
struct Row {
    rate_min: f64,
    rate_mean: f64,
    p50_ms: f64,
    p99_ms: f64,
    log_hz: f64,
    /// The least CF's log rate (Hz, counted as `log_hz`).
    log_hz_min: f64,
    comp_hz: f64,
    /// The least CF's computation states received per second.
    comp_hz_min: f64,
    /// Where each CF's exchanges went, per 10 ms, mean over the CFs.
    kinds: Kinds,
    comp_dropped: u64,
    router_p50_us: f64,
    router_p99_us: f64,
    /// Virtual time from the router handing a copy to `send_only` to the destination CF
    /// receiving it; `None` when packets were dropped (the copies cannot be matched then).
    comp_wait_ms: Option<(f64, f64)>,
    air: AirTime,
    /// Thread CPU time per radio operation, everything in the process included.
    cpu_per_op_us: f64,
    /// Of which wall time inside the fake fleet (inflated when the thread is preempted there).
    fleet_per_op_us: f64,
}

/// Unicast exchanges per CF per 10 ms by what they carried, the mean over the CFs, from the
/// scheduler's counters over the measured window. "Up" is towards the vehicle, "back" the ack.
#[derive(Debug, Default, Clone, Copy)]
struct Kinds {
    /// Packed computation packets carrying two states (a merge).
    pair: f64,
    /// Packed computation packets carrying one state, with room for another.
    lone: f64,
    /// Other send-only packets (unicast f32 computation).
    other_send: f64,
    /// Unicast positions, setpoints, requests, keepalives.
    control: f64,
    /// Null polls whose ack brought a packet back.
    poll_data: f64,
    /// Null polls whose ack brought nothing: the exchange carried nothing either way.
    poll_empty: f64,
    /// Exchanges of any kind whose ack brought nothing back.
    ack_empty: f64,
}

impl Kinds {
    fn from(a: &SchedulerStats, b: &SchedulerStats, window: Duration) -> Kinds {
        let n = b.cfs.len().max(1) as f64;
        let per10 = 0.01 / window.as_secs_f64() / n;
        let sum = |f: fn(&CfStats) -> u64| {
            let total: u64 = b
                .cfs
                .iter()
                .map(|(id, s)| f(s).saturating_sub(a.cfs.get(id).map_or(0, f)))
                .sum();
            total as f64 * per10
        };
        let exchanges = sum(|s| s.exchanges);
        let sent = sum(|s| s.send_only_sent);
        let pair = sum(|s| s.send_only_merged);
        let lone = sum(|s| s.send_only_lone);
        let polls = sum(|s| s.polls);
        let poll_empty = sum(|s| s.polls_empty);
        Kinds {
            pair,
            lone,
            other_send: (sent - pair - lone).max(0.0),
            control: (exchanges - sent - polls).max(0.0),
            poll_data: (polls - poll_empty).max(0.0),
            poll_empty,
            ack_empty: sum(|s| s.acks_empty),
        }
    }
}

fn quantile(v: &mut [f64], q: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(|a, b| a.total_cmp(b));
    let i = ((q * v.len() as f64).ceil() as usize).clamp(1, v.len()) - 1;
    v.get(i).copied().unwrap_or(f64::NAN)
}

/// CPU time this thread has run, from `/proc/thread-self/schedstat` (Linux); `None` elsewhere.
/// The kernel brings that figure up to date only at a tick or a context switch, so yield
/// first: otherwise it can lag by a whole tick, which is most of a short run.
fn thread_cpu() -> Option<Duration> {
    std::thread::yield_now();
    let s = std::fs::read_to_string("/proc/thread-self/schedstat").ok()?;
    let ns = s.split_whitespace().next()?.parse::<u64>().ok()?;
    Some(Duration::from_nanos(ns))
}

/// The shared fake fleet, timing its own CPU use so that it can be subtracted.
struct TimedAir {
    air: Arc<Mutex<FakeFleetAir>>,
    spent: Arc<Mutex<Duration>>,
}

impl Air for TimedAir {
    fn uplink(
        &mut self,
        now: Duration,
        address: Address,
        channel: RadioChannel,
        rate: DataRate,
        bytes: &[u8],
    ) -> Option<Frame> {
        let t0 = Instant::now();
        let r = self.air.uplink(now, address, channel, rate, bytes);
        *self.spent.lock().unwrap_or_else(|e| e.into_inner()) += t0.elapsed();
        r
    }

    fn broadcast(
        &mut self,
        now: Duration,
        channel: RadioChannel,
        rate: DataRate,
        bytes: &[u8],
        reaches: &mut dyn FnMut(Address) -> bool,
    ) {
        let t0 = Instant::now();
        self.air.broadcast(now, channel, rate, bytes, reaches);
        *self.spent.lock().unwrap_or_else(|e| e.into_inner()) += t0.elapsed();
    }
}

async fn scenario(n: u32, load: Load, dongle: SimDongle, loss: RadioLoss) -> Row {
    let mut air = FakeFleetAir::new();
    for i in 1..=n {
        let t = target(i);
        let mut f = FakeCf::new(t.address, t.channel, t.rate);
        if load != Load::Positions {
            f.log_rate_hz = 10.0;
        }
        if load.ring() {
            f.computation_rate_hz = 100.0;
        }
        if matches!(load, Load::PackedRing | Load::PackedRingTelemetry) {
            f.computation_encoding = StateEncoding::F16;
        }
        f.telemetry_in_state = load == Load::PackedRingTelemetry;
        air.add(f);
    }
    let air = air.shared();
    let air_spent = Arc::new(Mutex::new(Duration::ZERO));
    let sim = SimRadio::new(
        SimRadioConfig {
            dongle,
            default_link: loss,
            seed: u64::from(n),
            ..SimRadioConfig::default()
        },
        Box::new(TimedAir {
            air: air.clone(),
            spent: air_spent.clone(),
        }),
    );
    let shutdown = CancellationToken::new();
    let (h, join) = spawn(sim, SchedulerConfig::default(), shutdown.clone());
    let log_count = Arc::new(Mutex::new(vec![0u64; n as usize]));
    let router_lat = Arc::new(Mutex::new(Vec::<f64>::new()));
    // When each copy was handed to the scheduler, by (destination, source), in order.
    type Routed = BTreeMap<(u32, u8), VecDeque<Duration>>;
    let routed = Arc::new(Mutex::new(Routed::new()));
    let (to_router, mut router_rx) = mpsc::channel::<(u32, Instant, Frame)>(ROUTER_INBOX);
    let router_inbox_dropped = Arc::new(Mutex::new(0u64));
    for i in 1..=n {
        let mut c = CfConfig::new(target(i));
        c.downlink_busy = load != Load::Positions;
        c.send_only_capacity = 16;
        let Ok(mut rx) = h.add_cf(CfId(i), c).await else {
            continue;
        };
        // Telemetry sink; computation goes to the router.
        let logs = log_count.clone();
        let slot = i as usize - 1;
        let count_log = move || {
            if let Some(c) = logs.lock().unwrap_or_else(|e| e.into_inner()).get_mut(slot) {
                *c += 1;
            }
        };
        let to_router = to_router.clone();
        let dropped = router_inbox_dropped.clone();
        tokio::spawn(async move {
            while let Some(p) = rx.recv().await {
                // A telemetry record is a log sample (the session makes it one); the state
                // it rode on goes on to the router, a record alone goes nowhere.
                let split = split_telemetry(&p);
                if let Some(sp) = &split {
                    count_log();
                    if sp.state.is_none() {
                        continue;
                    }
                }
                match p.first().map(|b| b & 0xF3) {
                    Some(0x52) => count_log(),
                    Some(h)
                        if (h == 0xB1 || h == 0xB3)
                            && to_router.try_send((i, Instant::now(), p)).is_err() =>
                    {
                        *dropped.lock().unwrap_or_else(|e| e.into_inner()) += 1;
                    }
                    _ => {}
                }
            }
        });
    }
    drop(to_router);
    // The router task: one netemu router for the radio's CFs, ideal edges.
    let h2 = h.clone();
    let lat = router_lat.clone();
    let routed2 = routed.clone();
    let router = tokio::spawn(async move {
        let Some(mut r) = ring_router(n) else {
            return;
        };
        while let Some((from, t0, p)) = router_rx.recv().await {
            let now = h2.now();
            if r.handle_packet(now, AgentId(from as u16), delivery(p))
                .is_err()
            {
                continue;
            }
            while let Some(d) = r.poll_any(now) {
                let _ = h2.send_only(CfId(u32::from(d.to.0)), &d.payload);
                routed2
                    .lock()
                    .unwrap_or_else(|e| e.into_inner())
                    .entry((u32::from(d.to.0), d.from.0 as u8))
                    .or_default()
                    .push_back(now);
                lat.lock()
                    .unwrap_or_else(|e| e.into_inner())
                    .push(t0.elapsed().as_secs_f64() * 1e6);
            }
        }
    });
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
    });
    tokio::time::sleep_until(tokio::time::Instant::now() + WARMUP).await;
    let st0 = h.stats_now().await.ok();
    let cpu0 = thread_cpu();
    let air0 = *air_spent.lock().unwrap_or_else(|e| e.into_inner());
    let _ = mocap.await;
    let st = h.stats_now().await.ok();
    let cpu1 = thread_cpu();
    let air1 = *air_spent.lock().unwrap_or_else(|e| e.into_inner());
    shutdown.cancel();
    let _ = join.await;
    let _ = router.await;
    let window = RUN - WARMUP;
    let (air_use, radio_ops, kinds) = match (&st0, &st) {
        (Some(a), Some(b)) => {
            let ops = |s: &SchedulerStats| s.radio.exchanges + s.radio.broadcasts;
            (
                AirTime::from(a, b, dongle, window),
                ops(b).saturating_sub(ops(a)),
                Kinds::from(a, b, window),
            )
        }
        _ => (AirTime::default(), 0, Kinds::default()),
    };
    let per_op = |d: Duration| d.as_secs_f64() * 1e6 / radio_ops.max(1) as f64;
    let cpu_per_op_us = match (cpu0, cpu1) {
        (Some(c0), Some(c1)) => per_op(c1.saturating_sub(c0)),
        _ => f64::NAN,
    };
    let fleet_per_op_us = per_op(air1.saturating_sub(air0));
    let air = air.lock().unwrap_or_else(|e| e.into_inner());
    let mut rates = Vec::new();
    let mut lat = Vec::new();
    let mut comp = Vec::new();
    let in_window = |t: Duration| t >= start + WARMUP && t <= start + RUN;
    for i in 1..=n {
        let Some(f) = air.cf(target(i).address) else {
            continue;
        };
        let mut count = 0;
        for p in f.positions.iter().filter(|p| in_window(p.at)) {
            count += 1;
            let k = (p.xyz[0] * 1000.0).round() as u64;
            let t_frame = start + MOCAP * k as u32;
            lat.push((p.at.saturating_sub(t_frame)).as_secs_f64() * 1000.0);
        }
        rates.push(count as f64 / window.as_secs_f64());
        let got = f.computation_received.iter().filter(|c| in_window(c.0));
        comp.push(got.count() as f64 / window.as_secs_f64());
    }
    // Match each CF's receptions, per source in order, with the copies routed to it.
    let mut routed = routed.lock().unwrap_or_else(|e| e.into_inner());
    let mut waits = Vec::new();
    for i in 1..=n {
        let Some(f) = air.cf(target(i).address) else {
            continue;
        };
        for &(at, src) in &f.computation_received {
            let Some(t) = routed.get_mut(&(i, src)).and_then(|q| q.pop_front()) else {
                continue;
            };
            if in_window(at) {
                waits.push(at.saturating_sub(t).as_secs_f64() * 1000.0);
            }
        }
    }
    let logs: Vec<f64> = log_count
        .lock()
        .unwrap_or_else(|e| e.into_inner())
        .iter()
        .map(|&c| c as f64 / RUN.as_secs_f64())
        .collect();
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
    let least = |v: &[f64]| v.iter().copied().fold(f64::INFINITY, f64::min);
    let mut rl = router_lat.lock().unwrap_or_else(|e| e.into_inner()).clone();
    let inbox_dropped = *router_inbox_dropped
        .lock()
        .unwrap_or_else(|e| e.into_inner());
    let comp_dropped = inbox_dropped
        + st.map(|s| s.cfs.values().map(|c| c.send_only_dropped).sum())
            .unwrap_or(0);
    let comp_wait_ms = (comp_dropped == 0 && !waits.is_empty())
        .then(|| (quantile(&mut waits, 0.5), quantile(&mut waits, 0.99)));
    Row {
        rate_min: least(&rates),
        rate_mean: mean(&rates),
        p50_ms: quantile(&mut lat, 0.5),
        p99_ms: quantile(&mut lat, 0.99),
        log_hz: mean(&logs),
        log_hz_min: least(&logs),
        comp_hz: mean(&comp),
        comp_hz_min: least(&comp),
        kinds,
        comp_dropped,
        comp_wait_ms,
        router_p50_us: quantile(&mut rl, 0.5),
        router_p99_us: quantile(&mut rl, 0.99),
        air: air_use,
        cpu_per_op_us,
        fleet_per_op_us,
    }
}

#[derive(Debug, Default)]
struct CoreCpu {
    actions: u64,
    mean_us: f64,
    p50_us: f64,
    p99_us: f64,
    route_p99_us: f64,
    routed: u64,
}

/// The core alone, against the fake fleet, with time advanced by the timing model's costs
/// (control transfers included, as the core counts them): wall time per action, and per
/// computation packet routed through a netemu ring into `Core::send_only`.
fn core_cpu(n: u32, load: Load, dongle: SimDongle) -> CoreCpu {
    let t = SimTiming::default();
    let inline = dongle == SimDongle::Cr2Inline;
    let ct_cost = if inline {
        Duration::ZERO
    } else {
        t.control_transfer_pa
    };
    let mut core = Core::new(CoreConfig {
        inline_mode: inline,
        ..CoreConfig::default()
    });
    let mut air = FakeFleetAir::new();
    for i in 1..=n {
        let tg = target(i);
        let mut f = FakeCf::new(tg.address, tg.channel, tg.rate);
        f.log_rate_hz = if load == Load::Positions { 0.0 } else { 10.0 };
        f.computation_rate_hz = if load.ring() { 100.0 } else { 0.0 };
        if matches!(load, Load::PackedRing | Load::PackedRingTelemetry) {
            f.computation_encoding = StateEncoding::F16;
        }
        f.telemetry_in_state = load == Load::PackedRingTelemetry;
        air.add(f);
        let mut c = CfConfig::new(tg);
        c.downlink_busy = load != Load::Positions;
        c.send_only_capacity = 16;
        let _ = core.add_cf(Duration::ZERO, CfId(i), c);
    }
    let mut router = ring_router(n);
    let mut now = Duration::ZERO;
    let mut next_frame = Duration::ZERO;
    let mut samples: Vec<f64> = Vec::new();
    let mut route: Vec<f64> = Vec::new();
    let mut spent = Duration::ZERO;
    let mut routed = 0u64;
    let mut transfers = 0u64;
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
        // The settings transfers this action needed (the core's own count).
        let ct = core.stats(now).radio.control_transfers;
        now += ct_cost * ct.saturating_sub(transfers) as u32;
        transfers = ct;
        let mut events = Vec::new();
        let busy = !matches!(action, Action::Idle { .. });
        match action {
            Action::Exchange { target, bytes, .. } => {
                now += t.exchange;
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
                while let Some(e) = core.poll_event() {
                    events.push(e);
                }
                d += t1.elapsed();
            }
            Action::Broadcast { target, bytes } => {
                now += t.broadcast;
                air.broadcast(now, target.channel, target.rate, &bytes, &mut |_| true);
                let t1 = Instant::now();
                core.handle_result(now, ActionResult::Broadcast(Ok(())));
                d += t1.elapsed();
            }
            Action::BroadcastPair { target, a, b } => {
                now += if inline {
                    t.broadcast * 2
                } else {
                    t.broadcast_pair
                };
                air.broadcast(now, target.channel, target.rate, &a, &mut |_| true);
                air.broadcast(now, target.channel, target.rate, &b, &mut |_| true);
                let t1 = Instant::now();
                core.handle_result(now, ActionResult::Broadcast(Ok(())));
                d += t1.elapsed();
            }
            Action::Idle { until } => now = until.min(next_frame).max(now),
        }
        if busy {
            spent += d;
            samples.push(d.as_secs_f64() * 1e6);
        }
        for e in events {
            let (Event::Downlink { cf, packet }, Some(r)) = (e, router.as_mut()) else {
                continue;
            };
            if !matches!(packet.first(), Some(0xB1 | 0xB3)) {
                continue;
            }
            let t2 = Instant::now();
            let mut k = 0u32;
            if r.handle_packet(now, AgentId(cf.0 as u16), delivery(packet))
                .is_ok()
            {
                while let Some(dl) = r.poll_any(now) {
                    let _ = core.send_only(CfId(u32::from(dl.to.0)), &dl.payload);
                    k += 1;
                }
            }
            if k > 0 {
                let per = t2.elapsed().as_secs_f64() * 1e6 / f64::from(k);
                route.extend(std::iter::repeat_n(per, k as usize));
                routed += u64::from(k);
            }
        }
    }
    let actions = samples.len() as u64;
    CoreCpu {
        actions,
        mean_us: spent.as_secs_f64() * 1e6 / actions.max(1) as f64,
        p50_us: quantile(&mut samples, 0.5),
        p99_us: quantile(&mut samples, 0.99),
        route_p99_us: quantile(&mut route, 0.99),
        routed,
    }
}

fn fmt_opt(show: bool, v: f64, prec: usize) -> String {
    if show {
        format!("{v:.prec$}")
    } else {
        "-".to_owned()
    }
}

fn main() {
    // `cargo bench` passes `--bench`; `cargo test --all-targets` runs this binary without it,
    // and then a short smoke run checks that it works without spending CI time.
    let args: Vec<String> = std::env::args().skip(1).collect();
    let full = args.iter().any(|a| a == "--bench");
    let filter: Vec<&String> = args.iter().filter(|a| !a.starts_with("--")).collect();
    let wanted =
        |label: &str| filter.is_empty() || filter.iter().any(|f| label.contains(f.as_str()));
    let Ok(rt) = tokio::runtime::Builder::new_current_thread()
        .enable_time()
        .start_paused(true)
        .build()
    else {
        eprintln!("could not build a tokio runtime");
        return;
    };
    let lossy = RadioLoss {
        packet_loss: 0.10,
        ack_loss: 0.05,
    };
    if !full {
        let r = rt.block_on(scenario(4, Load::Ring, SimDongle::Cr2Inline, lossy));
        println!("smoke run (use `cargo bench` for the tables): 4 CFs, ring, lossy: {r:?}");
        assert!(r.rate_min > 50.0, "position rate collapsed");
        assert!(r.comp_hz > 100.0, "the ring did not route");
        return;
    }
    println!("radiod scheduler bench: 100 Hz mocap, {RUN:?} virtual per run ({WARMUP:?} warm-up), all CFs on one channel, StockPacked positions");
    println!();
    println!(
        "| dongle | load | CFs | pos rate min/mean (Hz) | latency p50 / p99 (ms) | log rx min/mean (Hz/CF) | comp rx min/mean (Hz/CF, want 200) | send-only dropped | router p50 / p99 (µs) | comp wait p50 / p99 (ms) | air per 10 ms: control / exchanges / broadcast / idle (ms) | exchanges per CF per 10 ms: pair / lone / other send / control / poll with data / empty poll (empty acks) | CPU per radio op: process / in the fake fleet (µs) |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|---|---|---|");
    let mut runs = Vec::new();
    for dongle in [SimDongle::Pa, SimDongle::Cr2Inline] {
        for load in [Load::Positions, Load::Telemetry, Load::Ring] {
            // 32 and 48: issue 15's positions targets (48 on a 2.0 inline, 32 on a PA).
            let sizes: &[u32] = if load == Load::Ring {
                &[1, 4, 8, 16, 24]
            } else {
                &[1, 4, 8, 16, 24, 32, 48]
            };
            for &n in sizes {
                runs.push((dongle, load, n, RadioLoss::default()));
            }
        }
        // Issue 15's computation targets: 12 CFs on a 2.0 inline, 6 on a PA.
        for n in [4, 6, 8, 12, 16] {
            runs.push((dongle, Load::PackedRing, n, RadioLoss::default()));
        }
        for n in [4, 6, 8, 12, 16] {
            runs.push((dongle, Load::PackedRingTelemetry, n, RadioLoss::default()));
        }
    }
    for dongle in [SimDongle::Pa, SimDongle::Cr2Inline] {
        for (load, n) in [(Load::Telemetry, 24), (Load::Ring, 4)] {
            runs.push((dongle, load, n, lossy));
        }
    }
    for (dongle, load, n, loss) in runs {
        let lossy = loss.packet_loss > 0.0;
        let label = format!(
            "{} {} {n}{}",
            dongle_name(dongle),
            load.short(),
            if lossy { " lossy" } else { "" }
        );
        if !wanted(&label) {
            continue;
        }
        let r = rt.block_on(scenario(n, load, dongle, loss));
        let ring = load.ring() && n > 1;
        println!(
            "| {} | {}{} | {n} | {:.1} / {:.1} | {:.2} / {:.2} | {} | {} | {} | {} | {} | {:.2} / {:.2} / {:.2} / {:.2} | {:.2} / {:.2} / {:.2} / {:.2} / {:.2} / {:.2} ({:.2}) | {:.1} / {:.1} |",
            dongle_name(dongle),
            load.name(),
            if lossy { ", 10 % loss + 5 % ack loss" } else { "" },
            r.rate_min,
            r.rate_mean,
            r.p50_ms,
            r.p99_ms,
            fmt_opt(
                load != Load::Positions,
                r.log_hz_min,
                1
            ) + " / "
                + &fmt_opt(load != Load::Positions, r.log_hz, 1),
            fmt_opt(ring, r.comp_hz_min, 0) + " / " + &fmt_opt(ring, r.comp_hz, 0),
            r.comp_dropped,
            if ring {
                format!("{:.1} / {:.1}", r.router_p50_us, r.router_p99_us)
            } else {
                "-".to_owned()
            },
            match r.comp_wait_ms {
                Some((p50, p99)) if ring => format!("{p50:.1} / {p99:.1}"),
                _ => "-".to_owned(),
            },
            r.air.control_ms,
            r.air.exchange_ms,
            r.air.broadcast_ms,
            r.air.idle_ms(),
            r.kinds.pair,
            r.kinds.lone,
            r.kinds.other_send,
            r.kinds.control,
            r.kinds.poll_data,
            r.kinds.poll_empty,
            r.kinds.ack_empty,
            r.cpu_per_op_us,
            r.fleet_per_op_us,
        );
    }
    println!();
    println!("core CPU per action (wall clock, this machine), and routing per delivered computation packet:");
    println!();
    println!("| dongle | load | CFs | actions | mean (µs) | p50 (µs) | p99 (µs) | routed | route p99 (µs/packet) |");
    println!("|---|---|---|---|---|---|---|---|---|");
    for dongle in [SimDongle::Pa, SimDongle::Cr2Inline] {
        for load in [
            Load::Positions,
            Load::Telemetry,
            Load::Ring,
            Load::PackedRing,
            Load::PackedRingTelemetry,
        ] {
            for n in [4u32, 12, 24, 48] {
                let label = format!("core {} {} {n}", dongle_name(dongle), load.short());
                if !wanted(&label) {
                    continue;
                }
                let c = core_cpu(n, load, dongle);
                println!(
                    "| {} | {} | {n} | {} | {:.2} | {:.2} | {:.2} | {} | {} |",
                    dongle_name(dongle),
                    load.name(),
                    c.actions,
                    c.mean_us,
                    c.p50_us,
                    c.p99_us,
                    c.routed,
                    fmt_opt(load.ring(), c.route_p99_us, 2),
                );
            }
        }
    }
}
