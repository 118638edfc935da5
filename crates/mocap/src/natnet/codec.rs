//! NatNet message types and the version-aware codec.
//!
//! [`decode`] turns one datagram into a [`Message`]; [`encode`] is its inverse for every message
//! this crate models, so an emitter and a client share one definition of each layout.
//! Decoding never panics and never allocates more than the input can justify: every list count
//! is checked against [`Limits`] and against the bytes that remain before anything is reserved.

use std::net::Ipv4Addr;

use super::id;
use crate::wire::{Order, Reader, Truncated, Writer};

/// Bytes in the `[message_id, payload_len]` header.
pub const HEADER_LEN: usize = 4;
/// Largest datagram Motive sends (and the largest this codec accepts or produces).
pub const MAX_PACKET: usize = 65_503;
/// Longest name (excluding the NUL) NatNet's fixed 256-byte name fields can hold.
pub const MAX_NAME_LEN: usize = 255;

/// A NatNet bitstream version `major.minor.build.revision`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Default)]
pub struct Version {
    pub major: u8,
    pub minor: u8,
    pub build: u8,
    pub revision: u8,
}

impl Version {
    pub const V3_0: Version = Version::new(3, 0);
    pub const V3_1: Version = Version::new(3, 1);
    pub const V4_0: Version = Version::new(4, 0);
    pub const V4_1: Version = Version::new(4, 1);

    pub const fn new(major: u8, minor: u8) -> Self {
        Self {
            major,
            minor,
            build: 0,
            revision: 0,
        }
    }

    pub const fn from_bytes(b: [u8; 4]) -> Self {
        Self {
            major: b[0],
            minor: b[1],
            build: b[2],
            revision: b[3],
        }
    }

    pub const fn to_bytes(self) -> [u8; 4] {
        [self.major, self.minor, self.build, self.revision]
    }

    fn at_least(self, major: u8, minor: u8) -> bool {
        (self.major, self.minor) >= (major, minor)
    }

    /// 4.1+: list counts and datasets carry a byte-size prefix; frames have assets and
    /// precision timestamps.
    pub fn has_size_prefixes(self) -> bool {
        self.at_least(4, 1)
    }

    /// 4.0+: rigid body descriptions name each marker.
    pub fn has_marker_names(self) -> bool {
        self.major >= 4
    }

    fn check_supported(self) -> Result<(), NatNetError> {
        if self.major == 3 || self.major == 4 {
            Ok(())
        } else {
            Err(NatNetError::UnsupportedVersion {
                major: self.major,
                minor: self.minor,
            })
        }
    }
}

impl std::fmt::Display for Version {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{}.{}.{}.{}",
            self.major, self.minor, self.build, self.revision
        )
    }
}

/// Caps on what one packet may make the decoder hold. Anything beyond them is refused rather
/// than truncated, so a caller never silently loses bodies.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Limits {
    /// Rigid bodies per frame (and per skeleton).
    pub max_rigid_bodies: usize,
    /// Markers in any one list (marker set, unlabeled, labeled, description markers).
    pub max_markers: usize,
    /// Entries in any other list: marker sets, skeletons, force plates, devices, channels,
    /// analog samples, datasets.
    pub max_items: usize,
    /// Bytes in a name, excluding its NUL.
    pub max_name_len: usize,
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            max_rigid_bodies: 1024,
            max_markers: 8192,
            max_items: 4096,
            max_name_len: MAX_NAME_LEN,
        }
    }
}

