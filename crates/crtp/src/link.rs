//! Link service (port 15) and the out-of-band commands carried by null packets (reference §4).
//!
//! | ch | direction | layout |
//! |---|---|---|
//! | 0 | up / down | echo: any bytes, sent back unchanged (ping) |
//! | 1 | up / down | source: any bytes up → 30-byte reply, `"Bitcraze Crazyflie"` NUL-padded |
//! | 2 | up | sink: any bytes, dropped (bandwidth tests) |
//! | 3 | up / down | null packet: empty = poll / empty ack; else an out-of-band command for the nRF51 |
//!
//! Null packet payloads (≤ 31 bytes, one more than CRTP data):
//!
//! | payload | direction | meaning |
//! |---|---|---|
//! | (empty) | both | poll / empty ack |
//! | `05 en` (exactly) | both | Safelink enable (1) / disable (0); echoed |
//! | `03 cmd val` (exactly) | up | radio: cmd 1 channel, 2 data rate, 3 power |
//! | `8p data…` | up | P2P packet on P2P port p |
//! | `FE FF` / `FE FF addr[6]` | both | bootloader reset-init / its reply with the device address |
//! | `FE F0 arg` | both | reset (arg 0 → bootloader, else firmware) |
//! | `FE 01`…`FE 06` | both | all off, sys off, sys on, get VBAT, LED on, LED off |
//! | `FE 04 vbat f32` | down | VBAT reply |
//! | `01 rssi [02 vbat_mV u32]` | down | RSSI ack (nRF builds with RSSI ack packets) |
//!
//! Anything else on a null packet is kept as [`Link::NullOther`], not rejected: these bytes are
//! a side channel between host and nRF51 that this codec only partly knows, and a sniffer must
//! not fail on them. Typed variants need the exact lengths above; other lengths are `NullOther`
//! too, so every decoded packet re-encodes to the same bytes.

use crate::error::{DecodeError, EncodeError};
use crate::header::{Channel, Direction, Port, MAX_PACKET, MAX_PAYLOAD};
use crate::message::Service;
use crate::wire::{Reader, Writer};
use arrayvec::ArrayVec;

/// What the source channel replies, NUL-padded to 30 bytes.
pub const SOURCE_TEXT: &[u8] = b"Bitcraze Crazyflie";

const OOB_RSSI: u8 = 0x01;
const OOB_RSSI_VBAT: u8 = 0x02;
const OOB_RADIO: u8 = 0x03;
const OOB_SAFELINK: u8 = 0x05;
const OOB_P2P: u8 = 0x80;
const OOB_BOOTLOADER: u8 = 0xFE;

const RADIO_CHANNEL: u8 = 0x01;
const RADIO_DATA_RATE: u8 = 0x02;
const RADIO_POWER: u8 = 0x03;

const BL_RESET_INIT: u8 = 0xFF;
const BL_RESET: u8 = 0xF0;
const BL_ALL_OFF: u8 = 0x01;
const BL_SYS_OFF: u8 = 0x02;
const BL_SYS_ON: u8 = 0x03;
const BL_GET_VBAT: u8 = 0x04;
const BL_LED_ON: u8 = 0x05;
const BL_LED_OFF: u8 = 0x06;

/// Bytes of CRTP data on channels 0–2.
pub type LinkData = ArrayVec<u8, MAX_PAYLOAD>;

