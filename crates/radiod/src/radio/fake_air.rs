//! Fake Crazyflies on a simulated air, for tests and benches (feature `test-util`).
//!
//! [`FakeFleetAir`] is an [`Air`] full of [`FakeCf`]s: each acks, plays the nRF side of
//! Safelink, echoes port 10/11 requests and the link echo, emits log and computation downlink at
//! configurable rates, serves log/param TOCs, answers the protocol-version query and handles log
//! block control, and records everything it received so a test can assert on it. It has no
//! physics and no firmware: put it behind a [`super::sim::SimRadio`] to test the scheduler and the
//! sessions, not flight.
//!
//! # Why not `sim::crazyflie`
//! `radiod --sim`, the daemon's tests and the API tests fly `sim::crazyflie` (the C core in the
//! loop, physics at 1 kHz). The scheduler bench and the scheduler, session and network unit
//! tests use these fakes instead, for a measured reason and a functional one:
//! - **Cost.** A simulated vehicle costs 0.24–0.28 ms of CPU per simulated second (sim's
//!   `firmware` bench, 1 vehicle; 2.7–2.8 ms for 10). At the 1 400 radio operations per
//!   second of one Crazyradio, 24 vehicles add ≈ 24 × 0.26 ms / 1 400 ≈ 4.5 µs of physics per
//!   radio operation, as much as the scheduler's own 2.5–4.9 µs per action at 24 CFs (p50–p99 of
//!   the `core` table): the bench would measure the physics, not the scheduler. A fake costs
//!   no physics at all (the whole bench process, fakes included, is 1.6–6.5 µs per operation).
//!   Figures: `docs/BENCHMARKS.md`, sections "radiod scheduler" and "sim".
//! - **Observation.** The tests assert on what no firmware exposes: every delivered packet with
//!   its time, Safelink duplicates, positions by how they arrived, downlink at an exact rate,
//!   a TOC with a chosen CRC.
//!
//! Only built with `cfg(test)` or the `test-util` feature, which radiod's own tests and benches
//! turn on through a dev-dependency on the crate itself: the library a user links has no fakes.

use std::collections::{BTreeMap, VecDeque};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use crtp::message::Service;
use crtp::safelink::{Frame, Received, Responder, Uplink};
use crtp::thesis::{Computation, LocState, StateEncoding, TelemetryRecord};
use crtp::uri::{Address, DataRate, RadioChannel};

use super::sim::Air;

/// The CRTP header without Safelink's two link bits (the bits themselves are
/// `crtp::safelink::Responder`'s).
const NOT_LINK_BITS: u8 = 0xF3;
/// Safelink's sequence bits, for the tests' hand-made headers.
#[cfg(test)]
const UP_BIT: u8 = 0x08;
#[cfg(test)]
const DOWN_BIT: u8 = 0x04;
/// The firmware's shared TX queue holds 200 packets; a full queue drops the new packet.
const FAKE_TX_QUEUE: usize = 200;
/// At most this many periodic packets are generated at once when a fake catches up after a long
/// silence (the firmware's log blocks would have overflowed the TX queue anyway).
const MAX_CATCH_UP: usize = 8;

/// How a position reached a fake Crazyflie.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum PositionVia {
    /// Its own item of a broadcast packed packet.
    Broadcast,
    /// A unicast packet addressed to it.
    Unicast,
}

/// One position a fake received: when, what (metres, firmware frame; yaw only for port 12).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReceivedPosition {
    pub at: Duration,
    pub xyz: [f32; 3],
    pub via: PositionVia,
}

