//! The blocking Crazyradio driver: one dongle behind a [`UsbDevice`], spoken to with the
//! framing of `crtp::usb`.
//!
//! The dongle is a register file (channel, rate, address, ack, power, ARC, ARD) plus a bulk
//! pipe. Links that share a dongle need different registers for each packet, and a control
//! transfer costs about a millisecond, as much as the exchange itself. So the driver remembers
//! what the dongle has ([`Crazyradio::cached_settings`]) and sends only the difference
//! (`RadioSettings::diff`): two Crazyflies on one channel cost one address transfer per switch;
//! the same Crazyflie twice costs none. A Crazyradio 2.0 ≥ 5.0 in inline mode carries channel,
//! rate, address and ack in every bulk frame, so switching costs nothing at all.
//!
//! When the cache may be wrong (a control transfer failed part way, a firmware scan left the
//! radio on some channel), it is dropped and the next packet re-sends every setting.

use std::time::Duration;

use arrayvec::ArrayVec;

use crtp::uri::{Address, DataRate, RadioChannel};
use crtp::usb::{
    self, decode_inline_response, encode_inline, frame_broadcast, frame_broadcast_pair,
    host_init_sequence, parse_in_transfer, parse_scan_channels, AckResponse, AckStatus, AutoRetry,
    Capabilities, ControlTransfer, InlineMode, InlineSettings, RadioMode, RadioSettings,
    ScanChannels, UsbError, VendorRequest, VersionCheck, EP_IN, EP_OUT, MAX_TRANSFER, SCAN_PROBE,
    USB_INTERFACE,
};

use super::{
    to_frame, AckReply, BroadcastTarget, RadioConfig, RadioError, RadioInfo, RadioStats, ScanHit,
    ScanMethod, ScanRequest, Target, UsbDevice,
};

/// Per-transfer timeouts. A transfer that exceeds one fails with [`RadioError::Timeout`]; the
/// dongle stays usable.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct UsbTimeouts {
    pub control: Duration,
    pub bulk_out: Duration,
    /// Long enough for the full ARC × ARD retry budget (15 × 4 ms at worst).
    pub bulk_in: Duration,
    /// Per read while emptying EP 0x81 at open: anything there is stale.
    pub drain: Duration,
}

impl Default for UsbTimeouts {
    fn default() -> Self {
        UsbTimeouts {
            control: Duration::from_millis(100),
            bulk_out: Duration::from_millis(100),
            bulk_in: Duration::from_millis(100),
            drain: Duration::from_millis(10),
        }
    }
}

/// How to open a dongle.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct OpenConfig {
    /// USB reset before anything else. cflib does this on Linux, where a dongle left in a bad
    /// state by a crashed process otherwise needs a replug.
    pub usb_reset: bool,
    /// The inline mode to try on a Crazyradio 2.0 ≥ 5.0 (`Off` keeps the legacy protocol).
    /// With RSSI is tried first and falls back to plain inline mode if refused.
    pub inline_mode: InlineMode,
    pub radio: RadioConfig,
    pub timeouts: UsbTimeouts,
}

impl Default for OpenConfig {
    fn default() -> Self {
        OpenConfig {
            usb_reset: cfg!(target_os = "linux"),
            inline_mode: InlineMode::OnWithRssi,
            radio: RadioConfig::default(),
            timeouts: UsbTimeouts::default(),
        }
    }
}

/// What an open of a dongle with an unknown firmware line reports as not supported
/// (`crtp::usb::FirmwareVersion::check`; keep the versions equal to its message).
const UNKNOWN_FIRMWARE: &str = "speaking to an unknown firmware line (radiod knows Crazyradio \
    PA firmware 0.3 to 0.99 and its 99.55 build, and Crazyradio 2.0 firmware 1.0 to 5.x with \
    the legacy USB protocol; see docs/radio.md)";

/// A transfer's data, on the stack: no allocation per packet.
type Buf = ArrayVec<u8, MAX_TRANSFER>;

/// Stale IN transfers read at most while draining: a bound, not an expected count.
const MAX_DRAIN_READS: usize = 16;

/// One open Crazyradio. Blocking: every method returns within a few transfer timeouts.
#[derive(Debug)]
pub struct Crazyradio<D> {
    dev: D,
    info: RadioInfo,
    config: RadioConfig,
    /// What the dongle's registers hold, when known.
    dongle: Option<RadioSettings>,
    stats: RadioStats,
    timeouts: UsbTimeouts,
    /// For error messages.
    name: String,
}

impl<D: UsbDevice> Crazyradio<D> {
    /// Check the firmware version, optionally reset, claim the interface, drain EP 0x81, send
    /// the host init sequence, force normal radio mode and try inline mode on a 2.0, then apply
    /// `config.radio`.
    ///
    /// Firmware that is too old or of an unknown line (`crtp::usb::FirmwareVersion::check`,
    /// the table in `docs/radio.md`) is refused from the descriptor, before any transfer. A
    /// dongle that does not answer fails with the first transfer that times out.
    pub fn open(mut dev: D, config: OpenConfig) -> Result<Crazyradio<D>, RadioError> {
        let unnamed = "(opening)";
        // The descriptor is cached by the OS: reading it costs no transfer, so an unusable
        // dongle is turned away before anything is sent to it.
        let bcd = dev
            .bcd_device()
            .map_err(|e| RadioError::from_usb(e, unnamed))?;
        let version = usb::FirmwareVersion::from_bcd_device(bcd);
        let outdated = match version.check() {
            Ok(VersionCheck::Supported) => false,
            Ok(VersionCheck::Outdated) => true,
            Err(UsbError::UnknownFirmware(_)) => {
                return Err(RadioError::Unsupported {
                    what: UNKNOWN_FIRMWARE,
                    version,
                })
            }
            Err(_) => return Err(RadioError::UnsupportedFirmware(version)),
        };
        if config.usb_reset {
            dev.reset().map_err(|e| RadioError::from_usb(e, unnamed))?;
        }
        dev.claim_interface(USB_INTERFACE)
            .map_err(|e| RadioError::from_usb(e, unnamed))?;
        let serial = dev.serial_number().ok().flatten();
        let name = match &serial {
            Some(s) => format!("serial {s}"),
            None => "(no serial)".to_owned(),
        };
        let mut radio = Crazyradio {
            dev,
            info: RadioInfo {
                version,
                serial,
                inline_mode: InlineMode::Off,
                capabilities: version.capabilities(),
                outdated,
            },
            config: RadioConfig::default(),
            dongle: None,
            stats: RadioStats::default(),
            timeouts: config.timeouts,
            name,
        };
        radio.drain_in()?;
        for t in host_init_sequence() {
            radio.control(&t)?;
        }
        radio.dongle = Some(RadioSettings::default());
        if radio.info.capabilities.radio_mode {
            // A sniffer-mode 2.0 would not answer as a PTX; a refusal means the firmware has
            // no such mode to be stuck in.
            radio.control_optional(VendorRequest::SetRadioMode(RadioMode::Normal))?;
        }
        if radio.info.capabilities.inline_mode && config.inline_mode != InlineMode::Off {
            let tries: &[InlineMode] = match config.inline_mode {
                InlineMode::OnWithRssi => &[InlineMode::OnWithRssi, InlineMode::On],
                _ => &[InlineMode::On],
            };
            for &mode in tries {
                if radio.control_optional(VendorRequest::SetInlineMode(mode))? {
                    radio.info.inline_mode = mode;
                    break;
                }
            }
        }
        radio.configure(config.radio)?;
        Ok(radio)
    }

