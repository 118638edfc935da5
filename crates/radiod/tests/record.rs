//! The recorder end to end: files written by `radiod::record` and read back with the `mcap`
//! crate (summary, message stream) and decoded with prost.
//!
//! The crash and signal tests run this same test binary as a child process, selecting only
//! themselves with `--exact`; the environment variable they set (`RADIOD_RECORD_CRASH_DIR`,
//! `RADIOD_RECORD_SIGNAL_DIR`) makes the test, in the child, play the child's role (a plain
//! function) instead of the parent's. The parent kills or signals it and reads what is left.

use std::collections::BTreeMap;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Duration;

use crtp::thesis::ControllerType;
use mcap::MessageStream;
use prost::Message as _;
use radiod::record::event::*;
use radiod::record::schema::{foxglove as fg, v1};
use radiod::record::{Compression, RecordError, Recorder, RecorderConfig};

const T0: WallTime = WallTime::from_unix_ns(1_700_000_000 * 1_000_000_000);
const CFS: [&str; 3] = ["cf1", "cf2", "cf3"];
const ROUNDS: u64 = 50;

fn at(i: u64) -> WallTime {
    WallTime::from_unix_ns(T0.unix_ns + i * 10_000_000)
}

/// Every kind of per-CF event for `cf` in round `i`.
fn cf_events(cf: &str, i: u64) -> Vec<Event> {
    let f = i as f64;
    vec![
        Pose {
            cf: cf.into(),
            position_m: [f, -f, 1.0],
            orientation: [0.0, 0.0, 0.0, 1.0],
        }
        .into(),
        SetpointSent {
            cf: cf.into(),
            x_m: f,
            y_m: 0.0,
            z_m: -1.0,
            yaw_rad: 0.0,
            base_thrust: 40_000,
            flags: 0,
            controller: ControllerType::Pid,
            raw_packet: vec![0xc1, 1, 2, 3],
        }
        .into(),
        LogSample {
            cf: cf.into(),
            block: "battery".into(),
            firmware_timestamp_ms: 1000 + i as u32,
            variables: vec![("pm.vbat".into(), 3.7), ("pm.state".into(), 0.0)],
        }
        .into(),
        ConsoleLine {
            cf: cf.into(),
            level: LogLevel::Info,
            text: format!("line {i}"),
        }
        .into(),
        ControllerChange {
            cf: cf.into(),
            controller: ControllerType::Sgsf,
            pid_gains: vec![PidGain {
                index: 2,
                kp: 1.5,
                ki: 0.1,
                kd: 0.2,
                i_limit: 5.0,
            }],
            sgsf_rows: vec![SgsfRow {
                row: 1,
                col: 0,
                values: vec![0.5; 6],
            }],
            thrust_controller_enabled: Some(true),
        }
        .into(),
        StateTransition {
            cf: cf.into(),
            from: "connecting".into(),
            to: "flying".into(),
            reason: "takeoff".into(),
        }
        .into(),
        RadioHealth {
            cf: cf.into(),
            ack_rate: 0.98,
            retries: 3,
            rssi_dbm: None,
            downlink_rate_hz: 100.0,
            // A recorder records: NaN is written as it is.
            latency_ms: f64::NAN,
            mocap_age_ms: Some(4.0),
        }
        .into(),
    ]
}

fn computation(i: u64) -> ComputationPacket {
    ComputationPacket {
        source_agent: (i % 3) as u8,
        destination_agents: vec![1, 2],
        payload: vec![i as u8; 8],
        localization: Some(Localization {
            src_agent: (i % 3) as u8,
            x_hat_m: 1.0,
            y_hat_m: 2.0,
            z_hat_m: 3.0,
            alpha: 0.0,
            beta: 0.0,
            gamma: 0.0,
            range_m: i as f64,
        }),
    }
}

