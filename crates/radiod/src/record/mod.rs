//! The run recorder: MCAP files holding everything radiod saw and did, one run split into
//! files of bounded length.
//!
//! A [`Recorder`] actor owns the file being written. Anything in the daemon holds a cheap, cloneable
//! [`RecorderHandle`] and calls [`RecorderHandle::record`] with a timestamped
//! [`Event`]; the actor maps each event to a channel and a protobuf message (see
//! [`encode`]) and writes it with the `mcap` crate, chunked and optionally compressed.
//!
//! # Channels
//! | topic | schema (protobuf) |
//! |---|---|
//! | `/cf/<name>/pose` | `foxglove.PoseInFrame` (frame `world`) |
//! | `/tf` | `foxglove.FrameTransforms` (`world` → `<name>`, one per pose) |
//! | `/cf/<name>/setpoint` | `radiod.record.v1.Setpoint` |
//! | `/cf/<name>/setpoint_pose` | `foxglove.PoseInFrame` (the same setpoint as a pose) |
//! | `/cf/<name>/log` | `radiod.record.v1.LogSample` |
//! | `/cf/<name>/console` | `foxglove.Log` |
//! | `/cf/<name>/controller` | `radiod.record.v1.ControllerChange` |
//! | `/cf/<name>/state` | `radiod.record.v1.StateTransition` |
//! | `/cf/<name>/radio` | `radiod.record.v1.RadioHealth` |
//! | `/cf/<name>/battery` | `radiod.record.v1.Battery` |
//! | `/computation` | `radiod.record.v1.ComputationPacket` |
//! | `/marks` | `radiod.record.v1.Mark` |
//! | `/geofence` | `foxglove.SceneUpdate` (the box, once a second) |
//! | `/network` | `foxglove.SceneUpdate` (the edges, once a second; [`scene`]) |
//! | `/tf_static` | `foxglove.FrameTransforms` (`map` → `world`, once per file) |
//!
//! Metadata records ([`RecorderConfig::metadata`]) open the file: the daemon writes `radiod`
//! (its version) and, when StartRecording gives one, `experiment` (the client's free-form
//! description).
//!
//! Every schema record embeds a FileDescriptorSet ([`schema`]), so a file is readable without
//! this repository, and Foxglove recognises its well-known types and shows the swarm in 3D.
//!
//! # Invariants
//! - **Bounded queue, drop when full.** Handles reach the actor through a bounded
//!   `tokio::sync::mpsc` of [`RecorderConfig::queue_capacity`]. `record` uses `try_send`: when
//!   the queue is full the event is dropped and counted ([`RecorderStats::dropped`]), never
//!   waited for, so recording can never slow a radio. Only [`RecorderHandle::finish`] waits
//!   for room, since it must not be lost.
//! - **Crash loss is bounded by the flush interval.** The actor ends the current chunk and
//!   pushes it to the OS at least every [`RecorderConfig::flush_interval`] while there is
//!   unflushed data (and whenever a chunk reaches [`RecorderConfig::chunk_size`]). Chunks are
//!   built in memory and written whole, each write followed by a provisional end (DataEnd, a
//!   footer without a summary, the magic) that the next write overwrites, so a process killed
//!   at any moment leaves a complete MCAP, without a summary, holding every flushed message.
//! - **File IO never blocks the runtime.** Encoding and writing run on tokio's blocking pool,
//!   one batch of queued events at a time.
//! - **A recorder records.** Values are written as given (a NaN stays a NaN). An IO error
//!   (directory missing, disk full) is a typed [`RecordError`], reported once in the stats and
//!   by `finish`; afterwards the actor keeps draining its queue and counts every event as
//!   dropped. Nothing here panics on bad input.
//! - **The file is finished exactly once.** [`RecorderHandle::finish`] (the daemon's
//!   SIGTERM/SIGINT path) writes the summary and footer; later calls return the same outcome.
//!   If every handle is dropped first, the actor finishes the file itself, and if the runtime
//!   drops the actor mid-run, the `mcap` writer's own `Drop` writes the summary (best effort).
//! - **Memory is bounded whatever the recording's length.** The `mcap` writer keeps one
//!   chunk index per chunk (an entry per channel in it, about 1.5 kB for 65 channels) until it
//!   writes the file's summary, and nothing in its options stops that. So the recording is
//!   split: at the first flush after a file has been open [`RecorderConfig::split_after`]
//!   (tokio's clock), holds [`RecorderConfig::split_after_bytes`] or
//!   [`MAX_CHUNKS_PER_FILE`] chunks, that file gets its summary and footer, and the next
//!   message opens the next file, named by [`part_path`], with the same metadata records and
//!   its own schemas (each file reads alone); the sequence numbers go on. A split comes right
//!   after a flush, so it cuts no chunk and adds nothing to what a crash loses; the old file is
//!   complete before the new one is created, and no file is left without messages.
//! - **No clock inside.** Events carry their [`WallTime`], and the file name's
//!   timestamp is an argument to [`Recorder::start`].

