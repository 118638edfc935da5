//! Every CRTP packet as one typed value, and the dispatch from port to service.

use crate::error::{DecodeError, EncodeError};
use crate::header::{Channel, Direction, Header, Port, RawPacket, MAX_PACKET, MAX_PAYLOAD};
use crate::wire::Writer;
use crate::{
    commander, console, generic, hlc, link, localization, log, mem, param, platform, supervisor,
    thesis,
};

/// One CRTP service's messages: the layouts of one port.
pub trait Service: Sized {
    /// The port this service lives on.
    const PORT: Port;

    /// Decode the payload of a packet that arrived on `channel`, travelling `dir`.
    ///
    /// Returns [`DecodeError::UnknownChannel`] for a channel the service does not use, so that
    /// [`Message::decode`] can keep the packet as [`Message::Raw`].
    fn decode(dir: Direction, channel: Channel, payload: &[u8]) -> Result<Self, DecodeError>;

    /// The channel this message travels on.
    fn channel(&self) -> Channel;

    /// Write the payload (everything after the header byte).
    fn encode_payload(&self, w: &mut Writer) -> Result<(), EncodeError>;

    /// Header plus payload, with cflib's link bits.
    fn to_raw(&self) -> Result<RawPacket, EncodeError> {
        let mut w = Writer::new(payload_limit(Self::PORT, self.channel()));
        self.encode_payload(&mut w)?;
        let mut payload = arrayvec::ArrayVec::new();
        payload
            .try_extend_from_slice(w.as_slice())
            .map_err(|_| EncodeError::TooLong {
                what: "payload",
                len: w.len(),
                max: MAX_PACKET - 1,
            })?;
        Ok(RawPacket {
            header: Header::new(Self::PORT, self.channel()),
            payload,
        })
    }
}

/// Null packets (port 15 channel 3) may carry one byte more than CRTP data: they are radio
/// frames for the nRF51, not CRTP.
fn payload_limit(port: Port, channel: Channel) -> usize {
    if port == Port::LINK && channel == Channel::C3 {
        MAX_PACKET - 1
    } else {
        MAX_PAYLOAD
    }
}

/// Any CRTP packet, decoded.
#[derive(Debug, Clone, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(tag = "service", rename_all = "snake_case"))]
pub enum Message {
    /// Port 0.
    Console(console::Console),
    /// Port 2.
    Param(param::Param),
    /// Port 3: legacy roll/pitch/yaw-rate/thrust.
    Commander(commander::Commander),
    /// Port 4.
    Mem(mem::Mem),
    /// Port 5.
    Log(log::Log),
    /// Port 6.
    Localization(localization::Localization),
    /// Port 7.
    GenericSetpoint(generic::GenericSetpoint),
    /// Port 8.
    HighLevel(hlc::HighLevel),
    /// Port 9.
    Supervisor(supervisor::Supervisor),
    /// Port 10 (thesis).
    Controller(thesis::Controller),
    /// Port 11 (thesis).
    Computation(thesis::Computation),
    /// Port 12 (thesis).
    ThesisCommander(thesis::ThesisCommander),
    /// Port 13.
    Platform(platform::Platform),
    /// Port 15, including null packets and their out-of-band link commands.
    Link(link::Link),
    /// A packet on a port or channel this codec does not interpret.
    Raw(Raw),
}

/// A packet kept as bytes: unknown port or channel.
#[derive(Debug, Clone, PartialEq, Eq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct Raw {
    pub port: Port,
    pub channel: Channel,
    #[cfg_attr(feature = "serde", serde(with = "crate::serde_util::hex_bytes"))]
    pub payload: arrayvec::ArrayVec<u8, { MAX_PACKET - 1 }>,
}

