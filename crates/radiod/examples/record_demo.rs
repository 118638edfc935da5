//! Writes a short, synthetic recording of a three-CF swarm with every event kind:
//! `cargo run -p radiod --example record_demo -- OUT.mcap`.
//!
//! The CFs fly circles (so Foxglove's 3D panel has something to show); each round records a
//! pose, setpoint, log sample, console line and radio health per CF, plus a computation packet,
//! with controller changes and state transitions at the start and the end, marks, and the
//! geofence and the network's edges once a (recorded) second. It
//! prints `TOPIC<TAB>COUNT` per channel, which `tests/python/test_mcap_reader.py` checks the
//! file against, then `@file<TAB>PATH` for each file.
//!
//! `record_demo --split-after-ms MS OUT.mcap` writes the same run as a split recording: the
//! rounds 20 ms apart on tokio's paused clock, a flush every 100 ms, and a new file after
//! `MS` (`OUT.mcap`, then `OUT_0001.mcap`, …).

use std::path::PathBuf;
use std::time::Duration;

use crtp::thesis::ControllerType;
use radiod::record::event::*;
use radiod::record::{part_path, Recorder, RecorderConfig};

const CFS: [&str; 3] = ["cf1", "cf2", "cf3"];
const ROUNDS: u64 = 100;
/// 2024-01-01T00:00:00Z: a fixed start, so the demo file is the same every run.
const T0_NS: u64 = 1_704_067_200 * 1_000_000_000;
const DT_NS: u64 = 20_000_000;

const USAGE: &str = "usage: record_demo [--split-after-ms MS] OUT.mcap";