fn config(dir: &Path) -> RecorderConfig {
    RecorderConfig {
        dir: dir.to_owned(),
        // Small chunks, so the run spans several.
        chunk_size: 4096,
        ..RecorderConfig::default()
    }
}

/// Messages readable from the start of `bytes`, up to the first record that does not parse.
fn readable_prefix(bytes: &[u8]) -> Vec<mcap::Message<'static>> {
    let Ok(stream) = MessageStream::new(bytes) else {
        return Vec::new();
    };
    stream.map_while(Result::ok).collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_run_with_every_event_kind_reads_back() {
    let dir = tempfile::tempdir().unwrap();
    let (rec, task) = Recorder::start(config(dir.path()), T0);
    assert_eq!(
        rec.current_file(),
        dir.path().join("radiod-20231114-221320.mcap")
    );
    rec.mark(T0, "start");
    for i in 0..ROUNDS {
        for cf in CFS {
            for ev in cf_events(cf, i) {
                assert!(rec.record(at(i), ev));
            }
        }
        assert!(rec.record(at(i), computation(i)));
    }
    let stats = rec.finish().await.unwrap();
    task.await.unwrap();
    assert!(stats.finished);
    assert_eq!(stats.dropped, 0);
    assert_eq!(stats.error, None);

    let mut expected: BTreeMap<String, (u64, &str)> = BTreeMap::new();
    for cf in CFS {
        for (leaf, schema) in [
            ("pose", "foxglove.PoseInFrame"),
            ("setpoint", "radiod.record.v1.Setpoint"),
            ("setpoint_pose", "foxglove.PoseInFrame"),
            ("log", "radiod.record.v1.LogSample"),
            ("console", "foxglove.Log"),
            ("controller", "radiod.record.v1.ControllerChange"),
            ("state", "radiod.record.v1.StateTransition"),
            ("radio", "radiod.record.v1.RadioHealth"),
        ] {
            expected.insert(format!("/cf/{cf}/{leaf}"), (ROUNDS, schema));
        }
    }
    expected.insert(
        "/tf".into(),
        (ROUNDS * CFS.len() as u64, "foxglove.FrameTransforms"),
    );
    expected.insert(
        "/computation".into(),
        (ROUNDS, "radiod.record.v1.ComputationPacket"),
    );
    expected.insert("/marks".into(), (1, "radiod.record.v1.Mark"));
    // The file's one `map` → `world` transform, before its first message.
    expected.insert("/tf_static".into(), (1, "foxglove.FrameTransforms"));

    let counts: BTreeMap<_, _> = expected.iter().map(|(t, (n, _))| (t.clone(), *n)).collect();
    assert_eq!(stats.messages, counts);

    let bytes = std::fs::read(rec.current_file()).unwrap();
    assert_eq!(stats.bytes_written, bytes.len() as u64);

    // The summary: every channel, with its schema, and the statistics' counts.
    let summary = mcap::Summary::read(&bytes).unwrap().expect("a summary");
    assert!(summary.chunk_indexes.len() > 1, "several chunks");
    let mcap_stats = summary.stats.as_ref().unwrap();
    assert_eq!(mcap_stats.message_count, counts.values().sum::<u64>());
    assert_eq!(summary.channels.len(), expected.len());
    for channel in summary.channels.values() {
        let (n, schema) = expected[&channel.topic];
        assert_eq!(channel.message_encoding, "protobuf");
        let s = channel.schema.as_ref().unwrap();
        assert_eq!((s.name.as_str(), s.encoding.as_str()), (schema, "protobuf"));
        assert!(!s.data.is_empty());
        assert_eq!(mcap_stats.channel_message_counts[&channel.id], n);
    }

    // The data section, streamed, agrees; and a few messages decode to what was recorded.
    let messages: Vec<_> = MessageStream::new(&bytes)
        .unwrap()
        .collect::<Result<_, _>>()
        .unwrap();
    let mut seen: BTreeMap<String, u64> = BTreeMap::new();
    for m in &messages {
        *seen.entry(m.channel.topic.clone()).or_default() += 1;
    }
    assert_eq!(seen, counts);

    let on = |topic: &'static str| messages.iter().filter(move |m| m.channel.topic == topic);
    let pose = on("/cf/cf2/pose").nth(7).unwrap();
    assert_eq!(pose.log_time, at(7).unix_ns);
    let pose = fg::PoseInFrame::decode(&pose.data[..]).unwrap();
    assert_eq!(pose.frame_id, "world");
    let p = pose.pose.unwrap().position.unwrap();
    assert_eq!((p.x, p.y, p.z), (7.0, -7.0, 1.0));

    let tf = on("/tf").next().unwrap();
    let tf = fg::FrameTransforms::decode(&tf.data[..]).unwrap();
    assert_eq!(tf.transforms[0].child_frame_id, "cf1");

    let radio = v1::RadioHealth::decode(&on("/cf/cf3/radio").next().unwrap().data[..]).unwrap();
    assert!(radio.latency_ms.is_nan());
    assert_eq!((radio.rssi_dbm, radio.mocap_age_ms), (None, Some(4.0)));

    let log = v1::LogSample::decode(&on("/cf/cf1/log").nth(3).unwrap().data[..]).unwrap();
    assert_eq!(log.firmware_timestamp_ms, 1003);
    assert_eq!(log.names, ["pm.vbat", "pm.state"]);
    assert_eq!(log.values, [3.7, 0.0]);

    let ctl =
        v1::ControllerChange::decode(&on("/cf/cf1/controller").next().unwrap().data[..]).unwrap();
    assert_eq!(ctl.controller(), v1::ControllerKind::Sgsf);
    assert_eq!(ctl.pid_gains[0].index, 2);
    assert_eq!(ctl.sgsf_rows[0].values.len(), 6);
    assert_eq!(ctl.thrust_controller_enabled, Some(true));

    let comp = v1::ComputationPacket::decode(&on("/computation").nth(4).unwrap().data[..]).unwrap();
    assert_eq!(comp.destination_agents, [1, 2]);
    assert_eq!(comp.payload, [4u8; 8]);
    assert_eq!(comp.localization.unwrap().range_m, 4.0);

    let mark = v1::Mark::decode(&on("/marks").next().unwrap().data[..]).unwrap();
    assert_eq!(mark.label, "start");

    // Sequence numbers count per channel.
    let seqs: Vec<u32> = on("/cf/cf1/state").map(|m| m.sequence).collect();
    assert_eq!(seqs, (0..ROUNDS as u32).collect::<Vec<_>>());
}

