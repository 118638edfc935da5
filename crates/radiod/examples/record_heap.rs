//! What the recorder holds as a recording grows: writes `--seconds N` of a swarm-like
//! recording, `--channels C` messages a second (one per channel, like a 16-vehicle run's pose,
//! setpoint, log and radio channels), on tokio's paused clock, so each second ends one chunk at
//! its flush exactly as in the daemon, split into files after `--split-after-s` (default 300).
//! Then it prints each file with its chunk-index count.
//!
//!     cargo build -p radiod --example record_heap
//!     heaptrack ./target/debug/examples/record_heap --seconds 1200 --split-after-s 3600
//!     heaptrack_print heaptrack.record_heap.*.zst | grep -A3 'peak heap'
//!
//! The heap figures (peak and what stays at the end) come from heaptrack, run over it;
//! docs/BENCHMARKS.md ("Soak") has the measurement this was written for.

use std::path::PathBuf;
use std::time::Duration;

use radiod::record::event::{ComputationPacket, LogSample, WallTime};
use radiod::record::{Recorder, RecorderConfig};

/// 2024-01-01T00:00:00Z.
const T0_NS: u64 = 1_704_067_200 * 1_000_000_000;

struct Args {
    seconds: u64,
    channels: u64,
    split_after_s: u64,
    dir: Option<PathBuf>,
}

fn args() -> Result<Args, String> {
    let mut a = Args {
        seconds: 600,
        channels: 65,
        split_after_s: radiod::record::DEFAULT_SPLIT_AFTER.as_secs(),
        dir: None,
    };
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        let mut value = || it.next().ok_or(format!("{flag} needs a value"));
        match flag.as_str() {
            "--seconds" => a.seconds = value()?.parse().map_err(|e| format!("--seconds: {e}"))?,
            "--channels" => {
                a.channels = value()?.parse().map_err(|e| format!("--channels: {e}"))?;
            }
            "--split-after-s" => {
                a.split_after_s = value()?
                    .parse()
                    .map_err(|e| format!("--split-after-s: {e}"))?;
            }
            "--dir" => a.dir = Some(PathBuf::from(value()?)),
            _ => {
                return Err(format!(
                    "unknown {flag}; usage: record_heap [--seconds N] [--channels C] \
                     [--split-after-s S] [--dir D]"
                ))
            }
        }
    }
    if a.channels == 0 {
        return Err("--channels must be at least 1".to_owned());
    }
    Ok(a)
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args = args()?;
    let tmp = tempfile::tempdir()?;
    let dir = args.dir.clone().unwrap_or_else(|| tmp.path().to_owned());
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .start_paused(true)
        .build()?;
    let stats = rt.block_on(async {
        let config = RecorderConfig {
            dir: dir.clone(),
            split_after: Duration::from_secs(args.split_after_s),
            ..RecorderConfig::default()
        };
        let (rec, task) = Recorder::start(config, WallTime::from_unix_ns(T0_NS));
        rec.opened().await?;
        for s in 0..args.seconds {
            let at = WallTime::from_unix_ns(T0_NS + s * 1_000_000_000);
            for c in 0..args.channels {
                // A log sample per vehicle channel; one computation packet stands for the rest.
                if c == 0 {
                    rec.record(
                        at,
                        ComputationPacket {
                            source_agent: 1,
                            destination_agents: vec![2],
                            payload: vec![0; 16],
                            localization: None,
                        },
                    );
                } else {
                    rec.record(
                        at,
                        LogSample {
                            cf: format!("cf{c}"),
                            block: "battery".into(),
                            firmware_timestamp_ms: s as u32,
                            variables: vec![("pm.vbat".into(), 3.7)],
                        },
                    );
                }
            }
            tokio::time::sleep(Duration::from_secs(1)).await;
        }
        let stats = rec.finish().await?;
        task.await?;
        Ok::<_, Box<dyn std::error::Error>>(stats)
    })?;
    let mut files: Vec<_> = std::fs::read_dir(&dir)?
        .filter_map(Result::ok)
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|x| x == "mcap"))
        .collect();
    files.sort();
    for f in &files {
        let bytes = std::fs::read(f)?;
        let summary = mcap::Summary::read(&bytes)?.ok_or("a file without a summary")?;
        println!(
            "{}\t{} bytes\t{} chunk indexes",
            f.file_name().unwrap_or_default().to_string_lossy(),
            bytes.len(),
            summary.chunk_indexes.len()
        );
    }
    println!(
        "{} messages in {} file(s), {} dropped",
        stats.messages_written,
        files.len(),
        stats.dropped
    );
    Ok(())
}
