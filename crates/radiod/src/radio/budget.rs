//! The air-time budget of one radio per 10 ms mocap frame, worked out from the timing model
//! ([`SimTiming`]) and the way the scheduler spends the air: how many Crazyflies, with what
//! traffic, one radio carries. `radiod --sim N` lays its fleet out with it
//! ([`crate::config::Config::sim_by_load`]) and the daemon warns at start about a configured
//! radio whose load does not fit.
//!
//! The arithmetic (`docs/BENCHMARKS.md`, "The air-time budget per 10 ms"):
//! - Positions go out as packed broadcasts, `per_packet` CFs to a packet. A Crazyradio 2.0 in
//!   inline mode pays one broadcast per packet (a pair costs two); the others send pairs in
//!   one transfer. A PA leaves the CFs' address for the broadcast address with acks off and
//!   comes back: four settings control transfers per frame (a 2.0 outside inline mode pays
//!   the same four, at 2.5 ms each). A PA without broadcast sends every position unicast.
//! - Each CF needs, per frame, as many acked exchanges as the larger of what goes up (the
//!   computation packets it receives: unicast delivery is one exchange per in-neighbour's
//!   packet) and what comes down (its log packets and its own computation packets, which ride
//!   on the acks).
//! - Outside inline mode every visit to another CF's address costs one control transfer. A
//!   visit carries up to [`UPLINK_PER_VISIT`] queued uplink packets (the send-only FIFOs are
//!   served in bursts) and drains downlink [`DOWNLINK_PER_VISIT`] at a time (the PA drain), and
//!   the first visit of a frame is the one that brings the dongle back from the broadcast
//!   address (already counted).
//! - The positions must have gone out within the latency target ([`latency_target`]), with one
//!   exchange that was already in flight when the frame arrived.
//!
//! The model ignores loss, resends, polls that come back empty, requests and setpoints;
//! [`HEADROOM`] keeps room for them when a layout is chosen. Its saturation points are those of
//! the scheduler bench (tests below): a 4-CF 100 Hz ring fits on a PA and on a 2.0 inline and
//! an 8-CF one on neither, 48 CFs with positions and 10 Hz log fit on a 2.0 inline and 32 on a
//! PA, 48 on a PA do not.
//!
//! # Invariants
//! - Pure arithmetic: no clock, no I/O; the same load gives the same budget.
//! - [`Budget::total`] is the sum of its parts.

use std::collections::BTreeMap;
use std::time::Duration;

use super::sim::{SimDongle, SimTiming};
use crate::config::{
    ComputationKind, Config, CrazyflieConfig, EncodingKind, FirmwareKind, RadioKind,
};

/// One mocap frame: the window the budget is for.
pub const FRAME: Duration = Duration::from_millis(10);

/// The share of a frame a layout may plan for; the rest is for resends, requests, setpoints
/// and polls.
pub const HEADROOM: f64 = 0.9;

/// Queued uplink packets one visit carries on a dongle that pays for an address change (the
/// scheduler bench's 4-CF ring on a PA was served one CF per frame, eight exchanges each).
pub const UPLINK_PER_VISIT: f64 = 8.0;

/// Downlink packets one visit drains where nothing goes up (the PA drain reached 1.84 per
/// visit at 32 CFs with 10 Hz log; two is what it does once the queues fill).
pub const DOWNLINK_PER_VISIT: f64 = 2.0;

/// What one Crazyflie puts on the air, per second.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct CfLoad {
    /// Log packets it sends (one per block and period).
    pub log_hz: f64,
    /// Computation packets it sends (its own, once per computation step).
    pub computation_tx_hz: f64,
    /// Exchanges per second that deliver computation to it: one per in-neighbour's packet
    /// (unicast delivery), or one per two compact states (`computation.encoding` f16 or
    /// i16: the scheduler packs two neighbours' states into one packet).
    pub computation_rx_hz: f64,
    /// Its positions go to it alone, one exchange per frame (the thesis's port 12 ch 0, which
    /// the daemon sends thesis-firmware vehicles on real radios), not in a packed broadcast.
    pub unicast_positions: bool,
}

/// How positions reach the Crazyflies of one radio.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PositionLoad {
    /// Mocap frames per second (one packed broadcast round per frame).
    pub rate_hz: u16,
    /// Positions per broadcast packet: 4 for the stock packed format, 3 for the thesis's (for
    /// the CFs whose positions are broadcast).
    pub per_packet: usize,
}

