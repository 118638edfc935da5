//! Telemetry bench: 50 simulated Crazyflies, 8 gRPC subscribers to Telemetry.StreamState at
//! 100 Hz over loopback.
//!
//! `cargo bench -p radiod --bench telemetry` prints:
//! - the added latency of each batch, from the time the server took it (`StreamStateResponse
//!   .time`) to its receipt by a client, p50/p99/max over every batch of every subscriber;
//! - batches received per subscriber per second and the `dropped` counts;
//! - CPU, as a share of one core over the measured wall time, per group of threads, read from
//!   `/proc/self/task/*/schedstat` (nanoseconds on CPU; no libc needed):
//!   - `server`: the gRPC server's runtime — every telemetry sampler, the estimate collector,
//!     protobuf encoding and HTTP/2 — i.e. what serving telemetry costs the daemon;
//!   - `daemon`: the daemon's runtime — 13 simulated radios' schedulers, 50 sessions, the
//!     simulated mocap feed, *and the simulated world itself* (50 vehicles with the C
//!     firmware core at 500 Hz), which a real deployment does not run; it is shown for
//!     completeness, not as the daemon's share;
//!   - `clients`: the 8 subscribers' runtime (not the daemon).
//!
//! Three runtimes on their own threads keep these apart: the daemon's, the server's (tonic
//! spawns each stream's sampler on the runtime that serves it) and the clients'.
//!
//! It also prints how late a plain OS thread wakes from 1 ms sleeps over the same window (the
//! "host stall" line). Virtual machines stall every thread now and then (tens of ms on the
//! 2-core CI machine, even when idle); those stalls show up in the batch latency's tail and in
//! the batch rate, and this line tells them apart from the daemon's own cost.
//!
//! Environment: `TELEMETRY_BENCH_SECS` (default 10) measured seconds after a 2 s warm-up.

use std::collections::BTreeMap;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant, SystemTime};

use radiod::config::Config;
use radiod::daemon::{Daemon, DaemonOptions};
use radiod::fleet::SessionState;
use radiod::server::{serve, Api, ServeOptions};
use radiod_api::v1 as pb;
use tokio_util::sync::CancellationToken;

const CFS: usize = 50;
const SUBSCRIBERS: usize = 8;
const RATE_HZ: u32 = 100;
const WARMUP: Duration = Duration::from_secs(2);

/// Nanoseconds on CPU of every thread whose name starts with `prefix`.
fn cpu_ns(prefix: &str) -> u64 {
    let Ok(tasks) = std::fs::read_dir("/proc/self/task") else {
        return 0;
    };
    let mut total = 0;
    for t in tasks.flatten() {
        let p = t.path();
        let name = std::fs::read_to_string(p.join("comm")).unwrap_or_default();
        if !name.trim_end().starts_with(prefix) {
            continue;
        }
        let stat = std::fs::read_to_string(p.join("schedstat")).unwrap_or_default();
        total += stat
            .split_whitespace()
            .next()
            .and_then(|v| v.parse::<u64>().ok())
            .unwrap_or(0);
    }
    total
}

fn quantile(v: &mut [f64], q: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(|a, b| a.total_cmp(b));
    let i = ((q * v.len() as f64).ceil() as usize).clamp(1, v.len()) - 1;
    v[i]
}

fn runtime(name: &str, workers: usize) -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(workers)
        .thread_name(name)
        .enable_all()
        .build()
        .expect("runtime")
}

#[derive(Debug, Default)]
struct Seen {
    latencies_ms: Vec<f64>,
    /// (taken, received) of every measured batch.
    spans: Vec<(SystemTime, SystemTime)>,
    batches: u64,
    dropped: u64,
    states_per_batch: usize,
}

