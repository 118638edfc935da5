//! The radio layer: what a per-radio scheduler can ask of one Crazyradio.
//!
//! # Shape
//! ```text
//!  scheduler task ──(&mut R: Radio, async)──▶ RadioHandle ──bounded mpsc──▶ radio OS thread
//!                                                 ▲                           │ owns Crazyradio<D>
//!                                                 └──────── oneshot reply ────┘ (D: UsbDevice)
//! ```
//! - [`Radio`] is **async**, because the scheduler is a tokio task and because the simulated
//!   backend (later) charges each exchange its air time with `tokio::time::sleep`, which only
//!   works in virtual time if the backend itself is async. The real backend's implementation is
//!   [`RadioHandle`].
//! - [`Crazyradio`] is the **blocking** driver: it speaks to a [`UsbDevice`] with the framing of
//!   `crtp::usb`, caches the dongle's settings so that a control transfer is spent only on a
//!   change, and keeps statistics. It knows nothing of threads or tokio.
//! - [`RadioThread`] puts one `Crazyradio` on its own OS thread (libusb calls block for up to
//!   their timeout) and hands out the [`RadioHandle`]. The command queue is bounded
//!   ([`COMMAND_QUEUE_CAPACITY`]); when it is full the caller waits. Commands are never dropped.
//! - [`UsbDevice`] is the handful of rusb operations the driver needs, implemented for
//!   `rusb::DeviceHandle` ([`usb_backend`]) and, with `cfg(test)` or the `test-util` feature
//!   only, by `fake::FakeCrazyradio`, which behaves like the dongle firmware so that everything
//!   above it is tested without hardware.
//!
//! The radio is half-duplex and the dongle is always the transmitter: every downlink byte
//! arrives in the ack of something the host sent. So the one primitive is
//! [`Radio::exchange`]: send a packet to a Crazyflie, get its ack (or the lack of one) back.

pub mod budget;
pub mod crazyradio;
#[cfg(any(test, feature = "test-util"))]
pub mod fake;
#[cfg(any(test, feature = "test-util"))]
pub mod fake_air;
pub mod sim;
pub mod thread;
pub mod udp;
pub mod usb_backend;

use core::future::Future;

use crtp::safelink::{Ack, Frame};
use crtp::uri::{Address, BroadcastUri, DataRate, Dongle, RadioChannel, RadioUri};
use crtp::usb::{AckResponse, Ard, AutoRetry, FirmwareVersion, Power, RadioSettings, UsbError};

pub use crazyradio::{Crazyradio, OpenConfig, UsbTimeouts};
pub use thread::{RadioHandle, RadioThread, ThreadExit, COMMAND_QUEUE_CAPACITY};
pub use usb_backend::{list_dongles, open_crazyradio, open_dongle, DongleInfo, UsbDevice};

/// The udev rule this crate ships, compiled in, so an installed binary can install it
/// (`radiod --print-udev-rule`) without the source tree.
pub const UDEV_RULE: &str = include_str!("../../udev/99-crazyradio.rules");

/// The shell command that installs the rule from the binary and makes udev apply it.
pub const UDEV_RULE_INSTALL: &str = "radiod --print-udev-rule | sudo tee \
    /etc/udev/rules.d/99-crazyradio.rules >/dev/null && sudo udevadm control --reload-rules && \
    sudo udevadm trigger";

