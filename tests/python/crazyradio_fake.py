"""A PyUSB backend that plays a Crazyradio and writes down every call made to it.

PyUSB's `usb.core.Device` talks to the OS through a backend object (`usb.backend.IBackend`):
descriptors, open/close, configuration, interface claims, control and bulk transfers. This one
has no OS behind it. It answers like a Crazyradio (VID:PID 1915:7777, `bcdDevice` = firmware
version, configuration 1, interface 0, bulk EP 0x01 OUT and 0x81 IN, 64 bytes) and keeps a
small model of the dongle that answers as radiod's fake Crazyradio (`radiod::radio::fake`,
which `crates/radiod/examples/usb_trace.rs` gives radiod's driver) does for these requests:

- EP0 vendor requests set its registers (channel, data rate, address, ack enable, auto-retry
  count, and on a
  Crazyradio 2.0 the inline and radio modes; values those two requests do not have stall);
  the firmware scan (0x21) probes its channel range and answers the IN request with the
  channels that acked;
- a packet written to EP 0x01 is acked when a listener (a Crazyflie) sits on the channel, data
  rate and address the registers (or, in inline mode, the frame) name; the reply (status byte,
  then the listener's ack payload) waits on EP 0x81, or nothing does when ack is off. A packet
  nobody acks spent every retry: its status byte carries the ARC count in bits 4-7, as the
  nRF's retransmit counter does;
- a read of EP 0x81 with nothing waiting times out, as on the real dongle.

`trace` holds every call in the order made, as dicts in the JSON form `usb_trace` prints:
`control` (bmRequestType, bRequest, wValue, wIndex, data hex, and `length` for IN), `bulk_out`,
`bulk_in` (data, or `timeout`), and the setup calls (`open_device`, `set_configuration`,
`claim_interface`, `reset_device`, ...).
"""

import array
from dataclasses import dataclass, field
from types import SimpleNamespace

import usb.backend
import usb.core

VID, PID = 0x1915, 0x7777
EP_OUT, EP_IN = 0x01, 0x81

SET_RADIO_CHANNEL = 0x01
SET_RADIO_ADDRESS = 0x02
SET_DATA_RATE = 0x03
SET_RADIO_ARC = 0x06
ACK_ENABLE = 0x10
SCAN_CHANNELS = 0x21
SET_INLINE_MODE = 0x23
SET_RADIO_MODE = 0x24

# libusb's error numbers, as the libusb1 backend raises them.
LIBUSB_ERROR_TIMEOUT = -7
LIBUSB_ERROR_PIPE = -9


@dataclass
class Listener:
    """A Crazyflie on the air: where it listens and what its ack carries."""

    channel: int
    rate: int  # 0 = 250K, 1 = 1M, 2 = 2M (the SET_DATA_RATE wValue)
    address: bytes
    ack_payload: bytes = b""

    def arg(self):
        """The `--crazyflie` argument of `usb_trace` for this listener."""
        rate = ("250K", "1M", "2M")[self.rate]
        return f"{self.channel}/{rate}/{self.address.hex().upper()}/{self.ack_payload.hex()}"


@dataclass
class DongleState:
    bcd: int
    listeners: list
    # The dongle's power-on registers.
    channel: int = 2
    rate: int = 2
    address: bytes = b"\xe7" * 5
    ack: bool = True
    arc: int = 3
    inline: int = 0
    pending: list = field(default_factory=list)
    scan_result: bytes = b""

    @property
    def is_crazyradio2(self):
        major = self.bcd >> 8
        return major not in (0x00, 0x99)

    def air(self, channel, rate, address):
        """The ack payload of whoever answers, or None."""
        if self.is_crazyradio2 and (rate == 0 or channel > 100):
            return None
        for cf in self.listeners:
            if (cf.channel, cf.rate, cf.address) == (channel, rate, bytes(address)):
                return cf.ack_payload
        return None


def _desc(**fields):
    return SimpleNamespace(**fields)