pub mod encode;
pub mod event;
pub mod scene;
pub mod schema;
mod sink;

use std::collections::BTreeMap;
use std::io;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use tokio::sync::{mpsc, oneshot, watch};
use tokio::task::JoinHandle;
use tokio::time::{Instant, MissedTickBehavior};

use event::{Event, WallTime};
use schema::SchemaError;
use sink::{Opener, Sink, SinkOptions};

pub use sink::MAX_CHUNKS_PER_FILE;

/// Chunk compression.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Compression {
    /// Uncompressed chunks.
    None,
    /// Zstandard: the usual MCAP choice, best ratio.
    #[default]
    Zstd,
    /// LZ4: faster, larger.
    Lz4,
}

/// How a recording is written.
#[derive(Debug, Clone)]
pub struct RecorderConfig {
    /// The directory the file goes in. It must exist: a missing directory is reported as an
    /// error rather than created, since it usually means a mistyped path.
    pub dir: PathBuf,
    /// The file name, with `{date}` replaced by `YYYYMMDD` and `{time}` by `HHMMSS` (UTC) of
    /// the start time given to [`Recorder::start`].
    pub file_name_template: String,
    /// A chunk is ended once its uncompressed size passes this many bytes.
    pub chunk_size: u64,
    /// The longest unflushed data waits: the bound on what a crash loses.
    pub flush_interval: Duration,
    /// Events queued between the handles and the actor before `record` drops them.
    pub queue_capacity: usize,
    /// Chunk compression.
    pub compression: Compression,
    /// MCAP metadata records written at the start of every file, by record name (e.g. the
    /// experiment's description under `experiment`).
    pub metadata: BTreeMap<String, BTreeMap<String, String>>,
    /// A file is finished and the next one started at the first flush after it has been
    /// open this long (tokio's clock). See [`part_path`] for the names.
    pub split_after: Duration,
    /// … or once it holds this many bytes, whichever comes first.
    pub split_after_bytes: u64,
}

impl Default for RecorderConfig {
    fn default() -> Self {
        Self {
            dir: PathBuf::from("."),
            file_name_template: "radiod-{date}-{time}.mcap".to_owned(),
            chunk_size: 1024 * 1024,
            flush_interval: Duration::from_secs(1),
            queue_capacity: 4096,
            compression: Compression::Zstd,
            metadata: BTreeMap::new(),
            split_after: DEFAULT_SPLIT_AFTER,
            split_after_bytes: DEFAULT_SPLIT_AFTER_BYTES,
        }
    }
}

/// [`RecorderConfig::split_after`]'s default: five minutes, at most 300 chunk indexes held
/// (about 450 kB for 65 channels) at the recorder's one flush a second.
pub const DEFAULT_SPLIT_AFTER: Duration = Duration::from_secs(300);
/// [`RecorderConfig::split_after_bytes`]'s default: 512 MiB.
pub const DEFAULT_SPLIT_AFTER_BYTES: u64 = 512 << 20;

