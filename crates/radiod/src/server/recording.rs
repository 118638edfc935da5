//! `radiod.v1.Recording`: start, stop and mark the MCAP recording, and say which file it is.
//!
//! A thin layer over [`crate::daemon::Recording`], which owns the file. This service adds
//! what the API promises on top: validated relative paths, ALREADY_EXISTS for a file that is
//! there, a mark count, and the last finished recording for GetRecording.

use std::collections::{BTreeMap, HashMap};
use std::path::{Component, Path, PathBuf};
use std::sync::{Arc, Mutex, PoisonError};
use std::time::{Duration, SystemTime};

use radiod_api::v1 as pb;
use radiod_api::v1::recording_server;
use tonic::{Request, Response, Status};

use super::convert::shown;
use super::fleet::{duration, timestamp};
use super::Api;
use crate::daemon::{RecordingError, RecordingInfo};
use crate::record::event::WallTime;
use crate::record::RecordError;

/// The longest mark label, bytes.
pub const MARK_LABEL_MAX: usize = 256;

/// What the service remembers between calls.
#[derive(Debug, Default)]
struct Memory {
    /// Marks added to the running recording.
    marks: u32,
    /// The last finished recording, as GetRecording shows it.
    last: Option<pb::RecordingInfo>,
}

#[derive(Debug, Clone)]
pub struct RecordingService {
    api: Api,
    memory: Arc<Mutex<Memory>>,
}

impl RecordingService {
    pub fn new(api: Api) -> RecordingService {
        RecordingService {
            api,
            memory: Arc::default(),
        }
    }

    fn memory(&self) -> std::sync::MutexGuard<'_, Memory> {
        self.memory.lock().unwrap_or_else(PoisonError::into_inner)
    }

    /// A recording as the API shows it; `path` relative to the recording directory.
    fn info(&self, r: &RecordingInfo, active: bool, marks: u32) -> pb::RecordingInfo {
        let started = system_time(r.started);
        let end = if active {
            system_time(self.api.daemon.recording().now())
        } else {
            SystemTime::now()
        };
        let dir = self.api.daemon.recording().dir();
        let relative = |p: &Path| p.strip_prefix(dir).unwrap_or(p).display().to_string();
        let error = r.stats.error.as_ref().map(ToString::to_string);
        let stop_reason = match (active, &error) {
            (true, _) => pb::RecordingStopReason::Unspecified,
            (false, Some(_)) => pb::RecordingStopReason::WriteFailed,
            (false, None) if self.api.daemon.shutdown_token().is_cancelled() => {
                pb::RecordingStopReason::Shutdown
            }
            (false, None) => pb::RecordingStopReason::Requested,
        };
        pb::RecordingInfo {
            active,
            path: relative(&r.path),
            start_time: Some(timestamp(started)),
            duration: Some(duration(
                end.duration_since(started).unwrap_or(Duration::ZERO),
            )),
            size_bytes: r.stats.bytes_written,
            messages: r.stats.messages_written,
            marks,
            stop_reason: stop_reason as i32,
            error: error.unwrap_or_default(),
            files: r.files().map(|f| relative(&f)).collect(),
        }
    }
}

fn system_time(t: WallTime) -> SystemTime {
    SystemTime::UNIX_EPOCH + Duration::from_nanos(t.unix_ns)
}

fn recording_status(e: RecordingError) -> Status {
    match e {
        RecordingError::AlreadyRunning(_) | RecordingError::NotRunning => {
            Status::failed_precondition(e.to_string())
        }
        RecordingError::Record(RecordError::Create {
            kind: std::io::ErrorKind::AlreadyExists,
            ..
        }) => Status::already_exists(e.to_string()),
        // The file system refused the file (permissions, a full disk, a name it will not
        // take): nothing is running, and the message says why.
        RecordingError::Record(RecordError::Create { .. }) => {
            Status::failed_precondition(e.to_string())
        }
        RecordingError::Directory { .. } | RecordingError::Record(_) => {
            Status::internal(e.to_string())
        }
    }
}

/// The most StartRecording's `metadata` may hold, keys and values together.
pub const METADATA_MAX_BYTES: usize = 64 * 1024;

