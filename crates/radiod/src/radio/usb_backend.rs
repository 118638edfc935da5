//! The few USB operations the driver needs ([`UsbDevice`]), their rusb implementation, and
//! dongle discovery (list by index and serial, open as a `crtp::uri::Dongle` says).
//!
//! Indexes are assigned after sorting dongles by bus and port path, so the same physical USB
//! port keeps the same index across replugs and reboots (libusb's own order is not promised).

use std::time::Duration;

use crtp::uri::Dongle;
use crtp::usb::{
    FirmwareVersion, CRAZYRADIO2_NATIVE_PID, CRAZYRADIO2_NATIVE_VID, CRAZYRADIO_PID,
    CRAZYRADIO_VID, NORDIC_BOOTLOADER_PID,
};
use rusb::UsbContext;

use super::RadioError;

/// The rusb operations the Crazyradio driver uses. Implemented for
/// `rusb::DeviceHandle<rusb::Context>` and by [`super::fake::FakeCrazyradio`].
///
/// Each call blocks for at most its timeout; callers run them on a thread of their own.
pub trait UsbDevice {
    /// A vendor control transfer with an OUT (or no) data stage.
    fn write_control(
        &mut self,
        request_type: u8,
        request: u8,
        value: u16,
        index: u16,
        data: &[u8],
        timeout: Duration,
    ) -> rusb::Result<usize>;
    /// A vendor control transfer with an IN data stage.
    fn read_control(
        &mut self,
        request_type: u8,
        request: u8,
        value: u16,
        index: u16,
        buf: &mut [u8],
        timeout: Duration,
    ) -> rusb::Result<usize>;
    fn write_bulk(&mut self, endpoint: u8, data: &[u8], timeout: Duration) -> rusb::Result<usize>;
    fn read_bulk(&mut self, endpoint: u8, buf: &mut [u8], timeout: Duration)
        -> rusb::Result<usize>;
    /// USB port reset.
    fn reset(&mut self) -> rusb::Result<()>;
    fn claim_interface(&mut self, interface: u8) -> rusb::Result<()>;
    /// The raw `bcdDevice` (`0xMMmm`): the Crazyradio's firmware version.
    fn bcd_device(&self) -> rusb::Result<u16>;
    /// The serial number string, if the device has one.
    fn serial_number(&mut self) -> rusb::Result<Option<String>>;
}

/// rusb decodes bcdDevice into decimal digits; put them back.
fn version_to_bcd(v: rusb::Version) -> u16 {
    let major = u16::from(v.major());
    ((major / 10) << 12)
        | ((major % 10) << 8)
        | (u16::from(v.minor()) << 4)
        | u16::from(v.sub_minor())
}

impl UsbDevice for rusb::DeviceHandle<rusb::Context> {
    fn write_control(
        &mut self,
        request_type: u8,
        request: u8,
        value: u16,
        index: u16,
        data: &[u8],
        timeout: Duration,
    ) -> rusb::Result<usize> {
        rusb::DeviceHandle::write_control(self, request_type, request, value, index, data, timeout)
    }

    fn read_control(
        &mut self,
        request_type: u8,
        request: u8,
        value: u16,
        index: u16,
        buf: &mut [u8],
        timeout: Duration,
    ) -> rusb::Result<usize> {
        rusb::DeviceHandle::read_control(self, request_type, request, value, index, buf, timeout)
    }

    fn write_bulk(&mut self, endpoint: u8, data: &[u8], timeout: Duration) -> rusb::Result<usize> {
        rusb::DeviceHandle::write_bulk(self, endpoint, data, timeout)
    }

    fn read_bulk(
        &mut self,
        endpoint: u8,
        buf: &mut [u8],
        timeout: Duration,
    ) -> rusb::Result<usize> {
        rusb::DeviceHandle::read_bulk(self, endpoint, buf, timeout)
    }

    fn reset(&mut self) -> rusb::Result<()> {
        rusb::DeviceHandle::reset(self)
    }

    fn claim_interface(&mut self, interface: u8) -> rusb::Result<()> {
        rusb::DeviceHandle::claim_interface(self, interface)
    }

    fn bcd_device(&self) -> rusb::Result<u16> {
        Ok(version_to_bcd(
            self.device().device_descriptor()?.device_version(),
        ))
    }

    fn serial_number(&mut self) -> rusb::Result<Option<String>> {
        let desc = self.device().device_descriptor()?;
        if desc.serial_number_string_index().is_none() {
            return Ok(None);
        }
        self.read_serial_number_string_ascii(&desc).map(Some)
    }
}