fn main() {
    let secs: u64 = std::env::var("TELEMETRY_BENCH_SECS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(10);
    let tmp = tempfile::tempdir().expect("tempdir");
    let mut config = Config::sim(CFS);
    config.daemon.recording_dir = tmp.path().join("rec");
    config.daemon.toc_cache_dir = Some(tmp.path().join("toc"));

    // The daemon on its own runtime.
    let daemon_rt = runtime("bench-daemon", 2);
    let shutdown = CancellationToken::new();
    let started = Instant::now();
    let daemon = daemon_rt.block_on(async {
        let d = Daemon::start(config, DaemonOptions::default(), shutdown.clone())
            .await
            .expect("daemon");
        let states = d.wait_started(Duration::from_secs(120)).await;
        let ready = states
            .values()
            .filter(|s| **s == SessionState::Ready)
            .count();
        eprintln!(
            "{ready}/{CFS} Crazyflies ready after {:.1} s",
            started.elapsed().as_secs_f64()
        );
        Arc::new(d)
    });

    // The gRPC server on its own runtime.
    let server_rt = runtime("bench-server", 1);
    let listener = server_rt
        .block_on(tokio::net::TcpListener::bind("127.0.0.1:0"))
        .expect("bind");
    let addr = listener.local_addr().expect("addr");
    let api = Api::new(Arc::clone(&daemon));
    let token = shutdown.clone();
    let server = server_rt.spawn(async move {
        let opts = ServeOptions {
            listen: addr,
            tls: None,
            token: None,
            limits: Default::default(),
        };
        serve(api, opts, listener, token).await
    });

    // The subscribers on a third.
    let client_rt = runtime("bench-clients", 1);
    let seen: Arc<Mutex<Vec<Seen>>> = Arc::new(Mutex::new(
        (0..SUBSCRIBERS).map(|_| Seen::default()).collect(),
    ));
    let measuring = Arc::new(std::sync::atomic::AtomicBool::new(false));
    for i in 0..SUBSCRIBERS {
        let seen = Arc::clone(&seen);
        let measuring = Arc::clone(&measuring);
        client_rt.spawn(async move {
            let url = format!("http://{addr}");
            let mut c = loop {
                match pb::telemetry_client::TelemetryClient::connect(url.clone()).await {
                    Ok(c) => break c,
                    Err(_) => tokio::time::sleep(Duration::from_millis(20)).await,
                }
            };
            let mut s = c
                .stream_state(pb::StreamStateRequest {
                    target: None,
                    rate_hz: RATE_HZ,
                })
                .await
                .expect("stream")
                .into_inner();
            while let Ok(Some(m)) = s.message().await {
                let now = SystemTime::now();
                if !measuring.load(std::sync::atomic::Ordering::Relaxed) {
                    continue;
                }
                let Some(t) = m.time else { continue };
                let taken =
                    SystemTime::UNIX_EPOCH + Duration::new(t.seconds as u64, t.nanos as u32);
                let lat = now.duration_since(taken).unwrap_or(Duration::ZERO);
                let mut g = seen.lock().expect("lock");
                if let Some(e) = g.get_mut(i) {
                    e.latencies_ms.push(lat.as_secs_f64() * 1e3);
                    e.spans.push((taken, now));
                    e.batches += 1;
                    e.dropped = m.dropped;
                    e.states_per_batch = m.states.len();
                }
            }
        });
    }

    // The host-stall canary: a thread that only sleeps 1 ms at a time.
    let oversleep_ms: Arc<Mutex<Vec<f64>>> = Arc::default();
    // Wall-clock windows in which the canary was held off the CPU for more than 2 ms.
    let stalls: Arc<Mutex<Vec<(SystemTime, SystemTime)>>> = Arc::default();
    {
        let oversleep_ms = Arc::clone(&oversleep_ms);
        let stalls = Arc::clone(&stalls);
        let measuring = Arc::clone(&measuring);
        let shutdown = shutdown.clone();
        std::thread::Builder::new()
            .name("bench-canary".into())
            .spawn(move || {
                while !shutdown.is_cancelled() {
                    let t = Instant::now();
                    let wall = SystemTime::now();
                    std::thread::sleep(Duration::from_millis(1));
                    let late = t.elapsed().saturating_sub(Duration::from_millis(1));
                    if measuring.load(std::sync::atomic::Ordering::Relaxed) {
                        oversleep_ms
                            .lock()
                            .expect("lock")
                            .push(late.as_secs_f64() * 1e3);
                        if late > Duration::from_millis(2) {
                            let from = wall + Duration::from_millis(1);
                            stalls.lock().expect("lock").push((from, from + late));
                        }
                    }
                }
            })
            .expect("canary thread");
    }

    std::thread::sleep(WARMUP);
    let before: BTreeMap<&str, u64> = ["bench-server", "bench-daemon", "bench-clients"]
        .into_iter()
        .map(|p| (p, cpu_ns(p)))
        .collect();
    let dropped_before: Vec<u64> = seen
        .lock()
        .expect("lock")
        .iter()
        .map(|s| s.dropped)
        .collect();
    let t0 = Instant::now();
    measuring.store(true, std::sync::atomic::Ordering::Relaxed);
    std::thread::sleep(Duration::from_secs(secs));
    measuring.store(false, std::sync::atomic::Ordering::Relaxed);
    let wall = t0.elapsed();
    let after: BTreeMap<&str, u64> = before.keys().map(|p| (*p, cpu_ns(p))).collect();

    let g = seen.lock().expect("lock");
    let mut all: Vec<f64> = g
        .iter()
        .flat_map(|s| s.latencies_ms.iter().copied())
        .collect();
    let n = all.len();
    let p50 = quantile(&mut all, 0.50);
    let p99 = quantile(&mut all, 0.99);
    let max = all.last().copied().unwrap_or(f64::NAN);
    println!("radiod telemetry bench: {CFS} simulated CFs, {SUBSCRIBERS} subscribers at {RATE_HZ} Hz, {:.1} s", wall.as_secs_f64());
    println!(
        "added latency (batch taken -> client receipt) over {n} batches: p50 {p50:.3} ms, p99 {p99:.3} ms, max {max:.3} ms"
    );
    // The same figure without the batches that were in flight while the canary saw the host
    // stall: what radiod adds when the machine itself does not get in the way.
    let stalled = stalls.lock().expect("lock").clone();
    let mut clear: Vec<f64> = g
        .iter()
        .flat_map(|s| s.latencies_ms.iter().zip(&s.spans))
        .filter(|(_, (taken, received))| {
            !stalled
                .iter()
                .any(|(from, to)| taken <= to && from <= received)
        })
        .map(|(l, _)| *l)
        .collect();
    let excluded = n - clear.len();
    let c99 = quantile(&mut clear, 0.99);
    println!(
        "  outside host stalls ({excluded} batches in flight during one left out): p99 {c99:.3} ms, max {:.3} ms",
        clear.last().copied().unwrap_or(f64::NAN)
    );
    for (i, s) in g.iter().enumerate() {
        println!(
            "  subscriber {i}: {:.1} batches/s, {} states per batch, dropped {} during the run",
            s.batches as f64 / wall.as_secs_f64(),
            s.states_per_batch,
            s.dropped
                .saturating_sub(dropped_before.get(i).copied().unwrap_or(0))
        );
    }
    let mut o = oversleep_ms.lock().expect("lock").clone();
    let stalls = o.iter().filter(|v| **v > 5.0).count();
    let o99 = quantile(&mut o, 0.99);
    println!(
        "host stall (a bare thread's oversleep on 1 ms sleeps): p99 {o99:.3} ms, max {:.3} ms, {stalls} wakes > 5 ms late",
        o.last().copied().unwrap_or(f64::NAN)
    );
    for (p, b) in &before {
        let a = after.get(p).copied().unwrap_or(0);
        let share = (a.saturating_sub(*b)) as f64 / wall.as_nanos() as f64;
        println!("CPU {p}: {:.1} % of one core", share * 100.0);
    }
    drop(g);

    shutdown.cancel();
    let _ = server_rt.block_on(server);
    drop(client_rt);
    drop(server_rt);
    if let Ok(d) = Arc::try_unwrap(daemon) {
        daemon_rt.block_on(d.stop());
    }
}
