//! A simulated Crazyradio: implements [`Radio`] in process, in tokio's (possibly virtual) time.
//!
//! Every operation is charged its cost from a [`SimTiming`] model with `tokio::time::sleep`, so a
//! test under `#[tokio::test(start_paused = true)]`, or the scheduler bench, runs in virtual time:
//! deterministic and much faster than real time. The defaults come from published measurements
//! of the Crazyradio PA and 2.0: about 0.7 ms per bulk OUT+IN exchange, about 0.35 ms per
//! no-ack broadcast, and about 1 ms (PA) or 2.5 ms (2.0 without inline mode) per settings control
//! transfer. A 2.0 in inline mode carries the settings in every frame and spends no control
//! transfer at all. Which settings changes cost a control transfer is decided by
//! `crtp::usb::RadioSettings::diff`, the same rule the real driver's cache follows.
//!
//! Behind the dongle sits an [`Air`]: whatever answers on the air. `sim_fleet::FleetAir`
//! (feature `sim`) is the simulated fleet with physics and the C core, `radio::udp::UdpAir`
//! is `cfsim` over UDP, and `radio::fake_air::FakeFleetAir` (feature `test-util`) is a fleet
//! of fake Crazyflies for the scheduler's tests and bench.
//!
//! # Invariants
//! - No OS randomness and no wall clock: loss comes from a seeded [`SplitMix64`] (the
//!   workspace's `seedrng`), time from tokio's clock measured from the radio's creation. The same seed and the same sequence of calls give
//!   the same run.
//! - Loss is modelled per exchange, after the dongle's automatic retries: `packet_loss` means
//!   the Crazyflie never saw the packet, `ack_loss` that it saw it (and consumed an ack payload)
//!   but the dongle got no ack back. Broadcasts are lost per receiver, with `packet_loss`.
//! - Nothing here panics on any input; bad packets are refused with the same errors as the real
//!   driver's.

use std::collections::BTreeMap;
use std::sync::{Arc, Mutex, PoisonError};
use std::time::Duration;

use crtp::safelink::Frame;
use crtp::uri::{Address, DataRate, RadioChannel};
use crtp::usb::{AckResponse, AckStatus, FirmwareVersion, InlineMode, RadioSettings, UsbError};

use seedrng::SplitMix64;

use super::{
    to_frame, AckReply, BroadcastTarget, Radio, RadioConfig, RadioError, RadioInfo, RadioStats,
    ScanHit, ScanRequest, Target,
};

/// Which dongle to imitate: decides the settings-change cost and what the firmware can do.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum SimDongle {
    /// Crazyradio PA with broadcast (the 99.55 build Crazyswarm flashes).
    #[default]
    Pa,
    /// Crazyradio PA release firmware 0.54: no broadcast.
    PaNoBroadcast,
    /// Crazyradio 2.0 in legacy (non-inline) mode.
    Cr2Legacy,
    /// Crazyradio 2.0 in inline mode: settings travel in every frame, no control transfers.
    Cr2Inline,
}

impl SimDongle {
    fn version(self) -> FirmwareVersion {
        FirmwareVersion::from_bcd_device(match self {
            SimDongle::Pa => 0x9955,
            SimDongle::PaNoBroadcast => 0x0054,
            SimDongle::Cr2Legacy | SimDongle::Cr2Inline => 0x0504,
        })
    }

    /// The highest channel the dongle transmits on (100 on a Crazyradio 2.0, 125 on a PA).
    pub fn max_tx_channel(self) -> u8 {
        self.version().capabilities().max_tx_channel
    }

    fn inline_mode(self) -> InlineMode {
        if self == SimDongle::Cr2Inline {
            InlineMode::On
        } else {
            InlineMode::Off
        }
    }
}

