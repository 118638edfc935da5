//! Console service (port 0): the Crazyflie's `printf` output.
//!
//! | ch | direction | payload |
//! |---|---|---|
//! | 0 | down | 0–30 bytes of text |
//!
//! The firmware flushes its console buffer when it is full or at a newline, so one packet may
//! hold part of a line, several lines, or half of a multi-byte UTF-8 character. Text is therefore
//! kept as bytes; joining packets into lines is the caller's job.

use crate::error::{DecodeError, EncodeError};
use crate::header::{Channel, Direction, Port, MAX_PAYLOAD};
use crate::message::Service;
use crate::wire::Writer;
use arrayvec::ArrayVec;

/// A console packet.
#[derive(Debug, Clone, PartialEq, Eq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(tag = "kind", rename_all = "snake_case"))]
pub enum Console {
    /// Channel 0: a chunk of console output, not necessarily a whole line or valid UTF-8.
    Text {
        #[cfg_attr(feature = "serde", serde(with = "crate::serde_util::text_bytes"))]
        text: ArrayVec<u8, MAX_PAYLOAD>,
    },
}

impl Console {
    /// A text packet, if `text` fits in one packet (30 bytes).
    pub fn text(text: &[u8]) -> Result<Console, EncodeError> {
        let mut t = ArrayVec::new();
        t.try_extend_from_slice(text)
            .map_err(|_| EncodeError::TooLong {
                what: "console text",
                len: text.len(),
                max: MAX_PAYLOAD,
            })?;
        Ok(Console::Text { text: t })
    }

    /// The text bytes.
    pub fn as_bytes(&self) -> &[u8] {
        match self {
            Console::Text { text } => text,
        }
    }
}

impl Service for Console {
    const PORT: Port = Port::CONSOLE;

    fn decode(_dir: Direction, channel: Channel, payload: &[u8]) -> Result<Self, DecodeError> {
        if channel != Channel::C0 {
            return Err(DecodeError::UnknownChannel {
                port: Self::PORT.get(),
                channel: channel.get(),
            });
        }
        let mut text = ArrayVec::new();
        text.try_extend_from_slice(payload)
            .map_err(|_| DecodeError::TooLong {
                what: "console text",
                len: payload.len(),
                max: MAX_PAYLOAD,
            })?;
        Ok(Console::Text { text })
    }

    fn channel(&self) -> Channel {
        Channel::C0
    }

    fn encode_payload(&self, w: &mut Writer) -> Result<(), EncodeError> {
        match self {
            Console::Text { text } => w.bytes(text),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::message::Message;
    use proptest::prelude::*;

    #[test]
    fn golden() {
        // Header 0x00: port 0, channel 0, firmware link bits.
        let m = Message::decode(Direction::Downlink, b"\x00SYS: Crazyflie 2.1\n").unwrap();
        assert_eq!(
            m,
            Message::Console(Console::text(b"SYS: Crazyflie 2.1\n").unwrap())
        );
        assert_eq!(
            m.to_bytes().unwrap().as_slice(),
            b"\x0CSYS: Crazyflie 2.1\n".as_slice()
        );
        // Empty and partial (cut mid-UTF-8) packets are valid.
        assert_eq!(
            Console::decode(Direction::Downlink, Channel::C0, &[]),
            Ok(Console::Text {
                text: ArrayVec::new()
            })
        );
        assert!(Console::decode(Direction::Downlink, Channel::C0, &[0xC3]).is_ok());
    }

    #[test]
    fn errors() {
        assert!(matches!(
            Console::decode(Direction::Downlink, Channel::C0, &[b'a'; 31]),
            Err(DecodeError::TooLong { .. })
        ));
        assert_eq!(
            Console::decode(Direction::Downlink, Channel::C1, b"x"),
            Err(DecodeError::UnknownChannel {
                port: 0,
                channel: 1
            })
        );
        assert!(Console::text(&[b'a'; 31]).is_err());
    }

    #[cfg(feature = "serde")]
    #[test]
    fn serde_shape() {
        let m = Message::Console(Console::text(b"hi\n").unwrap());
        let j = serde_json::to_string(&m).unwrap();
        assert_eq!(j, r#"{"service":"console","kind":"text","text":"hi\n"}"#);
        assert_eq!(serde_json::from_str::<Message>(&j).unwrap(), m);
    }

    proptest! {
        #[test]
        fn round_trip(bytes in proptest::collection::vec(any::<u8>(), 0..=30)) {
            let m = Console::decode(Direction::Downlink, Channel::C0, &bytes).unwrap();
            let raw = m.to_raw().unwrap();
            prop_assert_eq!(raw.payload.as_slice(), bytes.as_slice());
            prop_assert_eq!(Console::decode(Direction::Downlink, Channel::C0, &raw.payload), Ok(m));
        }

        #[test]
        fn never_panics(ch in 0u8..4, bytes in proptest::collection::vec(any::<u8>(), 0..40)) {
            let ch = Channel::new(ch).unwrap();
            let _ = Console::decode(Direction::Downlink, ch, &bytes);
            let _ = Console::decode(Direction::Uplink, ch, &bytes);
        }
    }
}