/// One fake Crazyflie.
#[derive(Debug, Clone, PartialEq)]
pub struct FakeCf {
    pub address: Address,
    pub channel: RadioChannel,
    pub rate: DataRate,
    /// Emit a 10-byte log data packet (port 5 ch 2) at this rate; 0 = off.
    pub log_rate_hz: f64,
    /// Emit a 30-byte computation packet (port 11 ch 1) at this rate; 0 = off.
    pub computation_rate_hz: f64,
    /// `F32`: the computation packets are 30-byte type-2 ("other") packets on ch 1. A 16-bit
    /// encoding: 18-byte localization compact states on ch 3 (`crtp::thesis`), whose values
    /// count the packets sent, as the thesis firmware sends with that encoding set.
    pub computation_encoding: StateEncoding,
    /// The log rides in the computation's uplink, as the thesis firmware sends it after port
    /// 11 opcode 5: with a 16-bit encoding and both rates set, no port 5 packet is sent, and
    /// the first compact state after each log period carries a 12-byte telemetry record
    /// (30 bytes, `crtp::thesis::TelemetryRecord`).
    pub telemetry_in_state: bool,
    /// Answer port 10/11 requests (ch 0 and 2) and link echo (port 15 ch 0).
    pub answer_requests: bool,
    /// Agent number written into computation packets.
    pub agent: u8,
    /// What the platform protocol-version query (port 13 ch 1) answers.
    pub protocol_version: i32,
    /// The log TOC served on port 5 ch 0: `(type byte, group, name)` in id order.
    pub log_toc: Vec<(u8, String, String)>,
    /// The CRC the log TOC info reports (any value: a cache key).
    pub log_toc_crc: u32,
    /// The param TOC served on port 2 ch 0.
    pub param_toc: Vec<(u8, String, String)>,
    pub param_toc_crc: u32,
    /// TOC GET_ITEM requests (log and param) answered: a cache hit should leave this at 0.
    pub toc_item_requests: u64,
    /// Log blocks created (CREATE_BLOCK_V2) since the last RESET.
    pub log_blocks: Vec<u8>,
    /// The block id and value bytes of the generated log data packets (default: block 1,
    /// six zero bytes).
    pub log_data: (u8, Vec<u8>),
    // --- nRF side of Safelink.
    nrf: Responder,
    tx: VecDeque<Frame>,
    next_log_at: Duration,
    next_comp_at: Duration,
    comp_seq: u32,
    /// A telemetry record is due on the next compact state (its timestamp, ms).
    telemetry_due: Option<u32>,
    // --- What arrived.
    /// Positions for this Crazyflie, in arrival order.
    pub positions: Vec<ReceivedPosition>,
    /// Uplink packets delivered to the "STM32" (after Safelink dedup), header link bits cleared,
    /// excluding positions and nulls.
    pub delivered: Vec<(Duration, Frame)>,
    /// Uplink packets that Safelink recognised as duplicates and dropped.
    pub duplicates: u64,
    /// Emergency stops (supervisor 0x03 or localization type 3), unicast or broadcast.
    pub estops: Vec<(Duration, PositionVia)>,
    /// Watchdog keep-alives (supervisor 0x04).
    pub watchdog_keepalives: Vec<Duration>,
    /// Setpoints (ports 3, 7, 8 and 12 ch 1) delivered.
    pub setpoints: Vec<(Duration, Frame)>,
    /// Computation packets (port 11 ch 1) delivered, with the source agent; for packed states
    /// (ch 3), one entry per state.
    pub computation_received: Vec<(Duration, u8)>,
    /// Downlink packets dropped because the TX queue was full.
    pub tx_dropped: u64,
    /// Downlink packets handed to the dongle (new, not repeats).
    pub tx_sent: u64,
}

