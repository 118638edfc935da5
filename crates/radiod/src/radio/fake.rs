//! A fake Crazyradio that behaves like the dongle firmware, at the [`UsbDevice`] level, so the
//! driver and the radio thread are tested without a USB bus.
//!
//! It models (reference §2): the register file set by vendor requests (and which requests a
//! firmware version stalls), the legacy bulk protocol (status byte plus ack payload, nothing
//! to read when ack is off, a no-ack transfer of more than 32 bytes split in two packets),
//! Crazyradio 2.0 inline mode (per-frame settings, a response to every frame, RSSI in mode 2,
//! the invalid-settings flag, EP0 channel/address/rate/ack turning inline mode off), the
//! firmware channel scan, 2.0 limits (no 250K, nothing sent above channel 100), stale IN data
//! left by a previous user, unplugging (`rusb::Error::NoDevice` from then on) and plugging back
//! in (a new device with the same serial and power-on registers), and transient bulk errors.
//!
//! Crazyflies on the air are [`FakeCrazyflie`]s: an address on a channel and rate that acks
//! after a configured number of retries, with queued ack payloads.
//!
//! A `FakeCrazyradio` is a cheap handle on shared state: keep a clone to inspect and steer the
//! dongle after handing the other to the driver. It never sleeps; a read with nothing to read
//! times out at once. Known simplifications: `SET_RADIO_ADDRESS` takes exactly 5 bytes (the PA
//! also takes 3–4), and a USB reset does not clear stale IN data (so draining is exercised).

use std::collections::VecDeque;
use std::sync::{Arc, Condvar, Mutex, MutexGuard, PoisonError};
use std::time::Duration;

use crtp::safelink::Frame;
use crtp::uri::{Address, DataRate, Dongle, RadioChannel};
use crtp::usb::{
    self, decode_inline_request, encode_inline_response, split_broadcast_transfer, AckStatus, Ard,
    AutoRetry, Capabilities, FirmwareVersion, InlineMode, InlineResponse, InlineStatus, Power,
    RadioSettings, EP_IN, EP_OUT, MAX_TRANSFER, REQUEST_TYPE_IN, REQUEST_TYPE_OUT, USB_INTERFACE,
};

use super::usb_backend::select_dongle;
use super::{DongleInfo, RadioError, UsbDevice};

/// The firmware versions worth testing against.
pub mod versions {
    /// Crazyradio PA, current release.
    pub const PA: u16 = 0x0054;
    /// Crazyradio PA built from source (what Crazyswarm flashes): has broadcast.
    pub const PA_DEV: u16 = 0x9955;
    /// Crazyradio 2.0 with inline mode.
    pub const CR2: u16 = 0x0504;
}

/// How long a held bulk write waits to be released before it times out, so a test that
/// forgets to release cannot hang.
const HOLD_LIMIT: Duration = Duration::from_secs(5);

/// A Crazyflie the fake dongle can reach.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FakeCrazyflie {
    pub channel: RadioChannel,
    pub rate: DataRate,
    pub address: Address,
    /// Retransmissions before an ack gets through; more than the dongle's ARC means no ack
    /// (and the packet counts as lost).
    pub retries_needed: u8,
    pub power_detector: bool,
    /// |dBm| reported in inline mode 2.
    pub rssi_dbm: u8,
    /// Served one per ack; when empty, acks carry `idle_payload`.
    pub ack_payloads: VecDeque<Frame>,
    pub idle_payload: Frame,
    /// Every packet that reached it, unicast and broadcast, in order.
    pub received: Vec<Frame>,
}

impl FakeCrazyflie {
    /// Acks at once with an empty payload.
    pub fn new(channel: RadioChannel, rate: DataRate, address: Address) -> FakeCrazyflie {
        FakeCrazyflie {
            channel,
            rate,
            address,
            retries_needed: 0,
            power_detector: true,
            rssi_dbm: 40,
            ack_payloads: VecDeque::new(),
            idle_payload: Frame::new(),
            received: Vec::new(),
        }
    }
}

/// One vendor control transfer as the fake saw it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ControlRecord {
    pub request_type: u8,
    pub request: u8,
    pub value: u16,
    pub index: u16,
    pub data: Vec<u8>,
}