/// What each operation costs in (virtual) time. All configurable; the defaults are the
/// published figures.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SimTiming {
    /// One bulk OUT + IN exchange that got an ack.
    pub exchange: Duration,
    /// Extra for an exchange that was not acked: the dongle waits ARD and retries ARC times.
    pub exchange_lost_extra: Duration,
    /// One no-ack packet.
    pub broadcast: Duration,
    /// Two no-ack packets in one USB transfer (legacy mode; inline mode pays two broadcasts).
    pub broadcast_pair: Duration,
    /// One settings control transfer on a PA.
    pub control_transfer_pa: Duration,
    /// One settings control transfer on a 2.0 outside inline mode.
    pub control_transfer_cr2: Duration,
}

impl Default for SimTiming {
    fn default() -> Self {
        SimTiming {
            exchange: Duration::from_micros(700),
            exchange_lost_extra: Duration::from_micros(800),
            broadcast: Duration::from_micros(350),
            broadcast_pair: Duration::from_micros(450),
            control_transfer_pa: Duration::from_micros(1000),
            control_transfer_cr2: Duration::from_micros(2500),
        }
    }
}

/// The simulated radio's loss on the link to one Crazyflie, as probabilities 0–1 per exchange
/// (netemu's `LinkModel` is the computation network's link, a different thing).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct RadioLoss {
    pub packet_loss: f64,
    pub ack_loss: f64,
}

/// How a [`SimRadio`] behaves.
#[derive(Debug, Clone, PartialEq)]
pub struct SimRadioConfig {
    pub dongle: SimDongle,
    pub timing: SimTiming,
    pub seed: u64,
    /// For every address without its own entry in `links`.
    pub default_link: RadioLoss,
    pub links: BTreeMap<Address, RadioLoss>,
}

impl Default for SimRadioConfig {
    fn default() -> Self {
        SimRadioConfig {
            dongle: SimDongle::default(),
            timing: SimTiming::default(),
            seed: 1,
            default_link: RadioLoss::default(),
            links: BTreeMap::new(),
        }
    }
}

/// Whatever answers on the air. Times are since the radio's creation.
pub trait Air: Send {
    /// A unicast packet reached `address` on `channel`/`rate`. Return the ack payload (possibly
    /// empty) if a Crazyflie is there, `None` if nobody acks.
    fn uplink(
        &mut self,
        now: Duration,
        address: Address,
        channel: RadioChannel,
        rate: DataRate,
        bytes: &[u8],
    ) -> Option<Frame>;

    /// A no-ack packet to the broadcast address. `reaches(address)` says, per receiver, whether
    /// the packet survived the air (the radio's loss model).
    fn broadcast(
        &mut self,
        now: Duration,
        channel: RadioChannel,
        rate: DataRate,
        bytes: &[u8],
        reaches: &mut dyn FnMut(Address) -> bool,
    );

    /// Resolves when the air can answer without blocking the thread for long: a simulated
    /// world's lock is free (`sim_fleet::world::released`). The radio awaits it before each
    /// call into the air. Airs that never wait keep the default, which is ready at once.
    fn ready(&self) -> AirReady<'_> {
        Box::pin(std::future::ready(()))
    }

    /// An injected USB fault (a simulated air's `sim::fault`): while it returns an error,
    /// every transfer of the radio fails with it. Airs without faults keep the default.
    fn usb_fault(&mut self) -> Option<RadioError> {
        None
    }
}

/// What [`Air::ready`] returns.
pub type AirReady<'a> = std::pin::Pin<Box<dyn std::future::Future<Output = ()> + Send + 'a>>;

/// Share one air between the radio and the test that inspects it.
impl<T: Air> Air for Arc<Mutex<T>> {
    fn uplink(
        &mut self,
        now: Duration,
        address: Address,
        channel: RadioChannel,
        rate: DataRate,
        bytes: &[u8],
    ) -> Option<Frame> {
        self.lock()
            .unwrap_or_else(PoisonError::into_inner)
            .uplink(now, address, channel, rate, bytes)
    }

    fn broadcast(
        &mut self,
        now: Duration,
        channel: RadioChannel,
        rate: DataRate,
        bytes: &[u8],
        reaches: &mut dyn FnMut(Address) -> bool,
    ) {
        self.lock()
            .unwrap_or_else(PoisonError::into_inner)
            .broadcast(now, channel, rate, bytes, reaches)
    }