/// A link service packet or null packet.
#[derive(Debug, Clone, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(tag = "kind", rename_all = "snake_case"))]
pub enum Link {
    /// Ch 0, both ways: echoed unchanged.
    Echo {
        #[cfg_attr(feature = "serde", serde(with = "crate::serde_util::hex_bytes"))]
        data: LinkData,
    },
    /// Ch 1 up: any bytes; the Crazyflie answers with [`Link::SourceReply`].
    SourceRequest {
        #[cfg_attr(feature = "serde", serde(with = "crate::serde_util::hex_bytes"))]
        data: LinkData,
    },
    /// Ch 1 down: 30 bytes, [`SOURCE_TEXT`] NUL-padded on current firmware.
    SourceReply {
        #[cfg_attr(feature = "serde", serde(with = "crate::serde_util::hex_bytes"))]
        data: LinkData,
    },
    /// Ch 2: dropped by the Crazyflie.
    Sink {
        #[cfg_attr(feature = "serde", serde(with = "crate::serde_util::hex_bytes"))]
        data: LinkData,
    },
    /// Ch 3, empty: the host's poll (`0xFF` alone) or an empty ack.
    Null {},
    /// `05 en`: enable or disable Safelink; the nRF51 echoes it.
    Safelink { enable: bool },
    /// `03 01 ch`: set the radio channel.
    SetRadioChannel { channel: u8 },
    /// `03 02 rate`: set the data rate (0 = 250K, 1 = 1M, 2 = 2M).
    SetRadioDataRate { data_rate: u8 },
    /// `03 03 power`: set the radio power level.
    SetRadioPower { power: u8 },
    /// `8p data…`: a peer-to-peer packet on P2P port `p2p_port` (0–15).
    P2p {
        p2p_port: u8,
        #[cfg_attr(feature = "serde", serde(with = "crate::serde_util::hex_bytes"))]
        data: LinkData,
    },
    /// `FE FF`: reset-init (first step of entering the bootloader).
    BootloaderResetInit {},
    /// `FE FF addr[6]`: the reset-init reply with the device's address bytes as sent.
    BootloaderResetInitReply { address: [u8; 6] },
    /// `FE F0 arg`: reset; `arg` 0 boots the bootloader, anything else the firmware.
    BootloaderReset { arg: u8 },
    /// `FE 01`: power everything off.
    AllOff {},
    /// `FE 02`: power the STM32 off.
    SysOff {},
    /// `FE 03`: power the STM32 on.
    SysOn {},
    /// `FE 04`: ask the nRF51 for the battery voltage.
    GetVbat {},
    /// `FE 04 f32`: battery voltage reply (any float: it is a measurement).
    GetVbatReply { vbat_v: f32 },
    /// `FE 05`.
    LedOn {},
    /// `FE 06`.
    LedOff {},
    /// `01 rssi [02 vbat_mV]` (down): an empty ack carrying the uplink RSSI, as negative dBm
    /// (the wire byte is its magnitude), and optionally the battery voltage.
    RssiAck {
        rssi_dbm: i16,
        #[cfg_attr(feature = "serde", serde(default))]
        vbat_mv: Option<u32>,
    },
    /// Any other null packet payload, kept as sent.
    NullOther {
        #[cfg_attr(feature = "serde", serde(with = "crate::serde_util::hex_bytes"))]
        bytes: ArrayVec<u8, { MAX_PACKET - 1 }>,
    },
}

fn data(payload: &[u8]) -> Result<LinkData, DecodeError> {
    let mut out = ArrayVec::new();
    out.try_extend_from_slice(payload)
        .map_err(|_| DecodeError::TooLong {
            what: "link payload",
            len: payload.len(),
            max: MAX_PAYLOAD,
        })?;
    Ok(out)
}

impl Link {
    /// A ping: an echo request with `data`.
    pub fn echo(bytes: &[u8]) -> Result<Link, EncodeError> {
        let mut d = ArrayVec::new();
        d.try_extend_from_slice(bytes)
            .map_err(|_| EncodeError::TooLong {
                what: "echo data",
                len: bytes.len(),
                max: MAX_PAYLOAD,
            })?;
        Ok(Link::Echo { data: d })
    }

    /// The source reply's text, up to the first NUL.
    pub fn source_text(&self) -> Option<&[u8]> {
        match self {
            Link::SourceReply { data } => {
                let end = data.iter().position(|&b| b == 0).unwrap_or(data.len());
                data.get(..end)
            }
            _ => None,
        }
    }

    /// The source reply current firmware sends.
    pub fn firmware_source_reply() -> Link {
        let mut data: LinkData = SOURCE_TEXT.iter().copied().collect();
        while data.try_push(0).is_ok() {}
        Link::SourceReply { data }
    }

