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

use super::encode::Encoded;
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

/// One open recording.
pub(super) struct Sink {
    writer: McapWriter,
    staging: Staging,
    out: Box<dyn Output>,
    schemas: HashMap<SchemaKind, u16>,
    /// Topic → (channel id, next sequence number).
    channels: HashMap<String, (u16, u32)>,
    /// Messages written per topic.
    pub(super) counts: BTreeMap<String, u64>,
    /// Messages written in total; at a flush, all of them are on disk.
    pub(super) written: u64,
    /// The length of the data written to `out`: where the provisional end starts.
    data_end: u64,
    /// `finish` has run (successfully or not): `Drop` leaves the file alone.
    finished: bool,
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
        Self::new(Box::new(file), opts)
    }

    /// Starts a recording on `out`.
    pub(super) fn new(out: Box<dyn Output>, opts: SinkOptions) -> Result<Self, RecordError> {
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
        let mut sink = Self {
            writer,
            staging,
            out,
            schemas: HashMap::new(),
            channels: HashMap::new(),
            counts: BTreeMap::new(),
            written: 0,
            data_end: 0,
            finished: false,
        };
        sink.pass_on(true)?;
        Ok(sink)
    }

    /// Hands what the writer has produced (whole records: the header and magic, a metadata
    /// record, a finished chunk and its indexes, or the summary and footer) to the output, in
    /// one `write_all` over the provisional end, followed by a new provisional end unless
    /// `provisional` is false (the writer has written its own footer).
    fn pass_on(&mut self, provisional: bool) -> Result<(), RecordError> {
        let mut bytes = self.staging.take();
        if bytes.is_empty() {
            return Ok(());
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
        Ok(())
    }

    /// Writes one MCAP metadata record.
    pub(super) fn write_metadata(
        &mut self,
        name: String,
        metadata: BTreeMap<String, String>,
    ) -> Result<(), RecordError> {
        self.writer
            .write_metadata(&mcap::records::Metadata { name, metadata })
            .map_err(RecordError::write)?;
        self.pass_on(true)
    }

    /// The data written to the file so far (without the provisional end).
    pub(super) fn bytes(&self) -> u64 {
        self.data_end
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
        // A chunk that reached `chunk_size` was finished by this call: write it out now.
        self.pass_on(true)?;
        *self.counts.entry(msg.topic.clone()).or_insert(0) += 1;
        self.written += 1;
        Ok(())
    }

    /// Ends the current chunk and pushes it to the OS, so a crash of this process after this
    /// point loses nothing written before it. (Surviving power loss would also need an fsync;
    /// a recording is not worth that latency.)
    pub(super) fn flush(&mut self) -> Result<(), RecordError> {
        self.writer.flush().map_err(RecordError::write)?;
        self.pass_on(true)?;
        self.out.flush().map_err(RecordError::io)
    }

    /// Writes the summary section and footer. The caller drops the sink afterwards: the mcap
    /// writer must not be written to after `finish`. Returns the file's final length.
    pub(super) fn finish(mut self) -> Result<u64, RecordError> {
        self.finished = true;
        self.writer.finish().map_err(RecordError::write)?;
        // The summary, footer and magic are at least as long as the provisional end they
        // overwrite (50 bytes), so nothing of it is left behind.
        self.pass_on(false)?;
        self.out.flush().map_err(RecordError::io)?;
        Ok(self.data_end)
    }
}

impl Drop for Sink {
    /// A sink dropped without `finish` (the runtime dropped the actor mid-run) still gets
    /// its summary and footer, best effort: errors have nowhere to go.
    fn drop(&mut self) {
        if !self.finished && self.writer.finish().is_ok() {
            let _ = self.pass_on(false);
            let _ = self.out.flush();
        }
    }
}