/// The path of file `index` of a recording whose first file is `first`: `first` itself for
/// 0, then `<stem>_0001.mcap`, `<stem>_0002.mcap`, … beside it (at least four digits, so a
/// listing sorts the files in order: `.` sorts before `_`). A name without the `.mcap`
/// extension gets the suffix at its end.
pub fn part_path(first: &Path, index: u32) -> PathBuf {
    if index == 0 {
        return first.to_owned();
    }
    let name = first
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let name = match name.strip_suffix(".mcap") {
        Some(stem) => format!("{stem}_{index:04}.mcap"),
        None => format!("{name}_{index:04}"),
    };
    first.with_file_name(name)
}

/// Why a recording failed. Cloneable so the stats can carry it to every handle.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum RecordError {
    /// The file could not be created (directory missing, not writable, file exists…).
    #[error("cannot create the recording {}: {message}", path.display())]
    Create {
        /// The file's path.
        path: PathBuf,
        /// The OS error's kind.
        kind: io::ErrorKind,
        /// The OS error's text.
        message: String,
    },
    /// Writing failed (disk full, IO error); the file ends at its last complete chunk.
    #[error("writing the recording failed: {message}")]
    Write {
        /// The OS error's kind, when the failure was an OS error.
        kind: Option<io::ErrorKind>,
        /// What failed.
        message: String,
    },
    /// The compiled-in schemas are broken (a build bug).
    #[error(transparent)]
    Schema(#[from] SchemaError),
    /// The actor task stopped without finishing the file (it panicked or was aborted).
    #[error("the recorder task stopped unexpectedly")]
    Stopped,
}

impl RecordError {
    fn create(path: &Path, e: &io::Error) -> Self {
        RecordError::Create {
            path: path.to_owned(),
            kind: e.kind(),
            message: e.to_string(),
        }
    }

    fn io(e: io::Error) -> Self {
        RecordError::Write {
            kind: Some(e.kind()),
            message: e.to_string(),
        }
    }

    fn write(e: mcap::McapError) -> Self {
        match &e {
            // The mcap error's text is generic; the OS error's says what happened.
            mcap::McapError::Io(io) => RecordError::Write {
                kind: Some(io.kind()),
                message: format!("{e}: {io}"),
            },
            _ => RecordError::Write {
                kind: None,
                message: e.to_string(),
            },
        }
    }
}

/// A snapshot of what the recorder has done.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RecorderStats {
    /// Messages written, per topic.
    pub messages: BTreeMap<String, u64>,
    /// Messages written in total.
    pub messages_written: u64,
    /// Messages on disk as of the last flush: what a crash now would keep.
    pub messages_flushed: u64,
    /// The size of every file so far, added up.
    pub bytes_written: u64,
    /// Files started so far: 1 once the first is open, one more at each split. File `i` is
    /// [`part_path`]`(first, i)`; all but the last are finished, each with its summary.
    pub files: u32,
    /// Events not recorded: the queue was full, or the recorder had failed or finished.
    pub dropped: u64,
    /// When the last flush completed (tokio's clock).
    pub last_flush: Option<Instant>,
    /// The file has been created and has its header ([`RecorderHandle::opened`]).
    pub opened: bool,
    /// The file has its summary and footer.
    pub finished: bool,
    /// The first error, if any; after it nothing more is written.
    pub error: Option<RecordError>,
}

/// Renders [`RecorderConfig::file_name_template`] for a start time.
pub fn file_name(template: &str, started_at: WallTime) -> String {
    let secs = started_at.unix_secs();
    let days = secs / 86_400;
    let rem = secs % 86_400;
    let (y, m, d) = civil_from_days(days);
    let date = format!("{y:04}{m:02}{d:02}");
    let time = format!("{:02}{:02}{:02}", rem / 3600, rem % 3600 / 60, rem % 60);
    template.replace("{date}", &date).replace("{time}", &time)
}

/// The proleptic Gregorian date of a day count since 1970-01-01: the standard "days to
/// civil" conversion over 400-year eras (146 097 days each), with years starting in March so
/// the leap day is last.
fn civil_from_days(days: u64) -> (u64, u64, u64) {
    let z = days + 719_468; // days from 0000-03-01 to 1970-01-01
    let era = z / 146_097;
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + u64::from(m <= 2);
    (y, m, d)
}

