//! Log service (port 5): the variable TOC, log block control, and log data (reference §5).
//!
//! | ch | direction | layout |
//! |---|---|---|
//! | 0 | up | GET_ITEM_V2 `[0x02, id u16]`, GET_INFO_V2 `[0x03]` |
//! | 0 | down | `[0x02, id u16, type u8, group\0, name\0]`, out of range `[0x02]`; `[0x03, count u16, crc u32, max_blocks u8, max_ops u8]` |
//! | 1 | up | DELETE `[2, block]`, START `[3, block, period/10ms u8]`, STOP `[4, block]`, RESET `[5]`, CREATE_V2 `[6, block, var×n]`, APPEND_V2 `[7, block, var×n]`, START_V2 `[8, block, period_ms u16]` |
//! | 1 | down | `[cmd, block, result]` |
//! | 2 | down | `[block, timestamp_ms u24, values ≤ 26 bytes]` |
//!
//! A block variable is `{type u8, var_id u16}`: type low nibble = fetch type (what data packets
//! carry), high nibble = storage type. `var_id = 0xFFFF` means raw memory and is followed by a
//! `u32` address; then the storage type is required, because there is no TOC entry to take it
//! from. Data values stay as bytes here: only the client knows the block's types, and
//! [`crate::value::decode_log_values`] turns them into values.

use crate::error::{DecodeError, EncodeError};
use crate::header::{Channel, Direction, Port};
use crate::message::Service;
use crate::toc::{read_name, TocEntry, TocInfo, TocName};
use crate::value::{Errno, LogType};
use crate::wire::{Reader, Writer};
use arrayvec::ArrayVec;
use core::time::Duration;

/// The result byte of a control reply.
pub type LogResult = Errno;

/// Bytes of one TOC variable in a create/append packet: type, id u16.
const TOC_VARIABLE_BYTES: usize = 3;

/// At most 9 three-byte variables fit after `[cmd, block_id]` in 30 bytes.
pub const MAX_BLOCK_VARIABLES: usize = 9;
/// Log data carries at most 26 value bytes.
pub const MAX_DATA_BYTES: usize = 26;
/// Largest START_BLOCK period, in ms (255 × 10 ms).
pub const MAX_PERIOD_V1_MS: u16 = 2550;
/// `var_id` meaning "raw memory address follows".
pub const MEMORY_VAR_ID: u16 = 0xFFFF;

const TOC_GET_ITEM_V2: u8 = 0x02;
const TOC_GET_INFO_V2: u8 = 0x03;

const CMD_DELETE_BLOCK: u8 = 0x02;
const CMD_START_BLOCK: u8 = 0x03;
const CMD_STOP_BLOCK: u8 = 0x04;
const CMD_RESET: u8 = 0x05;
const CMD_CREATE_BLOCK_V2: u8 = 0x06;
const CMD_APPEND_BLOCK_V2: u8 = 0x07;
const CMD_START_BLOCK_V2: u8 = 0x08;

/// One variable of a log block definition.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(tag = "source", rename_all = "snake_case"))]
pub enum LogVariable {
    /// A TOC variable. The firmware ignores `storage_type` (it knows it from its table); cflib
    /// fills that nibble with the fetch type, so keeping it makes encoding byte-identical
    /// ([`LogVariable::toc`] builds exactly what cflib sends).
    Toc {
        var_id: u16,
        fetch_type: LogType,
        #[cfg_attr(feature = "serde", serde(default))]
        storage_type: Option<LogType>,
    },
    /// Raw memory at `address`, stored as `storage_type`, sent as `fetch_type`. Encoded as the
    /// firmware's V2 parser reads it (`type, FF FF, address u32`); cflib's memory variables omit
    /// the `FF FF` marker, which the V2 firmware would misread, so there is nothing to match.
    Memory {
        address: u32,
        fetch_type: LogType,
        storage_type: LogType,
    },
}

impl LogVariable {
    /// A TOC variable the way cflib requests it: `ty` in both nibbles.
    pub const fn toc(var_id: u16, ty: LogType) -> LogVariable {
        LogVariable::Toc {
            var_id,
            fetch_type: ty,
            storage_type: Some(ty),
        }
    }

    /// The type of this variable's value in data packets.
    pub const fn fetch_type(&self) -> LogType {
        match *self {
            LogVariable::Toc { fetch_type, .. } | LogVariable::Memory { fetch_type, .. } => {
                fetch_type
            }
        }
    }

    fn read(r: &mut Reader<'_>) -> Result<LogVariable, DecodeError> {
        let ty = r.u8("log variable type")?;
        let var_id = r.u16("log variable id")?;
        let fetch_type = LogType::from_code(ty & 0x0F).ok_or(DecodeError::UnknownType {
            port: Port::LOG.get(),
            what: "log fetch type",
            value: ty & 0x0F,
        })?;
        let storage_type = match ty >> 4 {
            0 => None,
            n => Some(LogType::from_code(n).ok_or(DecodeError::UnknownType {
                port: Port::LOG.get(),
                what: "log storage type",
                value: n,
            })?),
        };
        if var_id == MEMORY_VAR_ID {
            let address = r.u32("log variable address")?;
            let storage_type = storage_type.ok_or(DecodeError::Invalid {
                field: "log variable type",
                reason: "a memory variable needs a storage type",
            })?;
            Ok(LogVariable::Memory {
                address,
                fetch_type,
                storage_type,
            })
        } else {
            Ok(LogVariable::Toc {
                var_id,
                fetch_type,
                storage_type,
            })
        }
    }