/// Why a datagram is not a valid NatNet message.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum NatNetError {
    #[error("truncated NatNet packet: {what} needs {needed} bytes, {got} left")]
    Truncated {
        what: &'static str,
        needed: usize,
        got: usize,
    },
    #[error("NatNet packet of {len} bytes exceeds the {max}-byte maximum")]
    PacketTooLarge { len: usize, max: usize },
    #[error("unknown NatNet message id {id}")]
    UnknownMessage { id: u16 },
    #[error("expected NatNet message {expected}, got {got}")]
    UnexpectedMessage { expected: &'static str, got: u16 },
    #[error("NatNet {what} count {count} is negative")]
    NegativeCount { what: &'static str, count: i32 },
    #[error("NatNet {what} count {count} exceeds the limit of {max}")]
    TooMany {
        what: &'static str,
        count: usize,
        max: usize,
    },
    #[error("NatNet {what} name is longer than {max} bytes")]
    NameTooLong { what: &'static str, max: usize },
    #[error("NatNet {what} name is not UTF-8")]
    InvalidUtf8 { what: &'static str },
    #[error("NatNet rigid body {id} is marked tracked but has a non-finite {field}")]
    NonFinite { id: i32, field: &'static str },
    #[error("NatNet {what} declares {declared} bytes but its contents use {used}")]
    SizeMismatch {
        what: &'static str,
        declared: usize,
        used: usize,
    },
    #[error("NatNet dataset type {kind} is unknown and has no size prefix to skip it by")]
    UnknownDataset { kind: i32 },
    #[error("NatNet version {major}.{minor} is not supported (3.x and 4.x are)")]
    UnsupportedVersion { major: u8, minor: u8 },
    #[error("NatNet {what} has {count} bytes left over after its last field")]
    TrailingBytes { what: &'static str, count: usize },
    #[error("NatNet {what} arrived before SERVERINFO gave the stream version")]
    VersionUnknown { what: &'static str },
}

impl From<Truncated> for NatNetError {
    fn from(t: Truncated) -> Self {
        NatNetError::Truncated {
            what: t.what,
            needed: t.needed,
            got: t.got,
        }
    }
}

/// Why a message cannot be encoded.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum EncodeError {
    #[error("encoded NatNet {what} is {len} bytes, more than the {max}-byte maximum")]
    TooLong {
        what: &'static str,
        len: usize,
        max: usize,
    },
    #[error("name {name:?} is longer than {max} bytes or contains a NUL")]
    BadName { name: String, max: usize },
    #[error("cannot encode {what}: {reason}")]
    Unsupported {
        what: &'static str,
        reason: &'static str,
    },
}

/// NAT_CONNECT payload. Clients that send an empty payload (some do) decode to the default.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct ConnectRequest {
    /// The client application's name.
    pub app_name: String,
    /// The client application's version.
    pub app_version: [u8; 4],
    /// The bitstream version the client asks the server to stream, if it asked for one.
    pub requested_version: Option<Version>,
}

/// The 3.0+ connection block of NAT_SERVERINFO.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ConnectionInfo {
    /// Ticks per second of the server's high-resolution clock (frame timestamps' unit).
    pub clock_frequency: u64,
    /// Where frames are sent.
    pub data_port: u16,
    /// Whether frames are multicast (to `multicast_group`) or unicast to each client.
    pub multicast: bool,
    pub multicast_group: Ipv4Addr,
}

/// NAT_SERVERINFO payload: `name[256], app_version[4], natnet_version[4]`, then (3.0+)
/// `clock_frequency u64, data_port u16, is_multicast u8, group[4]`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ServerInfo {
    pub app_name: String,
    pub app_version: [u8; 4],
    pub natnet_version: Version,
    /// Absent when the server sent only the 264-byte pre-3.0 sender block.
    pub connection: Option<ConnectionInfo>,
}

/// One marker of a rigid body description (3.0+).
#[derive(Debug, Clone, PartialEq)]
pub struct RigidBodyMarker {
    /// Position relative to the body's pivot.
    pub offset: [f32; 3],
    /// Required active label (0 for passive markers).
    pub active_label: i32,
    /// 4.0+; empty when decoded from 3.x.
    pub name: String,
}

/// A rigid body's definition: what maps a frame's numeric id to a name.
#[derive(Debug, Clone, PartialEq)]
pub struct RigidBodyDescription {
    pub name: String,
    pub id: i32,
    /// -1 when the body has no parent.
    pub parent_id: i32,
    /// Offset from the parent (or from the origin). Some clients add it to frame positions.
    pub offset: [f32; 3],
    pub markers: Vec<RigidBodyMarker>,
}

/// One NAT_MODELDEF dataset.
#[derive(Debug, Clone, PartialEq)]
pub enum DataDescription {
    /// Type 0.
    MarkerSet { name: String, markers: Vec<String> },
    /// Type 1.
    RigidBody(RigidBodyDescription),
    /// Type 2: a skeleton is a named list of rigid body (bone) descriptions.
    Skeleton {
        name: String,
        id: i32,
        bones: Vec<RigidBodyDescription>,
    },
    /// Type 5.
    Camera {
        name: String,
        position: [f32; 3],
        /// x, y, z, w.
        orientation: [f32; 4],
    },
    /// Types 3 (force plate), 4 (device), 6 (asset, 4.1+) and unknown 4.1 types: skipped.
    Skipped { kind: i32 },
}

/// NAT_MODELDEF payload.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ModelDef {
    pub datasets: Vec<DataDescription>,
}

impl ModelDef {
    /// Rigid body descriptions (top-level only, not skeleton bones).
    pub fn rigid_bodies(&self) -> impl Iterator<Item = &RigidBodyDescription> {
        self.datasets.iter().filter_map(|d| match d {
            DataDescription::RigidBody(rb) => Some(rb),
            _ => None,
        })
    }

    /// The name of rigid body `id`, if described.
    pub fn rigid_body_name(&self, id: i32) -> Option<&str> {
        self.rigid_bodies()
            .find(|rb| rb.id == id)
            .map(|rb| rb.name.as_str())
    }
}

/// A named marker set in a frame.
#[derive(Debug, Clone, PartialEq)]
pub struct MarkerSetData {
    pub name: String,
    pub markers: Vec<[f32; 3]>,
}

/// One rigid body in a frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RigidBodyData {
    pub id: i32,
    pub position: [f32; 3],
    /// Quaternion in NatNet's wire order: qx, qy, qz, qw.
    pub orientation: [f32; 4],
    /// Mean marker error, metres.
    pub mean_error: f32,
    /// Bit 0: tracked in this frame.
    pub params: i16,
}

impl RigidBodyData {
    /// Whether Motive tracked this body in this frame. Untracked bodies' poses are stale or
    /// zero and must not be used.
    pub fn tracking_valid(&self) -> bool {
        self.params & 0x01 != 0
    }
}

/// A skeleton in a frame: its bones are rigid bodies.
#[derive(Debug, Clone, PartialEq)]
pub struct SkeletonData {
    pub id: i32,
    pub bones: Vec<RigidBodyData>,
}

/// A labeled marker in a frame (3.0+ layout, with residual).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LabeledMarker {
    pub id: i32,
    pub position: [f32; 3],
    pub size: f32,
    pub params: i16,
    pub residual: f32,
}

/// A force plate or analog device in a frame: per channel, the samples of this frame.
#[derive(Debug, Clone, PartialEq)]
pub struct AnalogData {
    pub id: i32,
    pub channels: Vec<Vec<f32>>,
}

