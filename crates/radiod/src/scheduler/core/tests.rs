//! Deterministic tests of the core against the fake fleet, without tokio: a plain loop that
//! charges each action a fixed cost and jumps over idle time.

use super::*;
use crate::radio::fake_air::{FakeCf, FakeFleetAir, PositionVia};
use crate::radio::sim::Air;
use crtp::thesis::{compact_state, split_telemetry, SplitTelemetry};
use crtp::usb::{AckResponse, AckStatus};

const EXCHANGE: Duration = Duration::from_micros(700);
const BROADCAST: Duration = Duration::from_micros(350);
const PAIR: Duration = Duration::from_micros(450);

fn ms(n: u64) -> Duration {
    Duration::from_millis(n)
}

fn target(ch: u8, low: u8) -> Target {
    Target {
        channel: RadioChannel::new(ch).unwrap(),
        rate: DataRate::Rate2M,
        address: Address::new(0xE7E7E7E700 | u64::from(low)).unwrap(),
    }
}

#[derive(Debug, Clone, PartialEq, Eq)]
enum Kind {
    Exchange(CfId, Frame),
    Broadcast(Frame),
    Pair(Frame, Frame),
}

struct Harness {
    core: Core,
    air: FakeFleetAir,
    now: Duration,
    log: Vec<(Duration, Kind)>,
    events: Vec<Event>,
    /// Loss per exchange by CF, from a fixed pattern (deterministic).
    drop_every: BTreeMap<CfId, u64>,
    counter: u64,
    /// Make the radio refuse broadcasts as unsupported.
    refuse_broadcast: bool,
    /// Charged per settings control transfer the core counts (a PA: 1 ms; zero: inline mode).
    control_cost: Duration,
    /// The RSSI every acked exchange reports (a Crazyradio 2.0 in inline mode with RSSI).
    rssi: Option<u8>,
    /// Charged per broadcast pair: one USB transfer on a PA, two in inline mode.
    pair_cost: Duration,
}

impl Harness {
    fn new(config: CoreConfig) -> Harness {
        Harness {
            core: Core::new(config),
            air: FakeFleetAir::new(),
            now: Duration::ZERO,
            log: Vec::new(),
            events: Vec::new(),
            drop_every: BTreeMap::new(),
            counter: 0,
            refuse_broadcast: false,
            control_cost: Duration::ZERO,
            rssi: None,
            pair_cost: PAIR,
        }
    }

    fn add(&mut self, id: u32, t: Target, f: impl FnOnce(&mut CfConfig)) {
        let mut c = CfConfig::new(t);
        f(&mut c);
        self.core.add_cf(self.now, CfId(id), c).unwrap();
        self.air.add(FakeCf::new(t.address, t.channel, t.rate));
    }

    fn fake(&self, t: Target) -> &FakeCf {
        self.air.cf(t.address).unwrap()
    }

    fn fake_mut(&mut self, t: Target) -> &mut FakeCf {
        self.air.cf_mut(t.address).unwrap()
    }

    /// One step: returns false when the core is idle (time jumps to its wake-up, or `limit`).
    fn step(&mut self, limit: Duration) -> bool {
        let transfers = self.core.stats.control_transfers;
        let action = self.core.poll_action(self.now);
        let n = self.core.stats.control_transfers - transfers;
        self.now += self.control_cost * n as u32;
        let busy = !matches!(action, Action::Idle { .. });
        match action {
            Action::Exchange { cf, target, bytes } => {
                self.log.push((self.now, Kind::Exchange(cf, bytes.clone())));
                self.now += EXCHANGE;
                self.counter += 1;
                let lost = self
                    .drop_every
                    .get(&cf)
                    .is_some_and(|&n| self.counter.is_multiple_of(n));
                let payload = if lost {
                    None
                } else {
                    self.air.uplink(
                        self.now,
                        target.address,
                        target.channel,
                        target.rate,
                        &bytes,
                    )
                };
                let ack = match payload {
                    Some(p) => AckResponse {
                        status: AckStatus {
                            acked: true,
                            power_detector: true,
                            retries: 0,
                        },
                        payload: p,
                    },
                    None => AckResponse {
                        status: AckStatus {
                            acked: false,
                            power_detector: false,
                            retries: 3,
                        },
                        payload: Frame::new(),
                    },
                };
                let rssi_dbm = if ack.status.acked { self.rssi } else { None };
                self.core.handle_result(
                    self.now,
                    ActionResult::Exchange(Ok(AckReply { ack, rssi_dbm })),
                );
            }
            Action::Broadcast { target, bytes } => {
                self.log.push((self.now, Kind::Broadcast(bytes.clone())));
                self.now += BROADCAST;
                let r = if self.refuse_broadcast {
                    Err(RadioError::Unsupported {
                        what: "no-ack broadcast",
                        version: crtp::usb::FirmwareVersion::from_bcd_device(0x0054),
                    })
                } else {
                    self.air
                        .broadcast(self.now, target.channel, target.rate, &bytes, &mut |_| true);
                    Ok(())
                };
                self.core
                    .handle_result(self.now, ActionResult::Broadcast(r));
            }
            Action::BroadcastPair { target, a, b } => {
                self.log.push((self.now, Kind::Pair(a.clone(), b.clone())));
                self.now += self.pair_cost;
                self.air
                    .broadcast(self.now, target.channel, target.rate, &a, &mut |_| true);
                self.air
                    .broadcast(self.now, target.channel, target.rate, &b, &mut |_| true);
                self.core
                    .handle_result(self.now, ActionResult::Broadcast(Ok(())));
            }
            Action::Idle { until } => {
                assert!(until > self.now, "idle must move time forward");
                self.now = until.min(limit).max(self.now);
            }
        }
        while let Some(e) = self.core.poll_event() {
            self.events.push(e);
        }
        busy
    }

    fn run_until(&mut self, t: Duration) {
        let mut n = 0;
        while self.now < t {
            self.step(t);
            n += 1;
            assert!(n < 10_000_000, "runaway");
        }
    }

    /// Run with a callback every `period` (mocap frames and the like).
    fn run_with(&mut self, t: Duration, period: Duration, mut tick: impl FnMut(&mut Harness, u64)) {
        let mut next = self.now;
        let mut k = 0;
        while self.now < t {
            if self.now >= next {
                tick(self, k);
                k += 1;
                next += period;
            }
            self.step(next.min(t));
        }
    }

    fn exchanges_to(&self, id: CfId) -> usize {
        self.log
            .iter()
            .filter(|(_, k)| matches!(k, Kind::Exchange(c, _) if *c == id))
            .count()
    }
}

fn pos(x: f32, t: Duration) -> Position {
    Position {
        x,
        y: 0.5,
        z: 1.0,
        yaw: 0.0,
        t_mocap: t,
    }
}

/// Connect everyone (Safelink handshakes) before the test proper.
fn settle(h: &mut Harness) {
    let t = h.now + ms(20);
    h.run_until(t);
    for id in h.core.cf_ids().collect::<Vec<_>>() {
        assert_eq!(
            h.core.cfs.get(&id).map(|c| c.link.state()),
            Some(LinkState::Connected)
        );
    }
    h.log.clear();
}

#[test]
fn estop_preempts_everything_and_repeats_by_broadcast_and_unicast() {
    let mut h = Harness::new(CoreConfig {
        estop_repeats: 3,
        ..CoreConfig::default()
    });
    let (a, b) = (target(80, 1), target(80, 2));
    h.add(1, a, |c| c.position_format = PositionFormat::ThesisUnicast);
    h.add(2, b, |c| c.position_format = PositionFormat::ThesisUnicast);
    settle(&mut h);
    // Lots of everything queued.
    for id in [1, 2] {
        h.core
            .set_position(h.now, CfId(id), pos(1.0, h.now))
            .unwrap();
        h.core
            .set_setpoint(h.now, CfId(id), &[0xC1, 1, 2, 3])
            .unwrap();
        for _ in 0..20 {
            h.core.send_only(CfId(id), &[0xB1, 2, 0]).unwrap();
        }
    }
    h.core.emergency_stop(EstopTarget::All);
    let start = h.log.len();
    // Every step until the stops are done is a stop.
    for _ in 0..(3 * (1 + 2)) {
        h.step(h.now + ms(10));
    }
    let stops = &h.log[start..];
    let n_bc = stops
        .iter()
        .filter(|(_, k)| matches!(k, Kind::Broadcast(f) if f.as_slice() == [0x9D, 0x03]))
        .count();
    let n_uc = stops
        .iter()
        .filter(|(_, k)| matches!(k, Kind::Exchange(_, f) if f[0] & 0xF3 == 0x91 && f[1] == 0x03))
        .count();
    assert_eq!((n_bc, n_uc), (3, 6), "{stops:?}");
    for t in [a, b] {
        let f = h.fake(t);
        // 3 broadcast + 3 unicast copies arrived.
        assert_eq!(f.estops.len(), 6, "{:?}", f.estops);
        assert!(f.estops.iter().any(|e| e.1 == PositionVia::Broadcast));
        assert!(f.estops.iter().any(|e| e.1 == PositionVia::Unicast));
        assert!(f.setpoints.is_empty(), "no setpoint after the stop");
    }
    // Setpoints are cleared for stopped CFs; the rest goes on afterwards.
    h.run_until(h.now + ms(50));
    assert!(h.fake(a).setpoints.is_empty());
    assert!(!h.fake(a).positions.is_empty());
}