enum Command {
    Record(WallTime, Event),
    Finish(oneshot::Sender<Result<RecorderStats, RecordError>>),
}

/// What the actor publishes; the handles add their drop count.
#[derive(Debug, Clone, Default)]
struct WriterStatus {
    messages: BTreeMap<String, u64>,
    messages_written: u64,
    messages_flushed: u64,
    bytes_written: u64,
    files: u32,
    last_flush: Option<Instant>,
    opened: bool,
    finished: bool,
    error: Option<RecordError>,
}

#[derive(Debug)]
struct Shared {
    /// The first file.
    path: PathBuf,
    /// Counted by the handles (queue full or closed) and by the actor (after a failure).
    dropped: AtomicU64,
    status: watch::Receiver<WriterStatus>,
}

/// The recorder actor. See the module docs.
#[derive(Debug)]
pub struct Recorder;

impl Recorder {
    /// Starts recording into `config.dir` / the rendered file name, with `started_at` for the
    /// name's timestamp. Must be called inside a tokio runtime. Never fails: a file that cannot
    /// be created is reported through [`RecorderHandle::stats`] and [`RecorderHandle::finish`].
    ///
    /// The returned task ends once the file is finished (or every handle is gone).
    pub fn start(config: RecorderConfig, started_at: WallTime) -> (RecorderHandle, JoinHandle<()>) {
        let path = config
            .dir
            .join(file_name(&config.file_name_template, started_at));
        let opts = SinkOptions {
            chunk_size: config.chunk_size,
            compression: config.compression,
        };
        let first = path.clone();
        let open: Opener = Box::new(move |index| {
            let path = part_path(&first, index);
            // A new recording's later files must be free too: one would otherwise fail the
            // recording at its first split.
            let next = part_path(&first, 1);
            if index == 0 && next.exists() {
                let e = io::Error::new(
                    io::ErrorKind::AlreadyExists,
                    format!("{} of an earlier recording is there", next.display()),
                );
                return Err(RecordError::create(&path, &e));
            }
            sink::create(&path)
        });
        let metadata = config.metadata.clone();
        Self::start_with(config, path, move || Sink::start(open, opts, metadata))
    }

    /// [`Self::start`] with the file opened by `open` (on the blocking pool): tests use it to
    /// write to outputs that fail.
    fn start_with(
        config: RecorderConfig,
        path: PathBuf,
        open: impl FnOnce() -> Result<Sink, RecordError> + Send + 'static,
    ) -> (RecorderHandle, JoinHandle<()>) {
        // A zero capacity would make tokio panic; one slot is the least that can work.
        let (tx, rx) = mpsc::channel(config.queue_capacity.max(1));
        let (status_tx, status_rx) = watch::channel(WriterStatus::default());
        let shared = Arc::new(Shared {
            path: path.clone(),
            dropped: AtomicU64::new(0),
            status: status_rx,
        });
        // A zero interval would spin; a millisecond is already far below any use.
        let flush_interval = config.flush_interval.max(Duration::from_millis(1));
        let actor = Actor {
            rx,
            flush_interval,
            split_after: config.split_after,
            split_after_bytes: config.split_after_bytes,
            status: status_tx,
            shared: Arc::clone(&shared),
        };
        let task = tokio::spawn(actor.run(open));
        (RecorderHandle { tx, shared }, task)
    }
}

/// A cheap, cloneable way to record into the running recorder.
#[derive(Debug, Clone)]
pub struct RecorderHandle {
    tx: mpsc::Sender<Command>,
    shared: Arc<Shared>,
}

impl RecorderHandle {
    /// Queues `event`, stamped `at`, without waiting. Returns `false` when it was dropped
    /// instead: the queue was full, or the recorder has finished. Drops are counted in
    /// [`RecorderStats::dropped`]; the caller need not do anything about them.
    pub fn record(&self, at: WallTime, event: impl Into<Event>) -> bool {
        match self.tx.try_send(Command::Record(at, event.into())) {
            Ok(()) => true,
            Err(_) => {
                self.shared.dropped.fetch_add(1, Ordering::Relaxed);
                false
            }
        }
    }