/// Where one frame's air time goes, in the model.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Budget {
    /// Crazyflies on the radio.
    pub cfs: usize,
    /// Settings control transfers: to and from the broadcast address, and address changes.
    pub control: Duration,
    /// Position broadcasts (or, without broadcast, position exchanges).
    pub positions: Duration,
    /// Exchanges that carry computation packets up (and, on their acks, what comes down).
    pub computation: Duration,
    /// Exchanges that only fetch log packets.
    pub log: Duration,
    /// From the frame's arrival to its last position on the air.
    pub positions_end: Duration,
}

impl Budget {
    pub fn total(&self) -> Duration {
        self.control + self.positions + self.computation + self.log
    }

    /// The share of a frame it takes.
    pub fn share(&self) -> f64 {
        self.total().as_secs_f64() / FRAME.as_secs_f64()
    }

    /// Fits within `headroom` of a frame, with the positions out within `latency`.
    pub fn fits(&self, headroom: f64, latency: Duration) -> bool {
        self.share() <= headroom && self.positions_end <= latency
    }
}

/// `5 Crazyflies, 7.70 ms (77 %): control 0.00, positions 0.70, computation 7.00, log 0.00;
/// positions out 1.40 ms after the frame` (what `--print-config` and the daemon's warning say).
impl std::fmt::Display for Budget {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let ms = |d: Duration| d.as_secs_f64() * 1e3;
        write!(
            f,
            "{} Crazyflies, {:.2} ms ({:.0} %): control {:.2}, positions {:.2}, computation \
             {:.2}, log {:.2}; positions out {:.2} ms after the frame",
            self.cfs,
            ms(self.total()),
            self.share() * 100.0,
            ms(self.control),
            ms(self.positions),
            ms(self.computation),
            ms(self.log),
            ms(self.positions_end),
        )
    }
}

/// The position latency a layout must keep (issue targets: p99 under 5 ms on a 2.0 in inline
/// mode, under 10 ms on the others).
pub fn latency_target(dongle: SimDongle) -> Duration {
    match dongle {
        SimDongle::Cr2Inline => Duration::from_millis(5),
        SimDongle::Pa | SimDongle::PaNoBroadcast | SimDongle::Cr2Legacy => FRAME,
    }
}

/// The settings control transfer `dongle` pays, if any.
fn control_transfer(dongle: SimDongle, t: &SimTiming) -> Option<Duration> {
    match dongle {
        SimDongle::Cr2Inline => None,
        SimDongle::Cr2Legacy => Some(t.control_transfer_cr2),
        SimDongle::Pa | SimDongle::PaNoBroadcast => Some(t.control_transfer_pa),
    }
}

/// One frame of `cfs` on a `dongle` with timing `t`.
pub fn budget(dongle: SimDongle, t: &SimTiming, positions: PositionLoad, cfs: &[CfLoad]) -> Budget {
    let n = cfs.len();
    if n == 0 {
        return Budget::default();
    }
    let per_frame = |hz: f64| hz * FRAME.as_secs_f64();
    let control = control_transfer(dongle, t);
    let frames_per_position = per_frame(f64::from(positions.rate_hz));
    let unicast = |cf: &CfLoad| cf.unicast_positions || dongle == SimDongle::PaNoBroadcast;
    let mut b = Budget {
        cfs: n,
        ..Budget::default()
    };

    // Packed position broadcasts, then the unicast ones.
    let broadcast_cfs = cfs.iter().filter(|c| !unicast(c)).count();
    let mut visits = 0.0;
    let mut end = t.exchange; // an exchange in flight when the frame arrives
    if broadcast_cfs > 0 {
        let packets = broadcast_cfs.div_ceil(positions.per_packet.max(1));
        let air = if dongle == SimDongle::Cr2Inline {
            t.broadcast * packets as u32
        } else {
            t.broadcast_pair * (packets / 2) as u32 + t.broadcast * (packets % 2) as u32
        };
        b.positions += air.mul_f64(frames_per_position);
        let switch = control.map_or(Duration::ZERO, |c| c * 2);
        b.control += (switch * 2).mul_f64(frames_per_position);
        end += switch + air;
        // The first visit after the broadcasts is the return from the broadcast address,
        // which the switch already paid.
        visits -= 1.0;
    }
    let unicast_cfs = n - broadcast_cfs;
    b.positions += t.exchange.mul_f64(unicast_cfs as f64 * frames_per_position);
    visits += unicast_cfs as f64 * frames_per_position;
    end += (t.exchange + control.unwrap_or(Duration::ZERO)) * unicast_cfs as u32;
    b.positions_end = end;

    // Each CF's exchanges, and the visits that cost an address change.
    for cf in cfs {
        // What comes down first rides on the acks of its position exchanges.
        let on_positions = if unicast(cf) {
            frames_per_position
        } else {
            0.0
        };
        let up = per_frame(cf.computation_rx_hz);
        let down = (per_frame(cf.log_hz + cf.computation_tx_hz) - on_positions).max(0.0);
        let air = t.exchange.mul_f64(up.max(down));
        if up > 0.0 {
            b.computation += air;
        } else {
            b.log += air;
        }
        visits += if up >= down {
            up / UPLINK_PER_VISIT
        } else {
            up / UPLINK_PER_VISIT + (down - up) / DOWNLINK_PER_VISIT
        };
    }
    if let Some(c) = control {
        b.control += c.mul_f64(visits.max(0.0));
    }
    b
}