    /// Whether this is a null packet (port 15 channel 3), which is never CRTP data.
    pub fn is_null(&self) -> bool {
        self.channel() == Channel::C3
    }

    fn decode_null(dir: Direction, payload: &[u8]) -> Result<Link, DecodeError> {
        let typed = match (dir, payload) {
            (_, []) => Some(Link::Null {}),
            (_, &[OOB_SAFELINK, en @ (0 | 1)]) => Some(Link::Safelink { enable: en == 1 }),
            (Direction::Uplink, &[OOB_RADIO, RADIO_CHANNEL, channel]) => {
                Some(Link::SetRadioChannel { channel })
            }
            (Direction::Uplink, &[OOB_RADIO, RADIO_DATA_RATE, data_rate]) => {
                Some(Link::SetRadioDataRate { data_rate })
            }
            (Direction::Uplink, &[OOB_RADIO, RADIO_POWER, power]) => {
                Some(Link::SetRadioPower { power })
            }
            (Direction::Uplink, [first, rest @ ..]) if first & 0xF0 == OOB_P2P => {
                // At most 30 bytes follow the first of 31, so this cannot fail.
                data(rest).ok().map(|data| Link::P2p {
                    p2p_port: first & 0x0F,
                    data,
                })
            }
            (_, &[OOB_BOOTLOADER, BL_RESET_INIT]) => Some(Link::BootloaderResetInit {}),
            (_, &[OOB_BOOTLOADER, BL_RESET_INIT, a, b, c, d, e, f]) => {
                Some(Link::BootloaderResetInitReply {
                    address: [a, b, c, d, e, f],
                })
            }
            (_, &[OOB_BOOTLOADER, BL_RESET, arg]) => Some(Link::BootloaderReset { arg }),
            (_, &[OOB_BOOTLOADER, BL_ALL_OFF]) => Some(Link::AllOff {}),
            (_, &[OOB_BOOTLOADER, BL_SYS_OFF]) => Some(Link::SysOff {}),
            (_, &[OOB_BOOTLOADER, BL_SYS_ON]) => Some(Link::SysOn {}),
            (_, &[OOB_BOOTLOADER, BL_GET_VBAT]) => Some(Link::GetVbat {}),
            (_, &[OOB_BOOTLOADER, BL_GET_VBAT, a, b, c, d]) => Some(Link::GetVbatReply {
                vbat_v: f32::from_le_bytes([a, b, c, d]),
            }),
            (_, &[OOB_BOOTLOADER, BL_LED_ON]) => Some(Link::LedOn {}),
            (_, &[OOB_BOOTLOADER, BL_LED_OFF]) => Some(Link::LedOff {}),
            (Direction::Downlink, &[OOB_RSSI, rssi]) => Some(Link::RssiAck {
                rssi_dbm: -i16::from(rssi),
                vbat_mv: None,
            }),
            (Direction::Downlink, &[OOB_RSSI, rssi, OOB_RSSI_VBAT, ..]) if payload.len() == 7 => {
                let mut r = Reader::new(payload.get(3..).unwrap_or_default());
                Some(Link::RssiAck {
                    rssi_dbm: -i16::from(rssi),
                    vbat_mv: Some(r.u32("vbat")?),
                })
            }
            _ => None,
        };
        match typed {
            Some(m) => Ok(m),
            None => {
                let mut bytes = ArrayVec::new();
                bytes
                    .try_extend_from_slice(payload)
                    .map_err(|_| DecodeError::TooLong {
                        what: "null packet payload",
                        len: payload.len(),
                        max: MAX_PACKET - 1,
                    })?;
                Ok(Link::NullOther { bytes })
            }
        }
    }
}

impl Service for Link {
    const PORT: Port = Port::LINK;

