//! Param service (port 2): the parameter TOC, reads, writes and misc commands (reference §6).
//!
//! | ch | direction | layout |
//! |---|---|---|
//! | 0 | up | GET_ITEM_V2 `[0x02, id u16]`, GET_INFO_V2 `[0x03]` |
//! | 0 | down | `[0x02, id u16, type u8, group\0, name\0]`, out of range `[0x02]`; `[0x03, count u16, crc u32]` |
//! | 1 | up / down | read `[id u16]` → `[id u16, status u8, value]` |
//! | 2 | up / down | write `[id u16, value]` → echo `[id u16, value]` (read-only params: no reply) |
//! | 3 | up / down | misc `[cmd, ...]`: 0 SET_BY_NAME, 1 VALUE_UPDATED, 2 GET_EXTENDED_TYPE, 3 PERSISTENT_STORE, 4 PERSISTENT_GET_STATE, 5 PERSISTENT_CLEAR, 6 GET_DEFAULT_VALUE, 7 GET_EXTENDED_TYPE_V2, 8 GET_DEFAULT_VALUE_V2 |
//!
//! A value's size and type come from the TOC, which the decoder does not have, so values on
//! channels 1–3 are kept as their 0–8 raw bytes ([`ParamBytes`]); [`ParamValue::decode`] with the
//! TOC's [`ParamType`] turns them into values. SET_BY_NAME is the exception: it carries its own
//! type byte, so its value is typed.
//!
//! Ambiguities kept as the firmware has them: a write to an unknown id is answered `[id, 2]`,
//! indistinguishable from the echo of a 1-byte write of 2; GET_DEFAULT_VALUE (6) answers either
//! a value or an errno byte.

use crate::error::{DecodeError, EncodeError};
use crate::header::{Channel, Direction, Port};
use crate::message::Service;
use crate::toc::{read_name, TocEntry, TocInfo, TocName};
use crate::value::{Errno, ParamKind, ParamType, ParamValue};
use crate::wire::{Reader, Writer};
use arrayvec::ArrayVec;

/// A parameter value as raw little-endian bytes (1, 2, 4 or 8 when well formed).
pub type ParamBytes = ArrayVec<u8, 8>;

const TOC_GET_ITEM_V2: u8 = 0x02;
const TOC_GET_INFO_V2: u8 = 0x03;

const MISC_SET_BY_NAME: u8 = 0x00;
const MISC_VALUE_UPDATED: u8 = 0x01;
const MISC_GET_EXTENDED_TYPE: u8 = 0x02;
const MISC_PERSISTENT_STORE: u8 = 0x03;
const MISC_PERSISTENT_GET_STATE: u8 = 0x04;
const MISC_PERSISTENT_CLEAR: u8 = 0x05;
const MISC_GET_DEFAULT_VALUE: u8 = 0x06;
const MISC_GET_EXTENDED_TYPE_V2: u8 = 0x07;
const MISC_GET_DEFAULT_VALUE_V2: u8 = 0x08;

/// PERSISTENT_GET_STATE's state byte meaning "a stored value follows the default".
pub const PERSISTENT_STORED: u8 = 1;

