//! Crazyradio PA / 2.0 USB framing, as pure functions and types: what to put in each control
//! and bulk transfer, and how to read what comes back. The rusb handle lives elsewhere.
//!
//! Vendor requests on EP0 ([`VendorRequest`] → [`ControlTransfer`]), legacy bulk transfers
//! (packet out on EP 0x01, `status + ack payload` in on EP 0x81, [`parse_in_transfer`]),
//! Crazyradio 2.0 inline mode ([`encode_inline`], [`decode_inline_response`]), no-ack broadcast
//! ([`frame_broadcast_pair`]), firmware channel scan ([`parse_scan_channels`]), and firmware
//! capabilities and the version check from `bcdDevice` ([`FirmwareVersion`]). `docs/radio.md`
//! describes the protocol, the firmware accepted, and what was checked against cflib.
//!
//! # Invariants
//! - Every request argument is a validated type (channel 0–125, ARC 0–15, ARD forms, …), so a
//!   [`ControlTransfer`] built here is always one the dongle documents.
//! - Requests whose meaning depends on the firmware are only built for firmware that has them:
//!   request 0x30 is packet-loss simulation on a Crazyradio 2.0 ≥ 5.0 but a raw register poke
//!   on a PA, so [`VendorRequest::to_transfer`] takes the [`FirmwareVersion`].
//! - [`RadioSettings::diff`] emits a control transfer only for a setting that changed: the
//!   settings cache that keeps EP0 traffic off the per-packet path.
//! - Parsers never panic and return [`UsbError`] for anything malformed. No heap: transfers are
//!   `ArrayVec`s of at most [`MAX_TRANSFER`] bytes.

use arrayvec::ArrayVec;
use core::fmt;
use core::time::Duration;

use crate::header::MAX_PACKET;
use crate::safelink::{Ack, Frame};
use crate::uri::{Address, BroadcastUri, DataRate, RadioChannel, RadioUri};

/// Vendor id of the Crazyradio PA and of the Crazyradio 2.0 in its legacy-USB build.
pub const CRAZYRADIO_VID: u16 = 0x1915;
/// Product id of the Crazyradio PA and of the Crazyradio 2.0 in its legacy-USB build.
pub const CRAZYRADIO_PID: u16 = 0x7777;
/// Vendor id of a Crazyradio 2.0 running a non-legacy USB build (not spoken here).
pub const CRAZYRADIO2_NATIVE_VID: u16 = 0x35F0;
/// Product id of a Crazyradio 2.0 running a non-legacy USB build (not spoken here).
pub const CRAZYRADIO2_NATIVE_PID: u16 = 0xAD20;
/// The Nordic bootloader a PA resets into after [`VendorRequest::LaunchBootloader`].
pub const NORDIC_BOOTLOADER_PID: u16 = 0x0101;
pub const USB_CONFIGURATION: u8 = 1;
pub const USB_INTERFACE: u8 = 0;
/// Bulk OUT endpoint: radio packets, inline frames, broadcast pairs.
pub const EP_OUT: u8 = 0x01;
/// Bulk IN endpoint: status and ack payload.
pub const EP_IN: u8 = 0x81;
/// Largest bulk or control data stage.
pub const MAX_TRANSFER: usize = 64;
/// Largest ESB ack payload.
pub const MAX_ACK_PAYLOAD: usize = 32;
/// bmRequestType for vendor requests to the device, host to device.
pub const REQUEST_TYPE_OUT: u8 = 0x40;
/// bmRequestType for vendor requests to the device, device to host.
pub const REQUEST_TYPE_IN: u8 = 0xC0;
/// Header bytes of an inline-mode OUT frame: `[len, flags, channel, addr0..addr4]`.
pub const INLINE_HEADER_LEN: usize = 8;
/// The packet a host-driven scan sends on each channel (a null poll).
pub const SCAN_PROBE: [u8; 1] = [0xFF];
/// The packet used to probe one known URI (null plus two filler bytes).
pub const PROBE_SELECTED: [u8; 3] = [0xFF, 0xFF, 0xFF];

/// `bRequest` values (reference §2.2).
pub mod request {
    pub const SET_RADIO_CHANNEL: u8 = 0x01;
    pub const SET_RADIO_ADDRESS: u8 = 0x02;
    pub const SET_DATA_RATE: u8 = 0x03;
    pub const SET_RADIO_POWER: u8 = 0x04;
    pub const SET_RADIO_ARD: u8 = 0x05;
    pub const SET_RADIO_ARC: u8 = 0x06;
    pub const ACK_ENABLE: u8 = 0x10;
    pub const SET_CONT_CARRIER: u8 = 0x20;
    /// OUT: start a scan; IN: read its result.
    pub const SCAN_CHANNELS: u8 = 0x21;
    pub const SET_MODE: u8 = 0x22;
    pub const SET_INLINE_MODE: u8 = 0x23;
    pub const SET_RADIO_MODE: u8 = 0x24;
    /// Crazyradio 2.0 ≥ 5.0 only; a register poke on the PA.
    pub const SET_PACKET_LOSS_SIMULATION: u8 = 0x30;
    pub const LAUNCH_BOOTLOADER: u8 = 0xFF;
}

/// Why a transfer could not be built or parsed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum UsbError {
    /// An IN transfer with no bytes (not even a status byte).
    #[error("empty {what}")]
    Empty { what: &'static str },
    #[error("{what} too long: {len} bytes, at most {max}")]
    TooLong {
        what: &'static str,
        len: usize,
        max: usize,
    },
    #[error("{what} too short: {len} bytes, at least {min}")]
    TooShort {
        what: &'static str,
        len: usize,
        min: usize,
    },
    /// The length byte of an inline frame disagrees with the transfer's length.
    #[error("inline frame length byte says {declared} bytes, transfer has {actual}")]
    LengthMismatch { declared: usize, actual: usize },
    /// An inline response with the invalid-settings flag: the Crazyradio 2.0 refused the
    /// frame's settings (250K, or channel > 100) and sent nothing.
    #[error("dongle refused the radio settings (250K or channel > 100 on a Crazyradio 2.0)")]
    InvalidSettings,
    /// A field outside its range.
    #[error("invalid {what}: {value}")]
    Invalid { what: &'static str, value: u32 },
    /// Two broadcast packets of different lengths cannot share one transfer: the dongle
    /// splits it into equal halves.
    #[error("broadcast packets differ in length: {a} and {b} bytes")]
    BroadcastLengthMismatch { a: usize, b: usize },
    /// Two packets of 16 bytes or fewer make a transfer of at most 32 bytes, which the dongle
    /// sends as one packet instead of splitting it.
    #[error("broadcast pair of {len}-byte packets is too short to be split (needs 17-32 bytes each); send them singly")]
    BroadcastPairTooShort { len: usize },
    /// Firmware older than 0.3, which cflib refuses too.
    #[error("Crazyradio firmware {0} is too old: 0.3 or newer is needed")]
    UnsupportedFirmware(FirmwareVersion),
    /// A `bcdDevice` outside every firmware line this codec was checked against
    /// ([`FirmwareVersion::check`]): its protocol is not known, so nothing is sent to it.
    #[error(
        "Crazyradio firmware {0} is unknown: radiod speaks to Crazyradio PA firmware 0.3 to 0.99 \
         (and its 99.55 development build) and Crazyradio 2.0 firmware 1.0 to {max}.x with the \
         legacy USB protocol (docs/radio.md)",
        max = NEWEST_CRAZYRADIO2_MAJOR
    )]
    UnknownFirmware(FirmwareVersion),
    /// A request this firmware does not have (or means something else by).
    #[error("{what} is not supported by Crazyradio firmware {version}")]
    Unsupported {
        what: &'static str,
        version: FirmwareVersion,
    },
}

/// One EP0 vendor control transfer, ready for `write_control` / `read_control`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ControlTransfer {
    /// bmRequestType: [`REQUEST_TYPE_OUT`] or [`REQUEST_TYPE_IN`].
    pub request_type: u8,
    pub request: u8,
    pub value: u16,
    pub index: u16,
    /// The OUT data stage (empty for IN transfers).
    pub data: ArrayVec<u8, MAX_TRANSFER>,
    /// For IN transfers, wLength: how many bytes to read. 0 for OUT transfers.
    pub read_len: u16,
}