/// NAT_FRAMEOFDATA payload.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Frame {
    pub frame_number: i32,
    pub marker_sets: Vec<MarkerSetData>,
    /// The deprecated "other markers" list.
    pub unlabeled_markers: Vec<[f32; 3]>,
    pub rigid_bodies: Vec<RigidBodyData>,
    pub skeletons: Vec<SkeletonData>,
    /// 4.1+ asset list: skipped by its byte size; only the count is kept. Must be 0 to encode.
    pub asset_count: u32,
    pub labeled_markers: Vec<LabeledMarker>,
    pub force_plates: Vec<AnalogData>,
    pub devices: Vec<AnalogData>,
    /// SMPTE timecode, packed `hh:mm:ss:ff` in bytes 3..0.
    pub timecode: u32,
    pub timecode_subframe: u32,
    /// Seconds since Motive started streaming.
    pub timestamp: f64,
    /// High-resolution clock ticks (see [`ConnectionInfo::clock_frequency`]).
    pub camera_mid_exposure: u64,
    pub camera_data_received: u64,
    pub transmit: u64,
    /// 4.1+ precision (typically PTP) timestamp; zero when decoded from older versions.
    pub precision_timestamp_secs: u32,
    pub precision_timestamp_frac: u32,
    /// Bit 0: Motive is recording. Bit 1: the tracked model list changed (re-request MODELDEF).
    pub params: i16,
}

impl Frame {
    /// Bit 1 of the frame params: clients should re-request model definitions.
    pub fn models_changed(&self) -> bool {
        self.params & 0x02 != 0
    }
}

/// A decoded NatNet message.
#[derive(Debug, Clone, PartialEq)]
pub enum Message {
    Connect(ConnectRequest),
    ServerInfo(ServerInfo),
    /// A text command such as `Bitstream,3.1`.
    Request(String),
    /// A command reply; its payload depends on the command, so it is kept raw.
    Response(Vec<u8>),
    RequestModelDef,
    ModelDef(ModelDef),
    RequestFrameOfData,
    FrameOfData(Frame),
    MessageString(String),
    Disconnect,
    KeepAlive,
    UnrecognizedRequest,
}