/// A param service packet.
#[derive(Debug, Clone, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(tag = "kind", rename_all = "snake_case"))]
pub enum Param {
    /// Ch 0 up: ask for TOC item `id`.
    TocGetItemV2 { id: u16 },
    /// Ch 0 down: TOC item `id`.
    TocGetItemV2Reply {
        id: u16,
        param_type: ParamType,
        group: TocName,
        name: TocName,
    },
    /// Ch 0 down: the requested id is past the end of the TOC (`[0x02]` alone).
    TocGetItemV2OutOfRange {},
    /// Ch 0 up: ask for the TOC size and CRC.
    TocGetInfoV2 {},
    /// Ch 0 down: TOC size and CRC (the cache key).
    TocGetInfoV2Reply { count: u16, crc: u32 },
    /// Ch 1 up: read param `id`.
    Read { id: u16 },
    /// Ch 1 down: `status` ok with the value, or `enoent` and no value.
    ReadReply {
        id: u16,
        status: Errno,
        #[cfg_attr(feature = "serde", serde(with = "crate::serde_util::hex_bytes"))]
        value: ParamBytes,
    },
    /// Ch 2 up: write `value` (in the TOC type's size) to param `id`.
    Write {
        id: u16,
        #[cfg_attr(feature = "serde", serde(with = "crate::serde_util::hex_bytes"))]
        value: ParamBytes,
    },
    /// Ch 2 down: the echo of a write (not a read-back).
    WriteReply {
        id: u16,
        #[cfg_attr(feature = "serde", serde(with = "crate::serde_util::hex_bytes"))]
        value: ParamBytes,
    },
    /// Ch 3 up: set a param by name, no TOC needed. `param_type` must match the TOC type
    /// (flag bits 4–6 aside) and `value` must be of its kind.
    SetByName {
        group: TocName,
        name: TocName,
        param_type: ParamType,
        value: ParamValue,
    },
    /// Ch 3 down: `result` ok, `enoent`, `einval` (type mismatch) or `eacces` (read-only).
    SetByNameReply {
        group: TocName,
        name: TocName,
        result: Errno,
    },
    /// Ch 3 down, unsolicited: on-board code changed param `id`.
    ValueUpdated {
        id: u16,
        #[cfg_attr(feature = "serde", serde(with = "crate::serde_util::hex_bytes"))]
        value: ParamBytes,
    },
    /// Ch 3 up (deprecated; use the V2 command).
    GetExtendedType { id: u16 },
    /// Ch 3 down.
    GetExtendedTypeReply { id: u16, ext: u8 },
    /// Ch 3 up: store the current value in persistent memory.
    PersistentStore { id: u16 },
    /// Ch 3 down.
    PersistentStoreReply { id: u16, result: Errno },
    /// Ch 3 up.
    PersistentGetState { id: u16 },
    /// Ch 3 down: `state` 0 not stored, 1 stored (then `stored_value` is present, the same
    /// size as `default_value`), else an errno and usually no values.
    PersistentGetStateReply {
        id: u16,
        state: u8,
        #[cfg_attr(feature = "serde", serde(with = "crate::serde_util::hex_bytes"))]
        default_value: ParamBytes,
        #[cfg_attr(feature = "serde", serde(default, with = "opt_hex"))]
        stored_value: Option<ParamBytes>,
    },
    /// Ch 3 up: erase the stored value.
    PersistentClear { id: u16 },
    /// Ch 3 down.
    PersistentClearReply { id: u16, result: Errno },
    /// Ch 3 up (deprecated; use the V2 command).
    GetDefaultValue { id: u16 },
    /// Ch 3 down: the default value, or an errno byte (the firmware does not say which).
    GetDefaultValueReply {
        id: u16,
        #[cfg_attr(feature = "serde", serde(with = "crate::serde_util::hex_bytes"))]
        value: ParamBytes,
    },
    /// Ch 3 up (protocol ≥ 11).
    GetExtendedTypeV2 { id: u16 },
    /// Ch 3 down: `ext` (bit 0 = persistent) present when `result` is ok.
    GetExtendedTypeV2Reply {
        id: u16,
        result: Errno,
        #[cfg_attr(feature = "serde", serde(default))]
        ext: Option<u8>,
    },
    /// Ch 3 up (protocol ≥ 11).
    GetDefaultValueV2 { id: u16 },
    /// Ch 3 down: the default value when `result` is ok, else empty.
    GetDefaultValueV2Reply {
        id: u16,
        result: Errno,
        #[cfg_attr(feature = "serde", serde(with = "crate::serde_util::hex_bytes"))]
        value: ParamBytes,
    },
}

/// serde for `Option<ParamBytes>` as a hex string or null.
#[cfg(feature = "serde")]
mod opt_hex {
    use super::ParamBytes;
    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    #[derive(Serialize, Deserialize)]
    struct Hex(#[serde(with = "crate::serde_util::hex_bytes")] ParamBytes);

    pub(super) fn serialize<S: Serializer>(
        v: &Option<ParamBytes>,
        s: S,
    ) -> Result<S::Ok, S::Error> {
        v.clone().map(Hex).serialize(s)
    }

    pub(super) fn deserialize<'de, D: Deserializer<'de>>(
        d: D,
    ) -> Result<Option<ParamBytes>, D::Error> {
        Ok(Option::<Hex>::deserialize(d)?.map(|h| h.0))
    }
}

fn value_bytes(bytes: &[u8], what: &'static str) -> Result<ParamBytes, DecodeError> {
    let mut out = ArrayVec::new();
    out.try_extend_from_slice(bytes)
        .map_err(|_| DecodeError::TooLong {
            what,
            len: bytes.len(),
            max: 8,
        })?;
    Ok(out)
}

impl Param {
    /// A write of a typed value: the bytes cflib sends.
    pub fn write(id: u16, value: &ParamValue) -> Param {
        Param::Write {
            id,
            value: value.to_bytes(),
        }
    }

    /// SET_BY_NAME with a plain type byte matching the value (what cflib sends).
    pub fn set_by_name(group: &str, name: &str, value: ParamValue) -> Result<Param, EncodeError> {
        let too_long = |field| EncodeError::Invalid {
            field,
            reason: "longer than 30 bytes",
        };
        Ok(Param::SetByName {
            group: TocName::from(group).map_err(|_| too_long("group"))?,
            name: TocName::from(name).map_err(|_| too_long("name"))?,
            param_type: ParamType::plain(value.kind()),
            value,
        })
    }

    /// The raw value this packet carries, if any: read/write/update/default replies and writes.
    pub fn value_bytes(&self) -> Option<&ParamBytes> {
        match self {
            Param::ReadReply { value, .. }
            | Param::Write { value, .. }
            | Param::WriteReply { value, .. }
            | Param::ValueUpdated { value, .. }
            | Param::GetDefaultValueReply { value, .. }
            | Param::GetDefaultValueV2Reply { value, .. } => Some(value),
            Param::PersistentGetStateReply { default_value, .. } => Some(default_value),
            _ => None,
        }
    }