impl ControlTransfer {
    fn out(request: u8, value: u16, index: u16, data: &[u8]) -> ControlTransfer {
        ControlTransfer {
            request_type: REQUEST_TYPE_OUT,
            request,
            value,
            index,
            data: data.iter().copied().take(MAX_TRANSFER).collect(),
            read_len: 0,
        }
    }

    fn input(request: u8, read_len: u16) -> ControlTransfer {
        ControlTransfer {
            request_type: REQUEST_TYPE_IN,
            request,
            value: 0,
            index: 0,
            data: ArrayVec::new(),
            read_len,
        }
    }

    /// Device to host.
    pub fn is_in(&self) -> bool {
        self.request_type & 0x80 != 0
    }
}

/// The newest Crazyradio 2.0 firmware major version whose legacy USB protocol radiod was
/// checked against (Bitcraze's protocol description is for 5.0; 5.4 is the version in the
/// tests). Raise it after checking a newer firmware's protocol page.
pub const NEWEST_CRAZYRADIO2_MAJOR: u8 = 5;

/// `bcdDevice`: the dongle's firmware version, `0xMMmm`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct FirmwareVersion(u16);

/// The outcome of [`FirmwareVersion::check`] for firmware that can be used.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum VersionCheck {
    Supported,
    /// Older than 0.4: works, but cflib warns; worth telling the user to update.
    Outdated,
}

/// What a dongle's firmware can do, derived from its version.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct Capabilities {
    /// No-ack transfers, and the split of a >32-byte no-ack transfer into two packets.
    pub broadcast: bool,
    /// Crazyradio 2.0 inline mode (request 0x23).
    pub inline_mode: bool,
    /// Firmware channel scan (request 0x21).
    pub firmware_scan: bool,
    /// Request 0x30 as packet-loss simulation.
    pub packet_loss_simulation: bool,
    /// Request 0x24 (radio mode: normal/sniffer).
    pub radio_mode: bool,
    /// 250K works (the Crazyradio 2.0 accepts the request but never gets an ack).
    pub rate_250k: bool,
    /// Highest channel the dongle actually transmits on (the 2.0 accepts up to 125 but sends
    /// nothing above 100).
    pub max_tx_channel: u8,
}

impl Capabilities {
    /// Whether the dongle sends on `channel` at `rate` at all (it accepts some settings it
    /// then never transmits with: 250K on a 2.0, channels above its highest).
    pub fn can_transmit(&self, channel: RadioChannel, rate: DataRate) -> bool {
        (self.rate_250k || rate != DataRate::Rate250K) && channel.get() <= self.max_tx_channel
    }
}

impl FirmwareVersion {
    pub const fn from_bcd_device(bcd: u16) -> FirmwareVersion {
        FirmwareVersion(bcd)
    }
    pub const fn bcd_device(self) -> u16 {
        self.0
    }
    pub const fn major(self) -> u8 {
        (self.0 >> 8) as u8
    }
    pub const fn minor(self) -> u8 {
        (self.0 & 0xFF) as u8
    }

    /// PA firmware is 0.xx; the PA's development build reports 99.55. Everything else is a
    /// Crazyradio 2.0.
    pub const fn is_crazyradio2(self) -> bool {
        self.major() != 0 && self.major() != 0x99
    }

    /// Reject firmware older than 0.3 and flag firmware older than 0.4, as cflib does. Versions
    /// compare as BCD (`0x0054` is 0.54).
    ///
    /// Also reject what is none of the known firmware lines ([`UsbError::UnknownFirmware`]):
    /// a `bcdDevice` that is not BCD, a 99.xx other than the PA's 99.55 build, or a major
    /// version past [`NEWEST_CRAZYRADIO2_MAJOR`]. cflib would talk to those; radiod refuses
    /// at open rather than guess what a new firmware line's requests mean.
    pub fn check(self) -> Result<VersionCheck, UsbError> {
        let bcd = (0..4).all(|nibble| (self.0 >> (4 * nibble)) & 0xF <= 9);
        let known_line = match self.major() {
            0x00 => true,
            0x99 => self.minor() == 0x55,
            major => (0x01..=NEWEST_CRAZYRADIO2_MAJOR).contains(&major),
        };
        if !bcd || !known_line {
            Err(UsbError::UnknownFirmware(self))
        } else if self.0 < 0x0030 {
            Err(UsbError::UnsupportedFirmware(self))
        } else if self.0 < 0x0040 {
            Ok(VersionCheck::Outdated)
        } else {
            Ok(VersionCheck::Supported)
        }
    }

    pub fn capabilities(self) -> Capabilities {
        let cr2 = self.is_crazyradio2();
        let (major, minor) = (self.major(), self.minor());
        Capabilities {
            // crazyflie-link-cpp's rule: the PA's 99.55 build, or a 2.0 from 3.2 on.
            broadcast: (major == 0x99 && minor >= 0x55) || (cr2 && (major, minor) >= (3, 2)),
            inline_mode: cr2 && major >= 5,
            firmware_scan: self.0 >= 0x0050,
            // crazyradio-rs's rule (≥ 0x0500), minus the PA dev build, where 0x30 pokes a
            // radio register.
            packet_loss_simulation: cr2 && self.0 >= 0x0500,
            radio_mode: cr2,
            rate_250k: !cr2,
            max_tx_channel: if cr2 { 100 } else { 125 },
        }
    }
}

impl fmt::Display for FirmwareVersion {
    /// cflib's spelling: major and minor in hex, `0.54`, `5.4`, `99.55`.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{:x}.{:x}", self.major(), self.minor())
    }
}

/// Transmit power (`SET_RADIO_POWER` wValue).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Default)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(rename_all = "snake_case"))]
pub enum Power {
    Neg18Dbm = 0,
    Neg12Dbm = 1,
    Neg6Dbm = 2,
    #[default]
    Dbm0 = 3,
}

impl Power {
    pub const fn wvalue(self) -> u16 {
        self as u16
    }
    pub const fn from_wvalue(v: u16) -> Option<Power> {
        match v {
            0 => Some(Power::Neg18Dbm),
            1 => Some(Power::Neg12Dbm),
            2 => Some(Power::Neg6Dbm),
            3 => Some(Power::Dbm0),
            _ => None,
        }
    }
    /// Nominal radio output, before the PA's amplifier.
    pub const fn dbm(self) -> i8 {
        match self {
            Power::Neg18Dbm => -18,
            Power::Neg12Dbm => -12,
            Power::Neg6Dbm => -6,
            Power::Dbm0 => 0,
        }
    }
}

/// Auto-retransmit count, 0–15 (`SET_RADIO_ARC`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(try_from = "u8", into = "u8"))]
pub struct AutoRetry(u8);

impl AutoRetry {
    /// The host default (cflib, link-cpp, crazyradio-rs).
    pub const DEFAULT: AutoRetry = AutoRetry(3);
    /// What a host-driven scan uses, to spend little time on empty channels.
    pub const SCAN: AutoRetry = AutoRetry(1);

    pub const fn new(n: u8) -> Option<AutoRetry> {
        if n <= 15 {
            Some(AutoRetry(n))
        } else {
            None
        }
    }
    pub const fn get(self) -> u8 {
        self.0
    }
}

impl Default for AutoRetry {
    fn default() -> Self {
        AutoRetry::DEFAULT
    }
}

impl TryFrom<u8> for AutoRetry {
    type Error = &'static str;
    fn try_from(n: u8) -> Result<Self, Self::Error> {
        AutoRetry::new(n).ok_or("ARC must be 0-15")
    }
}

impl From<AutoRetry> for u8 {
    fn from(a: AutoRetry) -> u8 {
        a.0
    }
}

/// Auto-retransmit delay (`SET_RADIO_ARD` wValue), in one of its two forms: a fixed wait of
/// `(n + 1) × 250 µs` (`0x00..=0x0F`), or a wait sized for an `n`-byte ack payload
/// (`0x80 | n`, n ≤ 32), which the firmware recomputes when the data rate changes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(try_from = "u8", into = "u8"))]
pub struct Ard(u8);