#[test]
fn stopping_one_cf_never_broadcasts_to_its_channel_neighbours() {
    let mut h = Harness::new(CoreConfig {
        estop_repeats: 3,
        ..CoreConfig::default()
    });
    let (a, b) = (target(80, 1), target(80, 2));
    h.add(1, a, |c| c.position_format = PositionFormat::ThesisUnicast);
    h.add(2, b, |c| c.position_format = PositionFormat::ThesisUnicast);
    settle(&mut h);
    h.core.emergency_stop(EstopTarget::One(CfId(1)));
    h.run_until(h.now + ms(100));
    assert_eq!(h.fake(a).estops.len(), 3, "{:?}", h.fake(a).estops);
    assert!(h.fake(a).estops.iter().all(|e| e.1 == PositionVia::Unicast));
    assert!(h.fake(b).estops.is_empty(), "{:?}", h.fake(b).estops);
    // Once every CF of the channel is stopped, a stop may go by broadcast again.
    h.core.emergency_stop(EstopTarget::One(CfId(2)));
    h.run_until(h.now + ms(100));
    assert!(h
        .fake(b)
        .estops
        .iter()
        .any(|e| e.1 == PositionVia::Broadcast));
}

#[test]
fn estop_for_an_unconnected_cf_goes_raw_with_both_sequence_bits() {
    let mut h = Harness::new(CoreConfig {
        estop_repeats: 1,
        broadcast: false,
        ..CoreConfig::default()
    });
    let a = target(80, 1);
    h.add(1, a, |_| {});
    // No settle: still handshaking.
    h.core.emergency_stop(EstopTarget::One(CfId(1)));
    h.step(ms(10));
    h.step(ms(10));
    let bits: Vec<u8> = h
        .log
        .iter()
        .filter_map(|(_, k)| match k {
            Kind::Exchange(_, f) if f.len() == 2 && f[1] == 0x03 => Some(f[0] & 0x0C),
            _ => None,
        })
        .collect();
    assert_eq!(bits.len(), 2);
    assert!(bits.contains(&0x08) && bits.contains(&0x00), "{bits:?}");
}

#[test]
fn latest_position_wins_and_stale_is_never_sent_after_fresh() {
    let mut h = Harness::new(CoreConfig::default());
    let a = target(80, 1);
    h.add(1, a, |c| c.position_format = PositionFormat::ThesisUnicast);
    settle(&mut h);
    // Three before the scheduler gets a chance: only the last goes.
    for i in 0..3 {
        h.core
            .set_position(
                h.now,
                CfId(1),
                pos(i as f32, h.now + Duration::from_micros(i)),
            )
            .unwrap();
    }
    // An older one after the fresh ones is refused.
    h.core
        .set_position(h.now, CfId(1), pos(-1.0, Duration::ZERO))
        .unwrap();
    h.run_until(h.now + ms(5));
    let got: Vec<f32> = h.fake(a).positions.iter().map(|p| p.xyz[0]).collect();
    assert_eq!(got, vec![2.0]);
    let s = h.core.stats(h.now);
    let cs = &s.cfs[&CfId(1)];
    assert_eq!(cs.positions_superseded, 2);
    assert_eq!(cs.positions_stale, 1);
    // Under loss, with fresh positions arriving every 2 ms, what arrives is in order.
    h.drop_every.insert(CfId(1), 3);
    h.run_with(h.now + ms(500), ms(2), |h, k| {
        let t = h.now;
        h.core
            .set_position(t, CfId(1), pos(10.0 + k as f32, t))
            .unwrap();
    });
    let got: Vec<f32> = h.fake(a).positions.iter().map(|p| p.xyz[0]).collect();
    assert!(got.windows(2).all(|w| w[0] < w[1]), "out of order: {got:?}");
    assert!(got.len() > 100);
}

#[test]
fn broadcast_packs_four_per_packet_and_pairs_transfers() {
    let mut h = Harness::new(CoreConfig::default());
    let ts: Vec<Target> = (1..=8).map(|i| target(80, i)).collect();
    for (i, t) in ts.iter().enumerate() {
        h.add(i as u32 + 1, *t, |_| {});
    }
    settle(&mut h);
    for i in 1..=8 {
        h.core
            .set_position(h.now, CfId(i), pos(i as f32 / 10.0, h.now))
            .unwrap();
    }
    h.step(ms(100));
    match &h.log[0].1 {
        Kind::Pair(a, b) => {
            assert_eq!((a.len(), b.len()), (29, 29));
            assert_eq!(a[0] & 0xF3, 0x62, "localization ch 2");
        }
        other => panic!("expected a pair, got {other:?}"),
    }
    for (i, t) in ts.iter().enumerate() {
        let p = &h.fake(*t).positions;
        assert_eq!(p.len(), 1, "cf {i}");
        assert_eq!(p[0].via, PositionVia::Broadcast);
        assert!((p[0].xyz[0] - (i + 1) as f32 / 10.0).abs() < 1e-3);
    }
    let s = h.core.stats(h.now);
    assert_eq!((s.radio.broadcast_pairs, s.radio.broadcast_packets), (1, 2));
    // Five: 3 + 2 items, 22 and 15 bytes: no pair, two single broadcasts.
    h.log.clear();
    for i in 1..=5 {
        h.core
            .set_position(h.now, CfId(i), pos(0.1, h.now))
            .unwrap();
    }
    h.run_until(h.now + ms(5));
    let bcs: Vec<usize> = h
        .log
        .iter()
        .filter_map(|(_, k)| match k {
            Kind::Broadcast(f) => Some(f.len()),
            _ => None,
        })
        .collect();
    assert_eq!(bcs, vec![22, 15]);
    // Six: 3 + 3, paired.
    h.log.clear();
    for i in 1..=6 {
        h.core
            .set_position(h.now, CfId(i), pos(0.1, h.now))
            .unwrap();
    }
    h.run_until(h.now + ms(10));
    assert!(h
        .log
        .iter()
        .any(|(_, k)| matches!(k, Kind::Pair(a, b) if a.len() == 22 && b.len() == 22)));
}

#[test]
fn poses_pack_two_per_packet() {
    let mut h = Harness::new(CoreConfig::default());
    for i in 1..=4 {
        h.add(i, target(80, i as u8), |c| {
            c.position_format = PositionFormat::StockPosePacked
        });
    }
    settle(&mut h);
    for i in 1..=4 {
        h.core
            .set_position(h.now, CfId(i), pos(0.2, h.now))
            .unwrap();
    }
    h.step(ms(100));
    assert!(matches!(&h.log[0].1, Kind::Pair(a, b) if a.len() == 24 && b.len() == 24 && a[1] == 9));
}

#[test]
fn thesis_positions_pack_three_per_packet() {
    // Four CFs: items spread evenly over two packets (2 + 2, 19 bytes each, so they pair).
    let mut h = Harness::new(CoreConfig::default());
    for i in 1..=4 {
        h.add(i, target(80, i as u8), |c| {
            c.position_format = PositionFormat::ThesisPacked
        });
    }
    settle(&mut h);
    for i in 1..=4 {
        h.core
            .set_position(h.now, CfId(i), pos(0.2, h.now))
            .unwrap();
    }
    h.step(ms(100));
    // Port 12 ch 2 header, 1 + 9 × 2 bytes.
    assert!(
        matches!(&h.log[0].1, Kind::Pair(a, b) if a.len() == 19 && b.len() == 19 && a[0] & 0xF3 == 0xC2),
        "{:?}",
        h.log[0]
    );
    // Three CFs fit one packet of 1 + 27 bytes.
    let mut h = Harness::new(CoreConfig::default());
    for i in 1..=3 {
        h.add(i, target(80, i as u8), |c| {
            c.position_format = PositionFormat::ThesisPacked
        });
    }
    settle(&mut h);
    for i in 1..=3 {
        h.core
            .set_position(h.now, CfId(i), pos(0.2, h.now))
            .unwrap();
    }
    h.step(ms(100));
    assert!(
        matches!(&h.log[0].1, Kind::Broadcast(a) if a.len() == 28),
        "{:?}",
        h.log[0]
    );
}

