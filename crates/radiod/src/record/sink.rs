//! The blocking half of the recorder: one MCAP file, its schemas and channels. Only the
//! recorder actor calls it, from the blocking thread pool, so file IO never stalls the async
//! runtime.

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::{self, BufWriter, Seek, SeekFrom, Write};
use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

use mcap::records::MessageHeader;

use super::encode::Encoded;
use super::event::WallTime;
use super::schema::{SchemaKind, MESSAGE_ENCODING, SCHEMA_ENCODING};
use super::{Compression, RecordError};

/// Counts the file's length as the writer extends it (it seeks back to patch chunk headers,
/// so the length is the furthest position reached, not the bytes passed to `write`).
#[derive(Debug)]
struct Counted<W> {
    inner: W,
    pos: u64,
    len: Arc<AtomicU64>,
}

impl<W: Write> Write for Counted<W> {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        let n = self.inner.write(buf)?;
        self.pos += n as u64;
        self.len.fetch_max(self.pos, Ordering::Relaxed);
        Ok(n)
    }

    fn flush(&mut self) -> io::Result<()> {
        self.inner.flush()
    }
}

impl<W: Seek> Seek for Counted<W> {
    fn seek(&mut self, to: SeekFrom) -> io::Result<u64> {
        self.pos = self.inner.seek(to)?;
        Ok(self.pos)
    }
}

/// Where the bytes go: a buffered file, or in tests a writer that fails on cue. One virtual
/// call per buffered write is nothing next to the encoding.
pub(super) trait Output: Write + Seek + Send {}
impl<T: Write + Seek + Send> Output for T {}

type McapWriter = mcap::Writer<Counted<Box<dyn Output>>>;

/// One open recording.
pub(super) struct Sink {
    writer: McapWriter,
    schemas: HashMap<SchemaKind, u16>,
    /// Topic → (channel id, next sequence number).
    channels: HashMap<String, (u16, u32)>,
    /// Messages written per topic.
    pub(super) counts: BTreeMap<String, u64>,
    /// Messages written in total; at a flush, all of them are on disk.
    pub(super) written: u64,
    bytes: Arc<AtomicU64>,
}

impl std::fmt::Debug for Sink {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Sink")
            .field("channels", &self.channels.len())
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

impl Sink {
    /// Creates `path`, refusing to overwrite an existing file (a recording is never
    /// clobbered by a second run started in the same second).
    pub(super) fn create(path: &Path, opts: SinkOptions) -> Result<Self, RecordError> {
        let file = File::options()
            .write(true)
            .create_new(true)
            .open(path)
            .map_err(|e| RecordError::create(path, &e))?;
        Self::new(Box::new(BufWriter::new(file)), opts)
    }

    /// Starts a recording on `out`.
    pub(super) fn new(out: Box<dyn Output>, opts: SinkOptions) -> Result<Self, RecordError> {
        let bytes = Arc::new(AtomicU64::new(0));
        let counted = Counted {
            inner: out,
            pos: 0,
            len: Arc::clone(&bytes),
        };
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
            .create(counted)
            .map_err(RecordError::write)?;
        Ok(Self {
            writer,
            schemas: HashMap::new(),
            channels: HashMap::new(),
            counts: BTreeMap::new(),
            written: 0,
            bytes,
        })
    }

    /// Writes one MCAP metadata record.
    pub(super) fn write_metadata(
        &mut self,
        name: String,
        metadata: BTreeMap<String, String>,
    ) -> Result<(), RecordError> {
        self.writer
            .write_metadata(&mcap::records::Metadata { name, metadata })
            .map_err(RecordError::write)
    }

    /// The file's length so far.
    pub(super) fn bytes(&self) -> u64 {
        self.bytes.load(Ordering::Relaxed)
    }

    fn channel(&mut self, topic: &str, schema: SchemaKind) -> Result<u16, RecordError> {
        if let Some((id, _)) = self.channels.get(topic) {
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
        self.channels.insert(topic.to_owned(), (id, 0));
        Ok(id)
    }

    /// Writes one message; its channel (and schema) are added on first use.
    pub(super) fn write(&mut self, at: WallTime, msg: &Encoded) -> Result<(), RecordError> {
        let channel_id = self.channel(&msg.topic, msg.schema)?;
        let sequence = match self.channels.get_mut(&msg.topic) {
            Some((_, seq)) => {
                let s = *seq;
                *seq = seq.wrapping_add(1);
                s
            }
            None => 0,
        };
        let header = MessageHeader {
            channel_id,
            sequence,
            log_time: at.unix_ns,
            publish_time: at.unix_ns,
        };
        self.writer
            .write_to_known_channel(&header, &msg.data)
            .map_err(RecordError::write)?;
        *self.counts.entry(msg.topic.clone()).or_insert(0) += 1;
        self.written += 1;
        Ok(())
    }

    /// Ends the current chunk and pushes it to the OS, so a crash of this process after this
    /// point loses nothing written before it. (Surviving power loss would also need an fsync;
    /// a recording is not worth that latency.)
    pub(super) fn flush(&mut self) -> Result<(), RecordError> {
        self.writer.flush().map_err(RecordError::write)
    }

    /// Writes the summary section and footer. The caller drops the sink afterwards: the mcap
    /// writer must not be written to after `finish`. Returns the file's final length.
    pub(super) fn finish(mut self) -> Result<u64, RecordError> {
        self.writer.finish().map_err(RecordError::write)?;
        let mut inner = self.writer.into_inner();
        inner.flush().map_err(|e| RecordError::Write {
            kind: Some(e.kind()),
            message: e.to_string(),
        })?;
        Ok(self.bytes.load(Ordering::Relaxed))
    }
}