    pub fn info(&self) -> &RadioInfo {
        &self.info
    }

    pub fn capabilities(&self) -> Capabilities {
        self.info.capabilities
    }

    pub fn stats(&self) -> RadioStats {
        self.stats
    }

    /// The settings cache: what the dongle's registers hold, if known. In inline mode the
    /// per-frame fields are whatever EP0 last set, not what the last frame used.
    pub fn cached_settings(&self) -> Option<RadioSettings> {
        self.dongle
    }

    pub fn into_device(self) -> D {
        self.dev
    }

    /// Change power, ARC and ARD. Sent now (only what differs) if the dongle's state is known,
    /// else with the next packet.
    pub fn configure(&mut self, config: RadioConfig) -> Result<(), RadioError> {
        self.config = config;
        match self.dongle {
            Some(have) => self.apply(RadioSettings {
                power: config.power,
                arc: config.arc,
                ard: config.ard,
                ..have
            }),
            None => Ok(()),
        }
    }

    /// Send `packet` (1–32 bytes) to `target`, acks on, and return the ack.
    pub fn exchange(&mut self, target: Target, packet: &[u8]) -> Result<AckReply, RadioError> {
        let settings = self
            .config
            .settings(target.channel, target.rate, target.address, true);
        self.exchange_with(settings, packet)
    }

    /// One no-ack packet to the broadcast address. In legacy mode nothing comes back and
    /// nothing is read; ack is switched back on by the settings cache before the next unicast,
    /// not here, so a run of broadcasts costs no ack toggling.
    pub fn broadcast(&mut self, target: BroadcastTarget, packet: &[u8]) -> Result<(), RadioError> {
        self.info.check_broadcast(target)?;
        let frame = frame_broadcast(packet).map_err(RadioError::Framing)?;
        let settings = self
            .config
            .settings(target.channel, target.rate, Address::BROADCAST, false);
        self.send_no_ack(settings, &frame, 1)
    }

    /// Two equal-length no-ack packets (17–32 bytes each). Legacy mode: one bulk transfer,
    /// which the dongle splits in halves. Inline mode has no split (an inline frame carries at
    /// most 32 bytes), so two frames go out.
    pub fn broadcast_pair(
        &mut self,
        target: BroadcastTarget,
        a: &[u8],
        b: &[u8],
    ) -> Result<(), RadioError> {
        self.info.check_broadcast(target)?;
        // Same contract in both modes, so a caller's pairing does not depend on the dongle.
        let pair = frame_broadcast_pair(a, b).map_err(RadioError::Framing)?;
        let settings = self
            .config
            .settings(target.channel, target.rate, Address::BROADCAST, false);
        if self.info.inline_mode == InlineMode::Off {
            self.send_no_ack(settings, &pair, 2)
        } else {
            self.send_no_ack(settings, a, 1)?;
            self.send_no_ack(settings, b, 1)
        }
    }

    /// Look for Crazyflies answering `request.address`.
    pub fn scan(&mut self, request: &ScanRequest) -> Result<Vec<ScanHit>, RadioError> {
        if request.first > request.last {
            return Err(RadioError::Framing(UsbError::Invalid {
                what: "scan range (first after last)",
                value: u32::from(request.first.get()),
            }));
        }
        match request.method {
            ScanMethod::Host => self.scan_host(request),
            ScanMethod::Firmware => self.scan_firmware(request),
        }
    }

    /// cflib's scan: ARC 1, `FF` on every channel, keep the ones that ack.
    fn scan_host(&mut self, request: &ScanRequest) -> Result<Vec<ScanHit>, RadioError> {
        let mut hits = Vec::new();
        for &rate in &request.rates {
            for ch in self.scan_channels(request, rate) {
                let mut settings = self.config.settings(ch, rate, request.address, true);
                settings.arc = AutoRetry::SCAN;
                if self.exchange_with(settings, &SCAN_PROBE)?.acked() {
                    hits.push(ScanHit {
                        channel: ch,
                        rate,
                        address: request.address,
                    });
                }
            }
        }
        Ok(hits)
    }

    /// Channels of `request` this dongle can transmit on at `rate`.
    fn scan_channels(&self, request: &ScanRequest, rate: DataRate) -> Vec<RadioChannel> {
        if rate == DataRate::Rate250K && !self.info.capabilities.rate_250k {
            return Vec::new();
        }
        let last = request
            .last
            .get()
            .min(self.info.capabilities.max_tx_channel);
        (request.first.get()..=last)
            .filter_map(RadioChannel::new)
            .collect()
    }

    fn scan_firmware(&mut self, request: &ScanRequest) -> Result<Vec<ScanHit>, RadioError> {
        if !self.info.capabilities.firmware_scan {
            return Err(RadioError::Unsupported {
                what: "firmware channel scan",
                version: self.info.version,
            });
        }
        // The scan request drives the radio through EP0 registers, which inline mode does not
        // use (and setting them turns it off): leave inline mode for the scan, and come back.
        let inline = self.info.inline_mode;
        if inline != InlineMode::Off {
            self.control_request(VendorRequest::SetInlineMode(InlineMode::Off))?;
            self.info.inline_mode = InlineMode::Off;
        }
        let result = self.scan_firmware_legacy(request);
        // The firmware leaves the radio on whichever channel it scanned last.
        self.dongle = None;
        if inline != InlineMode::Off {
            self.control_request(VendorRequest::SetInlineMode(inline))?;
            self.info.inline_mode = inline;
        }
        result
    }

