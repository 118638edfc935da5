//! The acked radio link to one Crazyflie: Safelink sequencing, ack filtering, link-loss
//! detection and link statistics, as a sans-IO state machine.
//!
//! The dongle is always the transmitter and downlink data only travels in ack payloads, so the
//! link is a strict alternation: [`Safelink::poll_transmit`] gives the exact bytes to put on the
//! air, the caller does one transfer, and reports what came back with [`Safelink::handle_ack`],
//! which returns the accepted downlink packet, if any. The caller hands over one uplink packet at
//! a time with [`Safelink::send`]; when nothing is waiting, `poll_transmit` produces a null poll
//! (`0xFF`) so the Crazyflie gets a chance to answer.
//!
//! # Why Safelink
//! An ESB ack payload is consumed by the Crazyflie even when the ack is lost in the air, and an
//! uplink packet whose ack is lost is sent again. Without sequencing, downlink packets vanish and
//! uplink packets are duplicated. Safelink puts one sequence bit per direction in header bits 3
//! (up) and 2 (down); the whole exchange is in `docs/crtp.md`, "The radio link and Safelink".
//!
//! # Invariants
//! - After a transfer that was not acked, the next transfer is the **same bytes**, whatever was
//!   queued meanwhile. With Safelink this is required, not merely polite: if the Crazyflie did
//!   receive the packet, a different packet carrying the same up bit would be taken for the
//!   duplicate and dropped.
//! - At most one uplink packet waits ([`Safelink::send`] refuses a second) and at most one is in
//!   flight; the event queue holds lifecycle events only, of which at most two ever occur. Nothing
//!   grows without bound.
//! - No clock: every input that depends on time takes a [`Timestamp`].
//! - Nothing here panics, whatever the acks contain.
//!
//! Broadcast (no-ack) transfers bypass this machine entirely: they are never acked and carry
//! no sequence bits.

use arrayvec::ArrayVec;
use core::time::Duration;

use crate::header::MAX_PACKET;
use crate::uri::RadioUri;

/// A radio frame: 1–32 bytes, header first.
pub type Frame = ArrayVec<u8, MAX_PACKET>;

/// The Safelink enable request; the Crazyflie echoes it in the ack when it agrees.
pub const SAFELINK_ENABLE: [u8; 3] = [0xFF, 0x05, 0x01];
/// The Safelink disable request.
pub const SAFELINK_DISABLE: [u8; 3] = [0xFF, 0x05, 0x00];
/// The null packet the host sends to poll for downlink data.
pub const NULL_POLL: u8 = 0xFF;

/// Bit 3 of the header: the uplink sequence bit.
const UP_BIT: u8 = 0x08;
/// Bit 2 of the header: the downlink sequence bit.
const DOWN_BIT: u8 = 0x04;
/// Everything in the header but the link bits.
const NOT_LINK_BITS: u8 = 0xF3;
/// Samples in the link-quality window (cflib's 100).
const QUALITY_WINDOW: usize = 100;
/// Out-of-band downlink command in an empty ack: `null 01 rssi [...]` (reference §4.2).
const OOB_RSSI: u8 = 0x01;

/// A point in time, in microseconds since an epoch of the caller's choosing (the same for
/// every call on one link).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Default)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct Timestamp(u64);

impl Timestamp {
    pub const fn from_micros(us: u64) -> Timestamp {
        Timestamp(us)
    }
    pub const fn from_millis(ms: u64) -> Timestamp {
        Timestamp(ms.saturating_mul(1000))
    }
    pub const fn as_micros(self) -> u64 {
        self.0
    }
    /// Time from `earlier` to `self`, zero if `earlier` is later.
    pub const fn saturating_since(self, earlier: Timestamp) -> Duration {
        Duration::from_micros(self.0.saturating_sub(earlier.0))
    }
    /// `self + d`, saturating at the end of time.
    pub fn saturating_add(self, d: Duration) -> Timestamp {
        let us = u64::try_from(d.as_micros()).unwrap_or(u64::MAX);
        Timestamp(self.0.saturating_add(us))
    }
}

/// When to declare the link lost. Either criterion (or both, or neither) may be enabled.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct LinkLossConfig {
    /// Lost after this many consecutive transfers without an ack (cflib: 100).
    pub max_consecutive_failures: Option<u32>,
    /// Lost after this long without any ack (crazyflie-link-rs: 1000 ms; also the firmware's
    /// `RADIO_ACTIVITY_TIMEOUT_MS`, after which the Crazyflie stops its log blocks anyway).
    pub max_silence: Option<Duration>,
}

impl Default for LinkLossConfig {
    fn default() -> Self {
        LinkLossConfig {
            max_consecutive_failures: Some(100),
            max_silence: Some(Duration::from_millis(1000)),
        }
    }
}

/// How one acked link behaves.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct LinkConfig {
    /// Run the Safelink handshake and sequence every packet.
    pub safelink: bool,
    /// Without Safelink: drop empty acks and null packets instead of handing them out. (With
    /// Safelink, null packets are always dropped; they only carry sequence bits.)
    pub ack_filter: bool,
    /// Total handshake attempts before giving up (the reference's 10).
    pub handshake_attempts: u8,
    pub loss: LinkLossConfig,
}

impl Default for LinkConfig {
    fn default() -> Self {
        LinkConfig {
            safelink: true,
            ack_filter: true,
            handshake_attempts: 10,
            loss: LinkLossConfig::default(),
        }
    }
}

impl LinkConfig {
    /// The link options of a radio URI, other settings at their defaults.
    pub fn from_uri(uri: &RadioUri) -> LinkConfig {
        LinkConfig {
            safelink: uri.safelink(),
            ack_filter: uri.ack_filter(),
            ..LinkConfig::default()
        }
    }
}