/// A Crazyradio seen on the bus.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DongleInfo {
    /// The index a `radio://<index>/…` URI means.
    pub index: u32,
    /// `None` when the device could not be opened to read it (see `accessible`) or has none.
    pub serial: Option<String>,
    pub version: FirmwareVersion,
    pub bus: u8,
    /// Port numbers from the root hub down.
    pub ports: Vec<u8>,
    /// False when opening it failed with a permission error: the udev rule is missing.
    pub accessible: bool,
}

impl DongleInfo {
    /// How error messages name this dongle.
    pub fn describe(&self) -> String {
        match &self.serial {
            Some(s) => format!("#{} (serial {s}, bus {})", self.index, self.bus),
            None => format!("#{} (bus {})", self.index, self.bus),
        }
    }
}

/// Which of `found` a URI's dongle part means. Pure, so the rules are tested without a bus.
/// `Dongle::Any` takes the first accessible one (the caller moves on if it is busy).
pub fn select_dongle(found: &[DongleInfo], wanted: &Dongle) -> Result<usize, RadioError> {
    let not_found = || RadioError::NotFound {
        wanted: match wanted {
            Dongle::Index(n) => format!("#{n}"),
            Dongle::Serial(s) => format!("with serial {}", s.as_str()),
            Dongle::Any => "(any)".to_owned(),
        },
        found: found.len(),
    };
    let denied = |d: &DongleInfo| RadioError::PermissionDenied {
        device: d.describe(),
    };
    let pos = match wanted {
        Dongle::Index(n) => found.iter().position(|d| d.index == *n),
        Dongle::Serial(s) => found
            .iter()
            .position(|d| d.serial.as_deref().is_some_and(|x| s.matches(x))),
        Dongle::Any => found.iter().position(|d| d.accessible),
    };
    match pos {
        Some(i) => match found.get(i) {
            Some(d) if !d.accessible => Err(denied(d)),
            _ => Ok(i),
        },
        None => {
            // A serial we could not read may be the one asked for: the fix is the same rule.
            if let Some(d) = found.iter().find(|d| !d.accessible) {
                if !matches!(wanted, Dongle::Index(_)) {
                    return Err(denied(d));
                }
            }
            Err(not_found())
        }
    }
}

fn crazyradios(
    ctx: &rusb::Context,
) -> Result<Vec<(rusb::Device<rusb::Context>, DongleInfo)>, RadioError> {
    let devices = ctx
        .devices()
        .map_err(|e| RadioError::from_usb(e, "(listing)"))?;
    let mut out = Vec::new();
    for dev in devices.iter() {
        let Ok(desc) = dev.device_descriptor() else {
            continue;
        };
        if desc.vendor_id() != CRAZYRADIO_VID || desc.product_id() != CRAZYRADIO_PID {
            continue;
        }
        let version = FirmwareVersion::from_bcd_device(version_to_bcd(desc.device_version()));
        let (serial, accessible) = match dev.open() {
            Ok(mut h) => (UsbDevice::serial_number(&mut h).ok().flatten(), true),
            Err(rusb::Error::Access) => (None, false),
            // Busy or gone: still list it, its serial unknown.
            Err(_) => (None, true),
        };
        let info = DongleInfo {
            index: 0,
            serial,
            version,
            bus: dev.bus_number(),
            ports: dev.port_numbers().unwrap_or_default(),
            accessible,
        };
        out.push((dev, info));
    }
    out.sort_by(|a, b| (a.1.bus, &a.1.ports).cmp(&(b.1.bus, &b.1.ports)));
    for (i, (_, info)) in out.iter_mut().enumerate() {
        info.index = u32::try_from(i).unwrap_or(u32::MAX);
    }
    Ok(out)
}

/// A Crazyradio that radiod cannot drive as it is, by VID:PID: what radiod would need, what the
/// device is instead, and the fix, as [`RadioError::Unsupported`]'s `what`. `None` for
/// anything else (including a usable 1915:7777).
pub fn unusable_crazyradio(vendor_id: u16, product_id: u16) -> Option<&'static str> {
    match (vendor_id, product_id) {
        (CRAZYRADIO2_NATIVE_VID, CRAZYRADIO2_NATIVE_PID) => Some(
            "the legacy USB protocol radiod speaks (this is a Crazyradio 2.0 with the native USB \
             protocol, 35f0:ad20: flash its legacy-USB firmware)",
        ),
        (CRAZYRADIO_VID, NORDIC_BOOTLOADER_PID) => Some(
            "radio traffic (this is a Crazyradio PA in its bootloader, 1915:0101: flash its \
             firmware, or replug it to leave the bootloader)",
        ),
        _ => None,
    }
}

