//! The CRTP header byte, ports, channels, and the raw packet.

use crate::error::DecodeError;
use arrayvec::ArrayVec;

/// Largest CRTP payload, after the header byte (`CRTP_MAX_DATA_SIZE`).
pub const MAX_PAYLOAD: usize = 30;
/// Largest radio frame the codec produces or accepts: header plus payload. Null packets carrying
/// out-of-band link commands may use one more byte (ESB allows 32).
pub const MAX_PACKET: usize = 32;

/// Which way a packet travels. Several services use one layout for requests and another for
/// replies on the same channel, so decoding needs to know.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(rename_all = "snake_case"))]
pub enum Direction {
    /// Ground station to Crazyflie.
    Uplink,
    /// Crazyflie to ground station (in an ack payload).
    Downlink,
}

/// A CRTP port, 0–15.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(try_from = "u8", into = "u8"))]
pub struct Port(u8);

impl Port {
    pub const CONSOLE: Port = Port(0);
    pub const PARAM: Port = Port(2);
    pub const COMMANDER: Port = Port(3);
    pub const MEM: Port = Port(4);
    pub const LOG: Port = Port(5);
    pub const LOCALIZATION: Port = Port(6);
    pub const GENERIC_SETPOINT: Port = Port(7);
    pub const HIGH_LEVEL: Port = Port(8);
    pub const SUPERVISOR: Port = Port(9);
    /// Thesis: controller update (docs/protocol.md).
    pub const CONTROLLER: Port = Port(10);
    /// Thesis: distributed computation (docs/protocol.md).
    pub const COMPUTATION: Port = Port(11);
    /// Thesis: position data and position setpoints (docs/protocol.md).
    pub const THESIS_COMMANDER: Port = Port(12);
    pub const PLATFORM: Port = Port(13);
    pub const LINK: Port = Port(15);

    /// A port number, if it is 0–15.
    pub const fn new(n: u8) -> Option<Port> {
        if n <= 15 {
            Some(Port(n))
        } else {
            None
        }
    }

    pub const fn get(self) -> u8 {
        self.0
    }

    /// The service's conventional name, or `None` for an unallocated port.
    pub const fn name(self) -> Option<&'static str> {
        Some(match self.0 {
            0 => "console",
            2 => "param",
            3 => "commander",
            4 => "mem",
            5 => "log",
            6 => "localization",
            7 => "generic_setpoint",
            8 => "high_level",
            9 => "supervisor",
            10 => "controller",
            11 => "computation",
            12 => "thesis_commander",
            13 => "platform",
            15 => "link",
            _ => return None,
        })
    }
}

impl TryFrom<u8> for Port {
    type Error = &'static str;
    fn try_from(n: u8) -> Result<Self, Self::Error> {
        Port::new(n).ok_or("port must be 0-15")
    }
}

impl From<Port> for u8 {
    fn from(p: Port) -> u8 {
        p.0
    }
}

/// A CRTP channel, 0–3.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(try_from = "u8", into = "u8"))]
pub struct Channel(u8);

impl Channel {
    pub const C0: Channel = Channel(0);
    pub const C1: Channel = Channel(1);
    pub const C2: Channel = Channel(2);
    pub const C3: Channel = Channel(3);

    /// A channel number, if it is 0–3.
    pub const fn new(n: u8) -> Option<Channel> {
        if n <= 3 {
            Some(Channel(n))
        } else {
            None
        }
    }

    pub const fn get(self) -> u8 {
        self.0
    }
}

impl TryFrom<u8> for Channel {
    type Error = &'static str;
    fn try_from(n: u8) -> Result<Self, Self::Error> {
        Channel::new(n).ok_or("channel must be 0-3")
    }
}

impl From<Channel> for u8 {
    fn from(c: Channel) -> u8 {
        c.0
    }
}

/// The header byte: port in bits 7–4, link bits 3–2 (Safelink sequence bits over the radio),
/// channel in bits 1–0.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Header {
    pub port: Port,
    pub channel: Channel,
    /// Bits 3–2. cflib and crazyflie_cpp always set `0b11`; firmware sends `0b00`; Safelink
    /// overwrites them. They carry no CRTP meaning.
    pub link_bits: u8,
}