    fn usb_fault(&mut self) -> Option<RadioError> {
        self.lock()
            .unwrap_or_else(PoisonError::into_inner)
            .usb_fault()
    }
}

/// The simulated dongle. See the module docs.
pub struct SimRadio {
    config: SimRadioConfig,
    info: RadioInfo,
    radio: RadioConfig,
    air: Box<dyn Air>,
    rng: SplitMix64,
    /// What the dongle's registers hold (legacy mode), for the control-transfer count.
    settings: RadioSettings,
    stats: RadioStats,
    epoch: tokio::time::Instant,
    /// The radio's own clock since `epoch`, exact to the nanosecond. tokio's timer has a
    /// 1 ms granularity, so the radio sleeps only whole milliseconds and carries the remainder:
    /// tokio's clock trails this one by less than 1 ms, and no air time is lost to rounding.
    clock: Duration,
    /// How late tokio's timer woke the last sleep (at most [`TIMER_OVERSHOOT`]): the radio
    /// may run that far behind tokio's clock and catch up, instead of losing the lateness as
    /// idle air. Always zero in virtual time, where timers are exact.
    late: Duration,
}

/// How late a real-time tokio timer may wake before the radio counts the gap as idle air.
/// In virtual time timers are exact and this never applies.
pub const TIMER_OVERSHOOT: Duration = Duration::from_millis(3);

impl core::fmt::Debug for SimRadio {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("SimRadio")
            .field("config", &self.config)
            .field("stats", &self.stats)
            .finish_non_exhaustive()
    }
}

impl SimRadio {
    pub fn new(config: SimRadioConfig, air: Box<dyn Air>) -> SimRadio {
        let version = config.dongle.version();
        SimRadio {
            info: RadioInfo {
                version,
                serial: Some("SIM".to_owned()),
                inline_mode: config.dongle.inline_mode(),
                capabilities: version.capabilities(),
                outdated: false,
            },
            rng: SplitMix64::new(config.seed),
            config,
            radio: RadioConfig::default(),
            air,
            settings: RadioSettings::default(),
            stats: RadioStats::default(),
            epoch: tokio::time::Instant::now(),
            clock: Duration::ZERO,
            late: Duration::ZERO,
        }
    }

    fn tokio_elapsed(&self) -> Duration {
        tokio::time::Instant::now().saturating_duration_since(self.epoch)
    }

    /// Spend `cost` of air or USB time: advance the exact clock, and sleep the whole
    /// milliseconds by which it now leads tokio's.
    ///
    /// A real-time timer wakes up to a millisecond or two late; that lateness (measured when
    /// the sleep returns, capped at [`TIMER_OVERSHOOT`]) is made up by the next operations,
    /// which go out without sleeping until the radio's clock leads again, so the air rate
    /// matches the model on average instead of running at about half of it.
    async fn charge(&mut self, cost: Duration) {
        let t = self.tokio_elapsed();
        self.clock = self.clock.max(t.saturating_sub(self.late)) + cost;
        let ahead = self.clock.saturating_sub(t);
        let whole = Duration::from_millis(u64::try_from(ahead.as_millis()).unwrap_or(u64::MAX));
        if !whole.is_zero() {
            tokio::time::sleep(whole).await;
            let woke = self.tokio_elapsed();
            self.late = woke.saturating_sub(t + whole).min(TIMER_OVERSHOOT);
        }
    }

    /// Time since this radio was created, on the radio's exact clock (the air's clock).
    pub fn now(&self) -> Duration {
        self.clock.max(self.tokio_elapsed())
    }

    fn link(&self, address: Address) -> RadioLoss {
        self.config
            .links
            .get(&address)
            .copied()
            .unwrap_or(self.config.default_link)
    }

    fn control_cost(&self) -> Duration {
        match self.config.dongle {
            SimDongle::Pa | SimDongle::PaNoBroadcast => self.config.timing.control_transfer_pa,
            SimDongle::Cr2Legacy => self.config.timing.control_transfer_cr2,
            SimDongle::Cr2Inline => Duration::ZERO,
        }
    }