#[test]
fn unicast_fallback_when_alone_or_broadcast_unsupported() {
    // Alone on its channel: unicast ext position (ch 0) even though the format is packed.
    let mut h = Harness::new(CoreConfig::default());
    let (a, b) = (target(80, 1), target(81, 2));
    h.add(1, a, |_| {});
    h.add(2, b, |_| {});
    settle(&mut h);
    h.core
        .set_position(h.now, CfId(1), pos(0.3, h.now))
        .unwrap();
    h.run_until(h.now + ms(5));
    assert!(h.log.iter().all(|(_, k)| matches!(k, Kind::Exchange(..))));
    assert_eq!(h.fake(a).positions.len(), 1);
    assert_eq!(h.fake(a).positions[0].via, PositionVia::Unicast);

    // Same channel, but the dongle refuses broadcasts: the core falls back for good, and the
    // refused positions still arrive.
    let mut h = Harness::new(CoreConfig::default());
    let (a, b) = (target(80, 1), target(80, 2));
    h.add(1, a, |_| {});
    h.add(2, b, |_| {});
    settle(&mut h);
    h.refuse_broadcast = true;
    for i in [1, 2] {
        h.core
            .set_position(h.now, CfId(i), pos(0.3, h.now))
            .unwrap();
    }
    h.run_until(h.now + ms(10));
    assert!(!h.core.config().broadcast);
    for t in [a, b] {
        assert_eq!(h.fake(t).positions.len(), 1);
        assert_eq!(h.fake(t).positions[0].via, PositionVia::Unicast);
    }
}

#[test]
fn duplicate_low_bytes_cannot_share_a_packet() {
    let mut h = Harness::new(CoreConfig::default());
    let a = target(80, 1);
    let b = Target {
        address: Address::new(0xE7E7E7E601).unwrap(),
        ..a
    };
    let (c, d) = (target(80, 3), target(80, 4));
    h.add(1, a, |_| {});
    h.add(2, b, |_| {});
    h.add(3, c, |_| {});
    h.add(4, d, |_| {});
    settle(&mut h);
    for i in 1..=4 {
        h.core
            .set_position(h.now, CfId(i), pos(0.3, h.now))
            .unwrap();
    }
    h.run_until(h.now + ms(10));
    // Both of the clashing pair go unicast; neither sees the other's position as its own.
    for t in [a, b] {
        assert_eq!(h.fake(t).positions.len(), 1);
        assert_eq!(h.fake(t).positions[0].via, PositionVia::Unicast);
    }
    assert_eq!(h.fake(c).positions[0].via, PositionVia::Broadcast);
}

#[test]
fn grouping_by_channel_saves_control_transfers() {
    // Interleaved ids on two channels, unicast positions at 100 Hz.
    let mut h = Harness::new(CoreConfig::default());
    for i in 1..=6u32 {
        let ch = if i % 2 == 0 { 80 } else { 90 };
        h.add(i, target(ch, i as u8), |c| {
            c.position_format = PositionFormat::ThesisUnicast
        });
    }
    settle(&mut h);
    let before = h.core.stats(h.now).radio;
    h.run_with(h.now + ms(1000), ms(10), |h, _| {
        let t = h.now;
        for i in 1..=6 {
            h.core.set_position(t, CfId(i), pos(0.1, t)).unwrap();
        }
    });
    let s = h.core.stats(h.now).radio;
    let actual = s.control_transfers - before.control_transfers;
    let naive = s.control_transfers_naive - before.control_transfers_naive;
    // The thesis loop: channel + rate + address per CF. Grouped: address per CF, channel
    // about twice per cycle (plus the idle polls in between).
    assert!(actual * 10 < naive * 6, "actual {actual} naive {naive}");
    // Count channel switches in the log: far fewer than exchanges.
    let mut switches = 0;
    let mut last = None;
    for (_, k) in &h.log {
        if let Kind::Exchange(cf, _) = k {
            let ch = cf.0 % 2;
            if last.is_some_and(|l| l != ch) {
                switches += 1;
            }
            last = Some(ch);
        }
    }
    let exchanges = h.log.len();
    assert!(
        switches * 4 < exchanges,
        "{switches} switches in {exchanges}"
    );
    for i in 1..=6u32 {
        let ch = if i % 2 == 0 { 80 } else { 90 };
        let n = h.fake(target(ch, i as u8)).positions.len();
        assert!(n >= 99, "cf {i}: {n}");
    }
}

#[test]
fn adaptive_polling_is_fair_with_one_chatty_cf() {
    let mut h = Harness::new(CoreConfig::default());
    let chatty = target(80, 1);
    h.add(1, chatty, |c| c.downlink_busy = true);
    h.fake_mut(chatty).computation_rate_hz = 400.0;
    h.fake_mut(chatty).log_rate_hz = 100.0;
    for i in 2..=8 {
        h.add(i, target(80, i as u8), |_| {});
    }
    settle(&mut h);
    h.log.clear();
    h.run_until(h.now + ms(2000));
    // The idle ones still get the 10 Hz floor.
    for i in 2..=8 {
        let n = h.exchanges_to(CfId(i));
        assert!((18..=40).contains(&n), "cf {i} polled {n} times in 2 s");
    }
    // The chatty one gets as much as it needs: its queue does not grow.
    let n = h.exchanges_to(CfId(1));
    assert!(n > 900, "chatty cf polled {n} times");
    assert!(
        h.fake(chatty).tx_queue_len() < 20,
        "{}",
        h.fake(chatty).tx_queue_len()
    );
    assert_eq!(h.fake(chatty).tx_dropped, 0);
}

#[test]
fn setpoints_are_sent_once_per_change_plus_keepalive() {
    let mut h = Harness::new(CoreConfig::default());
    let a = target(80, 1);
    h.add(1, a, |c| c.setpoint_keepalive = ms(100));
    settle(&mut h);
    h.core.set_setpoint(h.now, CfId(1), &[0xC1, 1]).unwrap();
    h.run_until(h.now + ms(1000));
    let sp = &h.fake(a).setpoints;
    // One, then a keepalive every 100 ms: about 10.
    assert!((10..=12).contains(&sp.len()), "{}", sp.len());
    let gaps: Vec<Duration> = sp.windows(2).map(|w| w[1].0 - w[0].0).collect();
    assert!(gaps.iter().all(|g| *g <= ms(102)), "{gaps:?}");
    // A burst of changes: the latest is sent, the rest superseded.
    for i in 0..5 {
        h.core
            .set_setpoint(h.now, CfId(1), &[0xC1, 10 + i])
            .unwrap();
    }
    let n = h.fake(a).setpoints.len();
    h.run_until(h.now + ms(5));
    assert_eq!(h.fake(a).setpoints.len(), n + 1);
    assert_eq!(
        h.fake(a).setpoints.last().unwrap().1.as_slice(),
        &[0xC0 | 1, 14]
    );
    assert_eq!(h.core.stats(h.now).cfs[&CfId(1)].setpoints_superseded, 4);
    // Cleared: no more keepalives.
    h.core.clear_setpoint(CfId(1)).unwrap();
    let n = h.fake(a).setpoints.len();
    h.run_until(h.now + ms(500));
    assert_eq!(h.fake(a).setpoints.len(), n);
}

#[test]
fn estop_watchdog_keepalive_at_least_1_hz_even_under_load() {
    let mut h = Harness::new(CoreConfig::default());
    let a = target(80, 1);
    h.add(1, a, |c| c.estop_watchdog = Some(ms(250)));
    for i in 2..=6 {
        h.add(i, target(80, i as u8), |c| {
            c.position_format = PositionFormat::ThesisUnicast
        });
    }
    settle(&mut h);
    h.drop_every.insert(CfId(1), 4);
    h.run_with(h.now + ms(3000), ms(10), |h, _| {
        let t = h.now;
        for i in 2..=6 {
            h.core.set_position(t, CfId(i), pos(0.1, t)).unwrap();
            for _ in 0..3 {
                let _ = h.core.send_only(CfId(i), &[0xB1, 2, 1]);
            }
        }
    });
    let w = &h.fake(a).watchdog_keepalives;
    assert!(w.len() >= 11, "{}", w.len());
    let max_gap = w.windows(2).map(|x| x[1] - x[0]).max().unwrap();
    assert!(max_gap < ms(400), "{max_gap:?}");
}