    /// [`Param::value_bytes`] decoded as `kind` (from the TOC). `None` when the packet has no
    /// value or carries none (an error reply).
    pub fn value(&self, kind: impl Into<ParamKind>) -> Option<Result<ParamValue, DecodeError>> {
        match self.value_bytes() {
            Some(b) if !b.is_empty() => Some(ParamValue::decode(kind, b)),
            _ => None,
        }
    }

    /// The TOC entry a GET_ITEM_V2 reply describes.
    pub fn toc_entry(&self) -> Option<TocEntry<ParamType>> {
        match self {
            Param::TocGetItemV2Reply {
                id,
                param_type,
                group,
                name,
            } => Some(TocEntry {
                id: *id,
                group: *group,
                name: *name,
                ty: *param_type,
            }),
            _ => None,
        }
    }

    /// The TOC size and CRC a GET_INFO_V2 reply reports.
    pub fn toc_info(&self) -> Option<TocInfo> {
        match self {
            Param::TocGetInfoV2Reply { count, crc } => Some(TocInfo {
                count: *count,
                crc: *crc,
            }),
            _ => None,
        }
    }

    fn unknown(what: &'static str, value: u8) -> DecodeError {
        DecodeError::UnknownType {
            port: Self::PORT.get(),
            what,
            value,
        }
    }

    fn decode_toc(dir: Direction, payload: &[u8]) -> Result<Param, DecodeError> {
        let mut r = Reader::new(payload);
        let cmd = r.u8("param toc command")?;
        let m = match (dir, cmd) {
            (Direction::Uplink, TOC_GET_ITEM_V2) => Param::TocGetItemV2 {
                id: r.u16("param toc id")?,
            },
            (Direction::Uplink, TOC_GET_INFO_V2) => Param::TocGetInfoV2 {},
            (Direction::Downlink, TOC_GET_ITEM_V2) if r.remaining() == 0 => {
                Param::TocGetItemV2OutOfRange {}
            }
            (Direction::Downlink, TOC_GET_ITEM_V2) => Param::TocGetItemV2Reply {
                id: r.u16("param toc id")?,
                param_type: ParamType::from_byte(r.u8("param toc type")?)?,
                group: read_name(&mut r, "param group")?,
                name: read_name(&mut r, "param name")?,
            },
            (Direction::Downlink, TOC_GET_INFO_V2) => Param::TocGetInfoV2Reply {
                count: r.u16("param toc count")?,
                crc: r.u32("param toc crc")?,
            },
            (_, other) => return Err(Self::unknown("param toc command", other)),
        };
        r.finish("param toc packet")?;
        Ok(m)
    }

    fn decode_misc(dir: Direction, payload: &[u8]) -> Result<Param, DecodeError> {
        let mut r = Reader::new(payload);
        let cmd = r.u8("param misc command")?;
        if cmd == MISC_SET_BY_NAME {
            let group = read_name(&mut r, "param group")?;
            let name = read_name(&mut r, "param name")?;
            let m = match dir {
                Direction::Uplink => {
                    let param_type = ParamType::from_byte(r.u8("param type")?)?;
                    let value = ParamValue::read(param_type.kind, &mut r)?;
                    Param::SetByName {
                        group,
                        name,
                        param_type,
                        value,
                    }
                }
                Direction::Downlink => Param::SetByNameReply {
                    group,
                    name,
                    result: Errno::from_code(r.u8("param result")?),
                },
            };
            r.finish("param set-by-name packet")?;
            return Ok(m);
        }
        if cmd > MISC_GET_DEFAULT_VALUE_V2 {
            return Err(Self::unknown("param misc command", cmd));
        }
        let id = r.u16("param id")?;
        if cmd == MISC_VALUE_UPDATED {
            // Sent down only, but the layout is the same either way.
            return Ok(Param::ValueUpdated {
                id,
                value: value_bytes(r.rest(), "param value")?,
            });
        }
        let m = match (dir, cmd) {
            (Direction::Uplink, MISC_GET_EXTENDED_TYPE) => Param::GetExtendedType { id },
            (Direction::Uplink, MISC_PERSISTENT_STORE) => Param::PersistentStore { id },
            (Direction::Uplink, MISC_PERSISTENT_GET_STATE) => Param::PersistentGetState { id },
            (Direction::Uplink, MISC_PERSISTENT_CLEAR) => Param::PersistentClear { id },
            (Direction::Uplink, MISC_GET_DEFAULT_VALUE) => Param::GetDefaultValue { id },
            (Direction::Uplink, MISC_GET_EXTENDED_TYPE_V2) => Param::GetExtendedTypeV2 { id },
            (Direction::Uplink, _) => Param::GetDefaultValueV2 { id },
            (Direction::Downlink, MISC_GET_EXTENDED_TYPE) => Param::GetExtendedTypeReply {
                id,
                ext: r.u8("param extended type")?,
            },
            (Direction::Downlink, MISC_PERSISTENT_STORE) => Param::PersistentStoreReply {
                id,
                result: Errno::from_code(r.u8("param result")?),
            },
            (Direction::Downlink, MISC_PERSISTENT_GET_STATE) => {
                let state = r.u8("param persistent state")?;
                let rest = r.rest();
                let (default_value, stored_value) = if state == PERSISTENT_STORED {
                    if !rest.len().is_multiple_of(2) {
                        return Err(DecodeError::Invalid {
                            field: "param persistent values",
                            reason: "default and stored values differ in size",
                        });
                    }
                    let (d, s) = rest.split_at(rest.len() / 2);
                    (
                        value_bytes(d, "param default value")?,
                        Some(value_bytes(s, "param stored value")?),
                    )
                } else {
                    (value_bytes(rest, "param default value")?, None)
                };
                Param::PersistentGetStateReply {
                    id,
                    state,
                    default_value,
                    stored_value,
                }
            }
            (Direction::Downlink, MISC_PERSISTENT_CLEAR) => Param::PersistentClearReply {
                id,
                result: Errno::from_code(r.u8("param result")?),
            },
            (Direction::Downlink, MISC_GET_DEFAULT_VALUE) => Param::GetDefaultValueReply {
                id,
                value: value_bytes(r.rest(), "param default value")?,
            },
            (Direction::Downlink, MISC_GET_EXTENDED_TYPE_V2) => {
                let result = Errno::from_code(r.u8("param result")?);
                let ext = if r.remaining() > 0 {
                    Some(r.u8("param extended type")?)
                } else {
                    None
                };
                Param::GetExtendedTypeV2Reply { id, result, ext }
            }
            (Direction::Downlink, _) => Param::GetDefaultValueV2Reply {
                id,
                result: Errno::from_code(r.u8("param result")?),
                value: value_bytes(r.rest(), "param default value")?,
            },
        };
        r.finish("param misc packet")?;
        Ok(m)
    }
}

impl Service for Param {
    const PORT: Port = Port::PARAM;