    /// Move the modelled registers to `new`, charging one control transfer per changed field
    /// (none in inline mode, where settings ride in each frame).
    async fn apply(&mut self, new: RadioSettings) {
        if self.config.dongle == SimDongle::Cr2Inline {
            self.settings = new;
            return;
        }
        let n = self.settings.diff(&new).len();
        self.settings = new;
        if n > 0 {
            self.stats.control_transfers += n as u64;
            self.charge(self.control_cost() * n as u32).await;
        }
    }

    /// Fails the transfer if the air has an injected USB fault, after charging what a failed
    /// transfer costs (a timeout waits out the retries; the others fail at once).
    async fn check_usb(&mut self) -> Result<(), RadioError> {
        self.air.ready().await;
        let Some(e) = self.air.usb_fault() else {
            return Ok(());
        };
        if matches!(e, RadioError::Timeout) {
            self.stats.timeouts += 1;
        }
        let cost = match e {
            RadioError::Timeout => {
                self.config.timing.exchange + self.config.timing.exchange_lost_extra
            }
            _ => self.config.timing.exchange,
        };
        self.charge(cost).await;
        Err(e)
    }

    fn deliver_broadcast(&mut self, at: Duration, target: BroadcastTarget, frame: &[u8]) {
        let rng = &mut self.rng;
        let links = &self.config.links;
        let default = self.config.default_link;
        let mut reaches = |a: Address| {
            let l = links.get(&a).copied().unwrap_or(default);
            !rng.chance(l.packet_loss)
        };
        self.air
            .broadcast(at, target.channel, target.rate, frame, &mut reaches);
        self.stats.broadcast_packets += 1;
    }
}

/// The operations live here, not in inherent methods the impl forwards to: use them through
/// [`Radio`].
impl Radio for SimRadio {
    async fn exchange(&mut self, target: Target, packet: &[u8]) -> Result<AckReply, RadioError> {
        let frame = to_frame(packet, "radio packet")?;
        self.check_usb().await?;
        self.info.check_air(target.channel, target.rate)?;
        self.apply(
            self.radio
                .settings(target.channel, target.rate, target.address, true),
        )
        .await;
        let link = self.link(target.address);
        let lost = self.rng.chance(link.packet_loss);
        let ack_lost = self.rng.chance(link.ack_loss);
        let mut cost = self.config.timing.exchange;
        let mut payload = None;
        if !lost {
            self.air.ready().await;
            let now = self.now() + cost;
            payload = self
                .air
                .uplink(now, target.address, target.channel, target.rate, &frame);
        }
        let reply = match payload {
            Some(p) if !ack_lost => AckResponse {
                status: AckStatus {
                    acked: true,
                    power_detector: true,
                    retries: 0,
                },
                payload: p,
            },
            _ => {
                cost += self.config.timing.exchange_lost_extra;
                AckResponse {
                    status: AckStatus {
                        acked: false,
                        power_detector: false,
                        retries: self.radio.arc.get(),
                    },
                    payload: Frame::new(),
                }
            }
        };
        self.stats.bulk_out += 1;
        self.stats.bulk_in += 1;
        self.stats.exchanges += 1;
        if reply.status.acked {
            self.stats.acked += 1;
        } else {
            self.stats.not_acked += 1;
        }
        self.stats.retries += u64::from(reply.status.retries);
        self.charge(cost).await;
        Ok(AckReply {
            ack: reply,
            rssi_dbm: None,
        })
    }

    async fn broadcast(
        &mut self,
        target: BroadcastTarget,
        packet: &[u8],
    ) -> Result<(), RadioError> {
        self.info.check_broadcast(target)?;
        let frame = to_frame(packet, "broadcast packet")?;
        self.check_usb().await?;
        self.apply(
            self.radio
                .settings(target.channel, target.rate, Address::BROADCAST, false),
        )
        .await;
        let cost = self.config.timing.broadcast;
        self.air.ready().await;
        let at = self.now() + cost;
        self.deliver_broadcast(at, target, &frame);
        self.stats.bulk_out += 1;
        self.charge(cost).await;
        Ok(())
    }