/// One packet the fake put on the air.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct AirPacket {
    pub channel: RadioChannel,
    pub rate: DataRate,
    pub address: Address,
    pub ack: bool,
    pub payload: Frame,
}

/// Everything the fake dongle is and has seen. Public so tests can look and steer.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FakeState {
    pub bcd_device: u16,
    pub serial: Option<String>,
    /// The radio registers.
    pub settings: RadioSettings,
    pub cont_carrier: bool,
    pub inline_mode: InlineMode,
    pub sniffer: bool,
    pub controls: Vec<ControlRecord>,
    pub bulk_out: Vec<Vec<u8>>,
    /// Successful bulk IN reads.
    pub bulk_in: usize,
    pub air: Vec<AirPacket>,
    /// IN transfers waiting to be read (the dongle's EP 0x81 FIFO).
    pub pending_in: VecDeque<Vec<u8>>,
    pub crazyflies: Vec<FakeCrazyflie>,
    pub resets: usize,
    pub claimed: bool,
    pub unplugged: bool,
    /// The next bulk OUT succeeds, then the dongle is gone (so its IN read fails).
    pub unplug_after_next_bulk_out: bool,
    /// Bulk writes block while this is set (see [`FakeCrazyradio::hold_bulk_out`]).
    pub hold_bulk_out: bool,
    /// Bulk writes blocked right now.
    pub held_writes: usize,
    /// The last firmware scan's result, as `GET_SCAN_CHANNELS` returns it.
    pub scan_result: Vec<u8>,
    pub bootloader_launched: bool,
    /// `(bRequest, wValue)` pairs to STALL whatever the firmware version says, to model
    /// firmware variants (an inline mode without RSSI, say).
    pub stall: Vec<(u8, u16)>,
    /// Errors the next bulk OUTs fail with, one each, before anything is sent.
    pub bulk_out_errors: VecDeque<rusb::Error>,
}

#[derive(Debug)]
struct Shared {
    state: Mutex<FakeState>,
    released: Condvar,
}

/// A Crazyradio that is not there. See the module docs.
#[derive(Debug, Clone)]
pub struct FakeCrazyradio {
    shared: Arc<Shared>,
}

/// What one packet on the air came back with.
struct AirResult {
    acked: bool,
    retries: u8,
    power_detector: bool,
    rssi_dbm: u8,
    payload: Frame,
}

impl FakeCrazyradio {
    /// A freshly powered dongle with this `bcdDevice`.
    pub fn new(bcd_device: u16) -> FakeCrazyradio {
        let state = FakeState {
            bcd_device,
            serial: Some("FAKE0001".to_owned()),
            settings: RadioSettings::default(),
            cont_carrier: false,
            inline_mode: InlineMode::Off,
            sniffer: false,
            controls: Vec::new(),
            bulk_out: Vec::new(),
            bulk_in: 0,
            air: Vec::new(),
            pending_in: VecDeque::new(),
            crazyflies: Vec::new(),
            resets: 0,
            claimed: false,
            unplugged: false,
            unplug_after_next_bulk_out: false,
            hold_bulk_out: false,
            held_writes: 0,
            scan_result: Vec::new(),
            bootloader_launched: false,
            stall: Vec::new(),
            bulk_out_errors: VecDeque::new(),
        };
        FakeCrazyradio {
            shared: Arc::new(Shared {
                state: Mutex::new(state),
                released: Condvar::new(),
            }),
        }
    }

    pub fn pa() -> FakeCrazyradio {
        FakeCrazyradio::new(versions::PA)
    }
    pub fn pa_dev() -> FakeCrazyradio {
        FakeCrazyradio::new(versions::PA_DEV)
    }
    pub fn cr2() -> FakeCrazyradio {
        FakeCrazyradio::new(versions::CR2)
    }

    pub fn with_crazyflie(self, cf: FakeCrazyflie) -> FakeCrazyradio {
        self.state().crazyflies.push(cf);
        self
    }