    fn decode(dir: Direction, channel: Channel, payload: &[u8]) -> Result<Self, DecodeError> {
        if channel == Channel::C3 {
            return Link::decode_null(dir, payload);
        }
        let d = data(payload)?;
        Ok(match (channel.get(), dir) {
            (0, _) => Link::Echo { data: d },
            (1, Direction::Uplink) => Link::SourceRequest { data: d },
            (1, Direction::Downlink) => Link::SourceReply { data: d },
            // Channel 2 (the only one left): the sink.
            _ => Link::Sink { data: d },
        })
    }

    fn channel(&self) -> Channel {
        match self {
            Link::Echo { .. } => Channel::C0,
            Link::SourceRequest { .. } | Link::SourceReply { .. } => Channel::C1,
            Link::Sink { .. } => Channel::C2,
            _ => Channel::C3,
        }
    }

    fn encode_payload(&self, w: &mut Writer) -> Result<(), EncodeError> {
        match self {
            Link::Echo { data }
            | Link::SourceRequest { data }
            | Link::SourceReply { data }
            | Link::Sink { data } => w.bytes(data),
            Link::Null {} => Ok(()),
            Link::Safelink { enable } => w.bytes(&[OOB_SAFELINK, u8::from(*enable)]),
            Link::SetRadioChannel { channel } => w.bytes(&[OOB_RADIO, RADIO_CHANNEL, *channel]),
            Link::SetRadioDataRate { data_rate } => {
                w.bytes(&[OOB_RADIO, RADIO_DATA_RATE, *data_rate])
            }
            Link::SetRadioPower { power } => w.bytes(&[OOB_RADIO, RADIO_POWER, *power]),
            Link::P2p { p2p_port, data } => {
                if *p2p_port > 15 {
                    return Err(EncodeError::Invalid {
                        field: "p2p_port",
                        reason: "P2P ports are 0-15",
                    });
                }
                w.u8(OOB_P2P | p2p_port)?;
                w.bytes(data)
            }
            Link::BootloaderResetInit {} => w.bytes(&[OOB_BOOTLOADER, BL_RESET_INIT]),
            Link::BootloaderResetInitReply { address } => {
                w.bytes(&[OOB_BOOTLOADER, BL_RESET_INIT])?;
                w.bytes(address)
            }
            Link::BootloaderReset { arg } => w.bytes(&[OOB_BOOTLOADER, BL_RESET, *arg]),
            Link::AllOff {} => w.bytes(&[OOB_BOOTLOADER, BL_ALL_OFF]),
            Link::SysOff {} => w.bytes(&[OOB_BOOTLOADER, BL_SYS_OFF]),
            Link::SysOn {} => w.bytes(&[OOB_BOOTLOADER, BL_SYS_ON]),
            Link::GetVbat {} => w.bytes(&[OOB_BOOTLOADER, BL_GET_VBAT]),
            Link::GetVbatReply { vbat_v } => {
                w.bytes(&[OOB_BOOTLOADER, BL_GET_VBAT])?;
                w.f32(*vbat_v)
            }
            Link::LedOn {} => w.bytes(&[OOB_BOOTLOADER, BL_LED_ON]),
            Link::LedOff {} => w.bytes(&[OOB_BOOTLOADER, BL_LED_OFF]),
            Link::RssiAck { rssi_dbm, vbat_mv } => {
                let mag =
                    u8::try_from(-i32::from(*rssi_dbm)).map_err(|_| EncodeError::Invalid {
                        field: "rssi_dbm",
                        reason: "must be -255..=0",
                    })?;
                w.bytes(&[OOB_RSSI, mag])?;
                match vbat_mv {
                    Some(v) => {
                        w.u8(OOB_RSSI_VBAT)?;
                        w.u32(*v)
                    }
                    None => Ok(()),
                }
            }
            Link::NullOther { bytes } => w.bytes(bytes),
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

    fn golden(dir: Direction, m: Link, bytes: &[u8]) {
        let raw = m.to_raw().unwrap();
        assert_eq!(raw.to_bytes().as_slice(), bytes, "{m:?}");
        assert_eq!(
            Message::decode(dir, bytes).unwrap(),
            Message::Link(m.clone()),
            "{bytes:02x?}"
        );
    }

    #[test]
    fn golden_channels() {
        golden(UP, Link::echo(&[1, 2, 3]).unwrap(), &[0xFC, 1, 2, 3]);
        golden(DOWN, Link::echo(&[]).unwrap(), &[0xFC]);
        golden(
            UP,
            Link::SourceRequest {
                data: [0u8].into_iter().collect(),
            },
            &[0xFD, 0],
        );
        let reply = Link::firmware_source_reply();
        let mut bytes = vec![0xFD];
        bytes.extend_from_slice(b"Bitcraze Crazyflie");
        bytes.resize(31, 0);
        golden(DOWN, reply.clone(), &bytes);
        assert_eq!(reply.source_text(), Some(SOURCE_TEXT));
        golden(
            UP,
            Link::Sink {
                data: [9u8; 30].into_iter().collect(),
            },
            &[&[0xFE][..], &[9; 30]].concat(),
        );
    }

    #[test]
    fn golden_null() {
        golden(UP, Link::Null {}, &[0xFF]);
        // Empty ack from the Crazyflie: a bare null header with firmware link bits.
        assert_eq!(
            Message::decode(DOWN, &[0xF3]).unwrap(),
            Message::Link(Link::Null {})
        );
        golden(UP, Link::Safelink { enable: true }, &[0xFF, 0x05, 0x01]);
        golden(DOWN, Link::Safelink { enable: true }, &[0xFF, 0x05, 0x01]);
        golden(UP, Link::Safelink { enable: false }, &[0xFF, 0x05, 0x00]);
        golden(UP, Link::SetRadioChannel { channel: 80 }, &[0xFF, 3, 1, 80]);
        golden(
            UP,
            Link::SetRadioDataRate { data_rate: 2 },
            &[0xFF, 3, 2, 2],
        );
        golden(UP, Link::SetRadioPower { power: 3 }, &[0xFF, 3, 3, 3]);
        golden(
            UP,
            Link::P2p {
                p2p_port: 5,
                data: [0xAA, 0xBB].into_iter().collect(),
            },
            &[0xFF, 0x85, 0xAA, 0xBB],
        );
        golden(UP, Link::BootloaderResetInit {}, &[0xFF, 0xFE, 0xFF]);
        golden(
            DOWN,
            Link::BootloaderResetInitReply {
                address: [1, 2, 3, 4, 5, 6],
            },
            &[0xFF, 0xFE, 0xFF, 1, 2, 3, 4, 5, 6],
        );
        golden(UP, Link::BootloaderReset { arg: 0 }, &[0xFF, 0xFE, 0xF0, 0]);
        golden(UP, Link::BootloaderReset { arg: 1 }, &[0xFF, 0xFE, 0xF0, 1]);
        golden(UP, Link::AllOff {}, &[0xFF, 0xFE, 0x01]);
        golden(UP, Link::SysOff {}, &[0xFF, 0xFE, 0x02]);
        golden(UP, Link::SysOn {}, &[0xFF, 0xFE, 0x03]);
        golden(UP, Link::GetVbat {}, &[0xFF, 0xFE, 0x04]);
        golden(
            DOWN,
            Link::GetVbatReply { vbat_v: 4.0 },
            &[0xFF, 0xFE, 0x04, 0x00, 0x00, 0x80, 0x40],
        );
        golden(UP, Link::LedOn {}, &[0xFF, 0xFE, 0x05]);
        golden(UP, Link::LedOff {}, &[0xFF, 0xFE, 0x06]);
        golden(
            DOWN,
            Link::RssiAck {
                rssi_dbm: -60,
                vbat_mv: None,
            },
            &[0xFF, 0x01, 60],
        );
        golden(
            DOWN,
            Link::RssiAck {
                rssi_dbm: -42,
                vbat_mv: Some(3900),
            },
            &[0xFF, 0x01, 42, 0x02, 0x3C, 0x0F, 0x00, 0x00],
        );
        // The nRF's RSSI ack comes with a firmware null header (0xF3 / 0xF7).
        assert_eq!(
            Message::decode(DOWN, &[0xF7, 0x01, 60]).unwrap(),
            Message::Link(Link::RssiAck {
                rssi_dbm: -60,
                vbat_mv: None
            })
        );
        // The scan probe "FF FF FF" and other unknown payloads are kept.
        golden(
            UP,
            Link::NullOther {
                bytes: [0xFF, 0xFF].into_iter().collect(),
            },
            &[0xFF, 0xFF, 0xFF],
        );
        // Wrong lengths are not the typed command.
        golden(
            UP,
            Link::NullOther {
                bytes: [0x05, 0x01, 0x00].into_iter().collect(),
            },
            &[0xFF, 0x05, 0x01, 0x00],
        );
        golden(
            UP,
            Link::NullOther {
                bytes: [0x05, 0x02].into_iter().collect(),
            },
            &[0xFF, 0x05, 0x02],
        );
        // RSSI only travels down; P2P only up.
        golden(
            UP,
            Link::NullOther {
                bytes: [0x01, 60].into_iter().collect(),
            },
            &[0xFF, 0x01, 60],
        );
        golden(
            DOWN,
            Link::NullOther {
                bytes: [0x85, 1].into_iter().collect(),
            },
            &[0xFF, 0x85, 1],
        );
        // A null packet may carry 31 bytes.
        let big = [&[0xFF, 0x8F][..], &[7; 30]].concat();
        golden(
            UP,
            Link::P2p {
                p2p_port: 15,
                data: [7u8; 30].into_iter().collect(),
            },
            &big,
        );
    }

    #[test]
    fn errors() {
        assert!(matches!(
            Link::decode(UP, Channel::C0, &[0; 31]),
            Err(DecodeError::TooLong { .. })
        ));
        assert!(matches!(
            Link::decode(UP, Channel::C3, &[0; 32]),
            Err(DecodeError::TooLong { .. })
        ));
        assert!(Link::decode(UP, Channel::C3, &[0; 31]).is_ok());
        assert!(Link::RssiAck {
            rssi_dbm: 1,
            vbat_mv: None
        }
        .to_raw()
        .is_err());
        assert!(Link::P2p {
            p2p_port: 16,
            data: ArrayVec::new()
        }
        .to_raw()
        .is_err());
        assert!(Link::echo(&[0; 31]).is_err());
        // A NaN battery voltage is a measurement, not an error.
        let mut b = vec![0xFE, 0x04];
        b.extend_from_slice(&f32::NAN.to_le_bytes());
        assert!(matches!(
            Link::decode(DOWN, Channel::C3, &b),
            Ok(Link::GetVbatReply { .. })
        ));
    }

    #[cfg(feature = "serde")]
    #[test]
    fn serde_shapes() {
        let m = Message::Link(Link::Safelink { enable: true });
        let j = serde_json::to_string(&m).unwrap();
        assert_eq!(j, r#"{"service":"link","kind":"safelink","enable":true}"#);
        assert_eq!(serde_json::from_str::<Message>(&j).unwrap(), m);
        let m: Message = serde_json::from_str(r#"{"service":"link","kind":"null"}"#).unwrap();
        assert_eq!(m.to_bytes().unwrap().as_slice(), &[0xFF]);
        let m: Message =
            serde_json::from_str(r#"{"service":"link","kind":"echo","data":"0102"}"#).unwrap();
        assert_eq!(m.to_bytes().unwrap().as_slice(), &[0xFC, 1, 2]);
        let m = Message::Link(Link::RssiAck {
            rssi_dbm: -50,
            vbat_mv: None,
        });
        let j = serde_json::to_string(&m).unwrap();
        assert_eq!(
            j,
            r#"{"service":"link","kind":"rssi_ack","rssi_dbm":-50,"vbat_mv":null}"#
        );
        assert_eq!(serde_json::from_str::<Message>(&j).unwrap(), m);
    }

    fn bytes(max: usize) -> impl Strategy<Value = LinkData> {
        proptest::collection::vec(any::<u8>(), 0..=max).prop_map(|v| v.into_iter().collect())
    }

    fn any_link() -> impl Strategy<Value = (Direction, Link)> {
        let dir = prop_oneof![Just(UP), Just(DOWN)];
        prop_oneof![
            (dir.clone(), bytes(30)).prop_map(|(d, data)| (d, Link::Echo { data })),
            bytes(30).prop_map(|data| (UP, Link::SourceRequest { data })),
            bytes(30).prop_map(|data| (DOWN, Link::SourceReply { data })),
            bytes(30).prop_map(|data| (UP, Link::Sink { data })),
            dir.clone().prop_map(|d| (d, Link::Null {})),
            (dir.clone(), any::<bool>()).prop_map(|(d, enable)| (d, Link::Safelink { enable })),
            any::<u8>().prop_map(|channel| (UP, Link::SetRadioChannel { channel })),
            any::<u8>().prop_map(|data_rate| (UP, Link::SetRadioDataRate { data_rate })),
            any::<u8>().prop_map(|power| (UP, Link::SetRadioPower { power })),
            (0u8..16, bytes(30)).prop_map(|(p2p_port, data)| (UP, Link::P2p { p2p_port, data })),
            dir.clone().prop_map(|d| (d, Link::BootloaderResetInit {})),
            any::<[u8; 6]>().prop_map(|address| (DOWN, Link::BootloaderResetInitReply { address })),
            any::<u8>().prop_map(|arg| (UP, Link::BootloaderReset { arg })),
            dir.clone().prop_map(|d| (d, Link::AllOff {})),
            dir.clone().prop_map(|d| (d, Link::SysOff {})),
            dir.clone().prop_map(|d| (d, Link::SysOn {})),
            dir.clone().prop_map(|d| (d, Link::GetVbat {})),
            any::<f32>()
                .prop_filter("finite", |v| v.is_finite())
                .prop_map(|vbat_v| (DOWN, Link::GetVbatReply { vbat_v })),
            dir.clone().prop_map(|d| (d, Link::LedOn {})),
            dir.clone().prop_map(|d| (d, Link::LedOff {})),
            (any::<u8>(), proptest::option::of(any::<u32>())).prop_map(|(r, vbat_mv)| (
                DOWN,
                Link::RssiAck {
                    rssi_dbm: -i16::from(r),
                    vbat_mv
                }
            )),
            // Unknown commands: a first byte no typed variant uses.
            (
                dir,
                any::<u8>().prop_filter("unknown", |b| {
                    ![0x01, 0x03, 0x05, 0xFE].contains(b) && b & 0xF0 != 0x80
                }),
                proptest::collection::vec(any::<u8>(), 0..=30)
            )
                .prop_map(|(d, first, rest)| {
                    let mut bytes = ArrayVec::new();
                    bytes.push(first);
                    bytes.extend(rest);
                    (d, Link::NullOther { bytes })
                }),
        ]
    }

    proptest! {
        #[test]
        fn round_trip((dir, m) in any_link()) {
            let raw = m.to_raw().unwrap();
            prop_assert_eq!(Link::decode(dir, raw.header.channel, &raw.payload), Ok(m.clone()));
            #[cfg(feature = "serde")]
            {
                let j = serde_json::to_string(&Message::Link(m.clone())).unwrap();
                prop_assert_eq!(serde_json::from_str::<Message>(&j).unwrap(), Message::Link(m));
            }
        }

        #[test]
        fn never_panics(up in any::<bool>(), ch in 0u8..4,
                        b in proptest::collection::vec(any::<u8>(), 0..40)) {
            let dir = if up { Direction::Uplink } else { Direction::Downlink };
            let ch = Channel::new(ch).unwrap();
            if let Ok(m) = Link::decode(dir, ch, &b) {
                let raw = m.to_raw().unwrap();
                prop_assert_eq!(raw.payload.as_slice(), b.as_slice());
            }
        }
    }
}
