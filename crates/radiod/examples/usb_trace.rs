//! Runs radiod's Crazyradio driver ([`radiod::radio::Crazyradio`]) on a recording USB device
//! and prints every USB call it makes, as JSON, one line per operation. The conformance test
//! `tests/python/test_crazyradio_usb.py` drives cflib's driver through a PyUSB backend that
//! plays the same dongle, and compares the two traces.
//!
//! ```text
//! echo '[{"op":"exchange","channel":80,"rate":"2M","address":"E7E7E7E7E7","data":"ff"}]' \
//!   | cargo run -q -p radiod --example usb_trace -- --bcd 0x9955 --inline off \
//!       --crazyflie 80/2M/E7E7E7E7E7/a1b2
//! ```
//!
//! Operations (stdin, one JSON array), each on the driver's public API:
//! - `exchange` {channel, rate, address, data}: [`Crazyradio::exchange`];
//! - `set_power` {value}, `set_arc` {value}, `set_ard` {raw}: [`Crazyradio::configure`] with
//!   that one field changed;
//! - `broadcast` {channel, rate, data}: [`Crazyradio::broadcast`];
//! - `broadcast_pair` {channel, rate, a, b}: [`Crazyradio::broadcast_pair`];
//! - `scan` {address}: [`Crazyradio::scan`] of every rate and channel, host-driven;
//! - `scan_firmware` {address, rate}: the same on one rate, by the dongle's firmware (0x21).
//!
//! The open sequence ([`Crazyradio::open`]) is printed first, as the operation `open`.
//! Output per operation: `{"op", "transfers": [...], "result" | "error"}`. A transfer is
//! `{"kind": "control", "request_type", "request", "value", "index", "data"}` (for an IN
//! request `"length"` is wLength and `"data"` what the dongle answered), `{"kind": "bulk_out",
//! "endpoint", "data"}`, `{"kind": "bulk_in", "endpoint", "data"}` or `{..., "timeout": true}`,
//! `{"kind": "reset"}` or `{"kind": "claim_interface", "interface"}`. Bytes are lower-case hex.
//!
//! The device is radiod's fake Crazyradio ([`radiod::radio::fake`], feature `test-util`, which
//! the example gets through the crate's dev-dependency) behind a recorder that logs each call
//! and what it returned. Each `--crazyflie` is a [`FakeCrazyflie`] on that channel, rate and
//! address that acks at once with the given payload, without the power-detector bit. A read
//! with nothing waiting times out, as on the real dongle.

use std::cell::RefCell;
use std::io::Read as _;
use std::rc::Rc;
use std::time::Duration;

use anyhow::{anyhow, bail, Context as _};
use serde_json::{json, Value};

use crtp::safelink::Frame;
use crtp::uri::{Address, DataRate, RadioChannel};
use crtp::usb::{Ard, AutoRetry, InlineMode, Power};
use radiod::radio::fake::{FakeCrazyflie, FakeCrazyradio};
use radiod::radio::{
    BroadcastTarget, Crazyradio, OpenConfig, RadioConfig, ScanMethod, ScanRequest, Target,
    UsbDevice,
};

/// The log of every call, shared so that it can be read while the driver owns the device.
type Log = Rc<RefCell<Vec<Value>>>;

/// The [`UsbDevice`] the driver is given: the fake dongle, with every call logged.
#[derive(Debug, Clone)]
struct Recorder {
    dongle: FakeCrazyradio,
    log: Log,
}

impl Recorder {
    fn push(&self, entry: Value) {
        self.log.borrow_mut().push(entry);
    }
}

fn hex(b: &[u8]) -> String {
    b.iter().map(|x| format!("{x:02x}")).collect()
}

fn unhex(s: &str) -> anyhow::Result<Vec<u8>> {
    if !s.len().is_multiple_of(2) {
        bail!("odd-length hex {s:?}");
    }
    (0..s.len())
        .step_by(2)
        .map(|i| {
            s.get(i..i + 2)
                .and_then(|d| u8::from_str_radix(d, 16).ok())
                .ok_or_else(|| anyhow!("bad hex {s:?}"))
        })
        .collect()
}

impl UsbDevice for Recorder {
    fn write_control(
        &mut self,
        request_type: u8,
        request: u8,
        value: u16,
        index: u16,
        data: &[u8],
        timeout: Duration,
    ) -> rusb::Result<usize> {
        self.push(json!({
            "kind": "control", "request_type": request_type, "request": request,
            "value": value, "index": index, "data": hex(data),
        }));
        self.dongle
            .write_control(request_type, request, value, index, data, timeout)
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
        let r = self
            .dongle
            .read_control(request_type, request, value, index, buf, timeout);
        let n = *r.as_ref().unwrap_or(&0);
        self.push(json!({
            "kind": "control", "request_type": request_type, "request": request,
            "value": value, "index": index, "length": buf.len(),
            "data": hex(buf.get(..n).unwrap_or(&[])),
        }));
        r
    }

