//! STUB: port module `generic` (to be written).

use crate::error::{DecodeError, EncodeError};
use crate::header::{Channel, Direction, Port};
use crate::message::Service;
use crate::wire::Writer;

#[derive(Debug, Clone, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(tag = "kind", rename_all = "snake_case"))]
pub enum GenericSetpoint {
    Placeholder {},
}

impl Service for GenericSetpoint {
    const PORT: Port = Port::GENERIC_SETPOINT;
    fn decode(_dir: Direction, channel: Channel, _payload: &[u8]) -> Result<Self, DecodeError> {
        Err(DecodeError::UnknownChannel {
            port: Self::PORT.get(),
            channel: channel.get(),
        })
    }
    fn channel(&self) -> Channel {
        Channel::C0
    }
    fn encode_payload(&self, _w: &mut Writer) -> Result<(), EncodeError> {
        Ok(())
    }
}
