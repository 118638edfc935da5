//! The blocking half of the recorder: one MCAP file, its schemas and channels. Only the
//! recorder actor calls it, from the blocking thread pool, so file IO never stalls the async
//! runtime.

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::{self, Seek, SeekFrom, Write};
use std::path::Path;
use std::sync::{Arc, Mutex, PoisonError};

use mcap::records::MessageHeader;
use mcap::write::NoSeek;

use super::encode::{static_frames, Encoded};
use super::event::WallTime;
use super::schema::{SchemaKind, MESSAGE_ENCODING, SCHEMA_ENCODING};
use super::{Compression, RecordError};

/// Where the mcap writer's bytes land first: memory shared with the [`Sink`], which passes
/// them to the file only once the writer's call has returned. The writer builds each chunk in
/// memory (`disable_seeking`) and hands it over whole, so what the sink passes on always ends
/// on a record boundary. (Written straight to the file, the writer puts a placeholder chunk
/// header, length 2^64 - 1, on disk and patches it when the chunk ends; a process killed in
/// between left a file no standard reader could get past.)
#[derive(Debug, Default, Clone)]
struct Staging(Arc<Mutex<Vec<u8>>>);

impl Staging {
    fn take(&self) -> Vec<u8> {
        std::mem::take(&mut *self.0.lock().unwrap_or_else(PoisonError::into_inner))
    }
}

impl Write for Staging {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        self.0
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .extend_from_slice(buf);
        Ok(buf.len())
    }

    fn flush(&mut self) -> io::Result<()> {
        Ok(())
    }
}

/// Where the bytes go: a file, or in tests a writer that fails on cue. The sink writes it
/// only whole records, and seeks only back over its own provisional end.
pub(super) trait Output: Write + Seek + Send {}
impl<T: Write + Seek + Send> Output for T {}

/// What follows the data on disk between writes, so that the file is a complete MCAP at every
/// moment the process could be killed: a DataEnd record (no data CRC, 0), a Footer with no
/// summary (`summary_start` 0, which tells readers to read the data section linearly: the
/// Python reader insists on a footer), and the closing magic. The next write starts where
/// this starts and overwrites it; `finish` overwrites it with the real summary and footer.
#[rustfmt::skip]
const PROVISIONAL_END: [u8; 50] = [
    // DataEnd: opcode 0x0f, record length 4, data_section_crc 0.
    0x0f, 4, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0,
    // Footer: opcode 0x02, record length 20, summary_start 0, summary_offset_start 0,
    // summary_crc 0.
    0x02, 20, 0, 0, 0, 0, 0, 0, 0,
    0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0,
    // The magic.
    0x89, b'M', b'C', b'A', b'P', b'0', b'\r', b'\n',
];

type McapWriter = mcap::Writer<NoSeek<Staging>>;

/// Opens file number `index` of a recording (0 is the first): the recorder's way to start the
/// next file of a split recording without the sink knowing paths.
pub(super) type Opener = Box<dyn FnMut(u32) -> Result<Box<dyn Output>, RecordError> + Send>;

/// A file holds at most this many chunks: the `mcap` writer keeps one `ChunkIndex` (with an
/// entry per channel in the chunk, about 1.5 kB for 65 channels) per chunk until the file's
/// summary is written, so this bounds what a file can hold in memory whatever the split
/// settings and the data rate. At one chunk a second it is more than an hour.
pub const MAX_CHUNKS_PER_FILE: u32 = 4096;

/// One file of a recording: its writer and what only this file knows (channel ids, length).
struct Part {
    writer: McapWriter,
    staging: Staging,
    out: Box<dyn Output>,
    schemas: HashMap<SchemaKind, u16>,
    /// Topic → channel id in this file.
    channels: HashMap<String, u16>,
    /// The length of the data written to `out`: where the provisional end starts.
    data_end: u64,
    /// Chunks written to this file.
    chunks: u32,
    /// The file has its `map` → `world` transform ([`static_frames`]).
    framed: bool,
    /// `finish` has run (successfully or not): `Drop` leaves the file alone.
    finished: bool,
}

impl Part {
    /// Starts a file on `out`: the header and magic, then the metadata records, on disk before
    /// this returns.
    fn new(
        out: Box<dyn Output>,
        opts: SinkOptions,
        metadata: &BTreeMap<String, BTreeMap<String, String>>,
    ) -> Result<Self, RecordError> {
        let staging = Staging::default();
        let compression = match opts.compression {
            Compression::None => None,
            Compression::Zstd => Some(mcap::Compression::Zstd),
            Compression::Lz4 => Some(mcap::Compression::Lz4),
        };
        let writer = mcap::WriteOptions::new()
            .library(concat!("radiod/", env!("CARGO_PKG_VERSION")))
            .use_chunks(true)
            .chunk_size(Some(opts.chunk_size))
            .compression(compression)
            .disable_seeking(true)
            .create(NoSeek::new(staging.clone()))
            .map_err(RecordError::write)?;
        let mut part = Self {
            writer,
            staging,
            out,
            schemas: HashMap::new(),
            channels: HashMap::new(),
            data_end: 0,
            chunks: 0,
            framed: false,
            finished: false,
        };
        part.pass_on(true)?;
        for (name, entries) in metadata {
            part.writer
                .write_metadata(&mcap::records::Metadata {
                    name: name.clone(),
                    metadata: entries.clone(),
                })
                .map_err(RecordError::write)?;
            part.pass_on(true)?;
        }
        Ok(part)
    }