#[tokio::test(flavor = "current_thread")]
async fn a_full_queue_drops_and_counts_without_waiting() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = RecorderConfig {
        queue_capacity: 8,
        compression: Compression::Lz4,
        ..config(dir.path())
    };
    let (rec, task) = Recorder::start(cfg, T0);
    // On a current-thread runtime the actor cannot run until this test awaits, so the queue
    // fills after 8 events; `record` must return at once rather than wait for room.
    let accepted = (0..100).filter(|&i| rec.mark(at(i), "m")).count();
    assert_eq!(accepted, 8);
    assert_eq!(rec.stats().dropped, 92);

    let stats = rec.finish().await.unwrap();
    // The 8 marks and the file's `map` → `world` transform.
    assert_eq!(stats.messages_written, 9);
    assert_eq!(stats.dropped, 92);
    task.await.unwrap();

    // After finish: events are dropped, and finish answers the same again.
    assert!(!rec.mark(at(200), "late"));
    let again = rec.finish().await.unwrap();
    assert_eq!(again.messages_written, 9);
    assert_eq!(again.dropped, 93);
    let bytes = std::fs::read(rec.current_file()).unwrap();
    assert_eq!(readable_prefix(&bytes).len(), 9);
}

#[tokio::test(flavor = "current_thread")]
async fn a_missing_directory_is_a_typed_error_not_a_panic() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = config(&dir.path().join("does-not-exist"));
    let (rec, task) = Recorder::start(cfg, T0);
    for i in 0..10 {
        rec.record(at(i), computation(i));
    }
    let err = rec.finish().await.unwrap_err();
    assert!(
        matches!(
            err,
            RecordError::Create {
                kind: std::io::ErrorKind::NotFound,
                ..
            }
        ),
        "{err:?}"
    );
    task.await.unwrap();
    let stats = rec.stats();
    assert_eq!(stats.error, Some(err.clone()));
    assert_eq!(stats.dropped, 10);
    assert_eq!(stats.messages_written, 0);
    // Reported the same way again, and later events are still counted.
    assert_eq!(rec.finish().await.unwrap_err(), err);
    rec.record(at(11), computation(11));
    assert_eq!(rec.stats().dropped, 11);
    // `opened` says so too (StartRecording waits for it before reporting anything active).
    assert_eq!(rec.opened().await.unwrap_err(), err);
    assert!(!rec.stats().opened);
}