    fn decode(dir: Direction, channel: Channel, payload: &[u8]) -> Result<Self, DecodeError> {
        match channel.get() {
            0 => Param::decode_toc(dir, payload),
            1 => {
                let mut r = Reader::new(payload);
                let id = r.u16("param id")?;
                let m = match dir {
                    Direction::Uplink => Param::Read { id },
                    Direction::Downlink => Param::ReadReply {
                        id,
                        status: Errno::from_code(r.u8("param read status")?),
                        value: value_bytes(r.rest(), "param value")?,
                    },
                };
                r.finish("param read packet")?;
                Ok(m)
            }
            2 => {
                let mut r = Reader::new(payload);
                let id = r.u16("param id")?;
                let value = value_bytes(r.rest(), "param value")?;
                Ok(match dir {
                    Direction::Uplink => Param::Write { id, value },
                    Direction::Downlink => Param::WriteReply { id, value },
                })
            }
            3 => Param::decode_misc(dir, payload),
            _ => Err(DecodeError::UnknownChannel {
                port: Self::PORT.get(),
                channel: channel.get(),
            }),
        }
    }

    fn channel(&self) -> Channel {
        match self {
            Param::TocGetItemV2 { .. }
            | Param::TocGetItemV2Reply { .. }
            | Param::TocGetItemV2OutOfRange {}
            | Param::TocGetInfoV2 {}
            | Param::TocGetInfoV2Reply { .. } => Channel::C0,
            Param::Read { .. } | Param::ReadReply { .. } => Channel::C1,
            Param::Write { .. } | Param::WriteReply { .. } => Channel::C2,
            _ => Channel::C3,
        }
    }