    /// Hands what the writer has produced (whole records: the header and magic, a metadata
    /// record, a finished chunk and its indexes, or the summary and footer) to the output, in
    /// one `write_all` over the provisional end, followed by a new provisional end unless
    /// `provisional` is false (the writer has written its own footer). Returns whether there
    /// was anything to pass on.
    fn pass_on(&mut self, provisional: bool) -> Result<bool, RecordError> {
        let mut bytes = self.staging.take();
        if bytes.is_empty() {
            return Ok(false);
        }
        let data = bytes.len() as u64;
        if provisional {
            bytes.extend_from_slice(&PROVISIONAL_END);
        }
        self.out
            .seek(SeekFrom::Start(self.data_end))
            .map_err(RecordError::io)?;
        self.out.write_all(&bytes).map_err(RecordError::io)?;
        self.data_end += data;
        Ok(true)
    }

    fn channel(&mut self, topic: &str, schema: SchemaKind) -> Result<u16, RecordError> {
        if let Some(id) = self.channels.get(topic) {
            return Ok(*id);
        }
        let schema_id = match self.schemas.get(&schema) {
            Some(id) => *id,
            None => {
                let data = schema.descriptor_set().map_err(RecordError::Schema)?;
                let id = self
                    .writer
                    .add_schema(schema.full_name(), SCHEMA_ENCODING, &data)
                    .map_err(RecordError::write)?;
                self.schemas.insert(schema, id);
                id
            }
        };
        let id = self
            .writer
            .add_channel(schema_id, topic, MESSAGE_ENCODING, &BTreeMap::new())
            .map_err(RecordError::write)?;
        self.channels.insert(topic.to_owned(), id);
        Ok(id)
    }

    fn write(&mut self, header: &MessageHeader, data: &[u8]) -> Result<(), RecordError> {
        self.writer
            .write_to_known_channel(header, data)
            .map_err(RecordError::write)?;
        // A chunk that reached `chunk_size` was finished by this call: write it out now.
        if self.pass_on(true)? {
            self.chunks = self.chunks.saturating_add(1);
        }
        Ok(())
    }

    fn flush(&mut self) -> Result<(), RecordError> {
        self.writer.flush().map_err(RecordError::write)?;
        if self.pass_on(true)? {
            self.chunks = self.chunks.saturating_add(1);
        }
        self.out.flush().map_err(RecordError::io)
    }

    /// Writes the summary section and footer; afterwards the writer takes nothing more.
    fn finish(&mut self) -> Result<(), RecordError> {
        self.finished = true;
        self.writer.finish().map_err(RecordError::write)?;
        // The summary, footer and magic are at least as long as the provisional end they
        // overwrite (50 bytes), so nothing of it is left behind.
        self.pass_on(false)?;
        self.out.flush().map_err(RecordError::io)
    }
}

impl Drop for Part {
    /// A file dropped without `finish` (the runtime dropped the actor mid-run) still gets
    /// its summary and footer, best effort: errors have nowhere to go.
    fn drop(&mut self) {
        if !self.finished && self.writer.finish().is_ok() {
            let _ = self.pass_on(false);
            let _ = self.out.flush();
        }
    }
}

/// One open recording: the file being written, and what carries over from file to file when
/// the recording is split (the metadata every file repeats, the sequence numbers and counts).
pub(super) struct Sink {
    /// The file being written; `None` after a split until the next message opens the next
    /// file, so that a recording never ends in a file without messages.
    part: Option<Part>,
    open: Opener,
    opts: SinkOptions,
    metadata: BTreeMap<String, BTreeMap<String, String>>,
    /// The file being written, or the last one: 0 for the first.
    index: u32,
    /// Topic → the next sequence number, continued across files.
    sequences: HashMap<String, u32>,
    /// Messages written per topic.
    pub(super) counts: BTreeMap<String, u64>,
    /// Messages written in total; at a flush, all of them are on disk.
    pub(super) written: u64,
    /// The lengths of the finished files, added up.
    done_bytes: u64,
}

impl std::fmt::Debug for Sink {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Sink")
            .field("file", &self.index)
            .field("open", &self.part.is_some())
            .field("written", &self.written)
            .finish_non_exhaustive()
    }
}

/// How the file is written.
#[derive(Debug, Clone, Copy)]
pub(super) struct SinkOptions {
    pub(super) chunk_size: u64,
    pub(super) compression: Compression,
}