/// StartRecording's `metadata`: non-empty keys, and at most [`METADATA_MAX_BYTES`] in all.
pub fn check_metadata(m: &HashMap<String, String>) -> Result<(), Status> {
    if m.keys().any(String::is_empty) {
        return Err(Status::invalid_argument("metadata: a key is empty"));
    }
    let size: usize = m.iter().map(|(k, v)| k.len() + v.len()).sum();
    if size > METADATA_MAX_BYTES {
        return Err(Status::invalid_argument(format!(
            "metadata: at most {METADATA_MAX_BYTES} bytes of keys and values, got {size}"
        )));
    }
    Ok(())
}

/// The longest StartRecording path, bytes.
pub const PATH_MAX_BYTES: usize = 1024;
/// The longest directory or file name in it, bytes (what Linux file systems take).
pub const NAME_MAX_BYTES: usize = 255;
/// What a split recording's later file names add to the first's: `_` and up to five digits
/// (99 999 files, about a year at five minutes a file).
pub const SPLIT_SUFFIX_BYTES: usize = 6;

/// A StartRecording path: relative, no `..`, no control characters or backslashes, at most
/// [`PATH_MAX_BYTES`] with each part at most [`NAME_MAX_BYTES`] (the file's name
/// [`SPLIT_SUFFIX_BYTES`] fewer, room for its later files' suffix), ending in `.mcap`. Returns the directory under
/// the recording directory and the file name.
pub fn check_path(path: &str) -> Result<(PathBuf, String), Status> {
    let bad = |why: &str| Status::invalid_argument(format!("path {}: {why}", shown(path)));
    if path.len() > PATH_MAX_BYTES {
        return Err(bad(&format!("at most {PATH_MAX_BYTES} bytes")));
    }
    if path.chars().any(char::is_control) {
        return Err(bad("must not contain a NUL or other control character"));
    }
    if path.contains('\\') {
        return Err(bad("separate directories with \"/\", not \"\\\""));
    }
    let p = Path::new(path);
    if p.is_absolute() || path.starts_with('/') || path.starts_with('\\') {
        return Err(bad("must be relative to radiod's recording directory"));
    }
    let mut parts = Vec::new();
    for c in p.components() {
        match c {
            Component::Normal(s) => parts.push(s.to_string_lossy().into_owned()),
            Component::CurDir => {}
            Component::ParentDir => return Err(bad("must not contain \"..\"")),
            Component::RootDir | Component::Prefix(_) => {
                return Err(bad("must be relative to radiod's recording directory"))
            }
        }
    }
    if let Some(long) = parts.iter().find(|c| c.len() > NAME_MAX_BYTES) {
        return Err(bad(&format!(
            "each directory or file name at most {NAME_MAX_BYTES} bytes, {} has {}",
            shown(long),
            long.len()
        )));
    }
    let Some(name) = parts.pop() else {
        return Err(bad("names no file"));
    };
    if !name.ends_with(".mcap") || name.len() <= ".mcap".len() {
        return Err(bad("must end in \".mcap\""));
    }
    let name_max = NAME_MAX_BYTES - SPLIT_SUFFIX_BYTES;
    if name.len() > name_max {
        return Err(bad(&format!(
            "the file name at most {name_max} bytes (its later files add \"_NNNN\"), it has {}",
            name.len()
        )));
    }
    Ok((parts.iter().collect(), name))
}

#[tonic::async_trait]
impl recording_server::Recording for RecordingService {
    async fn start_recording(
        &self,
        request: Request<pb::StartRecordingRequest>,
    ) -> Result<Response<pb::StartRecordingResponse>, Status> {
        let r = request.into_inner();
        check_metadata(&r.metadata)?;
        let metadata: BTreeMap<String, String> = r.metadata.into_iter().collect();
        let rec = self.api.daemon.recording();
        if let Some(cur) = rec.current() {
            return Err(Status::failed_precondition(format!(
                "a recording is already running: {}",
                cur.path.display()
            )));
        }
        let info = if r.path.is_empty() {
            rec.start_named(None, None, metadata).await
        } else {
            let (sub, name) = check_path(&r.path)?;
            let dir = rec.dir().join(sub);
            let file = dir.join(name.replace(['{', '}'], "_"));
            if file.exists() {
                return Err(Status::already_exists(format!(
                    "{} exists: recordings are never overwritten",
                    shown(&r.path)
                )));
            }
            rec.start_named(Some(&dir), Some(&name), metadata).await
        }
        .map_err(recording_status)?;
        self.memory().marks = 0;
        Ok(Response::new(pb::StartRecordingResponse {
            recording: Some(self.info(&info, true, 0)),
        }))
    }