    fn write(&self, w: &mut Writer) -> Result<(), EncodeError> {
        match *self {
            LogVariable::Toc {
                var_id,
                fetch_type,
                storage_type,
            } => {
                if var_id == MEMORY_VAR_ID {
                    return Err(EncodeError::Invalid {
                        field: "var_id",
                        reason: "0xFFFF is reserved for memory variables",
                    });
                }
                let stored = storage_type.map_or(0, LogType::code);
                w.u8(fetch_type.code() | (stored << 4))?;
                w.u16(var_id)
            }
            LogVariable::Memory {
                address,
                fetch_type,
                storage_type,
            } => {
                w.u8(fetch_type.code() | (storage_type.code() << 4))?;
                w.u16(MEMORY_VAR_ID)?;
                w.u32(address)
            }
        }
    }
}

/// A log service packet.
#[derive(Debug, Clone, PartialEq, Eq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(tag = "kind", rename_all = "snake_case"))]
pub enum Log {
    /// Ch 0 up: ask for TOC item `id`.
    TocGetItemV2 { id: u16 },
    /// Ch 0 down: TOC item `id`.
    TocGetItemV2Reply {
        id: u16,
        log_type: LogType,
        group: TocName,
        name: TocName,
    },
    /// Ch 0 down: the requested id is past the end of the TOC (`[0x02]` alone).
    TocGetItemV2OutOfRange {},
    /// Ch 0 up: ask for the TOC size and CRC.
    TocGetInfoV2 {},
    /// Ch 0 down: TOC size, CRC (cache key) and the log engine's limits.
    TocGetInfoV2Reply {
        count: u16,
        crc: u32,
        max_blocks: u8,
        max_ops: u8,
    },
    /// Ch 1 up.
    DeleteBlock { block_id: u8 },
    /// Ch 1 up: start with a period in 10 ms steps (10–2550 ms; 0 samples once). `period_ms`
    /// must be a multiple of 10 and at most 2550, else encoding fails.
    StartBlock { block_id: u8, period_ms: u16 },
    /// Ch 1 up.
    StopBlock { block_id: u8 },
    /// Ch 1 up: delete every block (send on connect: blocks outlive a lost link).
    Reset {},
    /// Ch 1 up: define block `block_id` with up to 9 variables.
    CreateBlockV2 {
        block_id: u8,
        variables: ArrayVec<LogVariable, MAX_BLOCK_VARIABLES>,
        /// Bytes after the last whole variable (fewer than one entry), ignored by the firmware.
        /// cflib leaves the type byte of the variable that did not fit here before it moves
        /// that variable to an append packet, so its full 30-byte creates end in one such byte.
        #[cfg_attr(
            feature = "serde",
            serde(
                default,
                skip_serializing_if = "ArrayVec::is_empty",
                with = "crate::serde_util::hex_bytes"
            )
        )]
        trailing: ArrayVec<u8, 2>,
    },
    /// Ch 1 up: add variables to block `block_id`.
    AppendBlockV2 {
        block_id: u8,
        variables: ArrayVec<LogVariable, MAX_BLOCK_VARIABLES>,
        /// As for `create_block_v2`.
        #[cfg_attr(
            feature = "serde",
            serde(
                default,
                skip_serializing_if = "ArrayVec::is_empty",
                with = "crate::serde_util::hex_bytes"
            )
        )]
        trailing: ArrayVec<u8, 2>,
    },
    /// Ch 1 up: start with a period in whole milliseconds.
    StartBlockV2 { block_id: u8, period_ms: u16 },
    /// Ch 1 down: the reply to any control command. `command` is echoed as sent, known or not
    /// (an unknown one gets `enoexec`).
    ControlReply {
        command: u8,
        block_id: u8,
        result: LogResult,
    },
    /// Ch 2 down: one sample of a block. `timestamp_ms` is the firmware's 24-bit ms clock.
    Data {
        block_id: u8,
        timestamp_ms: u32,
        #[cfg_attr(feature = "serde", serde(with = "crate::serde_util::hex_bytes"))]
        values: ArrayVec<u8, MAX_DATA_BYTES>,
    },
}

impl Log {
    /// START_BLOCK (what cflib sends), if `period` is a whole number of 10 ms steps up to 2550 ms.
    pub fn start_block(block_id: u8, period: Duration) -> Result<Log, EncodeError> {
        let bad = EncodeError::Invalid {
            field: "period_ms",
            reason: "START_BLOCK needs a multiple of 10 ms, at most 2550 ms",
        };
        if !period.subsec_nanos().is_multiple_of(10_000_000) || period > Duration::from_millis(2550)
        {
            return Err(bad);
        }
        let period_ms = u16::try_from(period.as_millis()).map_err(|_| bad)?;
        Ok(Log::StartBlock {
            block_id,
            period_ms,
        })
    }