    /// Records a marker with `label` on `/marks` (same drop policy as [`Self::record`]).
    pub fn mark(&self, at: WallTime, label: impl Into<String>) -> bool {
        self.record(at, Event::Mark(label.into()))
    }

    /// The file being written (the last one, once finished).
    pub fn current_file(&self) -> PathBuf {
        let files = self.shared.status.borrow().files;
        part_path(&self.shared.path, files.saturating_sub(1))
    }

    /// The recording's first file: the name it was started with.
    pub fn first_file(&self) -> &Path {
        &self.shared.path
    }

    /// What has been recorded so far.
    pub fn stats(&self) -> RecorderStats {
        let s = self.shared.status.borrow().clone();
        RecorderStats {
            messages: s.messages,
            messages_written: s.messages_written,
            messages_flushed: s.messages_flushed,
            bytes_written: s.bytes_written,
            files: s.files,
            dropped: self.shared.dropped.load(Ordering::Relaxed),
            last_flush: s.last_flush,
            opened: s.opened,
            finished: s.finished,
            error: s.error,
        }
    }

    /// Waits until the actor has created the file (Ok) or failed to (the error, which also
    /// stays in the stats). A caller that reports a recording as running waits for this
    /// first, so that a name the file system refuses is an error, not an active recording
    /// with no file.
    pub async fn opened(&self) -> Result<(), RecordError> {
        let mut rx = self.shared.status.clone();
        let st = rx
            .wait_for(|st| st.opened || st.error.is_some())
            .await
            .map(|st| st.clone());
        match st {
            Ok(st) => match st.error {
                Some(e) if !st.opened => Err(e),
                _ => Ok(()),
            },
            // The actor is gone without saying: it stopped.
            Err(_) => Err(RecordError::Stopped),
        }
    }

    /// Writes everything queued before this call, then the summary and footer, and stops the
    /// actor; events recorded afterwards are dropped. Idempotent: a second call (from any
    /// clone) returns the same outcome. Waits for queue room, unlike `record`.
    pub async fn finish(&self) -> Result<RecorderStats, RecordError> {
        let (reply_tx, reply_rx) = oneshot::channel();
        if self.tx.send(Command::Finish(reply_tx)).await.is_ok() {
            if let Ok(result) = reply_rx.await {
                return result;
            }
        }
        // The actor has already stopped: report how it ended.
        let stats = self.stats();
        match (&stats.error, stats.finished) {
            (Some(e), _) => Err(e.clone()),
            (None, true) => Ok(stats),
            (None, false) => Err(RecordError::Stopped),
        }
    }
}

/// Events taken from the queue per trip to the blocking pool: large enough that a busy swarm
/// costs few trips, small enough that one trip stays short.
const BATCH: usize = 256;

struct Actor {
    rx: mpsc::Receiver<Command>,
    flush_interval: Duration,
    split_after: Duration,
    split_after_bytes: u64,
    status: watch::Sender<WriterStatus>,
    shared: Arc<Shared>,
}

/// What one trip to the blocking pool did.
struct Trip {
    sink: Option<Box<Sink>>,
    error: Option<RecordError>,
    /// Events taken but not written (because of `error`).
    unwritten: u64,
    /// The counters of a sink lost to `error`, as they were when it failed: what the trip
    /// wrote before the failure is written, not dropped.
    last: Option<Tally>,
}

/// A sink's counters.
struct Tally {
    counts: BTreeMap<String, u64>,
    written: u64,
    bytes: u64,
    files: u32,
}

impl Tally {
    fn of(s: &Sink) -> Tally {
        Tally {
            counts: s.counts.clone(),
            written: s.written,
            bytes: s.bytes(),
            files: s.files(),
        }
    }
}

