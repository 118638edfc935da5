//! Mocap across hosts (docs/federation.md, "Mocap across hosts"), between real `radiod --sim`
//! processes on loopback: host a's simulated mocap (room `main`, named with `--sim-mocap-room`:
//! a federated `--sim` host's own room is `sim-<host>` otherwise) reaches hosts b and c, which
//! take the room from the federation (`--mocap-federation main`), in order; a Zenoh
//! subscriber that stops reading never slows what the others get; when a vanishes, b's and
//! c's vehicles go mocap-stale.
//!
//! Each simulated host has a world of its own, so b and c fly a simulated twin of a's `cf1`
//! (a name three hosts claim: that bars takeoff and leases, and nothing here flies) to have a
//! body in a's frames that their router hands to a vehicle.
//!
//! `measure_fanout_latency_and_federation_cpu` (ignored) takes the figures of
//! docs/BENCHMARKS.md: `cargo test -p radiod --test federation_mocap -- --ignored --nocapture`.
#![cfg(all(feature = "sim", feature = "federation"))]

#[path = "common/fed.rs"]
mod fed;

use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant, SystemTime};

use fed::{free_port, Host, LAB};
use prost::Message;
use radiod_api::v1 as pb;
use tokio_stream::StreamExt;

/// A frame as a test subscriber saw it: its sequence and when it arrived.
#[derive(Debug, Clone, Copy)]
struct Seen {
    epoch: u64,
    sequence: u64,
    at: Instant,
    /// Publisher's receive to this callback, one machine's one clock.
    latency: Option<Duration>,
}