    fn scan_firmware_legacy(&mut self, request: &ScanRequest) -> Result<Vec<ScanHit>, RadioError> {
        let mut hits = Vec::new();
        for &rate in &request.rates {
            let channels = self.scan_channels(request, rate);
            let (Some(&first), Some(&last)) = (channels.first(), channels.last()) else {
                continue;
            };
            let mut settings = self.config.settings(first, rate, request.address, true);
            settings.arc = AutoRetry::SCAN;
            self.apply(settings)?;
            let scan = ScanChannels::new(first, last, &SCAN_PROBE).map_err(RadioError::Framing)?;
            self.control_request(VendorRequest::StartScanChannels(scan))?;
            let got = self.control_request(VendorRequest::GetScanChannels)?;
            let found = parse_scan_channels(&got).map_err(RadioError::Framing)?;
            // The firmware has moved the channel register; the cache must not claim otherwise
            // for the next rate's `apply`.
            self.dongle = None;
            hits.extend(
                found
                    .into_iter()
                    .filter(|c| c.get() <= self.info.capabilities.max_tx_channel)
                    .map(|channel| ScanHit {
                        channel,
                        rate,
                        address: request.address,
                    }),
            );
        }
        Ok(hits)
    }

    fn exchange_with(
        &mut self,
        settings: RadioSettings,
        packet: &[u8],
    ) -> Result<AckReply, RadioError> {
        let packet = to_frame(packet, "radio packet")?;
        self.info.check_air(settings.channel, settings.rate)?;
        self.apply(settings)?;
        let reply = if self.info.inline_mode == InlineMode::Off {
            self.bulk_out(&packet)?;
            let got = self.bulk_in()?;
            AckReply {
                ack: parse_in_transfer(&got).map_err(RadioError::Framing)?,
                rssi_dbm: None,
            }
        } else {
            self.inline_transfer(settings.inline(), &packet)?
        };
        let status = reply.ack.status;
        self.stats.exchanges += 1;
        if status.acked {
            self.stats.acked += 1;
        } else {
            self.stats.not_acked += 1;
        }
        self.stats.retries += u64::from(status.retries);
        Ok(reply)
    }

    /// One inline frame out, its response in (the 2.0 answers every inline frame, acked,
    /// not acked, or sent without ack).
    fn inline_transfer(
        &mut self,
        settings: InlineSettings,
        packet: &[u8],
    ) -> Result<AckReply, RadioError> {
        let frame = encode_inline(&settings, packet).map_err(RadioError::Framing)?;
        self.bulk_out(&frame)?;
        let got = self.bulk_in()?;
        let resp = decode_inline_response(&got, self.info.inline_mode).map_err(|e| match e {
            UsbError::InvalidSettings => RadioError::InvalidSettings {
                channel: settings.channel,
                rate: settings.rate,
            },
            other => RadioError::Framing(other),
        })?;
        Ok(AckReply {
            ack: AckResponse {
                status: AckStatus {
                    acked: resp.status.acked,
                    power_detector: resp.status.strong_signal,
                    retries: resp.status.retries,
                },
                payload: resp.payload,
            },
            rssi_dbm: resp.rssi_dbm,
        })
    }

    /// A no-ack transfer of `packets` packets (1, or 2 for a legacy split pair).
    fn send_no_ack(
        &mut self,
        settings: RadioSettings,
        transfer: &[u8],
        packets: u64,
    ) -> Result<(), RadioError> {
        self.apply(settings)?;
        if self.info.inline_mode == InlineMode::Off {
            // Ack off: the dongle sends nothing back, and a read would only time out.
            self.bulk_out(transfer)?;
        } else {
            self.inline_transfer(settings.inline(), transfer)?;
        }
        self.stats.broadcast_packets += packets;
        Ok(())
    }

    /// Bring the dongle's registers to `want`, spending a control transfer only per change.
    fn apply(&mut self, want: RadioSettings) -> Result<(), RadioError> {
        let inline = self.info.inline_mode != InlineMode::Off;
        let transfers = match (self.dongle, inline) {
            (Some(have), false) => have.diff(&want),
            (Some(have), true) => have.diff_inline(&want),
            (None, false) => want.transfers(),
            (None, true) => {
                let mut all = want.transfers();
                all.retain(|t| {
                    matches!(
                        t.request,
                        usb::request::SET_RADIO_POWER
                            | usb::request::SET_RADIO_ARC
                            | usb::request::SET_RADIO_ARD
                    )
                });
                all
            }
        };
        // Until every transfer has gone through, the dongle is somewhere in between.
        let before = self.dongle.take();
        for t in &transfers {
            self.control(t)?;
        }
        self.dongle = Some(match (before, inline) {
            // Inline mode leaves the per-frame registers as EP0 last set them.
            (Some(have), true) => RadioSettings {
                channel: have.channel,
                rate: have.rate,
                address: have.address,
                ack: have.ack,
                ..want
            },
            _ => want,
        });
        Ok(())
    }

    /// A request that is allowed to be refused: `Ok(false)` when the firmware does not have
    /// it (by version, or by stalling it).
    fn control_optional(&mut self, req: VendorRequest) -> Result<bool, RadioError> {
        let Ok(t) = req.to_transfer(self.info.version) else {
            return Ok(false);
        };
        match self.control(&t) {
            Ok(_) => Ok(true),
            Err(RadioError::Usb(rusb::Error::Pipe)) => Ok(false),
            Err(e) => Err(e),
        }
    }

    fn control_request(&mut self, req: VendorRequest) -> Result<Buf, RadioError> {
        let version = self.info.version;
        let t = req.to_transfer(version).map_err(|e| match e {
            UsbError::Unsupported { what, version } => RadioError::Unsupported { what, version },
            other => RadioError::Framing(other),
        })?;
        self.control(&t)
    }

    /// One EP0 transfer; returns the IN data stage (empty for OUT).
    fn control(&mut self, t: &ControlTransfer) -> Result<Buf, RadioError> {
        self.stats.control_transfers += 1;
        let timeout = self.timeouts.control;
        let result = if t.is_in() {
            let mut buf = [0u8; MAX_TRANSFER];
            let len = usize::from(t.read_len).min(MAX_TRANSFER);
            let buf = buf.get_mut(..len).unwrap_or_default();
            self.dev
                .read_control(t.request_type, t.request, t.value, t.index, buf, timeout)
                .map(|n| buf.get(..n).unwrap_or_default().iter().copied().collect())
        } else {
            self.dev
                .write_control(
                    t.request_type,
                    t.request,
                    t.value,
                    t.index,
                    &t.data,
                    timeout,
                )
                .map(|_| Buf::new())
        };
        result.map_err(|e| self.usb_error(e))
    }

