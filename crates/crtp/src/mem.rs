//! Memory service (port 4): enumerate, read and write the Crazyflie's memories (reference §10).
//!
//! | ch | direction | layout |
//! |---|---|---|
//! | 0 | up / down | GET_NBR `[0x01]` → `[0x01, count u8]`; GET_INFO `[0x02, mem_id]` → `[0x02, mem_id, type u8, size u32, serial 8–12 bytes]` |
//! | 1 | up / down | READ `[mem_id, addr u32, len u8 ≤ 24]` → `[mem_id, addr u32, status, data]` |
//! | 2 | up / down | WRITE `[mem_id, addr u32, data ≤ 25]` → `[mem_id, addr u32, status]` |
//!
//! Large transfers are split by the caller into chunks from low to high addresses: some memory
//! handlers act when the last chunk arrives. WRITE accepts 25 data bytes because the firmware
//! does (5 + 25 = 30); cflib never sends more than 24.

use crate::error::{DecodeError, EncodeError};
use crate::header::{Channel, Direction, Port};
use crate::message::Service;
use crate::value::Errno;
use crate::wire::{Reader, Writer};
use arrayvec::ArrayVec;

/// Most bytes one READ may ask for (and one reply carries).
pub const MAX_READ: usize = 24;
/// Most data bytes one WRITE carries.
pub const MAX_WRITE: usize = 25;
/// Most serial bytes a GET_INFO reply carries.
pub const MAX_SERIAL: usize = 12;
/// The firmware zero-pads serials to at least this many bytes.
pub const MIN_SERIAL: usize = 8;

const CMD_GET_NBR: u8 = 0x01;
const CMD_GET_INFO: u8 = 0x02;

/// A memory's type (reference §10). Unknown codes are kept as [`MemType::Other`]; in JSON a
/// named type is a snake_case string, any other code a number.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(rename_all = "snake_case"))]
pub enum MemType {
    /// 0x00: I2C EEPROM (radio settings).
    Eeprom,
    /// 0x01: a deck's 1-wire memory.
    OneWire,
    /// 0x10: LED ring, 12 LEDs.
    Led12,
    /// 0x11: Loco positioning.
    Loco,
    /// 0x12: high-level commander trajectories.
    Trajectory,
    /// 0x13: Loco positioning, version 2.
    Loco2,
    /// 0x14: Lighthouse.
    Lighthouse,
    /// 0x15: memory tester.
    Tester,
    /// 0x16: micro-SD card deck.
    Usd,
    /// 0x17: LED timings.
    LedMem,
    /// 0x18: app memory.
    App,
    /// 0x19: deck memory.
    DeckMem,
    /// 0x20: deck controller firmware upgrade.
    DeckCtrlDfu,
    /// 0x21: deck controller.
    DeckCtrl,
    /// Any other code, kept as sent.
    #[cfg_attr(feature = "serde", serde(untagged))]
    Other(u8),
}

impl MemType {
    pub const fn from_code(code: u8) -> MemType {
        match code {
            0x00 => MemType::Eeprom,
            0x01 => MemType::OneWire,
            0x10 => MemType::Led12,
            0x11 => MemType::Loco,
            0x12 => MemType::Trajectory,
            0x13 => MemType::Loco2,
            0x14 => MemType::Lighthouse,
            0x15 => MemType::Tester,
            0x16 => MemType::Usd,
            0x17 => MemType::LedMem,
            0x18 => MemType::App,
            0x19 => MemType::DeckMem,
            0x20 => MemType::DeckCtrlDfu,
            0x21 => MemType::DeckCtrl,
            n => MemType::Other(n),
        }
    }

    pub const fn code(self) -> u8 {
        match self {
            MemType::Eeprom => 0x00,
            MemType::OneWire => 0x01,
            MemType::Led12 => 0x10,
            MemType::Loco => 0x11,
            MemType::Trajectory => 0x12,
            MemType::Loco2 => 0x13,
            MemType::Lighthouse => 0x14,
            MemType::Tester => 0x15,
            MemType::Usd => 0x16,
            MemType::LedMem => 0x17,
            MemType::App => 0x18,
            MemType::DeckMem => 0x19,
            MemType::DeckCtrlDfu => 0x20,
            MemType::DeckCtrl => 0x21,
            MemType::Other(n) => n,
        }
    }
}