#[tokio::test(flavor = "current_thread")]
async fn opened_waits_until_the_file_exists() {
    let dir = tempfile::tempdir().unwrap();
    let (rec, task) = Recorder::start(config(dir.path()), T0);
    rec.opened().await.unwrap();
    assert!(rec.stats().opened);
    assert!(rec.current_file().exists());
    rec.finish().await.unwrap();
    task.await.unwrap();
}

#[tokio::test(flavor = "current_thread")]
async fn an_existing_file_is_never_overwritten() {
    let dir = tempfile::tempdir().unwrap();
    let (first, task) = Recorder::start(config(dir.path()), T0);
    first.mark(T0, "one");
    first.finish().await.unwrap();
    task.await.unwrap();
    let before = std::fs::read(first.current_file()).unwrap();

    let (second, task) = Recorder::start(config(dir.path()), T0);
    second.mark(T0, "two");
    let err = second.finish().await.unwrap_err();
    assert!(matches!(
        err,
        RecordError::Create {
            kind: std::io::ErrorKind::AlreadyExists,
            ..
        }
    ));
    task.await.unwrap();
    assert_eq!(std::fs::read(first.current_file()).unwrap(), before);
}

#[tokio::test(flavor = "current_thread")]
async fn dropping_every_handle_finishes_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let (rec, task) = Recorder::start(config(dir.path()), T0);
    let path = rec.current_file().to_owned();
    let clone = rec.clone();
    rec.mark(T0, "a");
    clone.mark(T0, "b");
    drop(rec);
    drop(clone);
    task.await.unwrap();
    let bytes = std::fs::read(path).unwrap();
    let summary = mcap::Summary::read(&bytes).unwrap().expect("a summary");
    // Two marks and the file's `map` → `world` transform.
    assert_eq!(summary.stats.unwrap().message_count, 3);
}

#[tokio::test(flavor = "current_thread")]
async fn unflushed_data_reaches_the_file_within_the_flush_interval() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = RecorderConfig {
        flush_interval: Duration::from_millis(50),
        // Large chunks: only the timer ends them.
        chunk_size: 1 << 30,
        ..config(dir.path())
    };
    let (rec, _task) = Recorder::start(cfg, T0);
    for i in 0..20 {
        rec.record(at(i), computation(i));
    }
    tokio::time::sleep(Duration::from_millis(300)).await;
    let stats = rec.stats();
    // 20 packets and the file's `map` → `world` transform.
    assert_eq!((stats.messages_written, stats.messages_flushed), (21, 21));
    assert!(stats.last_flush.is_some());
    // Not finished, no footer: yet every message is readable.
    let bytes = std::fs::read(rec.current_file()).unwrap();
    assert!(mcap::Summary::read(&bytes).is_err() || !stats.finished);
    assert_eq!(readable_prefix(&bytes).len(), 21);
    rec.finish().await.unwrap();
}