/// What came back from one transfer, whatever the transport (USB legacy or inline mode, or a
/// simulated radio).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Ack {
    /// An ack was received. When false, `payload` is ignored.
    pub acked: bool,
    /// Retransmissions the radio needed (status bits 4–7), 0–15.
    pub retries: u8,
    /// The ack payload, 0–32 bytes.
    pub payload: Frame,
}

impl Ack {
    /// No ack came back.
    pub fn lost() -> Ack {
        Ack {
            acked: false,
            retries: 0,
            payload: Frame::new(),
        }
    }

    /// An ack carrying `payload` (at most 32 bytes; longer is cut, as no radio can deliver it).
    pub fn received(retries: u8, payload: &[u8]) -> Ack {
        let mut p = Frame::new();
        p.extend(payload.iter().copied().take(MAX_PACKET));
        Ack {
            acked: true,
            retries,
            payload: p,
        }
    }
}

/// What a transfer carries.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(rename_all = "snake_case"))]
pub enum TransmitKind {
    /// The Safelink enable request.
    Handshake,
    /// A packet handed to [`Safelink::send`].
    Data,
    /// A null packet, sent only to collect downlink data.
    Poll,
}

/// Bytes to put on the air now, followed by one [`Safelink::handle_ack`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Transmit {
    pub bytes: Frame,
    pub kind: TransmitKind,
    /// How many times these exact bytes have been handed out before (0 on the first try).
    pub resends: u32,
}

/// Why the link was declared lost.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(rename_all = "snake_case"))]
pub enum LossReason {
    /// [`LinkLossConfig::max_consecutive_failures`] transfers in a row were not acked.
    ConsecutiveFailures,
    /// No ack for [`LinkLossConfig::max_silence`].
    Silence,
}

/// Where the link is in its life.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(tag = "state", rename_all = "snake_case"))]
pub enum LinkState {
    /// Sending the enable request; `attempts` have been answered (or not) so far.
    Handshaking { attempts: u8 },
    /// Exchanging packets.
    Connected,
    /// The Crazyflie never echoed the enable request (old nRF firmware, or nobody there).
    /// Terminal: reconnect, possibly with `safelink=0`.
    HandshakeFailed,
    /// Terminal: reconnect.
    Lost { reason: LossReason },
}

impl LinkState {
    /// No more transfers will be produced.
    pub fn is_terminal(self) -> bool {
        matches!(self, LinkState::HandshakeFailed | LinkState::Lost { .. })
    }
}

/// A change of [`LinkState`] the caller should hear about.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(tag = "event", rename_all = "snake_case"))]
pub enum LinkEvent {
    /// The handshake succeeded, or (without Safelink) the first ack arrived.
    Connected,
    HandshakeFailed,
    Lost {
        reason: LossReason,
    },
}

/// Why [`Safelink::send`] refused a packet.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum SendError {
    /// A packet is already waiting or in flight; wait until [`Safelink::can_send`].
    #[error("a packet is already waiting to be sent")]
    Busy,
    #[error("empty packet: no header byte")]
    Empty,
    #[error("packet too long: {len} bytes, at most {MAX_PACKET}")]
    TooLong { len: usize },
    /// The link is lost or the handshake failed.
    #[error("link closed")]
    Closed,
}

/// Counters since the link was created.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct LinkStats {
    /// Transfers reported through [`Safelink::handle_ack`].
    pub transfers: u64,
    pub acks: u64,
    pub failures: u64,
    /// Sum of the radio's retransmissions over acked transfers (status bits 4–7).
    pub retries: u64,
    /// Transfers that repeated the previous bytes because it was not acked.
    pub resends: u64,
    /// Uplink packets from [`Safelink::send`] that were acked.
    pub uplink_delivered: u64,
    /// Downlink packets handed out.
    pub downlink_accepted: u64,
    /// Ack payloads discarded as Safelink repeats.
    pub downlink_repeats: u64,
    /// Empty or null acks dropped.
    pub empty_acks: u64,
    /// Empty or null acks in a row, most recent run (a scheduler can back off polling on it).
    pub consecutive_empty_acks: u32,
    pub consecutive_failures: u32,
    /// `handle_ack` calls with nothing in flight (a caller bug; counted, not fatal).
    pub unexpected_acks: u64,
    /// Uplink RSSI, |dBm|, from the latest `null 01 rssi` ack (nRF builds with RSSI acks).
    pub rssi_dbm: Option<u8>,
    /// Percent, 0–100: mean over the last 100 transfers of `(10 − retries) × 10`, a lost
    /// transfer counting 0. `None` before the first transfer.
    pub link_quality: Option<f32>,
}

/// Fixed window of link-quality samples.
#[derive(Debug, Clone, PartialEq, Eq)]
struct QualityWindow {
    samples: [u8; QUALITY_WINDOW],
    next: usize,
    len: usize,
    sum: u32,
}

impl QualityWindow {
    fn new() -> Self {
        QualityWindow {
            samples: [0; QUALITY_WINDOW],
            next: 0,
            len: 0,
            sum: 0,
        }
    }

    fn push(&mut self, sample: u8) {
        if let Some(slot) = self.samples.get_mut(self.next) {
            if self.len == QUALITY_WINDOW {
                self.sum -= u32::from(*slot);
            } else {
                self.len += 1;
            }
            *slot = sample;
            self.sum += u32::from(sample);
        }
        self.next = (self.next + 1) % QUALITY_WINDOW;
    }

    fn mean(&self) -> Option<f32> {
        (self.len > 0).then(|| self.sum as f32 / self.len as f32)
    }
}