/// When no usable Crazyradio is on the bus, one in a state radiod cannot use, as the error to
/// report instead of "not found".
fn unusable_on_bus(ctx: &rusb::Context) -> Option<RadioError> {
    let devices = ctx.devices().ok()?;
    devices.iter().find_map(|dev| {
        let desc = dev.device_descriptor().ok()?;
        let what = unusable_crazyradio(desc.vendor_id(), desc.product_id())?;
        Some(RadioError::Unsupported {
            what,
            version: FirmwareVersion::from_bcd_device(version_to_bcd(desc.device_version())),
        })
    })
}

/// Every Crazyradio (VID:PID 1915:7777) on the bus, by index.
pub fn list_dongles(ctx: &rusb::Context) -> Result<Vec<DongleInfo>, RadioError> {
    Ok(crazyradios(ctx)?.into_iter().map(|(_, i)| i).collect())
}

/// Open the dongle `wanted` names. The handle still needs [`super::Crazyradio::open`].
/// `Dongle::Any` moves past dongles that another process holds.
pub fn open_dongle(
    ctx: &rusb::Context,
    wanted: &Dongle,
) -> Result<(rusb::DeviceHandle<rusb::Context>, DongleInfo), RadioError> {
    let found = crazyradios(ctx)?;
    if found.is_empty() {
        if let Some(e) = unusable_on_bus(ctx) {
            return Err(e);
        }
    }
    let infos: Vec<DongleInfo> = found.iter().map(|(_, i)| i.clone()).collect();
    let first = select_dongle(&infos, wanted)?;
    let candidates = found.iter().skip(first).filter(|(_, i)| i.accessible);
    let mut last = RadioError::NotFound {
        wanted: wanted.to_string(),
        found: infos.len(),
    };
    for (dev, info) in candidates {
        match dev.open() {
            Ok(h) => return Ok((h, info.clone())),
            Err(rusb::Error::Busy) if *wanted == Dongle::Any => {
                last = RadioError::from_usb(rusb::Error::Busy, &info.describe());
            }
            Err(e) => return Err(RadioError::from_usb(e, &info.describe())),
        }
        if *wanted != Dongle::Any {
            break;
        }
    }
    Err(last)
}

/// Which dongle to look for after `wanted`'s was unplugged: the one with its serial number
/// when it has one (indexes follow USB ports, so a dongle plugged back into another port
/// keeps its serial but not its index; and a second dongle must never be taken for it), else
/// `wanted` again.
pub fn replug_target(wanted: &Dongle, serial: Option<&str>) -> Dongle {
    match serial.and_then(|s| crtp::uri::Serial::new(s).ok()) {
        Some(s) => Dongle::Serial(s),
        None => wanted.clone(),
    }
}

/// A `find` for [`super::RadioThread::open_with`]: `first`, already open, the first time it is
/// called, and whatever `again` finds on every later call (the reopens after an unplug).
pub fn first_then<D: Send>(
    first: D,
    again: impl Fn() -> Result<D, RadioError> + Send + Sync,
) -> impl Fn() -> Result<D, RadioError> + Send + Sync {
    let first = std::sync::Mutex::new(Some(first));
    move || {
        let taken = first
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
            .take();
        match taken {
            Some(d) => Ok(d),
            None => again(),
        }
    }
}

/// Open the dongle `wanted` names on its own thread, able to find it again after an unplug
/// (by serial, [`replug_target`]): what the daemon does for each `[[radio]]`.
pub async fn open_reopenable(
    ctx: &rusb::Context,
    wanted: &Dongle,
    config: super::OpenConfig,
) -> Result<(super::RadioHandle, DongleInfo), RadioError> {
    let (handle, info) = open_dongle(ctx, wanted)?;
    let again = replug_target(wanted, info.serial.as_deref());
    let ctx = ctx.clone();
    let find = first_then(handle, move || open_dongle(&ctx, &again).map(|(h, _)| h));
    let radio = super::RadioThread::open_with(find, config).await?;
    Ok((radio, info))
}

/// Find, open and initialise the dongle `wanted` names: [`open_dongle`] then
/// [`super::Crazyradio::open`]. Blocking; call it from the radio's thread or before the runtime
/// starts (or hand the raw handle to [`super::RadioThread::open`] instead).
pub fn open_crazyradio(
    ctx: &rusb::Context,
    wanted: &Dongle,
    config: super::OpenConfig,
) -> Result<
    (
        super::Crazyradio<rusb::DeviceHandle<rusb::Context>>,
        DongleInfo,
    ),
    RadioError,
