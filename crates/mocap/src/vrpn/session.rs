//! [`VrpnSession`]: one VRPN connection as a byte-stream state machine.
//!
//! The caller establishes the TCP stream (either style, see the [module docs](super)), creates
//! the session, and then loops: bytes read from TCP go to [`VrpnSession::handle_bytes`], UDP
//! datagrams from the peer to [`VrpnSession::handle_datagram`], [`VrpnSession::poll_transmit`]
//! says what to write where, and [`VrpnSession::poll_event`] yields decoded updates.
//!
//! A fatal error (bad cookie, impossible length, reassembly overflow) poisons the session:
//! every later call returns [`VrpnError::Failed`], because a byte stream cannot be
//! resynchronised once its framing is lost. A well-framed message with bad contents (a NaN
//! pose, a malformed name) is only reported as [`VrpnEvent::Rejected`].

use std::collections::{BTreeMap, VecDeque};

use super::{
    check_cookie, decode_description, decode_message, encode_cookie, encode_description,
    encode_message, system, types, PosQuat, RawMessage, VrpnError, VrpnTime, COOKIE_LEN,
};

/// Which end of the connection this is. Both write their cookie first; the roles differ only
/// in what they do with tracker messages.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    /// Receives tracker reports (radiod's mocap source).
    Client,
    /// Emits tracker reports (the simulator) and answers pings.
    Server,
}

/// Bounds on what a peer can make a session hold.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct VrpnLimits {
    /// Largest message (header + payload) accepted.
    pub max_message_len: usize,
    /// Largest amount of unparsed TCP input held; must be at least `max_message_len`.
    pub reassembly_cap: usize,
    /// Entries per name table (VRPN's own limit is 2000).
    pub max_names: usize,
    /// Bytes per name, excluding the NUL (VRPN's `cName` holds 99).
    pub max_name_len: usize,
    /// Bytes queued for sending before [`VrpnSession::send_pos_quat`] refuses.
    pub max_outbox_bytes: usize,
    /// Events held before the oldest is dropped.
    pub max_events: usize,
}

impl Default for VrpnLimits {
    fn default() -> Self {
        Self {
            max_message_len: 64 * 1024,
            reassembly_cap: 128 * 1024,
            max_names: 2000,
            max_name_len: 99,
            max_outbox_bytes: 1024 * 1024,
            max_events: 1024,
        }
    }
}

/// Session settings.
#[derive(Debug, Clone, PartialEq)]
pub struct SessionConfig {
    pub role: Role,
    /// Log mode asked of the peer in our cookie (0: none).
    pub remote_log_mode: u8,
    /// Our inbound UDP endpoint `(host, port)`, announced to the peer so it may send
    /// low-latency messages there. `None` for TCP only.
    pub udp_inbound: Option<(String, u16)>,
    /// Senders announced during setup (a server's trackers, e.g. `cf1`).
    pub senders: Vec<String>,
    /// Types announced during setup.
    pub types: Vec<String>,
    /// Send tracker reports over UDP when the peer announced a UDP port (as VRPN does for
    /// low-latency messages); otherwise everything goes over TCP.
    pub prefer_udp: bool,
    /// Server role: answer `vrpn_Base ping_message` with a pong from the same sender, so
    /// clients' liveness checks stay quiet.
    pub answer_pings: bool,
    pub limits: VrpnLimits,
}

impl SessionConfig {
    /// A client that only listens.
    pub fn client() -> Self {
        Self {
            role: Role::Client,
            remote_log_mode: 0,
            udp_inbound: None,
            senders: Vec::new(),
            types: Vec::new(),
            prefer_udp: false,
            answer_pings: false,
            limits: VrpnLimits::default(),
        }
    }

    /// A server announcing `trackers` and the tracker message types.
    pub fn server<S: Into<String>>(trackers: impl IntoIterator<Item = S>) -> Self {
        Self {
            role: Role::Server,
            senders: trackers.into_iter().map(Into::into).collect(),
            types: vec![
                types::POS_QUAT.into(),
                types::VELOCITY.into(),
                types::ACCELERATION.into(),
            ],
            answer_pings: true,
            ..Self::client()
        }
    }
}