#[test]
fn send_only_flood_does_not_slow_positions_and_drops_are_counted() {
    let run = |flood: bool| {
        let mut h = Harness::new(CoreConfig::default());
        for i in 1..=4 {
            h.add(i, target(80, i as u8), |c| {
                c.position_format = PositionFormat::ThesisUnicast;
                c.send_only_capacity = 16;
            });
        }
        settle(&mut h);
        h.run_with(h.now + ms(1000), ms(10), |h, _| {
            let t = h.now;
            for i in 1..=4 {
                h.core.set_position(t, CfId(i), pos(0.1, t)).unwrap();
                if flood {
                    for _ in 0..50 {
                        h.core.send_only(CfId(i), &[0xB1, 2, 7]).unwrap();
                    }
                }
            }
        });
        let s = h.core.stats(h.now);
        let got: Vec<usize> = (1..=4)
            .map(|i| h.fake(target(80, i)).positions.len())
            .collect();
        (
            got,
            s,
            h.core.stats(h.now).radio.mocap_to_air.quantile(0.99),
        )
    };
    let (quiet, _, p99_quiet) = run(false);
    let (flooded, s, p99_flood) = run(true);
    assert_eq!(
        quiet, flooded,
        "position rate changed under a send-only flood"
    );
    assert!(flooded.iter().all(|&n| n >= 100));
    // Latency may grow by at most the exchange already on the air.
    assert!(
        p99_flood.unwrap() <= p99_quiet.unwrap() + ms(1),
        "{p99_quiet:?} {p99_flood:?}"
    );
    let dropped: u64 = s.cfs.values().map(|c| c.send_only_dropped).sum();
    let sent: u64 = s.cfs.values().map(|c| c.send_only_sent).sum();
    assert!(dropped > 0 && sent > 0, "dropped {dropped}, sent {sent}");
    assert!(s.cfs.values().all(|c| c.send_only_depth <= 16));
}

#[test]
fn requests_complete_under_loss_one_in_flight_per_port_without_counting_safelink_resends() {
    let mut h = Harness::new(CoreConfig::default());
    let a = target(80, 1);
    h.add(1, a, |_| {});
    settle(&mut h);
    // Lose every 3rd exchange: Safelink resends, the fake's answers come late.
    h.drop_every.insert(CfId(1), 3);
    let mut ids = Vec::new();
    for i in 0..10u8 {
        // Port 10 ch 2 and port 11 ch 2 alternate.
        let port = if i % 2 == 0 { 0xA2 } else { 0xB2 };
        let pkt = [port, i];
        let m = ReplyMatcher::echo_prefix(&pkt, 1).unwrap();
        ids.push(h.core.request(CfId(1), &pkt, m, RequestOptions::default()));
    }
    // Check "one in flight per port" at every step.
    let mut steps = 0;
    while h.now < ms(2000) && steps < 100_000 {
        h.step(ms(2000));
        steps += 1;
        let cf = &h.core.cfs[&CfId(1)];
        let mut ports: Vec<u8> = cf.awaiting.iter().map(|a| a.req.packet[0] >> 4).collect();
        let n = ports.len();
        ports.dedup();
        assert_eq!(ports.len(), n);
        assert!(n <= 2);
    }
    let done: Vec<_> = h
        .events
        .iter()
        .filter_map(|e| match e {
            Event::RequestDone { id, result, .. } => Some((*id, result.clone())),
            _ => None,
        })
        .collect();
    assert_eq!(done.len(), 10, "{done:?}");
    for (id, r) in &done {
        let i = ids.iter().position(|x| x == id).unwrap() as u8;
        let f = r.as_ref().unwrap();
        assert_eq!(f[1], i, "reply matched to the right request");
    }
    let s = &h.core.stats(h.now).cfs[&CfId(1)];
    assert!(s.link.resends > 0);
    // The fake saw each request once (Safelink dedups resends).
    let delivered = h
        .fake(a)
        .delivered
        .iter()
        .filter(|(_, f)| f[0] >> 4 >= 10)
        .count();
    assert_eq!(delivered as u64, 10 + s.request_retries);
}

#[test]
fn request_times_out_with_bounded_retries() {
    let mut h = Harness::new(CoreConfig::default());
    let a = target(80, 1);
    h.add(1, a, |_| {});
    h.fake_mut(a).answer_requests = false;
    settle(&mut h);
    let pkt = [0xA2, 1];
    let opts = RequestOptions {
        timeout: ms(20),
        retries: 2,
    };
    h.core.request(
        CfId(1),
        &pkt,
        ReplyMatcher::echo_prefix(&pkt, 1).unwrap(),
        opts,
    );
    h.run_until(h.now + ms(500));
    assert!(h.events.iter().any(|e| matches!(
        e,
        Event::RequestDone {
            result: Err(RequestError::Timeout { attempts: 3 }),
            ..
        }
    )));
    let s = &h.core.stats(h.now).cfs[&CfId(1)];
    assert_eq!((s.request_retries, s.request_timeouts), (2, 1));
    assert_eq!(h.fake(a).delivered.len(), 3);
}

/// A request sent while `stale` packets wait in the Crazyflie's TX queue: its reply comes
/// after them. Returns the fake's receptions of the request and the core's retry count.
fn request_behind_a_queue(
    stale: usize,
    answer: bool,
    opts: RequestOptions,
) -> (usize, u64, Vec<Event>) {
    let mut h = Harness::new(CoreConfig::default());
    let a = target(80, 1);
    h.add(1, a, |_| {});
    settle(&mut h);
    h.fake_mut(a).answer_requests = answer;
    for i in 0..stale {
        // Log data of a block from before a lost link: block 1, a timestamp, one byte.
        h.fake_mut(a).push_downlink(&[0x52, 1, i as u8, 0, 0, 7]);
    }
    let pkt = [0xA2, 1];
    h.core.request(
        CfId(1),
        &pkt,
        ReplyMatcher::echo_prefix(&pkt, 1).unwrap(),
        opts,
    );
    h.run_until(h.now + ms(600));
    let sent = h
        .fake(a)
        .delivered
        .iter()
        .filter(|(_, f)| f[0] == 0xA2)
        .count();
    let s = &h.core.stats(h.now).cfs[&CfId(1)];
    (sent, s.request_retries, std::mem::take(&mut h.events))
}

fn done(events: &[Event]) -> Vec<Result<Frame, RequestError>> {
    events
        .iter()
        .filter_map(|e| match e {
            Event::RequestDone { result, .. } => Some(result.clone()),
            _ => None,
        })
        .collect()
}

#[test]
fn a_reply_behind_a_draining_queue_is_waited_for_not_sent_for_again() {
    // Chaos seeds 221, 625: after a lost link a restart's first query waited behind the
    // packets the vehicle had queued; each timeout sent it again, which only queued another
    // reply, and in 625 the startup failed after four.
    let opts = RequestOptions {
        timeout: ms(20),
        retries: 3,
    };
    let (sent, retries, events) = request_behind_a_queue(40, true, opts);
    assert_eq!((sent, retries), (1, 0));
    let d = done(&events);
    assert_eq!(d.len(), 1);
    assert!(d[0].is_ok(), "{d:?}");
    // The queue's packets still go to the caller.
    let downlink = events
        .iter()
        .filter(|e| matches!(e, Event::Downlink { .. }))
        .count();
    assert_eq!(downlink, 40);
}

#[test]
fn a_reply_that_never_comes_fails_within_the_retries_time_even_while_a_queue_drains() {
    let opts = RequestOptions {
        timeout: ms(20),
        retries: 2,
    };
    // The wait moved on while 150 stale packets came down (far more than the 60 ms three
    // attempts allow): it used those attempts, so nothing is sent again, and it fails.
    let (sent, retries, events) = request_behind_a_queue(150, false, opts);
    assert_eq!((sent, retries), (1, 0));
    let d = done(&events);
    assert!(
        matches!(d.as_slice(), [Err(RequestError::Timeout { attempts: 1 })]),
        "{d:?}"
    );
    // With the queue quiet, the timeouts and retries are as they always were.
    let (sent, retries, events) = request_behind_a_queue(0, false, opts);
    assert_eq!((sent, retries), (3, 2));
    assert!(matches!(
        done(&events).as_slice(),
        [Err(RequestError::Timeout { attempts: 3 })]
    ));
}

