//! Tables of contents (TOCs) of the log (port 5) and param (port 2) services, and the TOC cache key.
//!
//! Not a port of its own: the TOC packets are [`crate::log::Log`] and [`crate::param::Param`]
//! channel-0 messages. This module holds what a client builds from them:
//!
//! | type | what |
//! |---|---|
//! | [`TocInfo`] | the GET_INFO_V2 reply's `count u16` and `crc u32` |
//! | [`TocEntry`], [`Toc`] | a downloaded TOC: `id`, `group`, `name`, type; lookup by `"group.name"` |
//! | [`TocCrc`], [`toc_crc`] | the chained CRC-32 the firmware reports as the cache key (reference §6.4) |
//!
//! The CRC chain: `crc = 0; for each record: crc = CRC32(crc as 4 LE bytes ‖ raw type byte ‖
//! name bytes without NUL)`, over the firmware's whole table **including group markers**. A group
//! start marker has type byte `0x81` (group bit | start bit) and the group's name; a group stop
//! marker has type `0x80` and the name `stop_<group>`. Clients normally treat the CRC as an
//! opaque key (cflib names its cache files `%08X.json`); recomputing it is for simulators and
//! for checking a cache.

use arrayvec::ArrayString;
use core::fmt::Write as _;

/// A TOC name (group or variable). The firmware limits `group + name + 2` to 26 bytes.
pub type TocName = ArrayString<30>;

/// Raw type byte of a group start marker in the firmware's table.
pub const GROUP_START: u8 = 0x81;
/// Raw type byte of a group stop marker.
pub const GROUP_STOP: u8 = 0x80;

/// Read a NUL-terminated TOC name, which must be UTF-8 and at most 30 bytes.
pub(crate) fn read_name(
    r: &mut crate::wire::Reader<'_>,
    what: &'static str,
) -> Result<TocName, crate::error::DecodeError> {
    let bytes = r.cstr(what)?;
    let s = core::str::from_utf8(bytes).map_err(|_| crate::error::DecodeError::Invalid {
        field: what,
        reason: "not UTF-8",
    })?;
    TocName::from(s).map_err(|_| crate::error::DecodeError::TooLong {
        what,
        len: bytes.len(),
        max: 30,
    })
}

/// The GET_INFO_V2 reply's TOC size and fingerprint.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct TocInfo {
    /// Number of items; ids are `0..count`.
    pub count: u16,
    /// Chained CRC-32 over the firmware's table: the cache key.
    pub crc: u32,
}

impl TocInfo {
    /// cflib's cache file name for this TOC, `%08X.json` (log and param share the key space).
    pub fn cache_file_name(&self) -> ArrayString<13> {
        let mut s = ArrayString::new();
        // Cannot fail: 8 hex digits + ".json" is 13 bytes.
        let _ = write!(s, "{:08X}.json", self.crc);
        s
    }
}

/// One TOC item. `T` is [`crate::value::LogType`] for the log TOC and
/// [`crate::value::ParamType`] for the param TOC.
#[derive(Debug, Clone, PartialEq, Eq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct TocEntry<T> {
    pub id: u16,
    pub group: TocName,
    pub name: TocName,
    #[cfg_attr(feature = "serde", serde(rename = "type"))]
    pub ty: T,
}

impl<T> TocEntry<T> {
    /// Whether this is `"group.name"`.
    pub fn is(&self, full_name: &str) -> bool {
        match full_name.split_once('.') {
            Some((g, n)) => g == self.group.as_str() && n == self.name.as_str(),
            None => false,
        }
    }
}

/// A downloaded TOC, in id order. Built by the client, so it may allocate.
#[derive(Debug, Clone, PartialEq, Eq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct Toc<T> {
    pub info: TocInfo,
    pub entries: Vec<TocEntry<T>>,
}

impl<T> Toc<T> {
    /// An empty TOC expecting `info.count` items.
    pub fn new(info: TocInfo) -> Toc<T> {
        Toc {
            info,
            entries: Vec::with_capacity(usize::from(info.count)),
        }
    }

    /// Add a downloaded item. Items may arrive in any order; they are kept sorted by id and a
    /// repeated id (a re-sent reply) replaces the earlier one.
    pub fn insert(&mut self, entry: TocEntry<T>) {
        match self.entries.binary_search_by_key(&entry.id, |e| e.id) {
            Ok(i) => {
                if let Some(slot) = self.entries.get_mut(i) {
                    *slot = entry;
                }
            }
            Err(i) => self.entries.insert(i, entry),
        }
    }