impl Ard {
    /// Sized for the largest ack payload: the host default.
    pub const DEFAULT: Ard = Ard(0x80 | 32);

    /// Wait `(steps + 1) × 250 µs`, steps 0–15.
    pub const fn wait_steps(steps: u8) -> Option<Ard> {
        if steps <= 0x0F {
            Some(Ard(steps))
        } else {
            None
        }
    }

    /// The shortest fixed wait of at least `d`, if `d` ≤ 4000 µs.
    pub fn at_least(d: Duration) -> Option<Ard> {
        let us = d.as_micros();
        let steps = us.div_ceil(250).max(1) - 1;
        u8::try_from(steps).ok().and_then(Ard::wait_steps)
    }

    /// A wait sized for an ack payload of `len` bytes, 0–32.
    pub const fn for_ack_payload(len: u8) -> Option<Ard> {
        if len as usize <= MAX_ACK_PAYLOAD {
            Some(Ard(0x80 | len))
        } else {
            None
        }
    }

    /// A raw wValue, if it is one of the two forms.
    pub const fn from_raw(v: u8) -> Option<Ard> {
        match v {
            0x00..=0x0F | 0x80..=0xA0 => Some(Ard(v)),
            _ => None,
        }
    }

    pub const fn raw(self) -> u8 {
        self.0
    }

    /// The fixed wait, for the first form.
    pub const fn wait(self) -> Option<Duration> {
        if self.0 & 0x80 == 0 {
            Some(Duration::from_micros((self.0 as u64 + 1) * 250))
        } else {
            None
        }
    }

    /// The ack payload length, for the second form.
    pub const fn ack_payload_len(self) -> Option<u8> {
        if self.0 & 0x80 != 0 {
            Some(self.0 & 0x7F)
        } else {
            None
        }
    }
}

impl Default for Ard {
    fn default() -> Self {
        Ard::DEFAULT
    }
}

impl TryFrom<u8> for Ard {
    type Error = &'static str;
    fn try_from(v: u8) -> Result<Self, Self::Error> {
        Ard::from_raw(v).ok_or("ARD must be 0x00-0x0F (wait) or 0x80-0xA0 (ack payload size)")
    }
}

impl From<Ard> for u8 {
    fn from(a: Ard) -> u8 {
        a.0
    }
}

/// `SET_MODE` (PA; the 2.0 accepts and ignores it).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum DongleMode {
    Legacy = 0,
    Command = 1,
    Prx = 2,
    ModulatedCarrier = 3,
}

/// `SET_INLINE_MODE` (Crazyradio 2.0 ≥ 5.0).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(rename_all = "snake_case"))]
pub enum InlineMode {
    #[default]
    Off = 0,
    /// Responses `[len, status, payload…]`.
    On = 1,
    /// Responses `[len, status, rssi, payload…]`.
    OnWithRssi = 2,
}

impl InlineMode {
    /// Header bytes of an IN response in this mode (0 when off).
    pub const fn response_header_len(self) -> usize {
        match self {
            InlineMode::Off => 0,
            InlineMode::On => 2,
            InlineMode::OnWithRssi => 3,
        }
    }
}

/// `SET_RADIO_MODE` (Crazyradio 2.0).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum RadioMode {
    Normal = 0,
    Sniffer = 1,
}

/// Arguments of a firmware channel scan (request 0x21 OUT).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ScanChannels {
    start: RadioChannel,
    stop: RadioChannel,
    probe: ArrayVec<u8, MAX_PACKET>,
}

impl ScanChannels {
    /// Scan `start..=stop` sending `probe` (1–32 bytes) on each channel.
    pub fn new(
        start: RadioChannel,
        stop: RadioChannel,
        probe: &[u8],
    ) -> Result<ScanChannels, UsbError> {
        if start > stop {
            return Err(UsbError::Invalid {
                what: "scan range (start after stop)",
                value: u32::from(start.get()),
            });
        }
        if probe.is_empty() {
            return Err(UsbError::Empty {
                what: "scan probe packet",
            });
        }
        let probe = ArrayVec::try_from(probe).map_err(|_| UsbError::TooLong {
            what: "scan probe packet",
            len: probe.len(),
            max: MAX_PACKET,
        })?;
        Ok(ScanChannels { start, stop, probe })
    }
    pub fn start(&self) -> RadioChannel {
        self.start
    }
    pub fn stop(&self) -> RadioChannel {
        self.stop
    }
    pub fn probe(&self) -> &[u8] {
        &self.probe
    }
}

/// Packet-loss simulation percentages (Crazyradio 2.0 ≥ 5.0, request 0x30).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct PacketLoss {
    packet_loss_percent: u8,
    ack_loss_percent: u8,
}

impl PacketLoss {
    /// Both percentages 0–100.
    pub const fn new(packet_loss_percent: u8, ack_loss_percent: u8) -> Option<PacketLoss> {
        if packet_loss_percent <= 100 && ack_loss_percent <= 100 {
            Some(PacketLoss {
                packet_loss_percent,
                ack_loss_percent,
            })
        } else {
            None
        }
    }
    pub const fn packet_loss_percent(self) -> u8 {
        self.packet_loss_percent
    }
    pub const fn ack_loss_percent(self) -> u8 {
        self.ack_loss_percent
    }
}

/// The vendor requests of reference §2.2 that a host needs. (The PA's raw register pokes
/// 0x31–0x40 and the 2.0's sniffer requests are left out on purpose.)
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum VendorRequest {
    SetChannel(RadioChannel),
    SetAddress(Address),
    SetDataRate(DataRate),
    SetPower(Power),
    SetArd(Ard),
    SetArc(AutoRetry),
    AckEnable(bool),
    SetContCarrier(bool),
    StartScanChannels(ScanChannels),
    /// Read the scan result: up to 63 channel bytes (see [`parse_scan_channels`]).
    GetScanChannels,
    SetMode(DongleMode),
    SetInlineMode(InlineMode),
    SetRadioMode(RadioMode),
    SetPacketLossSimulation(PacketLoss),
    /// PA: follow with a USB reset, the Nordic bootloader appears as 0x1915:0x0101. 2.0:
    /// reboots into its UF2 bootloader.
    LaunchBootloader,
}

impl VendorRequest {
    /// The control transfer, if `fw` has this request with this meaning.
    pub fn to_transfer(&self, fw: FirmwareVersion) -> Result<ControlTransfer, UsbError> {
        let caps = fw.capabilities();
        let unsupported = |what| Err(UsbError::Unsupported { what, version: fw });
        match self {
            VendorRequest::StartScanChannels(_) | VendorRequest::GetScanChannels
                if !caps.firmware_scan =>
            {
                unsupported("firmware channel scan")
            }
            VendorRequest::SetInlineMode(_) if !caps.inline_mode => unsupported("inline mode"),
            VendorRequest::SetRadioMode(_) if !caps.radio_mode => unsupported("radio mode"),
            VendorRequest::SetPacketLossSimulation(_) if !caps.packet_loss_simulation => {
                unsupported("packet-loss simulation")
            }
            _ => Ok(self.build()),
        }
    }