#[test]
fn request_queue_full_is_busy() {
    let mut h = Harness::new(CoreConfig::default());
    h.add(1, target(80, 1), |c| c.request_capacity = 2);
    for _ in 0..3 {
        let pkt = [0xA2, 1];
        h.core.request(
            CfId(1),
            &pkt,
            ReplyMatcher::echo_prefix(&pkt, 1).unwrap(),
            RequestOptions::default(),
        );
    }
    assert!(matches!(
        h.core.poll_event(),
        Some(Event::RequestDone {
            result: Err(RequestError::Busy),
            ..
        })
    ));
}

#[test]
fn safelink_keeps_uplink_exactly_once_under_ack_loss() {
    let mut h = Harness::new(CoreConfig::default());
    let a = target(80, 1);
    h.add(1, a, |c| c.send_only_capacity = 1000);
    settle(&mut h);
    for i in 0..200u8 {
        h.core.send_only(CfId(1), &[0xB1, 2, i]).unwrap();
    }
    h.drop_every.insert(CfId(1), 4);
    h.run_until(h.now + ms(1000));
    // Packet loss in this harness drops before the air, so nothing is duplicated; the link's
    // resends deliver everything, in order.
    let got: Vec<u8> = h.fake(a).computation_received.iter().map(|c| c.1).collect();
    assert_eq!(got.len(), 200);
    assert_eq!(h.fake(a).duplicates, 0);
    assert!(h.core.stats(h.now).cfs[&CfId(1)].link.resends > 0);
}

#[test]
fn garbage_acks_are_counted_not_fatal() {
    let mut core = Core::new(CoreConfig::default());
    let t = target(80, 1);
    let mut cfg = CfConfig::new(t);
    cfg.link.safelink = false;
    core.add_cf(Duration::ZERO, CfId(1), cfg).unwrap();
    let mut now = Duration::ZERO;
    let mut seed = 1u64;
    for _ in 0..2000 {
        now += ms(1);
        core.set_position(now, CfId(1), pos(0.0, now)).unwrap();
        if let Action::Exchange { .. } = core.poll_action(now) {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let len = (seed >> 59) as usize;
            let payload: Frame = (0..len).map(|i| (seed >> (i % 8 * 8)) as u8).collect();
            core.handle_result(
                now,
                ActionResult::Exchange(Ok(AckReply {
                    ack: AckResponse {
                        status: AckStatus::from_byte(1),
                        payload,
                    },
                    rssi_dbm: None,
                })),
            );
        }
        while core.poll_event().is_some() {}
    }
    let s = &core.stats(now).cfs[&CfId(1)];
    assert!(s.downlink_packets > 100);
}

/// `n` CFs in one broadcast group, each streaming 100 Hz computation (and 10 Hz log) that a
/// trivial router forwards to its two ring neighbours, with 100 Hz mocap; `control_cost` per
/// settings transfer (1 ms: a PA). Returns per CF: computation packets received per second
/// (want 200) and positions received per second over the last `measure` of the run, and the
/// send-only drops.
fn ring_run(
    config: CoreConfig,
    n: u32,
    control_cost: Duration,
    measure: Duration,
) -> (Vec<f64>, Vec<f64>, u64) {
    ring_run_with(config, n, control_cost, measure, StateEncoding::F32, false).0
}

/// Per CF, computation and position rates; and the send-only drops.
type RingRun = (Vec<f64>, Vec<f64>, u64);

/// [`ring_run`] with the fakes sending their states in `encoding`: a 16-bit one goes as a
/// compact state (port 11 ch 3), which the router hands on as a one-item packed packet, as
/// radiod's network does. Also returns the log packets received per CF per second and the
/// merges the core made. With `telemetry_in_state` the fakes send the log inside their states
/// (port 11 opcode 5), and a record counts as a log sample.
fn ring_run_with(
    config: CoreConfig,
    n: u32,
    control_cost: Duration,
    measure: Duration,
    encoding: StateEncoding,
    telemetry_in_state: bool,
) -> (RingRun, Vec<f64>, u64) {
    let inline = config.inline_mode;
    let mut h = Harness::new(config);
    h.control_cost = control_cost;
    if inline {
        h.pair_cost = BROADCAST * 2;
    }
    for i in 1..=n {
        let t = target(80, i as u8);
        h.add(i, t, |c| {
            c.downlink_busy = true;
            c.send_only_capacity = 16;
        });
        let f = h.fake_mut(t);
        f.computation_rate_hz = 100.0;
        f.computation_encoding = encoding;
        f.log_rate_hz = 10.0;
        f.telemetry_in_state = telemetry_in_state;
    }
    let mut logs = vec![0u64; n as usize];
    settle(&mut h);
    let start = h.now + ms(500);
    let end = start + measure;
    let mut next = h.now;
    while h.now < end {
        if h.now >= next {
            let t = h.now;
            for i in 1..=n {
                h.core.set_position(t, CfId(i), pos(0.1, t)).unwrap();
            }
            next += ms(10);
        }
        h.step(next.min(end));
        for e in std::mem::take(&mut h.events) {
            if let Event::Downlink { cf, packet } = e {
                let header = packet.first().map(|b| b & 0xF3);
                // A record riding on a state is a log sample, as the session makes it one.
                let split = split_telemetry(&packet);
                if (header == Some(0x52) || split.is_some()) && h.now >= start && h.now < end {
                    logs[cf.0 as usize - 1] += 1;
                }
                let deliver = match (header, split) {
                    (Some(0xB1), _) => packet.clone(),
                    (Some(0xB3), Some(SplitTelemetry { state: None, .. })) => continue,
                    (Some(0xB3), sp) => {
                        let state = sp.and_then(|s| s.state);
                        let (e, s) = compact_state(state.as_deref().unwrap_or(&packet)).unwrap();
                        pack_states(e, &[s]).unwrap()
                    }
                    _ => continue,
                };
                let left = if cf.0 == 1 { n } else { cf.0 - 1 };
                let right = if cf.0 == n { 1 } else { cf.0 + 1 };
                for nb in [left, right] {
                    h.core.send_only(CfId(nb), &deliver).unwrap();
                }
            }
        }
    }
    let secs = measure.as_secs_f64();
    let in_window = |t: Duration| t >= start && t < end;
    let comp = (1..=n)
        .map(|i| {
            let f = h.fake(target(80, i as u8));
            let c = f.computation_received.iter();
            c.filter(|(t, _)| in_window(*t)).count() as f64 / secs
        })
        .collect();
    let positions = (1..=n)
        .map(|i| {
            let f = h.fake(target(80, i as u8));
            let c = f.positions.iter();
            c.filter(|p| in_window(p.at)).count() as f64 / secs
        })
        .collect();
    let stats = h.core.stats(h.now);
    let dropped = stats.cfs.values().map(|c| c.send_only_dropped).sum();
    let merged = stats.cfs.values().map(|c| c.send_only_merged).sum();
    let logs = logs.iter().map(|&c| c as f64 / secs).collect();
    ((comp, positions, dropped), logs, merged)
}

#[test]
fn a_packed_ring_reaches_twelve_cfs_on_a_2_0_in_inline_mode() {
    // Issue 15: 12 CFs, 100 Hz positions, a 100 Hz ring and 10 Hz log per radio. Unicast f32
    // costs two exchanges per CF per 10 ms, 16.8 ms of air for 12 CFs: the ring cannot get
    // near 200 packets/s. With both neighbours' states in one packet and the log's record in
    // the CF's state (port 11 opcode 5) it is one exchange per CF per 10 ms each way: 12 x
    // 0.7 ms = 8.4 ms beside 1.05 ms of position broadcasts, 9.45 of 10 ms
    // (docs/BENCHMARKS.md has the budget). With the log in its own packets the uplink needed
    // 1.1 exchanges per CF, 3 % over the air, and this test measured 186 states/s. Before a
    // lone state waited for its partner (`CoreConfig::pack_hold`) a CF or two stayed just
    // under 195 (194.0 at the least): lone states took the exchanges.
    let inline = CoreConfig {
        inline_mode: true,
        ..CoreConfig::default()
    };
    let f32_run = ring_run_with(
        inline,
        12,
        Duration::ZERO,
        ms(2000),
        StateEncoding::F32,
        false,
    );
    let ((comp, positions, dropped), logs, merged) = ring_run_with(
        inline,
        12,
        Duration::ZERO,
        ms(2000),
        StateEncoding::F16,
        true,
    );
    assert!(positions.iter().all(|&r| r >= 99.0), "{positions:?}");
    let mean = comp.iter().sum::<f64>() / comp.len() as f64;
    let min = comp.iter().copied().fold(f64::INFINITY, f64::min);
    let mean32 = f32_run.0 .0.iter().sum::<f64>() / 12.0;
    let log_min = logs.iter().copied().fold(f64::INFINITY, f64::min);
    eprintln!(
        "12 CFs inline: packed f16 with the log in the state: {mean:.1} states/s per CF (min \
         {min:.1}, dropped {dropped}, merged {merged}, log min {log_min:.2} Hz), unicast f32 \
         {mean32:.1}"
    );
    // The target is 195 for each CF. Virtual time: the same figures every run.
    assert!(mean >= 198.0, "{mean} {comp:?} dropped {dropped}");
    assert!(min >= 197.0, "{min} {comp:?} dropped {dropped}");
    assert_eq!(dropped, 0);
    assert!(mean32 < 140.0, "unicast f32: {mean32}");
    assert!(merged > 0);
    assert!(log_min >= 9.5, "{logs:?}");
    assert_eq!(f32_run.2, 0, "f32 packets are never merged");
}