impl From<u8> for MemType {
    fn from(code: u8) -> MemType {
        MemType::from_code(code)
    }
}

/// A memory service packet.
#[derive(Debug, Clone, PartialEq, Eq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(tag = "kind", rename_all = "snake_case"))]
pub enum Mem {
    /// Ch 0 up: how many memories are there?
    GetNbr {},
    /// Ch 0 down. Memory ids are `0..count`.
    GetNbrReply { count: u8 },
    /// Ch 0 up: describe memory `mem_id`.
    GetInfo { mem_id: u8 },
    /// Ch 0 down. `serial` is 8–12 bytes (1-wire deck id, or zero padding).
    GetInfoReply {
        mem_id: u8,
        mem_type: MemType,
        size_bytes: u32,
        #[cfg_attr(feature = "serde", serde(with = "crate::serde_util::hex_bytes"))]
        serial: ArrayVec<u8, MAX_SERIAL>,
    },
    /// Ch 1 up: read `len` (≤ 24) bytes at `address`.
    Read { mem_id: u8, address: u32, len: u8 },
    /// Ch 1 down: `status` ok with the data, or `eio` and no data.
    ReadReply {
        mem_id: u8,
        address: u32,
        status: Errno,
        #[cfg_attr(feature = "serde", serde(with = "crate::serde_util::hex_bytes"))]
        data: ArrayVec<u8, MAX_READ>,
    },
    /// Ch 2 up: write `data` at `address`.
    Write {
        mem_id: u8,
        address: u32,
        #[cfg_attr(feature = "serde", serde(with = "crate::serde_util::hex_bytes"))]
        data: ArrayVec<u8, MAX_WRITE>,
    },
    /// Ch 2 down.
    WriteReply {
        mem_id: u8,
        address: u32,
        status: Errno,
    },
}

fn bytes_into<const N: usize>(
    src: &[u8],
    what: &'static str,
) -> Result<ArrayVec<u8, N>, DecodeError> {
    let mut out = ArrayVec::new();
    out.try_extend_from_slice(src)
        .map_err(|_| DecodeError::TooLong {
            what,
            len: src.len(),
            max: N,
        })?;
    Ok(out)
}

impl Mem {
    /// A WRITE of up to 25 bytes.
    pub fn write(mem_id: u8, address: u32, data: &[u8]) -> Result<Mem, EncodeError> {
        let mut d = ArrayVec::new();
        d.try_extend_from_slice(data)
            .map_err(|_| EncodeError::TooLong {
                what: "mem write data",
                len: data.len(),
                max: MAX_WRITE,
            })?;
        Ok(Mem::Write {
            mem_id,
            address,
            data: d,
        })
    }

    fn decode_info(dir: Direction, payload: &[u8]) -> Result<Mem, DecodeError> {
        let mut r = Reader::new(payload);
        let cmd = r.u8("mem info command")?;
        let m = match (dir, cmd) {
            (Direction::Uplink, CMD_GET_NBR) => Mem::GetNbr {},
            (Direction::Downlink, CMD_GET_NBR) => Mem::GetNbrReply {
                count: r.u8("mem count")?,
            },
            (Direction::Uplink, CMD_GET_INFO) => Mem::GetInfo {
                mem_id: r.u8("mem id")?,
            },
            (Direction::Downlink, CMD_GET_INFO) => {
                let mem_id = r.u8("mem id")?;
                let mem_type = MemType::from_code(r.u8("mem type")?);
                let size_bytes = r.u32("mem size")?;
                let serial = r.rest();
                if serial.len() < MIN_SERIAL {
                    return Err(DecodeError::Truncated {
                        what: "mem serial",
                        needed: payload.len() - serial.len() + MIN_SERIAL,
                        got: payload.len(),
                    });
                }
                Mem::GetInfoReply {
                    mem_id,
                    mem_type,
                    size_bytes,
                    serial: bytes_into(serial, "mem serial")?,
                }
            }
            (_, other) => {
                return Err(DecodeError::UnknownType {
                    port: Self::PORT.get(),
                    what: "mem info command",
                    value: other,
                })
            }
        };
        r.finish("mem info packet")?;
        Ok(m)
    }
}

impl Service for Mem {
    const PORT: Port = Port::MEM;

