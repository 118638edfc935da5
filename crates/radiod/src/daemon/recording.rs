//! The run's recording: started and stopped at run time, fed by every part of the daemon.
//!
//! [`Recording`] is a cheap handle over at most one [`RecorderHandle`] at a time. Events are
//! stamped with the wall clock as tokio sees it (the start's `SystemTime` plus tokio's elapsed
//! time since then), so a virtual-time test records a consistent timeline too.
//!
//! [`spawn_pump`] starts one small task per session that turns what the session publishes
//! into recorder events: state transitions, setpoints, log samples, console lines, and radio
//! health and the battery once a second. [`spawn_scenes`] records the geofence and the
//! computation network's edges once a second.
//!
//! # Queues
//! The recorder's own bounded queue (drop and count when full, [`RecorderStats::dropped`]);
//! a session's event `broadcast` (a lagging pump loses the oldest, logged). Nothing here waits
//! on the recorder, so a slow disk never slows a radio.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, PoisonError};
use std::time::{Duration, SystemTime};

use tokio::sync::broadcast::error::RecvError;
use tokio::task::JoinHandle;
use tokio_util::sync::CancellationToken;

use crate::config::{Config, RecordingSection};
use crate::fleet::{CfEvent, SessionHandle, SessionState, Sessions};
use crate::live::{LiveItem, LiveTap};
use crate::network::NetworkHandle;
use crate::record::event::{
    Battery, ConsoleLine, Event, LogLevel, LogSample, RadioHealth, SetpointSent, StateTransition,
    WallTime,
};
use crate::record::event::{Geofence, NetworkScene};
use crate::record::scene::{edge_rates, SCENE_PERIOD};
use crate::record::{
    part_path, RecordError, Recorder, RecorderConfig, RecorderHandle, RecorderStats,
};

/// Why a recording call failed.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum RecordingError {
    #[error("a recording is already running: {}", .0.display())]
    AlreadyRunning(PathBuf),
    #[error("no recording is running")]
    NotRunning,
    #[error("cannot create the recording directory {}: {message}", path.display())]
    Directory { path: PathBuf, message: String },
    #[error(transparent)]
    Record(#[from] RecordError),
}

/// A recording's files and what has gone into them.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordingInfo {
    /// The first file (the name the recording was started with).
    pub path: PathBuf,
    pub started: WallTime,
    pub stats: RecorderStats,
}

impl RecordingInfo {
    /// Every file of the recording so far, in order; the last is being written while the
    /// recording runs. Built from the count, so a long recording holds no list of names.
    pub fn files(&self) -> impl Iterator<Item = PathBuf> + '_ {
        (0..self.stats.files.max(1)).map(|i| part_path(&self.path, i))
    }
}

#[derive(Debug)]
struct Running {
    handle: RecorderHandle,
    task: JoinHandle<()>,
    started: WallTime,
}

#[derive(Debug)]
struct Inner {
    dir: PathBuf,
    split: RecordingSection,
    anchor_wall: SystemTime,
    anchor: tokio::time::Instant,
    running: Mutex<Option<Running>>,
    /// The live view's way in, once one runs (`crate::live`): every event recorded is offered
    /// to it too, whether or not a file is being written.
    live: std::sync::OnceLock<LiveTap>,
}

/// See the module docs. Cheap to clone.
#[derive(Debug, Clone)]
pub struct Recording {
    inner: Arc<Inner>,
}

impl Recording {
    /// Recordings go to `dir` unless a start names another, split into files as `split` says.
    pub fn new(dir: &Path, split: RecordingSection) -> Recording {
        Recording {
            inner: Arc::new(Inner {
                dir: dir.to_owned(),
                split,
                anchor_wall: SystemTime::now(),
                anchor: tokio::time::Instant::now(),
                running: Mutex::new(None),
                live: std::sync::OnceLock::new(),
            }),
        }
    }