    async fn broadcast_pair(
        &mut self,
        target: BroadcastTarget,
        a: &[u8],
        b: &[u8],
    ) -> Result<(), RadioError> {
        self.info.check_broadcast(target)?;
        // The same contract as the real driver: two equal halves of 17-32 bytes each.
        crtp::usb::frame_broadcast_pair(a, b).map_err(RadioError::Framing)?;
        let (fa, fb) = (
            to_frame(a, "broadcast packet")?,
            to_frame(b, "broadcast packet")?,
        );
        self.check_usb().await?;
        self.apply(
            self.radio
                .settings(target.channel, target.rate, Address::BROADCAST, false),
        )
        .await;
        let t = self.config.timing;
        let (cost, transfers) = if self.config.dongle == SimDongle::Cr2Inline {
            (t.broadcast * 2, 2)
        } else {
            (t.broadcast_pair, 1)
        };
        self.air.ready().await;
        let at = self.now() + cost;
        self.deliver_broadcast(at, target, &fa);
        self.deliver_broadcast(at, target, &fb);
        self.stats.bulk_out += transfers;
        self.charge(cost).await;
        Ok(())
    }

    async fn configure(&mut self, config: RadioConfig) -> Result<(), RadioError> {
        self.radio = config;
        let new = RadioSettings {
            power: config.power,
            arc: config.arc,
            ard: config.ard,
            ..self.settings
        };
        self.apply(new).await;
        Ok(())
    }

    async fn scan(&mut self, request: ScanRequest) -> Result<Vec<ScanHit>, RadioError> {
        if request.first > request.last {
            return Err(RadioError::Framing(UsbError::Invalid {
                what: "scan range (first after last)",
                value: u32::from(request.first.get()),
            }));
        }
        let mut hits = Vec::new();
        for &rate in &request.rates {
            for ch in request.first.get()..=request.last.get() {
                let Some(channel) = RadioChannel::new(ch) else {
                    continue;
                };
                if self.info.check_air(channel, rate).is_err() {
                    continue;
                }
                let target = Target {
                    channel,
                    rate,
                    address: request.address,
                };
                if self.exchange(target, &crtp::usb::SCAN_PROBE).await?.acked() {
                    hits.push(ScanHit {
                        channel,
                        rate,
                        address: request.address,
                    });
                }
            }
        }
        Ok(hits)
    }

    async fn stats(&mut self) -> Result<RadioStats, RadioError> {
        Ok(self.stats)
    }

    fn info(&self) -> &RadioInfo {
        &self.info
    }