impl Header {
    /// The link bits cflib puts in every header it builds (`3 << 2`).
    pub const CFLIB_LINK_BITS: u8 = 0b11;

    /// A header with cflib's link bits, so encoded bytes match cflib's byte for byte.
    pub const fn new(port: Port, channel: Channel) -> Header {
        Header {
            port,
            channel,
            link_bits: Self::CFLIB_LINK_BITS,
        }
    }

    /// Every byte is a valid header; this never fails.
    pub const fn from_byte(b: u8) -> Header {
        Header {
            port: Port(b >> 4),
            channel: Channel(b & 0x03),
            link_bits: (b >> 2) & 0x03,
        }
    }

    pub const fn to_byte(self) -> u8 {
        (self.port.0 << 4) | ((self.link_bits & 0x03) << 2) | self.channel.0
    }

    /// A null packet: port 15 channel 3, whatever the link bits (`b & 0xF3 == 0xF3`).
    pub const fn is_null(self) -> bool {
        self.port.0 == 15 && self.channel.0 == 3
    }
}

/// One packet as bytes: a header and up to [`MAX_PAYLOAD`] payload bytes (31 for a null packet
/// carrying a link command).
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct RawPacket {
    pub header: Header,
    pub payload: ArrayVec<u8, { MAX_PACKET - 1 }>,
}

impl RawPacket {
    /// Split radio bytes into header and payload, checking only the size limits.
    pub fn parse(bytes: &[u8]) -> Result<RawPacket, DecodeError> {
        let (&first, rest) = bytes.split_first().ok_or(DecodeError::Empty)?;
        let header = Header::from_byte(first);
        let max = if header.is_null() {
            MAX_PACKET - 1
        } else {
            MAX_PAYLOAD
        };
        if rest.len() > max {
            return Err(DecodeError::TooLong {
                what: "payload",
                len: rest.len(),
                max,
            });
        }
        let mut payload = ArrayVec::new();
        // Cannot fail: the length was checked against the capacity above.
        payload
            .try_extend_from_slice(rest)
            .map_err(|_| DecodeError::TooLong {
                what: "payload",
                len: rest.len(),
                max,
            })?;
        Ok(RawPacket { header, payload })
    }

    /// The bytes on the air: header byte, then payload.
    pub fn to_bytes(&self) -> ArrayVec<u8, MAX_PACKET> {
        let mut out = ArrayVec::new();
        out.push(self.header.to_byte());
        // Cannot overflow: payload capacity is MAX_PACKET - 1.
        let _ = out.try_extend_from_slice(&self.payload);
        out
    }

    /// Total length on the air.
    pub fn len(&self) -> usize {
        1 + self.payload.len()
    }

    /// Never true: a packet always has its header byte.
    pub fn is_empty(&self) -> bool {
        false
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn header_bits() {
        let h = Header::from_byte(0x2D);
        assert_eq!(h.port, Port::PARAM);
        assert_eq!(h.channel, Channel::C1);
        assert_eq!(h.link_bits, 0b11);
        assert_eq!(h.to_byte(), 0x2D);
        assert_eq!(Header::new(Port::COMMANDER, Channel::C0).to_byte(), 0x3C);
    }

    #[test]
    fn null_headers() {
        for b in [0xFF, 0xF3, 0xF7, 0xFB] {
            assert!(Header::from_byte(b).is_null(), "{b:#x}");
        }
        assert!(!Header::from_byte(0xF0).is_null());
    }

    #[test]
    fn parse_limits() {
        assert_eq!(RawPacket::parse(&[]), Err(DecodeError::Empty));
        assert!(RawPacket::parse(&[0x30; 31]).is_ok());
        assert!(matches!(
            RawPacket::parse(&[0x30; 32]),
            Err(DecodeError::TooLong { len: 31, .. })
        ));
        // A null packet may carry 31 bytes of link command.
        assert!(RawPacket::parse(&[0xFF; 32]).is_ok());
        assert!(RawPacket::parse(&[0xFF; 33]).is_err());
    }
}