impl Actor {
    async fn run(mut self, open: impl FnOnce() -> Result<Sink, RecordError> + Send + 'static) {
        let created = tokio::task::spawn_blocking(open).await;
        let mut sink = match created {
            Ok(Ok(s)) => {
                let bytes = s.bytes();
                self.status.send_modify(|st| {
                    st.opened = true;
                    st.bytes_written = bytes;
                    st.files = 1;
                });
                Some(Box::new(s))
            }
            Ok(Err(e)) => {
                self.fail(e);
                None
            }
            Err(_) => {
                self.fail(RecordError::Stopped);
                None
            }
        };

        let mut ticker =
            tokio::time::interval_at(Instant::now() + self.flush_interval, self.flush_interval);
        ticker.set_missed_tick_behavior(MissedTickBehavior::Delay);
        let mut dirty = false;
        // When the file being written was opened, for `split_after`.
        let mut file_started = Instant::now();
        let mut batch = Vec::with_capacity(BATCH);
        let mut finish_replies = Vec::new();

        loop {
            tokio::select! {
                n = self.rx.recv_many(&mut batch, BATCH) => {
                    if n == 0 {
                        // Every handle is gone: nobody can ask for `finish`, so do it now.
                        break;
                    }
                    let mut events = Vec::with_capacity(n);
                    for cmd in batch.drain(..) {
                        match cmd {
                            Command::Record(..) if !finish_replies.is_empty() => {
                                // Queued after `finish`: too late for this file.
                                self.shared.dropped.fetch_add(1, Ordering::Relaxed);
                            }
                            Command::Record(at, ev) => events.push((at, ev)),
                            Command::Finish(reply) => finish_replies.push(reply),
                        }
                    }
                    if !events.is_empty() {
                        let files = self.status.borrow().files;
                        sink = self.write(sink, events).await;
                        dirty = sink.is_some();
                        // The first message after a split opened the next file.
                        if self.status.borrow().files != files {
                            file_started = Instant::now();
                        }
                    }
                    if !finish_replies.is_empty() {
                        break;
                    }
                }
                _ = ticker.tick() => {
                    if dirty {
                        let old = file_started.elapsed() >= self.split_after;
                        sink = self.flush(sink, old).await;
                        dirty = false;
                    }
                }
            }
        }

        let result = self.finish(sink).await;
        for reply in finish_replies {
            // A caller that stopped waiting does not need the answer.
            let _ = reply.send(result.clone());
        }
        // Anything still queued is not going to be written.
        self.rx.close();
        let mut left = 0u64;
        while let Ok(Command::Record(..)) | Ok(Command::Finish(_)) = self.rx.try_recv() {
            left += 1;
        }
        self.shared.dropped.fetch_add(left, Ordering::Relaxed);
    }

    /// Encodes and writes `events`; if the recorder has already failed, counts them dropped.
    async fn write(
        &self,
        sink: Option<Box<Sink>>,
        events: Vec<(WallTime, Event)>,
    ) -> Option<Box<Sink>> {
        let Some(mut s) = sink else {
            self.shared
                .dropped
                .fetch_add(events.len() as u64, Ordering::Relaxed);
            return None;
        };
        let total = events.len() as u64;
        let trip = tokio::task::spawn_blocking(move || {
            for (done, (at, ev)) in events.iter().enumerate() {
                for msg in encode::encode(*at, ev) {
                    if let Err(e) = s.write(*at, &msg) {
                        return Trip {
                            last: Some(Tally::of(&s)),
                            sink: None,
                            error: Some(e),
                            unwritten: total - done as u64,
                        };
                    }
                }
            }
            Trip {
                sink: Some(s),
                error: None,
                unwritten: 0,
                last: None,
            }
        })
        .await;
        self.land(trip, total, false)
    }