impl Message {
    /// The header message id for this message.
    pub fn id(&self) -> u16 {
        match self {
            Message::Connect(_) => id::NAT_CONNECT,
            Message::ServerInfo(_) => id::NAT_SERVERINFO,
            Message::Request(_) => id::NAT_REQUEST,
            Message::Response(_) => id::NAT_RESPONSE,
            Message::RequestModelDef => id::NAT_REQUEST_MODELDEF,
            Message::ModelDef(_) => id::NAT_MODELDEF,
            Message::RequestFrameOfData => id::NAT_REQUEST_FRAMEOFDATA,
            Message::FrameOfData(_) => id::NAT_FRAMEOFDATA,
            Message::MessageString(_) => id::NAT_MESSAGESTRING,
            Message::Disconnect => id::NAT_DISCONNECT,
            Message::KeepAlive => id::NAT_KEEPALIVE,
            Message::UnrecognizedRequest => id::NAT_UNRECOGNIZED_REQUEST,
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Decoding
// ---------------------------------------------------------------------------------------------

/// Decodes one datagram. `version` is the bitstream version the server streams (from its
/// SERVERINFO); it only matters for NAT_MODELDEF and NAT_FRAMEOFDATA.
///
/// Layouts are exact: a datagram longer or shorter than its header declares, and a frame or
/// model definition with bytes left over after its last field, are refused
/// ([`NatNetError::TrailingBytes`], [`NatNetError::Truncated`]). Two tolerances, both for real
/// servers: a frame's end-of-data tag may be absent, and versions past 4.1 (decoded with the
/// 4.1 layout) may append fields after it. SERVERINFO and NAT_CONNECT are read by their known
/// prefix, since clients and servers send several lengths of them.
pub fn decode(packet: &[u8], version: Version, limits: &Limits) -> Result<Message, NatNetError> {
    if packet.len() > MAX_PACKET {
        return Err(NatNetError::PacketTooLarge {
            len: packet.len(),
            max: MAX_PACKET,
        });
    }
    let mut r = Reader::new(packet, Order::Little);
    let msg_id = r.u16("message id")?;
    let len = usize::from(r.u16("payload length")?);
    let payload = r.take(len, "payload")?;
    if r.remaining() > 0 {
        return Err(NatNetError::TrailingBytes {
            what: "datagram",
            count: r.remaining(),
        });
    }
    let mut p = Reader::new(payload, Order::Little);
    let d = Decoder { version, limits };
    Ok(match msg_id {
        id::NAT_CONNECT => Message::Connect(d.connect(&mut p)?),
        id::NAT_SERVERINFO => Message::ServerInfo(d.server_info(&mut p)?),
        id::NAT_REQUEST => Message::Request(d.text(payload, "request")?),
        id::NAT_RESPONSE => Message::Response(payload.to_vec()),
        id::NAT_REQUEST_MODELDEF => Message::RequestModelDef,
        id::NAT_MODELDEF => {
            version.check_supported()?;
            let m = d.model_def(&mut p)?;
            d.finish(&p, "model definitions")?;
            Message::ModelDef(m)
        }
        id::NAT_REQUEST_FRAMEOFDATA => Message::RequestFrameOfData,
        id::NAT_FRAMEOFDATA => {
            version.check_supported()?;
            let f = d.frame(&mut p)?;
            d.finish(&p, "frame")?;
            Message::FrameOfData(f)
        }
        id::NAT_MESSAGESTRING => Message::MessageString(d.text(payload, "message string")?),
        id::NAT_DISCONNECT => Message::Disconnect,
        id::NAT_KEEPALIVE => Message::KeepAlive,
        id::NAT_UNRECOGNIZED_REQUEST => Message::UnrecognizedRequest,
        other => return Err(NatNetError::UnknownMessage { id: other }),
    })
}

struct Decoder<'l> {
    version: Version,
    limits: &'l Limits,
}

impl Decoder<'_> {
    fn finish(&self, r: &Reader<'_>, what: &'static str) -> Result<(), NatNetError> {
        let newer = (self.version.major, self.version.minor) > (4, 1);
        if r.remaining() > 0 && !newer {
            return Err(NatNetError::TrailingBytes {
                what,
                count: r.remaining(),
            });
        }
        Ok(())
    }

    /// A fixed 256-byte, NUL-padded application name. Read lossily: it is only ever
    /// displayed, and refusing a whole NAT_CONNECT or SERVERINFO over one odd byte in a client's
    /// or server's name would cost a connection for nothing.
    fn fixed_name(&self, r: &mut Reader<'_>, what: &'static str) -> Result<String, NatNetError> {
        let raw = r.take(MAX_NAME_LEN + 1, what)?;
        let end = raw.iter().position(|&b| b == 0).unwrap_or(raw.len());
        let bytes = raw.get(..end).unwrap_or(raw);
        Ok(String::from_utf8_lossy(bytes).into_owned())
    }

    fn name(&self, r: &mut Reader<'_>, what: &'static str) -> Result<String, NatNetError> {
        let max = self.limits.max_name_len;
        let raw = r.cstr(max)?.ok_or(NatNetError::NameTooLong { what, max })?;
        String::from_utf8(raw.to_vec()).map_err(|_| NatNetError::InvalidUtf8 { what })
    }

    fn text(&self, payload: &[u8], what: &'static str) -> Result<String, NatNetError> {
        // Text payloads are NUL-terminated C strings; tolerate a missing terminator.
        let end = payload
            .iter()
            .position(|&b| b == 0)
            .unwrap_or(payload.len());
        let bytes = payload.get(..end).unwrap_or(payload);
        String::from_utf8(bytes.to_vec()).map_err(|_| NatNetError::InvalidUtf8 { what })
    }

    /// Reads an i32 count, refusing negatives, counts over `max`, and counts that could not
    /// fit in what is left given each item needs at least `min_item` bytes.
    fn count(
        &self,
        r: &mut Reader<'_>,
        what: &'static str,
        max: usize,
        min_item: usize,
    ) -> Result<usize, NatNetError> {
        let raw = r.i32(what)?;
        let n =
            usize::try_from(raw).map_err(|_| NatNetError::NegativeCount { what, count: raw })?;
        if n > max {
            return Err(NatNetError::TooMany {
                what,
                count: n,
                max,
            });
        }
        let needed = n.saturating_mul(min_item);
        if needed > r.remaining() {
            return Err(NatNetError::Truncated {
                what,
                needed,
                got: r.remaining(),
            });
        }
        Ok(n)
    }

    /// 4.1+: the i32 byte size that follows a list count. Returns the expected end offset.
    fn size_prefix(
        &self,
        r: &mut Reader<'_>,
        what: &'static str,
    ) -> Result<Option<(usize, usize)>, NatNetError> {
        if !self.version.has_size_prefixes() {
            return Ok(None);
        }
        let raw = r.i32(what)?;
        let size =
            usize::try_from(raw).map_err(|_| NatNetError::NegativeCount { what, count: raw })?;
        if size > r.remaining() {
            return Err(NatNetError::Truncated {
                what,
                needed: size,
                got: r.remaining(),
            });
        }
        Ok(Some((r.position(), size)))
    }

    fn check_size(
        &self,
        r: &Reader<'_>,
        what: &'static str,
        prefix: Option<(usize, usize)>,
    ) -> Result<(), NatNetError> {
        if let Some((start, declared)) = prefix {
            let used = r.position() - start;
            if used != declared {
                return Err(NatNetError::SizeMismatch {
                    what,
                    declared,
                    used,
                });
            }
        }
        Ok(())
    }

    fn vec3(&self, r: &mut Reader<'_>, what: &'static str) -> Result<[f32; 3], NatNetError> {
        Ok([r.f32(what)?, r.f32(what)?, r.f32(what)?])
    }

    fn connect(&self, r: &mut Reader<'_>) -> Result<ConnectRequest, NatNetError> {
        // Layout (SDK 4.x): sender { name[256], app_version[4], natnet_version[4] }, then
        // connection options { subscribed_only u8, bitstream_version[4] }, then 4 spare bytes.
        // Older or minimal clients send less (libmotioncapture sends nothing), so every part is
        // optional.
        if r.remaining() < MAX_NAME_LEN + 1 + 8 {
            return Ok(ConnectRequest::default());
        }
        let app_name = self.fixed_name(r, "client")?;
        let app_version: [u8; 4] = bytes4(r, "client version")?;
        let natnet = Version::from_bytes(bytes4(r, "client NatNet version")?);
        let mut requested = (natnet.major != 0).then_some(natnet);
        if r.remaining() >= 5 {
            r.skip(1, "subscribed-only flag")?;
            let bitstream = Version::from_bytes(bytes4(r, "bitstream version")?);
            if bitstream.major != 0 {
                requested = Some(bitstream);
            }
        }
        Ok(ConnectRequest {
            app_name,
            app_version,
            requested_version: requested,
        })
    }

    fn server_info(&self, r: &mut Reader<'_>) -> Result<ServerInfo, NatNetError> {
        let app_name = self.fixed_name(r, "server")?;
        let app_version = bytes4(r, "server version")?;
        let natnet_version = Version::from_bytes(bytes4(r, "server NatNet version")?);
        let connection = if r.remaining() >= 8 + 2 + 1 + 4 {
            let clock_frequency = r.u64("clock frequency")?;
            let data_port = r.u16("data port")?;
            let multicast = r.u8("multicast flag")? != 0;
            let g = bytes4(r, "multicast group")?;
            Some(ConnectionInfo {
                clock_frequency,
                data_port,
                multicast,
                multicast_group: Ipv4Addr::from(g),
            })
        } else {
            None
        };
        Ok(ServerInfo {
            app_name,
            app_version,
            natnet_version,
            connection,
        })
    }

    fn model_def(&self, r: &mut Reader<'_>) -> Result<ModelDef, NatNetError> {
        let n = self.count(r, "dataset", self.limits.max_items, 4)?;
        let mut datasets = Vec::with_capacity(n);
        for _ in 0..n {
            let kind = r.i32("dataset type")?;
            let prefix = self.size_prefix(r, "dataset")?;
            let desc = match (kind, prefix) {
                (0, _) => {
                    let name = self.name(r, "marker set")?;
                    let m = self.count(r, "marker set marker", self.limits.max_markers, 1)?;
                    let mut markers = Vec::with_capacity(m);
                    for _ in 0..m {
                        markers.push(self.name(r, "marker")?);
                    }
                    DataDescription::MarkerSet { name, markers }
                }
                (1, _) => DataDescription::RigidBody(self.rigid_body_description(r)?),
                (2, _) => {
                    let name = self.name(r, "skeleton")?;
                    let id = r.i32("skeleton id")?;
                    let b = self.count(r, "skeleton bone", self.limits.max_rigid_bodies, 24)?;
                    let mut bones = Vec::with_capacity(b);
                    for _ in 0..b {
                        bones.push(self.rigid_body_description(r)?);
                    }
                    DataDescription::Skeleton { name, id, bones }
                }
                (5, _) => {
                    let name = self.name(r, "camera")?;
                    let position = self.vec3(r, "camera position")?;
                    let orientation = [
                        r.f32("camera orientation")?,
                        r.f32("camera orientation")?,
                        r.f32("camera orientation")?,
                        r.f32("camera orientation")?,
                    ];
                    DataDescription::Camera {
                        name,
                        position,
                        orientation,
                    }
                }
                // With a size prefix anything else is skipped by its size.
                (kind, Some((_, size))) => {
                    r.skip(size, "skipped dataset")?;
                    DataDescription::Skipped { kind }
                }
                (3, None) => {
                    self.skip_force_plate_description(r)?;
                    DataDescription::Skipped { kind }
                }
                (4, None) => {
                    self.skip_device_description(r)?;
                    DataDescription::Skipped { kind }
                }
                (kind, None) => return Err(NatNetError::UnknownDataset { kind }),
            };
            self.check_size(r, "dataset", prefix)?;
            datasets.push(desc);
        }
        Ok(ModelDef { datasets })
    }

    fn rigid_body_description(
        &self,
        r: &mut Reader<'_>,
    ) -> Result<RigidBodyDescription, NatNetError> {
        let name = self.name(r, "rigid body")?;
        let id = r.i32("rigid body id")?;
        let parent_id = r.i32("rigid body parent id")?;
        let offset = self.vec3(r, "rigid body offset")?;
        // 3.0+: markers as three parallel arrays: positions, then active labels, then (4.0+)
        // names.
        let n = self.count(r, "rigid body marker", self.limits.max_markers, 16)?;
        let mut offsets = Vec::with_capacity(n);
        for _ in 0..n {
            offsets.push(self.vec3(r, "marker offset")?);
        }
        let mut labels = Vec::with_capacity(n);
        for _ in 0..n {
            labels.push(r.i32("marker active label")?);
        }
        let mut markers = Vec::with_capacity(n);
        for (offset, active_label) in offsets.into_iter().zip(labels) {
            let name = if self.version.has_marker_names() {
                self.name(r, "rigid body marker")?
            } else {
                String::new()
            };
            markers.push(RigidBodyMarker {
                offset,
                active_label,
                name,
            });
        }
        Ok(RigidBodyDescription {
            name,
            id,
            parent_id,
            offset,
            markers,
        })
    }

    fn skip_force_plate_description(&self, r: &mut Reader<'_>) -> Result<(), NatNetError> {
        r.skip(4, "force plate id")?;
        self.name(r, "force plate serial")?;
        // width, length, origin[3], calibration matrix 12x12, corners 4x3 (all f32)
        r.skip(4 * (2 + 3 + 144 + 12), "force plate geometry")?;
        r.skip(8, "force plate type")?; // plate type, channel data type
        let n = self.count(r, "force plate channel", self.limits.max_items, 1)?;
        for _ in 0..n {
            self.name(r, "force plate channel")?;
        }
        Ok(())
    }

    fn skip_device_description(&self, r: &mut Reader<'_>) -> Result<(), NatNetError> {
        r.skip(4, "device id")?;
        self.name(r, "device")?;
        self.name(r, "device serial")?;
        r.skip(8, "device type")?; // device type, channel data type
        let n = self.count(r, "device channel", self.limits.max_items, 1)?;
        for _ in 0..n {
            self.name(r, "device channel")?;
        }
        Ok(())
    }

    fn rigid_body(&self, r: &mut Reader<'_>) -> Result<RigidBodyData, NatNetError> {
        let id = r.i32("rigid body id")?;
        let position = self.vec3(r, "rigid body position")?;
        let orientation = [
            r.f32("rigid body orientation")?,
            r.f32("rigid body orientation")?,
            r.f32("rigid body orientation")?,
            r.f32("rigid body orientation")?,
        ];
        let mean_error = r.f32("rigid body mean error")?;
        let params = r.i16("rigid body params")?;
        let rb = RigidBodyData {
            id,
            position,
            orientation,
            mean_error,
            params,
        };
        // A tracked body with NaN in its pose would poison every estimator downstream; an
        // untracked one is ignored by consumers anyway, so its bytes are kept as sent.
        if rb.tracking_valid() {
            if !position.iter().all(|v| v.is_finite()) {
                return Err(NatNetError::NonFinite {
                    id,
                    field: "position",
                });
            }
            if !orientation.iter().all(|v| v.is_finite()) {
                return Err(NatNetError::NonFinite {
                    id,
                    field: "orientation",
                });
            }
        }
        Ok(rb)
    }

    fn analog_list(
        &self,
        r: &mut Reader<'_>,
        what: &'static str,
    ) -> Result<Vec<AnalogData>, NatNetError> {
        let n = self.count(r, what, self.limits.max_items, 8)?;
        let prefix = self.size_prefix(r, what)?;
        let mut out = Vec::with_capacity(n);
        for _ in 0..n {
            let id = r.i32("analog id")?;
            let c = self.count(r, "analog channel", self.limits.max_items, 4)?;
            let mut channels = Vec::with_capacity(c);
            for _ in 0..c {
                let f = self.count(r, "analog sample", self.limits.max_items, 4)?;
                let mut samples = Vec::with_capacity(f);
                for _ in 0..f {
                    samples.push(r.f32("analog sample")?);
                }
                channels.push(samples);
            }
            out.push(AnalogData { id, channels });
        }
        self.check_size(r, what, prefix)?;
        Ok(out)
    }

    fn frame(&self, r: &mut Reader<'_>) -> Result<Frame, NatNetError> {
        let lim = self.limits;
        let mut f = Frame {
            frame_number: r.i32("frame number")?,
            ..Frame::default()
        };

        let n = self.count(r, "marker set", lim.max_items, 5)?;
        let prefix = self.size_prefix(r, "marker sets")?;
        for _ in 0..n {
            let name = self.name(r, "marker set")?;
            let m = self.count(r, "marker set marker", lim.max_markers, 12)?;
            let mut markers = Vec::with_capacity(m);
            for _ in 0..m {
                markers.push(self.vec3(r, "marker")?);
            }
            f.marker_sets.push(MarkerSetData { name, markers });
        }
        self.check_size(r, "marker sets", prefix)?;

        let n = self.count(r, "unlabeled marker", lim.max_markers, 12)?;
        let prefix = self.size_prefix(r, "unlabeled markers")?;
        for _ in 0..n {
            f.unlabeled_markers.push(self.vec3(r, "unlabeled marker")?);
        }
        self.check_size(r, "unlabeled markers", prefix)?;

        let n = self.count(r, "rigid body", lim.max_rigid_bodies, 38)?;
        let prefix = self.size_prefix(r, "rigid bodies")?;
        for _ in 0..n {
            let rb = self.rigid_body(r)?;
            f.rigid_bodies.push(rb);
        }
        self.check_size(r, "rigid bodies", prefix)?;

        let n = self.count(r, "skeleton", lim.max_items, 8)?;
        let prefix = self.size_prefix(r, "skeletons")?;
        for _ in 0..n {
            let id = r.i32("skeleton id")?;
            let b = self.count(r, "skeleton bone", lim.max_rigid_bodies, 38)?;
            let mut bones = Vec::with_capacity(b);
            for _ in 0..b {
                bones.push(self.rigid_body(r)?);
            }
            f.skeletons.push(SkeletonData { id, bones });
        }
        self.check_size(r, "skeletons", prefix)?;

        if self.version.has_size_prefixes() {
            // Assets (4.1+): this crate has no use for them, so they are skipped by size.
            let n = self.count(r, "asset", lim.max_items, 0)?;
            if let Some((_, size)) = self.size_prefix(r, "assets")? {
                r.skip(size, "assets")?;
            }
            f.asset_count = n as u32;
        }

        let n = self.count(r, "labeled marker", lim.max_markers, 26)?;
        let prefix = self.size_prefix(r, "labeled markers")?;
        for _ in 0..n {
            f.labeled_markers.push(LabeledMarker {
                id: r.i32("labeled marker id")?,
                position: self.vec3(r, "labeled marker position")?,
                size: r.f32("labeled marker size")?,
                params: r.i16("labeled marker params")?,
                residual: r.f32("labeled marker residual")?,
            });
        }
        self.check_size(r, "labeled markers", prefix)?;

        f.force_plates = self.analog_list(r, "force plate")?;
        f.devices = self.analog_list(r, "device")?;

        f.timecode = r.u32("timecode")?;
        f.timecode_subframe = r.u32("timecode subframe")?;
        f.timestamp = r.f64("timestamp")?;
        f.camera_mid_exposure = r.u64("camera mid-exposure timestamp")?;
        f.camera_data_received = r.u64("camera data-received timestamp")?;
        f.transmit = r.u64("transmit timestamp")?;
        if self.version.has_size_prefixes() {
            f.precision_timestamp_secs = r.u32("precision timestamp")?;
            f.precision_timestamp_frac = r.u32("precision timestamp fraction")?;
        }
        f.params = r.i16("frame params")?;
        // The end-of-data tag (an i32, 0) closes the frame; some servers omit it, and nothing
        // depends on it, so its absence is tolerated.
        if r.remaining() >= 4 {
            r.skip(4, "end of data tag")?;
        }
        Ok(f)
    }
}

fn bytes4(r: &mut Reader<'_>, what: &'static str) -> Result<[u8; 4], NatNetError> {
    let s = r.take(4, what)?;
    let mut b = [0u8; 4];
    b.copy_from_slice(s);
    Ok(b)
}

// ---------------------------------------------------------------------------------------------
// Encoding
// ---------------------------------------------------------------------------------------------

/// Encodes `msg` as one datagram in `version`'s layout (only MODELDEF and FRAMEOFDATA depend on
/// it).
pub fn encode(msg: &Message, version: Version) -> Result<Vec<u8>, EncodeError> {
    let mut w = Writer::new(Order::Little);
    w.u16(msg.id());
    w.u16(0); // payload length, patched below
    let e = Encoder { version };
    match msg {
        Message::Connect(c) => e.connect(&mut w, c)?,
        Message::ServerInfo(s) => e.server_info(&mut w, s)?,
        Message::Request(s) | Message::MessageString(s) => {
            check_name(s, usize::from(u16::MAX) - 1)?;
            w.cstr(s);
        }
        Message::Response(b) => w.bytes(b),
        Message::ModelDef(m) => {
            check_version(version)?;
            e.model_def(&mut w, m)?
        }
        Message::FrameOfData(f) => {
            check_version(version)?;
            e.frame(&mut w, f)?
        }
        Message::RequestModelDef
        | Message::RequestFrameOfData
        | Message::Disconnect
        | Message::KeepAlive
        | Message::UnrecognizedRequest => {}
    }
    let len = w.len();
    if len > MAX_PACKET {
        return Err(EncodeError::TooLong {
            what: "packet",
            len,
            max: MAX_PACKET,
        });
    }
    let payload = (len - HEADER_LEN) as u16;
    if let Some(dst) = w.buf.get_mut(2..4) {
        dst.copy_from_slice(&payload.to_le_bytes());
    }
    Ok(w.buf)
}

/// NAT_CONNECT asking for `requested` (or the server's own bitstream when `None`).
pub fn build_connect(app_name: &str, requested: Option<Version>) -> Result<Vec<u8>, EncodeError> {
    let msg = Message::Connect(ConnectRequest {
        app_name: app_name.to_owned(),
        app_version: [0, 1, 0, 0],
        requested_version: requested,
    });
    encode(&msg, Version::V4_1)
}

/// NAT_REQUEST_MODELDEF.
pub fn build_request_modeldef() -> Vec<u8> {
    header_only(super::id::NAT_REQUEST_MODELDEF)
}

/// NAT_KEEPALIVE.
pub fn build_keepalive() -> Vec<u8> {
    header_only(super::id::NAT_KEEPALIVE)
}

fn header_only(msg_id: u16) -> Vec<u8> {
    let mut b = msg_id.to_le_bytes().to_vec();
    b.extend(0u16.to_le_bytes());
    b
}

fn check_version(v: Version) -> Result<(), EncodeError> {
    v.check_supported().map_err(|_| EncodeError::Unsupported {
        what: "version",
        reason: "only NatNet 3.x and 4.x layouts are encoded",
    })
}

fn check_name(s: &str, max: usize) -> Result<(), EncodeError> {
    if s.len() > max || s.as_bytes().contains(&0) {
        return Err(EncodeError::BadName {
            name: s.chars().take(64).collect(),
            max,
        });
    }
    Ok(())
}

struct Encoder {
    version: Version,
}

impl Encoder {
    fn fixed_name(&self, w: &mut Writer, s: &str) -> Result<(), EncodeError> {
        check_name(s, MAX_NAME_LEN)?;
        let mut field = [0u8; MAX_NAME_LEN + 1];
        if let Some(dst) = field.get_mut(..s.len()) {
            dst.copy_from_slice(s.as_bytes());
        }
        w.bytes(&field);
        Ok(())
    }

