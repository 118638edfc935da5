//! VRPN: the Virtual Reality Peripheral Network connection protocol, as used by tracker servers
//! (Motive/Tracking Tools streamed the thesis's rigid bodies this way).
//!
//! # The protocol, as implemented here
//! - **Connection styles.** *TCP-only*: the client connects to the server's port (3883 by
//!   default). *UDP-then-TCP callback* (VRPN's default): the client listens on a TCP port and
//!   lobs a UDP datagram `"<host> <port>\0"` ([`LobRequest`]) at the server's port; the server
//!   connects back over TCP ([`CallbackRequester`] schedules the retries). Either way the rest
//!   runs over that TCP stream, driven by [`VrpnSession`], identical for both styles; in the
//!   callback style the client usually also announces a UDP port, and servers then send
//!   tracker reports there ([`VrpnSession::handle_datagram`]).
//! - **Cookie.** Each side first writes a 24-byte cookie: `"vrpn: ver. 07.35"`, two spaces, the
//!   ASCII digit of the log mode it asks of its peer, then NULs ([`encode_cookie`]). A peer's
//!   cookie must match up to the last `.` (the major version); a different minor version is
//!   accepted.
//! - **Framing.** Every message is a 24-byte header of big-endian i32s — `total_len` (header
//!   plus payload, *excluding* padding), `sec`, `usec`, `sender`, `type`, 4 bytes of padding —
//!   then the payload, padded with zeros to a multiple of 8 ([`encode_message`]).
//! - **Name tables.** Senders (devices, e.g. `cf1`) and message types (e.g.
//!   `vrpn_Tracker Pos_Quat`) are numbered per side. Type `-1` (sender description) and `-2`
//!   (type description) messages carry, in their *sender* field, the id being described and,
//!   as payload, a big-endian u32 length (including the NUL) and the NUL-terminated name. Type
//!   `-3` announces the sender's UDP port (in the sender field) and host (payload); `-4` is a
//!   log description; `-5` a disconnect.
//! - **Pos_Quat** payload (64 bytes): sensor i32, 4 bytes padding, position 3×f64, quaternion
//!   4×f64 in x, y, z, w order, all big-endian. Velocity and acceleration messages are
//!   recognised and skipped.

mod session;

pub use session::{
    Channel, Role, SessionConfig, TrackerUpdate, Transmit, VrpnEvent, VrpnLimits, VrpnSession,
    VrpnStats,
};

use crate::wire::{Order, Reader, Truncated, Writer};

/// VRPN's default server port (TCP and UDP).
pub const DEFAULT_PORT: u16 = 3883;
/// The version magic this crate speaks.
pub const MAGIC: &[u8; 16] = b"vrpn: ver. 07.35";
/// Bytes of the cookie on the wire: the 16-byte magic plus 8 (VRPN's alignment).
pub const COOKIE_LEN: usize = 24;
/// Payloads are padded to, and the header is, a multiple of this.
pub const ALIGN: usize = 8;
/// Bytes of a message header (five i32s, padded to [`ALIGN`]).
pub const HEADER_LEN: usize = 24;
/// Longest lob datagram VRPN builds.
pub const MAX_LOB_LEN: usize = 150;

/// System message types (negative type ids).
pub mod system {
    pub const SENDER_DESCRIPTION: i32 = -1;
    pub const TYPE_DESCRIPTION: i32 = -2;
    pub const UDP_DESCRIPTION: i32 = -3;
    pub const LOG_DESCRIPTION: i32 = -4;
    pub const DISCONNECT: i32 = -5;
}

/// Message type names used by trackers and the base class.
pub mod types {
    pub const POS_QUAT: &str = "vrpn_Tracker Pos_Quat";
    pub const VELOCITY: &str = "vrpn_Tracker Velocity";
    pub const ACCELERATION: &str = "vrpn_Tracker Acceleration";
    pub const PING: &str = "vrpn_Base ping_message";
    pub const PONG: &str = "vrpn_Base pong_message";
}