/// Everything that can go wrong talking to a Crazyradio.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum RadioError {
    /// No dongle matches the request.
    #[error(
        "no Crazyradio {wanted} found ({found} Crazyradio dongle(s) on the bus, VID:PID 1915:7777)"
    )]
    NotFound { wanted: String, found: usize },
    /// The OS would not let us open the dongle: almost always a missing udev rule.
    #[error(
        "permission denied opening Crazyradio {device}: install the udev rule \
         (`{UDEV_RULE_INSTALL}`, be in group plugdev) and replug the dongle"
    )]
    PermissionDenied { device: String },
    /// Another process (cfclient, a second radiod) has the dongle open.
    #[error("Crazyradio {device} is in use by another program")]
    Busy { device: String },
    /// The dongle went away (unplugged, or reset into something else). The radio thread exits
    /// after reporting this; every later command gets it too, until [`Radio::reopen`].
    #[error("Crazyradio disconnected")]
    Disconnected,
    /// A USB transfer did not complete in time.
    #[error("USB transfer timed out")]
    Timeout,
    /// Firmware too old to use at all (older than 0.3).
    #[error("Crazyradio firmware {0} is too old: 0.3 or newer is needed")]
    UnsupportedFirmware(FirmwareVersion),
    /// Something this dongle's firmware cannot do (broadcast on a PA before 99.55, a firmware
    /// scan before 0.5, …).
    #[error("{what} is not supported by Crazyradio firmware {version}")]
    Unsupported {
        what: &'static str,
        version: FirmwareVersion,
    },
    /// Settings this dongle cannot transmit with (a Crazyradio 2.0 on 250K or above channel
    /// 100), refused before any transfer, or reported by the dongle in inline mode.
    #[error("the Crazyradio cannot transmit on channel {channel} at {rate}")]
    InvalidSettings {
        channel: RadioChannel,
        rate: DataRate,
    },
    /// A packet or a dongle reply that `crtp::usb` refuses (empty packet, malformed IN data).
    #[error("Crazyradio framing: {0}")]
    Framing(UsbError),
    /// Any other libusb error.
    #[error("USB error: {0}")]
    Usb(rusb::Error),
    /// The OS could not start the radio thread.
    #[error("could not start the radio thread: {0}")]
    ThreadSpawn(String),
}

impl RadioError {
    /// A libusb error, with the three that mean something to us given their own variant.
    /// `device` names the dongle for the permission message.
    pub fn from_usb(e: rusb::Error, device: &str) -> RadioError {
        match e {
            // NotFound is what libusb reports for a handle whose device re-enumerated (after a
            // reset, for instance): the handle is as good as unplugged.
            rusb::Error::NoDevice | rusb::Error::NotFound => RadioError::Disconnected,
            rusb::Error::Access => RadioError::PermissionDenied {
                device: device.to_owned(),
            },
            rusb::Error::Busy => RadioError::Busy {
                device: device.to_owned(),
            },
            rusb::Error::Timeout => RadioError::Timeout,
            other => RadioError::Usb(other),
        }
    }

    /// After this error the dongle is gone and the radio thread stops: only a
    /// [`Radio::reopen`] brings it back.
    pub fn is_fatal(&self) -> bool {
        matches!(self, RadioError::Disconnected)
    }

    /// A USB error that may pass if the transfer is tried again: a timeout, a stall (pipe), an
    /// overflow, an I/O error or an interrupted call. The scheduler retries these a bounded
    /// number of times and treats a run of them as an unplug (`scheduler::task`).
    pub fn is_transient(&self) -> bool {
        matches!(
            self,
            RadioError::Timeout
                | RadioError::Usb(
                    rusb::Error::Pipe
                        | rusb::Error::Overflow
                        | rusb::Error::Io
                        | rusb::Error::Interrupted
                )
        )
    }
}

/// One Crazyflie on the air: where a unicast exchange goes (acks always on).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Target {
    pub channel: RadioChannel,
    pub rate: DataRate,
    pub address: Address,
}

impl From<&RadioUri> for Target {
    fn from(uri: &RadioUri) -> Target {
        Target {
            channel: uri.channel(),
            rate: uri.rate(),
            address: uri.address(),
        }
    }
}

/// A channel and rate for no-ack broadcast (address 0xFFE7E7E7E7, which every Crazyflie
/// listens on besides its own).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct BroadcastTarget {
    pub channel: RadioChannel,
    pub rate: DataRate,
}

impl From<&BroadcastUri> for BroadcastTarget {
    fn from(uri: &BroadcastUri) -> BroadcastTarget {
        BroadcastTarget {
            channel: uri.channel(),
            rate: uri.rate(),
        }
    }
}