/// Where a [`Transmit`] goes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Channel {
    /// The session's TCP stream.
    Tcp,
    /// The peer's announced UDP endpoint (see [`VrpnEvent::PeerUdp`]).
    Udp,
}

/// Bytes to send.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Transmit {
    pub channel: Channel,
    pub bytes: Vec<u8>,
}

/// A decoded tracker report.
#[derive(Debug, Clone, PartialEq)]
pub struct TrackerUpdate {
    /// The tracker (VRPN sender) name, e.g. `cf1`.
    pub sender_name: String,
    pub sensor: i32,
    pub pos: [f64; 3],
    /// x, y, z, w.
    pub quat: [f64; 4],
    /// The server's timestamp of the report.
    pub time: VrpnTime,
}

/// What the session observed.
#[derive(Debug, Clone, PartialEq)]
pub enum VrpnEvent {
    /// The peer's cookie was accepted.
    Connected {
        peer_log_mode: u8,
        minor_mismatch: bool,
    },
    /// The peer described a sender (for a client: a tracker now exists).
    RemoteSender(String),
    /// The peer announced a UDP endpoint for low-latency messages.
    PeerUdp {
        host: String,
        port: u16,
    },
    Update(TrackerUpdate),
    /// The peer announced it is disconnecting.
    Disconnected,
    /// A well-framed message with invalid contents; the session continues.
    Rejected(VrpnError),
}

/// Counters for monitoring.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct VrpnStats {
    pub messages: u64,
    pub updates: u64,
    /// Messages whose type id the peer never described (VRPN drops these too).
    pub unknown_type: u64,
    /// Tracker messages from a sender id the peer never described.
    pub unknown_sender: u64,
    /// Recognised but unused messages (velocity, acceleration, other types).
    pub skipped: u64,
    pub rejected: u64,
    pub dropped_events: u64,
}

#[derive(Debug, Clone, PartialEq)]
enum State {
    AwaitCookie,
    Established,
    Closed,
    Failed(VrpnError),
}

/// One VRPN connection, either role.
#[derive(Debug)]
pub struct VrpnSession {
    config: SessionConfig,
    state: State,
    rx: Vec<u8>,
    outbox: VecDeque<Transmit>,
    outbox_bytes: usize,
    events: VecDeque<VrpnEvent>,
    local_senders: Vec<String>,
    local_types: Vec<String>,
    remote_senders: BTreeMap<i32, String>,
    remote_types: BTreeMap<i32, String>,
    peer_udp: Option<(String, u16)>,
    stats: VrpnStats,
}

impl VrpnSession {
    /// Starts a session on a freshly connected stream; our cookie is queued at once.
    pub fn new(config: SessionConfig) -> Self {
        let mut s = Self {
            state: State::AwaitCookie,
            rx: Vec::new(),
            outbox: VecDeque::new(),
            outbox_bytes: 0,
            events: VecDeque::new(),
            local_senders: Vec::new(),
            local_types: Vec::new(),
            remote_senders: BTreeMap::new(),
            remote_types: BTreeMap::new(),
            peer_udp: None,
            stats: VrpnStats::default(),
            config,
        };
        let cookie = encode_cookie(s.config.remote_log_mode);
        s.queue(Channel::Tcp, cookie.to_vec());
        s
    }

    pub fn role(&self) -> Role {
        self.config.role
    }

    pub fn is_established(&self) -> bool {
        self.state == State::Established
    }

    pub fn stats(&self) -> VrpnStats {
        self.stats
    }

    /// The peer's announced UDP endpoint, if any.
    pub fn peer_udp(&self) -> Option<(&str, u16)> {
        self.peer_udp.as_ref().map(|(h, p)| (h.as_str(), *p))
    }

    /// Names the peer has described as senders, in id order.
    pub fn remote_sender_names(&self) -> impl Iterator<Item = &str> {
        self.remote_senders.values().map(String::as_str)
    }

    fn queue(&mut self, channel: Channel, bytes: Vec<u8>) {
        self.outbox_bytes += bytes.len();
        self.outbox.push_back(Transmit { channel, bytes });
    }

    fn event(&mut self, e: VrpnEvent) {
        if self.events.len() >= self.config.limits.max_events {
            self.events.pop_front();
            self.stats.dropped_events += 1;
        }
        self.events.push_back(e);
    }