    fn write_bulk(&mut self, endpoint: u8, data: &[u8], timeout: Duration) -> rusb::Result<usize> {
        self.push(json!({"kind": "bulk_out", "endpoint": endpoint, "data": hex(data)}));
        self.dongle.write_bulk(endpoint, data, timeout)
    }

    fn read_bulk(
        &mut self,
        endpoint: u8,
        buf: &mut [u8],
        timeout: Duration,
    ) -> rusb::Result<usize> {
        let r = self.dongle.read_bulk(endpoint, buf, timeout);
        match r {
            Ok(n) => self.push(json!({
                "kind": "bulk_in", "endpoint": endpoint, "data": hex(buf.get(..n).unwrap_or(&[])),
            })),
            Err(rusb::Error::Timeout) => {
                self.push(json!({"kind": "bulk_in", "endpoint": endpoint, "timeout": true}))
            }
            Err(e) => {
                self.push(json!({"kind": "bulk_in", "endpoint": endpoint, "error": e.to_string()}))
            }
        }
        r
    }

    fn reset(&mut self) -> rusb::Result<()> {
        self.push(json!({"kind": "reset"}));
        self.dongle.reset()
    }

    fn claim_interface(&mut self, interface: u8) -> rusb::Result<()> {
        self.push(json!({"kind": "claim_interface", "interface": interface}));
        self.dongle.claim_interface(interface)
    }

    fn bcd_device(&self) -> rusb::Result<u16> {
        // A descriptor read: the OS has it cached, no transfer.
        self.dongle.bcd_device()
    }

    fn serial_number(&mut self) -> rusb::Result<Option<String>> {
        self.dongle.serial_number()
    }
}

struct Args {
    bcd: u16,
    inline: InlineMode,
    listeners: Vec<FakeCrazyflie>,
}

fn parse_args() -> anyhow::Result<Args> {
    let mut args = Args {
        bcd: 0x9955,
        inline: InlineMode::Off,
        listeners: Vec::new(),
    };
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        let mut value = || it.next().ok_or_else(|| anyhow!("{flag} needs a value"));
        match flag.as_str() {
            "--bcd" => {
                let v = value()?;
                args.bcd = u16::from_str_radix(v.trim_start_matches("0x"), 16)
                    .with_context(|| format!("--bcd {v}"))?;
            }
            "--inline" => {
                args.inline = match value()?.as_str() {
                    "off" => InlineMode::Off,
                    "on" => InlineMode::On,
                    "rssi" => InlineMode::OnWithRssi,
                    other => bail!("--inline {other}: off, on or rssi"),
                };
            }
            "--crazyflie" => {
                // CHANNEL/RATE/ADDRESS[/ACK_PAYLOAD_HEX]
                let v = value()?;
                let parts: Vec<&str> = v.split('/').collect();
                let (ch, rate, addr) = match parts.as_slice() {
                    [c, r, a] | [c, r, a, _] => (c, r, a),
                    _ => bail!("--crazyflie {v}: CHANNEL/RATE/ADDRESS[/ACK_HEX]"),
                };
                let rate: DataRate = rate.parse().map_err(|e| anyhow!("{v}: {e}"))?;
                let addr: Address = addr.parse().map_err(|e| anyhow!("{v}: {e}"))?;
                let ch: u8 = ch.parse().with_context(|| v.clone())?;
                let ch = RadioChannel::new(ch).ok_or_else(|| anyhow!("{v}: channel 0-125"))?;
                let payload = unhex(parts.get(3).copied().unwrap_or(""))?;
                let mut cf = FakeCrazyflie::new(ch, rate, addr);
                cf.power_detector = false;
                cf.idle_payload = Frame::try_from(payload.as_slice())
                    .map_err(|_| anyhow!("{v}: an ack payload is at most 32 bytes"))?;
                args.listeners.push(cf);
            }
            other => bail!("unknown argument {other}"),
        }
    }
    Ok(args)
}

fn field<'a>(op: &'a Value, name: &str) -> anyhow::Result<&'a Value> {
    op.get(name).ok_or_else(|| anyhow!("{op}: no {name:?}"))
}
fn str_field<'a>(op: &'a Value, name: &str) -> anyhow::Result<&'a str> {
    field(op, name)?
        .as_str()
        .ok_or_else(|| anyhow!("{op}: {name:?} is not a string"))
}
fn u8_field(op: &Value, name: &str) -> anyhow::Result<u8> {
    field(op, name)?
        .as_u64()
        .and_then(|v| u8::try_from(v).ok())
        .ok_or_else(|| anyhow!("{op}: {name:?} is not a byte"))
}
fn channel(op: &Value) -> anyhow::Result<RadioChannel> {
    RadioChannel::new(u8_field(op, "channel")?).ok_or_else(|| anyhow!("{op}: channel"))
}
fn rate(op: &Value) -> anyhow::Result<DataRate> {
    str_field(op, "rate")?
        .parse()
        .map_err(|e| anyhow!("{op}: {e}"))
}
fn address(op: &Value) -> anyhow::Result<Address> {
    str_field(op, "address")?
        .parse()
        .map_err(|e| anyhow!("{op}: {e}"))
}