    /// Look at or change the dongle. Don't hold the guard across a call into the driver.
    pub fn state(&self) -> MutexGuard<'_, FakeState> {
        // A test that panicked while holding the lock has already failed; its state is still
        // worth looking at.
        self.shared
            .state
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
    }

    /// Pull the plug: every call fails with `NoDevice` from now on.
    pub fn unplug(&self) {
        self.state().unplugged = true;
        self.shared.released.notify_all();
    }

    /// Pull the plug and put the dongle back: this handle stays dead (`NoDevice`, as a libusb
    /// handle of an unplugged device does), and the returned one is the same dongle enumerated
    /// afresh: same firmware, serial, stalls and Crazyflies on the air, power-on registers,
    /// nothing claimed, nothing left to read.
    pub fn replugged(&self) -> FakeCrazyradio {
        self.unplug();
        let old = self.state().clone();
        let fresh = FakeCrazyradio::new(old.bcd_device);
        {
            let mut st = fresh.state();
            st.serial = old.serial;
            st.stall = old.stall;
            st.crazyflies = old.crazyflies;
        }
        fresh
    }

    /// The next `n` bulk OUTs fail with `error` (a timeout, a stall) without sending anything.
    pub fn fail_next_bulk_out(&self, n: usize, error: rusb::Error) {
        self.state()
            .bulk_out_errors
            .extend(std::iter::repeat_n(error, n));
    }

    /// Let the next bulk OUT through, then vanish before its reply can be read.
    pub fn unplug_during_next_exchange(&self) {
        self.state().unplug_after_next_bulk_out = true;
    }

    /// Make bulk writes block (`true`) until released (`false`), or for at most 5 s.
    pub fn hold_bulk_out(&self, hold: bool) {
        self.state().hold_bulk_out = hold;
        self.shared.released.notify_all();
    }

    /// Leave data in EP 0x81, as a crashed previous user would.
    pub fn push_stale_in(&self, bytes: &[u8]) {
        self.state().pending_in.push_back(bytes.to_vec());
    }

    /// The control log, emptied.
    pub fn take_controls(&self) -> Vec<ControlRecord> {
        std::mem::take(&mut self.state().controls)
    }

    /// Other `FakeCrazyradio`s alive on this dongle: tells a test whether the driver (or its
    /// thread) still holds its one.
    pub fn other_handles(&self) -> usize {
        Arc::strong_count(&self.shared).saturating_sub(1)
    }
}

/// A USB bus of fake dongles, in port order, searched as `usb_backend::open_dongle` searches
/// a real one (through the same `select_dongle`): what a reopen after an unplug finds.
#[derive(Debug, Clone, Default)]
pub struct FakeBus(Arc<Mutex<Vec<FakeCrazyradio>>>);

impl FakeBus {
    /// The dongles plugged in, in port order: push, insert or remove to plug and unplug.
    pub fn dongles(&self) -> MutexGuard<'_, Vec<FakeCrazyradio>> {
        self.0.lock().unwrap_or_else(PoisonError::into_inner)
    }

    /// The dongle `wanted` names, by index (port order) or serial.
    pub fn find(&self, wanted: &Dongle) -> Result<FakeCrazyradio, RadioError> {
        let dongles = self.dongles();
        let infos: Vec<DongleInfo> = dongles
            .iter()
            .enumerate()
            .map(|(i, d)| {
                let st = d.state();
                DongleInfo {
                    index: u32::try_from(i).unwrap_or(u32::MAX),
                    serial: st.serial.clone(),
                    version: st.version(),
                    bus: 1,
                    ports: vec![u8::try_from(i + 1).unwrap_or(u8::MAX)],
                    accessible: true,
                }
            })
            .collect();
        let i = select_dongle(&infos, wanted)?;
        dongles.get(i).cloned().ok_or(RadioError::Disconnected)
    }
}

impl FakeState {
    fn version(&self) -> FirmwareVersion {
        FirmwareVersion::from_bcd_device(self.bcd_device)
    }

    fn caps(&self) -> Capabilities {
        self.version().capabilities()
    }

    fn can_transmit(&self, channel: RadioChannel, rate: DataRate) -> bool {
        self.caps().can_transmit(channel, rate)
    }