    fn decode(dir: Direction, channel: Channel, payload: &[u8]) -> Result<Self, DecodeError> {
        match channel.get() {
            0 => Mem::decode_info(dir, payload),
            1 => {
                let mut r = Reader::new(payload);
                let mem_id = r.u8("mem id")?;
                let address = r.u32("mem address")?;
                let m = match dir {
                    Direction::Uplink => {
                        let len = r.u8("mem read length")?;
                        if usize::from(len) > MAX_READ {
                            return Err(DecodeError::Invalid {
                                field: "mem read length",
                                reason: "at most 24 bytes",
                            });
                        }
                        Mem::Read {
                            mem_id,
                            address,
                            len,
                        }
                    }
                    Direction::Downlink => Mem::ReadReply {
                        mem_id,
                        address,
                        status: Errno::from_code(r.u8("mem status")?),
                        data: bytes_into(r.rest(), "mem read data")?,
                    },
                };
                r.finish("mem read packet")?;
                Ok(m)
            }
            2 => {
                let mut r = Reader::new(payload);
                let mem_id = r.u8("mem id")?;
                let address = r.u32("mem address")?;
                let m = match dir {
                    Direction::Uplink => Mem::Write {
                        mem_id,
                        address,
                        data: bytes_into(r.rest(), "mem write data")?,
                    },
                    Direction::Downlink => Mem::WriteReply {
                        mem_id,
                        address,
                        status: Errno::from_code(r.u8("mem status")?),
                    },
                };
                r.finish("mem write packet")?;
                Ok(m)
            }
            _ => Err(DecodeError::UnknownChannel {
                port: Self::PORT.get(),
                channel: channel.get(),
            }),
        }
    }

    fn channel(&self) -> Channel {
        match self {
            Mem::GetNbr {}
            | Mem::GetNbrReply { .. }
            | Mem::GetInfo { .. }
            | Mem::GetInfoReply { .. } => Channel::C0,
            Mem::Read { .. } | Mem::ReadReply { .. } => Channel::C1,
            Mem::Write { .. } | Mem::WriteReply { .. } => Channel::C2,
        }
    }