    /// START_BLOCK_V2, if `period` is a whole number of ms up to 65535 ms.
    pub fn start_block_v2(block_id: u8, period: Duration) -> Result<Log, EncodeError> {
        let bad = EncodeError::Invalid {
            field: "period_ms",
            reason: "START_BLOCK_V2 needs whole milliseconds, at most 65535 ms",
        };
        if !period.subsec_nanos().is_multiple_of(1_000_000) {
            return Err(bad);
        }
        let period_ms = u16::try_from(period.as_millis()).map_err(|_| bad)?;
        Ok(Log::StartBlockV2 {
            block_id,
            period_ms,
        })
    }

    /// The TOC entry a GET_ITEM_V2 reply describes.
    pub fn toc_entry(&self) -> Option<TocEntry<LogType>> {
        match self {
            Log::TocGetItemV2Reply {
                id,
                log_type,
                group,
                name,
            } => Some(TocEntry {
                id: *id,
                group: *group,
                name: *name,
                ty: *log_type,
            }),
            _ => None,
        }
    }

    /// The TOC size and CRC a GET_INFO_V2 reply reports.
    pub fn toc_info(&self) -> Option<TocInfo> {
        match self {
            Log::TocGetInfoV2Reply { count, crc, .. } => Some(TocInfo {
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

    fn decode_toc(dir: Direction, payload: &[u8]) -> Result<Log, DecodeError> {
        let mut r = Reader::new(payload);
        let cmd = r.u8("log toc command")?;
        let m = match (dir, cmd) {
            (Direction::Uplink, TOC_GET_ITEM_V2) => Log::TocGetItemV2 {
                id: r.u16("log toc id")?,
            },
            (Direction::Uplink, TOC_GET_INFO_V2) => Log::TocGetInfoV2 {},
            (Direction::Downlink, TOC_GET_ITEM_V2) if r.remaining() == 0 => {
                Log::TocGetItemV2OutOfRange {}
            }
            (Direction::Downlink, TOC_GET_ITEM_V2) => {
                let id = r.u16("log toc id")?;
                let ty = r.u8("log toc type")?;
                let log_type =
                    LogType::from_code(ty).ok_or_else(|| Self::unknown("log type", ty))?;
                Log::TocGetItemV2Reply {
                    id,
                    log_type,
                    group: read_name(&mut r, "log group")?,
                    name: read_name(&mut r, "log name")?,
                }
            }
            (Direction::Downlink, TOC_GET_INFO_V2) => Log::TocGetInfoV2Reply {
                count: r.u16("log toc count")?,
                crc: r.u32("log toc crc")?,
                max_blocks: r.u8("log max blocks")?,
                max_ops: r.u8("log max ops")?,
            },
            (_, other) => return Err(Self::unknown("log toc command", other)),
        };
        r.finish("log toc packet")?;
        Ok(m)
    }

    fn decode_control(dir: Direction, payload: &[u8]) -> Result<Log, DecodeError> {
        let mut r = Reader::new(payload);
        if dir == Direction::Downlink {
            let m = Log::ControlReply {
                command: r.u8("log control command")?,
                block_id: r.u8("log block id")?,
                result: Errno::from_code(r.u8("log control result")?),
            };
            r.finish("log control reply")?;
            return Ok(m);
        }
        let cmd = r.u8("log control command")?;
        let m = match cmd {
            CMD_DELETE_BLOCK => Log::DeleteBlock {
                block_id: r.u8("log block id")?,
            },
            CMD_START_BLOCK => Log::StartBlock {
                block_id: r.u8("log block id")?,
                period_ms: u16::from(r.u8("log period")?) * 10,
            },
            CMD_STOP_BLOCK => Log::StopBlock {
                block_id: r.u8("log block id")?,
            },
            CMD_RESET => Log::Reset {},
            CMD_CREATE_BLOCK_V2 | CMD_APPEND_BLOCK_V2 => {
                let block_id = r.u8("log block id")?;
                let mut variables = ArrayVec::new();
                let mut trailing = ArrayVec::new();
                while r.remaining() > 0 {
                    if r.remaining() < TOC_VARIABLE_BYTES {
                        // A fragment the firmware's `(len - 2) / 3` never reads; see `trailing`.
                        let rest = r.rest();
                        trailing
                            .try_extend_from_slice(rest)
                            .map_err(|_| DecodeError::TooLong {
                                what: "log block trailing bytes",
                                len: rest.len(),
                                max: 2,
                            })?;
                        break;
                    }
                    let v = LogVariable::read(&mut r)?;
                    variables.try_push(v).map_err(|_| DecodeError::TooLong {
                        what: "log block variables",
                        len: MAX_BLOCK_VARIABLES + 1,
                        max: MAX_BLOCK_VARIABLES,
                    })?;
                }
                if cmd == CMD_CREATE_BLOCK_V2 {
                    Log::CreateBlockV2 {
                        block_id,
                        variables,
                        trailing,
                    }
                } else {
                    Log::AppendBlockV2 {
                        block_id,
                        variables,
                        trailing,
                    }
                }
            }
            CMD_START_BLOCK_V2 => Log::StartBlockV2 {
                block_id: r.u8("log block id")?,
                period_ms: r.u16("log period")?,
            },
            other => return Err(Self::unknown("log control command", other)),
        };
        r.finish("log control packet")?;
        Ok(m)
    }

    fn decode_data(payload: &[u8]) -> Result<Log, DecodeError> {
        let mut r = Reader::new(payload);
        let block_id = r.u8("log block id")?;
        let timestamp_ms = r.u24("log timestamp")?;
        let rest = r.rest();
        let mut values = ArrayVec::new();
        values
            .try_extend_from_slice(rest)
            .map_err(|_| DecodeError::TooLong {
                what: "log values",
                len: rest.len(),
                max: MAX_DATA_BYTES,
            })?;
        Ok(Log::Data {
            block_id,
            timestamp_ms,
            values,
        })
    }
}

impl Service for Log {
    const PORT: Port = Port::LOG;

    fn decode(dir: Direction, channel: Channel, payload: &[u8]) -> Result<Self, DecodeError> {
        match channel.get() {
            0 => Log::decode_toc(dir, payload),
            1 => Log::decode_control(dir, payload),
            // Data only ever flows down; the layout does not depend on direction.
            2 => Log::decode_data(payload),
            _ => Err(DecodeError::UnknownChannel {
                port: Self::PORT.get(),
                channel: channel.get(),
            }),
        }
    }

    fn channel(&self) -> Channel {
        match self {
            Log::TocGetItemV2 { .. }
            | Log::TocGetItemV2Reply { .. }
            | Log::TocGetItemV2OutOfRange {}
            | Log::TocGetInfoV2 {}
            | Log::TocGetInfoV2Reply { .. } => Channel::C0,
            Log::DeleteBlock { .. }
            | Log::StartBlock { .. }
            | Log::StopBlock { .. }
            | Log::Reset {}
            | Log::CreateBlockV2 { .. }
            | Log::AppendBlockV2 { .. }
            | Log::StartBlockV2 { .. }
            | Log::ControlReply { .. } => Channel::C1,
            Log::Data { .. } => Channel::C2,
        }
    }

    fn encode_payload(&self, w: &mut Writer) -> Result<(), EncodeError> {
        match self {
            Log::TocGetItemV2 { id } => {
                w.u8(TOC_GET_ITEM_V2)?;
                w.u16(*id)
            }
            Log::TocGetItemV2Reply {
                id,
                log_type,
                group,
                name,
            } => {
                w.u8(TOC_GET_ITEM_V2)?;
                w.u16(*id)?;
                w.u8(log_type.code())?;
                w.cstr(group.as_bytes())?;
                w.cstr(name.as_bytes())
            }
            Log::TocGetItemV2OutOfRange {} => w.u8(TOC_GET_ITEM_V2),
            Log::TocGetInfoV2 {} => w.u8(TOC_GET_INFO_V2),
            Log::TocGetInfoV2Reply {
                count,
                crc,
                max_blocks,
                max_ops,
            } => {
                w.u8(TOC_GET_INFO_V2)?;
                w.u16(*count)?;
                w.u32(*crc)?;
                w.u8(*max_blocks)?;
                w.u8(*max_ops)
            }
            Log::DeleteBlock { block_id } => w.bytes(&[CMD_DELETE_BLOCK, *block_id]),
            Log::StartBlock {
                block_id,
                period_ms,
            } => {
                if period_ms % 10 != 0 || *period_ms > MAX_PERIOD_V1_MS {
                    return Err(EncodeError::Invalid {
                        field: "period_ms",
                        reason: "START_BLOCK needs a multiple of 10 ms, at most 2550 ms",
                    });
                }
                let steps = u8::try_from(period_ms / 10).map_err(|_| EncodeError::Invalid {
                    field: "period_ms",
                    reason: "at most 2550 ms",
                })?;
                w.bytes(&[CMD_START_BLOCK, *block_id, steps])
            }
            Log::StopBlock { block_id } => w.bytes(&[CMD_STOP_BLOCK, *block_id]),
            Log::Reset {} => w.u8(CMD_RESET),
            Log::CreateBlockV2 {
                block_id,
                variables,
                trailing,
            }
            | Log::AppendBlockV2 {
                block_id,
                variables,
                trailing,
            } => {
                let cmd = if matches!(self, Log::CreateBlockV2 { .. }) {
                    CMD_CREATE_BLOCK_V2
                } else {
                    CMD_APPEND_BLOCK_V2
                };
                w.bytes(&[cmd, *block_id])?;
                for v in variables {
                    v.write(w)?;
                }
                w.bytes(trailing)
            }
            Log::StartBlockV2 {
                block_id,
                period_ms,
            } => {
                w.bytes(&[CMD_START_BLOCK_V2, *block_id])?;
                w.u16(*period_ms)
            }
            Log::ControlReply {
                command,
                block_id,
                result,
            } => w.bytes(&[*command, *block_id, result.code()]),
            Log::Data {
                block_id,
                timestamp_ms,
                values,
            } => {
                if *timestamp_ms > 0x00FF_FFFF {
                    return Err(EncodeError::Invalid {
                        field: "timestamp_ms",
                        reason: "the log timestamp is 24 bits",
                    });
                }
                w.u8(*block_id)?;
                w.u24(*timestamp_ms)?;
                w.bytes(values)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::message::Message;
    use crate::value::tests::any_log_type;
    use crate::value::{decode_log_values, LogValue};
    use proptest::prelude::*;

    fn name(s: &str) -> TocName {
        TocName::from(s).unwrap()
    }

    fn vars(v: &[LogVariable]) -> ArrayVec<LogVariable, MAX_BLOCK_VARIABLES> {
        v.iter().copied().collect()
    }

    /// Encode, compare to the golden bytes (header included), decode back.
    fn golden(dir: Direction, m: Log, bytes: &[u8]) {
        let raw = m.to_raw().unwrap();
        assert_eq!(raw.to_bytes().as_slice(), bytes, "{m:?}");
        assert_eq!(
            Message::decode(dir, bytes).unwrap(),
            Message::Log(m.clone()),
            "{bytes:02x?}"
        );
    }

    #[test]
    fn golden_toc() {
        let up = Direction::Uplink;
        let down = Direction::Downlink;
        golden(
            up,
            Log::TocGetItemV2 { id: 0x0102 },
            &[0x5C, 0x02, 0x02, 0x01],
        );
        golden(up, Log::TocGetInfoV2 {}, &[0x5C, 0x03]);
        golden(
            down,
            Log::TocGetItemV2Reply {
                id: 5,
                log_type: LogType::F32,
                group: name("pm"),
                name: name("vbat"),
            },
            &[
                0x5C, 0x02, 0x05, 0x00, 0x07, b'p', b'm', 0, b'v', b'b', b'a', b't', 0,
            ],
        );
        let item = Log::decode(
            down,
            Channel::C0,
            &[
                0x02, 0x05, 0x00, 0x07, b'p', b'm', 0, b'v', b'b', b'a', b't', 0,
            ],
        )
        .unwrap();
        let entry = item.toc_entry().unwrap();
        assert_eq!((entry.id, entry.ty), (5, LogType::F32));
        assert_eq!((entry.group.as_str(), entry.name.as_str()), ("pm", "vbat"));
        golden(down, Log::TocGetItemV2OutOfRange {}, &[0x5C, 0x02]);
        assert!(Log::TocGetItemV2OutOfRange {}.toc_entry().is_none());
        golden(
            down,
            Log::TocGetInfoV2Reply {
                count: 300,
                crc: 0xDEAD_BEEF,
                max_blocks: 16,
                max_ops: 128,
            },
            &[0x5C, 0x03, 0x2C, 0x01, 0xEF, 0xBE, 0xAD, 0xDE, 16, 128],
        );
    }

    #[test]
    fn golden_control() {
        let up = Direction::Uplink;
        golden(up, Log::DeleteBlock { block_id: 3 }, &[0x5D, 2, 3]);
        golden(
            up,
            Log::StartBlock {
                block_id: 3,
                period_ms: 100,
            },
            &[0x5D, 3, 3, 10],
        );
        golden(up, Log::StopBlock { block_id: 3 }, &[0x5D, 4, 3]);
        golden(up, Log::Reset {}, &[0x5D, 5]);
        // cflib: fetch | stored << 4, then the TOC id.
        golden(
            up,
            Log::CreateBlockV2 {
                block_id: 1,
                variables: vars(&[
                    LogVariable::toc(0x0010, LogType::F32),
                    LogVariable::Toc {
                        var_id: 0x0203,
                        fetch_type: LogType::Fp16,
                        storage_type: Some(LogType::F32),
                    },
                ]),
                trailing: ArrayVec::new(),
            },
            &[0x5D, 6, 1, 0x77, 0x10, 0x00, 0x78, 0x03, 0x02],
        );
        golden(
            up,
            Log::AppendBlockV2 {
                block_id: 1,
                variables: vars(&[LogVariable::Memory {
                    address: 0x2000_1234,
                    fetch_type: LogType::U16,
                    storage_type: LogType::U32,
                }]),
                trailing: ArrayVec::new(),
            },
            &[0x5D, 7, 1, 0x32, 0xFF, 0xFF, 0x34, 0x12, 0x00, 0x20],
        );
        golden(
            up,
            Log::StartBlockV2 {
                block_id: 1,
                period_ms: 1000,
            },
            &[0x5D, 8, 1, 0xE8, 0x03],
        );
        golden(
            Direction::Downlink,
            Log::ControlReply {
                command: 6,
                block_id: 1,
                result: Errno::Eexist,
            },
            &[0x5D, 6, 1, 17],
        );
        // RESET's reply echoes a don't-care block byte.
        assert_eq!(
            Log::decode(Direction::Downlink, Channel::C1, &[5, 0, 0]),
            Ok(Log::ControlReply {
                command: 5,
                block_id: 0,
                result: Errno::Ok
            })
        );
        // Unknown result codes survive.
        assert_eq!(
            Log::decode(Direction::Downlink, Channel::C1, &[6, 1, 99]),
            Ok(Log::ControlReply {
                command: 6,
                block_id: 1,
                result: Errno::Other(99)
            })
        );
    }

    #[test]
    fn golden_data() {
        // Firmware header 0x52 (link bits 0); block 1 at t = 0x030201 ms, f32 1.0 and u8 9.
        let bytes = [0x52, 1, 0x01, 0x02, 0x03, 0x00, 0x00, 0x80, 0x3F, 9];
        let m = Message::decode(Direction::Downlink, &bytes).unwrap();
        let Message::Log(Log::Data {
            block_id,
            timestamp_ms,
            values,
        }) = m
        else {
            panic!("{m:?}")
        };
        assert_eq!((block_id, timestamp_ms), (1, 0x030201));
        assert_eq!(
            decode_log_values(&[LogType::F32, LogType::U8], &values)
                .unwrap()
                .as_slice(),
            &[LogValue::F32(1.0), LogValue::U8(9)]
        );
    }

    #[test]
    fn errors() {
        let up = Direction::Uplink;
        let down = Direction::Downlink;
        assert!(matches!(
            Log::decode(up, Channel::C0, &[]),
            Err(DecodeError::Truncated { .. })
        ));
        assert!(matches!(
            Log::decode(up, Channel::C0, &[0x02, 1]),
            Err(DecodeError::Truncated { .. })
        ));
        assert!(matches!(
            Log::decode(up, Channel::C0, &[0x03, 0]),
            Err(DecodeError::TooLong { .. })
        ));
        // V1 TOC commands are gone from the firmware.
        assert_eq!(
            Log::decode(up, Channel::C0, &[0x00, 1]),
            Err(DecodeError::UnknownType {
                port: 5,
                what: "log toc command",
                value: 0
            })
        );
        assert!(matches!(
            Log::decode(down, Channel::C0, &[0x02, 0, 0, 9, b'a', 0, b'b', 0]),
            Err(DecodeError::UnknownType {
                what: "log type",
                value: 9,
                ..
            })
        ));
        // Missing NUL.
        assert!(matches!(
            Log::decode(down, Channel::C0, &[0x02, 0, 0, 1, b'a', 0, b'b']),
            Err(DecodeError::Truncated { .. })
        ));
        assert!(matches!(
            Log::decode(down, Channel::C0, &[0x02, 0, 0, 1, 0xFF, 0, b'b', 0]),
            Err(DecodeError::Invalid { .. })
        ));
        // V1 create/append are unknown commands.
        assert!(matches!(
            Log::decode(up, Channel::C1, &[0x00, 1]),
            Err(DecodeError::UnknownType { value: 0, .. })
        ));
        // A fragment shorter than one entry is kept (cflib sends one), not guessed at.
        let fragment = Log::decode(up, Channel::C1, &[6, 1, 0x77, 0x10]).unwrap();
        assert!(matches!(
            &fragment,
            Log::CreateBlockV2 { variables, trailing, .. }
                if variables.is_empty() && trailing.as_slice() == [0x77, 0x10]
        ));
        let mut w = Writer::new(30);
        fragment.encode_payload(&mut w).unwrap();
        assert_eq!(w.as_slice(), &[6, 1, 0x77, 0x10]);
        // A memory variable cut inside its address is truncated.
        assert!(matches!(
            Log::decode(up, Channel::C1, &[6, 1, 0x32, 0xFF, 0xFF, 0x34]),
            Err(DecodeError::Truncated { .. })
        ));
        // Bad fetch / storage nibbles.
        assert!(matches!(
            Log::decode(up, Channel::C1, &[6, 1, 0x09, 0, 0]),
            Err(DecodeError::UnknownType {
                what: "log fetch type",
                ..
            })
        ));
        assert!(matches!(
            Log::decode(up, Channel::C1, &[6, 1, 0x97, 0, 0]),
            Err(DecodeError::UnknownType {
                what: "log storage type",
                ..
            })
        ));
        // Memory variable without a storage type.
        assert!(matches!(
            Log::decode(up, Channel::C1, &[6, 1, 0x07, 0xFF, 0xFF, 0, 0, 0, 0]),
            Err(DecodeError::Invalid { .. })
        ));
        assert!(matches!(
            Log::decode(up, Channel::C1, &[4, 1, 0]),
            Err(DecodeError::TooLong { .. })
        ));
        assert!(matches!(
            Log::decode(down, Channel::C1, &[4, 1]),
            Err(DecodeError::Truncated { .. })
        ));
        assert!(matches!(
            Log::decode(down, Channel::C2, &[1, 0]),
            Err(DecodeError::Truncated { .. })
        ));
        assert!(matches!(
            Log::decode(down, Channel::C2, &[0; 31]),
            Err(DecodeError::TooLong { .. })
        ));
        assert_eq!(
            Log::decode(down, Channel::C3, &[]),
            Err(DecodeError::UnknownChannel {
                port: 5,
                channel: 3
            })
        );
    }

    #[test]
    fn encode_rejects() {
        let bad_period = Log::StartBlock {
            block_id: 1,
            period_ms: 15,
        };
        assert!(bad_period.to_raw().is_err());
        let too_long = Log::StartBlock {
            block_id: 1,
            period_ms: 2560,
        };
        assert!(too_long.to_raw().is_err());
        let reserved = Log::CreateBlockV2 {
            block_id: 1,
            variables: vars(&[LogVariable::toc(0xFFFF, LogType::U8)]),
            trailing: ArrayVec::new(),
        };
        assert!(reserved.to_raw().is_err());
        let ts = Log::Data {
            block_id: 1,
            timestamp_ms: 0x0100_0000,
            values: ArrayVec::new(),
        };
        assert!(ts.to_raw().is_err());
        // Nine memory variables do not fit in one packet.
        let mem = LogVariable::Memory {
            address: 0,
            fetch_type: LogType::U8,
            storage_type: LogType::U8,
        };
        let big = Log::CreateBlockV2 {
            block_id: 1,
            variables: vars(&[mem; 9]),
            trailing: ArrayVec::new(),
        };
        assert!(matches!(big.to_raw(), Err(EncodeError::TooLong { .. })));
    }

    #[test]
    fn period_helpers() {
        assert_eq!(
            Log::start_block(2, Duration::from_millis(100)),
            Ok(Log::StartBlock {
                block_id: 2,
                period_ms: 100
            })
        );
        assert!(Log::start_block(2, Duration::from_millis(105)).is_err());
        assert!(Log::start_block(2, Duration::from_millis(2560)).is_err());
        assert!(Log::start_block(2, Duration::from_micros(100_500)).is_err());
        assert!(Log::start_block(2, Duration::from_millis(2550)).is_ok());
        assert_eq!(
            Log::start_block_v2(2, Duration::from_millis(15)),
            Ok(Log::StartBlockV2 {
                block_id: 2,
                period_ms: 15
            })
        );
        assert!(Log::start_block_v2(2, Duration::from_micros(1500)).is_err());
        assert!(Log::start_block_v2(2, Duration::from_millis(65_536)).is_err());
    }

    #[cfg(feature = "serde")]
    #[test]
    fn serde_shapes() {
        let m = Message::Log(Log::CreateBlockV2 {
            block_id: 1,
            variables: vars(&[LogVariable::toc(3, LogType::F32)]),
            trailing: ArrayVec::new(),
        });
        let j = serde_json::to_string(&m).unwrap();
        assert_eq!(
            j,
            r#"{"service":"log","kind":"create_block_v2","block_id":1,"variables":[{"source":"toc","var_id":3,"fetch_type":"f32","storage_type":"f32"}]}"#
        );
        assert_eq!(serde_json::from_str::<Message>(&j).unwrap(), m);
        // CLI-style input: storage type omitted.
        let m: Message = serde_json::from_str(
            r#"{"service":"log","kind":"append_block_v2","block_id":2,"variables":[{"source":"toc","var_id":7,"fetch_type":"u8"},{"source":"memory","address":536870912,"fetch_type":"u8","storage_type":"u16"}]}"#,
        )
        .unwrap();
        assert_eq!(
            m.to_bytes().unwrap().as_slice(),
            &[0x5D, 7, 2, 0x01, 7, 0, 0x21, 0xFF, 0xFF, 0, 0, 0, 0x20]
        );
        let m: Message = serde_json::from_str(
            r#"{"service":"log","kind":"start_block","block_id":1,"period_ms":50}"#,
        )
        .unwrap();
        assert_eq!(m.to_bytes().unwrap().as_slice(), &[0x5D, 3, 1, 5]);
        let m = Message::Log(Log::Data {
            block_id: 1,
            timestamp_ms: 5,
            values: [1u8, 0xAB].into_iter().collect(),
        });
        let j = serde_json::to_string(&m).unwrap();
        assert_eq!(
            j,
            r#"{"service":"log","kind":"data","block_id":1,"timestamp_ms":5,"values":"01ab"}"#
        );
        assert_eq!(serde_json::from_str::<Message>(&j).unwrap(), m);
        let m = Message::Log(Log::ControlReply {
            command: 3,
            block_id: 1,
            result: Errno::Enoent,
        });
        let j = serde_json::to_string(&m).unwrap();
        assert!(j.contains(r#""result":"enoent""#), "{j}");
        assert_eq!(serde_json::from_str::<Message>(&j).unwrap(), m);
    }

    fn any_name(max: usize) -> impl Strategy<Value = TocName> {
        proptest::string::string_regex(&format!("[a-zA-Z0-9_]{{0,{max}}}"))
            .unwrap()
            .prop_map(|s| TocName::from(&s).unwrap())
    }

    fn any_variable() -> impl Strategy<Value = LogVariable> {
        prop_oneof![
            (
                0u16..0xFFFF,
                any_log_type(),
                proptest::option::of(any_log_type())
            )
                .prop_map(|(var_id, fetch_type, storage_type)| LogVariable::Toc {
                    var_id,
                    fetch_type,
                    storage_type
                }),
            (any::<u32>(), any_log_type(), any_log_type()).prop_map(
                |(address, fetch_type, storage_type)| LogVariable::Memory {
                    address,
                    fetch_type,
                    storage_type
                }
            ),
        ]
    }

    /// Variables that fit in one packet: at most 28 bytes of entries.
    fn any_variables() -> impl Strategy<Value = ArrayVec<LogVariable, MAX_BLOCK_VARIABLES>> {
        proptest::collection::vec(any_variable(), 0..=9).prop_map(|v| {
            let mut out = ArrayVec::new();
            let mut len = 0;
            for x in v {
                let n = if matches!(x, LogVariable::Memory { .. }) {
                    7
                } else {
                    3
                };
                if len + n <= 28 {
                    len += n;
                    out.push(x);
                }
            }
            out
        })
    }

    /// Every kind, with the direction it travels.
    fn any_log() -> impl Strategy<Value = (Direction, Log)> {
        let up = Direction::Uplink;
        let down = Direction::Downlink;
        prop_oneof![
            any::<u16>().prop_map(move |id| (up, Log::TocGetItemV2 { id })),
            (any::<u16>(), any_log_type(), any_name(12), any_name(12)).prop_map(
                move |(id, log_type, group, name)| (
                    down,
                    Log::TocGetItemV2Reply {
                        id,
                        log_type,
                        group,
                        name
                    }
                )
            ),
            Just((down, Log::TocGetItemV2OutOfRange {})),
            Just((up, Log::TocGetInfoV2 {})),
            (any::<u16>(), any::<u32>(), any::<u8>(), any::<u8>()).prop_map(
                move |(count, crc, max_blocks, max_ops)| (
                    down,
                    Log::TocGetInfoV2Reply {
                        count,
                        crc,
                        max_blocks,
                        max_ops
                    }
                )
            ),
            any::<u8>().prop_map(move |block_id| (up, Log::DeleteBlock { block_id })),
            (any::<u8>(), any::<u8>()).prop_map(move |(block_id, p)| (
                up,
                Log::StartBlock {
                    block_id,
                    period_ms: u16::from(p) * 10
                }
            )),
            any::<u8>().prop_map(move |block_id| (up, Log::StopBlock { block_id })),
            Just((up, Log::Reset {})),
            (any::<u8>(), any_variables()).prop_map(move |(block_id, variables)| (
                up,
                Log::CreateBlockV2 {
                    block_id,
                    variables,
                    trailing: ArrayVec::new(),
                }
            )),
            (any::<u8>(), any_variables()).prop_map(move |(block_id, variables)| (
                up,
                Log::AppendBlockV2 {
                    block_id,
                    variables,
                    trailing: ArrayVec::new(),
                }
            )),
            (any::<u8>(), any::<u16>()).prop_map(move |(block_id, period_ms)| (
                up,
                Log::StartBlockV2 {
                    block_id,
                    period_ms
                }
            )),
            (any::<u8>(), any::<u8>(), any::<u8>()).prop_map(move |(command, block_id, r)| (
                down,
                Log::ControlReply {
                    command,
                    block_id,
                    result: Errno::from_code(r)
                }
            )),
            (
                any::<u8>(),
                0u32..0x0100_0000,
                proptest::collection::vec(any::<u8>(), 0..=26)
            )
                .prop_map(move |(block_id, timestamp_ms, v)| (
                    down,
                    Log::Data {
                        block_id,
                        timestamp_ms,
                        values: v.into_iter().collect()
                    }
                )),
        ]
    }

    proptest! {
        #[test]
        fn round_trip((dir, m) in any_log()) {
            let raw = m.to_raw().unwrap();
            prop_assert_eq!(Log::decode(dir, raw.header.channel, &raw.payload), Ok(m.clone()));
            #[cfg(feature = "serde")]
            {
                let j = serde_json::to_string(&Message::Log(m.clone())).unwrap();
                prop_assert_eq!(serde_json::from_str::<Message>(&j).unwrap(), Message::Log(m));
            }
        }

        #[test]
        fn never_panics(up in any::<bool>(), ch in 0u8..4,
                        bytes in proptest::collection::vec(any::<u8>(), 0..40)) {
            let dir = if up { Direction::Uplink } else { Direction::Downlink };
            let ch = Channel::new(ch).unwrap();
            if let Ok(m) = Log::decode(dir, ch, &bytes) {
                // Whatever decodes re-encodes to the same bytes.
                let raw = m.to_raw().unwrap();
                prop_assert_eq!(raw.payload.as_slice(), bytes.as_slice());
            }
        }
    }
}