    /// Put one packet on the air and collect what comes back.
    fn transmit(
        &mut self,
        channel: RadioChannel,
        rate: DataRate,
        address: Address,
        ack: bool,
        payload: &[u8],
    ) -> AirResult {
        let arc = self.settings.arc.get();
        let lost = AirResult {
            acked: false,
            retries: if ack { arc } else { 0 },
            power_detector: false,
            rssi_dbm: 0,
            payload: Frame::new(),
        };
        if !self.can_transmit(channel, rate) {
            return lost;
        }
        let payload: Frame = payload.iter().copied().take(crtp::MAX_PACKET).collect();
        self.air.push(AirPacket {
            channel,
            rate,
            address,
            ack,
            payload: payload.clone(),
        });
        let on_air = |cf: &&mut FakeCrazyflie| cf.channel == channel && cf.rate == rate;
        if address == Address::BROADCAST {
            // Pipe 1 of every Crazyflie on the channel; never acked.
            for cf in self.crazyflies.iter_mut().filter(on_air) {
                cf.received.push(payload.clone());
            }
            return lost;
        }
        let Some(cf) = self
            .crazyflies
            .iter_mut()
            .filter(on_air)
            .find(|cf| cf.address == address)
        else {
            return lost;
        };
        if ack && cf.retries_needed > arc {
            return lost;
        }
        cf.received.push(payload);
        if !ack {
            return lost;
        }
        let reply = cf
            .ack_payloads
            .pop_front()
            .unwrap_or_else(|| cf.idle_payload.clone());
        AirResult {
            acked: true,
            retries: cf.retries_needed,
            power_detector: cf.power_detector,
            rssi_dbm: cf.rssi_dbm,
            payload: reply,
        }
    }

    fn vendor_out(&mut self, request: u8, value: u16, index: u16, data: &[u8]) -> rusb::Result<()> {
        use usb::request as r;
        let version = self.version();
        let caps = self.caps();
        let cr2 = version.is_crazyradio2();
        // On the 2.0, these registers belong to the inline frames: touching them leaves
        // inline mode.
        let leaves_inline = matches!(
            request,
            r::SET_RADIO_CHANNEL | r::SET_RADIO_ADDRESS | r::SET_DATA_RATE | r::ACK_ENABLE
        );
        match request {
            r::SET_RADIO_CHANNEL => {
                // The PA ignores channels it does not have.
                if let Some(c) = u8::try_from(value).ok().and_then(RadioChannel::new) {
                    self.settings.channel = c;
                }
            }
            r::SET_RADIO_ADDRESS => {
                let bytes: [u8; 5] = data.try_into().map_err(|_| rusb::Error::Pipe)?;
                self.settings.address = Address::from_bytes(bytes);
            }
            r::SET_DATA_RATE => {
                self.settings.rate = DataRate::from_wvalue(value).ok_or(rusb::Error::Pipe)?;
            }
            r::SET_RADIO_POWER => {
                self.settings.power = Power::from_wvalue(value).ok_or(rusb::Error::Pipe)?;
            }
            r::SET_RADIO_ARD => {
                let raw = u8::try_from(value).map_err(|_| rusb::Error::Pipe)?;
                self.settings.ard = Ard::from_raw(raw).ok_or(rusb::Error::Pipe)?;
            }
            r::SET_RADIO_ARC => {
                let n = u8::try_from(value).map_err(|_| rusb::Error::Pipe)?;
                self.settings.arc = AutoRetry::new(n).ok_or(rusb::Error::Pipe)?;
            }
            r::ACK_ENABLE => self.settings.ack = value != 0,
            r::SET_CONT_CARRIER => self.cont_carrier = value != 0,
            r::SCAN_CHANNELS if caps.firmware_scan => self.firmware_scan(value, index, data)?,
            r::SET_MODE => {}
            r::SET_INLINE_MODE if caps.inline_mode => {
                self.inline_mode = match value {
                    0 => InlineMode::Off,
                    1 => InlineMode::On,
                    2 => InlineMode::OnWithRssi,
                    _ => return Err(rusb::Error::Pipe),
                };
            }
            r::SET_RADIO_MODE if cr2 => match value {
                0 => self.sniffer = false,
                1 => self.sniffer = true,
                _ => return Err(rusb::Error::Pipe),
            },
            // Packet-loss simulation on a 2.0, a register poke on a PA: accepted either way.
            r::SET_PACKET_LOSS_SIMULATION => {}
            r::LAUNCH_BOOTLOADER => {
                // The dongle reboots into its bootloader and leaves the bus.
                self.bootloader_launched = true;
                self.unplugged = true;
            }
            _ => return Err(rusb::Error::Pipe),
        }
        if leaves_inline && cr2 {
            self.inline_mode = InlineMode::Off;
        }
        Ok(())
    }