/// A Zenoh client session of the test's own on `endpoint`; a small TCP receive buffer when
/// `rcvbuf` is set, so that a subscriber that stops reading fills it quickly.
async fn session(endpoint: &str, rcvbuf: Option<u32>) -> zenoh::Session {
    let mut c = zenoh::Config::default();
    c.insert_json5("mode", "\"client\"").unwrap();
    c.insert_json5("connect/endpoints", &format!("[\"{endpoint}\"]"))
        .unwrap();
    c.insert_json5("scouting/multicast/enabled", "false")
        .unwrap();
    if let Some(b) = rcvbuf {
        c.insert_json5("transport/link/tcp/so_rcvbuf", &b.to_string())
            .unwrap();
    }
    // The radiod serves gRPC a moment before its Zenoh session listens.
    let mut last = None;
    for _ in 0..300 {
        match zenoh::open(c.clone()).await {
            Ok(s) => return s,
            Err(e) => last = Some(e),
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    panic!("no Zenoh session to {endpoint} in 30 s: {last:?}");
}

fn seen(sample: &zenoh::sample::Sample) -> Seen {
    let f = pb::MocapFrame::decode(&*sample.payload().to_bytes()).unwrap();
    let latency = f
        .received
        .and_then(|t| SystemTime::try_from(t).ok())
        .and_then(|t| SystemTime::now().duration_since(t).ok());
    Seen {
        epoch: f.epoch_ns,
        sequence: f.sequence,
        at: Instant::now(),
        latency,
    }
}

fn key() -> String {
    format!("radiod/{LAB}/mocap/main/frame")
}

/// `cf1`'s pose times on `host` over `span`, from Telemetry.StreamState at 50 Hz.
async fn pose_times(host: &Host, span: Duration) -> Vec<Duration> {
    let mut t = pb::telemetry_client::TelemetryClient::new(host.channel().await);
    let mut stream = t
        .stream_state(pb::StreamStateRequest {
            target: Some(pb::Target {
                selector: Some(pb::target::Selector::Names(pb::CfNames {
                    names: vec!["cf1".into()],
                })),
            }),
            rate_hz: 50,
        })
        .await
        .unwrap()
        .into_inner();
    let end = Instant::now() + span;
    let mut out = Vec::new();
    while let Ok(Some(batch)) = tokio::time::timeout_at(end.into(), stream.next()).await {
        let batch = batch.unwrap();
        for s in batch.states {
            if let Some(ts) = s.pose_time {
                let t = SystemTime::try_from(ts).unwrap();
                out.push(t.duration_since(SystemTime::UNIX_EPOCH).unwrap());
            }
        }
    }
    out
}

/// Distinct poses among `times`. A batch shows a pose's capture time on the wall clock,
/// converted from the monotonic clock against the scheduler's own notion of now as each batch
/// is taken, which lags by up to tens of milliseconds on a loaded machine: one pose's time
/// moves from batch to batch, frames are 10 ms apart. So these times show that new poses
/// arrive, not their order; the order is checked on the sequence numbers a test subscriber
/// sees, and in `federation::mocap`'s unit tests (the inbox takes only newer frames).
fn distinct_poses(times: &[Duration]) -> usize {
    let mut t = times.to_vec();
    t.sort();
    t.dedup_by(|b, a| b.saturating_sub(*a) < Duration::from_millis(5));
    t.len()
}

/// cf1's health issues on `host`.
async fn issues(host: &Host) -> Vec<String> {
    let mut f = pb::fleet_client::FleetClient::new(host.channel().await);
    let r = f
        .get_cf(pb::GetCfRequest { cf: "cf1".into() })
        .await
        .unwrap()
        .into_inner();
    r.cf.and_then(|c| c.health)
        .map(|h| h.issues)
        .unwrap_or_default()
}

/// Host a's flags: its simulated world's mocap published as room `main`, which b and c take.
const SHARED_ROOM: [&str; 3] = ["--no-uwb", "--sim-mocap-room", "main"];

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_rooms_frames_reach_two_hosts_in_order_and_a_stalled_subscriber_stalls_nobody() {
    let dir = tempfile::tempdir().unwrap();
    // 20 bodies: about 1.7 kB a frame at 100 Hz, so a subscriber that stops reading fills
    // its connection's buffers within a few seconds.
    let a = Host::start_with(dir.path(), "a", 1, 20, &[], &SHARED_ROOM);
    let from_fed = ["--no-uwb", "--mocap-federation", "main"];
    let b = Host::start_with(dir.path(), "b", 1, 1, &[&a.zenoh], &from_fed);
    let c = Host::start_with(dir.path(), "c", 1, 1, &[&a.zenoh, &b.zenoh], &from_fed);
    for h in [&a, &b, &c] {
        h.fleet().await;
    }

    // The test's own two subscribers to a: one reads everything, one stops reading.
    let healthy: Arc<Mutex<Vec<Seen>>> = Arc::default();
    let stalled: Arc<Mutex<Vec<Seen>>> = Arc::default();
    let stall = Arc::new(AtomicBool::new(false));
    let s1 = session(&a.zenoh, None).await;
    let h = Arc::clone(&healthy);
    let _sub1 = s1
        .declare_subscriber(key())
        .callback(move |s| h.lock().unwrap().push(seen(&s)))
        .await
        .unwrap();
    let s2 = session(&a.zenoh, Some(4096)).await;
    let (st, flag) = (Arc::clone(&stalled), Arc::clone(&stall));
    let _sub2 = s2
        .declare_subscriber(key())
        .callback(move |s| {
            st.lock().unwrap().push(seen(&s));
            // A reader that stops: this callback blocks Zenoh's reception of this session
            // (a process of the test's own, apart from the radiods) until released.
            while flag.load(Ordering::Relaxed) {
                std::thread::sleep(Duration::from_millis(5));
            }
        })
        .await
        .unwrap();

    // Frames reach b and c: cf1's pose advances on both, and is fresh.
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        b.assert_running();
        c.assert_running();
        let (tb, tc) = tokio::join!(
            pose_times(&b, Duration::from_millis(1000)),
            pose_times(&c, Duration::from_millis(1000))
        );
        let (nb, nc) = (distinct_poses(&tb), distinct_poses(&tc));
        eprintln!(
            "cf1's poses in a second: b {nb} ({} batches), c {nc} ({} batches)",
            tb.len(),
            tc.len()
        );
        // 50 batches asked for in the second, of a pose renewed at 100 Hz; a loaded machine
        // delivers fewer batches, and 3 new poses show that the room's frames get through.
        if nb >= 3 && nc >= 3 {
            break;
        }
        assert!(
            Instant::now() < deadline,
            "a's frames did not reach b and c: {nb} and {nc} poses in a second\nb:\n{}\nc:\n{}",
            b.log_text(),
            c.log_text()
        );
    }
    for h in [&b, &c] {
        let i = issues(h).await;
        assert!(
            !i.iter().any(|s| s.contains("mocap stale")),
            "{}: {i:?}",
            h.name
        );
    }

    // The subscriber that reads everything gets one epoch's frames in order.
    let deadline = Instant::now() + Duration::from_secs(30);
    while healthy.lock().unwrap().len() < 200 {
        assert!(
            Instant::now() < deadline,
            "{} frames in 30 s",
            healthy.lock().unwrap().len()
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    {
        let seen = healthy.lock().unwrap();
        for w in seen.windows(2) {
            assert!(
                (w[0].epoch, w[0].sequence) < (w[1].epoch, w[1].sequence),
                "out of order: {:?} then {:?}",
                w[0],
                w[1]
            );
        }
    }

    // Stall one subscriber; the other's rate holds. How long a stall takes to fill the stalled
    // connection's queue depends on the machine's socket buffers (the publisher's send buffer
    // grows up to the kernel's limit, megabytes on some hosts), so the stall lengthens, 4 s,
    // then 8 s, then 16 s, until the released subscriber finds frames missing: a dropped them
    // for it instead of waiting (without a gap the stall never filled its queue, and the
    // healthy rate proved nothing).
    let rate = |from: Instant, to: Instant| {
        let n = healthy
            .lock()
            .unwrap()
            .iter()
            .filter(|s| s.at >= from && s.at < to)
            .count();
        n as f64 / to.duration_since(from).as_secs_f64()
    };
    let last_sequence = |seen: &Mutex<Vec<Seen>>| seen.lock().unwrap().last().map(|s| s.sequence);
    let mut gap = 0;
    for stall_s in [4, 8, 16] {
        let before_end = Instant::now();
        let before = rate(before_end - Duration::from_secs(2), before_end);
        let first_unseen = stalled.lock().unwrap().len();
        stall.store(true, Ordering::Relaxed);
        let stall_start = Instant::now();
        tokio::time::sleep(Duration::from_secs(stall_s)).await;
        let stall_end = Instant::now();
        let published = last_sequence(&healthy).unwrap_or(0);
        stall.store(false, Ordering::Relaxed);
        // b still takes the room at full rate while the stall lasts.
        let tb = pose_times(&b, Duration::from_millis(500)).await;
        let during = rate(stall_start + Duration::from_secs(1), stall_end);
        // A publisher that waited for the stalled one would fall to nothing once its queue is
        // full; half leaves room for a loaded machine's own unevenness (this test once read
        // 32 frames/s before a stall and 18 during it at load 16).
        assert!(
            during >= 0.5 * before,
            "a subscriber that stopped reading slowed the others: {before:.0} frames/s before, \
             {during:.0} during a {stall_s} s stall"
        );
        assert!(distinct_poses(&tb) >= 2, "{tb:?}");
        // The released subscriber drains what its queue held, then reaches the frames
        // published after the stall.
        let deadline = Instant::now() + Duration::from_secs(15);
        while last_sequence(&stalled).unwrap_or(0) <= published {
            assert!(
                Instant::now() < deadline,
                "the released subscriber did not catch up in 15 s: at {:?}, a published {published}",
                last_sequence(&stalled)
            );
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        gap = stalled.lock().unwrap()[first_unseen.saturating_sub(1)..]
            .windows(2)
            .map(|w| w[1].sequence.saturating_sub(w[0].sequence))
            .max()
            .unwrap_or(0);
        eprintln!(
            "healthy: {before:.0} frames/s before a {stall_s} s stall, {during:.0} during; \
             stalled: largest sequence gap {gap}"
        );
        if gap > 1 {
            break;
        }
    }
    assert!(
        gap > 1,
        "the stalled subscriber lost nothing in stalls of 4, 8 and 16 s ({} frames): the test \
         did not fill its queue",
        stalled.lock().unwrap().len()
    );

    // a vanishes: b's and c's cf1 go mocap-stale (200 ms), as with a local source gone quiet.
    drop(a);
    let deadline = Instant::now() + Duration::from_secs(10);
    for h in [&b, &c] {
        loop {
            h.assert_running();
            let i = issues(h).await;
            if i.iter().any(|s| s.contains("mocap stale")) {
                break;
            }
            assert!(
                Instant::now() < deadline,
                "{}: no mocap stale after a vanished: {i:?}",
                h.name
            );
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }
    drop((s1, s2));
}

/// The figures of docs/BENCHMARKS.md ("Federation"): fan-out latency on loopback, and the CPU
/// federation costs a host of 50 simulated Crazyflies.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[ignore = "a measurement (about a minute): run with --ignored --nocapture"]
async fn measure_fanout_latency_and_federation_cpu() {
    let dir = tempfile::tempdir().unwrap();
    let span = Duration::from_secs(20);
    let settle = Duration::from_secs(10);

    // 1. 50 Crazyflies, no federation: CPU over `span` after `settle`.
    let alone = {
        let grpc: std::net::SocketAddr = format!("127.0.0.1:{}", free_port()).parse().unwrap();
        let log = dir.path().join("alone.log");
        let child = Command::new(env!("CARGO_BIN_EXE_radiod"))
            .args(["--sim", "50", "--no-record", "--no-uwb", "--listen"])
            .arg(grpc.to_string())
            .arg("--recording-dir")
            .arg(dir.path().join("alone-rec"))
            .args(["--log", "warn"])
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(&log).unwrap())
            .spawn()
            .unwrap();
        let r = Host::new("alone", child, grpc, String::new(), log);
        r.fleet().await;
        tokio::time::sleep(settle).await;
        let c0 = r.cpu();
        tokio::time::sleep(span).await;
        r.cpu() - c0
    };

    // 2. The same host federated, with one other host taking its room's mocap and a test
    //    subscriber timing each frame.
    let a = Host::start_with(dir.path(), "a", 1, 50, &[], &SHARED_ROOM);
    let b = Host::start_with(
        dir.path(),
        "b",
        1,
        1,
        &[&a.zenoh],
        &["--no-uwb", "--mocap-federation", "main"],
    );
    a.fleet().await;
    b.fleet().await;
    let frames: Arc<Mutex<Vec<Seen>>> = Arc::default();
    let s = session(&a.zenoh, None).await;
    let f = Arc::clone(&frames);
    let _sub = s
        .declare_subscriber(key())
        .callback(move |s| f.lock().unwrap().push(seen(&s)))
        .await
        .unwrap();
    tokio::time::sleep(settle).await;
    let c0 = a.cpu();
    frames.lock().unwrap().clear();
    tokio::time::sleep(span).await;
    let federated = a.cpu() - c0;
    let mut lat: Vec<Duration> = frames
        .lock()
        .unwrap()
        .iter()
        .filter_map(|s| s.latency)
        .collect();
    lat.sort();
    let q = |p: f64| lat[((lat.len() - 1) as f64 * p) as usize];
    let load = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    println!(
        "fan-out latency over {} frames: p50 {:?}, p99 {:?}, max {:?}",
        lat.len(),
        q(0.5),
        q(0.99),
        q(1.0)
    );
    println!(
        "CPU of radiod --sim 50 over {span:?}: {alone:?} alone, {federated:?} federated \
         ({:.1} % of a core more); load {load}",
        (federated.as_secs_f64() - alone.as_secs_f64()) / span.as_secs_f64() * 100.0
    );
    drop(s);
}