    fn encode_payload(&self, w: &mut Writer) -> Result<(), EncodeError> {
        let cmd_id = |w: &mut Writer, cmd: u8, id: u16| -> Result<(), EncodeError> {
            w.u8(cmd)?;
            w.u16(id)
        };
        match self {
            Param::TocGetItemV2 { id } => cmd_id(w, TOC_GET_ITEM_V2, *id),
            Param::TocGetItemV2Reply {
                id,
                param_type,
                group,
                name,
            } => {
                cmd_id(w, TOC_GET_ITEM_V2, *id)?;
                w.u8(param_type.to_byte())?;
                w.cstr(group.as_bytes())?;
                w.cstr(name.as_bytes())
            }
            Param::TocGetItemV2OutOfRange {} => w.u8(TOC_GET_ITEM_V2),
            Param::TocGetInfoV2 {} => w.u8(TOC_GET_INFO_V2),
            Param::TocGetInfoV2Reply { count, crc } => {
                w.u8(TOC_GET_INFO_V2)?;
                w.u16(*count)?;
                w.u32(*crc)
            }
            Param::Read { id } => w.u16(*id),
            Param::ReadReply { id, status, value } => {
                w.u16(*id)?;
                w.u8(status.code())?;
                w.bytes(value)
            }
            Param::Write { id, value } | Param::WriteReply { id, value } => {
                w.u16(*id)?;
                w.bytes(value)
            }
            Param::SetByName {
                group,
                name,
                param_type,
                value,
            } => {
                if value.kind() != param_type.kind {
                    return Err(EncodeError::Invalid {
                        field: "value",
                        reason: "value type differs from param_type",
                    });
                }
                w.u8(MISC_SET_BY_NAME)?;
                w.cstr(group.as_bytes())?;
                w.cstr(name.as_bytes())?;
                w.u8(param_type.to_byte())?;
                value.encode(w)
            }
            Param::SetByNameReply {
                group,
                name,
                result,
            } => {
                w.u8(MISC_SET_BY_NAME)?;
                w.cstr(group.as_bytes())?;
                w.cstr(name.as_bytes())?;
                w.u8(result.code())
            }
            Param::ValueUpdated { id, value } => {
                cmd_id(w, MISC_VALUE_UPDATED, *id)?;
                w.bytes(value)
            }
            Param::GetExtendedType { id } => cmd_id(w, MISC_GET_EXTENDED_TYPE, *id),
            Param::GetExtendedTypeReply { id, ext } => {
                cmd_id(w, MISC_GET_EXTENDED_TYPE, *id)?;
                w.u8(*ext)
            }
            Param::PersistentStore { id } => cmd_id(w, MISC_PERSISTENT_STORE, *id),
            Param::PersistentStoreReply { id, result } => {
                cmd_id(w, MISC_PERSISTENT_STORE, *id)?;
                w.u8(result.code())
            }
            Param::PersistentGetState { id } => cmd_id(w, MISC_PERSISTENT_GET_STATE, *id),
            Param::PersistentGetStateReply {
                id,
                state,
                default_value,
                stored_value,
            } => {
                // Only this pairing decodes back to the same message.
                let consistent = match stored_value {
                    Some(s) => *state == PERSISTENT_STORED && s.len() == default_value.len(),
                    None => *state != PERSISTENT_STORED,
                };
                if !consistent {
                    return Err(EncodeError::Invalid {
                        field: "stored_value",
                        reason: "present exactly when state is 1, the size of default_value",
                    });
                }
                cmd_id(w, MISC_PERSISTENT_GET_STATE, *id)?;
                w.u8(*state)?;
                w.bytes(default_value)?;
                w.bytes(stored_value.as_deref().unwrap_or_default())
            }
            Param::PersistentClear { id } => cmd_id(w, MISC_PERSISTENT_CLEAR, *id),
            Param::PersistentClearReply { id, result } => {
                cmd_id(w, MISC_PERSISTENT_CLEAR, *id)?;
                w.u8(result.code())
            }
            Param::GetDefaultValue { id } => cmd_id(w, MISC_GET_DEFAULT_VALUE, *id),
            Param::GetDefaultValueReply { id, value } => {
                cmd_id(w, MISC_GET_DEFAULT_VALUE, *id)?;
                w.bytes(value)
            }
            Param::GetExtendedTypeV2 { id } => cmd_id(w, MISC_GET_EXTENDED_TYPE_V2, *id),
            Param::GetExtendedTypeV2Reply { id, result, ext } => {
                cmd_id(w, MISC_GET_EXTENDED_TYPE_V2, *id)?;
                w.u8(result.code())?;
                match ext {
                    Some(e) => w.u8(*e),
                    None => Ok(()),
                }
            }
            Param::GetDefaultValueV2 { id } => cmd_id(w, MISC_GET_DEFAULT_VALUE_V2, *id),
            Param::GetDefaultValueV2Reply { id, result, value } => {
                cmd_id(w, MISC_GET_DEFAULT_VALUE_V2, *id)?;
                w.u8(result.code())?;
                w.bytes(value)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::message::Message;
    use crate::value::tests::{any_param_type, any_param_value};
    use proptest::prelude::*;

    fn name(s: &str) -> TocName {
        TocName::from(s).unwrap()
    }

    fn pb(b: &[u8]) -> ParamBytes {
        b.iter().copied().collect()
    }

    fn golden(dir: Direction, m: Param, bytes: &[u8]) {
        let raw = m.to_raw().unwrap();
        assert_eq!(raw.to_bytes().as_slice(), bytes, "{m:?}");
        assert_eq!(
            Message::decode(dir, bytes).unwrap(),
            Message::Param(m.clone()),
            "{bytes:02x?}"
        );
    }

    const UP: Direction = Direction::Uplink;
    const DOWN: Direction = Direction::Downlink;

    #[test]
    fn golden_toc() {
        golden(UP, Param::TocGetItemV2 { id: 7 }, &[0x2C, 0x02, 0x07, 0x00]);
        golden(UP, Param::TocGetInfoV2 {}, &[0x2C, 0x03]);
        golden(
            DOWN,
            Param::TocGetItemV2Reply {
                id: 7,
                param_type: ParamType {
                    kind: ParamKind::U8,
                    extended: false,
                    core: true,
                    read_only: false,
                },
                group: name("stabilizer"),
                name: name("estimator"),
            },
            &[
                0x2C, 0x02, 0x07, 0x00, 0x28, b's', b't', b'a', b'b', b'i', b'l', b'i', b'z', b'e',
                b'r', 0, b'e', b's', b't', b'i', b'm', b'a', b't', b'o', b'r', 0,
            ],
        );
        golden(DOWN, Param::TocGetItemV2OutOfRange {}, &[0x2C, 0x02]);
        let info = Param::TocGetInfoV2Reply { count: 3, crc: 9 }.toc_info();
        assert_eq!(info, Some(TocInfo { count: 3, crc: 9 }));
        golden(
            DOWN,
            Param::TocGetInfoV2Reply {
                count: 0x0123,
                crc: 0x1234_5678,
            },
            &[0x2C, 0x03, 0x23, 0x01, 0x78, 0x56, 0x34, 0x12],
        );
    }

    #[test]
    fn golden_read_write() {
        // cflib: read header 0x2D, write header 0x2E.
        golden(UP, Param::Read { id: 0x0102 }, &[0x2D, 0x02, 0x01]);
        golden(
            DOWN,
            Param::ReadReply {
                id: 0x0102,
                status: Errno::Ok,
                value: pb(&[0x00, 0x00, 0x80, 0x3F]),
            },
            &[0x2D, 0x02, 0x01, 0x00, 0x00, 0x00, 0x80, 0x3F],
        );
        golden(
            DOWN,
            Param::ReadReply {
                id: 9,
                status: Errno::Enoent,
                value: pb(&[]),
            },
            &[0x2D, 0x09, 0x00, 0x02],
        );
        let w = Param::write(0x0102, &ParamValue::F32(1.0));
        golden(UP, w.clone(), &[0x2E, 0x02, 0x01, 0x00, 0x00, 0x80, 0x3F]);
        assert_eq!(w.value(ParamKind::F32), Some(Ok(ParamValue::F32(1.0))));
        golden(
            DOWN,
            Param::WriteReply {
                id: 3,
                value: pb(&[1]),
            },
            &[0x2E, 0x03, 0x00, 0x01],
        );
    }

    #[test]
    fn golden_misc() {
        let m = Param::set_by_name("stabilizer", "estimator", ParamValue::U8(2)).unwrap();
        let mut bytes = vec![0x2F, 0x00];
        bytes.extend_from_slice(b"stabilizer\0estimator\0");
        bytes.extend_from_slice(&[0x08, 0x02]);
        golden(UP, m, &bytes);
        let mut bytes = vec![0x2F, 0x00];
        bytes.extend_from_slice(b"stabilizer\0estimator\0");
        bytes.push(22);
        golden(
            DOWN,
            Param::SetByNameReply {
                group: name("stabilizer"),
                name: name("estimator"),
                result: Errno::Einval,
            },
            &bytes,
        );
        golden(
            DOWN,
            Param::ValueUpdated {
                id: 4,
                value: pb(&[0x10, 0x00]),
            },
            &[0x2F, 0x01, 0x04, 0x00, 0x10, 0x00],
        );
        golden(UP, Param::GetExtendedType { id: 4 }, &[0x2F, 2, 4, 0]);
        golden(
            DOWN,
            Param::GetExtendedTypeReply { id: 4, ext: 1 },
            &[0x2F, 2, 4, 0, 1],
        );
        golden(UP, Param::PersistentStore { id: 4 }, &[0x2F, 3, 4, 0]);
        golden(
            DOWN,
            Param::PersistentStoreReply {
                id: 4,
                result: Errno::Ok,
            },
            &[0x2F, 3, 4, 0, 0],
        );
        golden(UP, Param::PersistentGetState { id: 4 }, &[0x2F, 4, 4, 0]);
        golden(
            DOWN,
            Param::PersistentGetStateReply {
                id: 4,
                state: 1,
                default_value: pb(&[0x01, 0x00]),
                stored_value: Some(pb(&[0x05, 0x00])),
            },
            &[0x2F, 4, 4, 0, 1, 0x01, 0x00, 0x05, 0x00],
        );
        golden(
            DOWN,
            Param::PersistentGetStateReply {
                id: 4,
                state: 0,
                default_value: pb(&[0x01, 0x00]),
                stored_value: None,
            },
            &[0x2F, 4, 4, 0, 0, 0x01, 0x00],
        );
        golden(UP, Param::PersistentClear { id: 4 }, &[0x2F, 5, 4, 0]);
        golden(
            DOWN,
            Param::PersistentClearReply {
                id: 4,
                result: Errno::Enoent,
            },
            &[0x2F, 5, 4, 0, 2],
        );
        golden(UP, Param::GetDefaultValue { id: 4 }, &[0x2F, 6, 4, 0]);
        golden(
            DOWN,
            Param::GetDefaultValueReply {
                id: 4,
                value: pb(&[7]),
            },
            &[0x2F, 6, 4, 0, 7],
        );
        golden(UP, Param::GetExtendedTypeV2 { id: 4 }, &[0x2F, 7, 4, 0]);
        golden(
            DOWN,
            Param::GetExtendedTypeV2Reply {
                id: 4,
                result: Errno::Ok,
                ext: Some(1),
            },
            &[0x2F, 7, 4, 0, 0, 1],
        );
        golden(
            DOWN,
            Param::GetExtendedTypeV2Reply {
                id: 4,
                result: Errno::Enoent,
                ext: None,
            },
            &[0x2F, 7, 4, 0, 2],
        );
        golden(UP, Param::GetDefaultValueV2 { id: 4 }, &[0x2F, 8, 4, 0]);
        golden(
            DOWN,
            Param::GetDefaultValueV2Reply {
                id: 4,
                result: Errno::Ok,
                value: pb(&[0, 0, 0x80, 0x3F]),
            },
            &[0x2F, 8, 4, 0, 0, 0, 0, 0x80, 0x3F],
        );
    }

    #[test]
    fn errors() {
        assert!(matches!(
            Param::decode(UP, Channel::C1, &[1]),
            Err(DecodeError::Truncated { .. })
        ));
        assert!(matches!(
            Param::decode(UP, Channel::C1, &[1, 0, 0]),
            Err(DecodeError::TooLong { .. })
        ));
        assert!(matches!(
            Param::decode(DOWN, Channel::C1, &[1, 0]),
            Err(DecodeError::Truncated { .. })
        ));
        assert!(matches!(
            Param::decode(UP, Channel::C2, &[1, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0]),
            Err(DecodeError::TooLong { .. })
        ));
        assert!(matches!(
            Param::decode(DOWN, Channel::C0, &[0x03, 1, 0, 0, 0, 0, 0, 16, 128]),
            Err(DecodeError::TooLong { .. })
        ));
        assert!(matches!(
            Param::decode(DOWN, Channel::C0, &[0x02, 0, 0, 0x04, b'a', 0, b'b', 0]),
            Err(DecodeError::UnknownType { port: 2, .. })
        ));
        assert!(matches!(
            Param::decode(UP, Channel::C3, &[9, 0, 0]),
            Err(DecodeError::UnknownType {
                what: "param misc command",
                value: 9,
                ..
            })
        ));
        // SET_BY_NAME with a value shorter than its type.
        assert!(matches!(
            Param::decode(UP, Channel::C3, b"\x00g\0n\0\x06\x00\x00"),
            Err(DecodeError::Truncated { .. })
        ));
        // Non-UTF-8 name.
        assert!(matches!(
            Param::decode(UP, Channel::C3, b"\x00g\0\xFF\0\x08\x01"),
            Err(DecodeError::Invalid { .. })
        ));
        // Stored state with odd value bytes.
        assert!(matches!(
            Param::decode(DOWN, Channel::C3, &[4, 1, 0, 1, 1, 2, 3]),
            Err(DecodeError::Invalid { .. })
        ));
        assert!(matches!(
            Param::decode(DOWN, Channel::C3, &[7, 1, 0, 0, 1, 2]),
            Err(DecodeError::TooLong { .. })
        ));
        // Encoding rejects inconsistent messages.
        let mismatched = Param::SetByName {
            group: name("g"),
            name: name("n"),
            param_type: ParamType::plain(ParamKind::U16),
            value: ParamValue::U8(1),
        };
        assert!(mismatched.to_raw().is_err());
        let bad_state = Param::PersistentGetStateReply {
            id: 1,
            state: 0,
            default_value: pb(&[1]),
            stored_value: Some(pb(&[2])),
        };
        assert!(bad_state.to_raw().is_err());
        let long = Param::set_by_name(&"g".repeat(20), &"n".repeat(20), ParamValue::U8(1)).unwrap();
        assert!(matches!(long.to_raw(), Err(EncodeError::TooLong { .. })));
        assert!(Param::set_by_name(&"g".repeat(31), "n", ParamValue::U8(1)).is_err());
    }

    #[cfg(feature = "serde")]
    #[test]
    fn serde_shapes() {
        let m: Message = serde_json::from_str(
            r#"{"service":"param","kind":"set_by_name","group":"stabilizer","name":"estimator","param_type":{"kind":"u8"},"value":{"type":"u8","value":2}}"#,
        )
        .unwrap();
        assert_eq!(
            m,
            Message::Param(
                Param::set_by_name("stabilizer", "estimator", ParamValue::U8(2)).unwrap()
            )
        );
        let m: Message =
            serde_json::from_str(r#"{"service":"param","kind":"write","id":5,"value":"0000803f"}"#)
                .unwrap();
        assert_eq!(
            m.to_bytes().unwrap().as_slice(),
            &[0x2E, 5, 0, 0, 0, 0x80, 0x3F]
        );
        let m = Message::Param(Param::PersistentGetStateReply {
            id: 1,
            state: 1,
            default_value: pb(&[1]),
            stored_value: Some(pb(&[2])),
        });
        let j = serde_json::to_string(&m).unwrap();
        assert_eq!(
            j,
            r#"{"service":"param","kind":"persistent_get_state_reply","id":1,"state":1,"default_value":"01","stored_value":"02"}"#
        );
        assert_eq!(serde_json::from_str::<Message>(&j).unwrap(), m);
    }

    fn any_name(max: usize) -> impl Strategy<Value = TocName> {
        proptest::string::string_regex(&format!("[a-zA-Z0-9_]{{0,{max}}}"))
            .unwrap()
            .prop_map(|s| TocName::from(&s).unwrap())
    }

    fn any_bytes() -> impl Strategy<Value = ParamBytes> {
        proptest::collection::vec(any::<u8>(), 0..=8).prop_map(|v| v.into_iter().collect())
    }

    fn any_errno() -> impl Strategy<Value = Errno> {
        any::<u8>().prop_map(Errno::from_code)
    }

    fn any_param() -> impl Strategy<Value = (Direction, Param)> {
        let id = any::<u16>;
        prop_oneof![
            id().prop_map(|id| (UP, Param::TocGetItemV2 { id })),
            (id(), any_param_type(), any_name(12), any_name(12)).prop_map(
                |(id, param_type, group, name)| (
                    DOWN,
                    Param::TocGetItemV2Reply {
                        id,
                        param_type,
                        group,
                        name
                    }
                )
            ),
            Just((DOWN, Param::TocGetItemV2OutOfRange {})),
            Just((UP, Param::TocGetInfoV2 {})),
            (id(), any::<u32>())
                .prop_map(|(count, crc)| (DOWN, Param::TocGetInfoV2Reply { count, crc })),
            id().prop_map(|id| (UP, Param::Read { id })),
            (id(), any_errno(), any_bytes())
                .prop_map(|(id, status, value)| (DOWN, Param::ReadReply { id, status, value })),
            (id(), any_bytes()).prop_map(|(id, value)| (UP, Param::Write { id, value })),
            (id(), any_bytes()).prop_map(|(id, value)| (DOWN, Param::WriteReply { id, value })),
            (
                any_name(8),
                any_name(8),
                any_param_type(),
                any_param_value()
            )
                .prop_map(|(group, name, t, value)| (
                    UP,
                    Param::SetByName {
                        group,
                        name,
                        param_type: ParamType {
                            kind: value.kind(),
                            ..t
                        },
                        value
                    }
                )),
            (any_name(12), any_name(12), any_errno()).prop_map(|(group, name, result)| (
                DOWN,
                Param::SetByNameReply {
                    group,
                    name,
                    result
                }
            )),
            (id(), any_bytes()).prop_map(|(id, value)| (DOWN, Param::ValueUpdated { id, value })),
            id().prop_map(|id| (UP, Param::GetExtendedType { id })),
            (id(), any::<u8>())
                .prop_map(|(id, ext)| (DOWN, Param::GetExtendedTypeReply { id, ext })),
            id().prop_map(|id| (UP, Param::PersistentStore { id })),
            (id(), any_errno())
                .prop_map(|(id, result)| (DOWN, Param::PersistentStoreReply { id, result })),
            id().prop_map(|id| (UP, Param::PersistentGetState { id })),
            (id(), any::<u8>(), any_bytes(), any::<u8>()).prop_map(|(id, state, d, s)| {
                let stored_value = (state == PERSISTENT_STORED)
                    .then(|| d.iter().map(|b| b ^ s).collect::<ParamBytes>());
                (
                    DOWN,
                    Param::PersistentGetStateReply {
                        id,
                        state,
                        default_value: d,
                        stored_value,
                    },
                )
            }),
            id().prop_map(|id| (UP, Param::PersistentClear { id })),
            (id(), any_errno())
                .prop_map(|(id, result)| (DOWN, Param::PersistentClearReply { id, result })),
            id().prop_map(|id| (UP, Param::GetDefaultValue { id })),
            (id(), any_bytes())
                .prop_map(|(id, value)| (DOWN, Param::GetDefaultValueReply { id, value })),
            id().prop_map(|id| (UP, Param::GetExtendedTypeV2 { id })),
            (id(), any_errno(), proptest::option::of(any::<u8>())).prop_map(|(id, result, ext)| (
                DOWN,
                Param::GetExtendedTypeV2Reply { id, result, ext }
            )),
            id().prop_map(|id| (UP, Param::GetDefaultValueV2 { id })),
            (id(), any_errno(), any_bytes()).prop_map(|(id, result, value)| (
                DOWN,
                Param::GetDefaultValueV2Reply { id, result, value }
            )),
        ]
    }

    proptest! {
        #[test]
        fn round_trip((dir, m) in any_param()) {
            let raw = m.to_raw().unwrap();
            prop_assert_eq!(Param::decode(dir, raw.header.channel, &raw.payload), Ok(m.clone()));
            #[cfg(feature = "serde")]
            {
                let j = serde_json::to_string(&Message::Param(m.clone())).unwrap();
                prop_assert_eq!(serde_json::from_str::<Message>(&j).unwrap(), Message::Param(m));
            }
        }

        #[test]
        fn never_panics(up in any::<bool>(), ch in 0u8..4,
                        bytes in proptest::collection::vec(any::<u8>(), 0..40)) {
            let dir = if up { Direction::Uplink } else { Direction::Downlink };
            let ch = Channel::new(ch).unwrap();
            if let Ok(m) = Param::decode(dir, ch, &bytes) {
                // Whatever decodes re-encodes to the same bytes, except fp16 NaN payloads in
                // SET_BY_NAME, which f32 widening may not preserve.
                if let Ok(raw) = m.to_raw() {
                    if !matches!(m, Param::SetByName { value: ParamValue::Fp16(v), .. } if v.is_nan()) {
                        prop_assert_eq!(raw.payload.as_slice(), bytes.as_slice());
                    }
                }
            }
        }
    }
}