/// The per-radio settings that do not change per Crazyflie.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub struct RadioConfig {
    pub power: Power,
    /// Auto-retransmit count for unicast exchanges.
    pub arc: AutoRetry,
    pub ard: Ard,
}

impl RadioConfig {
    /// The dongle's settings for one transfer to `address` on `channel`/`rate`, acked or not,
    /// with this config's power, ARC and ARD.
    pub fn settings(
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
            arc: self.arc,
            ard: self.ard,
            power: self.power,
        }
    }
}

/// What came back from one [`Radio::exchange`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct AckReply {
    /// Acked or not, retries used, the power-detector bit (in inline mode: the strong-signal
    /// bit), and the ack payload (empty unless acked).
    pub ack: AckResponse,
    /// |dBm| of the ack, from a Crazyradio 2.0 in inline mode with RSSI; `None` otherwise.
    pub rssi_dbm: Option<u8>,
}

impl AckReply {
    /// For `crtp::safelink::Safelink::handle_ack`.
    pub fn to_link_ack(&self) -> Ack {
        self.ack.to_ack()
    }
    pub fn acked(&self) -> bool {
        self.ack.status.acked
    }
    pub fn payload(&self) -> &[u8] {
        &self.ack.payload
    }
}

/// How to scan for Crazyflies.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum ScanMethod {
    /// Send a probe on every channel from the host and look at each ack (cflib's default; the
    /// firmware scan can return garbage, crazyradio-firmware issue #9).
    #[default]
    Host,
    /// Let the dongle step through the channels (request 0x21, firmware 0.5 and later). At 2M
    /// the firmware steps by 2 channels.
    Firmware,
}

/// A scan over `rates` × `first..=last` channels for one address.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ScanRequest {
    pub address: Address,
    /// Scanned in this order. Rates the dongle cannot use (250K on a Crazyradio 2.0) are
    /// skipped, as are channels it cannot transmit on.
    pub rates: Vec<DataRate>,
    pub first: RadioChannel,
    pub last: RadioChannel,
    pub method: ScanMethod,
}

impl ScanRequest {
    /// Every rate and channel, host-driven, for `address` (what cflib's `scan_interface` does).
    pub fn all(address: Address) -> ScanRequest {
        ScanRequest {
            address,
            rates: DataRate::ALL.to_vec(),
            first: RadioChannel::new(0).unwrap_or(RadioChannel::DEFAULT),
            last: RadioChannel::new(crtp::uri::MAX_RADIO_CHANNEL).unwrap_or(RadioChannel::DEFAULT),
            method: ScanMethod::Host,
        }
    }
}

/// One channel and rate on which something acked the scan probe.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct ScanHit {
    pub channel: RadioChannel,
    pub rate: DataRate,
    pub address: Address,
}

impl ScanHit {
    /// `radio://<dongle>/<ch>/<rate>/<ADDR>`.
    pub fn to_uri(&self, dongle: Dongle) -> RadioUri {
        RadioUri::new(dongle, self.channel, self.rate, self.address)
    }
}

/// Counters for one dongle since it was opened.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub struct RadioStats {
    /// Bulk OUT transfers (each is one or two packets on the air).
    pub bulk_out: u64,
    /// Bulk IN transfers that returned data.
    pub bulk_in: u64,
    /// EP0 control transfers, in and out: what the settings cache exists to keep low.
    pub control_transfers: u64,
    /// Transfers of any kind that timed out.
    pub timeouts: u64,
    /// Unicast exchanges completed (acked or not).
    pub exchanges: u64,
    pub acked: u64,
    pub not_acked: u64,
    /// Sum of retries over all exchanges (not-acked ones count the full ARC).
    pub retries: u64,
    /// No-ack packets put on the air.
    pub broadcast_packets: u64,
}

/// Static facts about an open dongle.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RadioInfo {
    pub version: FirmwareVersion,
    pub serial: Option<String>,
    /// The inline mode the dongle is in (Crazyradio 2.0 ≥ 5.0; `Off` elsewhere).
    pub inline_mode: crtp::usb::InlineMode,
    /// What the firmware can do (broadcast, firmware scan, 250K, highest channel): the
    /// scheduler plans with these (whether to pair broadcasts, which URIs are reachable).
    pub capabilities: crtp::usb::Capabilities,
    /// Older than 0.4: usable, but worth an update.
    pub outdated: bool,
}