/// Creates `path`, refusing to overwrite an existing file (a recording is never clobbered by
/// a second run started in the same second).
pub(super) fn create(path: &Path) -> Result<Box<dyn Output>, RecordError> {
    let file = File::options()
        .write(true)
        .create_new(true)
        .open(path)
        .map_err(|e| RecordError::create(path, &e))?;
    Ok(Box::new(file))
}

impl Sink {
    /// Starts a recording on `open(0)`, each file beginning with `metadata`.
    pub(super) fn start(
        mut open: Opener,
        opts: SinkOptions,
        metadata: BTreeMap<String, BTreeMap<String, String>>,
    ) -> Result<Self, RecordError> {
        let part = Part::new(open(0)?, opts, &metadata)?;
        Ok(Self {
            part: Some(part),
            open,
            opts,
            metadata,
            index: 0,
            sequences: HashMap::new(),
            counts: BTreeMap::new(),
            written: 0,
            done_bytes: 0,
        })
    }

    /// The data written so far, over every file (without the provisional end).
    pub(super) fn bytes(&self) -> u64 {
        self.done_bytes + self.file_bytes()
    }

    /// The data written to the current file so far.
    pub(super) fn file_bytes(&self) -> u64 {
        self.part.as_ref().map_or(0, |p| p.data_end)
    }

    /// Chunks written to the current file so far.
    pub(super) fn file_chunks(&self) -> u32 {
        self.part.as_ref().map_or(0, |p| p.chunks)
    }

    /// The files started so far (the first is file 0).
    pub(super) fn files(&self) -> u32 {
        self.index + 1
    }

    /// Writes one message; its channel (and schema) are added to the file on first use. A
    /// file's first message comes after the file's one `map` → `world` transform, stamped as
    /// that message is, so every file (each reads alone) has it.
    pub(super) fn write(&mut self, at: WallTime, msg: &Encoded) -> Result<(), RecordError> {
        let mut part = match self.part.take() {
            Some(p) => p,
            None => self.open_next()?,
        };
        let outcome = self.put_framed(&mut part, at, msg);
        self.part = Some(part);
        outcome
    }

    fn put_framed(
        &mut self,
        part: &mut Part,
        at: WallTime,
        msg: &Encoded,
    ) -> Result<(), RecordError> {
        if !part.framed {
            part.framed = true;
            self.put(part, at, &static_frames(at))?;
        }
        self.put(part, at, msg)
    }

    fn put(&mut self, part: &mut Part, at: WallTime, msg: &Encoded) -> Result<(), RecordError> {
        let channel_id = part.channel(&msg.topic, msg.schema)?;
        let next = self.sequences.entry(msg.topic.clone()).or_insert(0);
        let sequence = *next;
        *next = next.wrapping_add(1);
        let header = MessageHeader {
            channel_id,
            sequence,
            log_time: at.unix_ns,
            publish_time: at.unix_ns,
        };
        part.write(&header, &msg.data)?;
        *self.counts.entry(msg.topic.clone()).or_insert(0) += 1;
        self.written += 1;
        Ok(())
    }

    /// Ends the current chunk and pushes it to the OS, so a crash of this process after this
    /// point loses nothing written before it. (Surviving power loss would also need an fsync;
    /// a recording is not worth that latency.)
    pub(super) fn flush(&mut self) -> Result<(), RecordError> {
        match &mut self.part {
            Some(p) => p.flush(),
            None => Ok(()),
        }
    }

    /// Finishes the current file (summary and footer); the next message starts the next
    /// file, with the same metadata. The caller flushes first, so a split never cuts a chunk.
    /// The sequence numbers go on where they were; channel ids start afresh in the new file.
    ///
    /// The old file is complete before the new one is created, so a crash in between loses
    /// nothing. A new file that cannot be created fails the recording, as a write would.
    pub(super) fn split(&mut self) -> Result<(), RecordError> {
        if let Some(mut p) = self.part.take() {
            p.finish()?;
            self.done_bytes += p.data_end;
        }
        Ok(())
    }

    /// Creates the file after the current one and writes its start.
    fn open_next(&mut self) -> Result<Part, RecordError> {
        let index = self
            .index
            .checked_add(1)
            .ok_or_else(|| RecordError::Write {
                kind: None,
                message: "the recording has as many files as it can number".to_owned(),
            })?;
        let out = (self.open)(index).map_err(|e| match e {
            RecordError::Create {
                path,
                kind,
                message,
            } => RecordError::Write {
                kind: Some(kind),
                message: format!("cannot start the next file {}: {message}", path.display()),
            },
            other => other,
        })?;
        let next = Part::new(out, self.opts, &self.metadata)?;
        self.index = index;
        Ok(next)
    }

    /// Writes the current file's summary section and footer. The caller drops the sink
    /// afterwards. Returns the length of every file together.
    pub(super) fn finish(mut self) -> Result<u64, RecordError> {
        if let Some(mut p) = self.part.take() {
            p.finish()?;
            self.done_bytes += p.data_end;
        }
        Ok(self.bytes())
    }
}