/// Run one operation; `Ok(Err(..))` is the driver refusing it, which is part of the trace.
fn run_op(
    radio: &mut Crazyradio<Recorder>,
    config: &mut RadioConfig,
    op: &Value,
) -> anyhow::Result<Result<Value, String>> {
    let name = str_field(op, "op")?;
    let result = match name {
        "exchange" => {
            let target = Target {
                channel: channel(op)?,
                rate: rate(op)?,
                address: address(op)?,
            };
            radio
                .exchange(target, &unhex(str_field(op, "data")?)?)
                .map(|reply| {
                    json!({
                        "acked": reply.acked(),
                        "retries": reply.ack.status.retries,
                        "payload": hex(reply.payload()),
                    })
                })
        }
        "set_power" | "set_arc" | "set_ard" => {
            let bad = || anyhow!("{op}: value out of range");
            match name {
                "set_power" => {
                    config.power =
                        Power::from_wvalue(u8_field(op, "value")?.into()).ok_or_else(bad)?
                }
                "set_arc" => config.arc = AutoRetry::new(u8_field(op, "value")?).ok_or_else(bad)?,
                _ => config.ard = Ard::from_raw(u8_field(op, "raw")?).ok_or_else(bad)?,
            }
            radio.configure(*config).map(|()| Value::Null)
        }
        "broadcast" => {
            let target = BroadcastTarget {
                channel: channel(op)?,
                rate: rate(op)?,
            };
            radio
                .broadcast(target, &unhex(str_field(op, "data")?)?)
                .map(|()| Value::Null)
        }
        "broadcast_pair" => {
            let target = BroadcastTarget {
                channel: channel(op)?,
                rate: rate(op)?,
            };
            let (a, b) = (unhex(str_field(op, "a")?)?, unhex(str_field(op, "b")?)?);
            radio.broadcast_pair(target, &a, &b).map(|()| Value::Null)
        }
        "scan" | "scan_firmware" => {
            let mut request = ScanRequest::all(address(op)?);
            if name == "scan_firmware" {
                request.rates = vec![rate(op)?];
                request.method = ScanMethod::Firmware;
            }
            radio.scan(&request).map(|hits| {
                hits.iter()
                    .map(|h| json!({"channel": h.channel.get(), "rate": h.rate.to_string()}))
                    .collect()
            })
        }
        other => bail!("unknown op {other:?}"),
    };
    Ok(result.map_err(|e| e.to_string()))
}

fn emit(log: &Log, op: &str, result: Result<Value, String>) {
    let transfers = std::mem::take(&mut *log.borrow_mut());
    let mut line = json!({"op": op, "transfers": transfers});
    match result {
        Ok(v) => line["result"] = v,
        Err(e) => line["error"] = Value::String(e),
    }
    println!("{line}");
}

fn main() -> anyhow::Result<()> {
    let args = parse_args()?;
    let mut input = String::new();
    std::io::stdin().read_to_string(&mut input)?;
    let ops: Vec<Value> = if input.trim().is_empty() {
        Vec::new()
    } else {
        serde_json::from_str(&input).context("stdin: a JSON array of operations")?
    };
    let dongle = args.listeners.into_iter().fold(
        FakeCrazyradio::new(args.bcd),
        FakeCrazyradio::with_crazyflie,
    );
    let log = Log::default();
    let device = Recorder {
        dongle,
        log: log.clone(),
    };
    let mut config = RadioConfig::default();
    let open = OpenConfig {
        // cflib resets on Linux, and so does radiod by default there: trace the same on
        // every host.
        usb_reset: true,
        inline_mode: args.inline,
        radio: config,
        ..OpenConfig::default()
    };
    let mut radio = match Crazyradio::open(device, open) {
        Ok(radio) => {
            let info = radio.info();
            let result = json!({
                "version": info.version.to_string(),
                "outdated": info.outdated,
                "inline_mode": format!("{:?}", info.inline_mode),
            });
            emit(&log, "open", Ok(result));
            radio
        }
        Err(e) => {
            emit(&log, "open", Err(e.to_string()));
            return Ok(());
        }
    };
    for op in &ops {
        let result = run_op(&mut radio, &mut config, op)?;
        emit(&log, str_field(op, "op")?, result);
    }
    Ok(())
}