    fn name(&self, w: &mut Writer, s: &str) -> Result<(), EncodeError> {
        check_name(s, MAX_NAME_LEN)?;
        w.cstr(s);
        Ok(())
    }

    fn count(&self, w: &mut Writer, n: usize) -> Result<(), EncodeError> {
        let n = i32::try_from(n).map_err(|_| EncodeError::TooLong {
            what: "list",
            len: n,
            max: i32::MAX as usize,
        })?;
        w.i32(n);
        Ok(())
    }

    /// Writes a placeholder size prefix on 4.1+; returns where to patch it.
    fn begin_size(&self, w: &mut Writer) -> Option<usize> {
        if self.version.has_size_prefixes() {
            let at = w.len();
            w.i32(0);
            Some(at)
        } else {
            None
        }
    }

    fn end_size(&self, w: &mut Writer, at: Option<usize>) {
        if let Some(at) = at {
            let size = w.len() - at - 4;
            w.patch_i32(at, size as i32);
        }
    }

    fn connect(&self, w: &mut Writer, c: &ConnectRequest) -> Result<(), EncodeError> {
        self.fixed_name(w, &c.app_name)?;
        w.bytes(&c.app_version);
        let v = c.requested_version.unwrap_or_default().to_bytes();
        w.bytes(&v);
        w.u8(0); // subscribed-only: no
        w.bytes(&v);
        w.u32(0); // spare
        Ok(())
    }