/// What each of `config`'s Crazyflies puts on the air, in config order: its log blocks (one
/// packet per block and period), and, for an agent with an enabled computation, its own
/// packets and one delivery per in-neighbour's packet. A `knn` graph, whose edges need the
/// vehicles' positions, counts `k` in-neighbours each.
pub fn cf_loads(config: &Config) -> Vec<CfLoad> {
    let rate_of: BTreeMap<u8, f64> = config
        .crazyflies
        .iter()
        .filter(|c| c.computation.enabled && c.computation.kind != ComputationKind::None)
        .filter_map(|c| Some((c.agent?, f64::from(c.computation.rate_hz))))
        .collect();
    let agents: Vec<u8> = rate_of.keys().copied().collect();
    let mut rx: BTreeMap<u8, f64> = BTreeMap::new();
    match config.network.edges_for(&agents) {
        Some(edges) => {
            for [src, dst] in edges {
                *rx.entry(dst).or_default() += rate_of.get(&src).copied().unwrap_or(0.0);
            }
        }
        None => {
            let k = config
                .network
                .k
                .unwrap_or(2)
                .min(agents.len().saturating_sub(1));
            for (a, hz) in &rate_of {
                rx.insert(*a, hz * k as f64);
            }
        }
    }
    config
        .crazyflies
        .iter()
        .map(|c| {
            let log_hz = c
                .log
                .iter()
                .map(|b| 1000.0 / f64::from(b.period_ms.max(1)))
                .sum();
            let agent = c.agent.filter(|a| rate_of.contains_key(a));
            let per_exchange = if c.computation.encoding == EncodingKind::F32 {
                1.0
            } else {
                crtp::thesis::MAX_PACKED_STATES as f64
            };
            CfLoad {
                log_hz,
                computation_tx_hz: agent.and_then(|a| rate_of.get(&a)).copied().unwrap_or(0.0),
                computation_rx_hz: agent.and_then(|a| rx.get(&a)).copied().unwrap_or(0.0)
                    / per_exchange,
                unicast_positions: false,
            }
        })
        .collect()
}

/// How positions reach `cf` when it flies on a simulated radio: the daemon sends thesis-firmware
/// vehicles the thesis's packed positions there (three to a packet) and stock ones the stock
/// packed positions (four), at the simulated mocap's 100 Hz.
pub fn sim_positions(cf: &CrazyflieConfig) -> PositionLoad {
    PositionLoad {
        rate_hz: 100,
        per_packet: match cf.firmware {
            FirmwareKind::Thesis => crtp::thesis::MAX_PACKED_POSITIONS,
            _ => crtp::localization::MAX_PACKED_POSITIONS,
        },
    }
}

/// The budget of each of `config`'s simulated radios behind `dongle`s, in config order.
pub fn sim_radio_budgets(config: &Config, dongle: SimDongle) -> Vec<(String, Budget)> {
    radio_budgets(config, dongle)
        .into_iter()
        .zip(&config.radios)
        .filter(|(_, r)| r.kind == RadioKind::Sim)
        .map(|((name, _, b), _)| (name, b))
        .collect()
}