const CRASH_ENV: &str = "RADIOD_RECORD_CRASH_DIR";

/// The child's half of the crash test, writing into `dir`. Records forever at about 5 kHz
/// with a 50 ms flush interval, printing `@file PATH` once and `@flushed N` after every flush,
/// until it is killed (or, as a backstop, after 30 s).
fn crash_child(dir: std::ffi::OsString) {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async move {
        let cfg = RecorderConfig {
            dir: PathBuf::from(dir),
            flush_interval: Duration::from_millis(50),
            chunk_size: 1 << 20,
            ..RecorderConfig::default()
        };
        let (rec, _task) = Recorder::start(cfg, T0);
        println!("@file {}", rec.current_file().display());
        let mut last = 0;
        for i in 0..30_000u64 {
            for ev in cf_events(CFS[(i % 3) as usize], i) {
                rec.record(at(i), ev);
            }
            let flushed = rec.stats().messages_flushed;
            if flushed != last {
                last = flushed;
                println!("@flushed {flushed}");
            }
            tokio::time::sleep(Duration::from_millis(1)).await;
        }
    });
}

/// This test binary again, running only `test` with `env` set to `dir` (so that the test
/// plays its child's part), its stdout piped to the caller.
fn spawn_child(test: &str, env: &str, dir: &std::path::Path) -> std::process::Child {
    Command::new(std::env::current_exe().unwrap())
        .args(["--exact", test, "--nocapture", "--test-threads=1"])
        .env(env, dir)
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap()
}

#[test]
fn a_killed_recorder_leaves_a_file_readable_up_to_its_last_flush() {
    if let Some(dir) = std::env::var_os(CRASH_ENV) {
        crash_child(dir);
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let mut child = spawn_child(
        "a_killed_recorder_leaves_a_file_readable_up_to_its_last_flush",
        CRASH_ENV,
        dir.path(),
    );
    let stdout = BufReader::new(child.stdout.take().unwrap());
    let mut path = None;
    let mut flushes = 0;
    let mut flushed = 0u64;
    for line in stdout.lines() {
        let line = line.unwrap();
        // The harness may print its own text before ours on the same line.
        if let Some((_, p)) = line.split_once("@file ") {
            path = Some(PathBuf::from(p));
        } else if let Some((_, n)) = line.split_once("@flushed ") {
            flushed = n.parse().unwrap();
            flushes += 1;
            if flushes >= 5 {
                // SIGKILL: no destructor, no finish, no summary.
                child.kill().unwrap();
                break;
            }
        }
    }
    child.wait().unwrap();
    assert!(flushes >= 5, "the child stopped early");
    let bytes = std::fs::read(path.unwrap()).unwrap();

    // No footer: the summary cannot be read, but the data section can, up to the first
    // incomplete record, and it holds at least what had been flushed when we killed it.
    assert!(!matches!(mcap::Summary::read(&bytes), Ok(Some(_))));
    let messages = readable_prefix(&bytes);
    assert!(
        messages.len() as u64 >= flushed,
        "{} readable < {flushed} flushed",
        messages.len()
    );
    // The readable messages decode.
    let pose = messages
        .iter()
        .find(|m| m.channel.topic.ends_with("/pose"))
        .unwrap();
    fg::PoseInFrame::decode(&pose.data[..]).unwrap();
}

const SIGNAL_ENV: &str = "RADIOD_RECORD_SIGNAL_DIR";

/// The child's half of the signal test, writing into `dir`. Wires SIGTERM and SIGINT to
/// `finish` the way the daemon's `main` does, records until one arrives, then prints
/// `@finished N` with the number of messages written.
fn signal_child(dir: std::ffi::OsString) {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async move {
        use tokio::signal::unix::{signal, SignalKind};
        let mut term = signal(SignalKind::terminate()).unwrap();
        let mut int = signal(SignalKind::interrupt()).unwrap();
        let cfg = RecorderConfig {
            dir: PathBuf::from(dir),
            flush_interval: Duration::from_millis(50),
            ..RecorderConfig::default()
        };
        let (rec, task) = Recorder::start(cfg, T0);
        let producer = {
            let rec = rec.clone();
            tokio::spawn(async move {
                for i in 0.. {
                    rec.record(at(i), computation(i));
                    if i == 100 {
                        println!("@file {}", rec.current_file().display());
                    }
                    tokio::time::sleep(Duration::from_millis(1)).await;
                }
            })
        };
        tokio::select! {
            _ = term.recv() => {}
            _ = int.recv() => {}
            _ = tokio::time::sleep(Duration::from_secs(30)) => {}
        }
        let stats = rec.finish().await.unwrap();
        producer.abort();
        task.await.unwrap();
        println!("@finished {}", stats.messages_written);
    });
}