    /// Every id `0..count` is present.
    pub fn is_complete(&self) -> bool {
        self.entries.len() == usize::from(self.info.count)
            && self
                .entries
                .iter()
                .enumerate()
                .all(|(i, e)| usize::from(e.id) == i)
    }

    /// The first id not downloaded yet, if any.
    pub fn next_missing(&self) -> Option<u16> {
        (0..self.info.count).find(|&id| self.get(id).is_none())
    }

    pub fn get(&self, id: u16) -> Option<&TocEntry<T>> {
        self.entries
            .binary_search_by_key(&id, |e| e.id)
            .ok()
            .and_then(|i| self.entries.get(i))
    }

    /// Look up `"group.name"`.
    pub fn find(&self, full_name: &str) -> Option<&TocEntry<T>> {
        self.entries.iter().find(|e| e.is(full_name))
    }

    pub fn len(&self) -> usize {
        self.entries.len()
    }

    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    pub fn iter(&self) -> impl Iterator<Item = &TocEntry<T>> {
        self.entries.iter()
    }

    /// Recompute the CRC assuming the firmware's table is this TOC with a start and stop marker
    /// around each run of same-group items, and that `raw_type` gives each item's raw table type
    /// byte. This matches the firmware only when the downloaded type byte is the raw one; the log
    /// TOC masks flag bits off, so for it this is a consistency check for simulators rather than
    /// a way to predict a real Crazyflie's key.
    pub fn crc_with_markers(&self, raw_type: impl Fn(&T) -> u8) -> u32 {
        let mut crc = TocCrc::new();
        let mut open: Option<&str> = None;
        for e in &self.entries {
            if open != Some(e.group.as_str()) {
                if let Some(g) = open {
                    crc.group_stop(g.as_bytes());
                }
                crc.group_start(e.group.as_bytes());
                open = Some(e.group.as_str());
            }
            crc.entry(raw_type(&e.ty), e.name.as_bytes());
        }
        if let Some(g) = open {
            crc.group_stop(g.as_bytes());
        }
        crc.finish()
    }
}

/// Incremental computation of the TOC CRC chain.
///
/// Feed every record of the firmware's table in table order: items with [`TocCrc::entry`]
/// (raw type byte and the variable's own name, without its group) and group markers with
/// [`TocCrc::group_start`] / [`TocCrc::group_stop`] (which supply the markers' type bytes
/// and names).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct TocCrc {
    crc: u32,
}

impl TocCrc {
    pub const fn new() -> TocCrc {
        TocCrc { crc: 0 }
    }

    fn step(&mut self, type_byte: u8, name_parts: &[&[u8]]) {
        let mut h = crc32fast::Hasher::new();
        h.update(&self.crc.to_le_bytes());
        h.update(&[type_byte]);
        for p in name_parts {
            h.update(p);
        }
        self.crc = h.finalize();
    }

    /// One raw record: its type byte and name (no NUL).
    pub fn entry(&mut self, type_byte: u8, name: &[u8]) -> &mut TocCrc {
        self.step(type_byte, &[name]);
        self
    }

    /// A group start marker: type `0x81`, the group's name.
    pub fn group_start(&mut self, group: &[u8]) -> &mut TocCrc {
        self.step(GROUP_START, &[group]);
        self
    }

    /// A group stop marker: type `0x80`, name `stop_<group>`.
    pub fn group_stop(&mut self, group: &[u8]) -> &mut TocCrc {
        self.step(GROUP_STOP, &[b"stop_", group]);
        self
    }

    pub const fn finish(&self) -> u32 {
        self.crc
    }
}

