//! Typed errors for decoding and encoding.

/// Why a byte sequence is not a valid packet of the kind its header claims.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum DecodeError {
    /// No bytes at all: not even a header.
    #[error("empty packet: no header byte")]
    Empty,
    /// Fewer bytes than the layout needs.
    #[error("truncated {what}: needs {needed} bytes, got {got}")]
    Truncated {
        what: &'static str,
        needed: usize,
        got: usize,
    },
    /// More bytes than CRTP or the layout allows.
    #[error("{what} too long: {len} bytes, at most {max}")]
    TooLong {
        what: &'static str,
        len: usize,
        max: usize,
    },
    /// A type or command byte this codec does not know, on a port it does know.
    #[error("unknown {what} {value} on port {port}")]
    UnknownType {
        port: u8,
        what: &'static str,
        value: u8,
    },
    /// A float that must be finite is NaN or infinite.
    #[error("{field} is not finite")]
    NonFinite { field: &'static str },
    /// A field has a value outside its range.
    #[error("invalid {field}: {reason}")]
    Invalid {
        field: &'static str,
        reason: &'static str,
    },
    /// The channel is not used by this service. [`crate::Message::decode`] turns this into
    /// [`crate::Message::Raw`]; service decoders return it so the dispatcher can.
    #[error("channel {channel} is not used on port {port}")]
    UnknownChannel { port: u8, channel: u8 },
}

/// Why a message cannot be encoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum EncodeError {
    /// The encoded payload would not fit in one packet.
    #[error("{what} does not fit: needs {len} bytes, at most {max}")]
    TooLong {
        what: &'static str,
        len: usize,
        max: usize,
    },
    /// A float that must be finite is NaN or infinite.
    #[error("{field} is not finite")]
    NonFinite { field: &'static str },
    /// A field has a value outside what the wire format can carry.
    #[error("invalid {field}: {reason}")]
    Invalid {
        field: &'static str,
        reason: &'static str,
    },
}