    async fn stop_recording(
        &self,
        _request: Request<pb::StopRecordingRequest>,
    ) -> Result<Response<pb::StopRecordingResponse>, Status> {
        let stopped = self
            .api
            .daemon
            .recording()
            .stop()
            .await
            .map_err(recording_status)?
            .ok_or_else(|| Status::failed_precondition("no recording is running"))?;
        let marks = self.memory().marks;
        let info = self.info(&stopped, false, marks);
        self.memory().last = Some(info.clone());
        Ok(Response::new(pb::StopRecordingResponse {
            recording: Some(info),
        }))
    }

    async fn add_mark(
        &self,
        request: Request<pb::AddMarkRequest>,
    ) -> Result<Response<pb::AddMarkResponse>, Status> {
        let r = request.into_inner();
        if r.label.is_empty() || r.label.len() > MARK_LABEL_MAX {
            return Err(Status::invalid_argument(format!(
                "label: 1 to {MARK_LABEL_MAX} bytes, got {}",
                r.label.len()
            )));
        }
        let rec = self.api.daemon.recording();
        let at = rec.now();
        // The recorder's mark is one string: the note follows the label.
        let text = if r.note.is_empty() {
            r.label
        } else {
            format!("{}: {}", r.label, r.note)
        };
        rec.mark(text).map_err(recording_status)?;
        self.memory().marks += 1;
        Ok(Response::new(pb::AddMarkResponse {
            time: Some(timestamp(system_time(at))),
        }))
    }

    async fn get_recording(
        &self,
        _request: Request<pb::GetRecordingRequest>,
    ) -> Result<Response<pb::GetRecordingResponse>, Status> {
        let recording = match self.api.daemon.recording().current() {
            Some(cur) => {
                let marks = self.memory().marks;
                Some(self.info(&cur, true, marks))
            }
            None => self.memory().last.clone(),
        };
        let live_view = self.api.daemon.live_view().map(|v| {
            let s = v.stats();
            pb::LiveViewInfo {
                url: s.url,
                clients: u32::try_from(s.clients).unwrap_or(u32::MAX),
                published: s.published,
                dropped: s.dropped,
                viewer_dropped: s.viewer_dropped,
                refused: s.refused,
                disconnected_slow: s.disconnected_slow,
                viewers: s
                    .viewers
                    .iter()
                    .map(|v| pb::LiveViewer {
                        addr: v.addr.to_string(),
                        subscriptions: u32::try_from(v.subscriptions).unwrap_or(u32::MAX),
                        sent: v.sent,
                        dropped: v.dropped,
                    })
                    .collect(),
            }
        });
        Ok(Response::new(pb::GetRecordingResponse {
            recording,
            live_view,
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paths_are_checked_as_the_proto_says() {
        assert_eq!(
            check_path("a/b/run.mcap").unwrap(),
            (PathBuf::from("a/b"), "run.mcap".to_owned())
        );
        assert_eq!(
            check_path("run.mcap").unwrap(),
            (PathBuf::new(), "run.mcap".to_owned())
        );
        for bad in [
            "/tmp/x.mcap",
            "../x.mcap",
            "a/../x.mcap",
            "x.txt",
            ".mcap",
            "dir/",
            "nul\0.mcap",
            "tab\t.mcap",
            "a\\b.mcap",
        ] {
            assert_eq!(
                check_path(bad).unwrap_err().code(),
                tonic::Code::InvalidArgument,
                "{bad}"
            );
        }
    }

    #[test]
    fn long_paths_and_names_are_invalid_and_quoted_short() {
        let long_name = format!("{}.mcap", "n".repeat(300));
        let e = check_path(&long_name).unwrap_err();
        assert_eq!(e.code(), tonic::Code::InvalidArgument);
        assert!(e.message().contains("at most 255 bytes"), "{}", e.message());
        let long_path = format!("{}x.mcap", "d/".repeat(600));
        let e = check_path(&long_path).unwrap_err();
        assert_eq!(e.code(), tonic::Code::InvalidArgument);
        assert!(e.message().len() < 300, "{}", e.message());
        // 249 bytes is still a file name (255 for a directory), 250 leaves no room for the
        // suffix of a split recording's later files.
        assert!(check_path(&format!("{}.mcap", "n".repeat(244))).is_ok());
        let e = check_path(&format!("{}.mcap", "n".repeat(245))).unwrap_err();
        assert!(e.message().contains("at most 249 bytes"), "{}", e.message());
        assert!(check_path(&format!("{}/x.mcap", "d".repeat(255))).is_ok());
    }
}