#[test]
fn a_packed_ring_of_six_cfs_on_a_pa() {
    // Issue 15's PA target: 6 CFs, positions, a 100 Hz packed ring with the log in the state;
    // 1 ms per settings transfer. Short of 195: no lone state waits on a PA (module docs,
    // "Computation packing"), and a turn's lone states and the empty ack that ends it take
    // the exchanges the states need (docs/BENCHMARKS.md). This pins what it reaches.
    let ((comp, positions, dropped), logs, _) = ring_run_with(
        CoreConfig::default(),
        6,
        ms(1),
        ms(2000),
        StateEncoding::F16,
        true,
    );
    assert!(positions.iter().all(|&r| r >= 99.0), "{positions:?}");
    let mean = comp.iter().sum::<f64>() / comp.len() as f64;
    let min = comp.iter().copied().fold(f64::INFINITY, f64::min);
    let log_min = logs.iter().copied().fold(f64::INFINITY, f64::min);
    eprintln!("6 CFs on a PA: {mean:.1} states/s per CF (min {min:.1}, dropped {dropped}, log min {log_min:.2} Hz)");
    // 192.8 on the mean and 186.5 at the least (a hold here made it 184.6 and 182.5).
    assert!(mean >= 192.0, "{mean} {comp:?} dropped {dropped}");
    assert!(min >= 185.0, "{min} {comp:?} dropped {dropped}");
    assert!(log_min >= 9.5, "{logs:?}");
}

#[test]
fn a_lone_packed_state_waits_for_its_partner_no_longer_than_the_hold() {
    // One neighbour silent: the other's states still go, each at most `pack_hold` (and the
    // exchange) after the core first saw it, and none is dropped.
    let mut h = Harness::new(CoreConfig {
        inline_mode: true,
        ..CoreConfig::default()
    });
    let a = target(80, 1);
    h.add(1, a, |c| c.downlink_busy = true);
    settle(&mut h);
    let state = LocState {
        src_agent: 2,
        x_hat_m: 1.0,
        y_hat_m: 0.0,
        z_hat_m: 0.0,
        alpha: 0.0,
        beta: 0.0,
        gamma: 0.0,
    };
    let packet = pack_states(StateEncoding::F16, &[state]).unwrap();
    let start = h.now;
    let mut sent = Vec::new();
    for k in 0..50u32 {
        let t = start + ms(10) * k;
        h.run_until(t);
        h.core.send_only(CfId(1), &packet).unwrap();
        sent.push(h.now);
    }
    h.run_until(h.now + ms(50));
    let got: Vec<Duration> = h.fake(a).computation_received.iter().map(|c| c.0).collect();
    assert_eq!(got.len(), sent.len(), "{got:?}");
    let worst = sent
        .iter()
        .zip(&got)
        .map(|(s, g)| g.saturating_sub(*s))
        .max()
        .unwrap();
    assert!(worst <= PACK_HOLD + ms(2), "{worst:?}");
    // It did wait: a partner could have come meanwhile.
    assert!(worst >= PACK_HOLD, "{worst:?}");
    let s = &h.core.stats(h.now).cfs[&CfId(1)];
    assert_eq!((s.send_only_lone, s.send_only_hold_expired), (50, 50));
    assert_eq!(s.send_only_dropped, 0);
}

#[test]
fn packed_states_merge_only_with_another_source_of_the_same_encoding() {
    let state = |src_agent| LocState {
        src_agent,
        x_hat_m: 1.0,
        y_hat_m: 0.0,
        z_hat_m: 0.0,
        alpha: 0.0,
        beta: 0.0,
        gamma: 0.0,
    };
    let f16 = StateEncoding::F16;
    let i16 = StateEncoding::I16 { scale_exp: -10 };
    let one = |e, s| pack_states(e, &[state(s)]).unwrap();
    let mut q: VecDeque<Frame> = VecDeque::new();
    let other: Frame = [0xB1, 2, 7, 0, 0, 0].into_iter().collect();
    q.extend([
        one(f16, 3),
        other.clone(),
        one(f16, 3),
        one(i16, 4),
        one(f16, 5),
        one(f16, 6),
    ]);
    let (first, merged) = pop_send_only(&mut q).unwrap();
    assert!(merged);
    let (_, items) = packed_states(&first).unwrap();
    assert_eq!(
        items.iter().map(|s| s.src_agent).collect::<Vec<_>>(),
        [3, 5]
    );
    // The rest keep their order; f32 and other packets go as they came.
    assert_eq!(pop_send_only(&mut q), Some((other, false)));
    let (f, merged) = pop_send_only(&mut q).unwrap();
    assert!(merged, "3 with 6 (4 is i16)");
    assert_eq!(
        packed_states(&f)
            .unwrap()
            .1
            .iter()
            .map(|s| s.src_agent)
            .collect::<Vec<_>>(),
        [3, 6]
    );
    assert_eq!(pop_send_only(&mut q), Some((one(i16, 4), false)));
    assert!(q.is_empty());
    // A full packet and a lone one go alone.
    let full = pack_states(f16, &[state(1), state(2)]).unwrap();
    q.extend([full.clone(), one(f16, 3)]);
    assert_eq!(pop_send_only(&mut q), Some((full, false)));
    assert_eq!(pop_send_only(&mut q), Some((one(f16, 3), false)));
    assert_eq!(pop_send_only(&mut q), None);
}

#[test]
fn ring_computation_on_a_pa_is_fully_delivered_for_four_cfs() {
    // The air is exactly full (module docs, "Address changes"): a window between two position
    // broadcasts has room for 8 exchanges, and serving one CF per window leaves no address
    // change to pay for. Before the deferral, two CFs shared each window and the ring got
    // 166 of 200 packets/s per CF.
    let (comp, positions, dropped) = ring_run(CoreConfig::default(), 4, ms(1), ms(2000));
    assert!(positions.iter().all(|&r| r >= 99.0), "{positions:?}");
    assert!(comp.iter().all(|&r| r >= 195.0), "{comp:?}");
    assert_eq!(dropped, 0);
    // Without it: address changes in every window, and the ring does not fit.
    let off = CoreConfig {
        defer_switch_max: Duration::ZERO,
        ..CoreConfig::default()
    };
    let (comp, positions, dropped) = ring_run(off, 4, ms(1), ms(2000));
    assert!(positions.iter().all(|&r| r >= 99.0), "{positions:?}");
    let mean = comp.iter().sum::<f64>() / comp.len() as f64;
    assert!(mean < 190.0 && dropped > 0, "{comp:?} {dropped}");
}