    fn server_info(&self, w: &mut Writer, s: &ServerInfo) -> Result<(), EncodeError> {
        self.fixed_name(w, &s.app_name)?;
        w.bytes(&s.app_version);
        w.bytes(&s.natnet_version.to_bytes());
        if let Some(c) = &s.connection {
            w.u64(c.clock_frequency);
            w.u16(c.data_port);
            w.u8(u8::from(c.multicast));
            w.bytes(&c.multicast_group.octets());
        }
        Ok(())
    }

    fn model_def(&self, w: &mut Writer, m: &ModelDef) -> Result<(), EncodeError> {
        self.count(w, m.datasets.len())?;
        for d in &m.datasets {
            let kind = match d {
                DataDescription::MarkerSet { .. } => 0,
                DataDescription::RigidBody(_) => 1,
                DataDescription::Skeleton { .. } => 2,
                DataDescription::Camera { .. } => 5,
                DataDescription::Skipped { .. } => {
                    return Err(EncodeError::Unsupported {
                        what: "dataset",
                        reason: "skipped datasets keep no contents to encode",
                    })
                }
            };
            w.i32(kind);
            let at = self.begin_size(w);
            match d {
                DataDescription::MarkerSet { name, markers } => {
                    self.name(w, name)?;
                    self.count(w, markers.len())?;
                    for m in markers {
                        self.name(w, m)?;
                    }
                }
                DataDescription::RigidBody(rb) => self.rigid_body_description(w, rb)?,
                DataDescription::Skeleton { name, id, bones } => {
                    self.name(w, name)?;
                    w.i32(*id);
                    self.count(w, bones.len())?;
                    for b in bones {
                        self.rigid_body_description(w, b)?;
                    }
                }
                DataDescription::Camera {
                    name,
                    position,
                    orientation,
                } => {
                    self.name(w, name)?;
                    position.iter().for_each(|v| w.f32(*v));
                    orientation.iter().for_each(|v| w.f32(*v));
                }
                DataDescription::Skipped { .. } => {}
            }
            self.end_size(w, at);
        }
        Ok(())
    }