/// The CRC chain over raw `(type byte, name)` records, markers included, in table order.
pub fn toc_crc<'a>(records: impl IntoIterator<Item = (u8, &'a [u8])>) -> u32 {
    let mut crc = TocCrc::new();
    for (t, name) in records {
        crc.entry(t, name);
    }
    crc.finish()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::value::LogType;

    /// Bitwise reflected CRC-32 (poly 0xEDB88320, init and final XOR 0xFFFFFFFF), written from
    /// the definition, to check the crc32fast-based chain independently.
    fn crc32_by_hand(data: &[u8]) -> u32 {
        let mut c = 0xFFFF_FFFFu32;
        for &b in data {
            c ^= u32::from(b);
            for _ in 0..8 {
                c = if c & 1 != 0 {
                    (c >> 1) ^ 0xEDB8_8320
                } else {
                    c >> 1
                };
            }
        }
        !c
    }

    fn name(s: &str) -> TocName {
        TocName::from(s).unwrap()
    }

    #[test]
    fn crc32_check_value() {
        assert_eq!(crc32_by_hand(b"123456789"), 0xCBF4_3926);
    }

    #[test]
    fn hand_computed_chain() {
        // Table: group pm { float vbat; uint8 state } — with its markers.
        let records: [(u8, &[u8]); 4] = [
            (0x81, b"pm"),
            (0x07, b"vbat"),
            (0x01, b"state"),
            (0x80, b"stop_pm"),
        ];
        let mut expect = 0u32;
        for (t, n) in records {
            let mut buf = expect.to_le_bytes().to_vec();
            buf.push(t);
            buf.extend_from_slice(n);
            expect = crc32_by_hand(&buf);
        }
        // Same value from Python: zlib.crc32 chained over the records.
        assert_eq!(expect, 0x13AE_A12C);
        assert_eq!(toc_crc(records), 0x13AE_A12C);
        // First step alone: CRC32(00 00 00 00 81 'p' 'm').
        assert_eq!(toc_crc([(0x81, &b"pm"[..])]), 0x61A7_CADA);

        let crc = TocCrc::new()
            .group_start(b"pm")
            .entry(0x07, b"vbat")
            .entry(0x01, b"state")
            .group_stop(b"pm")
            .finish();
        assert_eq!(crc, 0x13AE_A12C);

        let mut toc = Toc::new(TocInfo {
            count: 2,
            crc: 0x13AE_A12C,
        });
        toc.insert(TocEntry {
            id: 1,
            group: name("pm"),
            name: name("state"),
            ty: LogType::U8,
        });
        toc.insert(TocEntry {
            id: 0,
            group: name("pm"),
            name: name("vbat"),
            ty: LogType::F32,
        });
        assert_eq!(toc.crc_with_markers(|t| t.code()), toc.info.crc);
    }

    #[test]
    fn toc_lookup() {
        let mut toc = Toc::new(TocInfo { count: 3, crc: 0 });
        assert_eq!(toc.next_missing(), Some(0));
        toc.insert(TocEntry {
            id: 0,
            group: name("stabilizer"),
            name: name("roll"),
            ty: LogType::F32,
        });
        toc.insert(TocEntry {
            id: 2,
            group: name("pm"),
            name: name("vbat"),
            ty: LogType::F32,
        });
        assert!(!toc.is_complete());
        assert_eq!(toc.next_missing(), Some(1));
        toc.insert(TocEntry {
            id: 1,
            group: name("stabilizer"),
            name: name("pitch"),
            ty: LogType::F32,
        });
        // A repeated reply replaces, not duplicates.
        toc.insert(TocEntry {
            id: 1,
            group: name("stabilizer"),
            name: name("pitch"),
            ty: LogType::F32,
        });
        assert!(toc.is_complete());
        assert_eq!(toc.len(), 3);
        assert_eq!(toc.find("pm.vbat").map(|e| e.id), Some(2));
        assert_eq!(toc.find("stabilizer.pitch").map(|e| e.id), Some(1));
        assert!(toc.find("pm").is_none());
        assert!(toc.find("pm.nope").is_none());
        assert_eq!(toc.get(0).map(|e| e.name.as_str()), Some("roll"));
        assert!(toc.get(3).is_none());
    }

    #[test]
    fn cache_file_name() {
        let info = TocInfo {
            count: 1,
            crc: 0x00AB_CDEF,
        };
        assert_eq!(info.cache_file_name().as_str(), "00ABCDEF.json");
    }

    #[cfg(feature = "serde")]
    #[test]
    fn serde_entry() {
        let e = TocEntry {
            id: 3,
            group: name("pm"),
            name: name("vbat"),
            ty: LogType::F32,
        };
        let j = serde_json::to_string(&e).unwrap();
        assert_eq!(j, r#"{"id":3,"group":"pm","name":"vbat","type":"f32"}"#);
        assert_eq!(serde_json::from_str::<TocEntry<LogType>>(&j).unwrap(), e);
    }
}