    /// Request 0x21: probe `start..=stop` (by 2 at 2M), remember the channels that acked.
    fn firmware_scan(&mut self, start: u16, stop: u16, probe: &[u8]) -> rusb::Result<()> {
        if probe.is_empty() || start > stop || stop > u16::from(crtp::uri::MAX_RADIO_CHANNEL) {
            return Err(rusb::Error::Pipe);
        }
        let step = if self.settings.rate == DataRate::Rate2M {
            2
        } else {
            1
        };
        let (rate, address) = (self.settings.rate, self.settings.address);
        let mut found = Vec::new();
        let mut ch = start;
        while ch <= stop {
            let Some(c) = u8::try_from(ch).ok().and_then(RadioChannel::new) else {
                break;
            };
            self.settings.channel = c;
            if self.transmit(c, rate, address, true, probe).acked {
                found.push(c.get());
            }
            ch += step;
        }
        // More than fits is reported as a full transfer, which hosts read as "none".
        if found.len() >= MAX_TRANSFER {
            found = vec![0; MAX_TRANSFER];
        }
        self.scan_result = found;
        Ok(())
    }

    fn bulk_legacy(&mut self, data: &[u8]) -> rusb::Result<()> {
        let s = self.settings;
        if s.ack {
            if data.is_empty() || data.len() > crtp::MAX_PACKET {
                return Err(rusb::Error::Pipe);
            }
            let r = self.transmit(s.channel, s.rate, s.address, true, data);
            let status = AckStatus {
                acked: r.acked,
                power_detector: r.power_detector,
                retries: r.retries,
            };
            let mut reply = vec![status.to_byte()];
            reply.extend(r.payload.iter().copied());
            self.pending_in.push_back(reply);
        } else {
            // No ack: the transfer, or its two halves, go out and nothing comes back.
            let packets = split_broadcast_transfer(data).map_err(|_| rusb::Error::Pipe)?;
            for p in packets {
                self.transmit(s.channel, s.rate, s.address, false, &p);
            }
        }
        Ok(())
    }

    fn bulk_inline(&mut self, data: &[u8]) -> rusb::Result<()> {
        let mode = self.inline_mode;
        let (s, payload) = decode_inline_request(data).map_err(|_| rusb::Error::Pipe)?;
        let resp = if self.version().is_crazyradio2() && !self.can_transmit(s.channel, s.rate) {
            InlineResponse {
                status: InlineStatus {
                    acked: false,
                    strong_signal: false,
                    invalid_settings: true,
                    retries: 0,
                },
                rssi_dbm: None,
                payload: Frame::new(),
            }
        } else {
            let r = self.transmit(s.channel, s.rate, s.address, s.ack, &payload);
            InlineResponse {
                status: InlineStatus {
                    acked: r.acked,
                    strong_signal: r.power_detector,
                    invalid_settings: false,
                    retries: r.retries,
                },
                rssi_dbm: (r.acked && mode == InlineMode::OnWithRssi).then_some(r.rssi_dbm),
                payload: r.payload,
            }
        };
        let bytes = encode_inline_response(&resp, mode).map_err(|_| rusb::Error::Other)?;
        self.pending_in.push_back(bytes.to_vec());
        Ok(())
    }
}

impl UsbDevice for FakeCrazyradio {
    fn write_control(
        &mut self,
        request_type: u8,
        request: u8,
        value: u16,
        index: u16,
        data: &[u8],
        _timeout: Duration,
    ) -> rusb::Result<usize> {
        let mut st = self.state();
        if st.unplugged {
            return Err(rusb::Error::NoDevice);
        }
        st.controls.push(ControlRecord {
            request_type,
            request,
            value,
            index,
            data: data.to_vec(),
        });
        if request_type != REQUEST_TYPE_OUT || st.stall.contains(&(request, value)) {
            return Err(rusb::Error::Pipe);
        }
        st.vendor_out(request, value, index, data)?;
        Ok(data.len())
    }