    /// Flushes, then splits the recording if the file is `old` ([`RecorderConfig::split_after`]),
    /// large ([`RecorderConfig::split_after_bytes`]) or holds [`MAX_CHUNKS_PER_FILE`] chunks:
    /// the file is finished, and the next message opens the next one.
    async fn flush(&self, sink: Option<Box<Sink>>, old: bool) -> Option<Box<Sink>> {
        let mut s = sink?;
        let max_bytes = self.split_after_bytes;
        let trip = tokio::task::spawn_blocking(move || {
            let outcome = s.flush().and_then(|()| {
                if old || s.file_bytes() >= max_bytes || s.file_chunks() >= MAX_CHUNKS_PER_FILE {
                    s.split()
                } else {
                    Ok(())
                }
            });
            match outcome {
                Ok(()) => Trip {
                    sink: Some(s),
                    error: None,
                    unwritten: 0,
                    last: None,
                },
                Err(e) => Trip {
                    last: Some(Tally::of(&s)),
                    sink: None,
                    error: Some(e),
                    unwritten: 0,
                },
            }
        })
        .await;
        self.land(trip, 0, true)
    }

    /// Takes a trip's outcome: publishes the sink's counters, or records the failure.
    fn land(
        &self,
        trip: Result<Trip, tokio::task::JoinError>,
        taken: u64,
        flushed: bool,
    ) -> Option<Box<Sink>> {
        let trip = trip.unwrap_or(Trip {
            sink: None,
            error: Some(RecordError::Stopped),
            unwritten: taken,
            last: None,
        });
        self.shared
            .dropped
            .fetch_add(trip.unwritten, Ordering::Relaxed);
        if let Some(e) = trip.error {
            self.fail(e);
        }
        if let Some(s) = &trip.sink {
            self.status.send_modify(|st| {
                st.messages.clone_from(&s.counts);
                st.messages_written = s.written;
                st.bytes_written = s.bytes();
                st.files = s.files();
                if flushed {
                    st.messages_flushed = s.written;
                    st.last_flush = Some(Instant::now());
                }
            });
        } else if let Some(t) = trip.last {
            self.status.send_modify(|st| {
                st.messages = t.counts;
                st.messages_written = t.written;
                st.bytes_written = t.bytes;
                st.files = t.files;
            });
        }
        trip.sink
    }

    async fn finish(&self, sink: Option<Box<Sink>>) -> Result<RecorderStats, RecordError> {
        if let Some(s) = sink {
            let written = s.written;
            let counts = s.counts.clone();
            let outcome = tokio::task::spawn_blocking(move || s.finish())
                .await
                .unwrap_or(Err(RecordError::Stopped));
            match outcome {
                Ok(bytes) => self.status.send_modify(|st| {
                    st.messages = counts;
                    st.messages_written = written;
                    st.messages_flushed = written;
                    st.bytes_written = bytes;
                    st.last_flush = Some(Instant::now());
                    st.finished = true;
                }),
                Err(e) => self.fail(e),
            }
        }
        let st = self.status.borrow().clone();
        match st.error {
            Some(e) => Err(e),
            None => Ok(RecorderStats {
                messages: st.messages,
                messages_written: st.messages_written,
                messages_flushed: st.messages_flushed,
                bytes_written: st.bytes_written,
                files: st.files,
                dropped: self.shared.dropped.load(Ordering::Relaxed),
                last_flush: st.last_flush,
                opened: st.opened,
                finished: st.finished,
                error: None,
            }),
        }
    }