/// The budget of each of `config`'s radios, in config order, with the dongle it was worked
/// out for: a PA's, a Crazyradio 2.0's in inline mode (which radiod uses where the dongle has
/// it), and `sim` for the simulated ones. On a simulated radio every vehicle's positions are
/// broadcast ([`sim_positions`]); on a real one a thesis-firmware vehicle's go unicast and a
/// stock one's in the stock packed broadcast.
pub fn radio_budgets(config: &Config, sim: SimDongle) -> Vec<(String, SimDongle, Budget)> {
    let loads = cf_loads(config);
    let timing = SimTiming::default();
    config
        .radios
        .iter()
        .map(|r| {
            let dongle = match r.kind {
                RadioKind::Sim => sim,
                RadioKind::Pa => SimDongle::Pa,
                RadioKind::Crazyradio2 => SimDongle::Cr2Inline,
            };
            let on: Vec<(&CrazyflieConfig, CfLoad)> = config
                .crazyflies
                .iter()
                .zip(&loads)
                .filter(|(c, _)| c.radio.as_deref() == Some(r.name.as_str()))
                .map(|(c, l)| (c, *l))
                .collect();
            let (positions, cfs) = if r.kind == RadioKind::Sim {
                let positions = on.first().map_or(
                    PositionLoad {
                        rate_hz: 100,
                        per_packet: crtp::thesis::MAX_PACKED_POSITIONS,
                    },
                    |(c, _)| sim_positions(c),
                );
                (positions, on.iter().map(|(_, l)| *l).collect::<Vec<_>>())
            } else {
                let positions = PositionLoad {
                    rate_hz: 100,
                    per_packet: crtp::localization::MAX_PACKED_POSITIONS,
                };
                let cfs = on
                    .iter()
                    .map(|(c, l)| CfLoad {
                        unicast_positions: c.firmware == FirmwareKind::Thesis,
                        ..*l
                    })
                    .collect();
                (positions, cfs)
            };
            (
                r.name.clone(),
                dongle,
                budget(dongle, &timing, positions, &cfs),
            )
        })
        .collect()
}