#[test]
fn a_deferred_address_change_waits_at_most_defer_switch_max() {
    // CF 1 has more send-only traffic than the air can carry; CF 2 sits in the same broadcast
    // group with a request. On a PA the core stays on CF 1 between broadcasts and switches to
    // CF 2 right after a broadcast (its round-robin turn) or, at the latest, once CF 2's last
    // exchange is `defer_switch_max` old.
    let mut h = Harness::new(CoreConfig::default());
    h.control_cost = ms(1);
    let (a, b) = (target(80, 1), target(80, 2));
    h.add(1, a, |c| c.send_only_capacity = 64);
    h.add(2, b, |_| {});
    settle(&mut h);
    let end = h.now + ms(1000);
    let mut asked = None;
    let mut k = 0u64;
    h.run_with(end, ms(10), |h, _| {
        let t = h.now;
        for i in 1..=2 {
            h.core.set_position(t, CfId(i), pos(0.1, t)).unwrap();
        }
        for _ in 0..20 {
            h.core.send_only(CfId(1), &[0xB1, 2, 7]).unwrap();
        }
        k += 1;
        if k % 10 == 5 {
            let pkt = [0xA2, k as u8];
            let m = ReplyMatcher::echo_prefix(&pkt, 1).unwrap();
            h.core.request(CfId(2), &pkt, m, RequestOptions::default());
            asked.get_or_insert(t);
        }
    });
    let done = h
        .events
        .iter()
        .filter(|e| {
            matches!(
                e,
                Event::RequestDone {
                    cf: CfId(2),
                    result: Ok(_),
                    ..
                }
            )
        })
        .count();
    assert_eq!(done, 10, "every request to the quiet CF completes");
    // CF 2 is never left alone longer than the bound (plus the exchange on the air and a
    // broadcast with its switches).
    let t2: Vec<Duration> = h
        .log
        .iter()
        .filter(|(t, k)| *t >= asked.unwrap() && matches!(k, Kind::Exchange(CfId(2), _)))
        .map(|(t, _)| *t)
        .collect();
    let max_gap = t2.windows(2).map(|w| w[1] - w[0]).max().unwrap();
    assert!(max_gap <= ms(50 + 6), "{max_gap:?}");
    // The deferral happened: CF 1's exchanges come in runs between broadcasts, so address
    // changes between the two CFs are rare next to the exchanges.
    let s = h.core.stats(h.now).radio;
    assert!(s.switches_deferred > 0);
    let switches = h
        .log
        .windows(2)
        .filter(|w| matches!((&w[0].1, &w[1].1), (Kind::Exchange(x, _), Kind::Exchange(y, _)) if x != y))
        .count();
    assert!(
        switches * 20 < s.exchanges as usize,
        "{switches} of {}",
        s.exchanges
    );
    assert!(h.fake(a).positions.len() >= 99 && h.fake(b).positions.len() >= 99);
}

#[test]
fn a_landing_neighbours_setpoints_do_not_starve_a_busy_cf_of_its_polls() {
    // Chaos seeds 181, 324, 784: one vehicle of a broadcast group lands (a fresh setpoint every
    // 5 ms, class 4) while the other flies with 100 Hz computation and 10 Hz log downlink. After
    // every broadcast the landing CF's setpoint puts the dongle on its address, and the busy
    // CF's polls were deferred "to the next broadcast", which the next setpoint took again:
    // the busy CF got one exchange per `defer_switch_max` (20 a second), its TX queue filled,
    // its health reports stalled and its session restarted the link in flight.
    let mut h = Harness::new(CoreConfig::default());
    h.control_cost = ms(1);
    let (a, b) = (target(80, 1), target(80, 2));
    h.add(1, a, |_| {});
    h.add(2, b, |c| c.downlink_busy = true);
    let f = h.fake_mut(b);
    f.computation_rate_hz = 100.0;
    f.log_rate_hz = 10.0;
    settle(&mut h);
    let start = h.now;
    let end = start + ms(2000);
    h.run_with(end, ms(5), |h, k| {
        let t = h.now;
        if k % 2 == 0 {
            for i in 1..=2 {
                h.core.set_position(t, CfId(i), pos(0.1, t)).unwrap();
            }
        }
        h.core.set_setpoint(t, CfId(1), &[0xC1, k as u8]).unwrap();
    });
    // The busy CF is polled fast enough to carry its 110 packets a second, so its queue stays
    // short; the landing CF gets a setpoint per `SETPOINT_MIN_INTERVAL` at least as often as
    // its firmware's 100 Hz loop flies one (the others are replaced in the slot).
    let fb = h.fake(b);
    assert!(fb.tx_sent >= 200, "{} downlink packets in 2 s", fb.tx_sent);
    assert!(fb.tx_queue_len() < 10, "{} queued", fb.tx_queue_len());
    assert_eq!(fb.tx_dropped, 0);
    assert!(
        h.fake(a).setpoints.len() >= 199,
        "{}",
        h.fake(a).setpoints.len()
    );
    assert!(h.fake(a).positions.len() >= 195 && fb.positions.len() >= 195);
}

/// Chaos seed 625: cf1's link is restarted (its firmware had gone quiet inside an ack-loss
/// burst) with 150 packets queued on board and its startup's first reply behind them, while
/// cf2 lands, its session moving the setpoint on every pose and every tick (200 Hz); both
/// vehicles send 110 packets a second and take the ring's 100 states a second. Each of cf2's
/// setpoints went out at once (class 4), and cf1's polls were deferred to the next broadcast
/// whenever cf2 held the turn: the reply came after its retries' time and the startup failed.
#[test]
fn a_restarted_cf_drains_its_queue_beside_a_landing_neighbour() {
    let mut h = Harness::new(CoreConfig::default());
    h.control_cost = ms(1);
    let (a, b) = (target(80, 1), target(80, 2));
    for (id, t) in [(1, a), (2, b)] {
        h.add(id, t, |c| c.downlink_busy = true);
        let f = h.fake_mut(t);
        f.computation_rate_hz = 100.0;
        f.log_rate_hz = 10.0;
    }
    settle(&mut h);
    for i in 0..150u8 {
        h.fake_mut(a).push_downlink(&[0x52, 1, i, 0, 0, 7]);
    }
    let start = h.now;
    h.core.restart_link(start, CfId(1)).unwrap();
    let pkt = [0xA2, 1];
    let rid = h.core.request(
        CfId(1),
        &pkt,
        ReplyMatcher::echo_prefix(&pkt, 1).unwrap(),
        RequestOptions::default(),
    );
    let (setpoints0, positions0) = (h.fake(b).setpoints.len(), h.fake(b).positions.len());
    let mut replied = None;
    h.run_with(start + ms(1000), ms(5), |h, k| {
        let t = h.now;
        if k % 2 == 0 {
            for i in 1..=2 {
                h.core.set_position(t, CfId(i), pos(0.1, t)).unwrap();
                // The ring's states: each vehicle's goes to the other.
                h.core.send_only(CfId(i), &[0xB1, 2, k as u8]).unwrap();
            }
        }
        h.core.set_setpoint(t, CfId(2), &[0xC1, k as u8]).unwrap();
        for e in h.events.drain(..) {
            if let Event::RequestDone { id, result, .. } = e {
                if id == rid && replied.is_none() {
                    replied = Some(result.map(|_| t - start));
                }
            }
        }
    });
    // Within the 400 ms its retries allow (it came at 360 ms; before, it timed out and 27
    // packets were still queued after a second).
    assert!(matches!(replied, Some(Ok(t)) if t < ms(400)), "{replied:?}");
    assert!(
        h.fake(a).tx_queue_len() < 10,
        "{}",
        h.fake(a).tx_queue_len()
    );
    // The landing vehicle still gets a setpoint per 100 Hz loop period, and every position.
    let fb = h.fake(b);
    assert!(fb.setpoints.len() - setpoints0 >= 99);
    assert!(fb.positions.len() - positions0 >= 99);
    assert_eq!(fb.tx_dropped, 0);
}

#[test]
fn computation_goes_before_requests_before_polls_and_requests_are_not_starved() {
    let mut h = Harness::new(CoreConfig::default());
    let (a, b) = (target(80, 1), target(80, 2));
    h.add(1, a, |c| c.send_only_capacity = 64);
    h.add(2, b, |_| {});
    settle(&mut h);
    // CF 2 has a request, CF 1 computation: CF 1's send-only goes first.
    let pkt = [0xA2, 9];
    let m = ReplyMatcher::echo_prefix(&pkt, 1).unwrap();
    h.core.request(CfId(2), &pkt, m, RequestOptions::default());
    for i in 0..40u8 {
        h.core.send_only(CfId(1), &[0xB1, 2, i]).unwrap();
    }
    let pkt = [0xA2, 7];
    let m = ReplyMatcher::echo_prefix(&pkt, 1).unwrap();
    h.core.request(CfId(1), &pkt, m, RequestOptions::default());
    // A fresh round (settling left a turn in progress, which would go on).
    h.core.turn = None;
    h.core.served.clear();
    h.step(ms(100));
    assert!(matches!(&h.log[0].1, Kind::Exchange(CfId(1), f) if f[0] & 0xF3 == 0xB1));
    h.run_until(h.now + ms(40));
    // CF 1's own request waited behind `burst` send-only packets, not behind all 40.
    let ex1: Vec<u8> = h
        .log
        .iter()
        .filter_map(|(_, k)| match k {
            Kind::Exchange(CfId(1), f) if f.len() > 1 => Some(f[0] & 0xF3),
            _ => None,
        })
        .collect();
    let first_request = ex1.iter().position(|&p| p == 0xA2).unwrap();
    assert_eq!(first_request, usize::from(CoreConfig::default().burst));
    assert!(ex1[..first_request].iter().all(|&p| p == 0xB1));
    // Both requests completed.
    let done = h
        .events
        .iter()
        .filter(|e| matches!(e, Event::RequestDone { result: Ok(_), .. }))
        .count();
    assert_eq!(done, 2);
}