    fn fail(&mut self, e: VrpnError) -> VrpnError {
        self.state = State::Failed(e.clone());
        self.rx.clear();
        e
    }

    fn check_alive(&self) -> Result<(), VrpnError> {
        match &self.state {
            State::Failed(e) => Err(VrpnError::Failed(Box::new(e.clone()))),
            _ => Ok(()),
        }
    }

    fn valid_name(&self, name: &str, what: &'static str) -> Result<(), VrpnError> {
        let max = self.config.limits.max_name_len;
        if name.is_empty() || name.len() > max || name.contains('\0') {
            return Err(VrpnError::BadName { what, max });
        }
        Ok(())
    }

    /// Registers (or finds) a local sender; once established, its description is queued.
    pub fn register_sender(&mut self, name: &str) -> Result<i32, VrpnError> {
        if let Some(i) = self.local_senders.iter().position(|n| n == name) {
            return Ok(i as i32);
        }
        self.valid_name(name, "sender")?;
        if self.local_senders.len() >= self.config.limits.max_names {
            return Err(VrpnError::TooManyNames {
                what: "local sender",
                max: self.config.limits.max_names,
            });
        }
        let id = self.local_senders.len() as i32;
        self.local_senders.push(name.to_owned());
        if self.is_established() {
            self.queue_description(system::SENDER_DESCRIPTION, id, name);
        }
        Ok(id)
    }

    /// Registers (or finds) a local message type; once established, its description is queued.
    pub fn register_type(&mut self, name: &str) -> Result<i32, VrpnError> {
        if let Some(i) = self.local_types.iter().position(|n| n == name) {
            return Ok(i as i32);
        }
        self.valid_name(name, "type")?;
        if self.local_types.len() >= self.config.limits.max_names {
            return Err(VrpnError::TooManyNames {
                what: "local type",
                max: self.config.limits.max_names,
            });
        }
        let id = self.local_types.len() as i32;
        self.local_types.push(name.to_owned());
        if self.is_established() {
            self.queue_description(system::TYPE_DESCRIPTION, id, name);
        }
        Ok(id)
    }

    fn queue_description(&mut self, kind: i32, id: i32, name: &str) {
        // Descriptions carry no meaningful time; VRPN stamps them with the send time, which a
        // sans-IO session does not have. Receivers ignore it.
        let m = encode_message(VrpnTime::default(), id, kind, &encode_description(name));
        self.queue(Channel::Tcp, m);
    }

    fn on_established(&mut self) -> Result<(), VrpnError> {
        // Still awaiting the cookie here, so registering only records the names; all of them
        // (these and any registered earlier) are described below, in id order.
        for s in std::mem::take(&mut self.config.senders) {
            self.register_sender(&s)?;
        }
        for t in std::mem::take(&mut self.config.types) {
            self.register_type(&t)?;
        }
        if let Some((host, port)) = self.config.udp_inbound.clone() {
            let mut payload = host.into_bytes();
            payload.push(0);
            let m = encode_message(
                VrpnTime::default(),
                i32::from(port),
                system::UDP_DESCRIPTION,
                &payload,
            );
            self.queue(Channel::Tcp, m);
        }
        for (id, name) in self.local_senders.clone().iter().enumerate() {
            self.queue_description(system::SENDER_DESCRIPTION, id as i32, name);
        }
        for (id, name) in self.local_types.clone().iter().enumerate() {
            self.queue_description(system::TYPE_DESCRIPTION, id as i32, name);
        }
        self.state = State::Established;
        Ok(())
    }

    /// Feeds bytes read from the TCP stream, in any chunking.
    pub fn handle_bytes(&mut self, bytes: &[u8]) -> Result<(), VrpnError> {
        self.check_alive()?;
        if self.state == State::Closed {
            return Ok(());
        }
        let cap = self.config.limits.reassembly_cap;
        let len = self.rx.len() + bytes.len();
        if len > cap {
            return Err(self.fail(VrpnError::BufferOverflow { len, cap }));
        }
        self.rx.extend_from_slice(bytes);
        match self.drain_rx() {
            Ok(()) => Ok(()),
            Err(e) => Err(self.fail(e)),
        }
    }