> {
    let (handle, info) = open_dongle(ctx, wanted)?;
    let radio = super::Crazyradio::open(handle, config).map_err(|e| match e {
        // The open sequence names no dongle; the caller wants to know which one refused.
        RadioError::PermissionDenied { .. } => RadioError::PermissionDenied {
            device: info.describe(),
        },
        RadioError::Busy { .. } => RadioError::Busy {
            device: info.describe(),
        },
        other => other,
    })?;
    Ok((radio, info))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crtp::uri::Serial;

    fn info(index: u32, serial: Option<&str>, accessible: bool) -> DongleInfo {
        DongleInfo {
            index,
            serial: serial.map(str::to_owned),
            version: FirmwareVersion::from_bcd_device(0x0504),
            bus: 1,
            ports: vec![index as u8 + 1],
            accessible,
        }
    }

    #[test]
    fn bcd_round_trip() {
        for raw in [0x0054u16, 0x0504, 0x9955, 0x0030, 0x1234] {
            assert_eq!(
                version_to_bcd(rusb::Version::from_bcd(raw)),
                raw,
                "{raw:#06x}"
            );
        }
    }

    #[test]
    fn select_by_index_serial_and_any() {
        let found = [info(0, Some("AAAA01"), true), info(1, Some("BBBB02"), true)];
        assert_eq!(select_dongle(&found, &Dongle::Index(1)), Ok(1));
        let serial = Dongle::Serial(Serial::new("bbbb02").expect("serial"));
        assert_eq!(select_dongle(&found, &serial), Ok(1));
        assert_eq!(select_dongle(&found, &Dongle::Any), Ok(0));
        let err = select_dongle(&found, &Dongle::Index(2)).expect_err("only two");
        assert!(matches!(err, RadioError::NotFound { found: 2, .. }));
        assert!(err.to_string().contains("#2"), "{err}");
        let err = select_dongle(&[], &Dongle::Any).expect_err("none");
        assert!(err.to_string().contains("1915:7777"), "{err}");
    }

    #[test]
    fn permission_error_points_at_the_udev_rule() {
        let found = [info(0, None, false)];
        for wanted in [
            Dongle::Index(0),
            Dongle::Any,
            Dongle::Serial(Serial::new("CAFE01").expect("serial")),
        ] {
            let err = select_dongle(&found, &wanted).expect_err("no access");
            assert!(
                matches!(err, RadioError::PermissionDenied { .. }),
                "{wanted:?}: {err:?}"
            );
            let msg = err.to_string();
            assert!(msg.contains("udev rule"), "{msg}");
            assert!(msg.contains("99-crazyradio.rules"), "{msg}");
        }
        assert!(matches!(
            RadioError::from_usb(rusb::Error::Access, "#0"),
            RadioError::PermissionDenied { .. }
        ));
    }

    #[test]
    fn a_crazyradio_in_the_wrong_mode_is_named_with_its_fix() {
        assert_eq!(unusable_crazyradio(CRAZYRADIO_VID, CRAZYRADIO_PID), None);
        assert_eq!(
            unusable_crazyradio(0x0483, 0x5740),
            None,
            "a Crazyflie over USB"
        );
        let native = unusable_crazyradio(0x35F0, 0xAD20).expect("native 2.0");
        let boot = unusable_crazyradio(0x1915, 0x0101).expect("PA bootloader");
        let err = RadioError::Unsupported {
            what: native,
            version: FirmwareVersion::from_bcd_device(0x0100),
        };
        let msg = err.to_string();
        assert!(
            msg.contains("native USB protocol") && msg.contains("flash"),
            "{msg}"
        );
        assert!(
            msg.ends_with("is not supported by Crazyradio firmware 1.0"),
            "{msg}"
        );
        assert!(
            boot.contains("bootloader") && boot.contains("replug"),
            "{boot}"
        );
    }

    #[test]
    fn shipped_udev_rule_covers_both_devices() {
        let rules = include_str!("../../udev/99-crazyradio.rules");
        assert!(rules.contains(r#"ATTRS{idVendor}=="1915", ATTRS{idProduct}=="7777""#));
        assert!(rules.contains(r#"ATTRS{idVendor}=="0483", ATTRS{idProduct}=="5740""#));
    }
}