impl FakeCf {
    pub fn new(address: Address, channel: RadioChannel, rate: DataRate) -> FakeCf {
        FakeCf {
            address,
            channel,
            rate,
            log_rate_hz: 0.0,
            computation_rate_hz: 0.0,
            computation_encoding: StateEncoding::F32,
            telemetry_in_state: false,
            answer_requests: true,
            agent: address.low_byte(),
            protocol_version: 12,
            log_toc: [
                (7, "pm", "vbat"),
                (7, "stateEstimate", "x"),
                (7, "stateEstimate", "y"),
                (7, "stateEstimate", "z"),
                (7, "stateEstimate", "roll"),
                (7, "stateEstimate", "pitch"),
                (7, "stateEstimate", "yaw"),
            ]
            .iter()
            .map(|(t, g, n)| (*t, (*g).to_owned(), (*n).to_owned()))
            .collect(),
            log_toc_crc: 0x4C0C_0001,
            param_toc: [(0x08, "rfw", "ctrlType"), (0x08, "rfw", "thrustCtrl")]
                .iter()
                .map(|(t, g, n)| (*t, (*g).to_owned(), (*n).to_owned()))
                .collect(),
            param_toc_crc: 0x9A7A_0001,
            toc_item_requests: 0,
            log_blocks: Vec::new(),
            log_data: (1, vec![0; 6]),
            nrf: Responder::new(),
            tx: VecDeque::new(),
            next_log_at: Duration::ZERO,
            next_comp_at: Duration::ZERO,
            comp_seq: 0,
            telemetry_due: None,
            positions: Vec::new(),
            delivered: Vec::new(),
            duplicates: 0,
            estops: Vec::new(),
            watchdog_keepalives: Vec::new(),
            setpoints: Vec::new(),
            computation_received: Vec::new(),
            tx_dropped: 0,
            tx_sent: 0,
        }
    }

    /// Queue a downlink packet (header first) as the firmware's TX queue would.
    pub fn push_downlink(&mut self, packet: &[u8]) {
        if self.tx.len() >= FAKE_TX_QUEUE {
            self.tx_dropped += 1;
            return;
        }
        let mut f = Frame::new();
        f.extend(packet.iter().copied().take(crtp::MAX_PACKET));
        self.tx.push_back(f);
    }

    pub fn tx_queue_len(&self) -> usize {
        self.tx.len()
    }

    fn generate(&mut self, now: Duration) {
        let riding = self.telemetry_in_state
            && self.computation_rate_hz > 0.0
            && self.computation_encoding.is_compact();
        if self.log_rate_hz > 0.0 {
            let period = Duration::from_secs_f64(1.0 / self.log_rate_hz);
            let mut n = 0;
            while self.next_log_at <= now && n < MAX_CATCH_UP {
                let ms = self.next_log_at.as_millis() as u32;
                if riding {
                    // One record per period at most, like the firmware's: a missed one is
                    // superseded, not queued.
                    self.telemetry_due = Some(ms & 0x00FF_FFFF);
                    self.next_log_at += period;
                    n += 1;
                    continue;
                }
                let t = ms.to_le_bytes();
                // Block id, timestamp u24, the values.
                let mut p = vec![0x52, self.log_data.0, t[0], t[1], t[2]];
                p.extend(self.log_data.1.iter().take(crtp::log::MAX_DATA_BYTES));
                self.push_downlink(&p);
                self.next_log_at += period;
                n += 1;
            }
            if self.next_log_at <= now {
                self.next_log_at = now + period;
            }
        }
        if self.computation_rate_hz > 0.0 {
            let period = Duration::from_secs_f64(1.0 / self.computation_rate_hz);
            let mut n = 0;
            while self.next_comp_at <= now
                && n < MAX_CATCH_UP
                && self.computation_encoding.is_compact()
            {
                // The sequence number modulo 2048 is exact in every 16-bit form.
                let v = (self.comp_seq % 2048) as f32 * 2f32.powi(-6);
                let m = Computation::LocalizationCompact {
                    encoding: self.computation_encoding,
                    state: LocState {
                        src_agent: self.agent,
                        x_hat_m: v,
                        y_hat_m: 0.0,
                        z_hat_m: 0.0,
                        alpha: 0.0,
                        beta: 0.0,
                        gamma: 0.0,
                    },
                    range_m: 1.0,
                };
                let m = match (self.telemetry_due.take(), m) {
                    (
                        Some(timestamp_ms),
                        Computation::LocalizationCompact {
                            encoding,
                            state,
                            range_m,
                        },
                    ) => Computation::LocalizationCompactTelemetry {
                        encoding,
                        state,
                        range_m,
                        telemetry: TelemetryRecord {
                            timestamp_ms,
                            vbat_mv: 3700,
                            ..TelemetryRecord::default()
                        },
                    },
                    (_, m) => m,
                };
                if let Ok(raw) = m.to_raw() {
                    let mut b = raw.to_bytes();
                    if let Some(h) = b.first_mut() {
                        *h &= 0xF3; // link bits as the nRF leaves them to Safelink
                    }
                    self.push_downlink(&b);
                }
                self.comp_seq = self.comp_seq.wrapping_add(1);
                self.next_comp_at += period;
                n += 1;
            }
            while self.next_comp_at <= now
                && n < MAX_CATCH_UP
                && !self.computation_encoding.is_compact()
            {
                let mut p = [0u8; 31];
                p[0] = 0xB1; // port 11, ch 1
                p[1] = 2; // computation type "other"
                p[2] = self.agent;
                p[3..7].copy_from_slice(&self.comp_seq.to_le_bytes());
                self.comp_seq = self.comp_seq.wrapping_add(1);
                self.push_downlink(&p);
                self.next_comp_at += period;
                n += 1;
            }
            if self.next_comp_at <= now {
                self.next_comp_at = now + period;
            }
        }
    }