#[derive(Debug, Clone, PartialEq, Eq)]
struct InFlight {
    bytes: Frame,
    kind: TransmitKind,
    /// Times handed out by `poll_transmit`.
    sent: u32,
}

/// The acked link to one Crazyflie. See the module docs.
#[derive(Debug, Clone, PartialEq)]
pub struct Safelink {
    config: LinkConfig,
    state: LinkState,
    up: bool,
    down: bool,
    pending: Option<Frame>,
    in_flight: Option<InFlight>,
    /// The last ack, or creation: silence is measured from here.
    last_ack_at: Timestamp,
    events: ArrayVec<LinkEvent, 4>,
    stats: LinkStats,
    quality: QualityWindow,
}

impl Safelink {
    /// A new link, created at `now`. With Safelink it starts with the handshake; without, it
    /// starts polling at once.
    pub fn new(config: LinkConfig, now: Timestamp) -> Safelink {
        // Without Safelink there is nothing to negotiate; `Connected` is announced at the first
        // ack, so that the caller learns that someone is there.
        let state = if config.safelink {
            LinkState::Handshaking { attempts: 0 }
        } else {
            LinkState::Connected
        };
        Safelink {
            config,
            state,
            up: false,
            down: false,
            pending: None,
            in_flight: None,
            last_ack_at: now,
            events: ArrayVec::new(),
            stats: LinkStats::default(),
            quality: QualityWindow::new(),
        }
    }

    pub fn config(&self) -> &LinkConfig {
        &self.config
    }

    pub fn state(&self) -> LinkState {
        self.state
    }

    /// Counters and link quality.
    pub fn stats(&self) -> LinkStats {
        LinkStats {
            link_quality: self.quality.mean(),
            ..self.stats
        }
    }

    /// Whether [`Safelink::send`] would take a packet now: nothing is waiting, no data packet
    /// is in flight, and the link is not closed.
    pub fn can_send(&self) -> bool {
        !self.state.is_terminal()
            && self.pending.is_none()
            && !matches!(&self.in_flight, Some(f) if f.kind == TransmitKind::Data)
    }

    /// Whether an uplink packet is waiting or in flight (a scheduler polls less when idle).
    pub fn has_uplink(&self) -> bool {
        self.pending.is_some() || matches!(&self.in_flight, Some(f) if f.kind == TransmitKind::Data)
    }

    /// Hand over the next uplink packet (header first, 1–32 bytes). The link bits of the
    /// header are overwritten when Safelink is on.
    pub fn send(&mut self, packet: &[u8]) -> Result<(), SendError> {
        if self.state.is_terminal() {
            return Err(SendError::Closed);
        }
        if packet.is_empty() {
            return Err(SendError::Empty);
        }
        if packet.len() > MAX_PACKET {
            return Err(SendError::TooLong { len: packet.len() });
        }
        if !self.can_send() {
            return Err(SendError::Busy);
        }
        let mut frame = Frame::new();
        frame.extend(packet.iter().copied());
        self.pending = Some(frame);
        Ok(())
    }

    /// The bytes to put on the air now, or `None` once the link is closed. Calling it again
    /// before [`Safelink::handle_ack`] returns the same bytes (counted as a resend).
    pub fn poll_transmit(&mut self) -> Option<Transmit> {
        if self.state.is_terminal() {
            return None;
        }
        if self.in_flight.is_none() {
            self.in_flight = Some(self.next_in_flight());
        }
        let f = self.in_flight.as_mut()?;
        let resends = f.sent;
        f.sent = f.sent.saturating_add(1);
        if resends > 0 {
            self.stats.resends += 1;
        }
        Some(Transmit {
            bytes: f.bytes.clone(),
            kind: f.kind,
            resends,
        })
    }

    fn next_in_flight(&mut self) -> InFlight {
        if let LinkState::Handshaking { .. } = self.state {
            let mut bytes = Frame::new();
            bytes.extend(SAFELINK_ENABLE);
            return InFlight {
                bytes,
                kind: TransmitKind::Handshake,
                sent: 0,
            };
        }
        let (mut bytes, kind) = match self.pending.take() {
            Some(p) => (p, TransmitKind::Data),
            None => {
                let mut p = Frame::new();
                p.push(NULL_POLL);
                (p, TransmitKind::Poll)
            }
        };
        if self.config.safelink {
            if let Some(h) = bytes.first_mut() {
                *h = (*h & NOT_LINK_BITS)
                    | if self.up { UP_BIT } else { 0 }
                    | if self.down { DOWN_BIT } else { 0 };
            }
        }
        InFlight {
            bytes,
            kind,
            sent: 0,
        }
    }