    /// Now, on the recording's clock.
    pub fn now(&self) -> WallTime {
        let elapsed = tokio::time::Instant::now().saturating_duration_since(self.inner.anchor);
        WallTime::from_system_time(self.inner.anchor_wall + elapsed)
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Option<Running>> {
        self.inner
            .running
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
    }

    /// Start a new file in `dir` (default: the configured directory, created if missing).
    pub async fn start(&self, dir: Option<&Path>) -> Result<RecordingInfo, RecordingError> {
        self.start_named(dir, None, BTreeMap::new()).await
    }

    /// The configured directory.
    pub fn dir(&self) -> &Path {
        &self.inner.dir
    }

    /// [`Recording::start`] with the file's name (default: `radiod-{date}-{time}.mcap`) and
    /// the experiment's description, stored as the MCAP metadata record [`EXPERIMENT_METADATA`]
    /// (none when empty). Every file also gets a [`RADIOD_METADATA`] record.
    pub async fn start_named(
        &self,
        dir: Option<&Path>,
        file_name: Option<&str>,
        experiment: BTreeMap<String, String>,
    ) -> Result<RecordingInfo, RecordingError> {
        let dir = dir.unwrap_or(&self.inner.dir).to_owned();
        if let Some(r) = self.lock().as_ref() {
            return Err(RecordingError::AlreadyRunning(
                r.handle.current_file().to_owned(),
            ));
        }
        std::fs::create_dir_all(&dir).map_err(|e| RecordingError::Directory {
            path: dir.clone(),
            message: e.to_string(),
        })?;
        let started = self.now();
        let (handle, task) = Recorder::start(
            RecorderConfig {
                dir,
                file_name_template: file_name.map_or_else(
                    || RecorderConfig::default().file_name_template,
                    // Braces are the template's; a literal name must not be rewritten.
                    |n| n.replace(['{', '}'], "_"),
                ),
                metadata: metadata(experiment),
                split_after: self.inner.split.split_after(),
                split_after_bytes: self.inner.split.split_after_bytes(),
                ..RecorderConfig::default()
            },
            started,
        );
        // Running only once the file exists: a name the file system refuses (too long, a
        // NUL) is this call's error, not an active recording without a file.
        if let Err(e) = handle.opened().await {
            // The actor drains and ends by itself once the handle is gone.
            drop(handle);
            let _ = task.await;
            return Err(RecordingError::Record(e));
        }
        let mut slot = self.lock();
        if let Some(r) = slot.as_ref() {
            // Another start won the race; this one's file is abandoned empty.
            task.abort();
            return Err(RecordingError::AlreadyRunning(
                r.handle.current_file().to_owned(),
            ));
        }
        let info = RecordingInfo {
            path: handle.first_file().to_owned(),
            started,
            stats: handle.stats(),
        };
        tracing::info!(file = %info.path.display(), "recording");
        *slot = Some(Running {
            handle,
            task,
            started,
        });
        Ok(info)
    }

    /// Finish the file (summary and footer). `Ok(None)` when nothing was running.
    pub async fn stop(&self) -> Result<Option<RecordingInfo>, RecordingError> {
        let Some(r) = self.lock().take() else {
            return Ok(None);
        };
        let stats = r.handle.finish().await?;
        let _ = r.task.await;
        tracing::info!(file = %r.handle.first_file().display(), files = stats.files, messages = stats.messages_written, "recording finished");
        Ok(Some(RecordingInfo {
            path: r.handle.first_file().to_owned(),
            started: r.started,
            stats,
        }))
    }

    /// The recording running, if any.
    pub fn current(&self) -> Option<RecordingInfo> {
        self.lock().as_ref().map(|r| RecordingInfo {
            path: r.handle.first_file().to_owned(),
            started: r.started,
            stats: r.handle.stats(),
        })
    }

    /// Record `event` now, and offer it to the live view if one runs (its own queue, its own
    /// drop count). `false` if nothing is recording or the queue was full (counted).
    pub fn record(&self, event: impl Into<Event>) -> bool {
        let at = self.now();
        let event = event.into();
        if let Some(live) = self.inner.live.get() {
            live.offer(LiveItem {
                at,
                event: event.clone(),
            });
        }
        match self.lock().as_ref() {
            Some(r) => r.handle.record(at, event),
            None => false,
        }
    }

    /// Sends every recorded event to the live view from now on. Once per run: a second call is
    /// ignored (one view per daemon).
    pub fn attach_live(&self, tap: LiveTap) {
        let _ = self.inner.live.set(tap);
    }

    /// A labelled mark on `/marks`.
    pub fn mark(&self, label: impl Into<String>) -> Result<(), RecordingError> {
        let at = self.now();
        let label = label.into();
        if let Some(live) = self.inner.live.get() {
            live.offer(LiveItem {
                at,
                event: Event::Mark(label.clone()),
            });
        }
        match self.lock().as_ref() {
            Some(r) => {
                r.handle.mark(at, label);
                Ok(())
            }
            None => Err(RecordingError::NotRunning),
        }
    }
}

/// How often each session's radio health is recorded.
/// The MCAP metadata record that holds StartRecording's `metadata` (the experiment's own
/// description, free-form keys and values).
pub const EXPERIMENT_METADATA: &str = "experiment";
/// The MCAP metadata record radiod writes into every file: `version`.
pub const RADIOD_METADATA: &str = "radiod";

/// The metadata records of a new file.
fn metadata(experiment: BTreeMap<String, String>) -> BTreeMap<String, BTreeMap<String, String>> {
    let mut m = BTreeMap::new();
    m.insert(
        RADIOD_METADATA.to_owned(),
        BTreeMap::from([("version".to_owned(), env!("CARGO_PKG_VERSION").to_owned())]),
    );
    if !experiment.is_empty() {
        m.insert(EXPERIMENT_METADATA.to_owned(), experiment);
    }
    m
}

pub const HEALTH_PERIOD: Duration = Duration::from_secs(1);

/// One pump task per session (module docs).
pub fn spawn_pump(
    fleet: &Sessions,
    recording: &Recording,
    shutdown: &CancellationToken,
) -> Vec<JoinHandle<()>> {
    fleet
        .sessions()
        .into_iter()
        .map(|(name, h)| spawn_pump_for(name, &h, recording.clone(), shutdown.clone()))
        .collect()
}

/// The pump of one session; it ends with the session (its status `watch` closes) or
/// `shutdown`.
pub fn spawn_pump_for(
    name: String,
    h: &SessionHandle,
    recording: Recording,
    shutdown: CancellationToken,
) -> JoinHandle<()> {
    let mut status = h.status();
    let mut events = h.subscribe();
    let rec = recording;
    let token = shutdown;
    tokio::spawn(async move {
        let mut state = status.borrow().state;
        let mut setpoint = None;
        let mut health = tokio::time::interval(HEALTH_PERIOD);
        health.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        rec.record(StateTransition {
            cf: name.clone(),
            from: String::new(),
            to: state_name(state).to_owned(),
            reason: "session started".to_owned(),
        });
        loop {
            tokio::select! {
                () = token.cancelled() => return,
                r = status.changed() => {
                    if r.is_err() {
                        return;
                    }
                    let s = status.borrow_and_update().clone();
                    if s.state != state {
                        rec.record(StateTransition {
                            cf: name.clone(),
                            from: state_name(state).to_owned(),
                            to: state_name(s.state).to_owned(),
                            reason: s.last_error.clone().unwrap_or_default(),
                        });
                        state = s.state;
                    }
                    if s.setpoint != setpoint {
                        setpoint = s.setpoint;
                        if let Some(sp) = s.setpoint {
                            rec.record(SetpointSent {
                                cf: name.clone(),
                                x_m: f64::from(sp.pos_m[0]),
                                y_m: f64::from(sp.pos_m[1]),
                                z_m: f64::from(sp.pos_m[2]),
                                yaw_rad: f64::from(sp.yaw_rad),
                                base_thrust: sp.base_thrust,
                                flags: 0,
                                controller: crtp::thesis::ControllerType::Pid,
                                raw_packet: Vec::new(),
                            });
                        }
                    }
                }
                e = events.recv() => match e {
                    Ok(CfEvent::Log { block, timestamp_ms, values, .. }) => {
                        rec.record(LogSample {
                            cf: name.clone(),
                            block,
                            firmware_timestamp_ms: timestamp_ms,
                            variables: values,
                        });
                    }
                    Ok(CfEvent::Console { line, .. }) => {
                        rec.record(ConsoleLine {
                            cf: name.clone(),
                            level: LogLevel::Unknown,
                            text: line,
                        });
                    }
                    // The network records computation traffic with its destinations.
                    Ok(CfEvent::Computation { .. }) => {}
                    // The API's own log blocks: their subscribers decode them.
                    Ok(CfEvent::LogRaw { .. }) => {}
                    // A gateway client's business (the high-level commander's results).
                    Ok(CfEvent::HighLevelReply { .. }) => {}
                    Err(RecvError::Lagged(n)) => {
                        tracing::warn!(cf = %name, lost = n, "recording fell behind a session's events");
                    }
                    Err(RecvError::Closed) => return,
                },
                _ = health.tick() => {
                    let s = status.borrow().clone();
                    if let Some(v) = s.battery_v {
                        rec.record(Battery {
                            cf: name.clone(),
                            voltage_v: f64::from(v),
                            pm_state: s.pm_state,
                        });
                    }
                    rec.record(RadioHealth {
                        cf: name.clone(),
                        ack_rate: f64::from(s.health.ack_rate.unwrap_or(0.0)),
                        retries: u32::try_from(s.health.retries).unwrap_or(u32::MAX),
                        rssi_dbm: s.health.rssi_dbm.map(|r| -f64::from(r)),
                        downlink_rate_hz: f64::from(s.health.downlink_hz),
                        latency_ms: s.health.latency.map_or(0.0, |l| l.as_secs_f64() * 1e3),
                        mocap_age_ms: s.mocap_age.map(|a| a.as_secs_f64() * 1e3),
                    });
                }
            }
        }
    })
}

/// The scene pump: every [`SCENE_PERIOD`], the config's geofence (`/geofence`) and the
/// computation network (`/network`: each edge's traffic over the period, between its two
/// agents' latest poses) go to [`Recording::record`], so a recording has them as the live
/// view does. Ends with `shutdown`.
///
/// Its one wait is on the network task (its graph and statistics), at most one period per
/// call; a network that does not answer costs that second's network scene, nothing else.
pub fn spawn_scenes(
    config: &Config,
    fleet: Arc<Sessions>,
    network: NetworkHandle,
    recording: &Recording,
    shutdown: &CancellationToken,
) -> JoinHandle<()> {
    let fence = Geofence {
        min_m: config.geofence.min_m,
        max_m: config.geofence.max_m,
    };
    let rec = recording.clone();
    let token = shutdown.clone();
    tokio::spawn(async move {
        let mut tick = tokio::time::interval(SCENE_PERIOD);
        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        // Each edge's counters at the last tick: the window's traffic is the difference.
        let mut previous = BTreeMap::new();
        loop {
            tokio::select! {
                () = token.cancelled() => return,
                _ = tick.tick() => {}
            }
            rec.record(fence);
            let asked = tokio::time::timeout(SCENE_PERIOD, async {
                (network.graph().await, network.stats().await)
            })
            .await;
            let Ok((Ok(graph), Ok(stats))) = asked else {
                continue;
            };
            let edges: Vec<(u8, u8)> = graph.edges.iter().map(|e| (e.src, e.dst)).collect();
            let edges = edge_rates(&edges, &stats.edges, &mut previous);
            rec.record(NetworkScene {
                edges,
                positions: agent_positions(&fleet),
            });
        }
    })
}

/// Agent → the latest pose (NED) of its vehicle, for every session with an agent and a pose.
fn agent_positions(fleet: &Sessions) -> BTreeMap<u8, [f64; 3]> {
    fleet
        .sessions()
        .into_iter()
        .filter_map(|(name, h)| {
            let agent = fleet.crazyflie_config(&name).ok()?.agent?;
            let p = h.status().borrow().pose?;
            Some((agent, [f64::from(p.x), f64::from(p.y), f64::from(p.z)]))
        })
        .collect()
}

/// A state's name as recorded and as the API shows it.
pub fn state_name(s: SessionState) -> &'static str {
    match s {
        SessionState::Connecting => "connecting",
        SessionState::Initializing => "initializing",
        SessionState::Ready => "ready",
        SessionState::TakingOff => "taking_off",
        SessionState::Flying => "flying",
        SessionState::Landing => "landing",
        SessionState::Landed => "landed",
        SessionState::Lost => "lost",
        SessionState::Emergency => "emergency",
    }
}