    /// One unicast packet on the air: returns the ack payload.
    pub fn receive(&mut self, now: Duration, bytes: &[u8]) -> Frame {
        self.generate(now);
        let Received::Packet { next_ack, uplink } = self.nrf.handle_packet(bytes) else {
            return self.nrf.last_ack().clone();
        };
        // The nRF loads an ack payload before the packet arrives, so whatever this packet
        // makes the firmware answer goes out in a later ack: pick the ack first, deliver after.
        if next_ack {
            let next = match self.tx.pop_front() {
                Some(p) => {
                    self.tx_sent += 1;
                    p
                }
                None => [0xF3].into_iter().collect(),
            };
            self.nrf.set_next_ack(next);
        }
        match uplink {
            Uplink::Packet(f) => self.deliver(now, &f, PositionVia::Unicast),
            Uplink::Duplicate => self.duplicates += 1,
            Uplink::Poll | Uplink::RepeatedPoll => {}
        }
        self.nrf.last_ack().clone()
    }

    /// A CRTP packet that made it to the "STM32", link bits cleared.
    fn deliver(&mut self, now: Duration, f: &[u8], via: PositionVia) {
        let Some((&h, payload)) = f.split_first() else {
            return;
        };
        let (port, ch) = (h >> 4, h & 0x03);
        let f32_at = |i: usize| -> f32 {
            payload
                .get(i..i + 4)
                .and_then(|b| <[u8; 4]>::try_from(b).ok())
                .map(f32::from_le_bytes)
                .unwrap_or(f32::NAN)
        };
        match (port, ch) {
            // Port 12 ch 0 thesis position, port 6 ch 0 ext position.
            (12, 0) | (6, 0) => self.positions.push(ReceivedPosition {
                at: now,
                xyz: [f32_at(0), f32_at(4), f32_at(8)],
                via,
            }),
            (6, 2) => {
                for item in payload.chunks_exact(7) {
                    if let [id, x0, x1, y0, y1, z0, z1] = *item {
                        if id == self.address.low_byte() {
                            let mm = |a, b| f32::from(i16::from_le_bytes([a, b])) / 1000.0;
                            self.positions.push(ReceivedPosition {
                                at: now,
                                xyz: [mm(x0, x1), mm(y0, y1), mm(z0, z1)],
                                via,
                            });
                        }
                    }
                }
            }
            (6, 1) => match payload.first() {
                Some(8) => self.positions.push(ReceivedPosition {
                    at: now,
                    xyz: [f32_at(1), f32_at(5), f32_at(9)],
                    via,
                }),
                Some(9) => {
                    for item in payload.get(1..).unwrap_or(&[]).chunks_exact(11) {
                        if item.first() == Some(&self.address.low_byte()) {
                            let mm = |i: usize| {
                                let b = [
                                    item.get(i).copied().unwrap_or(0),
                                    item.get(i + 1).copied().unwrap_or(0),
                                ];
                                f32::from(i16::from_le_bytes(b)) / 1000.0
                            };
                            self.positions.push(ReceivedPosition {
                                at: now,
                                xyz: [mm(1), mm(3), mm(5)],
                                via,
                            });
                        }
                    }
                }
                Some(3) => self.estops.push((now, via)),
                Some(4) => self.watchdog_keepalives.push(now),
                _ => self.delivered.push((now, f.iter().copied().collect())),
            },
            (9, 1) if payload.first() == Some(&0x03) => self.estops.push((now, via)),
            (9, 1) if payload.first() == Some(&0x04) => self.watchdog_keepalives.push(now),
            (12, 1) | (3, 0) | (7, 0) | (8, 0) => {
                self.setpoints.push((now, f.iter().copied().collect()))
            }
            (11, 1) => {
                self.computation_received
                    .push((now, payload.get(1).copied().unwrap_or(0)));
            }
            (11, 3) => {
                if let Ok(Computation::LocalizationPacked { items, .. }) =
                    Computation::decode(crtp::Direction::Uplink, crtp::Channel::C3, payload)
                {
                    for s in items {
                        self.computation_received.push((now, s.src_agent));
                    }
                }
            }
            _ => {
                if via == PositionVia::Unicast {
                    self.delivered.push((now, f.iter().copied().collect()));
                    if self.answer_requests {
                        self.answer(f);
                    }
                }
            }
        }
    }