    fn read_control(
        &mut self,
        request_type: u8,
        request: u8,
        value: u16,
        index: u16,
        buf: &mut [u8],
        _timeout: Duration,
    ) -> rusb::Result<usize> {
        let mut st = self.state();
        if st.unplugged {
            return Err(rusb::Error::NoDevice);
        }
        st.controls.push(ControlRecord {
            request_type,
            request,
            value,
            index,
            data: Vec::new(),
        });
        if request_type != REQUEST_TYPE_IN
            || request != usb::request::SCAN_CHANNELS
            || !st.caps().firmware_scan
        {
            return Err(rusb::Error::Pipe);
        }
        let n = st.scan_result.len().min(buf.len());
        for (dst, src) in buf.iter_mut().zip(&st.scan_result) {
            *dst = *src;
        }
        Ok(n)
    }

    fn write_bulk(&mut self, endpoint: u8, data: &[u8], _timeout: Duration) -> rusb::Result<usize> {
        let mut st = self.state();
        if st.hold_bulk_out {
            st.held_writes += 1;
            let (guard, _) = self
                .shared
                .released
                .wait_timeout_while(st, HOLD_LIMIT, |s| s.hold_bulk_out && !s.unplugged)
                .unwrap_or_else(PoisonError::into_inner);
            st = guard;
            st.held_writes -= 1;
            if st.hold_bulk_out && !st.unplugged {
                return Err(rusb::Error::Timeout);
            }
        }
        if st.unplugged {
            return Err(rusb::Error::NoDevice);
        }
        if let Some(e) = st.bulk_out_errors.pop_front() {
            return Err(e);
        }
        if endpoint != EP_OUT || data.len() > MAX_TRANSFER {
            return Err(rusb::Error::InvalidParam);
        }
        st.bulk_out.push(data.to_vec());
        if st.inline_mode == InlineMode::Off {
            st.bulk_legacy(data)?;
        } else {
            st.bulk_inline(data)?;
        }
        if st.unplug_after_next_bulk_out {
            st.unplug_after_next_bulk_out = false;
            st.unplugged = true;
        }
        Ok(data.len())
    }

    fn read_bulk(
        &mut self,
        endpoint: u8,
        buf: &mut [u8],
        _timeout: Duration,
    ) -> rusb::Result<usize> {
        let mut st = self.state();
        if st.unplugged {
            return Err(rusb::Error::NoDevice);
        }
        if endpoint != EP_IN {
            return Err(rusb::Error::InvalidParam);
        }
        let Some(data) = st.pending_in.pop_front() else {
            return Err(rusb::Error::Timeout);
        };
        if data.len() > buf.len() {
            return Err(rusb::Error::Overflow);
        }
        for (dst, src) in buf.iter_mut().zip(&data) {
            *dst = *src;
        }
        st.bulk_in += 1;
        Ok(data.len())
    }

    fn reset(&mut self) -> rusb::Result<()> {
        let mut st = self.state();
        if st.unplugged {
            return Err(rusb::Error::NoDevice);
        }
        st.resets += 1;
        Ok(())
    }

    fn claim_interface(&mut self, interface: u8) -> rusb::Result<()> {
        let mut st = self.state();
        if st.unplugged {
            return Err(rusb::Error::NoDevice);
        }
        if interface != USB_INTERFACE {
            return Err(rusb::Error::NotFound);
        }
        st.claimed = true;
        Ok(())
    }

    fn bcd_device(&self) -> rusb::Result<u16> {
        let st = self.state();
        if st.unplugged {
            return Err(rusb::Error::NoDevice);
        }
        Ok(st.bcd_device)
    }