impl crate::network::daemon::TraceSink for Recording {
    fn record_packet(&self, packet: crate::record::event::ComputationPacket) -> bool {
        self.record(packet)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test(start_paused = true)]
    async fn a_split_recording_reports_every_file_in_order() {
        let dir = tempfile::tempdir().unwrap();
        let split = RecordingSection {
            split_after_s: 1,
            split_after_mb: 512,
        };
        let rec = Recording::new(dir.path(), split);
        let started = rec
            .start_named(None, Some("run.mcap"), BTreeMap::new())
            .await
            .unwrap();
        let first = dir.path().join("run.mcap");
        assert_eq!(
            started.files().collect::<Vec<_>>(),
            std::slice::from_ref(&first)
        );
        const MARKS: u64 = 35;
        for i in 0..MARKS {
            assert!(rec.record(Event::Mark(format!("m{i}"))));
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
        assert!(rec.current().unwrap().stats.files >= 3);
        let info = rec.stop().await.unwrap().unwrap();
        let files: Vec<PathBuf> = info.files().collect();
        assert_eq!(files.len() as u32, info.stats.files);
        assert_eq!(files[0], first);
        assert_eq!(files[1], dir.path().join("run_0001.mcap"));
        // What is on disk is those files, and nothing else.
        let mut on_disk: Vec<PathBuf> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().path())
            .collect();
        on_disk.sort();
        assert_eq!(on_disk, files);
        // Each is finished with its summary and the radiod metadata, and opens with its one
        // `/tf_static` transform; together they hold every mark once.
        let mut marks = 0;
        let mut bytes_total = 0;
        for f in &files {
            let bytes = std::fs::read(f).unwrap();
            bytes_total += bytes.len() as u64;
            let summary = mcap::Summary::read(&bytes).unwrap().expect("a summary");
            marks += summary.stats.unwrap().message_count - 1;
            assert_eq!(summary.metadata_indexes.len(), 1);
            assert_eq!(summary.metadata_indexes[0].name, RADIOD_METADATA);
        }
        assert_eq!(marks, MARKS);
        assert_eq!(info.stats.bytes_written, bytes_total);
    }
}
