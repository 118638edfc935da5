//! The sans-IO NatNet client.
//!
//! The caller owns two UDP sockets (or one, for unicast): it sends whatever
//! [`NatNetClient::poll_transmit`] returns to the server's command port, feeds every datagram
//! it receives (on either socket) to [`NatNetClient::handle_datagram`], and drains
//! [`NatNetClient::poll_event`]. After [`ClientEvent::ServerInfo`] it joins the multicast group
//! the server names, if any. Time only enters as the `now` arguments (any monotonic origin).

use std::collections::VecDeque;
use std::time::Duration;

use super::codec::{
    build_connect, build_keepalive, build_request_modeldef, decode, encode, Frame, Limits, Message,
    ModelDef, NatNetError, ServerInfo, Version,
};

/// How frames reach the client.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StreamMode {
    /// Frames go to a multicast group; no keep-alive is needed.
    Multicast,
    /// Frames are sent to this client only while it keeps the subscription alive.
    Unicast,
}

/// Client settings.
#[derive(Debug, Clone, PartialEq)]
pub struct ClientConfig {
    /// Sent in NAT_CONNECT.
    pub app_name: String,
    /// The bitstream version asked for in NAT_CONNECT (`None`: the server's own).
    pub requested_version: Option<Version>,
    /// Used when SERVERINFO has no connection block (pre-3.0 servers); otherwise the server's
    /// multicast flag decides.
    pub mode: StreamMode,
    /// Period of NAT_KEEPALIVE in unicast mode. Motive drops silent unicast clients after
    /// roughly ten seconds.
    pub keepalive_interval: Duration,
    /// How long to wait for SERVERINFO or MODELDEF before asking again.
    pub retry_interval: Duration,
    /// Decode frames with this version instead of the server's (after a `Bitstream` request).
    pub bitstream_override: Option<Version>,
    pub limits: Limits,
}

impl Default for ClientConfig {
    fn default() -> Self {
        Self {
            app_name: "radiod".into(),
            requested_version: None,
            mode: StreamMode::Multicast,
            keepalive_interval: Duration::from_secs(1),
            retry_interval: Duration::from_secs(1),
            bitstream_override: None,
            limits: Limits::default(),
        }
    }
}

/// What the client learned.
#[derive(Debug, Clone, PartialEq)]
pub enum ClientEvent {
    /// The server answered NAT_CONNECT. Join `connection.multicast_group` if multicast.
    ServerInfo(ServerInfo),
    /// New model definitions (the first, or after the server flagged a change).
    ModelDef(ModelDef),
    Frame(Frame),
    MessageString(String),
    Response(Vec<u8>),
}

/// Queued events beyond this are dropped oldest-first (and counted): a stalled consumer must
/// not make the client grow without bound, and a newer frame supersedes an older one.
const MAX_EVENTS: usize = 64;
/// Queued outgoing packets; at most a handful are ever pending.
const MAX_OUTBOX: usize = 16;

/// Sans-IO NatNet client state machine.
#[derive(Debug)]
pub struct NatNetClient {
    config: ClientConfig,
    server: Option<ServerInfo>,
    models: Option<ModelDef>,
    outbox: VecDeque<Vec<u8>>,
    events: VecDeque<ClientEvent>,
    connect_sent_at: Option<Duration>,
    modeldef_sent_at: Option<Duration>,
    modeldef_pending: bool,
    last_sent_at: Option<Duration>,
    dropped_events: u64,
    started: bool,
}

impl NatNetClient {
    pub fn new(config: ClientConfig) -> Self {
        Self {
            config,
            server: None,
            models: None,
            outbox: VecDeque::new(),
            events: VecDeque::new(),
            connect_sent_at: None,
            modeldef_sent_at: None,
            modeldef_pending: false,
            last_sent_at: None,
            dropped_events: 0,
            started: false,
        }
    }

    /// The NAT_CONNECT packet this client sends.
    pub fn connect_packet(&self) -> Vec<u8> {
        // The name field holds 255 bytes: cut at a character boundary that fits, and drop NULs,
        // so that encoding cannot fail.
        let mut name = String::new();
        for c in self.config.app_name.chars().filter(|&c| c != '\0') {
            if name.len() + c.len_utf8() > super::MAX_NAME_LEN {
                break;
            }
            name.push(c);
        }
        build_connect(&name, self.config.requested_version).unwrap_or_default()
    }

    /// Queues NAT_CONNECT. Call once the command socket is ready.
    pub fn start(&mut self, now: Duration) {
        self.started = true;
        self.queue_connect(now);
    }

    fn queue_connect(&mut self, now: Duration) {
        let p = self.connect_packet();
        self.push_out(p);
        self.connect_sent_at = Some(now);
    }

    fn queue_modeldef(&mut self, now: Duration) {
        self.push_out(build_request_modeldef());
        self.modeldef_sent_at = Some(now);
        self.modeldef_pending = true;
    }

    /// Asks the server to stream a different bitstream version (NatNet 4 servers, unicast).
    /// Frames are then decoded with `version`.
    pub fn request_bitstream(&mut self, version: Version) {
        let cmd = format!("Bitstream,{}.{}", version.major, version.minor);
        self.push_out(encode_simple(&Message::Request(cmd)));
        self.config.bitstream_override = Some(version);
    }