    /// The transfer, for requests every supported firmware has the same way.
    fn build(&self) -> ControlTransfer {
        use request as r;
        let flag = |b: bool| u16::from(b);
        match self {
            VendorRequest::SetChannel(c) => {
                ControlTransfer::out(r::SET_RADIO_CHANNEL, c.get().into(), 0, &[])
            }
            VendorRequest::SetAddress(a) => {
                ControlTransfer::out(r::SET_RADIO_ADDRESS, 0, 0, &a.to_bytes())
            }
            VendorRequest::SetDataRate(d) => {
                ControlTransfer::out(r::SET_DATA_RATE, d.wvalue(), 0, &[])
            }
            VendorRequest::SetPower(p) => {
                ControlTransfer::out(r::SET_RADIO_POWER, p.wvalue(), 0, &[])
            }
            VendorRequest::SetArd(a) => {
                ControlTransfer::out(r::SET_RADIO_ARD, a.raw().into(), 0, &[])
            }
            VendorRequest::SetArc(a) => {
                ControlTransfer::out(r::SET_RADIO_ARC, a.get().into(), 0, &[])
            }
            VendorRequest::AckEnable(on) => ControlTransfer::out(r::ACK_ENABLE, flag(*on), 0, &[]),
            VendorRequest::SetContCarrier(on) => {
                ControlTransfer::out(r::SET_CONT_CARRIER, flag(*on), 0, &[])
            }
            VendorRequest::StartScanChannels(s) => ControlTransfer::out(
                r::SCAN_CHANNELS,
                s.start.get().into(),
                s.stop.get().into(),
                &s.probe,
            ),
            VendorRequest::GetScanChannels => {
                ControlTransfer::input(r::SCAN_CHANNELS, MAX_TRANSFER as u16)
            }
            VendorRequest::SetMode(m) => ControlTransfer::out(r::SET_MODE, *m as u16, 0, &[]),
            VendorRequest::SetInlineMode(m) => {
                ControlTransfer::out(r::SET_INLINE_MODE, *m as u16, 0, &[])
            }
            VendorRequest::SetRadioMode(m) => {
                ControlTransfer::out(r::SET_RADIO_MODE, *m as u16, 0, &[])
            }
            VendorRequest::SetPacketLossSimulation(p) => ControlTransfer::out(
                r::SET_PACKET_LOSS_SIMULATION,
                0,
                0,
                &[p.packet_loss_percent, p.ack_loss_percent],
            ),
            VendorRequest::LaunchBootloader => {
                ControlTransfer::out(r::LAUNCH_BOOTLOADER, 0, 0, &[])
            }
        }
    }
}

/// Everything the dongle remembers between transfers that a host changes per Crazyflie.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct RadioSettings {
    pub channel: RadioChannel,
    pub rate: DataRate,
    pub address: Address,
    pub ack: bool,
    pub arc: AutoRetry,
    pub ard: Ard,
    pub power: Power,
}

impl Default for RadioSettings {
    /// What [`host_init_sequence`] leaves the dongle in.
    fn default() -> Self {
        RadioSettings {
            channel: RadioChannel::DEFAULT,
            rate: DataRate::Rate2M,
            address: Address::DEFAULT,
            ack: true,
            arc: AutoRetry::DEFAULT,
            ard: Ard::DEFAULT,
            power: Power::Dbm0,
        }
    }
}

/// Transfers in one settings change: at most one per field.
pub const MAX_SETTINGS_TRANSFERS: usize = 7;

impl RadioSettings {
    /// These settings, pointed at the Crazyflie of `uri` with acks on.
    pub fn for_uri(self, uri: &RadioUri) -> RadioSettings {
        RadioSettings {
            channel: uri.channel(),
            rate: uri.rate(),
            address: uri.address(),
            ack: true,
            ..self
        }
    }

    /// These settings, pointed at the broadcast address of `uri` with acks off.
    pub fn for_broadcast(self, uri: &BroadcastUri) -> RadioSettings {
        RadioSettings {
            channel: uri.channel(),
            rate: uri.rate(),
            address: Address::BROADCAST,
            ack: false,
            ..self
        }
    }

    /// The transfers that take a dongle in state `self` to `new`, nothing for an unchanged
    /// field. Data rate goes first: a payload-sized ARD is recomputed by the firmware on a rate
    /// change, so it need not be resent.
    pub fn diff(&self, new: &RadioSettings) -> ArrayVec<ControlTransfer, MAX_SETTINGS_TRANSFERS> {
        let mut out = ArrayVec::new();
        let mut add = |changed: bool, req: VendorRequest| {
            if changed {
                out.push(req.build());
            }
        };
        add(self.rate != new.rate, VendorRequest::SetDataRate(new.rate));
        add(
            self.channel != new.channel,
            VendorRequest::SetChannel(new.channel),
        );
        add(
            self.address != new.address,
            VendorRequest::SetAddress(new.address),
        );
        add(self.power != new.power, VendorRequest::SetPower(new.power));
        add(self.arc != new.arc, VendorRequest::SetArc(new.arc));
        add(self.ard != new.ard, VendorRequest::SetArd(new.ard));
        add(self.ack != new.ack, VendorRequest::AckEnable(new.ack));
        out
    }

    /// As [`RadioSettings::diff`], for a dongle in inline mode: channel, rate, address and ack
    /// travel in every inline frame, and setting them by control transfer would turn inline
    /// mode off, so only power, ARC and ARD are emitted.
    pub fn diff_inline(
        &self,
        new: &RadioSettings,
    ) -> ArrayVec<ControlTransfer, MAX_SETTINGS_TRANSFERS> {
        let keep = RadioSettings {
            channel: self.channel,
            rate: self.rate,
            address: self.address,
            ack: self.ack,
            ..*new
        };
        self.diff(&keep)
    }

    /// Every setting, as if the dongle's state were unknown.
    pub fn transfers(&self) -> ArrayVec<ControlTransfer, MAX_SETTINGS_TRANSFERS> {
        [
            VendorRequest::SetDataRate(self.rate),
            VendorRequest::SetChannel(self.channel),
            VendorRequest::SetAddress(self.address),
            VendorRequest::SetPower(self.power),
            VendorRequest::SetArc(self.arc),
            VendorRequest::SetArd(self.ard),
            VendorRequest::AckEnable(self.ack),
        ]
        .iter()
        .map(VendorRequest::build)
        .collect()
    }

    /// The per-frame part, for inline mode.
    pub fn inline(&self) -> InlineSettings {
        InlineSettings {
            channel: self.channel,
            rate: self.rate,
            address: self.address,
            ack: self.ack,
        }
    }
}

/// The host init sequence (cflib, link-cpp and crazyradio-rs agree): data rate 2M, channel 2,
/// continuous carrier off, address E7E7E7E7E7, power 0 dBm, ARC 3, ARD for 32-byte acks, ack
/// on. Afterwards the dongle is in [`RadioSettings::default`]. (A USB reset before, draining
/// EP 0x81, and the 2.0's radio/inline mode probes are the caller's business.)
pub fn host_init_sequence() -> ArrayVec<ControlTransfer, 8> {
    let s = RadioSettings::default();
    [
        VendorRequest::SetDataRate(s.rate),
        VendorRequest::SetChannel(s.channel),
        VendorRequest::SetContCarrier(false),
        VendorRequest::SetAddress(s.address),
        VendorRequest::SetPower(s.power),
        VendorRequest::SetArc(s.arc),
        VendorRequest::SetArd(s.ard),
        VendorRequest::AckEnable(s.ack),
    ]
    .iter()
    .map(VendorRequest::build)
    .collect()
}

/// The status byte of a legacy IN transfer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct AckStatus {
    /// Bit 0: an ack came back.
    pub acked: bool,
    /// Bit 1: received signal stronger than −64 dBm.
    pub power_detector: bool,
    /// Bits 4–7: retransmissions used.
    pub retries: u8,
}

impl AckStatus {
    pub const fn from_byte(b: u8) -> AckStatus {
        AckStatus {
            acked: b & 0x01 != 0,
            power_detector: b & 0x02 != 0,
            retries: b >> 4,
        }
    }
    pub const fn to_byte(self) -> u8 {
        (self.acked as u8) | ((self.power_detector as u8) << 1) | ((self.retries & 0x0F) << 4)
    }
}

/// A parsed legacy IN transfer.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct AckResponse {
    pub status: AckStatus,
    /// Empty unless acked.
    pub payload: Frame,
}

impl AckResponse {
    /// The IN transfer bytes (for simulated dongles and tests).
    pub fn to_bytes(&self) -> ArrayVec<u8, { MAX_ACK_PAYLOAD + 1 }> {
        let mut out = ArrayVec::new();
        out.push(self.status.to_byte());
        out.extend(self.payload.iter().copied());
        out
    }

    /// For [`crate::safelink::Safelink::handle_ack`].
    pub fn to_ack(&self) -> Ack {
        Ack {
            acked: self.status.acked,
            retries: self.status.retries,
            payload: self.payload.clone(),
        }
    }
}