#[test]
fn sigterm_and_sigint_finish_the_file_cleanly() {
    if let Some(dir) = std::env::var_os(SIGNAL_ENV) {
        signal_child(dir);
        return;
    }
    for sig in ["-TERM", "-INT"] {
        let dir = tempfile::tempdir().unwrap();
        let mut child = spawn_child(
            "sigterm_and_sigint_finish_the_file_cleanly",
            SIGNAL_ENV,
            dir.path(),
        );
        let mut lines = BufReader::new(child.stdout.take().unwrap()).lines();
        let path = lines
            .by_ref()
            .map_while(Result::ok)
            .find_map(|l| l.split_once("@file ").map(|(_, p)| PathBuf::from(p)))
            .expect("the child's file");
        let status = Command::new("kill")
            .args([sig, &child.id().to_string()])
            .status()
            .unwrap();
        assert!(status.success());
        let written: u64 = lines
            .by_ref()
            .map_while(Result::ok)
            .find_map(|l| l.split_once("@finished ").map(|(_, n)| n.parse().unwrap()))
            .expect("the child reports finishing");
        // Read to the end: a closed pipe would fail the child's last prints.
        lines.for_each(drop);
        assert!(child.wait().unwrap().success(), "{sig}");

        let bytes = std::fs::read(path).unwrap();
        let summary = mcap::Summary::read(&bytes).unwrap().expect("a summary");
        assert_eq!(summary.stats.unwrap().message_count, written, "{sig}");
        assert!(written > 100);
    }
}

#[tokio::test(start_paused = true)]
async fn flushes_run_on_tokio_virtual_time() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = RecorderConfig {
        chunk_size: 1 << 30,
        ..config(dir.path())
    };
    let (rec, task) = Recorder::start(cfg, T0);
    for i in 0..30 {
        rec.record(at(i), computation(i));
    }
    // The default 1 s interval passes in virtual time, instantly.
    tokio::time::sleep(Duration::from_secs(3)).await;
    let stats = rec.stats();
    // 30 packets and the file's `map` → `world` transform.
    assert_eq!((stats.messages_written, stats.messages_flushed), (31, 31));
    let bytes = std::fs::read(rec.current_file()).unwrap();
    assert_eq!(readable_prefix(&bytes).len(), 31);
    rec.finish().await.unwrap();
    task.await.unwrap();
}