    fn serial_number(&mut self) -> rusb::Result<Option<String>> {
        let st = self.state();
        if st.unplugged {
            return Err(rusb::Error::NoDevice);
        }
        Ok(st.serial.clone())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const T: Duration = Duration::from_millis(10);

    fn out(f: &mut FakeCrazyradio, request: u8, value: u16, data: &[u8]) -> rusb::Result<usize> {
        f.write_control(REQUEST_TYPE_OUT, request, value, 0, data, T)
    }

    #[test]
    fn ep0_channel_address_rate_and_ack_leave_inline_mode() {
        use usb::request as r;
        for (req, value, data) in [
            (r::SET_RADIO_CHANNEL, 10, &[][..]),
            (r::SET_RADIO_ADDRESS, 0, &[1, 2, 3, 4, 5][..]),
            (r::SET_DATA_RATE, 1, &[][..]),
            (r::ACK_ENABLE, 1, &[][..]),
        ] {
            let mut f = FakeCrazyradio::cr2();
            out(&mut f, r::SET_INLINE_MODE, 1, &[]).expect("2.0 has inline mode");
            out(&mut f, r::SET_RADIO_POWER, 2, &[]).expect("power");
            assert_eq!(f.state().inline_mode, InlineMode::On, "power keeps it");
            out(&mut f, req, value, data).expect("accepted");
            assert_eq!(f.state().inline_mode, InlineMode::Off, "request {req:#04x}");
        }
    }

    #[test]
    fn requests_the_firmware_lacks_stall() {
        use usb::request as r;
        let mut pa = FakeCrazyradio::pa();
        assert_eq!(
            out(&mut pa, r::SET_INLINE_MODE, 1, &[]),
            Err(rusb::Error::Pipe)
        );
        assert_eq!(
            out(&mut pa, r::SET_RADIO_MODE, 0, &[]),
            Err(rusb::Error::Pipe)
        );
        assert_eq!(out(&mut pa, 0x77, 0, &[]), Err(rusb::Error::Pipe));
        let mut old = FakeCrazyradio::new(0x0040);
        assert_eq!(
            out(&mut old, r::SCAN_CHANNELS, 0, &[0xFF]),
            Err(rusb::Error::Pipe)
        );
        let mut cr2 = FakeCrazyradio::cr2();
        assert_eq!(
            out(&mut cr2, r::SET_INLINE_MODE, 3, &[]),
            Err(rusb::Error::Pipe)
        );
        assert_eq!(
            out(&mut cr2, r::SET_RADIO_MODE, 2, &[]),
            Err(rusb::Error::Pipe)
        );
        assert_eq!(
            out(&mut cr2, r::SET_RADIO_ADDRESS, 0, &[1, 2, 3]),
            Err(rusb::Error::Pipe)
        );
        // Everything is logged, refused or not.
        assert_eq!(cr2.take_controls().len(), 3);
    }

    #[test]
    fn no_ack_transfers_split_in_halves() {
        let mut f = FakeCrazyradio::pa_dev();
        out(&mut f, usb::request::ACK_ENABLE, 0, &[]).expect("ack off");
        f.write_bulk(EP_OUT, &[7; 40], T).expect("pair");
        f.write_bulk(EP_OUT, &[8; 12], T).expect("single");
        assert_eq!(f.write_bulk(EP_OUT, &[9; 33], T), Err(rusb::Error::Pipe));
        let st = f.state();
        let lens: Vec<usize> = st.air.iter().map(|p| p.payload.len()).collect();
        assert_eq!(lens, vec![20, 20, 12]);
        assert!(st.pending_in.is_empty(), "nothing to read with ack off");
        drop(st);
        let mut buf = [0; 64];
        assert_eq!(f.read_bulk(EP_IN, &mut buf, T), Err(rusb::Error::Timeout));
    }

    #[test]
    fn bootloader_and_unplug_take_the_device_away() {
        let mut f = FakeCrazyradio::pa();
        out(&mut f, usb::request::LAUNCH_BOOTLOADER, 0, &[]).expect("accepted");
        assert!(f.state().bootloader_launched);
        assert_eq!(f.bcd_device(), Err(rusb::Error::NoDevice));
        let mut g = FakeCrazyradio::cr2();
        g.unplug();
        assert_eq!(g.write_bulk(EP_OUT, &[0xFF], T), Err(rusb::Error::NoDevice));
        assert_eq!(g.reset(), Err(rusb::Error::NoDevice));
    }
}