impl RadioInfo {
    /// Refuse settings the dongle would accept and then not transmit with, before a transfer
    /// is spent on them.
    pub fn check_air(&self, channel: RadioChannel, rate: DataRate) -> Result<(), RadioError> {
        if self.capabilities.can_transmit(channel, rate) {
            Ok(())
        } else {
            Err(RadioError::InvalidSettings { channel, rate })
        }
    }

    /// Refuse a no-ack broadcast on a firmware without them, or where [`RadioInfo::check_air`]
    /// would.
    pub fn check_broadcast(&self, target: BroadcastTarget) -> Result<(), RadioError> {
        if !self.capabilities.broadcast {
            return Err(RadioError::Unsupported {
                what: "no-ack broadcast",
                version: self.version,
            });
        }
        self.check_air(target.channel, target.rate)
    }
}

/// A half-duplex radio, as the per-radio scheduler sees it. One owner at a time (`&mut self`):
/// the scheduler decides what goes on the air and in which order.
///
/// Every method may fail with [`RadioError::Disconnected`], after which the radio is gone until
/// [`Radio::reopen`] succeeds. Dropping a returned future before it completes does not take a
/// command back: it may still go on the air.
pub trait Radio: Send {
    /// Send `packet` (1–32 bytes) to `target` with acks on and return the ack.
    fn exchange(
        &mut self,
        target: Target,
        packet: &[u8],
    ) -> impl Future<Output = Result<AckReply, RadioError>> + Send;

    /// Send one packet (1–32 bytes) with acks off to the broadcast address.
    fn broadcast(
        &mut self,
        target: BroadcastTarget,
        packet: &[u8],
    ) -> impl Future<Output = Result<(), RadioError>> + Send;

    /// Send two equal-length packets (17–32 bytes each) with acks off, in one USB transfer
    /// where the dongle can split it (legacy mode) and as two frames otherwise.
    fn broadcast_pair(
        &mut self,
        target: BroadcastTarget,
        a: &[u8],
        b: &[u8],
    ) -> impl Future<Output = Result<(), RadioError>> + Send;

    /// Change power, ARC and ARD for later exchanges (sent to the dongle only when they differ
    /// from what it has).
    fn configure(
        &mut self,
        config: RadioConfig,
    ) -> impl Future<Output = Result<(), RadioError>> + Send;

    /// Look for Crazyflies. Holds the radio for the whole scan.
    fn scan(
        &mut self,
        request: ScanRequest,
    ) -> impl Future<Output = Result<Vec<ScanHit>, RadioError>> + Send;

    fn stats(&mut self) -> impl Future<Output = Result<RadioStats, RadioError>> + Send;

    fn info(&self) -> &RadioInfo;

    /// Open the same dongle again after it was lost ([`RadioError::Disconnected`], or a run of
    /// transient errors): let go of the old handle, find the dongle (a real one by its serial
    /// number, a simulated one is the same simulated dongle), open it and configure it as
    /// before (power, ARC and ARD; channel, rate and address are set again by the next
    /// transfer). Fails with `Disconnected` while it is not back, or with the open's own error;
    /// the caller decides when to try again. The dongle's counters ([`Radio::stats`]) start
    /// again from zero, as they count since the open.
    fn reopen(&mut self) -> impl Future<Output = Result<(), RadioError>> + Send;
}

/// Copy a packet into a [`Frame`], refusing empty and oversize ones.
pub(crate) fn to_frame(packet: &[u8], what: &'static str) -> Result<Frame, RadioError> {
    if packet.is_empty() {
        return Err(RadioError::Framing(UsbError::Empty { what }));
    }
    Frame::try_from(packet).map_err(|_| {
        RadioError::Framing(UsbError::TooLong {
            what,
            len: packet.len(),
            max: crtp::MAX_PACKET,
        })
    })
}