    fn drain_rx(&mut self) -> Result<(), VrpnError> {
        let mut start = 0usize;
        let result = loop {
            let buf = self.rx.get(start..).unwrap_or(&[]);
            if self.state == State::AwaitCookie {
                if buf.len() < COOKIE_LEN {
                    break Ok(());
                }
                let c = check_cookie(buf)?;
                start += COOKIE_LEN;
                self.on_established()?;
                self.event(VrpnEvent::Connected {
                    peer_log_mode: c.log_mode,
                    minor_mismatch: c.minor_mismatch,
                });
                continue;
            }
            if self.state != State::Established {
                break Ok(());
            }
            match decode_message(buf, self.config.limits.max_message_len)? {
                None => break Ok(()),
                Some((raw, used)) => {
                    // Copy out what dispatch needs so `self.rx` is not borrowed across it.
                    let header = raw.header;
                    let payload = raw.payload.to_vec();
                    start += used;
                    self.dispatch(RawMessage {
                        header,
                        payload: &payload,
                    });
                }
            }
        };
        self.rx.drain(..start.min(self.rx.len()));
        result
    }

    /// Feeds one UDP datagram from the peer (one or more framed messages). Errors here are
    /// not fatal: a datagram stands alone.
    pub fn handle_datagram(&mut self, datagram: &[u8]) -> Result<(), VrpnError> {
        self.check_alive()?;
        if self.state != State::Established {
            return Err(VrpnError::NotEstablished);
        }
        let mut rest = datagram;
        while !rest.is_empty() {
            match decode_message(rest, self.config.limits.max_message_len)? {
                None => {
                    return Err(VrpnError::Truncated {
                        what: "datagram message",
                        needed: rest.len() + 1,
                        got: rest.len(),
                    })
                }
                Some((raw, used)) => {
                    self.dispatch(raw);
                    rest = rest.get(used..).unwrap_or(&[]);
                }
            }
        }
        Ok(())
    }

    fn reject(&mut self, e: VrpnError) {
        self.stats.rejected += 1;
        self.event(VrpnEvent::Rejected(e));
    }

    fn describe_remote(&mut self, kind: i32, id: i32, payload: &[u8]) {
        let (what, is_sender) = if kind == system::SENDER_DESCRIPTION {
            ("sender", true)
        } else {
            ("type", false)
        };
        let max = self.config.limits.max_names;
        let name = match decode_description(payload, what, self.config.limits.max_name_len) {
            Ok(n) => n,
            Err(e) => return self.reject(e),
        };
        if id < 0 || id as usize >= max {
            return self.reject(VrpnError::BadId { what, id });
        }
        let table = if is_sender {
            &mut self.remote_senders
        } else {
            &mut self.remote_types
        };
        if !table.contains_key(&id) && table.len() >= max {
            return self.reject(VrpnError::TooManyNames { what, max });
        }
        table.insert(id, name.clone());
        if is_sender {
            self.event(VrpnEvent::RemoteSender(name));
        }
    }

    fn dispatch(&mut self, m: RawMessage<'_>) {
        self.stats.messages += 1;
        let h = m.header;
        match h.type_id {
            system::SENDER_DESCRIPTION | system::TYPE_DESCRIPTION => {
                self.describe_remote(h.type_id, h.sender, m.payload)
            }
            system::UDP_DESCRIPTION => {
                let end = m
                    .payload
                    .iter()
                    .position(|&b| b == 0)
                    .unwrap_or(m.payload.len());
                let host = std::str::from_utf8(m.payload.get(..end).unwrap_or(&[]));
                match (host, u16::try_from(h.sender)) {
                    (Ok(host), Ok(port)) if !host.is_empty() && port != 0 => {
                        self.peer_udp = Some((host.to_owned(), port));
                        self.event(VrpnEvent::PeerUdp {
                            host: host.to_owned(),
                            port,
                        });
                    }
                    _ => self.reject(VrpnError::BadId {
                        what: "UDP description",
                        id: h.sender,
                    }),
                }
            }
            system::DISCONNECT => {
                self.state = State::Closed;
                self.event(VrpnEvent::Disconnected);
            }
            t if t < 0 => self.stats.skipped += 1, // log description and future system types
            t => {
                let Some(type_name) = self.remote_types.get(&t).cloned() else {
                    self.stats.unknown_type += 1;
                    return;
                };
                match type_name.as_str() {
                    types::POS_QUAT => self.on_pos_quat(m),
                    types::PING if self.config.role == Role::Server && self.config.answer_pings => {
                        self.on_ping(m)
                    }
                    _ => self.stats.skipped += 1,
                }
            }
        }
    }