    /// Report the outcome of the transfer of the last [`Transmit`]. Returns the downlink packet
    /// the ack carried, if it is new data: Safelink repeats, and null or empty acks (always with
    /// Safelink, with `ack_filter` without), are not returned. With Safelink the returned header
    /// has its link bits cleared.
    pub fn handle_ack(&mut self, now: Timestamp, ack: &Ack) -> Option<Frame> {
        if self.state.is_terminal() {
            return None;
        }
        let Some(flight) = self.in_flight.take() else {
            self.stats.unexpected_acks += 1;
            return None;
        };
        self.stats.transfers += 1;

        if !ack.acked {
            self.quality.push(0);
            self.stats.failures += 1;
            self.stats.consecutive_failures = self.stats.consecutive_failures.saturating_add(1);
            if let LinkState::Handshaking { attempts } = self.state {
                self.handshake_attempt_failed(attempts);
            } else {
                // Same bytes next time: see the module invariants.
                self.in_flight = Some(flight);
            }
            self.check_loss(now);
            return None;
        }

        self.quality
            .push(10u8.saturating_sub(ack.retries).saturating_mul(10));
        self.stats.acks += 1;
        self.stats.retries += u64::from(ack.retries);
        self.stats.consecutive_failures = 0;
        self.last_ack_at = now;

        if let LinkState::Handshaking { attempts } = self.state {
            if ack.payload.as_slice() == SAFELINK_ENABLE {
                // The Crazyflie reset its counters to 1/1; ours start at 0/0 so that the first
                // packet in each direction counts as new.
                self.up = false;
                self.down = false;
                self.set_state(LinkState::Connected, LinkEvent::Connected);
            } else {
                // An old nRF firmware acks but does not echo; whatever it sent is not
                // sequenced and is dropped with the attempt.
                self.handshake_attempt_failed(attempts);
            }
            return None;
        }

        if !self.config.safelink && self.stats.acks == 1 {
            self.push_event(LinkEvent::Connected);
        }
        if flight.kind == TransmitKind::Data {
            self.stats.uplink_delivered += 1;
        }

        let mut payload = ack.payload.clone();
        if self.config.safelink {
            self.up = !self.up;
            let Some(&first) = payload.first() else {
                self.count_empty();
                return None;
            };
            if ((first & DOWN_BIT) != 0) != self.down {
                self.stats.downlink_repeats += 1;
                return None;
            }
            self.down = !self.down;
            if is_null(first) {
                self.note_null(&payload);
                return None;
            }
            if let Some(h) = payload.first_mut() {
                *h &= NOT_LINK_BITS;
            }
        } else {
            match payload.first() {
                None => {
                    self.count_empty();
                    return None;
                }
                Some(&first) if is_null(first) => {
                    self.note_null(&payload);
                    if self.config.ack_filter {
                        return None;
                    }
                }
                Some(_) => {}
            }
        }
        self.stats.consecutive_empty_acks = 0;
        self.stats.downlink_accepted += 1;
        Some(payload)
    }

    /// Check the silence deadline without a transfer (e.g. when the USB transfer itself failed
    /// or the scheduler had nothing to do).
    pub fn handle_timeout(&mut self, now: Timestamp) {
        if !self.state.is_terminal() {
            self.check_loss(now);
        }
    }

    /// When [`Safelink::handle_timeout`] should next be called, if ever.
    pub fn poll_timeout(&self) -> Option<Timestamp> {
        if self.state.is_terminal() {
            return None;
        }
        self.config
            .loss
            .max_silence
            .map(|d| self.last_ack_at.saturating_add(d))
    }

    /// The next lifecycle event, oldest first.
    pub fn poll_event(&mut self) -> Option<LinkEvent> {
        if self.events.is_empty() {
            None
        } else {
            Some(self.events.remove(0))
        }
    }

    fn handshake_attempt_failed(&mut self, attempts: u8) {
        let attempts = attempts.saturating_add(1);
        if attempts >= self.config.handshake_attempts {
            self.set_state(LinkState::HandshakeFailed, LinkEvent::HandshakeFailed);
        } else {
            self.state = LinkState::Handshaking { attempts };
        }
    }

    fn check_loss(&mut self, now: Timestamp) {
        let loss = self.config.loss;
        let reason = if loss
            .max_consecutive_failures
            .is_some_and(|n| self.stats.consecutive_failures >= n)
        {
            Some(LossReason::ConsecutiveFailures)
        } else if loss
            .max_silence
            .is_some_and(|d| now.saturating_since(self.last_ack_at) >= d)
        {
            Some(LossReason::Silence)
        } else {
            None
        };
        if let Some(reason) = reason {
            self.set_state(LinkState::Lost { reason }, LinkEvent::Lost { reason });
        }
    }

    fn set_state(&mut self, state: LinkState, event: LinkEvent) {
        self.state = state;
        if state.is_terminal() {
            // Nothing more goes on the air; what was waiting is dropped with the link.
            self.in_flight = None;
            self.pending = None;
        }
        self.push_event(event);
    }

    fn push_event(&mut self, event: LinkEvent) {
        // At most two events happen in a link's life (Connected, then a terminal one), so the
        // queue cannot fill; if it somehow did, the oldest is least useful.
        if self.events.is_full() {
            self.events.remove(0);
        }
        self.events.push(event);
    }

    fn count_empty(&mut self) {
        self.stats.empty_acks += 1;
        self.stats.consecutive_empty_acks = self.stats.consecutive_empty_acks.saturating_add(1);
    }

    fn note_null(&mut self, payload: &[u8]) {
        self.count_empty();
        if let [_, OOB_RSSI, rssi, ..] = payload {
            self.stats.rssi_dbm = Some(*rssi);
        }
    }
}

/// The Crazyflie's side of Safelink: what its radio chip (the nRF51) does with each packet
/// that reaches it, for the simulated and emulated Crazyflies that answer [`Safelink`].
///
/// The rules (`docs/crtp.md`, "The radio link and Safelink"): `FF 05 01` / `FF 05 00` turn
/// Safelink on or off, are echoed as the ack and restart both bits at 1. With Safelink on, an
/// uplink packet is new only if its up bit differs from the last new one's, and the ack
/// payload moves on to the next downlink packet only if the down bit differs from the last
/// one's (otherwise the last ack is repeated, since the host did not get it); the ack is
/// stamped with the down bit. With Safelink off every packet is new and every ack moves on.
///
/// The caller owns the downlink queue: [`Responder::handle_packet`] says what to do with a
/// packet, [`Responder::set_next_ack`] stamps the frame the caller picks as the next ack, and
/// [`Responder::last_ack`] is what goes back in the ack (the last one until the host has it).
/// No state grows.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Responder {
    enabled: bool,
    up: bool,
    down: bool,
    last_ack: Frame,
}

impl Default for Responder {
    fn default() -> Self {
        Responder::new()
    }
}