    /// Records the first error; later ones are consequences of it and would only hide it.
    fn fail(&self, e: RecordError) {
        self.status.send_modify(|st| {
            if st.error.is_none() {
                st.error = Some(e);
            }
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::{Cursor, Seek, SeekFrom, Write};

    /// A disk that fills up after `room` bytes.
    struct FullDisk {
        inner: Cursor<Vec<u8>>,
        room: u64,
    }

    impl Write for FullDisk {
        fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
            if self.inner.position() + buf.len() as u64 > self.room {
                return Err(io::ErrorKind::StorageFull.into());
            }
            self.inner.write(buf)
        }
        fn flush(&mut self) -> io::Result<()> {
            Ok(())
        }
    }

    impl Seek for FullDisk {
        fn seek(&mut self, to: SeekFrom) -> io::Result<u64> {
            self.inner.seek(to)
        }
    }

    /// A recorder (512-byte chunks, no compression) writing to a disk with room for 8 KiB (the
    /// header, the `map` → `world` transform and its schema record take 1.2 KiB of it).
    fn full_disk_recorder() -> (RecorderHandle, JoinHandle<()>) {
        let config = RecorderConfig {
            chunk_size: 512,
            compression: Compression::None,
            ..RecorderConfig::default()
        };
        let opts = SinkOptions {
            chunk_size: config.chunk_size,
            compression: config.compression,
        };
        let open = move || {
            let disk: Opener = Box::new(|_| {
                Ok(Box::new(FullDisk {
                    inner: Cursor::new(Vec::new()),
                    room: 8192,
                }))
            });
            Sink::start(disk, opts, BTreeMap::new())
        };
        Recorder::start_with(config, PathBuf::from("full.mcap"), open)
    }

    /// The `map` → `world` transforms written: one per file that got a message.
    fn frames(stats: &RecorderStats) -> u64 {
        stats.messages.get("/tf_static").copied().unwrap_or(0)
    }

    #[tokio::test(flavor = "current_thread")]
    async fn a_full_disk_is_reported_once_and_later_events_are_counted_dropped() {
        let (rec, task) = full_disk_recorder();
        let payload = vec![0u8; 100];
        let packet = |i: u64| event::ComputationPacket {
            source_agent: (i % 7) as u8,
            destination_agents: vec![1],
            payload: payload.clone(),
            localization: None,
        };
        let mut accepted = 0u64;
        for i in 0..200 {
            if rec.record(WallTime::from_unix_ns(i), packet(i)) {
                accepted += 1;
            }
            // Let the actor drain, so every event reaches the (failing) writer.
            tokio::task::yield_now().await;
            tokio::time::sleep(Duration::from_millis(1)).await;
        }
        assert_eq!(accepted, 200);
        let err = rec.finish().await.unwrap_err();
        assert!(
            matches!(
                &err,
                RecordError::Write {
                    kind: Some(io::ErrorKind::StorageFull),
                    ..
                }
            ),
            "{err:?}"
        );
        task.await.unwrap();
        let stats = rec.stats();
        assert_eq!(stats.error, Some(err));
        // The file's `map` → `world` transform is a message of no event.
        let events_written = stats.messages_written - frames(&stats);
        assert!(events_written > 0 && events_written < 200);
        // Every event is either written or counted as dropped: nothing vanishes.
        assert_eq!(events_written + stats.dropped, 200);
        assert!(!stats.finished);
    }

    /// The disk fills in the middle of one batch: what that batch wrote before the failure
    /// is counted written, the rest dropped (the counts used to lose the written part, and
    /// the invariant above failed whenever a loaded machine batched events).
    #[tokio::test(flavor = "current_thread")]
    async fn a_disk_that_fills_mid_batch_loses_nothing_from_the_counts() {
        let (rec, task) = full_disk_recorder();
        // All queued before the actor runs once: they reach it as one batch.
        const N: u64 = 60;
        for i in 0..N {
            let ev = event::ComputationPacket {
                source_agent: 1,
                destination_agents: vec![2],
                payload: vec![0u8; 100],
                localization: None,
            };
            assert!(rec.record(WallTime::from_unix_ns(i), ev));
        }
        let err = rec.finish().await.unwrap_err();
        assert!(matches!(&err, RecordError::Write { .. }), "{err:?}");
        task.await.unwrap();
        let stats = rec.stats();
        let events_written = stats.messages_written - frames(&stats);
        assert!(events_written > 0 && events_written < N, "{stats:?}");
        assert_eq!(events_written + stats.dropped, N, "{stats:?}");
    }

    #[test]
    fn file_name_renders_utc_date_and_time() {
        // 2023-11-14T22:13:20Z
        let at = WallTime::from_unix_ns(1_700_000_000 * 1_000_000_000);
        assert_eq!(
            file_name("radiod-{date}-{time}.mcap", at),
            "radiod-20231114-221320.mcap"
        );
        assert_eq!(file_name("x-{date}", WallTime::default()), "x-19700101");
        // A leap day: 2024-02-29T00:00:59Z.
        let leap = WallTime::from_unix_ns(1_709_164_859 * 1_000_000_000);
        assert_eq!(file_name("{date}{time}", leap), "20240229000059");
    }
}