impl Message {
    /// Decode one radio frame (header byte first).
    pub fn decode(dir: Direction, bytes: &[u8]) -> Result<Message, DecodeError> {
        let (&first, payload) = bytes.split_first().ok_or(DecodeError::Empty)?;
        let header = Header::from_byte(first);
        let max = payload_limit(header.port, header.channel);
        if payload.len() > max {
            return Err(DecodeError::TooLong {
                what: "payload",
                len: payload.len(),
                max,
            });
        }
        let ch = header.channel;
        let decoded = match header.port.get() {
            0 => console::Console::decode(dir, ch, payload).map(Message::Console),
            2 => param::Param::decode(dir, ch, payload).map(Message::Param),
            3 => commander::Commander::decode(dir, ch, payload).map(Message::Commander),
            4 => mem::Mem::decode(dir, ch, payload).map(Message::Mem),
            5 => log::Log::decode(dir, ch, payload).map(Message::Log),
            6 => localization::Localization::decode(dir, ch, payload).map(Message::Localization),
            7 => generic::GenericSetpoint::decode(dir, ch, payload).map(Message::GenericSetpoint),
            8 => hlc::HighLevel::decode(dir, ch, payload).map(Message::HighLevel),
            9 => supervisor::Supervisor::decode(dir, ch, payload).map(Message::Supervisor),
            10 => thesis::Controller::decode(dir, ch, payload).map(Message::Controller),
            11 => thesis::Computation::decode(dir, ch, payload).map(Message::Computation),
            12 => thesis::ThesisCommander::decode(dir, ch, payload).map(Message::ThesisCommander),
            13 => platform::Platform::decode(dir, ch, payload).map(Message::Platform),
            15 => link::Link::decode(dir, ch, payload).map(Message::Link),
            _ => Err(DecodeError::UnknownChannel {
                port: header.port.get(),
                channel: ch.get(),
            }),
        };
        match decoded {
            Err(DecodeError::UnknownChannel { .. }) => {
                let mut raw = arrayvec::ArrayVec::new();
                raw.try_extend_from_slice(payload)
                    .map_err(|_| DecodeError::TooLong {
                        what: "payload",
                        len: payload.len(),
                        max,
                    })?;
                Ok(Message::Raw(Raw {
                    port: header.port,
                    channel: ch,
                    payload: raw,
                }))
            }
            other => other,
        }
    }

    /// The port and channel this message travels on.
    pub fn port_channel(&self) -> (Port, Channel) {
        match self {
            Message::Console(m) => (console::Console::PORT, m.channel()),
            Message::Param(m) => (param::Param::PORT, m.channel()),
            Message::Commander(m) => (commander::Commander::PORT, m.channel()),
            Message::Mem(m) => (mem::Mem::PORT, m.channel()),
            Message::Log(m) => (log::Log::PORT, m.channel()),
            Message::Localization(m) => (localization::Localization::PORT, m.channel()),
            Message::GenericSetpoint(m) => (generic::GenericSetpoint::PORT, m.channel()),
            Message::HighLevel(m) => (hlc::HighLevel::PORT, m.channel()),
            Message::Supervisor(m) => (supervisor::Supervisor::PORT, m.channel()),
            Message::Controller(m) => (thesis::Controller::PORT, m.channel()),
            Message::Computation(m) => (thesis::Computation::PORT, m.channel()),
            Message::ThesisCommander(m) => (thesis::ThesisCommander::PORT, m.channel()),
            Message::Platform(m) => (platform::Platform::PORT, m.channel()),
            Message::Link(m) => (link::Link::PORT, m.channel()),
            Message::Raw(r) => (r.port, r.channel),
        }
    }

    /// Encode to header plus payload. The header carries cflib's link bits (`0b11`).
    pub fn encode(&self) -> Result<RawPacket, EncodeError> {
        match self {
            Message::Console(m) => m.to_raw(),
            Message::Param(m) => m.to_raw(),
            Message::Commander(m) => m.to_raw(),
            Message::Mem(m) => m.to_raw(),
            Message::Log(m) => m.to_raw(),
            Message::Localization(m) => m.to_raw(),
            Message::GenericSetpoint(m) => m.to_raw(),
            Message::HighLevel(m) => m.to_raw(),
            Message::Supervisor(m) => m.to_raw(),
            Message::Controller(m) => m.to_raw(),
            Message::Computation(m) => m.to_raw(),
            Message::ThesisCommander(m) => m.to_raw(),
            Message::Platform(m) => m.to_raw(),
            Message::Link(m) => m.to_raw(),
            Message::Raw(r) => {
                let max = payload_limit(r.port, r.channel);
                if r.payload.len() > max {
                    return Err(EncodeError::TooLong {
                        what: "payload",
                        len: r.payload.len(),
                        max,
                    });
                }
                Ok(RawPacket {
                    header: Header::new(r.port, r.channel),
                    payload: r.payload.clone(),
                })
            }
        }
    }

    /// Encode straight to the bytes on the air.
    pub fn to_bytes(&self) -> Result<arrayvec::ArrayVec<u8, MAX_PACKET>, EncodeError> {
        Ok(self.encode()?.to_bytes())
    }
}