// The clock is paused so that a split recording's timing is the same every run; the plain
// demo never waits on it.
#[tokio::main(flavor = "current_thread", start_paused = true)]
async fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args: Vec<String> = std::env::args().skip(1).collect();
    let split = match args.iter().position(|a| a == "--split-after-ms") {
        Some(i) => {
            let ms: u64 = args
                .get(i + 1)
                .ok_or(USAGE)?
                .parse()
                .map_err(|e| format!("--split-after-ms: {e}"))?;
            args.drain(i..i + 2);
            Some(Duration::from_millis(ms))
        }
        None => None,
    };
    let out = PathBuf::from(args.first().ok_or(USAGE)?);
    let dir = out.parent().map(PathBuf::from).unwrap_or_default();
    let dir = if dir.as_os_str().is_empty() {
        PathBuf::from(".")
    } else {
        dir
    };
    let name = out
        .file_name()
        .and_then(|n| n.to_str())
        .ok_or("OUT must name a file")?
        .to_owned();
    // The recorder never overwrites a file; the demo is asked for this one by name.
    for i in 0.. {
        let f = part_path(&out, i);
        if !f.exists() {
            break;
        }
        std::fs::remove_file(&f)?;
    }
    let mut config = RecorderConfig {
        dir,
        file_name_template: name,
        // Small enough that the demo spans several chunks.
        chunk_size: 16 * 1024,
        // The demo outruns the actor on a current-thread runtime; it should lose nothing.
        queue_capacity: 1 << 16,
        // Every file of a split recording repeats it.
        metadata: std::collections::BTreeMap::from([(
            "experiment".to_owned(),
            std::collections::BTreeMap::from([(
                "description".to_owned(),
                "record_demo: three CFs flying circles".to_owned(),
            )]),
        )]),
        ..RecorderConfig::default()
    };
    if let Some(after) = split {
        config.split_after = after;
        config.flush_interval = Duration::from_millis(100);
    }
    let (rec, task) = Recorder::start(config, WallTime::from_unix_ns(T0_NS));
    let at = |i: u64| WallTime::from_unix_ns(T0_NS + i * DT_NS);

    rec.mark(at(0), "takeoff");
    for (k, cf) in CFS.iter().enumerate() {
        rec.record(
            at(0),
            StateTransition {
                cf: (*cf).into(),
                from: "connected".into(),
                to: "flying".into(),
                reason: "demo takeoff".into(),
            },
        );
        rec.record(
            at(0),
            ControllerChange {
                cf: (*cf).into(),
                controller: ControllerType::Pid,
                pid_gains: vec![PidGain {
                    index: k as u8,
                    kp: 2.0,
                    ki: 0.5,
                    kd: 0.1,
                    i_limit: 1.0,
                }],
                sgsf_rows: Vec::new(),
                thrust_controller_enabled: Some(true),
            },
        );
    }
    for i in 0..ROUNDS {
        let t = i as f64 * DT_NS as f64 * 1e-9;
        for (k, cf) in CFS.iter().enumerate() {
            let phase = t + k as f64 * 2.0 * std::f64::consts::PI / 3.0;
            let (x, y, z) = (phase.cos(), phase.sin(), 1.0);
            let yaw = phase + std::f64::consts::FRAC_PI_2;
            let cf = (*cf).to_owned();
            rec.record(
                at(i),
                Pose {
                    cf: cf.clone(),
                    position_m: [x, y, z],
                    orientation: [0.0, 0.0, (yaw / 2.0).sin(), (yaw / 2.0).cos()],
                },
            );
            rec.record(
                at(i),
                SetpointSent {
                    cf: cf.clone(),
                    x_m: x,
                    y_m: y,
                    z_m: -z,
                    yaw_rad: yaw,
                    base_thrust: 38_000,
                    flags: 0,
                    controller: ControllerType::Pid,
                    raw_packet: vec![0xc1, 0, 0, 0],
                },
            );
            rec.record(
                at(i),
                LogSample {
                    cf: cf.clone(),
                    block: "state".into(),
                    firmware_timestamp_ms: (i * 20) as u32,
                    variables: vec![("stateEstimate.x".into(), x), ("pm.vbat".into(), 3.9)],
                },
            );
            rec.record(
                at(i),
                ConsoleLine {
                    cf: cf.clone(),
                    level: LogLevel::Info,
                    text: format!("tick {i}"),
                },
            );
            rec.record(
                at(i),
                RadioHealth {
                    cf,
                    ack_rate: 0.99,
                    retries: 1,
                    rssi_dbm: Some(-48.0),
                    downlink_rate_hz: 100.0,
                    latency_ms: 2.5,
                    mocap_age_ms: Some(5.0),
                },
            );
        }
        let src = (i % 3) as u8;
        rec.record(
            at(i),
            ComputationPacket {
                source_agent: src,
                destination_agents: (0..3).filter(|&a| a != src).collect(),
                payload: vec![src; 29],
                localization: None,
            },
        );
        // Once a second, as the daemon's scene pump does.
        if i.is_multiple_of(1_000_000_000 / DT_NS) {
            rec.record(
                at(i),
                Geofence {
                    min_m: [-2.0, -2.0, 0.0],
                    max_m: [2.0, 2.0, 2.5],
                },
            );
            rec.record(
                at(i),
                NetworkScene {
                    edges: vec![EdgeRate {
                        src: 0,
                        dst: 1,
                        offered: 50,
                        delivered: 45,
                    }],
                    positions: [(0, [1.0, 0.0, -1.0]), (1, [-0.5, 0.87, -1.0])].into(),
                },
            );
        }
        if split.is_some() {
            tokio::time::sleep(Duration::from_nanos(DT_NS)).await;
        }
    }
    rec.mark(at(ROUNDS), "land");

    let stats = rec.finish().await?;
    task.await?;
    if stats.dropped != 0 {
        return Err(format!("{} events dropped", stats.dropped).into());
    }
    for (topic, n) in &stats.messages {
        println!("{topic}\t{n}");
    }
    for i in 0..stats.files {
        println!("@file\t{}", part_path(&out, i).display());
    }
    Ok(())
}
