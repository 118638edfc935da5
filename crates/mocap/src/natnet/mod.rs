//! OptiTrack NatNet: the command/data protocol Motive streams rigid bodies with.
//!
//! Every NatNet packet is one UDP datagram: a 4-byte header `[message_id: u16, payload_len: u16]`
//! followed by `payload_len` bytes, all little-endian. Commands go to the server's command port
//! ([`COMMAND_PORT`], 1510) and are answered from it; frames arrive on the data port
//! ([`DATA_PORT`], 1511), by multicast to [`DEFAULT_MULTICAST_GROUP`] or unicast to each client.
//!
//! [`codec`] holds the message types and the version-aware [`decode`]/[`encode`] pair;
//! [`NatNetClient`] is the sans-IO client (connect, model definitions, keep-alive, frames);
//! [`NatNetServer`] is the sans-IO emitter side the simulator uses.
//!
//! # Per-version layout (bitstream) differences handled here
//! | version | change |
//! |---|---|
//! | 3.0 | rigid body descriptions carry their markers (positions + required active labels); frame rigid bodies lose their per-body marker lists; labeled markers gain a residual; software latency is gone; three u64 high-resolution timestamps follow the timestamp; SERVERINFO gains clock frequency, data port, multicast flag and group |
//! | 3.1 | same bitstream as 3.0 |
//! | 4.0 | rigid body descriptions add one NUL-terminated name per marker after the label array; frames as 3.x |
//! | 4.1 | every MODELDEF dataset has an i32 byte count after its type; every frame list count is followed by an i32 byte count; an asset list (count, bytes) sits between skeletons and labeled markers; two u32 precision-timestamp fields follow the high-resolution timestamps; dataset type 6 (asset) exists |
//!
//! Versions below 3.0 are refused with [`NatNetError::UnsupportedVersion`]: their rigid bodies
//! carry marker lists and other fields this crate does not model. Versions 4.2+ are decoded with
//! the 4.1 layout.

pub mod client;
pub mod codec;
pub mod server;

pub use client::{ClientConfig, ClientEvent, NatNetClient, StreamMode};
pub use codec::{
    build_connect, build_keepalive, build_request_modeldef, decode, encode, AnalogData,
    ConnectRequest, ConnectionInfo, DataDescription, EncodeError, Frame, LabeledMarker, Limits,
    MarkerSetData, Message, ModelDef, NatNetError, RigidBodyData, RigidBodyDescription,
    RigidBodyMarker, ServerInfo, SkeletonData, Version, HEADER_LEN, MAX_NAME_LEN, MAX_PACKET,
};
pub use server::{NatNetServer, ServerConfig};

use std::net::Ipv4Addr;

/// Motive's command port: NAT_CONNECT, NAT_REQUEST_MODELDEF, keep-alives and their replies.
pub const COMMAND_PORT: u16 = 1510;
/// Motive's data port: NAT_FRAMEOFDATA.
pub const DATA_PORT: u16 = 1511;
/// Motive's default multicast group for frames.
pub const DEFAULT_MULTICAST_GROUP: Ipv4Addr = Ipv4Addr::new(239, 255, 42, 99);

/// NatNet message ids (the first u16 of every packet).
pub mod id {
    /// Client → server: hello, carrying the client's name and requested bitstream version.
    pub const NAT_CONNECT: u16 = 0;
    /// Server → client: reply to NAT_CONNECT.
    pub const NAT_SERVERINFO: u16 = 1;
    /// Client → server: a text command (e.g. `Bitstream,3.1`).
    pub const NAT_REQUEST: u16 = 2;
    /// Server → client: reply to NAT_REQUEST.
    pub const NAT_RESPONSE: u16 = 3;
    /// Client → server: ask for model definitions.
    pub const NAT_REQUEST_MODELDEF: u16 = 4;
    /// Server → client: model definitions (data descriptions).
    pub const NAT_MODELDEF: u16 = 5;
    /// Client → server: ask for one frame.
    pub const NAT_REQUEST_FRAMEOFDATA: u16 = 6;
    /// Server → client: one frame of mocap data.
    pub const NAT_FRAMEOFDATA: u16 = 7;
    /// Server → client: a text message.
    pub const NAT_MESSAGESTRING: u16 = 8;
    /// Client → server: goodbye.
    pub const NAT_DISCONNECT: u16 = 9;
    /// Client → server: keeps a unicast subscription alive.
    pub const NAT_KEEPALIVE: u16 = 10;
    /// Server → client: the request id was not understood.
    pub const NAT_UNRECOGNIZED_REQUEST: u16 = 100;
}