    /// The same simulated dongle, plugged back: refused with `Disconnected` while the air
    /// still has a USB fault, else its registers are the power-on defaults again, its counters
    /// start from zero, and the power, ARC and ARD of the last `configure` are applied (the
    /// control transfers that costs, as on a real dongle).
    async fn reopen(&mut self) -> Result<(), RadioError> {
        self.air.ready().await;
        if self.air.usb_fault().is_some() {
            return Err(RadioError::Disconnected);
        }
        self.settings = RadioSettings::default();
        self.stats = RadioStats::default();
        let configured = RadioSettings {
            power: self.radio.power,
            arc: self.radio.arc,
            ard: self.radio.ard,
            ..self.settings
        };
        self.apply(configured).await;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::radio::fake_air::{FakeCf, FakeFleetAir};

    fn target(ch: u8, low: u8) -> Target {
        Target {
            channel: RadioChannel::new(ch).unwrap(),
            rate: DataRate::Rate2M,
            address: Address::new(0xE7E7E7E700 | u64::from(low)).unwrap(),
        }
    }

    fn fleet(targets: &[Target]) -> Arc<Mutex<FakeFleetAir>> {
        let mut air = FakeFleetAir::new();
        for t in targets {
            air.add(FakeCf::new(t.address, t.channel, t.rate));
        }
        air.shared()
    }

    #[tokio::test(start_paused = true)]
    async fn exchange_costs_and_control_transfers() {
        let a = target(80, 1);
        let b = target(80, 2);
        let air = fleet(&[a, b]);
        let t0 = tokio::time::Instant::now();
        let mut r = SimRadio::new(SimRadioConfig::default(), Box::new(air.clone()));
        let reply = r.exchange(a, &[0xFF]).await.unwrap();
        assert!(reply.acked());
        // Channel and address changed from the init state: 2 transfers at 1 ms, then 0.7 ms.
        assert_eq!(r.now(), Duration::from_micros(2700));
        r.exchange(a, &[0xFF]).await.unwrap();
        assert_eq!(r.now(), Duration::from_micros(3400));
        // tokio's clock trails by less than a millisecond.
        let lag = r.now() - tokio::time::Instant::now().duration_since(t0);
        assert!(lag < Duration::from_millis(1), "{lag:?}");
        r.exchange(b, &[0xFF]).await.unwrap();
        let s = r.stats().await.unwrap();
        assert_eq!(s.control_transfers, 3);
        assert_eq!(s.exchanges, 3);
    }

    #[tokio::test(start_paused = true)]
    async fn inline_mode_has_no_control_transfers_and_legacy_2_0_is_slower() {
        let a = target(80, 1);
        let b = target(81, 2);
        for (dongle, want) in [
            (SimDongle::Cr2Inline, Duration::from_micros(1400)),
            (SimDongle::Cr2Legacy, Duration::from_micros(1400 + 2500 * 4)),
        ] {
            let air = fleet(&[a, b]);
            let cfg = SimRadioConfig {
                dongle,
                ..SimRadioConfig::default()
            };
            let mut r = SimRadio::new(cfg, Box::new(air));
            r.exchange(a, &[0xFF]).await.unwrap();
            r.exchange(b, &[0xFF]).await.unwrap();
            assert_eq!(r.now(), want, "{dongle:?}");
        }
    }

    #[tokio::test(start_paused = true)]
    async fn loss_is_seeded_and_reproducible() {
        let a = target(80, 1);
        let run = |seed| async move {
            let air = fleet(&[a]);
            let cfg = SimRadioConfig {
                seed,
                default_link: RadioLoss {
                    packet_loss: 0.3,
                    ack_loss: 0.1,
                },
                ..SimRadioConfig::default()
            };
            let mut r = SimRadio::new(cfg, Box::new(air));
            let mut v = Vec::new();
            for _ in 0..200 {
                v.push(r.exchange(a, &[0xFF]).await.unwrap().acked());
            }
            v
        };
        let x = run(7).await;
        assert_eq!(x, run(7).await);
        let acked = x.iter().filter(|&&b| b).count();
        // 0.7 * 0.9 = 63 % expected.
        assert!((100..160).contains(&acked), "{acked}");
    }

    #[tokio::test(start_paused = true)]
    async fn broadcast_reaches_every_cf_on_the_channel_and_needs_the_capability() {
        let a = target(80, 1);
        let b = target(80, 2);
        let c = target(81, 3);
        let air = fleet(&[a, b, c]);
        let mut r = SimRadio::new(SimRadioConfig::default(), Box::new(air.clone()));
        let bt = BroadcastTarget {
            channel: a.channel,
            rate: a.rate,
        };
        // Packed positions for ids 1 and 2.
        let pkt = [0x6E, 1, 10, 0, 20, 0, 30, 0, 2, 11, 0, 21, 0, 31, 0];
        r.broadcast(bt, &pkt).await.unwrap();
        {
            let air_g = air.lock().unwrap();
            assert_eq!(air_g.cf(a.address).unwrap().positions.len(), 1);
            assert_eq!(air_g.cf(b.address).unwrap().positions.len(), 1);
            assert!(air_g.cf(c.address).unwrap().positions.is_empty());
        }
        let mut r = SimRadio::new(
            SimRadioConfig {
                dongle: SimDongle::PaNoBroadcast,
                ..SimRadioConfig::default()
            },
            Box::new(air),
        );
        assert!(matches!(
            r.broadcast(bt, &pkt).await,
            Err(RadioError::Unsupported { .. })
        ));
    }
}