/// Radios whose modelled load does not fit in a frame, or whose positions are not all out
/// within it: what the daemon warns about at start.
pub fn overloaded(config: &Config, sim: SimDongle) -> Vec<(String, SimDongle, Budget)> {
    radio_budgets(config, sim)
        .into_iter()
        .filter(|(_, _, b)| !b.fits(1.0, FRAME))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    const STOCK: PositionLoad = PositionLoad {
        rate_hz: 100,
        per_packet: 4,
    };

    fn ring(n: usize, log_hz: f64) -> Vec<CfLoad> {
        vec![
            CfLoad {
                log_hz,
                computation_tx_hz: 100.0,
                computation_rx_hz: 200.0,
                unicast_positions: false,
            };
            n
        ]
    }

    fn log_only(n: usize) -> Vec<CfLoad> {
        vec![
            CfLoad {
                log_hz: 10.0,
                ..CfLoad::default()
            };
            n
        ]
    }

    fn fits(dongle: SimDongle, cfs: &[CfLoad]) -> bool {
        budget(dongle, &SimTiming::default(), STOCK, cfs).fits(1.0, latency_target(dongle))
    }

    // The saturation points of the scheduler bench (docs/BENCHMARKS.md, "radiod scheduler").

    #[test]
    fn a_4_cf_ring_fits_a_pa_and_an_8_cf_ring_does_not() {
        assert!(fits(SimDongle::Pa, &ring(4, 10.0)));
        assert!(!fits(SimDongle::Pa, &ring(8, 10.0)));
        let b = budget(SimDongle::Pa, &SimTiming::default(), STOCK, &ring(4, 10.0));
        // Measured: 4.00 ms control, 5.60 ms exchanges, 0.35 ms broadcast.
        assert_eq!(b.control, Duration::from_millis(4));
        assert_eq!(b.computation, Duration::from_micros(5600));
        assert_eq!(b.positions, Duration::from_micros(350));
    }

    #[test]
    fn a_4_cf_ring_fits_a_2_0_inline_and_an_8_cf_ring_does_not() {
        assert!(fits(SimDongle::Cr2Inline, &ring(4, 10.0)));
        assert!(!fits(SimDongle::Cr2Inline, &ring(8, 10.0)));
    }

    #[test]
    fn a_packed_12_cf_ring_on_a_2_0_inline_is_bound_by_what_the_cfs_send() {
        // Two compact states per exchange: 100 exchanges/s deliver 200 states, but each CF
        // sends 110 packets/s (states and 10 Hz log), one per ack. The bench measured 189 of
        // 200 states/s per CF.
        let packed: Vec<CfLoad> = ring(12, 10.0)
            .into_iter()
            .map(|l| CfLoad {
                computation_rx_hz: 100.0,
                ..l
            })
            .collect();
        let b = budget(SimDongle::Cr2Inline, &SimTiming::default(), STOCK, &packed);
        assert_eq!(b.positions, Duration::from_micros(1050));
        assert_eq!(b.computation, Duration::from_micros(9240));
        assert!(!fits(SimDongle::Cr2Inline, &packed));
        assert!(fits(SimDongle::Cr2Inline, &packed[..11]));
    }

    #[test]
    fn positions_and_10_hz_log_fit_48_on_a_2_0_inline_and_32_on_a_pa() {
        assert!(fits(SimDongle::Cr2Inline, &log_only(48)));
        // 13 packets end past 5 ms.
        assert!(!fits(SimDongle::Cr2Inline, &log_only(52)));
        assert!(fits(SimDongle::Pa, &log_only(32)));
        // Measured: 9.5 Hz of log each.
        assert!(!fits(SimDongle::Pa, &log_only(48)));
    }

    #[test]
    fn the_total_is_the_sum_of_its_parts_and_nothing_is_free() {
        for dongle in [
            SimDongle::Pa,
            SimDongle::PaNoBroadcast,
            SimDongle::Cr2Legacy,
            SimDongle::Cr2Inline,
        ] {
            let b = budget(dongle, &SimTiming::default(), STOCK, &ring(3, 50.0));
            assert_eq!(b.total(), b.control + b.positions + b.computation + b.log);
            assert!(b.positions > Duration::ZERO && b.computation > Duration::ZERO);
            let more = budget(dongle, &SimTiming::default(), STOCK, &ring(4, 50.0));
            assert!(more.total() > b.total(), "{dongle:?}");
        }
        assert_eq!(
            budget(SimDongle::Pa, &SimTiming::default(), STOCK, &[]),
            Budget::default()
        );
    }

    #[test]
    fn unicast_positions_cost_an_exchange_each_and_carry_the_log_down() {
        let unicast: Vec<CfLoad> = log_only(8)
            .into_iter()
            .map(|l| CfLoad {
                unicast_positions: true,
                ..l
            })
            .collect();
        let b = budget(SimDongle::Cr2Inline, &SimTiming::default(), STOCK, &unicast);
        assert_eq!(b.positions, Duration::from_micros(5600));
        // 10 Hz log rides on the 100 Hz position exchanges.
        assert_eq!(b.log, Duration::ZERO);
        assert_eq!(b.positions_end, Duration::from_micros(6300));
        // Unicast, the last of 15 positions leaves 11.2 ms after its frame; broadcast, all
        // are out within 2.45 ms.
        let many: Vec<CfLoad> = (0..15).map(|_| unicast[0]).collect();
        assert!(!fits(SimDongle::Cr2Inline, &many));
        assert!(fits(SimDongle::Cr2Inline, &log_only(15)));
    }

    #[test]
    fn four_ring_agents_with_50_hz_log_overload_a_pa_but_not_a_2_0_inline() {
        // Config::sim's fixed layout: four localization agents per radio.
        let c = Config::sim(8);
        let over: Vec<String> = overloaded(&c, SimDongle::Pa)
            .into_iter()
            .map(|(name, _, _)| name)
            .collect();
        assert_eq!(over, ["sim0", "sim1"]);
        assert!(overloaded(&c, SimDongle::Cr2Inline).is_empty());
        // A real PA with eight thesis vehicles: unicast positions alone take 8 × 1.7 ms.
        let mut lab = Config::sim(8);
        lab.radios.truncate(1);
        lab.radios[0].kind = RadioKind::Pa;
        for cf in &mut lab.crazyflies {
            cf.radio = Some("sim0".to_owned());
        }
        let (_, dongle, b) = &radio_budgets(&lab, SimDongle::Cr2Inline)[0];
        assert_eq!(*dongle, SimDongle::Pa);
        assert_eq!(b.positions, Duration::from_micros(5600));
        assert_eq!(overloaded(&lab, SimDongle::Cr2Inline).len(), 1);
    }

    #[test]
    fn a_pa_without_broadcast_pays_an_exchange_and_an_address_per_position() {
        let b = budget(
            SimDongle::PaNoBroadcast,
            &SimTiming::default(),
            STOCK,
            &log_only(4),
        );
        assert_eq!(b.positions, Duration::from_micros(2800));
        assert!(b.control >= Duration::from_millis(4));
    }
}