/// The bound on the recorder's memory. The `mcap` writer keeps one chunk index (an entry per
/// channel of the chunk) for every chunk of a file until it writes that file's summary, and the
/// recorder ends a chunk at every flush, once a second: before the recording was split, an
/// hour's file held 3600 of them (about 1.5 kB each for 65 channels; docs/BENCHMARKS.md,
/// "The recording's growth"). The summary's chunk indexes are exactly what the writer held, so counting them in each file
/// counts what the recorder ever held at once. 20 minutes of the default settings (one flush
/// a second, a file every 5 minutes), on tokio's paused clock.
#[tokio::test(start_paused = true)]
async fn a_long_recording_is_split_so_the_chunk_index_held_stays_bounded() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = RecorderConfig {
        dir: dir.path().to_owned(),
        metadata: BTreeMap::from([(
            "experiment".to_owned(),
            BTreeMap::from([("operator".to_owned(), "ada".to_owned())]),
        )]),
        ..RecorderConfig::default()
    };
    let per_file = cfg.split_after.as_secs() / cfg.flush_interval.as_secs();
    let (rec, task) = Recorder::start(cfg, T0);
    const SECONDS: u64 = 1200;
    for s in 0..SECONDS {
        for cf in CFS {
            for ev in cf_events(cf, s) {
                assert!(rec.record(at(s * 100), ev));
            }
        }
        tokio::time::sleep(Duration::from_secs(1)).await;
    }
    let first = rec.first_file().to_owned();
    let stats = rec.finish().await.unwrap();
    task.await.unwrap();
    assert_eq!(stats.dropped, 0);

    // The files are the first name and then `_0001`, `_0002`, … beside it, nothing else.
    let mut on_disk: Vec<PathBuf> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    on_disk.sort();
    let expected: Vec<PathBuf> = (0..stats.files)
        .map(|i| radiod::record::part_path(&first, i))
        .collect();
    assert_eq!(on_disk, expected);
    assert_eq!(
        expected[1].file_name().unwrap(),
        "radiod-20231114-221320_0001.mcap"
    );
    assert!(stats.files >= 4, "{} files", stats.files);

    let mut total_bytes = 0;
    let mut messages = 0;
    let mut sequences: BTreeMap<String, u32> = BTreeMap::new();
    let mut last_time = 0;
    for path in &expected {
        let bytes = std::fs::read(path).unwrap();
        total_bytes += bytes.len() as u64;
        let summary = mcap::Summary::read(&bytes)
            .unwrap()
            .expect("a summary in every file");
        // The bound: a file's chunks are its flushes (no chunk reaches 1 MiB here).
        let chunks = summary.chunk_indexes.len() as u64;
        assert!(
            (1..=per_file + 1).contains(&chunks),
            "{}: {chunks} chunk indexes, more than {per_file} + 1",
            path.display()
        );
        // Each file reads alone: its metadata, and every message with its channel and schema.
        let names: Vec<_> = summary.metadata_indexes.iter().map(|m| &m.name).collect();
        assert_eq!(names, ["experiment"], "{}", path.display());
        for m in MessageStream::new(&bytes).unwrap() {
            let m = m.unwrap();
            assert!(m.channel.schema.is_some());
            // Sequence numbers go on across files; time never goes back.
            let next = sequences.entry(m.channel.topic.clone()).or_insert(0);
            assert_eq!(
                m.sequence,
                *next,
                "{} in {}",
                m.channel.topic,
                path.display()
            );
            *next += 1;
            assert!(m.log_time >= last_time);
            last_time = m.log_time;
            messages += 1;
        }
    }
    assert_eq!(messages, stats.messages_written);
    assert_eq!(total_bytes, stats.bytes_written);
}