    /// Queues NAT_DISCONNECT.
    pub fn disconnect(&mut self) {
        self.push_out(encode_simple(&Message::Disconnect));
        self.started = false;
    }

    fn push_out(&mut self, p: Vec<u8>) {
        if self.outbox.len() >= MAX_OUTBOX {
            self.outbox.pop_front();
        }
        self.outbox.push_back(p);
    }

    fn push_event(&mut self, e: ClientEvent) {
        if self.events.len() >= MAX_EVENTS {
            self.events.pop_front();
            self.dropped_events += 1;
        }
        self.events.push_back(e);
    }

    /// The version frames and model definitions are decoded with, once known.
    pub fn version(&self) -> Option<Version> {
        self.config
            .bitstream_override
            .or(self.server.as_ref().map(|s| s.natnet_version))
    }

    pub fn server_info(&self) -> Option<&ServerInfo> {
        self.server.as_ref()
    }

    pub fn model_def(&self) -> Option<&ModelDef> {
        self.models.as_ref()
    }

    /// Events dropped because the consumer fell behind.
    pub fn dropped_events(&self) -> u64 {
        self.dropped_events
    }

    /// Whether frames arrive by unicast (and so need keep-alives).
    pub fn is_unicast(&self) -> bool {
        match self.server.as_ref().and_then(|s| s.connection) {
            Some(c) => !c.multicast,
            None => self.config.mode == StreamMode::Unicast,
        }
    }

    /// Feeds one received datagram (from the command or the data socket).
    pub fn handle_datagram(&mut self, now: Duration, bytes: &[u8]) -> Result<(), NatNetError> {
        // Frames and model definitions can only be read once SERVERINFO has said which
        // bitstream the server speaks; everything else decodes the same in every version.
        let Some(version) = self
            .version()
            .or_else(|| (!is_versioned(bytes)).then_some(Version::V3_0))
        else {
            return Err(NatNetError::VersionUnknown {
                what: "frame or model definition",
            });
        };
        let msg = decode(bytes, version, &self.config.limits)?;
        match msg {
            Message::ServerInfo(info) => {
                let first = self.server.is_none();
                self.server = Some(info.clone());
                if first || self.models.is_none() {
                    self.queue_modeldef(now);
                }
                self.push_event(ClientEvent::ServerInfo(info));
            }
            Message::ModelDef(m) => {
                self.modeldef_pending = false;
                self.models = Some(m.clone());
                self.push_event(ClientEvent::ModelDef(m));
            }
            Message::FrameOfData(f) => {
                if f.models_changed() && !self.modeldef_pending {
                    self.queue_modeldef(now);
                }
                self.push_event(ClientEvent::Frame(f));
            }
            Message::MessageString(s) => self.push_event(ClientEvent::MessageString(s)),
            Message::Response(b) => self.push_event(ClientEvent::Response(b)),
            // Echoes of client-side messages, or acknowledgements with nothing to act on.
            Message::Connect(_)
            | Message::Request(_)
            | Message::RequestModelDef
            | Message::RequestFrameOfData
            | Message::Disconnect
            | Message::KeepAlive
            | Message::UnrecognizedRequest => {}
        }
        Ok(())
    }

    /// The next packet for the server's command port, including retries and keep-alives that
    /// are due at `now`.
    pub fn poll_transmit(&mut self, now: Duration) -> Option<Vec<u8>> {
        if self.outbox.is_empty() && self.started {
            let retry = self.config.retry_interval;
            let due = |t: Option<Duration>| t.is_none_or(|t| now.saturating_sub(t) >= retry);
            if self.server.is_none() && due(self.connect_sent_at) {
                self.queue_connect(now);
            } else if self.server.is_some() && self.modeldef_pending && due(self.modeldef_sent_at) {
                self.queue_modeldef(now);
            } else if self.server.is_some()
                && self.is_unicast()
                && self
                    .last_sent_at
                    .is_none_or(|t| now.saturating_sub(t) >= self.config.keepalive_interval)
            {
                self.push_out(build_keepalive());
            }
        }
        let p = self.outbox.pop_front()?;
        self.last_sent_at = Some(now);
        Some(p)
    }

    /// When [`Self::poll_transmit`] next has something to send unprompted.
    pub fn poll_timeout(&self) -> Option<Duration> {
        if !self.started {
            return None;
        }
        let retry = self.config.retry_interval;
        if self.server.is_none() {
            return Some(self.connect_sent_at.map_or(Duration::ZERO, |t| t + retry));
        }
        let mut next: Option<Duration> = None;
        if self.modeldef_pending {
            next = self.modeldef_sent_at.map(|t| t + retry);
        }
        if self.is_unicast() {
            let k = self
                .last_sent_at
                .map_or(Duration::ZERO, |t| t + self.config.keepalive_interval);
            next = Some(next.map_or(k, |n| n.min(k)));
        }
        next
    }

    pub fn poll_event(&mut self) -> Option<ClientEvent> {
        self.events.pop_front()
    }
}

fn is_versioned(bytes: &[u8]) -> bool {
    matches!(
        bytes.get(..2),
        Some([7, 0]) | Some([5, 0]) // NAT_FRAMEOFDATA, NAT_MODELDEF
    )
}

/// Encodes a message whose layout cannot fail (no names, no lists).
fn encode_simple(msg: &Message) -> Vec<u8> {
    encode(msg, Version::V4_1).unwrap_or_default()
}