impl From<&AckResponse> for Ack {
    fn from(r: &AckResponse) -> Ack {
        r.to_ack()
    }
}

/// Parse a legacy-mode IN transfer: status byte, then 0–32 ack payload bytes. A payload that
/// comes with a not-acked status is not an ack payload and is dropped.
pub fn parse_in_transfer(bytes: &[u8]) -> Result<AckResponse, UsbError> {
    let (&status, payload) = bytes.split_first().ok_or(UsbError::Empty {
        what: "IN transfer",
    })?;
    if payload.len() > MAX_ACK_PAYLOAD {
        return Err(UsbError::TooLong {
            what: "ack payload",
            len: payload.len(),
            max: MAX_ACK_PAYLOAD,
        });
    }
    let status = AckStatus::from_byte(status);
    let payload = if status.acked {
        payload.iter().copied().collect()
    } else {
        Frame::new()
    };
    Ok(AckResponse { status, payload })
}

/// The per-frame settings of an inline-mode OUT frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct InlineSettings {
    pub channel: RadioChannel,
    pub rate: DataRate,
    pub address: Address,
    pub ack: bool,
}

const INLINE_RATE_MASK: u8 = 0x03;
const INLINE_ACK: u8 = 0x10;

/// An inline-mode OUT frame: `[total_len, flags, channel, addr0..addr4, payload]`, flags bits
/// 0–1 the data rate and bit 4 ack enable. The payload is 0–32 bytes. 250K and channels above
/// 100 are encoded faithfully; the Crazyradio 2.0 answers them with the invalid-settings flag.
pub fn encode_inline(
    settings: &InlineSettings,
    payload: &[u8],
) -> Result<ArrayVec<u8, MAX_TRANSFER>, UsbError> {
    if payload.len() > MAX_PACKET {
        return Err(UsbError::TooLong {
            what: "inline payload",
            len: payload.len(),
            max: MAX_PACKET,
        });
    }
    let mut out = ArrayVec::new();
    // Cannot truncate: 8 + 32 < 64.
    out.push((INLINE_HEADER_LEN + payload.len()) as u8);
    out.push(settings.rate as u8 | if settings.ack { INLINE_ACK } else { 0 });
    out.push(settings.channel.get());
    out.extend(settings.address.to_bytes());
    out.extend(payload.iter().copied());
    Ok(out)
}

/// The inverse of [`encode_inline`] (what a simulated dongle reads).
pub fn decode_inline_request(bytes: &[u8]) -> Result<(InlineSettings, Frame), UsbError> {
    let what = "inline frame";
    let &len = bytes.first().ok_or(UsbError::Empty { what })?;
    let max = INLINE_HEADER_LEN + MAX_PACKET;
    if bytes.len() > max {
        return Err(UsbError::TooLong {
            what,
            len: bytes.len(),
            max,
        });
    }
    let [_, flags, channel, a0, a1, a2, a3, a4, payload @ ..] = bytes else {
        return Err(UsbError::TooShort {
            what,
            len: bytes.len(),
            min: INLINE_HEADER_LEN,
        });
    };
    if usize::from(len) != bytes.len() {
        return Err(UsbError::LengthMismatch {
            declared: len.into(),
            actual: bytes.len(),
        });
    }
    if flags & !(INLINE_RATE_MASK | INLINE_ACK) != 0 {
        return Err(UsbError::Invalid {
            what: "inline flags",
            value: (*flags).into(),
        });
    }
    let rate =
        DataRate::from_wvalue((flags & INLINE_RATE_MASK).into()).ok_or(UsbError::Invalid {
            what: "inline data rate",
            value: (flags & INLINE_RATE_MASK).into(),
        })?;
    let channel = RadioChannel::new(*channel).ok_or(UsbError::Invalid {
        what: "radio channel",
        value: (*channel).into(),
    })?;
    let settings = InlineSettings {
        channel,
        rate,
        address: Address::from_bytes([*a0, *a1, *a2, *a3, *a4]),
        ack: flags & INLINE_ACK != 0,
    };
    Ok((settings, payload.iter().copied().collect()))
}

/// The status byte of an inline-mode IN response.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct InlineStatus {
    /// Bit 0.
    pub acked: bool,
    /// Bit 1: strong signal (the 2.0's doc words this bit inverted relative to its code; this
    /// follows the code, as the reference does).
    pub strong_signal: bool,
    /// Bit 2: the frame's settings were refused (250K, channel > 100).
    pub invalid_settings: bool,
    /// Bits 4–7.
    pub retries: u8,
}

impl InlineStatus {
    pub const fn from_byte(b: u8) -> InlineStatus {
        InlineStatus {
            acked: b & 0x01 != 0,
            strong_signal: b & 0x02 != 0,
            invalid_settings: b & 0x04 != 0,
            retries: b >> 4,
        }
    }
    pub const fn to_byte(self) -> u8 {
        (self.acked as u8)
            | ((self.strong_signal as u8) << 1)
            | ((self.invalid_settings as u8) << 2)
            | ((self.retries & 0x0F) << 4)
    }
}

/// A parsed inline-mode IN response.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct InlineResponse {
    pub status: InlineStatus,
    /// |dBm| of the ack (60 ⇒ −60 dBm): mode 2 only, and only when acked.
    pub rssi_dbm: Option<u8>,
    /// Empty unless acked.
    pub payload: Frame,
}

impl InlineResponse {
    /// For [`crate::safelink::Safelink::handle_ack`].
    pub fn to_ack(&self) -> Ack {
        Ack {
            acked: self.status.acked,
            retries: self.status.retries,
            payload: self.payload.clone(),
        }
    }
}

/// Parse an inline-mode IN response: mode 1 `[len, status, payload…]`, mode 2
/// `[len, status, rssi, payload…]`, `len` counting the whole response. The dongle always
/// answers in inline mode, acked or not.
pub fn decode_inline_response(bytes: &[u8], mode: InlineMode) -> Result<InlineResponse, UsbError> {
    let what = "inline response";
    let header = mode.response_header_len();
    if header == 0 {
        return Err(UsbError::Invalid {
            what: "inline mode (off) for an inline response",
            value: 0,
        });
    }
    let &len = bytes.first().ok_or(UsbError::Empty { what })?;
    if bytes.len() > header + MAX_ACK_PAYLOAD {
        return Err(UsbError::TooLong {
            what,
            len: bytes.len(),
            max: header + MAX_ACK_PAYLOAD,
        });
    }
    if bytes.len() < header {
        return Err(UsbError::TooShort {
            what,
            len: bytes.len(),
            min: header,
        });
    }
    if usize::from(len) != bytes.len() {
        return Err(UsbError::LengthMismatch {
            declared: len.into(),
            actual: bytes.len(),
        });
    }
    let status = InlineStatus::from_byte(bytes.get(1).copied().unwrap_or_default());
    if status.invalid_settings {
        return Err(UsbError::InvalidSettings);
    }
    let rssi = match mode {
        InlineMode::OnWithRssi => bytes.get(2).copied(),
        _ => None,
    };
    let payload = bytes.get(header..).unwrap_or_default();
    Ok(if status.acked {
        InlineResponse {
            status,
            rssi_dbm: rssi,
            payload: payload.iter().copied().collect(),
        }
    } else {
        InlineResponse {
            status,
            rssi_dbm: None,
            payload: Frame::new(),
        }
    })
}

/// The inverse of [`decode_inline_response`] (what a simulated dongle writes). A missing RSSI
/// in mode 2 is written as 0.
pub fn encode_inline_response(
    resp: &InlineResponse,
    mode: InlineMode,
) -> Result<ArrayVec<u8, MAX_TRANSFER>, UsbError> {
    let header = mode.response_header_len();
    if header == 0 {
        return Err(UsbError::Invalid {
            what: "inline mode (off) for an inline response",
            value: 0,
        });
    }
    let payload: &[u8] = if resp.status.acked {
        &resp.payload
    } else {
        &[]
    };
    let mut out = ArrayVec::new();
    // Cannot truncate: 3 + 32 < 64.
    out.push((header + payload.len()) as u8);
    out.push(resp.status.to_byte());
    if mode == InlineMode::OnWithRssi {
        out.push(resp.rssi_dbm.unwrap_or(0));
    }
    out.extend(payload.iter().copied());
    Ok(out)
}