    fn answer(&mut self, f: &[u8]) {
        let Some((&h, payload)) = f.split_first() else {
            return;
        };
        let (port, ch) = (h >> 4, h & 0x03);
        match (port, ch) {
            (10 | 11, 0 | 2) => {
                // `[opcode, status 0]`: the shape of the port 10/11 configure replies.
                let op = payload.first().copied().unwrap_or(0);
                self.push_downlink(&[h & NOT_LINK_BITS, op, 0]);
            }
            (10, 1) => {
                let op = payload.first().copied().unwrap_or(0);
                let idx = payload.get(1).copied().unwrap_or(0);
                self.push_downlink(&[h & NOT_LINK_BITS, op, idx, 0]);
            }
            (15, 0) => self.push_downlink(f),
            (13, 1) if payload.first() == Some(&0) => {
                let v = self.protocol_version.to_le_bytes();
                self.push_downlink(&[h & NOT_LINK_BITS, 0, v[0], v[1], v[2], v[3]]);
            }
            (5, 0) | (2, 0) => self.answer_toc(h & NOT_LINK_BITS, port == 5, payload),
            (5, 1) => {
                let cmd = payload.first().copied().unwrap_or(0);
                let block = payload.get(1).copied().unwrap_or(0);
                match cmd {
                    5 => self.log_blocks.clear(),
                    6 => self.log_blocks.push(block),
                    _ => {}
                }
                self.push_downlink(&[h & NOT_LINK_BITS, cmd, block, 0]);
            }
            _ => {}
        }
    }

    /// TOC GET_INFO_V2 and GET_ITEM_V2 (reference §5.1, §6.1).
    fn answer_toc(&mut self, h: u8, log: bool, payload: &[u8]) {
        let (toc, crc) = if log {
            (&self.log_toc, self.log_toc_crc)
        } else {
            (&self.param_toc, self.param_toc_crc)
        };
        match payload {
            [3] => {
                let n = u16::try_from(toc.len()).unwrap_or(u16::MAX).to_le_bytes();
                let c = crc.to_le_bytes();
                let mut p = vec![h, 3, n[0], n[1], c[0], c[1], c[2], c[3]];
                if log {
                    p.extend([16, 128]);
                }
                self.push_downlink(&p);
            }
            [2, lo, hi] => {
                let id = u16::from_le_bytes([*lo, *hi]);
                let p = match toc.get(usize::from(id)) {
                    Some((ty, g, n)) => {
                        let mut p = vec![h, 2, *lo, *hi, *ty];
                        p.extend(g.as_bytes());
                        p.push(0);
                        p.extend(n.as_bytes());
                        p.push(0);
                        p
                    }
                    None => vec![h, 2],
                };
                self.toc_item_requests += 1;
                self.push_downlink(&p);
            }
            _ => {}
        }
    }
}