/// Every message of a file the daemon was killed in the middle of, read with the `mcap`
/// crate's record-by-record reader. Unlike [`readable_prefix`], any record that does not parse
/// (such as a chunk whose header still holds the writer's placeholder length) fails the test:
/// the file must be a complete MCAP as its last write left it.
fn every_message_of_a_killed_file(bytes: &[u8]) -> Vec<mcap::Message<'static>> {
    MessageStream::new(bytes)
        .expect("the file starts with the MCAP magic")
        .enumerate()
        .map(|(i, m)| m.unwrap_or_else(|e| panic!("record {i} does not parse: {e}")))
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn radiod_killed_mid_flight_leaves_every_flushed_message_readable() {
    use radiod_api::v1 as pb;

    let dir = tempfile::tempdir().unwrap();
    let addr = {
        let probe = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        probe.local_addr().unwrap()
    };
    let mut child = Command::new(env!("CARGO_BIN_EXE_radiod"))
        .args(["--sim", "1", "--listen", &addr.to_string()])
        .arg("--recording-dir")
        .arg(dir.path())
        .env_remove("RADIOD_TOKEN")
        .env_remove("RADIOD_LISTEN")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let mut channel = None;
    for _ in 0..300 {
        let ep = tonic::transport::Endpoint::from_shared(format!("http://{addr}")).unwrap();
        if let Ok(c) = ep.connect().await {
            channel = Some(c);
            break;
        }
        if let Some(status) = child.try_wait().unwrap() {
            panic!("radiod exited ({status}) before it served");
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let Some(channel) = channel else {
        child.kill().unwrap();
        panic!("radiod did not serve within 30 s");
    };
    let mut fleet = pb::fleet_client::FleetClient::new(channel.clone());
    let mut lease = pb::lease_client::LeaseClient::new(channel.clone());
    let mut flight = pb::flight_client::FlightClient::new(channel.clone());
    let mut recording = pb::recording_client::RecordingClient::new(channel);
    let target = || {
        Some(pb::Target {
            selector: Some(pb::target::Selector::Names(pb::CfNames {
                names: vec!["cf1".to_owned()],
            })),
        })
    };

    // Wait for the vehicle, take it off, let it fly for a while.
    let mut ready = false;
    for _ in 0..300 {
        let cf = fleet
            .get_cf(pb::GetCfRequest {
                cf: "cf1".to_owned(),
            })
            .await
            .ok()
            .and_then(|r| r.into_inner().cf);
        if cf.is_some_and(|c| c.state() == pb::FlightState::Ready) {
            ready = true;
            break;
        }
        if let Some(status) = child.try_wait().unwrap() {
            panic!("radiod exited ({status}) before cf1 was ready");
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    assert!(ready, "cf1 never became ready");
    let lease_id = lease
        .acquire_lease(pb::AcquireLeaseRequest {
            target: target(),
            holder: "crash test".to_owned(),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner()
        .lease
        .unwrap()
        .lease_id;
    flight
        .takeoff(pb::TakeoffRequest {
            target: target(),
            lease_id,
            height: 0.5,
            ..Default::default()
        })
        .await
        .unwrap();
    tokio::time::sleep(Duration::from_secs(4)).await;

    // What had been written by now is flushed within the 1 s flush interval: kill after 2.5 s.
    let before = recording
        .get_recording(pb::GetRecordingRequest {})
        .await
        .unwrap()
        .into_inner()
        .recording
        .expect("the startup recording");
    assert!(before.active && before.messages > 0, "{before:?}");
    tokio::time::sleep(Duration::from_millis(2500)).await;
    // SIGKILL: no signal handler, no finish, no summary.
    child.kill().unwrap();
    child.wait().unwrap();

    // The path is relative to the recording directory.
    let path = dir.path().join(&before.path);
    let bytes = std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    // A footer without a summary: the data section is read linearly.
    assert!(matches!(mcap::Summary::read(&bytes), Ok(None)));
    let messages = every_message_of_a_killed_file(&bytes);
    assert!(
        messages.len() as u64 >= before.messages,
        "{} readable < {} written 2.5 s before the kill",
        messages.len(),
        before.messages
    );
    // The flight is in it: poses, and the transition to flying.
    let flying = messages
        .iter()
        .filter(|m| m.channel.topic == "/cf/cf1/state")
        .map(|m| v1::StateTransition::decode(&m.data[..]).unwrap())
        .any(|t| t.to.eq_ignore_ascii_case("flying"));
    assert!(flying, "no transition to flying in the file");
    let pose = messages
        .iter()
        .find(|m| m.channel.topic == "/cf/cf1/pose")
        .expect("poses");
    fg::PoseInFrame::decode(&pose.data[..]).unwrap();
}