/// Why VRPN input was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum VrpnError {
    #[error("truncated VRPN {what}: needs {needed} bytes, {got} left")]
    Truncated {
        what: &'static str,
        needed: usize,
        got: usize,
    },
    #[error("bad VRPN cookie {got:?} (expected {expected:?})")]
    BadCookie { got: String, expected: &'static str },
    #[error("VRPN message length {len} is below the {min}-byte header")]
    MessageTooShort { len: usize, min: usize },
    #[error("VRPN message length {len} exceeds the {max}-byte limit")]
    MessageTooLong { len: usize, max: usize },
    #[error("VRPN reassembly buffer would hold {len} bytes, over its {cap}-byte cap")]
    BufferOverflow { len: usize, cap: usize },
    #[error("VRPN {what} name is empty, too long (max {max}) or not UTF-8")]
    BadName { what: &'static str, max: usize },
    #[error("VRPN {what} table is full ({max} entries)")]
    TooManyNames { what: &'static str, max: usize },
    #[error("VRPN {what} id {id} is invalid")]
    BadId { what: &'static str, id: i32 },
    #[error("VRPN tracker {sender:?} sensor {sensor} has a non-finite {field}")]
    NonFinite {
        sender: String,
        sensor: i32,
        field: &'static str,
    },
    #[error("bad VRPN lob packet: {reason}")]
    BadLob { reason: &'static str },
    #[error("VRPN session is not established yet")]
    NotEstablished,
    #[error("VRPN outgoing queue is full ({cap} bytes); message dropped")]
    Backpressure { cap: usize },
    #[error("VRPN session failed earlier: {0}")]
    Failed(Box<VrpnError>),
}

impl From<Truncated> for VrpnError {
    fn from(t: Truncated) -> Self {
        VrpnError::Truncated {
            what: t.what,
            needed: t.needed,
            got: t.got,
        }
    }
}

/// A VRPN timestamp (`struct timeval`), as carried in every message header.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Default)]
pub struct VrpnTime {
    pub sec: i32,
    pub usec: i32,
}

impl VrpnTime {
    /// From a duration since the Unix epoch (or any origin the peers agree on).
    pub fn from_duration(d: std::time::Duration) -> Self {
        Self {
            sec: d.as_secs() as i32,
            usec: d.subsec_micros() as i32,
        }
    }

    pub fn as_secs_f64(self) -> f64 {
        f64::from(self.sec) + f64::from(self.usec) * 1e-6
    }
}

/// What a peer's cookie said.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Cookie {
    /// The peer's minor version differs from ours (still compatible).
    pub minor_mismatch: bool,
    /// The log mode the peer asks us to apply (0: none).
    pub log_mode: u8,
}

/// Our 24-byte cookie, asking the peer for `remote_log_mode` (0..=9; 0 means no logging).
pub fn encode_cookie(remote_log_mode: u8) -> [u8; COOKIE_LEN] {
    let mut c = [0u8; COOKIE_LEN];
    if let Some(dst) = c.get_mut(..MAGIC.len()) {
        dst.copy_from_slice(MAGIC);
    }
    if let Some(dst) = c.get_mut(16..19) {
        dst.copy_from_slice(&[b' ', b' ', b'0' + remote_log_mode.min(9)]);
    }
    c
}

/// Checks a peer's cookie (at least [`COOKIE_LEN`] bytes).
pub fn check_cookie(bytes: &[u8]) -> Result<Cookie, VrpnError> {
    let c = bytes.get(..COOKIE_LEN).ok_or(VrpnError::Truncated {
        what: "cookie",
        needed: COOKIE_LEN,
        got: bytes.len(),
    })?;
    let bad = || VrpnError::BadCookie {
        got: String::from_utf8_lossy(c.get(..MAGIC.len()).unwrap_or(c)).into_owned(),
        expected: "vrpn: ver. 07.xx",
    };
    // Major version: everything up to and including the last '.' of our magic.
    let major_len = MAGIC
        .iter()
        .rposition(|&b| b == b'.')
        .map_or(MAGIC.len(), |p| p + 1);
    if c.get(..major_len) != MAGIC.get(..major_len) {
        return Err(bad());
    }
    let minor_mismatch = c.get(major_len..MAGIC.len()) != MAGIC.get(major_len..);
    let log_mode = match c.get(18) {
        Some(d @ b'0'..=b'9') => d - b'0',
        // A NUL or space in the log-mode slot: treat as "no logging" rather than refuse;
        // older peers padded differently.
        _ => 0,
    };
    Ok(Cookie {
        minor_mismatch,
        log_mode,
    })
}

/// A framed message's header fields.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MessageHeader {
    pub time: VrpnTime,
    pub sender: i32,
    pub type_id: i32,
    /// Payload bytes (excluding padding).
    pub payload_len: usize,
}

/// One framed message borrowed from a buffer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RawMessage<'a> {
    pub header: MessageHeader,
    pub payload: &'a [u8],
}

fn padded(n: usize) -> usize {
    n.div_ceil(ALIGN) * ALIGN
}

/// Frames one message: header, payload, zero padding to [`ALIGN`].
pub fn encode_message(time: VrpnTime, sender: i32, type_id: i32, payload: &[u8]) -> Vec<u8> {
    let mut w = Writer::new(Order::Big);
    w.u32((HEADER_LEN + payload.len()) as u32);
    w.i32(time.sec);
    w.i32(time.usec);
    w.i32(sender);
    w.i32(type_id);
    w.u32(0);
    w.bytes(payload);
    w.buf.resize(HEADER_LEN + padded(payload.len()), 0);
    w.buf
}

/// Parses one message from the front of `buf`. `Ok(None)`: not all of it has arrived yet.
/// On success also returns the bytes consumed (including padding).
pub fn decode_message(
    buf: &[u8],
    max_len: usize,
) -> Result<Option<(RawMessage<'_>, usize)>, VrpnError> {
    let mut r = Reader::new(buf, Order::Big);
    if buf.len() < 4 {
        return Ok(None);
    }
    let total = r.u32("message length")? as usize;
    if total < HEADER_LEN {
        return Err(VrpnError::MessageTooShort {
            len: total,
            min: HEADER_LEN,
        });
    }
    if total > max_len {
        return Err(VrpnError::MessageTooLong {
            len: total,
            max: max_len,
        });
    }
    let payload_len = total - HEADER_LEN;
    let consumed = HEADER_LEN + padded(payload_len);
    if buf.len() < consumed {
        return Ok(None);
    }
    let time = VrpnTime {
        sec: r.i32("seconds")?,
        usec: r.i32("microseconds")?,
    };
    let sender = r.i32("sender")?;
    let type_id = r.i32("type")?;
    r.skip(4, "header padding")?;
    let payload = r.take(payload_len, "payload")?;
    Ok(Some((
        RawMessage {
            header: MessageHeader {
                time,
                sender,
                type_id,
                payload_len,
            },
            payload,
        },
        consumed,
    )))
}

/// Payload of a sender or type description: u32 length (with NUL), then the name and NUL.
pub fn encode_description(name: &str) -> Vec<u8> {
    let mut w = Writer::new(Order::Big);
    w.u32((name.len() + 1) as u32);
    w.cstr(name);
    w.buf
}

/// Parses a description payload, refusing names over `max_len` bytes.
pub fn decode_description(
    payload: &[u8],
    what: &'static str,
    max_len: usize,
) -> Result<String, VrpnError> {
    let mut r = Reader::new(payload, Order::Big);
    let len = r.u32("name length")? as usize;
    let bad = VrpnError::BadName { what, max: max_len };
    if len == 0 || len > max_len + 1 {
        return Err(bad);
    }
    let raw = r.take(len, "name")?;
    let end = raw.iter().position(|&b| b == 0).unwrap_or(raw.len());
    let name = raw.get(..end).unwrap_or(raw);
    if name.is_empty() {
        return Err(bad);
    }
    String::from_utf8(name.to_vec()).map_err(|_| bad)
}

/// A tracker's position and orientation report.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PosQuat {
    pub sensor: i32,
    pub pos: [f64; 3],
    /// x, y, z, w.
    pub quat: [f64; 4],
}

