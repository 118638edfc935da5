//! The on-disk TOC cache: one JSON file per TOC CRC, `%08X.json` (cflib's naming; log and
//! param TOCs share the key space, so each file says which kind it holds).
//!
//! A second start of the same firmware finds its TOCs here and skips the item download
//! (hundreds of requests per Crazyflie). The CRC is the firmware's own fingerprint of its
//! table, so a hit is exactly the table the firmware has.
//!
//! # Invariants
//! - A file that does not parse, is of the other kind, or whose CRC or item count does not
//!   match is a miss, never an error: the TOC is downloaded again and the file rewritten.
//! - Writes go to a temporary file renamed into place, so a crash mid-write leaves no torn file
//!   that a later start would have to distrust.
//! - Blocking file IO: the session calls these from `spawn_blocking`.

use std::path::{Path, PathBuf};

use crtp::toc::{Toc, TocInfo};
use crtp::value::{LogType, ParamType};
use serde::{Deserialize, Serialize};

use crate::config::DaemonConfig;

/// What one cache file holds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum CachedToc {
    Log(Toc<LogType>),
    Param(Toc<ParamType>),
}

/// Why a cache write failed (reads never fail: module docs).
#[derive(Debug, thiserror::Error)]
pub enum TocCacheError {
    #[error("TOC cache {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("TOC cache: {0}")]
    Encode(#[from] serde_json::Error),
}

/// A cache directory.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TocCache {
    dir: PathBuf,
}

impl TocCache {
    pub fn new(dir: impl Into<PathBuf>) -> TocCache {
        TocCache { dir: dir.into() }
    }

    /// The configured directory, or `$XDG_CACHE_HOME/radiod/toc`, or
    /// `<recording_dir>/toc-cache`.
    pub fn for_daemon(daemon: &DaemonConfig) -> TocCache {
        if let Some(d) = &daemon.toc_cache_dir {
            return TocCache::new(d);
        }
        match std::env::var_os("XDG_CACHE_HOME").filter(|v| !v.is_empty()) {
            Some(x) => TocCache::new(Path::new(&x).join("radiod").join("toc")),
            None => TocCache::new(daemon.recording_dir.join("toc-cache")),
        }
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    fn path(&self, info: TocInfo) -> PathBuf {
        self.dir.join(info.cache_file_name().as_str())
    }

    fn read(&self, info: TocInfo) -> Option<CachedToc> {
        let text = std::fs::read(self.path(info)).ok()?;
        serde_json::from_slice(&text).ok()
    }

    /// The cached log TOC for `info`, if a valid one is there.
    pub fn log(&self, info: TocInfo) -> Option<Toc<LogType>> {
        match self.read(info)? {
            CachedToc::Log(t) if t.info == info && t.is_complete() => Some(t),
            _ => None,
        }
    }

    /// The cached param TOC for `info`, if a valid one is there.
    pub fn param(&self, info: TocInfo) -> Option<Toc<ParamType>> {
        match self.read(info)? {
            CachedToc::Param(t) if t.info == info && t.is_complete() => Some(t),
            _ => None,
        }
    }

    /// Store a complete TOC under its CRC.
    pub fn store(&self, toc: &CachedToc) -> Result<(), TocCacheError> {
        let info = match toc {
            CachedToc::Log(t) => t.info,
            CachedToc::Param(t) => t.info,
        };
        let io = |path: &Path| {
            let path = path.to_owned();
            move |source| TocCacheError::Io { path, source }
        };
        std::fs::create_dir_all(&self.dir).map_err(io(&self.dir))?;
        let path = self.path(info);
        // A temporary file of this call's own: sessions of one firmware store the same TOC at
        // the same moment (1000 of them under `radiod --sim 1000`), and with one shared name
        // all but the first rename found it gone. The last rename wins; the contents are equal.
        static STORES: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
        let n = STORES.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let tmp = path.with_extension(format!("json.{}-{n}.tmp", std::process::id()));
        let bytes = serde_json::to_vec_pretty(toc)?;
        std::fs::write(&tmp, bytes).map_err(io(&tmp))?;
        std::fs::rename(&tmp, &path).map_err(io(&path))?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crtp::toc::{TocEntry, TocName};

    fn toc(crc: u32) -> Toc<LogType> {
        let info = TocInfo { count: 1, crc };
        let mut t = Toc::new(info);
        t.insert(TocEntry {
            id: 0,
            group: TocName::from("pm").unwrap(),
            name: TocName::from("vbat").unwrap(),
            ty: LogType::F32,
        });
        t
    }

    #[test]
    fn round_trip_and_misses() {
        let dir = tempfile::tempdir().unwrap();
        let c = TocCache::new(dir.path().join("toc"));
        let t = toc(0xDEAD_BEEF);
        assert_eq!(c.log(t.info), None);
        c.store(&CachedToc::Log(t.clone())).unwrap();
        assert!(dir.path().join("toc/DEADBEEF.json").exists());
        assert_eq!(c.log(t.info), Some(t.clone()));
        // Same CRC, other kind: a miss.
        assert_eq!(c.param(t.info), None);
        // Different count: a miss.
        assert_eq!(c.log(TocInfo { count: 2, ..t.info }), None);
        // A torn file: a miss.
        std::fs::write(dir.path().join("toc/DEADBEEF.json"), b"{").unwrap();
        assert_eq!(c.log(t.info), None);
    }

    /// Many sessions of one firmware store one TOC at once: every store succeeds, and the file
    /// is whole.
    #[test]
    fn concurrent_stores_of_one_toc_all_succeed() {
        let dir = tempfile::tempdir().unwrap();
        let c = std::sync::Arc::new(TocCache::new(dir.path().join("toc")));
        let t = toc(0x0DCC_41C5);
        let threads: Vec<_> = (0..8)
            .map(|_| {
                let (c, t) = (c.clone(), t.clone());
                std::thread::spawn(move || {
                    (0..50)
                        .map(|_| c.store(&CachedToc::Log(t.clone())))
                        .collect::<Result<Vec<()>, _>>()
                })
            })
            .collect();
        for th in threads {
            th.join().unwrap().unwrap();
        }
        assert_eq!(c.log(t.info), Some(t));
        let left: Vec<_> = std::fs::read_dir(dir.path().join("toc"))
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(left.len(), 1, "no temporary file is left: {left:?}");
    }
}