#[test]
fn the_dongles_ack_rssi_reaches_the_stats() {
    let mut h = Harness::new(CoreConfig::default());
    let a = target(80, 1);
    h.add(1, a, |_| {});
    settle(&mut h);
    assert_eq!(h.core.stats(h.now).cfs[&CfId(1)].ack_rssi_dbm, None);
    h.rssi = Some(48);
    h.run_until(h.now + ms(300));
    assert_eq!(h.core.stats(h.now).cfs[&CfId(1)].ack_rssi_dbm, Some(48));
}

/// A session whose Crazyflie went quiet asks for its link afresh: a new Safelink handshake
/// (the Crazyflie answers it and the link is up again), its waiting requests fail with
/// `LinkLost`, and its setpoint is no longer streamed (one from before could spin up a
/// vehicle that rebooted meanwhile). Its neighbour's link is untouched.
#[test]
fn restarting_one_link_handshakes_again_and_drops_what_was_waiting() {
    let mut h = Harness::new(CoreConfig::default());
    let a = target(80, 1);
    let b = target(80, 2);
    h.add(1, a, |_| {});
    h.add(2, b, |_| {});
    h.fake_mut(a).answer_requests = false;
    settle(&mut h);
    h.core
        .set_setpoint(h.now, CfId(1), &[0xC1, 1, 2, 3])
        .unwrap();
    let pkt = [0xA2, 1];
    h.core.request(
        CfId(1),
        &pkt,
        ReplyMatcher::echo_prefix(&pkt, 1).unwrap(),
        RequestOptions::default(),
    );
    h.run_until(h.now + ms(30));
    h.events.clear();
    h.core.restart_link(h.now, CfId(1)).unwrap();
    assert!(matches!(
        h.core.cfs[&CfId(1)].link.state(),
        LinkState::Handshaking { .. }
    ));
    assert_eq!(h.core.cfs[&CfId(2)].link.state(), LinkState::Connected);
    while let Some(e) = h.core.poll_event() {
        h.events.push(e);
    }
    assert!(h.events.iter().any(|e| matches!(
        e,
        Event::RequestDone {
            cf: CfId(1),
            result: Err(RequestError::LinkLost),
            ..
        }
    )));
    h.log.clear();
    h.run_until(h.now + ms(300));
    assert_eq!(h.core.cfs[&CfId(1)].link.state(), LinkState::Connected);
    let sent_setpoint = h.log.iter().any(|(_, k)| {
        matches!(k, Kind::Exchange(CfId(1), f) if f.first().is_some_and(|b| b & 0xF3 == 0xC1))
    });
    assert!(
        !sent_setpoint,
        "the setpoint from before the restart went out"
    );
    assert_eq!(h.core.stats(h.now).cfs[&CfId(1)].link_restarts, 1);
    assert!(matches!(
        h.core.restart_link(h.now, CfId(9)),
        Err(CoreError::UnknownCf(CfId(9)))
    ));
}

/// `n` CFs on one channel, each streaming a 10 Hz log block, with 100 Hz mocap for all of them
/// (broadcast, 4 per packet). A PA (`inline` false) pays 1 ms per settings transfer, a 2.0 in
/// inline mode none but two transfers per broadcast pair, as the simulated radio's timing
/// model does. Returns, over the last `measure` of the run, the positions and log packets
/// each CF delivered per second, and the mocap-to-air latency p99 of the positions (from the
/// frame time to the end of the transfer that carried them).
fn log_run(n: u32, inline: bool, measure: Duration) -> (Vec<f64>, Vec<f64>, Duration) {
    let mut h = Harness::new(CoreConfig {
        inline_mode: inline,
        ..CoreConfig::default()
    });
    if inline {
        h.pair_cost = BROADCAST * 2;
    } else {
        h.control_cost = ms(1);
    }
    for i in 1..=n {
        let t = target(80, i as u8);
        h.add(i, t, |c| c.downlink_busy = true);
        h.fake_mut(t).log_rate_hz = 10.0;
    }
    // The handshakes take one exchange each; `settle`'s 20 ms is too short for 48.
    let t = h.now + ms(200);
    h.run_until(t);
    let connected = h.core.cfs.values().filter(|c| c.connected()).count();
    assert_eq!(connected, n as usize);
    let start = h.now + ms(1000);
    let end = start + measure;
    let mut next = h.now;
    let mut logs = vec![0u64; n as usize];
    let mut frame_at = BTreeMap::new();
    let mut k = 0u32;
    while h.now < end {
        if h.now >= next {
            // x carries the frame number (mm), so that a reception names its frame.
            frame_at.insert(k, next);
            for i in 1..=n {
                h.core
                    .set_position(next, CfId(i), pos(k as f32 / 1000.0, next))
                    .unwrap();
            }
            k += 1;
            next += ms(10);
        }
        h.step(next.min(end));
        for e in std::mem::take(&mut h.events) {
            if let Event::Downlink { cf, packet } = e {
                let counted = h.now >= start && packet.first().map(|b| b & 0xF3) == Some(0x52);
                if let (true, Some(c)) = (counted, logs.get_mut(cf.0 as usize - 1)) {
                    *c += 1;
                }
            }
        }
    }
    let secs = measure.as_secs_f64();
    let in_window = |t: Duration| t >= start && t < end;
    let mut latencies = Vec::new();
    let positions = (1..=n)
        .map(|i| {
            let f = h.fake(target(80, i as u8));
            let got: Vec<_> = f.positions.iter().filter(|p| in_window(p.at)).collect();
            for p in &got {
                let frame = (p.xyz[0] * 1000.0).round() as u32;
                if let Some(t) = frame_at.get(&frame) {
                    latencies.push(p.at.saturating_sub(*t));
                }
            }
            got.len() as f64 / secs
        })
        .collect();
    latencies.sort();
    let p99 = latencies
        .get((latencies.len() * 99).div_ceil(100).saturating_sub(1))
        .copied()
        .unwrap_or(Duration::MAX);
    let logs = logs.iter().map(|&c| c as f64 / secs).collect();
    (positions, logs, p99)
}

#[test]
fn a_pa_delivers_positions_and_10_hz_log_to_32_cfs() {
    // The PA's budget (docs/BENCHMARKS.md): each 10 ms frame spends 5.8 ms on the position
    // broadcast and the four settings transfers around it, leaving 4.2 ms for the 3.2 log
    // packets due. One poll per visit costs 1 ms of address change + 0.7 ms per packet and
    // fits 3 (9.4 Hz per CF); draining a CF's queue while the dongle is on its address
    // (about 1.8 packets per visit) fits them all.
    // A visit takes what has queued up, so a CF's count over the window moves in steps of
    // about two packets: the mean is held to 10 Hz, each CF to within two packets of it.
    assert_positions_and_10_hz_log(log_run(32, false, ms(4000)), ms(10));
}

#[test]
fn a_2_0_in_inline_mode_delivers_positions_and_10_hz_log_to_48_cfs() {
    // 12 broadcast packets (4.2 ms) per frame and 4.8 log packets (3.4 ms): fits without
    // draining, and the position latency stays under 5 ms (the last packet ends 4.2 ms after
    // the frame, plus at most one exchange in flight when the frame arrives).
    assert_positions_and_10_hz_log(log_run(48, true, ms(4000)), ms(5));
}

/// Issue 15's targets for a `log_run`: every CF at least 99 % of the 100 Hz positions, the
/// log's mean at 10 Hz and each CF within two packets of it, position latency p99 under
/// `p99_max`.
fn assert_positions_and_10_hz_log(run: (Vec<f64>, Vec<f64>, Duration), p99_max: Duration) {
    let (positions, logs, p99) = run;
    assert!(positions.iter().all(|&r| r >= 99.0), "{positions:?}");
    let mean = logs.iter().sum::<f64>() / logs.len() as f64;
    assert!(
        mean >= 9.95 && logs.iter().all(|&r| r >= 9.5),
        "{mean} {logs:?}"
    );
    assert!(p99 < p99_max, "{p99:?}");
}
