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

/// A transfer's data, on the stack: no allocation per packet.
type Buf = ArrayVec<u8, MAX_TRANSFER>;

/// Stale IN transfers read at most while draining: a bound, not an expected count.
const MAX_DRAIN_READS: usize = 16;

/// One open Crazyradio. Blocking: every method returns within a few transfer timeouts.
#[derive(Debug)]
pub struct Crazyradio<D> {
    dev: D,
    info: RadioInfo,
    caps: Capabilities,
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
                outdated,
            },
            caps: version.capabilities(),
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
        if radio.caps.radio_mode {
            // A sniffer-mode 2.0 would not answer as a PTX; a refusal means the firmware has
            // no such mode to be stuck in.
            radio.control_optional(VendorRequest::SetRadioMode(RadioMode::Normal))?;
        }
        if radio.caps.inline_mode && config.inline_mode != InlineMode::Off {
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
        self.caps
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
        let settings = self.settings_for(target.channel, target.rate, target.address, true);
        self.exchange_with(settings, packet)
    }

    /// One no-ack packet to the broadcast address. In legacy mode nothing comes back and
    /// nothing is read; ack is switched back on by the settings cache before the next unicast,
    /// not here, so a run of broadcasts costs no ack toggling.
    pub fn broadcast(&mut self, target: BroadcastTarget, packet: &[u8]) -> Result<(), RadioError> {
        self.check_broadcast(target)?;
        let frame = frame_broadcast(packet).map_err(RadioError::Framing)?;
        let settings = self.settings_for(target.channel, target.rate, Address::BROADCAST, false);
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
        self.check_broadcast(target)?;
        // Same contract in both modes, so a caller's pairing does not depend on the dongle.
        let pair = frame_broadcast_pair(a, b).map_err(RadioError::Framing)?;
        let settings = self.settings_for(target.channel, target.rate, Address::BROADCAST, false);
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
                let mut settings = self.settings_for(ch, rate, request.address, true);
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
        if rate == DataRate::Rate250K && !self.caps.rate_250k {
            return Vec::new();
        }
        let last = request.last.get().min(self.caps.max_tx_channel);
        (request.first.get()..=last)
            .filter_map(RadioChannel::new)
            .collect()
    }

    fn scan_firmware(&mut self, request: &ScanRequest) -> Result<Vec<ScanHit>, RadioError> {
        if !self.caps.firmware_scan {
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
            let mut settings = self.settings_for(first, rate, request.address, true);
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
                    .filter(|c| c.get() <= self.caps.max_tx_channel)
                    .map(|channel| ScanHit {
                        channel,
                        rate,
                        address: request.address,
                    }),
            );
        }
        Ok(hits)
    }

    fn settings_for(
        &self,
        channel: RadioChannel,
        rate: DataRate,
        address: Address,
        ack: bool,
    ) -> RadioSettings {
        RadioSettings {
            channel,
            rate,
            address,
            ack,
            arc: self.config.arc,
            ard: self.config.ard,
            power: self.config.power,
        }
    }

    /// Refuse settings the dongle would accept and then not transmit with, before spending a
    /// transfer on them.
    fn check_air(&self, channel: RadioChannel, rate: DataRate) -> Result<(), RadioError> {
        if (rate == DataRate::Rate250K && !self.caps.rate_250k)
            || channel.get() > self.caps.max_tx_channel
        {
            Err(RadioError::InvalidSettings { channel, rate })
        } else {
            Ok(())
        }
    }

    fn check_broadcast(&self, target: BroadcastTarget) -> Result<(), RadioError> {
        if !self.caps.broadcast {
            return Err(RadioError::Unsupported {
                what: "no-ack broadcast",
                version: self.info.version,
            });
        }
        self.check_air(target.channel, target.rate)
    }

    fn exchange_with(
        &mut self,
        settings: RadioSettings,
        packet: &[u8],
    ) -> Result<AckReply, RadioError> {
        let packet = to_frame(packet, "radio packet")?;
        self.check_air(settings.channel, settings.rate)?;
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