/// What [`Responder::handle_packet`] found in one packet.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Received {
    /// An empty packet, or one longer than a radio frame (which no radio carries): nothing
    /// changes and the last ack is repeated.
    Empty,
    /// Safelink's enable or disable request: the ack ([`Responder::last_ack`]) is now these
    /// same bytes.
    Control,
    /// A data packet or a null poll.
    Packet {
        /// The host got the last ack: the next ack is the next downlink packet (or the null
        /// `F3` when none waits), handed to [`Responder::set_next_ack`]. Otherwise the last
        /// ack is repeated.
        next_ack: bool,
        uplink: Uplink,
    },
}

/// What a packet brings up the link.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Uplink {
    /// A new CRTP packet, its link bits cleared: deliver it.
    Packet(Frame),
    /// A new null poll: no data.
    Poll,
    /// A data packet already delivered (its ack was lost): drop it.
    Duplicate,
    /// A null poll repeated: nothing.
    RepeatedPoll,
}

impl Responder {
    /// Safelink off, both bits at 1, no ack yet (the state after a reset).
    pub const fn new() -> Responder {
        Responder {
            enabled: false,
            up: true,
            down: true,
            last_ack: Frame::new_const(),
        }
    }

    /// What the ack of the packet just handled carries.
    pub fn last_ack(&self) -> &Frame {
        &self.last_ack
    }

    /// Whether Safelink is on.
    pub const fn enabled(&self) -> bool {
        self.enabled
    }

    /// One packet that reached the radio chip.
    pub fn handle_packet(&mut self, bytes: &[u8]) -> Received {
        let Some((&h, rest)) = bytes.split_first() else {
            return Received::Empty;
        };
        if bytes.len() > MAX_PACKET {
            return Received::Empty;
        }
        if is_null(h) {
            if let [0x05, on] = rest {
                self.enabled = *on != 0;
                self.up = true;
                self.down = true;
                self.last_ack = bytes.iter().copied().collect();
                return Received::Control;
            }
        }
        let bit_up = h & UP_BIT != 0;
        let bit_down = h & DOWN_BIT != 0;
        let next_ack = !self.enabled || bit_down != self.down;
        if next_ack {
            self.down = bit_down;
        }
        let new = !self.enabled || bit_up != self.up;
        if new {
            self.up = bit_up;
        }
        let uplink = match (new, is_null(h)) {
            (true, true) => Uplink::Poll,
            (true, false) => {
                let mut f: Frame = bytes.iter().copied().collect();
                if let Some(b) = f.first_mut() {
                    *b &= NOT_LINK_BITS;
                }
                Uplink::Packet(f)
            }
            (false, true) => Uplink::RepeatedPoll,
            (false, false) => Uplink::Duplicate,
        };
        Received::Packet { next_ack, uplink }
    }

    /// Makes `frame` the ack from now on, marked with the current down bit (with Safelink on;
    /// off, the frame goes out as it is).
    pub fn set_next_ack(&mut self, mut frame: Frame) {
        if self.enabled {
            if let Some(b) = frame.first_mut() {
                *b = (*b & NOT_LINK_BITS) | if self.down { DOWN_BIT } else { 0 };
            }
        }
        self.last_ack = frame;
    }
}