/// A fleet of [`FakeCf`]s, keyed by address. Implements [`Air`].
#[derive(Debug, Clone, Default, PartialEq)]
pub struct FakeFleetAir {
    pub cfs: BTreeMap<Address, FakeCf>,
    /// Broadcast packets seen on the air (any channel).
    pub broadcasts_seen: u64,
}

impl FakeFleetAir {
    pub fn new() -> FakeFleetAir {
        FakeFleetAir::default()
    }

    pub fn add(&mut self, cf: FakeCf) {
        self.cfs.insert(cf.address, cf);
    }

    pub fn cf(&self, address: Address) -> Option<&FakeCf> {
        self.cfs.get(&address)
    }

    pub fn cf_mut(&mut self, address: Address) -> Option<&mut FakeCf> {
        self.cfs.get_mut(&address)
    }

    /// Into the shared form a [`SimRadio`] takes, keeping a handle for the test.
    pub fn shared(self) -> Arc<Mutex<FakeFleetAir>> {
        Arc::new(Mutex::new(self))
    }
}

impl Air for FakeFleetAir {
    fn uplink(
        &mut self,
        now: Duration,
        address: Address,
        channel: RadioChannel,
        rate: DataRate,
        bytes: &[u8],
    ) -> Option<Frame> {
        let cf = self.cfs.get_mut(&address)?;
        if cf.channel != channel || cf.rate != rate {
            return None;
        }
        Some(cf.receive(now, bytes))
    }

    fn broadcast(
        &mut self,
        now: Duration,
        channel: RadioChannel,
        rate: DataRate,
        bytes: &[u8],
        reaches: &mut dyn FnMut(Address) -> bool,
    ) {
        self.broadcasts_seen += 1;
        let mut f: Frame = bytes.iter().copied().collect();
        if let Some(b) = f.first_mut() {
            *b &= NOT_LINK_BITS;
        }
        for cf in self.cfs.values_mut() {
            if cf.channel == channel && cf.rate == rate && reaches(cf.address) {
                // Broadcasts bypass Safelink and produce no ack (reference §2.7).
                cf.generate(now);
                cf.deliver(now, &f, PositionVia::Broadcast);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fake_cf_safelink_dedups_and_answers() {
        let mut cf = FakeCf::new(Address::DEFAULT, RadioChannel::DEFAULT, DataRate::Rate2M);
        let t = Duration::ZERO;
        assert_eq!(
            cf.receive(t, &[0xFF, 0x05, 0x01]).as_slice(),
            &[0xFF, 0x05, 0x01]
        );
        // up=0 down=0: new packet, new downlink slot.
        let ack = cf.receive(t, &[0xA0, 0x00]);
        assert_eq!(cf.delivered.len(), 1);
        // The reply is queued after this packet's ack was loaded: that ack is null.
        assert_eq!(ack.as_slice(), &[0xF3]);
        // Same bits again: a duplicate.
        cf.receive(t, &[0xA0, 0x00]);
        assert_eq!(cf.duplicates, 1);
        // Next packet, up=1 down=1: gets the reply, stamped down=1.
        let ack = cf.receive(t, &[0xFF | UP_BIT | DOWN_BIT]);
        assert_eq!(ack.as_slice(), &[0xA0 | DOWN_BIT, 0x00, 0]);
    }
}