    fn encode_payload(&self, w: &mut Writer) -> Result<(), EncodeError> {
        match self {
            Mem::GetNbr {} => w.u8(CMD_GET_NBR),
            Mem::GetNbrReply { count } => w.bytes(&[CMD_GET_NBR, *count]),
            Mem::GetInfo { mem_id } => w.bytes(&[CMD_GET_INFO, *mem_id]),
            Mem::GetInfoReply {
                mem_id,
                mem_type,
                size_bytes,
                serial,
            } => {
                if serial.len() < MIN_SERIAL {
                    return Err(EncodeError::Invalid {
                        field: "serial",
                        reason: "at least 8 bytes (zero-padded)",
                    });
                }
                w.bytes(&[CMD_GET_INFO, *mem_id, mem_type.code()])?;
                w.u32(*size_bytes)?;
                w.bytes(serial)
            }
            Mem::Read {
                mem_id,
                address,
                len,
            } => {
                if usize::from(*len) > MAX_READ {
                    return Err(EncodeError::Invalid {
                        field: "len",
                        reason: "at most 24 bytes",
                    });
                }
                w.u8(*mem_id)?;
                w.u32(*address)?;
                w.u8(*len)
            }
            Mem::ReadReply {
                mem_id,
                address,
                status,
                data,
            } => {
                w.u8(*mem_id)?;
                w.u32(*address)?;
                w.u8(status.code())?;
                w.bytes(data)
            }
            Mem::Write {
                mem_id,
                address,
                data,
            } => {
                w.u8(*mem_id)?;
                w.u32(*address)?;
                w.bytes(data)
            }
            Mem::WriteReply {
                mem_id,
                address,
                status,
            } => {
                w.u8(*mem_id)?;
                w.u32(*address)?;
                w.u8(status.code())
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::message::Message;
    use proptest::prelude::*;

    const UP: Direction = Direction::Uplink;
    const DOWN: Direction = Direction::Downlink;

    fn golden(dir: Direction, m: Mem, bytes: &[u8]) {
        let raw = m.to_raw().unwrap();
        assert_eq!(raw.to_bytes().as_slice(), bytes, "{m:?}");
        assert_eq!(
            Message::decode(dir, bytes).unwrap(),
            Message::Mem(m.clone()),
            "{bytes:02x?}"
        );
    }

    #[test]
    fn golden_vectors() {
        golden(UP, Mem::GetNbr {}, &[0x4C, 0x01]);
        golden(DOWN, Mem::GetNbrReply { count: 3 }, &[0x4C, 0x01, 3]);
        golden(UP, Mem::GetInfo { mem_id: 2 }, &[0x4C, 0x02, 2]);
        golden(
            DOWN,
            Mem::GetInfoReply {
                mem_id: 2,
                mem_type: MemType::Trajectory,
                size_bytes: 4096,
                serial: [0u8; 8].into_iter().collect(),
            },
            &[
                0x4C, 0x02, 2, 0x12, 0x00, 0x10, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0,
            ],
        );
        golden(
            UP,
            Mem::Read {
                mem_id: 1,
                address: 0x0000_0100,
                len: 24,
            },
            &[0x4D, 1, 0x00, 0x01, 0x00, 0x00, 24],
        );
        golden(
            DOWN,
            Mem::ReadReply {
                mem_id: 1,
                address: 0x100,
                status: Errno::Ok,
                data: [0xAA, 0xBB].into_iter().collect(),
            },
            &[0x4D, 1, 0x00, 0x01, 0x00, 0x00, 0, 0xAA, 0xBB],
        );
        golden(
            DOWN,
            Mem::ReadReply {
                mem_id: 1,
                address: 0x100,
                status: Errno::Eio,
                data: ArrayVec::new(),
            },
            &[0x4D, 1, 0x00, 0x01, 0x00, 0x00, 5],
        );
        golden(
            UP,
            Mem::write(3, 0x10, &[1, 2, 3]).unwrap(),
            &[0x4E, 3, 0x10, 0, 0, 0, 1, 2, 3],
        );
        golden(
            DOWN,
            Mem::WriteReply {
                mem_id: 3,
                address: 0x10,
                status: Errno::Ok,
            },
            &[0x4E, 3, 0x10, 0, 0, 0, 0],
        );
    }

    #[test]
    fn mem_types() {
        for c in 0..=255u8 {
            assert_eq!(MemType::from_code(c).code(), c);
        }
        assert_eq!(MemType::from_code(0x14), MemType::Lighthouse);
        assert_eq!(MemType::from_code(0x42), MemType::Other(0x42));
    }

    #[test]
    fn errors() {
        assert!(matches!(
            Mem::decode(UP, Channel::C0, &[]),
            Err(DecodeError::Truncated { .. })
        ));
        assert!(matches!(
            Mem::decode(UP, Channel::C0, &[0x03]),
            Err(DecodeError::UnknownType { value: 3, .. })
        ));
        assert!(matches!(
            Mem::decode(UP, Channel::C0, &[0x01, 0]),
            Err(DecodeError::TooLong { .. })
        ));
        // Serial shorter than 8 bytes.
        assert!(matches!(
            Mem::decode(DOWN, Channel::C0, &[2, 0, 0, 0, 0, 0, 0, 1, 2, 3]),
            Err(DecodeError::Truncated { .. })
        ));
        assert!(matches!(
            Mem::decode(
                DOWN,
                Channel::C0,
                &[2, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0]
            ),
            Err(DecodeError::TooLong { .. })
        ));
        assert!(matches!(
            Mem::decode(UP, Channel::C1, &[1, 0, 0, 0, 0, 25]),
            Err(DecodeError::Invalid { .. })
        ));
        assert!(matches!(
            Mem::decode(UP, Channel::C1, &[1, 0, 0, 0]),
            Err(DecodeError::Truncated { .. })
        ));
        assert!(matches!(
            Mem::decode(DOWN, Channel::C2, &[1, 0, 0, 0, 0, 0, 0]),
            Err(DecodeError::TooLong { .. })
        ));
        assert!(matches!(
            Mem::decode(DOWN, Channel::C1, &[0; 31]),
            Err(DecodeError::TooLong { .. })
        ));
        assert_eq!(
            Mem::decode(UP, Channel::C3, &[]),
            Err(DecodeError::UnknownChannel {
                port: 4,
                channel: 3
            })
        );
        assert!(Mem::write(1, 0, &[0; 26]).is_err());
        assert!(Mem::Read {
            mem_id: 1,
            address: 0,
            len: 25
        }
        .to_raw()
        .is_err());
    }

    #[cfg(feature = "serde")]
    #[test]
    fn serde_shapes() {
        let m = Message::Mem(Mem::GetInfoReply {
            mem_id: 0,
            mem_type: MemType::Other(0x42),
            size_bytes: 16,
            serial: [1u8; 8].into_iter().collect(),
        });
        let j = serde_json::to_string(&m).unwrap();
        assert_eq!(
            j,
            r#"{"service":"mem","kind":"get_info_reply","mem_id":0,"mem_type":66,"size_bytes":16,"serial":"0101010101010101"}"#
        );
        assert_eq!(serde_json::from_str::<Message>(&j).unwrap(), m);
        let m: Message = serde_json::from_str(
            r#"{"service":"mem","kind":"write","mem_id":1,"address":4096,"data":"0102"}"#,
        )
        .unwrap();
        assert_eq!(
            m.to_bytes().unwrap().as_slice(),
            &[0x4E, 1, 0, 0x10, 0, 0, 1, 2]
        );
        assert_eq!(
            serde_json::to_string(&MemType::DeckCtrlDfu).unwrap(),
            "\"deck_ctrl_dfu\""
        );
    }

    fn bytes(max: usize) -> impl Strategy<Value = Vec<u8>> {
        proptest::collection::vec(any::<u8>(), 0..=max)
    }

    fn any_mem() -> impl Strategy<Value = (Direction, Mem)> {
        prop_oneof![
            Just((UP, Mem::GetNbr {})),
            any::<u8>().prop_map(|count| (DOWN, Mem::GetNbrReply { count })),
            any::<u8>().prop_map(|mem_id| (UP, Mem::GetInfo { mem_id })),
            (
                any::<u8>(),
                any::<u8>(),
                any::<u32>(),
                proptest::collection::vec(any::<u8>(), 8..=12)
            )
                .prop_map(|(mem_id, t, size_bytes, s)| (
                    DOWN,
                    Mem::GetInfoReply {
                        mem_id,
                        mem_type: MemType::from_code(t),
                        size_bytes,
                        serial: s.into_iter().collect()
                    }
                )),
            (any::<u8>(), any::<u32>(), 0u8..=24).prop_map(|(mem_id, address, len)| (
                UP,
                Mem::Read {
                    mem_id,
                    address,
                    len
                }
            )),
            (any::<u8>(), any::<u32>(), any::<u8>(), bytes(24)).prop_map(
                |(mem_id, address, s, d)| (
                    DOWN,
                    Mem::ReadReply {
                        mem_id,
                        address,
                        status: Errno::from_code(s),
                        data: d.into_iter().collect()
                    }
                )
            ),
            (any::<u8>(), any::<u32>(), bytes(25)).prop_map(|(mem_id, address, d)| (
                UP,
                Mem::Write {
                    mem_id,
                    address,
                    data: d.into_iter().collect()
                }
            )),
            (any::<u8>(), any::<u32>(), any::<u8>()).prop_map(|(mem_id, address, s)| (
                DOWN,
                Mem::WriteReply {
                    mem_id,
                    address,
                    status: Errno::from_code(s)
                }
            )),
        ]
    }

    proptest! {
        #[test]
        fn round_trip((dir, m) in any_mem()) {
            let raw = m.to_raw().unwrap();
            prop_assert_eq!(Mem::decode(dir, raw.header.channel, &raw.payload), Ok(m.clone()));
            #[cfg(feature = "serde")]
            {
                let j = serde_json::to_string(&Message::Mem(m.clone())).unwrap();
                prop_assert_eq!(serde_json::from_str::<Message>(&j).unwrap(), Message::Mem(m));
            }
        }

        #[test]
        fn never_panics(up in any::<bool>(), ch in 0u8..4, b in bytes(40)) {
            let dir = if up { Direction::Uplink } else { Direction::Downlink };
            let ch = Channel::new(ch).unwrap();
            if let Ok(m) = Mem::decode(dir, ch, &b) {
                let raw = m.to_raw().unwrap();
                prop_assert_eq!(raw.payload.as_slice(), b.as_slice());
            }
        }
    }
}