/// A null header: port 15 channel 3, whatever the link bits.
fn is_null(header: u8) -> bool {
    header & NOT_LINK_BITS == NOT_LINK_BITS
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn t(ms: u64) -> Timestamp {
        Timestamp::from_millis(ms)
    }

    fn frame(b: &[u8]) -> Frame {
        b.iter().copied().collect()
    }

    /// A Crazyflie: a [`Responder`] in front of a downlink queue.
    #[derive(Debug)]
    struct FakeCrazyflie {
        nrf: Responder,
        delivered: Vec<Vec<u8>>,
        downlink: std::collections::VecDeque<Vec<u8>>,
    }

    impl FakeCrazyflie {
        fn new(downlink: Vec<Vec<u8>>) -> Self {
            FakeCrazyflie {
                nrf: Responder::new(),
                delivered: vec![],
                downlink: downlink.into(),
            }
        }

        /// The ack payload for a received packet.
        fn receive(&mut self, pk: &[u8]) -> Vec<u8> {
            if let Received::Packet { next_ack, uplink } = self.nrf.handle_packet(pk) {
                if let Uplink::Packet(f) = uplink {
                    self.delivered.push(f.to_vec());
                }
                if next_ack {
                    let next = self.downlink.pop_front().unwrap_or_else(|| vec![0xF3]);
                    self.nrf.set_next_ack(frame(&next));
                }
            }
            self.nrf.last_ack().to_vec()
        }
    }

    #[test]
    fn responder_echoes_control_and_restarts_its_bits() {
        let mut nrf = Responder::new();
        assert_eq!(nrf.handle_packet(&[]), Received::Empty);
        assert_eq!(nrf.handle_packet(&[0x30; MAX_PACKET + 1]), Received::Empty);
        assert_eq!(nrf.handle_packet(&SAFELINK_ENABLE), Received::Control);
        assert!(nrf.enabled());
        assert_eq!(nrf.last_ack().as_slice(), SAFELINK_ENABLE, "echoed");
        // Bits restart at 1/1: a packet with up = 1 is a repeat, one with up = 0 is new.
        assert_eq!(
            nrf.handle_packet(&[0x3C, 7]),
            Received::Packet {
                next_ack: false,
                uplink: Uplink::Duplicate
            }
        );
        assert_eq!(
            nrf.handle_packet(&[0x30, 7]),
            Received::Packet {
                next_ack: true,
                uplink: Uplink::Packet(frame(&[0x30, 7]))
            }
        );
        nrf.set_next_ack(frame(&[0xF7]));
        assert_eq!(nrf.last_ack().as_slice(), [0xF3], "down bit 0");
        assert_eq!(nrf.handle_packet(&SAFELINK_DISABLE), Received::Control);
        assert!(!nrf.enabled());
        // A 3-byte null packet that is not `FF 05 xx` is a poll, not a control request.
        assert_eq!(
            nrf.handle_packet(&[0xFF, 0x06, 0x01]),
            Received::Packet {
                next_ack: true,
                uplink: Uplink::Poll
            }
        );
    }

    #[test]
    fn responder_without_safelink_takes_everything_and_stamps_nothing() {
        let mut nrf = Responder::new();
        for _ in 0..2 {
            assert_eq!(
                nrf.handle_packet(&[0x3C, 1]),
                Received::Packet {
                    next_ack: true,
                    uplink: Uplink::Packet(frame(&[0x30, 1]))
                }
            );
        }
        nrf.set_next_ack(frame(&[0x54, 9]));
        assert_eq!(nrf.last_ack().as_slice(), [0x54, 9], "sent as it is");
    }

    #[test]
    fn responder_repeats_on_unchanged_bits() {
        let mut nrf = Responder::new();
        nrf.handle_packet(&SAFELINK_ENABLE);
        // up 0, down 0: new packet, next ack (stamped down = 0).
        let first = nrf.handle_packet(&[0x30, 1]);
        assert_eq!(
            first,
            Received::Packet {
                next_ack: true,
                uplink: Uplink::Packet(frame(&[0x30, 1]))
            }
        );
        // The same bits again (the host lost the ack): a duplicate, and the ack repeats.
        assert_eq!(
            nrf.handle_packet(&[0x30, 1]),
            Received::Packet {
                next_ack: false,
                uplink: Uplink::Duplicate
            }
        );
        // A null poll with up 1, down 1: new poll, next ack stamped down = 1.
        assert_eq!(
            nrf.handle_packet(&[0xFF]),
            Received::Packet {
                next_ack: true,
                uplink: Uplink::Poll
            }
        );
        nrf.set_next_ack(frame(&[0x50, 9]));
        assert_eq!(nrf.last_ack().as_slice(), [0x54, 9]);
        assert_eq!(
            nrf.handle_packet(&[0xFF]),
            Received::Packet {
                next_ack: false,
                uplink: Uplink::RepeatedPoll
            }
        );
    }

    fn connect(now: Timestamp) -> Safelink {
        let mut link = Safelink::new(LinkConfig::default(), now);
        let tx = link.poll_transmit().expect("handshake");
        assert_eq!(tx.bytes.as_slice(), SAFELINK_ENABLE);
        assert_eq!(tx.kind, TransmitKind::Handshake);
        assert_eq!(
            link.handle_ack(now, &Ack::received(0, &SAFELINK_ENABLE)),
            None
        );
        assert_eq!(link.state(), LinkState::Connected);
        assert_eq!(link.poll_event(), Some(LinkEvent::Connected));
        link
    }

    #[test]
    fn stamps_bits_and_toggles_up() {
        let mut link = connect(t(0));
        link.send(&[0x3C, 1, 2]).expect("send");
        let tx = link.poll_transmit().expect("tx");
        // up = 0, down = 0: bits 2-3 cleared from cflib's 0b11.
        assert_eq!(tx.bytes.as_slice(), &[0x30, 1, 2]);
        assert_eq!(tx.kind, TransmitKind::Data);
        // Downlink stamped with down = 0 is new.
        let got = link.handle_ack(t(1), &Ack::received(0, &[0x50, 9]));
        assert_eq!(got, Some(frame(&[0x50, 9])));
        // Next packet: up = 1, down = 1.
        let tx = link.poll_transmit().expect("poll");
        assert_eq!(tx.bytes.as_slice(), &[0xFF]);
        assert_eq!(tx.kind, TransmitKind::Poll);
        link.send(&[0x3C]).expect("send while a poll is in flight");
        assert_eq!(link.handle_ack(t(2), &Ack::received(0, &[0xF7])), None);
        let tx = link.poll_transmit().expect("tx");
        // up = 0 again, down = 0 again.
        assert_eq!(tx.bytes.as_slice(), &[0x30]);
    }

    #[test]
    fn lost_ack_resends_same_bytes() {
        let mut link = connect(t(0));
        link.send(&[0x2D, 7]).expect("send");
        let first = link.poll_transmit().expect("tx");
        assert_eq!(link.handle_ack(t(1), &Ack::lost()), None);
        // Something else queued meanwhile must not jump ahead.
        assert_eq!(link.send(&[0x3C]), Err(SendError::Busy));
        let again = link.poll_transmit().expect("tx");
        assert_eq!(again.bytes, first.bytes);
        assert_eq!(again.resends, 1);
        assert_eq!(link.stats().resends, 1);
        // A lost poll is also repeated verbatim, even with data waiting.
        let _ = link.handle_ack(t(2), &Ack::received(0, &[0xF3]));
        let poll = link.poll_transmit().expect("poll");
        assert_eq!(poll.kind, TransmitKind::Poll);
        link.handle_ack(t(3), &Ack::lost());
        link.send(&[0x3C]).expect("slot free");
        assert_eq!(link.poll_transmit().map(|t| t.bytes), Some(poll.bytes));
    }

    #[test]
    fn lost_ack_is_not_a_double_write() {
        // The Crazyflie gets the packet but its ack is lost: the resend carries the same up
        // bit, so the Crazyflie recognises it and the write happens once.
        let mut cf = FakeCrazyflie::new(vec![vec![0x20, 0xAA]]);
        let mut link = Safelink::new(LinkConfig::default(), t(0));
        let hs = link.poll_transmit().expect("handshake");
        link.handle_ack(t(0), &Ack::received(0, &cf.receive(&hs.bytes)));
        link.send(&[0x2E, 1, 0, 5]).expect("param write");
        let tx = link.poll_transmit().expect("tx");
        cf.receive(&tx.bytes);
        assert_eq!(link.handle_ack(t(1), &Ack::lost()), None);
        let again = link.poll_transmit().expect("resend");
        assert_eq!(again.bytes, tx.bytes);
        let reply = cf.receive(&again.bytes);
        // The downlink consumed by the lost ack is repeated and accepted exactly once.
        assert_eq!(
            link.handle_ack(t(2), &Ack::received(0, &reply)),
            Some(frame(&[0x20, 0xAA]))
        );
        assert_eq!(cf.delivered.len(), 1);
        assert_eq!(link.stats().uplink_delivered, 1);
    }

    #[test]
    fn duplicate_downlink_discarded() {
        let mut link = connect(t(0));
        link.poll_transmit();
        assert_eq!(
            link.handle_ack(t(1), &Ack::received(0, &[0x50, 1])),
            Some(frame(&[0x50, 1]))
        );
        // The Crazyflie missed our packet and repeats its previous ack (down bit 0); we now
        // expect down = 1.
        link.poll_transmit();
        assert_eq!(link.handle_ack(t(2), &Ack::received(0, &[0x50, 1])), None);
        assert_eq!(link.stats().downlink_repeats, 1);
        link.poll_transmit();
        assert_eq!(
            link.handle_ack(t(3), &Ack::received(0, &[0x54, 2])),
            Some(frame(&[0x50, 2])),
            "link bits cleared"
        );
    }

    #[test]
    fn handshake_retry_limit() {
        let mut link = Safelink::new(LinkConfig::default(), t(0));
        for i in 0..10 {
            let tx = link.poll_transmit().expect("attempt");
            assert_eq!(tx.bytes.as_slice(), SAFELINK_ENABLE, "attempt {i}");
            // Half lost, half acked by something that does not echo.
            let ack = if i % 2 == 0 {
                Ack::lost()
            } else {
                Ack::received(0, &[0xF3])
            };
            assert_eq!(link.handle_ack(t(i), &ack), None);
        }
        assert_eq!(link.state(), LinkState::HandshakeFailed);
        assert_eq!(link.poll_event(), Some(LinkEvent::HandshakeFailed));
        assert_eq!(link.poll_transmit(), None);
        assert_eq!(link.send(&[0x3C]), Err(SendError::Closed));
    }

    #[test]
    fn handshake_succeeds_on_a_later_attempt() {
        let mut link = Safelink::new(LinkConfig::default(), t(0));
        for i in 0..9 {
            link.poll_transmit();
            link.handle_ack(t(i), &Ack::lost());
        }
        link.poll_transmit();
        link.handle_ack(t(9), &Ack::received(1, &SAFELINK_ENABLE));
        assert_eq!(link.state(), LinkState::Connected);
    }

    #[test]
    fn link_loss_after_n_failures() {
        let cfg = LinkConfig {
            loss: LinkLossConfig {
                max_consecutive_failures: Some(100),
                max_silence: None,
            },
            ..LinkConfig::default()
        };
        let mut link = Safelink::new(cfg, t(0));
        link.poll_transmit();
        link.handle_ack(t(0), &Ack::received(0, &SAFELINK_ENABLE));
        link.poll_event();
        for i in 0..99 {
            assert!(link.poll_transmit().is_some());
            link.handle_ack(t(i), &Ack::lost());
            assert_eq!(link.state(), LinkState::Connected, "after {i}");
        }
        link.poll_transmit();
        link.handle_ack(t(200), &Ack::lost());
        let reason = LossReason::ConsecutiveFailures;
        assert_eq!(link.state(), LinkState::Lost { reason });
        assert_eq!(link.poll_event(), Some(LinkEvent::Lost { reason }));
        assert_eq!(link.poll_transmit(), None);
    }

    #[test]
    fn link_loss_after_silence() {
        let cfg = LinkConfig {
            safelink: false,
            ..LinkConfig::default()
        };
        let mut link = Safelink::new(cfg, t(0));
        link.poll_transmit();
        link.handle_ack(t(10), &Ack::received(0, &[0xF3]));
        assert_eq!(link.poll_timeout(), Some(t(1010)));
        link.handle_timeout(t(1009));
        assert_eq!(link.state(), LinkState::Connected);
        link.handle_timeout(t(1010));
        assert_eq!(
            link.state(),
            LinkState::Lost {
                reason: LossReason::Silence
            }
        );
        assert_eq!(link.poll_event(), Some(LinkEvent::Connected));
        assert!(matches!(link.poll_event(), Some(LinkEvent::Lost { .. })));
        assert_eq!(link.poll_timeout(), None);
    }

    #[test]
    fn ack_filter_without_safelink() {
        let mut cfg = LinkConfig {
            safelink: false,
            ..LinkConfig::default()
        };
        let mut link = Safelink::new(cfg, t(0));
        link.send(&[0x3C, 1]).expect("send");
        // No handshake and no stamping without Safelink.
        assert_eq!(
            link.poll_transmit().map(|t| t.bytes),
            Some(frame(&[0x3C, 1]))
        );
        assert_eq!(link.handle_ack(t(1), &Ack::received(0, &[])), None);
        link.poll_transmit();
        assert_eq!(link.handle_ack(t(2), &Ack::received(0, &[0xF3])), None);
        link.poll_transmit();
        assert_eq!(
            link.handle_ack(t(3), &Ack::received(0, &[0x0C, b'h'])),
            Some(frame(&[0x0C, b'h'])),
            "bits kept as received"
        );
        assert_eq!(link.stats().empty_acks, 2);

        cfg.ack_filter = false;
        let mut link = Safelink::new(cfg, t(0));
        link.poll_transmit();
        assert_eq!(
            link.handle_ack(t(1), &Ack::received(0, &[0xF3])),
            Some(frame(&[0xF3]))
        );
    }

    #[test]
    fn rssi_acks_and_quality() {
        let mut link = connect(t(0));
        link.poll_transmit();
        assert_eq!(
            link.handle_ack(t(1), &Ack::received(3, &[0xF3, 0x01, 42])),
            None
        );
        assert_eq!(link.stats().rssi_dbm, Some(42));
        link.poll_transmit();
        link.handle_ack(t(2), &Ack::lost());
        let s = link.stats();
        // Handshake (100), 3 retries (70), lost (0).
        assert_eq!(s.link_quality, Some(170.0 / 3.0));
        assert_eq!((s.acks, s.failures, s.retries), (2, 1, 3));
        // The window holds 100 samples.
        for i in 0..200 {
            link.poll_transmit();
            link.handle_ack(t(3 + i), &Ack::received(15, &[]));
        }
        assert_eq!(link.stats().link_quality, Some(0.0));
    }

    #[test]
    fn send_validation() {
        let mut link = connect(t(0));
        assert_eq!(link.send(&[]), Err(SendError::Empty));
        assert_eq!(link.send(&[0; 33]), Err(SendError::TooLong { len: 33 }));
        link.send(&[0x30]).expect("first");
        assert!(!link.can_send());
        assert_eq!(link.send(&[0x30]), Err(SendError::Busy));
        assert!(link.has_uplink());
        // An ack with nothing in flight is counted and ignored.
        let mut idle = connect(t(0));
        assert_eq!(idle.handle_ack(t(1), &Ack::received(0, &[0x50])), None);
        assert_eq!(idle.stats().unexpected_acks, 1);
    }

    #[cfg(feature = "serde")]
    #[test]
    fn config_serde_round_trip() {
        let c = LinkConfig::default();
        let j = serde_json::to_string(&c).expect("ser");
        assert_eq!(serde_json::from_str::<LinkConfig>(&j).ok(), Some(c));
    }

    proptest! {
        /// Over a lossy channel (packet or ack lost), every uplink packet is delivered exactly
        /// once and in order, and every downlink packet is handed out exactly once and in order.
        #[test]
        fn exactly_once_over_lossy_air(
            // 0: packet lost, 1: ack lost, 2: both arrive. The pattern repeats, and always
            // ends with a success so that the link makes progress.
            mut pattern in prop::collection::vec(0u8..3, 0..40),
            n_up in 0usize..20,
            n_down in 0usize..20,
        ) {
            pattern.push(2);
            let up: Vec<Vec<u8>> = (0..n_up).map(|i| vec![0x3C, i as u8]).collect();
            let down: Vec<Vec<u8>> = (0..n_down).map(|i| vec![0x50, i as u8]).collect();
            let mut cf = FakeCrazyflie::new(down.clone());
            let cfg = LinkConfig {
                handshake_attempts: u8::MAX,
                loss: LinkLossConfig { max_consecutive_failures: None, max_silence: None },
                ..LinkConfig::default()
            };
            let mut link = Safelink::new(cfg, t(0));
            let mut to_send = up.iter();
            let mut received = vec![];
            let mut steps = pattern.iter().cycle();
            for i in 0..5000u64 {
                if link.can_send() {
                    if let Some(p) = to_send.next() {
                        link.send(p).expect("can_send");
                    }
                }
                let tx = link.poll_transmit().expect("link stays up");
                let ack = match steps.next() {
                    Some(0) => Ack::lost(),
                    Some(1) => {
                        cf.receive(&tx.bytes);
                        Ack::lost()
                    }
                    _ => Ack::received(0, &cf.receive(&tx.bytes)),
                };
                if let Some(d) = link.handle_ack(t(i), &ack) {
                    received.push(d.to_vec());
                }
                let done = cf.delivered.len() >= up.len()
                    && received.len() >= down.len()
                    && !link.has_uplink();
                if done && to_send.len() == 0 {
                    break;
                }
            }
            let strip = |v: &[Vec<u8>]| -> Vec<Vec<u8>> {
                v.iter().map(|p| {
                    let mut p = p.clone();
                    p[0] &= NOT_LINK_BITS;
                    p
                }).collect()
            };
            prop_assert_eq!(strip(&cf.delivered), strip(&up));
            prop_assert_eq!(received, down);
        }

        #[test]
        fn arbitrary_acks_never_panic(
            acks in prop::collection::vec((any::<bool>(), any::<u8>(), prop::collection::vec(any::<u8>(), 0..40)), 0..200),
            safelink in any::<bool>(),
            ack_filter in any::<bool>(),
        ) {
            let cfg = LinkConfig { safelink, ack_filter, ..LinkConfig::default() };
            let mut link = Safelink::new(cfg, t(0));
            for (i, (acked, retries, payload)) in acks.iter().enumerate() {
                let _ = link.send(&[0x3C, i as u8]);
                let tx = link.poll_transmit();
                let ack = Ack { acked: *acked, retries: *retries, payload: payload.iter().copied().take(32).collect() };
                let got = link.handle_ack(t(i as u64), &ack);
                if let Some(g) = got {
                    prop_assert!(!g.is_empty());
                    if safelink { prop_assert_eq!(g[0] & !NOT_LINK_BITS, 0); }
                }
                if tx.is_none() { prop_assert!(link.state().is_terminal()); }
                let _ = link.stats();
            }
        }
    }
}