class FakeCrazyradioBackend(usb.backend.IBackend):
    def __init__(self, bcd, listeners=()):
        super().__init__()
        self.state = DongleState(bcd=bcd, listeners=list(listeners))
        self.trace = []
        self._handles = 0

    def take(self):
        """The calls made since the last take()."""
        out, self.trace = self.trace, []
        return out

    # --- descriptors -------------------------------------------------------------------------

    def enumerate_devices(self):
        yield "crazyradio"

    def get_device_descriptor(self, dev):
        return _desc(
            bLength=18, bDescriptorType=1, bcdUSB=0x0200, bDeviceClass=0, bDeviceSubClass=0,
            bDeviceProtocol=0, bMaxPacketSize0=64, idVendor=VID, idProduct=PID,
            bcdDevice=self.state.bcd, iManufacturer=1, iProduct=2, iSerialNumber=3,
            bNumConfigurations=1, address=7, bus=1, port_number=1, port_numbers=(1,), speed=2,
        )

    def get_configuration_descriptor(self, dev, config):
        if config != 0:
            raise IndexError("one configuration")
        return _desc(
            bLength=9, bDescriptorType=2, wTotalLength=32, bNumInterfaces=1,
            bConfigurationValue=1, iConfiguration=0, bmAttributes=0x80, bMaxPower=50,
            extra_descriptors=[],
        )

    def get_interface_descriptor(self, dev, intf, alt, config):
        if (intf, alt, config) != (0, 0, 0):
            raise IndexError("one interface, one alternate setting")
        return _desc(
            bLength=9, bDescriptorType=4, bInterfaceNumber=0, bAlternateSetting=0,
            bNumEndpoints=2, bInterfaceClass=0xFF, bInterfaceSubClass=0, bInterfaceProtocol=0,
            iInterface=0, extra_descriptors=[],
        )

    def get_endpoint_descriptor(self, dev, ep, intf, alt, config):
        if (intf, alt, config) != (0, 0, 0) or ep not in (0, 1):
            raise IndexError("two endpoints")
        return _desc(
            bLength=7, bDescriptorType=5, bEndpointAddress=(EP_IN, EP_OUT)[ep],
            bmAttributes=0x02, wMaxPacketSize=64, bInterval=0, bRefresh=0, bSynchAddress=0,
            extra_descriptors=[],
        )

    # --- handle and setup calls --------------------------------------------------------------

    def open_device(self, dev):
        self.trace.append({"kind": "open_device"})
        self._handles += 1
        return self._handles

    def close_device(self, dev_handle):
        self.trace.append({"kind": "close_device"})

    def set_configuration(self, dev_handle, config_value):
        self.trace.append({"kind": "set_configuration", "value": config_value})

    def get_configuration(self, dev_handle):
        self.trace.append({"kind": "get_configuration"})
        return 1

    def claim_interface(self, dev_handle, intf):
        self.trace.append({"kind": "claim_interface", "interface": intf})

    def release_interface(self, dev_handle, intf):
        self.trace.append({"kind": "release_interface", "interface": intf})

    def reset_device(self, dev_handle):
        self.trace.append({"kind": "reset"})

    # --- transfers ---------------------------------------------------------------------------

    def ctrl_transfer(self, dev_handle, bmRequestType, bRequest, wValue, wIndex, data, timeout):
        entry = {
            "kind": "control", "request_type": bmRequestType, "request": bRequest,
            "value": wValue, "index": wIndex,
        }
        if bmRequestType & 0x80:
            # The one IN request the drivers make is the firmware scan's result.
            answer = self.state.scan_result if bRequest == SCAN_CHANNELS else b""
            answer = answer[: len(data)]
            data[: len(answer)] = array.array("B", answer)
            entry.update(length=len(data), data=answer.hex())
            self.trace.append(entry)
            return len(answer)
        payload = bytes(data)
        entry["data"] = payload.hex()
        self.trace.append(entry)
        self._control_out(bRequest, wValue, wIndex, payload)
        return len(payload)

    def _control_out(self, request, value, index, data):
        s = self.state
        stall = usb.core.USBError("Pipe error", LIBUSB_ERROR_PIPE)
        if request == SET_RADIO_CHANNEL:
            s.channel = value
        elif request == SET_RADIO_ADDRESS:
            if len(data) != 5:
                raise stall
            s.address = data
        elif request == SET_DATA_RATE:
            s.rate = value
        elif request == ACK_ENABLE:
            s.ack = value != 0
        elif request == SET_RADIO_ARC:
            s.arc = value & 0x0F
        elif request == SET_INLINE_MODE:
            if not s.is_crazyradio2 or value > 2:
                raise stall
            s.inline = value
        elif request == SET_RADIO_MODE:
            if not s.is_crazyradio2 or value > 1:
                raise stall
        elif request == SCAN_CHANNELS:
            # The firmware's scan: the probe on start..stop (by 2 at 2M), keep what acks; the
            # radio stays on the last channel scanned.
            channels = list(range(value, index + 1, 2 if s.rate == 2 else 1))
            s.scan_result = bytes(c for c in channels if s.air(c, s.rate, s.address) is not None)
            s.channel = channels[-1] if channels else value
        # Setting a per-frame register over EP0 leaves inline mode (Crazyradio 2.0).
        if request in (SET_RADIO_CHANNEL, SET_RADIO_ADDRESS, SET_DATA_RATE, ACK_ENABLE):
            s.inline = 0

    def bulk_write(self, dev_handle, ep, intf, data, timeout):
        payload = bytes(data)
        self.trace.append({"kind": "bulk_out", "endpoint": ep, "data": payload.hex()})
        s = self.state
        if s.inline == 0:
            if s.ack:
                acked = s.air(s.channel, s.rate, s.address)
                reply = bytes([s.arc << 4]) if acked is None else b"\x01" + acked
                s.pending.append(reply)
            return len(payload)
        # Inline frame: [len, flags, channel, address x5, payload]; always answered.
        flags, channel, address = payload[1], payload[2], payload[3:8]
        rate, ack = flags & 0x03, bool(flags & 0x10)
        invalid = s.is_crazyradio2 and (rate == 0 or channel > 100)
        acked = s.air(channel, rate, address) if ack and not invalid else None
        status = (1 if acked is not None else 0) | (0x04 if invalid else 0)
        if ack and not invalid and acked is None:
            status |= s.arc << 4
        reply = bytearray([0, status])
        if s.inline == 2:
            reply.append(40 if acked is not None else 0)
        reply += acked or b""
        reply[0] = len(reply)
        s.pending.append(bytes(reply))
        return len(payload)

    def bulk_read(self, dev_handle, ep, intf, buff, timeout):
        s = self.state
        if not s.pending:
            self.trace.append({"kind": "bulk_in", "endpoint": ep, "timeout": True})
            raise usb.core.USBTimeoutError("Operation timed out", LIBUSB_ERROR_TIMEOUT)
        reply = s.pending.pop(0)[: len(buff)]
        buff[: len(reply)] = array.array("B", reply)
        self.trace.append({"kind": "bulk_in", "endpoint": ep, "data": reply.hex()})
        return len(reply)


def find_crazyradio(backend):
    """The `usb.core.Device` that cflib's `Crazyradio(device=...)` takes."""
    dev = usb.core.find(idVendor=VID, idProduct=PID, backend=backend)
    assert dev is not None, "the fake backend enumerates one Crazyradio"
    return dev