    fn rigid_body_description(
        &self,
        w: &mut Writer,
        rb: &RigidBodyDescription,
    ) -> Result<(), EncodeError> {
        self.name(w, &rb.name)?;
        w.i32(rb.id);
        w.i32(rb.parent_id);
        rb.offset.iter().for_each(|v| w.f32(*v));
        self.count(w, rb.markers.len())?;
        for m in &rb.markers {
            m.offset.iter().for_each(|v| w.f32(*v));
        }
        for m in &rb.markers {
            w.i32(m.active_label);
        }
        if self.version.has_marker_names() {
            for m in &rb.markers {
                self.name(w, &m.name)?;
            }
        }
        Ok(())
    }

    fn rigid_body(&self, w: &mut Writer, rb: &RigidBodyData) {
        w.i32(rb.id);
        rb.position.iter().for_each(|v| w.f32(*v));
        rb.orientation.iter().for_each(|v| w.f32(*v));
        w.f32(rb.mean_error);
        w.i16(rb.params);
    }

    fn analog_list(&self, w: &mut Writer, list: &[AnalogData]) -> Result<(), EncodeError> {
        self.count(w, list.len())?;
        let at = self.begin_size(w);
        for a in list {
            w.i32(a.id);
            self.count(w, a.channels.len())?;
            for ch in &a.channels {
                self.count(w, ch.len())?;
                ch.iter().for_each(|v| w.f32(*v));
            }
        }
        self.end_size(w, at);
        Ok(())
    }