/// One no-ack broadcast packet as a bulk OUT transfer (ack must be off; 1–32 bytes; nothing
/// comes back).
pub fn frame_broadcast(packet: &[u8]) -> Result<ArrayVec<u8, MAX_TRANSFER>, UsbError> {
    check_broadcast_packet(packet)?;
    Ok(packet.iter().copied().collect())
}

/// Two no-ack broadcast packets in one bulk OUT transfer. With ack off the dongle splits a
/// transfer of more than 32 bytes into two equal halves and sends each as a packet, so both
/// packets must have the same length, 17–32 bytes. Unequal lengths are rejected rather than
/// padded: padding would change the CRTP payload length the Crazyflie sees (Crazyswarm pairs
/// equal-length packed-position packets). Shorter pairs are rejected too: their 32-or-fewer
/// bytes would go out as one packet; send them with [`frame_broadcast`] instead.
pub fn frame_broadcast_pair(a: &[u8], b: &[u8]) -> Result<ArrayVec<u8, MAX_TRANSFER>, UsbError> {
    check_broadcast_packet(a)?;
    check_broadcast_packet(b)?;
    if a.len() != b.len() {
        return Err(UsbError::BroadcastLengthMismatch {
            a: a.len(),
            b: b.len(),
        });
    }
    if a.len() * 2 <= MAX_PACKET {
        return Err(UsbError::BroadcastPairTooShort { len: a.len() });
    }
    Ok(a.iter().chain(b).copied().collect())
}

/// What a dongle with ack off puts on the air for one bulk OUT transfer: the transfer itself
/// if ≤ 32 bytes, else its two halves (for simulated dongles and tests).
pub fn split_broadcast_transfer(bytes: &[u8]) -> Result<ArrayVec<Frame, 2>, UsbError> {
    let what = "broadcast transfer";
    if bytes.is_empty() {
        return Err(UsbError::Empty { what });
    }
    if bytes.len() > MAX_TRANSFER {
        return Err(UsbError::TooLong {
            what,
            len: bytes.len(),
            max: MAX_TRANSFER,
        });
    }
    let mut out = ArrayVec::new();
    if bytes.len() <= MAX_PACKET {
        out.push(bytes.iter().copied().collect());
    } else {
        if !bytes.len().is_multiple_of(2) {
            return Err(UsbError::Invalid {
                what: "broadcast transfer length (odd, cannot split in halves)",
                value: bytes.len() as u32,
            });
        }
        let (a, b) = bytes.split_at(bytes.len() / 2);
        out.push(a.iter().copied().collect());
        out.push(b.iter().copied().collect());
    }
    Ok(out)
}

fn check_broadcast_packet(p: &[u8]) -> Result<(), UsbError> {
    let what = "broadcast packet";
    if p.is_empty() {
        Err(UsbError::Empty { what })
    } else if p.len() > MAX_PACKET {
        Err(UsbError::TooLong {
            what,
            len: p.len(),
            max: MAX_PACKET,
        })
    } else {
        Ok(())
    }
}