    fn on_pos_quat(&mut self, m: RawMessage<'_>) {
        let Some(sender_name) = self.remote_senders.get(&m.header.sender).cloned() else {
            self.stats.unknown_sender += 1;
            return;
        };
        let pq = match PosQuat::decode(m.payload) {
            Ok(p) => p,
            Err(e) => return self.reject(e),
        };
        if let Some(field) = non_finite(&pq) {
            return self.reject(VrpnError::NonFinite {
                sender: sender_name,
                sensor: pq.sensor,
                field,
            });
        }
        self.stats.updates += 1;
        self.event(VrpnEvent::Update(TrackerUpdate {
            sender_name,
            sensor: pq.sensor,
            pos: pq.pos,
            quat: pq.quat,
            time: m.header.time,
        }));
    }

    fn on_ping(&mut self, m: RawMessage<'_>) {
        // A peer that pings without reading must not grow the outbox: past the cap, pings go
        // unanswered (the peer's liveness check will then complain, which is accurate).
        if self.outbox_bytes >= self.config.limits.max_outbox_bytes {
            self.stats.skipped += 1;
            return;
        }
        let Some(name) = self.remote_senders.get(&m.header.sender).cloned() else {
            self.stats.unknown_sender += 1;
            return;
        };
        let (Ok(sender), Ok(pong)) = (self.register_sender(&name), self.register_type(types::PONG))
        else {
            return;
        };
        // No clock here: the pong carries the ping's own timestamp.
        let msg = encode_message(m.header.time, sender, pong, &[]);
        self.queue(Channel::Tcp, msg);
    }

    /// Queues a Pos_Quat report from tracker `sender` (registered on first use).
    ///
    /// Refuses non-finite values, and refuses (rather than queues) when the outgoing queue is
    /// over its cap: a pose is only worth sending fresh, so the caller drops it.
    pub fn send_pos_quat(
        &mut self,
        time: VrpnTime,
        sender: &str,
        report: PosQuat,
    ) -> Result<(), VrpnError> {
        self.check_alive()?;
        if self.state != State::Established {
            return Err(VrpnError::NotEstablished);
        }
        if let Some(field) = non_finite(&report) {
            return Err(VrpnError::NonFinite {
                sender: sender.to_owned(),
                sensor: report.sensor,
                field,
            });
        }
        let cap = self.config.limits.max_outbox_bytes;
        if self.outbox_bytes >= cap {
            return Err(VrpnError::Backpressure { cap });
        }
        let s = self.register_sender(sender)?;
        let t = self.register_type(types::POS_QUAT)?;
        let msg = encode_message(time, s, t, &report.encode());
        let channel = if self.config.prefer_udp && self.peer_udp.is_some() {
            Channel::Udp
        } else {
            Channel::Tcp
        };
        self.queue(channel, msg);
        Ok(())
    }

    /// Queues a disconnect message; the caller closes the stream after sending it.
    pub fn close(&mut self) {
        if self.is_established() {
            let m = encode_message(VrpnTime::default(), 0, system::DISCONNECT, &[]);
            self.queue(Channel::Tcp, m);
            self.state = State::Closed;
        }
    }

    /// The next bytes to send. TCP transmits must be written in order.
    pub fn poll_transmit(&mut self) -> Option<Transmit> {
        let t = self.outbox.pop_front()?;
        self.outbox_bytes = self.outbox_bytes.saturating_sub(t.bytes.len());
        Some(t)
    }

    pub fn poll_event(&mut self) -> Option<VrpnEvent> {
        self.events.pop_front()
    }
}

fn non_finite(p: &PosQuat) -> Option<&'static str> {
    if !p.pos.iter().all(|v| v.is_finite()) {
        Some("position")
    } else if !p.quat.iter().all(|v| v.is_finite()) {
        Some("quaternion")
    } else {
        None
    }
}