/// Bytes of a Pos_Quat payload.
pub const POS_QUAT_LEN: usize = 64;

impl PosQuat {
    pub fn encode(&self) -> Vec<u8> {
        let mut w = Writer::new(Order::Big);
        w.i32(self.sensor);
        w.u32(0); // pads the doubles to 8-byte alignment
        self.pos.iter().for_each(|v| w.f64(*v));
        self.quat.iter().for_each(|v| w.f64(*v));
        w.buf
    }

    pub fn decode(payload: &[u8]) -> Result<Self, VrpnError> {
        let mut r = Reader::new(payload, Order::Big);
        let sensor = r.i32("sensor")?;
        r.skip(4, "sensor padding")?;
        let pos = [r.f64("position")?, r.f64("position")?, r.f64("position")?];
        let quat = [
            r.f64("quaternion")?,
            r.f64("quaternion")?,
            r.f64("quaternion")?,
            r.f64("quaternion")?,
        ];
        Ok(Self { sensor, pos, quat })
    }
}

/// The UDP datagram of the callback connection style: "connect to me at `host`:`port`".
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LobRequest {
    pub host: String,
    pub port: u16,
}

impl LobRequest {
    /// `"<host> <port>\0"`.
    pub fn encode(&self) -> Result<Vec<u8>, VrpnError> {
        let s = format!("{} {}", self.host, self.port);
        if s.len() + 1 > MAX_LOB_LEN || self.host.is_empty() || self.host.contains([' ', '\0']) {
            return Err(VrpnError::BadLob {
                reason: "host is empty, contains a space or NUL, or is too long",
            });
        }
        let mut b = s.into_bytes();
        b.push(0);
        Ok(b)
    }