/// Parse the IN data of [`VendorRequest::GetScanChannels`]: one byte per channel that acked.
/// A full 64-byte answer means "none" (crazyradio-firmware issue #9).
pub fn parse_scan_channels(bytes: &[u8]) -> Result<ArrayVec<RadioChannel, 63>, UsbError> {
    if bytes.len() > MAX_TRANSFER {
        return Err(UsbError::TooLong {
            what: "scan result",
            len: bytes.len(),
            max: MAX_TRANSFER,
        });
    }
    let mut out = ArrayVec::new();
    if bytes.len() == MAX_TRANSFER {
        return Ok(out);
    }
    for &b in bytes {
        let ch = RadioChannel::new(b).ok_or(UsbError::Invalid {
            what: "scanned channel",
            value: b.into(),
        })?;
        // Cannot overflow: at most 63 bytes here.
        let _ = out.try_push(ch);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    const CR2: FirmwareVersion = FirmwareVersion::from_bcd_device(0x0504);
    const PA: FirmwareVersion = FirmwareVersion::from_bcd_device(0x0054);

    fn ch(n: u8) -> RadioChannel {
        RadioChannel::new(n).expect("valid channel")
    }

    fn tr(rt: u8, req: u8, value: u16, index: u16, data: &[u8]) -> ControlTransfer {
        ControlTransfer {
            request_type: rt,
            request: req,
            value,
            index,
            data: data.iter().copied().collect(),
            read_len: 0,
        }
    }

    #[test]
    fn vendor_request_table() {
        let cases: Vec<(VendorRequest, ControlTransfer)> = vec![
            (
                VendorRequest::SetChannel(ch(80)),
                tr(0x40, 0x01, 80, 0, &[]),
            ),
            (
                VendorRequest::SetAddress(Address::new(0xE7E7E7E701).expect("40 bits")),
                tr(0x40, 0x02, 0, 0, &[0xE7, 0xE7, 0xE7, 0xE7, 0x01]),
            ),
            (
                VendorRequest::SetDataRate(DataRate::Rate250K),
                tr(0x40, 0x03, 0, 0, &[]),
            ),
            (
                VendorRequest::SetDataRate(DataRate::Rate2M),
                tr(0x40, 0x03, 2, 0, &[]),
            ),
            (
                VendorRequest::SetPower(Power::Dbm0),
                tr(0x40, 0x04, 3, 0, &[]),
            ),
            (
                VendorRequest::SetArd(Ard::DEFAULT),
                tr(0x40, 0x05, 0xA0, 0, &[]),
            ),
            (
                VendorRequest::SetArd(Ard::wait_steps(3).expect("0-15")),
                tr(0x40, 0x05, 3, 0, &[]),
            ),
            (
                VendorRequest::SetArc(AutoRetry::DEFAULT),
                tr(0x40, 0x06, 3, 0, &[]),
            ),
            (VendorRequest::AckEnable(true), tr(0x40, 0x10, 1, 0, &[])),
            (VendorRequest::AckEnable(false), tr(0x40, 0x10, 0, 0, &[])),
            (
                VendorRequest::SetContCarrier(false),
                tr(0x40, 0x20, 0, 0, &[]),
            ),
            (
                VendorRequest::StartScanChannels(
                    ScanChannels::new(ch(0), ch(125), &[0xFF]).expect("valid scan"),
                ),
                tr(0x40, 0x21, 0, 125, &[0xFF]),
            ),
            (
                VendorRequest::SetMode(DongleMode::Prx),
                tr(0x40, 0x22, 2, 0, &[]),
            ),
            (
                VendorRequest::SetInlineMode(InlineMode::OnWithRssi),
                tr(0x40, 0x23, 2, 0, &[]),
            ),
            (
                VendorRequest::SetRadioMode(RadioMode::Normal),
                tr(0x40, 0x24, 0, 0, &[]),
            ),
            (
                VendorRequest::SetPacketLossSimulation(PacketLoss::new(10, 20).expect("%")),
                tr(0x40, 0x30, 0, 0, &[10, 20]),
            ),
            (VendorRequest::LaunchBootloader, tr(0x40, 0xFF, 0, 0, &[])),
        ];
        for (req, want) in cases {
            assert_eq!(req.to_transfer(CR2), Ok(want), "{req:?}");
        }
        let get = VendorRequest::GetScanChannels
            .to_transfer(PA)
            .expect("PA 0.54 scans");
        assert!(get.is_in());
        assert_eq!(
            (get.request_type, get.request, get.read_len),
            (0xC0, 0x21, 64)
        );
    }

    #[test]
    fn version_gated_requests() {
        let loss = VendorRequest::SetPacketLossSimulation(PacketLoss::new(1, 1).expect("%"));
        for fw in [
            PA,
            FirmwareVersion::from_bcd_device(0x9955),
            FirmwareVersion::from_bcd_device(0x0402),
        ] {
            assert!(
                matches!(loss.to_transfer(fw), Err(UsbError::Unsupported { .. })),
                "{fw}"
            );
        }
        assert!(loss.to_transfer(CR2).is_ok());
        let inline = VendorRequest::SetInlineMode(InlineMode::On);
        assert!(inline.to_transfer(PA).is_err());
        assert!(inline
            .to_transfer(FirmwareVersion::from_bcd_device(0x0302))
            .is_err());
        let old = FirmwareVersion::from_bcd_device(0x0040);
        assert!(VendorRequest::GetScanChannels.to_transfer(old).is_err());
        assert!(VendorRequest::SetChannel(ch(2)).to_transfer(old).is_ok());
    }

    #[test]
    fn versions() {
        let v = |b| FirmwareVersion::from_bcd_device(b);
        assert_eq!(
            v(0x0029).check(),
            Err(UsbError::UnsupportedFirmware(v(0x0029)))
        );
        assert_eq!(v(0x0030).check(), Ok(VersionCheck::Outdated));
        assert_eq!(v(0x0039).check(), Ok(VersionCheck::Outdated));
        assert_eq!(v(0x0040).check(), Ok(VersionCheck::Supported));
        assert_eq!(CR2.check(), Ok(VersionCheck::Supported));
        for known in [0x0054, 0x0099, 0x9955, 0x0100, 0x0302, 0x0599] {
            assert!(v(known).check().is_ok(), "{known:#06x}");
        }
        // Not BCD, a 99.xx that is not the PA's development build, a future major version.
        for unknown in [
            0x005A, 0x00F0, 0x0A00, 0x9954, 0x9999, 0x0600, 0x1000, 0x9855,
        ] {
            let err = v(unknown).check().expect_err("unknown");
            assert_eq!(err, UsbError::UnknownFirmware(v(unknown)), "{unknown:#06x}");
            let msg = err.to_string();
            assert!(msg.contains("unknown") && msg.contains("5.x"), "{msg}");
        }
        assert_eq!(CR2.to_string(), "5.4");
        assert_eq!(PA.to_string(), "0.54");
        assert_eq!(v(0x9955).to_string(), "99.55");

        assert!(v(0x9955).capabilities().broadcast);
        assert!(!v(0x9954).capabilities().broadcast);
        assert!(!PA.capabilities().broadcast);
        assert!(!v(0x0301).capabilities().broadcast);
        assert!(v(0x0302).capabilities().broadcast);
        assert!(CR2.capabilities().broadcast);
        assert!(CR2.capabilities().inline_mode);
        assert!(!v(0x0402).capabilities().inline_mode);
        assert!(!v(0x9955).capabilities().inline_mode);
        assert!(!CR2.capabilities().rate_250k && PA.capabilities().rate_250k);
        assert_eq!(CR2.capabilities().max_tx_channel, 100);
    }

    #[test]
    fn ard_forms() {
        assert_eq!(
            Ard::wait_steps(0).and_then(Ard::wait),
            Some(Duration::from_micros(250))
        );
        assert_eq!(
            Ard::wait_steps(15).and_then(Ard::wait),
            Some(Duration::from_micros(4000))
        );
        assert_eq!(Ard::wait_steps(16), None);
        assert_eq!(
            Ard::at_least(Duration::from_micros(600)).map(Ard::raw),
            Some(2)
        );
        assert_eq!(Ard::at_least(Duration::ZERO).map(Ard::raw), Some(0));
        assert_eq!(Ard::at_least(Duration::from_micros(4001)), None);
        assert_eq!(Ard::for_ack_payload(32), Some(Ard::DEFAULT));
        assert_eq!(Ard::for_ack_payload(33), None);
        assert_eq!(Ard::DEFAULT.ack_payload_len(), Some(32));
        assert_eq!(Ard::from_raw(0x10), None);
        assert_eq!(Ard::from_raw(0xA1), None);
        assert_eq!(AutoRetry::new(16), None);
    }

    #[test]
    fn init_sequence() {
        let seq = host_init_sequence();
        let summary: Vec<(u8, u16, &[u8])> = seq
            .iter()
            .map(|t| (t.request, t.value, t.data.as_slice()))
            .collect();
        assert_eq!(
            summary,
            vec![
                (0x03, 2, &[][..]),
                (0x01, 2, &[]),
                (0x20, 0, &[]),
                (0x02, 0, &[0xE7; 5]),
                (0x04, 3, &[]),
                (0x06, 3, &[]),
                (0x05, 0xA0, &[]),
                (0x10, 1, &[]),
            ]
        );
        assert!(seq
            .iter()
            .all(|t| t.request_type == REQUEST_TYPE_OUT && t.index == 0));
    }

    #[test]
    fn settings_cache_diff() {
        let s = RadioSettings::default();
        assert!(s.diff(&s).is_empty());
        let uri = match "radio://0/80/2M/E7E7E7E701".parse() {
            Ok(crate::uri::Uri::Radio(r)) => r,
            other => panic!("{other:?}"),
        };
        let cf1 = s.for_uri(&uri);
        let d = s.diff(&cf1);
        let reqs: Vec<u8> = d.iter().map(|t| t.request).collect();
        assert_eq!(reqs, vec![0x01, 0x02]);
        // Same channel, next Crazyflie: only the address.
        let mut cf2 = cf1;
        cf2.address = Address::new(0xE7E7E7E702).expect("40 bits");
        let d = cf1.diff(&cf2);
        assert_eq!(d.len(), 1);
        assert_eq!(
            d.first().map(|t| t.data.as_slice()),
            Some(&[0xE7, 0xE7, 0xE7, 0xE7, 0x02][..])
        );
        // Broadcast: address and ack off.
        let bc = match "radiobroadcast://0/80/2M".parse() {
            Ok(crate::uri::Uri::RadioBroadcast(b)) => b,
            other => panic!("{other:?}"),
        };
        let d = cf2.diff(&cf2.for_broadcast(&bc));
        let got: Vec<(u8, u16)> = d.iter().map(|t| (t.request, t.value)).collect();
        assert_eq!(got, vec![(0x02, 0), (0x10, 0)]);
        // Everything changes: rate first, ack last.
        let all = RadioSettings {
            channel: ch(100),
            rate: DataRate::Rate1M,
            address: Address::BROADCAST,
            ack: false,
            arc: AutoRetry::SCAN,
            ard: Ard::wait_steps(1).expect("0-15"),
            power: Power::Neg6Dbm,
        };
        let reqs: Vec<u8> = s.diff(&all).iter().map(|t| t.request).collect();
        assert_eq!(reqs, vec![0x03, 0x01, 0x02, 0x04, 0x06, 0x05, 0x10]);
        assert_eq!(all.transfers().len(), 7);
        // Inline mode: per-frame fields never go to EP0.
        let reqs: Vec<u8> = s.diff_inline(&all).iter().map(|t| t.request).collect();
        assert_eq!(reqs, vec![0x04, 0x06, 0x05]);
    }

    #[test]
    fn legacy_in_transfers() {
        // Acked after 2 retries, strong signal, 3-byte payload.
        let r = parse_in_transfer(&[0x23, 0xFF, 0x05, 0x01]).expect("valid");
        assert_eq!(
            r.status,
            AckStatus {
                acked: true,
                power_detector: true,
                retries: 2
            }
        );
        assert_eq!(r.payload.as_slice(), &[0xFF, 0x05, 0x01]);
        assert_eq!(r.to_bytes().as_slice(), &[0x23, 0xFF, 0x05, 0x01]);
        let ack = r.to_ack();
        assert!(ack.acked && ack.retries == 2);
        // Not acked: only the status byte matters.
        let r = parse_in_transfer(&[0x30, 0x99]).expect("valid");
        assert!(!r.status.acked && r.payload.is_empty());
        assert_eq!(
            parse_in_transfer(&[]),
            Err(UsbError::Empty {
                what: "IN transfer"
            })
        );
        assert!(matches!(
            parse_in_transfer(&[1; 34]),
            Err(UsbError::TooLong { len: 33, .. })
        ));
        assert!(parse_in_transfer(&[1; 33]).is_ok());
    }

    #[test]
    fn inline_golden() {
        let s = InlineSettings {
            channel: ch(80),
            rate: DataRate::Rate2M,
            address: Address::new(0xE7E7E7E701).expect("40 bits"),
            ack: true,
        };
        let f = encode_inline(&s, &[0x3C, 1, 2]).expect("fits");
        assert_eq!(
            f.as_slice(),
            &[11, 0x12, 80, 0xE7, 0xE7, 0xE7, 0xE7, 0x01, 0x3C, 1, 2]
        );
        assert!(encode_inline(&s, &[0; 33]).is_err());

        let r = decode_inline_response(&[5, 0x11, 0x50, 0xAB, 0xCD], InlineMode::On).expect("ok");
        assert!(r.status.acked && r.status.retries == 1 && r.rssi_dbm.is_none());
        assert_eq!(r.payload.as_slice(), &[0x50, 0xAB, 0xCD]);
        let r = decode_inline_response(&[4, 0x03, 60, 0xF3], InlineMode::OnWithRssi).expect("ok");
        assert_eq!((r.rssi_dbm, r.status.strong_signal), (Some(60), true));
        assert_eq!(r.payload.as_slice(), &[0xF3]);
        // Not acked: no payload, no RSSI.
        let r = decode_inline_response(&[3, 0xF0, 0], InlineMode::OnWithRssi).expect("ok");
        assert!(!r.status.acked && r.rssi_dbm.is_none() && r.status.retries == 15);
        assert_eq!(
            decode_inline_response(&[2, 0x04], InlineMode::On),
            Err(UsbError::InvalidSettings)
        );
        assert_eq!(
            decode_inline_response(&[3, 0x01], InlineMode::On),
            Err(UsbError::LengthMismatch {
                declared: 3,
                actual: 2
            })
        );
        assert!(matches!(
            decode_inline_response(&[2, 0x01], InlineMode::OnWithRssi),
            Err(UsbError::TooShort { .. })
        ));
        assert!(decode_inline_response(&[], InlineMode::On).is_err());
        assert!(decode_inline_response(&[2, 1], InlineMode::Off).is_err());
    }

    #[test]
    fn broadcast_framing() {
        let a = [0x60u8; 20];
        let b = [0x61u8; 20];
        let t = frame_broadcast_pair(&a, &b).expect("pair");
        assert_eq!(t.len(), 40);
        let halves = split_broadcast_transfer(&t).expect("split");
        assert_eq!(halves.len(), 2);
        assert_eq!(halves.first().map(|h| h.as_slice()), Some(&a[..]));
        assert_eq!(halves.get(1).map(|h| h.as_slice()), Some(&b[..]));
        assert_eq!(
            frame_broadcast_pair(&a, &b[..19]),
            Err(UsbError::BroadcastLengthMismatch { a: 20, b: 19 })
        );
        assert_eq!(
            frame_broadcast_pair(&a[..16], &b[..16]),
            Err(UsbError::BroadcastPairTooShort { len: 16 })
        );
        assert!(frame_broadcast_pair(&[0; 32], &[0; 32]).is_ok_and(|t| t.len() == 64));
        assert!(frame_broadcast_pair(&[0; 33], &[0; 33]).is_err());
        assert_eq!(frame_broadcast(&[0x60; 7]).map(|t| t.len()), Ok(7));
        assert!(frame_broadcast(&[]).is_err());
        assert!(frame_broadcast(&[0; 33]).is_err());
        assert_eq!(split_broadcast_transfer(&[0; 16]).map(|h| h.len()), Ok(1));
    }

    #[test]
    fn scan_results() {
        let r = parse_scan_channels(&[2, 80, 125]).expect("valid");
        assert_eq!(
            r.iter().map(|c| c.get()).collect::<Vec<_>>(),
            vec![2, 80, 125]
        );
        assert_eq!(parse_scan_channels(&[]).map(|r| r.len()), Ok(0));
        assert_eq!(parse_scan_channels(&[7; 64]).map(|r| r.len()), Ok(0));
        assert_eq!(parse_scan_channels(&[7; 63]).map(|r| r.len()), Ok(63));
        assert!(parse_scan_channels(&[126]).is_err());
        assert!(parse_scan_channels(&[0; 65]).is_err());
        assert!(ScanChannels::new(ch(10), ch(5), &[0xFF]).is_err());
        assert!(ScanChannels::new(ch(0), ch(5), &[]).is_err());
    }

    #[cfg(feature = "serde")]
    #[test]
    fn settings_serde() {
        let s = RadioSettings::default();
        let j = serde_json::to_string(&s).expect("ser");
        assert_eq!(
            j,
            r#"{"channel":2,"rate":"2M","address":"E7E7E7E7E7","ack":true,"arc":3,"ard":160,"power":"dbm0"}"#
        );
        assert_eq!(serde_json::from_str::<RadioSettings>(&j).ok(), Some(s));
        let bad = j.replace(r#""arc":3"#, r#""arc":16"#);
        assert!(serde_json::from_str::<RadioSettings>(&bad).is_err());
        let bad = j.replace(r#""ard":160"#, r#""ard":161"#);
        assert!(serde_json::from_str::<RadioSettings>(&bad).is_err());
    }

    fn arb_inline_settings() -> impl Strategy<Value = InlineSettings> {
        (0u8..=125, 0u16..3, 0..=Address::MAX, any::<bool>()).prop_map(|(c, r, a, ack)| {
            InlineSettings {
                channel: ch(c),
                rate: DataRate::from_wvalue(r).expect("0-2"),
                address: Address::new(a).expect("40 bits"),
                ack,
            }
        })
    }

    proptest! {
        #[test]
        fn inline_request_round_trip(
            s in arb_inline_settings(),
            payload in prop::collection::vec(any::<u8>(), 0..=32),
        ) {
            let f = encode_inline(&s, &payload).expect("fits");
            let (s2, p2) = decode_inline_request(&f).expect("decodes");
            prop_assert_eq!(s2, s);
            prop_assert_eq!(p2.as_slice(), payload.as_slice());
        }

        #[test]
        fn inline_response_round_trip(
            acked in any::<bool>(),
            strong in any::<bool>(),
            retries in 0u8..16,
            rssi in any::<u8>(),
            payload in prop::collection::vec(any::<u8>(), 0..=32),
            with_rssi in any::<bool>(),
        ) {
            let mode = if with_rssi { InlineMode::OnWithRssi } else { InlineMode::On };
            let resp = InlineResponse {
                status: InlineStatus { acked, strong_signal: strong, invalid_settings: false, retries },
                rssi_dbm: (acked && with_rssi).then_some(rssi),
                payload: if acked { payload.iter().copied().collect() } else { Frame::new() },
            };
            let bytes = encode_inline_response(&resp, mode).expect("encodes");
            prop_assert_eq!(decode_inline_response(&bytes, mode), Ok(resp));
        }

        #[test]
        fn legacy_round_trip(status in any::<u8>(), payload in prop::collection::vec(any::<u8>(), 0..=32)) {
            let mut bytes = vec![status & 0xF3];
            bytes.extend(&payload);
            let r = parse_in_transfer(&bytes).expect("valid");
            if r.status.acked {
                let out = r.to_bytes();
                prop_assert_eq!(out.as_slice(), bytes.as_slice());
            }
            prop_assert_eq!(AckStatus::from_byte(status & 0xF3).to_byte(), status & 0xF3);
        }

        #[test]
        fn parsers_never_panic(bytes in prop::collection::vec(any::<u8>(), 0..80)) {
            let _ = parse_in_transfer(&bytes);
            let _ = decode_inline_request(&bytes);
            for mode in [InlineMode::Off, InlineMode::On, InlineMode::OnWithRssi] {
                if let Ok(r) = decode_inline_response(&bytes, mode) {
                    prop_assert!(r.payload.len() <= MAX_ACK_PAYLOAD);
                }
            }
            let _ = parse_scan_channels(&bytes);
            let _ = split_broadcast_transfer(&bytes);
            let half = bytes.len() / 2;
            let _ = frame_broadcast_pair(&bytes[..half], &bytes[half..]);
            let _ = frame_broadcast(&bytes);
        }
    }
}