    fn bulk_out(&mut self, data: &[u8]) -> Result<(), RadioError> {
        self.stats.bulk_out += 1;
        let n = self
            .dev
            .write_bulk(EP_OUT, data, self.timeouts.bulk_out)
            .map_err(|e| self.usb_error(e))?;
        if n != data.len() {
            return Err(RadioError::Usb(rusb::Error::Io));
        }
        Ok(())
    }

    fn bulk_in(&mut self) -> Result<Buf, RadioError> {
        let mut buf = [0u8; MAX_TRANSFER];
        let n = self
            .dev
            .read_bulk(EP_IN, &mut buf, self.timeouts.bulk_in)
            .map_err(|e| self.usb_error(e))?;
        self.stats.bulk_in += 1;
        Ok(buf.get(..n).unwrap_or_default().iter().copied().collect())
    }

    /// Throw away whatever a previous user left in EP 0x81, so the first reply read is ours.
    fn drain_in(&mut self) -> Result<(), RadioError> {
        let mut buf = [0u8; MAX_TRANSFER];
        for _ in 0..MAX_DRAIN_READS {
            match self.dev.read_bulk(EP_IN, &mut buf, self.timeouts.drain) {
                Ok(_) => continue,
                Err(rusb::Error::Timeout) => return Ok(()),
                Err(e) => return Err(RadioError::from_usb(e, &self.name)),
            }
        }
        Ok(())
    }