    pub fn decode(datagram: &[u8]) -> Result<Self, VrpnError> {
        if datagram.len() > MAX_LOB_LEN {
            return Err(VrpnError::BadLob {
                reason: "longer than 150 bytes",
            });
        }
        let end = datagram
            .iter()
            .position(|&b| b == 0)
            .unwrap_or(datagram.len());
        let text = std::str::from_utf8(datagram.get(..end).unwrap_or(datagram)).map_err(|_| {
            VrpnError::BadLob {
                reason: "not ASCII",
            }
        })?;
        let (host, port) = text.trim().rsplit_once(' ').ok_or(VrpnError::BadLob {
            reason: "expected \"<host> <port>\"",
        })?;
        let port: u16 = port.trim().parse().map_err(|_| VrpnError::BadLob {
            reason: "port is not a number in 1..=65535",
        })?;
        let host = host.trim();
        if host.is_empty() || port == 0 {
            return Err(VrpnError::BadLob {
                reason: "empty host or port 0",
            });
        }
        Ok(Self {
            host: host.to_owned(),
            port,
        })
    }
}

/// The client half of the callback style before the TCP stream exists: re-sends the lob
/// datagram every `interval` until the caller reports that the server has connected back (VRPN
/// clients do the same, since the datagram may be lost).
#[derive(Debug, Clone)]
pub struct CallbackRequester {
    lob: Vec<u8>,
    interval: std::time::Duration,
    last_sent: Option<std::time::Duration>,
    connected: bool,
}

impl CallbackRequester {
    /// `listen` is where this client accepts the server's TCP connection.
    pub fn new(listen: &LobRequest, interval: std::time::Duration) -> Result<Self, VrpnError> {
        Ok(Self {
            lob: listen.encode()?,
            interval,
            last_sent: None,
            connected: false,
        })
    }

    /// The lob datagram to send to the server's port now, if one is due.
    pub fn poll_transmit(&mut self, now: std::time::Duration) -> Option<Vec<u8>> {
        if self.connected
            || self
                .last_sent
                .is_some_and(|t| now.saturating_sub(t) < self.interval)
        {
            return None;
        }
        self.last_sent = Some(now);
        Some(self.lob.clone())
    }

    /// When the next lob is due (`None` once connected).
    pub fn poll_timeout(&self) -> Option<std::time::Duration> {
        if self.connected {
            return None;
        }
        Some(
            self.last_sent
                .map_or(std::time::Duration::ZERO, |t| t + self.interval),
        )
    }

    /// The server connected back: stop lobbing and start a [`VrpnSession`] on that stream.
    pub fn handle_connected(&mut self) {
        self.connected = true;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cookie_round_trip_and_minor_mismatch() {
        let c = encode_cookie(0);
        assert_eq!(&c[..19], b"vrpn: ver. 07.35  0");
        assert_eq!(&c[19..], &[0; 5]);
        assert_eq!(
            check_cookie(&c).unwrap(),
            Cookie {
                minor_mismatch: false,
                log_mode: 0
            }
        );
        let mut other = c;
        other[14..16].copy_from_slice(b"31");
        assert!(check_cookie(&other).unwrap().minor_mismatch);
        other[11..13].copy_from_slice(b"06");
        assert!(matches!(
            check_cookie(&other),
            Err(VrpnError::BadCookie { .. })
        ));
    }

    #[test]
    fn message_padding() {
        let m = encode_message(VrpnTime { sec: 1, usec: 2 }, 3, 4, b"abc");
        assert_eq!(m.len(), 32);
        assert_eq!(&m[..4], &27u32.to_be_bytes());
        let (raw, used) = decode_message(&m, 1 << 16).unwrap().unwrap();
        assert_eq!(used, 32);
        assert_eq!(raw.payload, b"abc");
        assert!(decode_message(&m[..31], 1 << 16).unwrap().is_none());
    }

    #[test]
    fn callback_requester_retries_until_connected() {
        use std::time::Duration;
        let l = LobRequest {
            host: "127.0.0.1".into(),
            port: 4500,
        };
        let mut c = CallbackRequester::new(&l, Duration::from_secs(1)).unwrap();
        assert_eq!(c.poll_transmit(Duration::ZERO), Some(l.encode().unwrap()));
        assert_eq!(c.poll_transmit(Duration::from_millis(900)), None);
        assert_eq!(c.poll_timeout(), Some(Duration::from_secs(1)));
        assert!(c.poll_transmit(Duration::from_secs(1)).is_some());
        c.handle_connected();
        assert_eq!(c.poll_transmit(Duration::from_secs(5)), None);
        assert_eq!(c.poll_timeout(), None);
    }

    #[test]
    fn lob() {
        let l = LobRequest {
            host: "127.0.0.1".into(),
            port: 4500,
        };
        let b = l.encode().unwrap();
        assert_eq!(b, b"127.0.0.1 4500\0");
        assert_eq!(LobRequest::decode(&b).unwrap(), l);
        assert!(LobRequest::decode(b"nope").is_err());
        assert!(LobRequest::decode(b"h 70000\0").is_err());
    }
}