    fn frame(&self, w: &mut Writer, f: &Frame) -> Result<(), EncodeError> {
        w.i32(f.frame_number);

        self.count(w, f.marker_sets.len())?;
        let at = self.begin_size(w);
        for ms in &f.marker_sets {
            self.name(w, &ms.name)?;
            self.count(w, ms.markers.len())?;
            ms.markers.iter().flatten().for_each(|v| w.f32(*v));
        }
        self.end_size(w, at);

        self.count(w, f.unlabeled_markers.len())?;
        let at = self.begin_size(w);
        f.unlabeled_markers.iter().flatten().for_each(|v| w.f32(*v));
        self.end_size(w, at);

        self.count(w, f.rigid_bodies.len())?;
        let at = self.begin_size(w);
        f.rigid_bodies.iter().for_each(|rb| self.rigid_body(w, rb));
        self.end_size(w, at);

        self.count(w, f.skeletons.len())?;
        let at = self.begin_size(w);
        for s in &f.skeletons {
            w.i32(s.id);
            self.count(w, s.bones.len())?;
            s.bones.iter().for_each(|rb| self.rigid_body(w, rb));
        }
        self.end_size(w, at);

        if self.version.has_size_prefixes() {
            if f.asset_count != 0 {
                return Err(EncodeError::Unsupported {
                    what: "assets",
                    reason: "asset contents are skipped when decoding, so none can be encoded",
                });
            }
            w.i32(0); // asset count
            w.i32(0); // asset bytes
        }

        self.count(w, f.labeled_markers.len())?;
        let at = self.begin_size(w);
        for m in &f.labeled_markers {
            w.i32(m.id);
            m.position.iter().for_each(|v| w.f32(*v));
            w.f32(m.size);
            w.i16(m.params);
            w.f32(m.residual);
        }
        self.end_size(w, at);

        self.analog_list(w, &f.force_plates)?;
        self.analog_list(w, &f.devices)?;

        w.u32(f.timecode);
        w.u32(f.timecode_subframe);
        w.f64(f.timestamp);
        w.u64(f.camera_mid_exposure);
        w.u64(f.camera_data_received);
        w.u64(f.transmit);
        if self.version.has_size_prefixes() {
            w.u32(f.precision_timestamp_secs);
            w.u32(f.precision_timestamp_frac);
        }
        w.i16(f.params);
        w.i32(0); // end-of-data tag
        Ok(())
    }
}