    fn usb_error(&mut self, e: rusb::Error) -> RadioError {
        if e == rusb::Error::Timeout {
            self.stats.timeouts += 1;
        }
        RadioError::from_usb(e, &self.name)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::radio::fake::{versions, ControlRecord, FakeCrazyflie, FakeCrazyradio};
    use crtp::usb::{Power, RadioSettings};

    fn ch(n: u8) -> RadioChannel {
        RadioChannel::new(n).expect("channel")
    }
    fn addr(a: u64) -> Address {
        Address::new(a).expect("40 bits")
    }
    fn target(channel: u8, address: u64) -> Target {
        Target {
            channel: ch(channel),
            rate: DataRate::Rate2M,
            address: addr(address),
        }
    }
    fn bc(channel: u8) -> BroadcastTarget {
        BroadcastTarget {
            channel: ch(channel),
            rate: DataRate::Rate2M,
        }
    }
    fn cf(channel: u8, rate: DataRate, address: u64) -> FakeCrazyflie {
        FakeCrazyflie::new(ch(channel), rate, addr(address))
    }
    fn rec(t: &ControlTransfer) -> ControlRecord {
        ControlRecord {
            request_type: t.request_type,
            request: t.request,
            value: t.value,
            index: t.index,
            data: t.data.to_vec(),
        }
    }
    fn config(inline_mode: InlineMode) -> OpenConfig {
        OpenConfig {
            usb_reset: true,
            inline_mode,
            ..OpenConfig::default()
        }
    }
    /// Open, then forget the open sequence's transfers.
    fn open(fake: &FakeCrazyradio) -> Crazyradio<FakeCrazyradio> {
        let radio = Crazyradio::open(fake.clone(), config(InlineMode::OnWithRssi)).expect("opens");
        fake.take_controls();
        fake.state().bulk_out.clear();
        radio
    }
    fn requests(fake: &FakeCrazyradio) -> Vec<(u8, u16, Vec<u8>)> {
        fake.take_controls()
            .into_iter()
            .map(|c| (c.request, c.value, c.data))
            .collect()
    }

    #[test]
    fn open_sends_the_host_init_sequence_exactly() {
        let fake = FakeCrazyradio::pa();
        let radio = Crazyradio::open(fake.clone(), config(InlineMode::OnWithRssi)).expect("opens");
        let want: Vec<ControlRecord> = host_init_sequence().iter().map(rec).collect();
        // A PA has neither radio mode nor inline mode: nothing after the init sequence.
        let got = fake.take_controls();
        assert_eq!(got, want);
        // The same, spelled out (reference §2.2): rate 2M, channel 2, carrier off, address
        // E7E7E7E7E7, power 0 dBm, ARC 3, ARD 0x80|32, ack on; all vendor OUT, wIndex 0.
        let golden: Vec<(u8, u8, u16, u16, Vec<u8>)> = vec![
            (0x40, 0x03, 2, 0, vec![]),
            (0x40, 0x01, 2, 0, vec![]),
            (0x40, 0x20, 0, 0, vec![]),
            (0x40, 0x02, 0, 0, vec![0xE7; 5]),
            (0x40, 0x04, 3, 0, vec![]),
            (0x40, 0x06, 3, 0, vec![]),
            (0x40, 0x05, 0xA0, 0, vec![]),
            (0x40, 0x10, 1, 0, vec![]),
        ];
        let got: Vec<_> = got
            .into_iter()
            .map(|c| (c.request_type, c.request, c.value, c.index, c.data))
            .collect();
        assert_eq!(got, golden);
        let st = fake.state();
        assert_eq!((st.resets, st.claimed), (1, true));
        assert_eq!(st.settings, RadioSettings::default());
        drop(st);
        assert_eq!(radio.cached_settings(), Some(RadioSettings::default()));
        assert_eq!(radio.info().inline_mode, InlineMode::Off);
        assert_eq!(radio.info().serial.as_deref(), Some("FAKE0001"));
        assert_eq!(radio.stats().control_transfers, 8);
    }

    #[test]
    fn open_on_a_crazyradio2_forces_normal_mode_and_enables_inline_mode() {
        let fake = FakeCrazyradio::cr2();
        let radio = Crazyradio::open(fake.clone(), config(InlineMode::OnWithRssi)).expect("opens");
        let mut want: Vec<ControlRecord> = host_init_sequence().iter().map(rec).collect();
        want.push(ControlRecord {
            request_type: 0x40,
            request: 0x24,
            value: 0,
            index: 0,
            data: vec![],
        });
        want.push(ControlRecord {
            request_type: 0x40,
            request: 0x23,
            value: 2,
            index: 0,
            data: vec![],
        });
        assert_eq!(fake.take_controls(), want);
        assert_eq!(radio.info().inline_mode, InlineMode::OnWithRssi);
        assert_eq!(fake.state().inline_mode, InlineMode::OnWithRssi);

        // Inline mode can be declined.
        let fake = FakeCrazyradio::cr2();
        let radio = Crazyradio::open(fake.clone(), config(InlineMode::Off)).expect("opens");
        assert_eq!(radio.info().inline_mode, InlineMode::Off);
        assert!(fake.take_controls().iter().all(|c| c.request != 0x23));
    }

    #[test]
    fn inline_mode_falls_back_to_no_rssi_and_then_to_legacy() {
        let fake = FakeCrazyradio::cr2();
        fake.state().stall.push((0x23, 2));
        let radio = Crazyradio::open(fake.clone(), config(InlineMode::OnWithRssi)).expect("opens");
        assert_eq!(radio.info().inline_mode, InlineMode::On);
        assert_eq!(fake.state().inline_mode, InlineMode::On);

        let fake = FakeCrazyradio::cr2().with_crazyflie(cf(80, DataRate::Rate2M, 0xE7E7E7E701));
        fake.state().stall.extend([(0x23, 2), (0x23, 1), (0x24, 0)]);
        let mut radio =
            Crazyradio::open(fake.clone(), config(InlineMode::OnWithRssi)).expect("opens");
        assert_eq!(radio.info().inline_mode, InlineMode::Off);
        let reply = radio
            .exchange(target(80, 0xE7E7E7E701), &[0xFF])
            .expect("legacy exchange");
        assert!(reply.acked());
        assert_eq!(fake.state().bulk_out.last(), Some(&vec![0xFF]));
    }

    #[test]
    fn open_without_reset_and_with_a_radio_config() {
        let fake = FakeCrazyradio::pa();
        let cfg = OpenConfig {
            usb_reset: false,
            radio: RadioConfig {
                power: Power::Neg6Dbm,
                ..RadioConfig::default()
            },
            ..OpenConfig::default()
        };
        Crazyradio::open(fake.clone(), cfg).expect("opens");
        let reqs = requests(&fake);
        assert_eq!(reqs.len(), 9);
        assert_eq!(reqs.last(), Some(&(0x04, 2, vec![])));
        assert_eq!(fake.state().resets, 0);
    }

    #[test]
    fn open_drains_stale_in_data() {
        let fake = FakeCrazyradio::pa().with_crazyflie(cf(80, DataRate::Rate2M, 0xE7E7E7E701));
        fake.push_stale_in(&[0x01, 0xAA]);
        fake.push_stale_in(&[0x01, 0xBB]);
        let mut radio = open(&fake);
        assert!(fake.state().pending_in.is_empty());
        let reply = radio
            .exchange(target(80, 0xE7E7E7E701), &[0xFF])
            .expect("exchange");
        assert!(reply.acked());
        assert!(reply.payload().is_empty(), "a stale reply was read");
    }

    /// A dongle that answers nothing: every transfer times out.
    #[derive(Debug)]
    struct Silent {
        bcd: u16,
        calls: std::rc::Rc<std::cell::Cell<usize>>,
    }

    impl Silent {
        fn timeout<T>(&self) -> rusb::Result<T> {
            self.calls.set(self.calls.get() + 1);
            Err(rusb::Error::Timeout)
        }
    }

    impl UsbDevice for Silent {
        fn write_control(
            &mut self,
            _: u8,
            _: u8,
            _: u16,
            _: u16,
            _: &[u8],
            _: Duration,
        ) -> rusb::Result<usize> {
            self.timeout()
        }
        fn read_control(
            &mut self,
            _: u8,
            _: u8,
            _: u16,
            _: u16,
            _: &mut [u8],
            _: Duration,
        ) -> rusb::Result<usize> {
            self.timeout()
        }
        fn write_bulk(&mut self, _: u8, _: &[u8], _: Duration) -> rusb::Result<usize> {
            self.timeout()
        }
        fn read_bulk(&mut self, _: u8, _: &mut [u8], _: Duration) -> rusb::Result<usize> {
            self.timeout()
        }
        fn reset(&mut self) -> rusb::Result<()> {
            Ok(())
        }
        fn claim_interface(&mut self, _: u8) -> rusb::Result<()> {
            Ok(())
        }
        fn bcd_device(&self) -> rusb::Result<u16> {
            Ok(self.bcd)
        }
        fn serial_number(&mut self) -> rusb::Result<Option<String>> {
            Ok(None)
        }
    }

    #[test]
    fn a_dongle_that_answers_nothing_fails_the_open_instead_of_hanging() {
        // Each transfer is bounded by its timeout, and the open gives up at the first control
        // transfer that times out instead of retrying: the drain's one read, then one request.
        for bcd in [versions::PA, versions::CR2] {
            let calls = std::rc::Rc::new(std::cell::Cell::new(0));
            let silent = Silent {
                bcd,
                calls: calls.clone(),
            };
            let err = Crazyradio::open(silent, config(InlineMode::OnWithRssi))
                .expect_err("nothing answers");
            assert_eq!(err, RadioError::Timeout, "{bcd:#06x}");
            assert_eq!(calls.get(), 2, "{bcd:#06x}");
        }
    }

    #[test]
    fn version_gate() {
        let fake = FakeCrazyradio::new(0x0029);
        let err = Crazyradio::open(fake.clone(), config(InlineMode::Off)).expect_err("too old");
        assert_eq!(
            err,
            RadioError::UnsupportedFirmware(usb::FirmwareVersion::from_bcd_device(0x0029))
        );
        assert!(err.to_string().contains("0.29"), "{err}");
        // Turned away before anything was sent to it.
        assert!(fake.take_controls().is_empty());
        assert_eq!(fake.state().resets, 0);

        // Unknown firmware lines: refused the same way, before any transfer, with a message
        // that names the version and the ones radiod knows.
        for bcd in [0x0600, 0x9954, 0x00AB] {
            let fake = FakeCrazyradio::new(bcd);
            let err = Crazyradio::open(fake.clone(), config(InlineMode::OnWithRssi))
                .expect_err("unknown firmware");
            let version = usb::FirmwareVersion::from_bcd_device(bcd);
            assert_eq!(
                err,
                RadioError::Unsupported {
                    what: UNKNOWN_FIRMWARE,
                    version
                }
            );
            let msg = err.to_string();
            assert!(msg.contains(&version.to_string()), "{msg}");
            assert!(
                msg.contains(&format!("1.0 to {}.x", usb::NEWEST_CRAZYRADIO2_MAJOR)),
                "{msg}"
            );
            assert!(fake.take_controls().is_empty());
            assert_eq!(fake.state().resets, 0);
            assert!(fake.state().bulk_out.is_empty());
        }

        let radio = Crazyradio::open(FakeCrazyradio::new(0x0030), config(InlineMode::Off))
            .expect("0.3 works");
        assert!(radio.info().outdated);
        let radio =
            Crazyradio::open(FakeCrazyradio::pa(), config(InlineMode::Off)).expect("0.54 works");
        assert!(!radio.info().outdated);
    }

    #[test]
    fn settings_cache_spends_transfers_only_on_changes() {
        let (a, b) = (0xE7E7E7E701, 0xE7E7E7E702);
        let fake = FakeCrazyradio::pa()
            .with_crazyflie(cf(80, DataRate::Rate2M, a))
            .with_crazyflie(cf(80, DataRate::Rate2M, b));
        let mut radio = open(&fake);
        radio.exchange(target(80, a), &[0xFF]).expect("a");
        assert_eq!(
            requests(&fake),
            vec![
                (0x01, 80, vec![]),
                (0x02, 0, vec![0xE7, 0xE7, 0xE7, 0xE7, 0x01])
            ]
        );
        // The other Crazyflie on the same channel: the address only.
        radio.exchange(target(80, b), &[0xFF]).expect("b");
        assert_eq!(
            requests(&fake),
            vec![(0x02, 0, vec![0xE7, 0xE7, 0xE7, 0xE7, 0x02])]
        );
        // Same settings again: nothing.
        radio.exchange(target(80, b), &[0xFF]).expect("b again");
        assert!(requests(&fake).is_empty());
        radio
            .configure(RadioConfig::default())
            .expect("same config");
        assert!(requests(&fake).is_empty());
        let before = radio.stats().control_transfers;
        for _ in 0..10 {
            radio.exchange(target(80, a), &[0xFF]).expect("a");
            radio.exchange(target(80, b), &[0xFF]).expect("b");
        }
        assert_eq!(radio.stats().control_transfers - before, 20);
        assert_eq!(fake.state().settings.address, addr(b));
    }

    #[test]
    fn configure_sends_only_what_changed() {
        let fake = FakeCrazyradio::pa();
        let mut radio = open(&fake);
        radio
            .configure(RadioConfig {
                arc: AutoRetry::new(10).expect("0-15"),
                ..RadioConfig::default()
            })
            .expect("configure");
        assert_eq!(requests(&fake), vec![(0x06, 10, vec![])]);
        assert_eq!(fake.state().settings.arc.get(), 10);
    }

    #[test]
    fn legacy_exchange_with_ack_and_payload() {
        let a = 0xE7E7E7E701;
        let mut cf1 = cf(80, DataRate::Rate2M, a);
        cf1.retries_needed = 2;
        cf1.ack_payloads
            .push_back([0x3C, 1, 2].into_iter().collect());
        let fake = FakeCrazyradio::pa().with_crazyflie(cf1);
        let mut radio = open(&fake);
        let reply = radio
            .exchange(target(80, a), &[0x30, 0xAB])
            .expect("exchange");
        assert!(reply.acked());
        assert_eq!(reply.ack.status.retries, 2);
        assert!(reply.ack.status.power_detector);
        assert_eq!(reply.payload(), &[0x3C, 1, 2]);
        assert_eq!(reply.rssi_dbm, None);
        let link = reply.to_link_ack();
        assert!(link.acked && link.retries == 2);
        let st = fake.state();
        // Legacy framing: the raw packet out, one read back.
        assert_eq!(st.bulk_out, vec![vec![0x30, 0xAB]]);
        assert_eq!(st.crazyflies[0].received.len(), 1);
        assert_eq!(st.crazyflies[0].received[0].as_slice(), &[0x30, 0xAB]);
        drop(st);
        let s = radio.stats();
        assert_eq!(
            (s.exchanges, s.acked, s.retries, s.bulk_out, s.bulk_in),
            (1, 1, 2, 1, 1)
        );
    }

    #[test]
    fn no_ack_reports_the_retries_spent() {
        let fake = FakeCrazyradio::pa();
        let mut radio = open(&fake);
        let reply = radio
            .exchange(target(80, 0xE7E7E7E701), &[0xFF])
            .expect("exchange");
        assert!(!reply.acked());
        assert_eq!(reply.ack.status.retries, 3, "the whole ARC");
        assert!(reply.payload().is_empty());
        // A link too lossy for the ARC looks the same.
        let mut far = cf(80, DataRate::Rate2M, 0xE7E7E7E702);
        far.retries_needed = 4;
        fake.state().crazyflies.push(far);
        let reply = radio
            .exchange(target(80, 0xE7E7E7E702), &[0xFF])
            .expect("exchange");
        assert!(!reply.acked());
        assert_eq!(radio.stats().not_acked, 2);
    }

    #[test]
    fn inline_mode_carries_settings_in_each_frame() {
        let (a, b) = (0xE7E7E7E701, 0xE7E7E7E702);
        let mut cf1 = cf(80, DataRate::Rate2M, a);
        cf1.ack_payloads.push_back([0x50, 7].into_iter().collect());
        cf1.rssi_dbm = 55;
        let fake =
            FakeCrazyradio::cr2()
                .with_crazyflie(cf1)
                .with_crazyflie(cf(90, DataRate::Rate1M, b));
        let mut radio = open(&fake);
        assert_eq!(radio.info().inline_mode, InlineMode::OnWithRssi);
        let reply = radio.exchange(target(80, a), &[0x30, 1]).expect("a");
        assert!(reply.acked());
        assert_eq!(reply.payload(), &[0x50, 7]);
        assert_eq!(reply.rssi_dbm, Some(55));
        let tb = Target {
            rate: DataRate::Rate1M,
            ..target(90, b)
        };
        assert!(radio.exchange(tb, &[0xFF]).expect("b").acked());
        // Switching Crazyflies, even channel and rate, costs no control transfer.
        assert!(fake.take_controls().is_empty());
        let st = fake.state();
        let frame_a = encode_inline(
            &InlineSettings {
                channel: ch(80),
                rate: DataRate::Rate2M,
                address: addr(a),
                ack: true,
            },
            &[0x30, 1],
        )
        .expect("frame");
        assert_eq!(st.bulk_out[0], frame_a.to_vec());
        assert_eq!(st.bulk_out[1][..3], [9, 0x11, 90]);
        assert_eq!(st.inline_mode, InlineMode::OnWithRssi, "still inline");
        drop(st);
        // Power, ARC and ARD still go through EP0, without leaving inline mode.
        radio
            .configure(RadioConfig {
                power: Power::Neg12Dbm,
                ..RadioConfig::default()
            })
            .expect("configure");
        assert_eq!(requests(&fake), vec![(0x04, 1, vec![])]);
        assert_eq!(fake.state().inline_mode, InlineMode::OnWithRssi);
    }

    #[test]
    fn crazyradio2_limits_are_refused_before_any_transfer() {
        for inline in [InlineMode::OnWithRssi, InlineMode::Off] {
            let fake = FakeCrazyradio::cr2();
            let mut radio = Crazyradio::open(fake.clone(), config(inline)).expect("opens");
            fake.take_controls();
            let slow = Target {
                rate: DataRate::Rate250K,
                ..target(80, 0xE7E7E7E701)
            };
            assert_eq!(
                radio.exchange(slow, &[0xFF]),
                Err(RadioError::InvalidSettings {
                    channel: ch(80),
                    rate: DataRate::Rate250K
                })
            );
            assert!(matches!(
                radio.exchange(target(101, 0xE7E7E7E701), &[0xFF]),
                Err(RadioError::InvalidSettings { .. })
            ));
            assert!(fake.take_controls().is_empty());
            assert!(fake.state().bulk_out.is_empty());
        }
    }

    #[test]
    fn inline_invalid_settings_flag_is_reported() {
        // Whatever the host checks, the dongle's own refusal must come through as the same
        // error: pretend the driver thinks channel 110 is fine by lying about the version.
        let fake = FakeCrazyradio::cr2();
        let mut radio = open(&fake);
        radio.info.capabilities.max_tx_channel = 125;
        assert!(matches!(
            radio.exchange(target(110, 0xE7E7E7E701), &[0xFF]),
            Err(RadioError::InvalidSettings { .. })
        ));
    }

    #[test]
    fn broadcast_turns_ack_off_reads_nothing_and_unicast_turns_it_back_on() {
        let a = 0xE7E7E7E701;
        let fake = FakeCrazyradio::pa_dev().with_crazyflie(cf(80, DataRate::Rate2M, a));
        let mut radio = open(&fake);
        radio.exchange(target(80, a), &[0xFF]).expect("unicast");
        fake.take_controls();
        let reads = fake.state().bulk_in;

        radio
            .broadcast(bc(80), &[0x60, 1, 2, 3])
            .expect("broadcast");
        assert_eq!(
            requests(&fake),
            vec![
                (0x02, 0, vec![0xFF, 0xE7, 0xE7, 0xE7, 0xE7]),
                (0x10, 0, vec![])
            ]
        );
        let st = fake.state();
        assert_eq!(st.bulk_in, reads, "no IN read after a no-ack send");
        assert!(st.pending_in.is_empty());
        assert_eq!(st.bulk_out.last(), Some(&vec![0x60, 1, 2, 3]));
        assert_eq!(
            st.crazyflies[0].received.last().map(|f| f.to_vec()),
            Some(vec![0x60, 1, 2, 3])
        );
        let air = st.air.last().expect("on air");
        assert_eq!((air.address, air.ack), (Address::BROADCAST, false));
        drop(st);

        // A second broadcast costs no control transfer.
        radio.broadcast(bc(80), &[0x60, 4]).expect("broadcast");
        assert!(requests(&fake).is_empty());

        // The next unicast restores address and ack before its packet goes out.
        let reply = radio.exchange(target(80, a), &[0x30]).expect("unicast");
        assert!(reply.acked());
        assert_eq!(
            requests(&fake),
            vec![
                (0x02, 0, vec![0xE7, 0xE7, 0xE7, 0xE7, 0x01]),
                (0x10, 1, vec![])
            ]
        );
        assert_eq!(radio.stats().broadcast_packets, 2);
    }

    #[test]
    fn broadcast_pair_is_one_transfer_split_by_the_dongle() {
        let fake = FakeCrazyradio::pa_dev()
            .with_crazyflie(cf(80, DataRate::Rate2M, 0xE7E7E7E701))
            .with_crazyflie(cf(80, DataRate::Rate2M, 0xE7E7E7E702));
        let mut radio = open(&fake);
        let (a, b) = ([0x61u8; 20], [0x62u8; 20]);
        radio.broadcast_pair(bc(80), &a, &b).expect("pair");
        let st = fake.state();
        assert_eq!(st.bulk_out.len(), 1);
        assert_eq!(st.bulk_out[0].len(), 40);
        assert_eq!(st.air.len(), 2);
        for cf in &st.crazyflies {
            let got: Vec<Vec<u8>> = cf.received.iter().map(|f| f.to_vec()).collect();
            assert_eq!(got, vec![a.to_vec(), b.to_vec()]);
        }
        drop(st);
        assert_eq!(radio.stats().broadcast_packets, 2);
        assert!(matches!(
            radio.broadcast_pair(bc(80), &a, &b[..19]),
            Err(RadioError::Framing(
                UsbError::BroadcastLengthMismatch { .. }
            ))
        ));
        assert!(matches!(
            radio.broadcast_pair(bc(80), &a[..10], &b[..10]),
            Err(RadioError::Framing(UsbError::BroadcastPairTooShort { .. }))
        ));
    }

    #[test]
    fn broadcast_in_inline_mode_is_two_no_ack_frames() {
        let fake = FakeCrazyradio::cr2().with_crazyflie(cf(80, DataRate::Rate2M, 0xE7E7E7E701));
        let mut radio = open(&fake);
        let (a, b) = ([0x61u8; 20], [0x62u8; 20]);
        radio.broadcast_pair(bc(80), &a, &b).expect("pair");
        assert!(fake.take_controls().is_empty());
        let st = fake.state();
        assert_eq!(st.bulk_out.len(), 2);
        // Ack flag clear, broadcast address in the frame.
        assert_eq!(
            st.bulk_out[0][..8],
            [28, 0x02, 80, 0xFF, 0xE7, 0xE7, 0xE7, 0xE7]
        );
        assert_eq!(st.crazyflies[0].received.len(), 2);
        assert!(st.pending_in.is_empty(), "both responses read");
    }

    #[test]
    fn broadcast_needs_firmware_that_has_it() {
        let mut radio = open(&FakeCrazyradio::pa());
        assert!(matches!(
            radio.broadcast(bc(80), &[0x60]),
            Err(RadioError::Unsupported { .. })
        ));
    }

    #[test]
    fn host_scan_finds_each_crazyflie_and_restores_arc() {
        let a = 0xE7E7E7E7E7;
        let fake = FakeCrazyradio::pa()
            .with_crazyflie(cf(80, DataRate::Rate2M, a))
            .with_crazyflie(cf(10, DataRate::Rate250K, a))
            .with_crazyflie(cf(20, DataRate::Rate1M, 0xE7E7E7E701));
        let mut radio = open(&fake);
        let hits = radio.scan(&ScanRequest::all(addr(a))).expect("scan");
        assert_eq!(
            hits,
            vec![
                ScanHit {
                    channel: ch(10),
                    rate: DataRate::Rate250K,
                    address: addr(a)
                },
                ScanHit {
                    channel: ch(80),
                    rate: DataRate::Rate2M,
                    address: addr(a)
                },
            ]
        );
        assert_eq!(
            hits[1].to_uri(crtp::uri::Dongle::Index(0)).to_string(),
            "radio://0/80/2M/E7E7E7E7E7"
        );
        let st = fake.state();
        assert_eq!(st.settings.arc, AutoRetry::SCAN);
        assert_eq!(st.air.len(), 3 * 126);
        assert!(st.air.iter().all(|p| p.payload.as_slice() == SCAN_PROBE));
        drop(st);
        fake.take_controls();
        radio.exchange(target(80, a), &[0xFF]).expect("unicast");
        assert!(
            requests(&fake).contains(&(0x06, 3, vec![])),
            "ARC back to 3"
        );
    }

    #[test]
    fn host_scan_on_a_crazyradio2_skips_what_it_cannot_send() {
        let a = 0xE7E7E7E7E7;
        let fake = FakeCrazyradio::cr2()
            .with_crazyflie(cf(80, DataRate::Rate2M, a))
            .with_crazyflie(cf(10, DataRate::Rate250K, a));
        let mut radio = open(&fake);
        let hits = radio.scan(&ScanRequest::all(addr(a))).expect("scan");
        assert_eq!(hits.len(), 1);
        assert_eq!(hits[0].channel, ch(80));
        // 1M and 2M, channels 0-100, and no EP0 traffic but the ARC change (inline mode).
        assert_eq!(fake.state().air.len(), 2 * 101);
        assert_eq!(requests(&fake), vec![(0x06, 1, vec![])]);
    }

    #[test]
    fn firmware_scan() {
        let a = 0xE7E7E7E7E7;
        let fake = FakeCrazyradio::pa()
            .with_crazyflie(cf(80, DataRate::Rate2M, a))
            .with_crazyflie(cf(33, DataRate::Rate1M, a))
            // Odd channel at 2M: the firmware steps by 2 and never gets there.
            .with_crazyflie(cf(81, DataRate::Rate2M, a));
        let mut radio = open(&fake);
        let req = ScanRequest {
            rates: vec![DataRate::Rate1M, DataRate::Rate2M],
            method: ScanMethod::Firmware,
            ..ScanRequest::all(addr(a))
        };
        let hits = radio.scan(&req).expect("scan");
        let got: Vec<(u8, DataRate)> = hits.iter().map(|h| (h.channel.get(), h.rate)).collect();
        assert_eq!(got, vec![(33, DataRate::Rate1M), (80, DataRate::Rate2M)]);
        let scans: Vec<(u8, u8, u16)> = fake
            .take_controls()
            .iter()
            .filter(|c| c.request == 0x21)
            .map(|c| (c.request_type, c.request, c.index))
            .collect();
        assert_eq!(
            scans,
            vec![
                (0x40, 0x21, 125),
                (0xC0, 0x21, 0),
                (0x40, 0x21, 125),
                (0xC0, 0x21, 0)
            ]
        );
        // The radio was left somewhere: the next packet re-sends every setting.
        radio.exchange(target(80, a), &[0xFF]).expect("unicast");
        assert_eq!(fake.take_controls().len(), 7);
        assert!(matches!(
            open(&FakeCrazyradio::new(0x0040)).scan(&req),
            Err(RadioError::Unsupported { .. })
        ));
    }

    #[test]
    fn firmware_scan_in_inline_mode_leaves_and_reenters_it() {
        let a = 0xE7E7E7E7E7;
        let fake = FakeCrazyradio::cr2().with_crazyflie(cf(80, DataRate::Rate2M, a));
        let mut radio = open(&fake);
        let req = ScanRequest {
            rates: vec![DataRate::Rate2M],
            method: ScanMethod::Firmware,
            ..ScanRequest::all(addr(a))
        };
        let hits = radio.scan(&req).expect("scan");
        assert_eq!(hits.len(), 1);
        let reqs = requests(&fake);
        assert_eq!(reqs.first(), Some(&(0x23, 0, vec![])));
        assert_eq!(reqs.last(), Some(&(0x23, 2, vec![])));
        assert_eq!(fake.state().inline_mode, InlineMode::OnWithRssi);
        assert!(radio
            .exchange(target(80, a), &[0xFF])
            .expect("unicast")
            .acked());
        assert_eq!(versions::CR2, fake.state().bcd_device);
    }

    #[test]
    fn timeouts_are_counted_and_not_fatal() {
        let a = 0xE7E7E7E701;
        let fake = FakeCrazyradio::pa().with_crazyflie(cf(80, DataRate::Rate2M, a));
        let mut radio = open(&fake);
        radio.exchange(target(80, a), &[0xFF]).expect("first");
        // Behind the driver's back the dongle stops acking, so no reply ever comes.
        fake.state().settings.ack = false;
        assert_eq!(
            radio.exchange(target(80, a), &[0xFF]),
            Err(RadioError::Timeout)
        );
        assert_eq!(radio.stats().timeouts, 1);
        assert!(!RadioError::Timeout.is_fatal());
    }

    #[test]
    fn unplug_mid_exchange_is_disconnected() {
        let a = 0xE7E7E7E701;
        let fake = FakeCrazyradio::pa().with_crazyflie(cf(80, DataRate::Rate2M, a));
        let mut radio = open(&fake);
        fake.unplug_during_next_exchange();
        assert_eq!(
            radio.exchange(target(80, a), &[0xFF]),
            Err(RadioError::Disconnected)
        );
        assert_eq!(fake.state().bulk_out.len(), 1, "the packet went out first");
        assert_eq!(
            radio.exchange(target(80, a), &[0xFF]),
            Err(RadioError::Disconnected)
        );
    }

    #[test]
    fn bad_packets_are_refused() {
        let mut radio = open(&FakeCrazyradio::pa());
        assert!(matches!(
            radio.exchange(target(80, 1), &[]),
            Err(RadioError::Framing(UsbError::Empty { .. }))
        ));
        assert!(matches!(
            radio.exchange(target(80, 1), &[0; 33]),
            Err(RadioError::Framing(UsbError::TooLong { len: 33, .. }))
        ));
    }
}
