//! Ports 10–12: the thesis's services, exactly as `docs/protocol.md` specifies them.
//!
//! Port 10, controller update ([`Controller`]):
//!
//! | ch | dir | payload | bytes | kind |
//! |---|---|---|---|---|
//! | 0 | up | `[0x00]` | 1 | `type_query` |
//! | 0 | down | `[0x00, type]` | 2 | `type_reply` |
//! | 0 | up | `[0x01, type]` | 2 | `select` |
//! | 0 | down | `[0x01, type, status]` | 3 | `select_reply` |
//! | 1 | up | `[0x01, index, kp f32, ki f32, kd f32, i_limit f32]` | 18 | `pid_gains` |
//! | 1 | down | `[0x01, index, status]` | 3 | `pid_reply` |
//! | 1 | up | `[0x02, row, col, n, k f32 × n]`, 1 ≤ n ≤ 6 | 4 + 4n | `sgsf_gains` |
//! | 1 | down | `[0x02, row, col, status]` | 4 | `sgsf_reply` |
//! | 2 | up | `[enable]` (0 or 1) | 1 | `thrust_control` |
//! | 2 | down | `[enable, status]` | 2 | `thrust_control_reply` |
//!
//! Port 11, computation ([`Computation`]):
//!
//! | ch | dir | payload | bytes | kind |
//! |---|---|---|---|---|
//! | 0 | up | `[0x00]` | 1 | `type_query` |
//! | 0 | down | `[0x00, type, enabled, rate_hz u16]` | 5 | `type_reply` |
//! | 1 | both | `[0x01, src, x̂, ŷ, ẑ, α, β, γ, range]` (f32) | 30 | `localization_data` |
//! | 1 | both | `[type ≠ 1, src, data ≤ 28]` | 2 + n | `data` |
//! | 2 | up | `[0x00, enable]` | 2 | `enable` |
//! | 2 | up | `[0x01, 0x01, step_h, k1, k2, k3 f32, agent, tdma_slot]` | 20 | `update_localization` |
//! | 2 | up | `[0x01, type ≠ 1, data ≤ 28]` | 2 + n | `update` |
//! | 2 | up | `[0x02, rate_hz u16]`, 1–1000 | 3 | `set_rate` |
//! | 2 | up | `[0x03, type, encoding, scale_exp i8]` | 4 | `set_encoding` |
//! | 2 | up | `[0x05, period_ms u16]`, 0 or 10–10 000 | 3 | `set_telemetry` |
//! | 2 | down | `[opcode, status]` | 2 | `configure_reply` |
//! | 3 | down | `[0x01, encoding, scale_exp, src, x̂, ŷ, ẑ, α, β, γ, range]` (16-bit) | 18 | `localization_compact` |
//! | 3 | down | the 18 bytes above, then a [`TelemetryRecord`] (12) | 30 | `localization_compact_telemetry` |
//! | 3 | down | `[0x00]`, then a [`TelemetryRecord`] (12) | 13 | `telemetry` |
//! | 3 | up | `[0x01, encoding, scale_exp, n × {src, x̂, ŷ, ẑ, α, β, γ}]` (16-bit), n = 1–2 | 3 + 13n | `localization_packed` |
//!
//! Port 12, thesis commander ([`ThesisCommander`], send-only, NED frame, m and rad):
//!
//! | ch | payload | bytes | kind |
//! |---|---|---|---|
//! | 0 | `[x, y, z, yaw f32]` | 16 | `position_data` |
//! | 1 | `[x, y, z, yaw f32, base_thrust u16, flags u8]` | 19 | `setpoint` |
//!
//! Validation: the codec refuses, in both directions, what the layout cannot carry or the doc
//! calls invalid for a request (non-finite floats, PID index > 8, SGSF block outside the 4×24
//! matrix, negative `i_limit`, localization update parameters out of range, rate outside
//! 1–1000 Hz, thrust enable other than 0/1). Enumerations whose unknown values the firmware
//! answers with a status (`select`'s controller type, computation types) keep them as
//! `Other(u8)`. Reply fields that echo request bytes (PID index, SGSF row/col) stay raw `u8`,
//! because the firmware echoes an out-of-range index together with `ERANGE`.

use crate::error::{DecodeError, EncodeError};
use crate::header::{Channel, Direction, Port};
use crate::localization::rest_bytes;
use crate::message::Service;
use crate::wire::{Reader, Writer};
use arrayvec::ArrayVec;

/// Status bytes on ports 10–12 are C errno numbers, like the stock services' results: one
/// type for all of them.
pub use crate::value::Errno as Status;

/// The controller a port-10 packet selects or reports.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(rename_all = "snake_case"))]
pub enum ControllerType {
    /// 0: motors follow the base thrust only.
    Bypass,
    /// 1: nine nested PIDs (thesis 7.1).
    Pid,
    /// 2: 4×24 static-gain state feedback (thesis 7.2).
    Sgsf,
    /// A value the doc does not define; the firmware answers `EINVAL`.
    Other(u8),
}

impl From<u8> for ControllerType {
    fn from(b: u8) -> Self {
        match b {
            0 => ControllerType::Bypass,
            1 => ControllerType::Pid,
            2 => ControllerType::Sgsf,
            o => ControllerType::Other(o),
        }
    }
}

impl From<ControllerType> for u8 {
    fn from(t: ControllerType) -> u8 {
        match t {
            ControllerType::Bypass => 0,
            ControllerType::Pid => 1,
            ControllerType::Sgsf => 2,
            ControllerType::Other(o) => o,
        }
    }
}

/// The distributed computation a port-11 packet concerns.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(rename_all = "snake_case"))]
pub enum ComputationType {
    /// 0: no computation installed.
    None,
    /// 1: distributed localization (thesis chapter 8).
    Localization,
    /// Any other type: carried as opaque data.
    Other(u8),
}

impl From<u8> for ComputationType {
    fn from(b: u8) -> Self {
        match b {
            0 => ComputationType::None,
            1 => ComputationType::Localization,
            o => ComputationType::Other(o),
        }
    }
}

impl From<ComputationType> for u8 {
    fn from(t: ComputationType) -> u8 {
        match t {
            ComputationType::None => 0,
            ComputationType::Localization => 1,
            ComputationType::Other(o) => o,
        }
    }
}

/// Which of the nine PIDs a gain packet writes (thesis figure 4.1 order).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(rename_all = "snake_case"))]
pub enum PidIndex {
    X,
    Y,
    Z,
    Roll,
    Pitch,
    Yaw,
    RollRate,
    PitchRate,
    YawRate,
}

impl PidIndex {
    pub const ALL: [PidIndex; 9] = [
        PidIndex::X,
        PidIndex::Y,
        PidIndex::Z,
        PidIndex::Roll,
        PidIndex::Pitch,
        PidIndex::Yaw,
        PidIndex::RollRate,
        PidIndex::PitchRate,
        PidIndex::YawRate,
    ];

    /// The index byte, 0–8.
    pub const fn get(self) -> u8 {
        self as u8
    }

    /// The PID for an index byte, if it is 0–8.
    pub fn new(b: u8) -> Option<PidIndex> {
        PidIndex::ALL.get(usize::from(b)).copied()
    }
}

/// SGSF matrix shape: 4 input rows, 12 states plus 12 error integrals.
pub const SGSF_ROWS: u8 = 4;
pub const SGSF_COLS: u8 = 24;
/// Most gains one SGSF packet carries.
pub const SGSF_MAX_PER_PACKET: usize = 6;
/// Most opaque data bytes in a computation data or update packet.
pub const MAX_COMPUTATION_DATA: usize = 28;

/// Port 10.
#[derive(Debug, Clone, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(tag = "kind", rename_all = "snake_case"))]
pub enum Controller {
    /// Ch 0 up: which controller is active?
    TypeQuery {},
    /// Ch 0 down.
    TypeReply { controller: ControllerType },
    /// Ch 0 up: switch (bumplessly) to `controller`.
    Select { controller: ControllerType },
    /// Ch 0 down: `controller` is the one now active.
    SelectReply {
        controller: ControllerType,
        status: Status,
    },
    /// Ch 1 up. Gains are in the firmware's units; all finite, `i_limit ≥ 0`.
    PidGains {
        index: PidIndex,
        kp: f32,
        ki: f32,
        kd: f32,
        i_limit: f32,
    },
    /// Ch 1 down. `index` is the request's byte echoed (possibly > 8, with `ERANGE`).
    PidReply { index: u8, status: Status },
    /// Ch 1 up: `K[row][col .. col + k.len()]`.
    SgsfGains {
        row: u8,
        col: u8,
        k: ArrayVec<f32, SGSF_MAX_PER_PACKET>,
    },
    /// Ch 1 down.
    SgsfReply { row: u8, col: u8, status: Status },
    /// Ch 2 up: thrust controller on or off.
    ThrustControl { enable: bool },
    /// Ch 2 down.
    ThrustControlReply { enable: bool, status: Status },
}

fn unknown(port: Port, what: &'static str, value: u8) -> DecodeError {
    DecodeError::UnknownType {
        port: port.get(),
        what,
        value,
    }
}

fn unknown_channel(port: Port, channel: Channel) -> DecodeError {
    DecodeError::UnknownChannel {
        port: port.get(),
        channel: channel.get(),
    }
}

/// A strict 0/1 byte, for the layouts that answer other values with `EINVAL`.
fn strict_bool(b: u8, field: &'static str) -> Result<bool, DecodeError> {
    match b {
        0 => Ok(false),
        1 => Ok(true),
        _ => Err(DecodeError::Invalid {
            field,
            reason: "must be 0 or 1",
        }),
    }
}

fn check_pid(i_limit: f32) -> Result<(), &'static str> {
    if i_limit >= 0.0 {
        Ok(())
    } else {
        Err("must be >= 0")
    }
}

fn check_sgsf(row: u8, col: u8, n: usize) -> Result<(), (&'static str, &'static str)> {
    if !(1..=SGSF_MAX_PER_PACKET).contains(&n) {
        return Err(("n", "1 to 6 gains per packet"));
    }
    if row >= SGSF_ROWS {
        return Err(("row", "the SGSF matrix has rows 0-3"));
    }
    if usize::from(col) + n > usize::from(SGSF_COLS) {
        return Err(("col", "col + n exceeds the 24 SGSF columns"));
    }
    Ok(())
}

impl Service for Controller {
    const PORT: Port = Port::CONTROLLER;

    fn decode(dir: Direction, channel: Channel, payload: &[u8]) -> Result<Self, DecodeError> {
        let mut r = Reader::new(payload);
        let up = dir == Direction::Uplink;
        let m = match channel.get() {
            0 => match (r.u8("controller command")?, up) {
                (0, true) => Controller::TypeQuery {},
                (0, false) => Controller::TypeReply {
                    controller: r.u8("controller type")?.into(),
                },
                (1, true) => Controller::Select {
                    controller: r.u8("controller type")?.into(),
                },
                (1, false) => Controller::SelectReply {
                    controller: r.u8("controller type")?.into(),
                    status: r.u8("status")?.into(),
                },
                (v, _) => return Err(unknown(Self::PORT, "controller command", v)),
            },
            1 => match (r.u8("controller")?, up) {
                (1, true) => {
                    let b = r.u8("index")?;
                    let index = PidIndex::new(b).ok_or(DecodeError::Invalid {
                        field: "index",
                        reason: "PID index must be 0-8",
                    })?;
                    let kp = r.f32_finite("kp")?;
                    let ki = r.f32_finite("ki")?;
                    let kd = r.f32_finite("kd")?;
                    let i_limit = r.f32_finite("i_limit")?;
                    check_pid(i_limit).map_err(|reason| DecodeError::Invalid {
                        field: "i_limit",
                        reason,
                    })?;
                    Controller::PidGains {
                        index,
                        kp,
                        ki,
                        kd,
                        i_limit,
                    }
                }
                (1, false) => Controller::PidReply {
                    index: r.u8("index")?,
                    status: r.u8("status")?.into(),
                },
                (2, true) => {
                    let row = r.u8("row")?;
                    let col = r.u8("col")?;
                    let n = usize::from(r.u8("n")?);
                    check_sgsf(row, col, n)
                        .map_err(|(field, reason)| DecodeError::Invalid { field, reason })?;
                    let mut k = ArrayVec::new();
                    for _ in 0..n {
                        // Cannot overflow: n ≤ SGSF_MAX_PER_PACKET was checked.
                        let _ = k.try_push(r.f32_finite("k")?);
                    }
                    Controller::SgsfGains { row, col, k }
                }
                (2, false) => Controller::SgsfReply {
                    row: r.u8("row")?,
                    col: r.u8("col")?,
                    status: r.u8("status")?.into(),
                },
                (v, _) => return Err(unknown(Self::PORT, "controller", v)),
            },
            2 => {
                let enable = strict_bool(r.u8("enable")?, "enable")?;
                if up {
                    Controller::ThrustControl { enable }
                } else {
                    Controller::ThrustControlReply {
                        enable,
                        status: r.u8("status")?.into(),
                    }
                }
            }
            _ => return Err(unknown_channel(Self::PORT, channel)),
        };
        r.finish("controller packet")?;
        Ok(m)
    }

    fn channel(&self) -> Channel {
        use Controller::*;
        match self {
            TypeQuery {} | TypeReply { .. } | Select { .. } | SelectReply { .. } => Channel::C0,
            PidGains { .. } | PidReply { .. } | SgsfGains { .. } | SgsfReply { .. } => Channel::C1,
            ThrustControl { .. } | ThrustControlReply { .. } => Channel::C2,
        }
    }

    fn encode_payload(&self, w: &mut Writer) -> Result<(), EncodeError> {
        use Controller::*;
        match self {
            TypeQuery {} => w.u8(0),
            TypeReply { controller } => {
                w.u8(0)?;
                w.u8((*controller).into())
            }
            Select { controller } => {
                w.u8(1)?;
                w.u8((*controller).into())
            }
            SelectReply { controller, status } => {
                w.u8(1)?;
                w.u8((*controller).into())?;
                w.u8((*status).into())
            }
            PidGains {
                index,
                kp,
                ki,
                kd,
                i_limit,
            } => {
                w.u8(1)?;
                w.u8(index.get())?;
                w.f32_finite(*kp, "kp")?;
                w.f32_finite(*ki, "ki")?;
                w.f32_finite(*kd, "kd")?;
                w.f32_finite(*i_limit, "i_limit")?;
                check_pid(*i_limit).map_err(|reason| EncodeError::Invalid {
                    field: "i_limit",
                    reason,
                })
            }
            PidReply { index, status } => {
                w.u8(1)?;
                w.u8(*index)?;
                w.u8((*status).into())
            }
            SgsfGains { row, col, k } => {
                check_sgsf(*row, *col, k.len())
                    .map_err(|(field, reason)| EncodeError::Invalid { field, reason })?;
                w.u8(2)?;
                w.u8(*row)?;
                w.u8(*col)?;
                // k.len() ≤ 6 was just checked.
                w.u8(k.len() as u8)?;
                for &v in k {
                    w.f32_finite(v, "k")?;
                }
                Ok(())
            }
            SgsfReply { row, col, status } => {
                w.u8(2)?;
                w.u8(*row)?;
                w.u8(*col)?;
                w.u8((*status).into())
            }
            ThrustControl { enable } => w.u8(u8::from(*enable)),
            ThrustControlReply { enable, status } => {
                w.u8(u8::from(*enable))?;
                w.u8((*status).into())
            }
        }
    }
}

/// Port 11.
#[derive(Debug, Clone, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(tag = "kind", rename_all = "snake_case"))]
pub enum Computation {
    /// Ch 0 up.
    TypeQuery {},
    /// Ch 0 down.
    TypeReply {
        computation: ComputationType,
        enabled: bool,
        rate_hz: u16,
    },
    /// Ch 1, either direction: one agent's localization state (NED, m). The seven estimates
    /// must be finite; `range_m` is for logging and may be anything.
    LocalizationData {
        src_agent: u8,
        x_hat_m: f32,
        y_hat_m: f32,
        z_hat_m: f32,
        alpha: f32,
        beta: f32,
        gamma: f32,
        range_m: f32,
    },
    /// Ch 1, either direction: data of a computation type other than localization.
    Data {
        computation: ComputationType,
        src_agent: u8,
        #[cfg_attr(feature = "serde", serde(with = "crate::serde_util::hex_bytes"))]
        data: ArrayVec<u8, MAX_COMPUTATION_DATA>,
    },
    /// Ch 2 up, opcode 0. Any non-zero byte decodes as `true`.
    Enable { enable: bool },
    /// Ch 2 up, opcode 1 for type 1. `step_h > 0`, gains finite and `≥ 0`, `agent < 16`,
    /// `tdma_slot < 16`.
    UpdateLocalization {
        step_h: f32,
        k1: f32,
        k2: f32,
        k3: f32,
        agent: u8,
        tdma_slot: u8,
    },
    /// Ch 2 up, opcode 1 for another type: opaque parameters.
    Update {
        computation: ComputationType,
        #[cfg_attr(feature = "serde", serde(with = "crate::serde_util::hex_bytes"))]
        data: ArrayVec<u8, MAX_COMPUTATION_DATA>,
    },
    /// Ch 2 up, opcode 2: 1–1000 Hz.
    SetRate { rate_hz: u16 },
    /// Ch 2 up, opcode 3: how the installed computation sends its state from now on.
    SetEncoding {
        computation: ComputationType,
        encoding: StateEncoding,
    },
    /// Ch 2 up, opcode 4: bias estimation in the installed computation (localization):
    /// `[0x04, type u8, mode u8, gain f32]`, `gain` finite in `0..=`[`BIAS_GAIN_MAX`], then
    /// `hold_s f32` (finite, `0..=`[`BIAS_HOLD_MAX_S`]) when it is not 0: the bias stays put
    /// for the computation's first `hold_s` seconds of its own time after each enable. A
    /// 7-byte packet is a hold of 0, and a hold of 0 is sent as 7 bytes, so a vehicle from
    /// before the hold reads it. Then the [`BiasGate`], `speed_m_s f32, residual_m f32`,
    /// when it is not off (19 bytes, the hold always written); absent: off, and an off gate
    /// is not sent, so a vehicle from before the gate reads the packet.
    SetBiasEstimation {
        computation: ComputationType,
        mode: BiasMode,
        gain: f32,
        hold_s: f32,
        #[cfg_attr(feature = "serde", serde(default))]
        gate: BiasGate,
    },
    /// Ch 2 up, opcode 5: the vehicle sends a [`TelemetryRecord`] every `period_ms` (0 off,
    /// the boot default; else [`TELEMETRY_PERIOD_MS`]) on channel 3, with its next compact
    /// state when one is coming, else alone.
    SetTelemetry { period_ms: u16 },
    /// Ch 2 down: the reply to any opcode.
    ConfigureReply { opcode: u8, status: Status },
    /// Ch 3 down: one agent's localization state in a 16-bit [`StateEncoding`], with its
    /// range (for logging) in the same encoding. Every value is finite.
    LocalizationCompact {
        encoding: StateEncoding,
        state: LocState,
        range_m: f32,
    },
    /// Ch 3 down: [`Computation::LocalizationCompact`]'s 18 bytes and a [`TelemetryRecord`]
    /// (opcode 5), 30 bytes: the state and the health sample in one uplink packet.
    LocalizationCompactTelemetry {
        encoding: StateEncoding,
        state: LocState,
        range_m: f32,
        telemetry: TelemetryRecord,
    },
    /// Ch 3 down, type 0: a [`TelemetryRecord`] alone (opcode 5), when no compact state is
    /// coming to carry it.
    Telemetry { telemetry: TelemetryRecord },
    /// Ch 3 up: one or two agents' states in one packet, each with its source agent, so that
    /// a ring vehicle gets both neighbours' states in one exchange.
    LocalizationPacked {
        encoding: StateEncoding,
        items: ArrayVec<LocState, MAX_PACKED_STATES>,
    },
}

/// Periods opcode 5 accepts besides 0 (off), ms.
pub const TELEMETRY_PERIOD_MS: std::ops::RangeInclusive<u16> = 10..=10_000;
/// Bytes of a [`TelemetryRecord`] on the wire.
pub const TELEMETRY_BYTES: usize = 12;

/// The vehicle's health sample in 12 bytes, so that it fits beside a compact state (18 + 12 =
/// 30): what radiod's health log block (`rfw.mode`, `rfw.wdFallbacks`, `rfw.wdCuts`,
/// `rfw.baseThrust`, `pm.vbat`) carries, with the block's 24-bit ms timestamp. Wire:
/// `[timestamp_ms u24, mode u8, wd_fallbacks u16, wd_cuts u16, base_thrust u16, vbat_mv u16]`.
/// The firmware saturates the counters at 65 535 (the log variables are u32) and rounds the
/// battery to the mV (the log variable is an f32).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct TelemetryRecord {
    /// The firmware's ms clock, 24 bits as in a log sample.
    pub timestamp_ms: u32,
    /// `rfw_mode`: 0 idle, 1 fly, 2 fallback, 3 cut.
    pub mode: u8,
    pub watchdog_fallbacks: u16,
    pub watchdog_cuts: u16,
    pub base_thrust: u16,
    pub vbat_mv: u16,
}

impl TelemetryRecord {
    fn read(r: &mut Reader) -> Result<TelemetryRecord, DecodeError> {
        Ok(TelemetryRecord {
            timestamp_ms: r.u24("telemetry timestamp_ms")?,
            mode: r.u8("telemetry mode")?,
            watchdog_fallbacks: r.u16("telemetry wd_fallbacks")?,
            watchdog_cuts: r.u16("telemetry wd_cuts")?,
            base_thrust: r.u16("telemetry base_thrust")?,
            vbat_mv: r.u16("telemetry vbat_mv")?,
        })
    }

    fn write(&self, w: &mut Writer) -> Result<(), EncodeError> {
        if self.timestamp_ms > 0x00FF_FFFF {
            return Err(EncodeError::Invalid {
                field: "timestamp_ms",
                reason: "the telemetry timestamp is 24 bits",
            });
        }
        w.u24(self.timestamp_ms)?;
        w.u8(self.mode)?;
        w.u16(self.watchdog_fallbacks)?;
        w.u16(self.watchdog_cuts)?;
        w.u16(self.base_thrust)?;
        w.u16(self.vbat_mv)
    }

    /// The record as the health block's `(variable, value)` pairs, in the block's order and
    /// with its names, so that a consumer of log samples sees no difference.
    pub fn health_values(&self) -> [(&'static str, f64); 5] {
        [
            ("rfw.mode", f64::from(self.mode)),
            ("rfw.wdFallbacks", f64::from(self.watchdog_fallbacks)),
            ("rfw.wdCuts", f64::from(self.watchdog_cuts)),
            ("rfw.baseThrust", f64::from(self.base_thrust)),
            // As the f32 log variable would read: the mV in f32, then widened.
            ("pm.vbat", f64::from(f32::from(self.vbat_mv) / 1000.0)),
        ]
    }
}

/// What [`split_telemetry`] found in a frame a vehicle sent.
#[derive(Debug, Clone, PartialEq)]
pub struct SplitTelemetry {
    pub telemetry: TelemetryRecord,
    /// The frame without the record: the 18-byte compact state (header first, the header
    /// byte as it came), or `None` for a record sent alone.
    pub state: Option<ArrayVec<u8, { crate::header::MAX_PACKET }>>,
}

/// Takes the [`TelemetryRecord`] out of a port 11 ch 3 frame a vehicle sent (header byte
/// first): `None` for any other frame, or one that does not decode.
pub fn split_telemetry(frame: &[u8]) -> Option<SplitTelemetry> {
    let (&h, payload) = frame.split_first()?;
    let header = crate::header::Header::from_byte(h);
    if header.port != Port::COMPUTATION || header.channel != Channel::C3 {
        return None;
    }
    match Computation::decode(Direction::Downlink, Channel::C3, payload) {
        Ok(Computation::LocalizationCompactTelemetry { telemetry, .. }) => {
            let n = frame.len().checked_sub(TELEMETRY_BYTES)?;
            Some(SplitTelemetry {
                telemetry,
                state: Some(frame.get(..n)?.iter().copied().collect()),
            })
        }
        Ok(Computation::Telemetry { telemetry }) => Some(SplitTelemetry {
            telemetry,
            state: None,
        }),
        _ => None,
    }
}

fn check_telemetry_period(period_ms: u16) -> Result<(), (&'static str, &'static str)> {
    if period_ms == 0 || TELEMETRY_PERIOD_MS.contains(&period_ms) {
        Ok(())
    } else {
        Err(("period_ms", "must be 0 or 10-10000 ms"))
    }
}

/// Largest bias-estimation gain a vehicle accepts (opcode 4).
pub const BIAS_GAIN_MAX: f32 = 10.0;
/// Longest bias hold a vehicle accepts (opcode 4), s of the computation's own time.
pub const BIAS_HOLD_MAX_S: f32 = 60.0;

/// Largest [`BiasGate::speed_m_s`] a vehicle accepts (opcode 4).
pub const BIAS_GATE_SPEED_MAX_M_S: f32 = 10.0;
/// Largest [`BiasGate::residual_m`] a vehicle accepts (opcode 4).
pub const BIAS_GATE_RESIDUAL_MAX_M: f32 = 10.0;

/// The bias gain's gate (opcode 4; docs/localization.md, "A gate on the bias"): the bias moves
/// at `gain · f_v · f_e`, with `f_v = v0² / (v0² + |ẋ̂|²)` on the estimate's own speed
/// (`v0 = speed_m_s`) and `f_e = 1 / (1 + (e/e0)⁴)` on the range residual
/// `e = |x̂ − p| − (r − b)` (`e0 = residual_m`). A 0 turns that factor off (1); both 0 is no
/// gate, the estimation from before the gate.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct BiasGate {
    /// m/s of the computation's own time, `0..=`[`BIAS_GATE_SPEED_MAX_M_S`]; 0: no speed factor.
    pub speed_m_s: f32,
    /// m, `0..=`[`BIAS_GATE_RESIDUAL_MAX_M`]; 0: no residual factor.
    pub residual_m: f32,
}

impl BiasGate {
    /// No gate: both factors 1.
    pub const OFF: BiasGate = BiasGate {
        speed_m_s: 0.0,
        residual_m: 0.0,
    };

    /// Whether neither factor is on.
    pub fn is_off(&self) -> bool {
        self.speed_m_s == 0.0 && self.residual_m == 0.0
    }

    /// Both values in range (finite, within their maxima, not negative); the field that is not.
    pub fn check(&self) -> Result<(), (&'static str, &'static str)> {
        if !(0.0..=BIAS_GATE_SPEED_MAX_M_S).contains(&self.speed_m_s) {
            Err(("gate speed_m_s", "must be in 0..=10"))
        } else if !(0.0..=BIAS_GATE_RESIDUAL_MAX_M).contains(&self.residual_m) {
            Err(("gate residual_m", "must be in 0..=10"))
        } else {
            Ok(())
        }
    }
}

/// How a localizing agent treats the constant bias of its ranges (opcode 4; docs/localization.md,
/// "Bias estimation", for when each is observable).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(rename_all = "snake_case"))]
pub enum BiasMode {
    /// 0: equation 8.9 as the thesis has it (a vehicle boots so).
    #[default]
    Off,
    /// 1: each agent estimates its own bias from its own ranges.
    Own,
    /// 2: one bias for all agents, agreed through the neighbours: the f32 state's last field
    /// then carries the sender's bias estimate instead of its range.
    Shared,
}

impl BiasMode {
    fn wire(self) -> u8 {
        match self {
            BiasMode::Off => 0,
            BiasMode::Own => 1,
            BiasMode::Shared => 2,
        }
    }

    fn from_wire(b: u8) -> Option<Self> {
        match b {
            0 => Some(BiasMode::Off),
            1 => Some(BiasMode::Own),
            2 => Some(BiasMode::Shared),
            _ => None,
        }
    }
}

fn check_bias_gain(gain: f32, hold_s: f32) -> Result<(), (&'static str, &'static str)> {
    if !(0.0..=BIAS_GAIN_MAX).contains(&gain) {
        Err(("gain", "must be in 0..=10"))
    } else if !(0.0..=BIAS_HOLD_MAX_S).contains(&hold_s) {
        Err(("hold_s", "must be in 0..=60"))
    } else {
        Ok(())
    }
}

/// States in one [`Computation::LocalizationPacked`]: 3 + 2 × 13 bytes fit in 30.
pub const MAX_PACKED_STATES: usize = 2;
/// Bytes of one packed localization state: `src u8` and six 16-bit values.
pub const PACKED_STATE_BYTES: usize = 13;
/// Scale exponents a scaled-i16 encoding may name: a step of 2^-24 to 2^8.
pub const SCALE_EXP: std::ops::RangeInclusive<i8> = -24..=8;

/// How a computation's shared values go on the wire: `f32` on channel 1 as the thesis has it,
/// or a 16-bit form on channel 3 (IEEE binary16, or an `i16` times `2^scale_exp`). Wire bytes
/// `[encoding u8, scale_exp i8]`: 0 `f32`, 1 `f16`, 2 `i16`; `scale_exp` is 0 except for
/// `i16`, where it lies in [`SCALE_EXP`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(rename_all = "snake_case"))]
pub enum StateEncoding {
    /// 0: IEEE binary32 on channel 1 (30 bytes per state).
    #[default]
    F32,
    /// 1: IEEE binary16, rounded to nearest even: 11 significant bits, at most ±65504.
    F16,
    /// 2: `i16 × 2^scale_exp`: a fixed step, at most ±32767 steps.
    I16 { scale_exp: i8 },
}

impl StateEncoding {
    /// The wire bytes `[encoding, scale_exp]`.
    pub fn to_bytes(self) -> [u8; 2] {
        match self {
            StateEncoding::F32 => [0, 0],
            StateEncoding::F16 => [1, 0],
            StateEncoding::I16 { scale_exp } => [2, scale_exp.to_le_bytes()[0]],
        }
    }

    /// From the wire bytes; `None` for an unknown encoding, a nonzero exponent outside `i16`,
    /// or an exponent outside [`SCALE_EXP`].
    pub fn from_bytes(encoding: u8, scale_exp: u8) -> Option<StateEncoding> {
        let e = i8::from_le_bytes([scale_exp]);
        match (encoding, e) {
            (0, 0) => Some(StateEncoding::F32),
            (1, 0) => Some(StateEncoding::F16),
            (2, e) if SCALE_EXP.contains(&e) => Some(StateEncoding::I16 { scale_exp: e }),
            _ => None,
        }
    }

    /// True for the 16-bit encodings, which travel on channel 3.
    pub fn is_compact(self) -> bool {
        self != StateEncoding::F32
    }

    /// One 16-bit wire value as f32 (exact: every code is representable). `None` for a
    /// non-finite binary16 code, or for `F32`, which has no 16-bit form.
    pub fn decode16(self, code: u16) -> Option<f32> {
        match self {
            StateEncoding::F32 => None,
            StateEncoding::F16 => {
                Some(half::f16::from_bits(code).to_f32()).filter(|v| v.is_finite())
            }
            StateEncoding::I16 { scale_exp } => {
                let raw = i16::from_le_bytes(code.to_le_bytes());
                Some(f32::from(raw) * pow2(scale_exp))
            }
        }
    }

    /// One value in the 16-bit form, rounded (binary16: to nearest even; `i16`: to the nearest
    /// step, halves away from zero). `None` for a non-finite value, one the form cannot carry
    /// (beyond ±65504, or ±32767 steps), or `F32`.
    pub fn encode16(self, v: f32) -> Option<u16> {
        if !v.is_finite() {
            return None;
        }
        match self {
            StateEncoding::F32 => None,
            StateEncoding::F16 => {
                let h = half::f16::from_f32(v);
                h.is_finite().then(|| h.to_bits())
            }
            StateEncoding::I16 { scale_exp } => {
                let s = (v / pow2(scale_exp)).round();
                (s.abs() <= f32::from(i16::MAX))
                    .then(|| u16::from_le_bytes((s as i16).to_le_bytes()))
            }
        }
    }
}

/// 2^e for |e| ≤ 24, exact.
fn pow2(e: i8) -> f32 {
    f32::from_bits(((127 + i32::from(e)) as u32) << 23)
}

/// One agent's six shared localization values (thesis 8.4.2), NED m, with its agent number.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct LocState {
    pub src_agent: u8,
    pub x_hat_m: f32,
    pub y_hat_m: f32,
    pub z_hat_m: f32,
    pub alpha: f32,
    pub beta: f32,
    pub gamma: f32,
}

impl LocState {
    fn values(&self) -> [f32; 6] {
        [
            self.x_hat_m,
            self.y_hat_m,
            self.z_hat_m,
            self.alpha,
            self.beta,
            self.gamma,
        ]
    }

    fn read(r: &mut Reader, enc: StateEncoding) -> Result<LocState, DecodeError> {
        let src_agent = r.u8("src_agent")?;
        let mut v = [0.0f32; 6];
        for (slot, field) in v.iter_mut().zip(LOC_FIELDS) {
            *slot = read16(r, enc, field)?;
        }
        Ok(LocState {
            src_agent,
            x_hat_m: v[0],
            y_hat_m: v[1],
            z_hat_m: v[2],
            alpha: v[3],
            beta: v[4],
            gamma: v[5],
        })
    }

    fn write(&self, w: &mut Writer, enc: StateEncoding) -> Result<(), EncodeError> {
        w.u8(self.src_agent)?;
        for (v, field) in self.values().into_iter().zip(LOC_FIELDS) {
            write16(w, enc, v, field)?;
        }
        Ok(())
    }

    /// Every value survives `enc` unchanged (the state was decoded from it, or is exact in it).
    pub fn fits(&self, enc: StateEncoding) -> bool {
        self.values()
            .into_iter()
            .all(|v| enc.encode16(v).and_then(|c| enc.decode16(c)) == Some(v))
    }
}

const LOC_FIELDS: [&str; 6] = ["x_hat_m", "y_hat_m", "z_hat_m", "alpha", "beta", "gamma"];

fn read16(r: &mut Reader, enc: StateEncoding, field: &'static str) -> Result<f32, DecodeError> {
    let code = r.u16(field)?;
    enc.decode16(code).ok_or(DecodeError::NonFinite { field })
}

fn write16(
    w: &mut Writer,
    enc: StateEncoding,
    v: f32,
    field: &'static str,
) -> Result<(), EncodeError> {
    if !v.is_finite() {
        return Err(EncodeError::NonFinite { field });
    }
    let code = enc.encode16(v).ok_or(EncodeError::Invalid {
        field,
        reason: "beyond what the 16-bit encoding can carry",
    })?;
    w.u16(code)
}

fn read_encoding(r: &mut Reader, compact: bool) -> Result<StateEncoding, DecodeError> {
    let (e, x) = (r.u8("encoding")?, r.u8("scale_exp")?);
    let enc = StateEncoding::from_bytes(e, x).ok_or(DecodeError::Invalid {
        field: "encoding",
        reason: "must be 0 f32, 1 f16 (scale_exp 0) or 2 i16 (scale_exp -24..=8)",
    })?;
    if compact && !enc.is_compact() {
        return Err(DecodeError::Invalid {
            field: "encoding",
            reason: "channel 3 carries only the 16-bit encodings",
        });
    }
    Ok(enc)
}

fn write_encoding(w: &mut Writer, enc: StateEncoding, compact: bool) -> Result<(), EncodeError> {
    let [e, x] = enc.to_bytes();
    if StateEncoding::from_bytes(e, x).is_none() {
        return Err(EncodeError::Invalid {
            field: "scale_exp",
            reason: "must be -24..=8",
        });
    }
    if compact && !enc.is_compact() {
        return Err(EncodeError::Invalid {
            field: "encoding",
            reason: "channel 3 carries only the 16-bit encodings",
        });
    }
    w.u8(e)?;
    w.u8(x)
}

/// A vehicle's own compact state on channel 3 (the 18 bytes a telemetry record may follow).
fn write_compact_state(
    w: &mut Writer,
    enc: StateEncoding,
    state: &LocState,
    range_m: f32,
) -> Result<(), EncodeError> {
    w.u8(1)?;
    write_encoding(w, enc, true)?;
    state.write(w, enc)?;
    write16(w, enc, range_m, "range_m")
}

/// The packed delivery of a compact state: `frame` is a CRTP frame (header byte first) a
/// vehicle sent, [`Computation::LocalizationCompact`] on port 11 channel 3. Returns the state
/// and its encoding, which [`pack_states`] puts into the packet a receiver gets.
pub fn compact_state(frame: &[u8]) -> Option<(StateEncoding, LocState)> {
    let (&h, payload) = frame.split_first()?;
    let header = crate::header::Header::from_byte(h);
    if header.port != Port::COMPUTATION || header.channel != Channel::C3 {
        return None;
    }
    match Computation::decode(Direction::Downlink, Channel::C3, payload) {
        Ok(Computation::LocalizationCompact {
            encoding, state, ..
        }) => Some((encoding, state)),
        _ => None,
    }
}

/// The CRTP frame (header byte first, cflib's link bits) of one
/// [`Computation::LocalizationPacked`] carrying `items` (1 to [`MAX_PACKED_STATES`], all
/// representable in `encoding`).
pub fn pack_states(
    encoding: StateEncoding,
    items: &[LocState],
) -> Result<ArrayVec<u8, { crate::header::MAX_PACKET }>, EncodeError> {
    let too_long = EncodeError::TooLong {
        what: "packed states",
        len: 3 + PACKED_STATE_BYTES * items.len(),
        max: crate::header::MAX_PAYLOAD,
    };
    let items: ArrayVec<LocState, MAX_PACKED_STATES> =
        ArrayVec::try_from(items).map_err(|_| too_long)?;
    Ok(Computation::LocalizationPacked { encoding, items }
        .to_raw()?
        .to_bytes())
}

/// Most agents and TDMA slots the localization update may name.
pub const MAX_AGENTS: u8 = 16;
pub const MAX_TDMA_SLOTS: u8 = 16;
/// Allowed computation rates.
pub const RATE_HZ: std::ops::RangeInclusive<u16> = 1..=1000;

fn check_update(
    step_h: f32,
    gains: [f32; 3],
    agent: u8,
    tdma_slot: u8,
) -> Result<(), (&'static str, &'static str)> {
    if step_h.is_nan() || step_h <= 0.0 {
        return Err(("step_h", "must be > 0"));
    }
    if gains.iter().any(|&g| g < 0.0) {
        return Err(("k", "gains must be >= 0"));
    }
    if agent >= MAX_AGENTS {
        return Err(("agent", "must be < 16"));
    }
    if tdma_slot >= MAX_TDMA_SLOTS {
        return Err(("tdma_slot", "must be < 16"));
    }
    Ok(())
}

fn check_rate(rate_hz: u16) -> Result<(), (&'static str, &'static str)> {
    if RATE_HZ.contains(&rate_hz) {
        Ok(())
    } else {
        Err(("rate_hz", "must be 1-1000 Hz"))
    }
}

impl Service for Computation {
    const PORT: Port = Port::COMPUTATION;

    fn decode(dir: Direction, channel: Channel, payload: &[u8]) -> Result<Self, DecodeError> {
        let mut r = Reader::new(payload);
        let up = dir == Direction::Uplink;
        let m = match channel.get() {
            0 => match r.u8("computation command")? {
                0 if up => Computation::TypeQuery {},
                0 => Computation::TypeReply {
                    computation: r.u8("computation type")?.into(),
                    enabled: r.u8("enabled")? != 0,
                    rate_hz: r.u16("rate_hz")?,
                },
                v => return Err(unknown(Self::PORT, "computation command", v)),
            },
            1 => match r.u8("computation type")? {
                1 => Computation::LocalizationData {
                    src_agent: r.u8("src_agent")?,
                    x_hat_m: r.f32_finite("x_hat_m")?,
                    y_hat_m: r.f32_finite("y_hat_m")?,
                    z_hat_m: r.f32_finite("z_hat_m")?,
                    alpha: r.f32_finite("alpha")?,
                    beta: r.f32_finite("beta")?,
                    gamma: r.f32_finite("gamma")?,
                    range_m: r.f32("range_m")?,
                },
                t => {
                    let src_agent = r.u8("src_agent")?;
                    Computation::Data {
                        computation: t.into(),
                        src_agent,
                        data: rest_bytes(&mut r, "computation data")?,
                    }
                }
            },
            2 if up => match r.u8("configure opcode")? {
                0 => Computation::Enable {
                    enable: r.u8("enable")? != 0,
                },
                1 => match r.u8("computation type")? {
                    1 => {
                        let step_h = r.f32_finite("step_h")?;
                        let k1 = r.f32_finite("k1")?;
                        let k2 = r.f32_finite("k2")?;
                        let k3 = r.f32_finite("k3")?;
                        let agent = r.u8("agent")?;
                        let tdma_slot = r.u8("tdma_slot")?;
                        check_update(step_h, [k1, k2, k3], agent, tdma_slot)
                            .map_err(|(field, reason)| DecodeError::Invalid { field, reason })?;
                        Computation::UpdateLocalization {
                            step_h,
                            k1,
                            k2,
                            k3,
                            agent,
                            tdma_slot,
                        }
                    }
                    t => Computation::Update {
                        computation: t.into(),
                        data: rest_bytes(&mut r, "computation data")?,
                    },
                },
                2 => {
                    let rate_hz = r.u16("rate_hz")?;
                    check_rate(rate_hz)
                        .map_err(|(field, reason)| DecodeError::Invalid { field, reason })?;
                    Computation::SetRate { rate_hz }
                }
                3 => Computation::SetEncoding {
                    computation: r.u8("computation type")?.into(),
                    encoding: read_encoding(&mut r, false)?,
                },
                4 => {
                    let computation = r.u8("computation type")?.into();
                    let mode =
                        BiasMode::from_wire(r.u8("bias mode")?).ok_or(DecodeError::Invalid {
                            field: "bias mode",
                            reason: "must be 0, 1 or 2",
                        })?;
                    let gain = r.f32_finite("gain")?;
                    // The hold is optional on the wire (absent: 0); an explicit 0 is legal.
                    let hold_s = if r.remaining() > 0 {
                        r.f32_finite("hold_s")?
                    } else {
                        0.0
                    };
                    // The gate likewise (absent: off), only after a hold.
                    let gate = if r.remaining() > 0 {
                        BiasGate {
                            speed_m_s: r.f32_finite("gate speed_m_s")?,
                            residual_m: r.f32_finite("gate residual_m")?,
                        }
                    } else {
                        BiasGate::OFF
                    };
                    check_bias_gain(gain, hold_s)
                        .and_then(|()| gate.check())
                        .map_err(|(field, reason)| DecodeError::Invalid { field, reason })?;
                    Computation::SetBiasEstimation {
                        computation,
                        mode,
                        gain,
                        hold_s,
                        gate,
                    }
                }
                5 => {
                    let period_ms = r.u16("period_ms")?;
                    check_telemetry_period(period_ms)
                        .map_err(|(field, reason)| DecodeError::Invalid { field, reason })?;
                    Computation::SetTelemetry { period_ms }
                }
                v => return Err(unknown(Self::PORT, "configure opcode", v)),
            },
            2 => Computation::ConfigureReply {
                opcode: r.u8("opcode")?,
                status: r.u8("status")?.into(),
            },
            3 => match r.u8("computation type")? {
                1 => {
                    let encoding = read_encoding(&mut r, true)?;
                    if up {
                        let mut items = ArrayVec::new();
                        while r.remaining() > 0 {
                            let s = LocState::read(&mut r, encoding)?;
                            items.try_push(s).map_err(|_| DecodeError::TooLong {
                                what: "packed states",
                                len: payload.len(),
                                max: 3 + PACKED_STATE_BYTES * MAX_PACKED_STATES,
                            })?;
                        }
                        if items.is_empty() {
                            return Err(DecodeError::Truncated {
                                what: "packed states",
                                needed: 3 + PACKED_STATE_BYTES,
                                got: payload.len(),
                            });
                        }
                        Computation::LocalizationPacked { encoding, items }
                    } else {
                        let state = LocState::read(&mut r, encoding)?;
                        let range_m = read16(&mut r, encoding, "range_m")?;
                        if r.remaining() > 0 {
                            Computation::LocalizationCompactTelemetry {
                                encoding,
                                state,
                                range_m,
                                telemetry: TelemetryRecord::read(&mut r)?,
                            }
                        } else {
                            Computation::LocalizationCompact {
                                encoding,
                                state,
                                range_m,
                            }
                        }
                    }
                }
                0 if !up => Computation::Telemetry {
                    telemetry: TelemetryRecord::read(&mut r)?,
                },
                v => return Err(unknown(Self::PORT, "compact computation type", v)),
            },
            _ => return Err(unknown_channel(Self::PORT, channel)),
        };
        r.finish("computation packet")?;
        Ok(m)
    }

    fn channel(&self) -> Channel {
        use Computation::*;
        match self {
            TypeQuery {} | TypeReply { .. } => Channel::C0,
            LocalizationData { .. } | Data { .. } => Channel::C1,
            Enable { .. }
            | UpdateLocalization { .. }
            | Update { .. }
            | SetRate { .. }
            | SetEncoding { .. }
            | SetBiasEstimation { .. }
            | SetTelemetry { .. }
            | ConfigureReply { .. } => Channel::C2,
            LocalizationCompact { .. }
            | LocalizationCompactTelemetry { .. }
            | Telemetry { .. }
            | LocalizationPacked { .. } => Channel::C3,
        }
    }

    fn encode_payload(&self, w: &mut Writer) -> Result<(), EncodeError> {
        use Computation::*;
        let not_localization = |t: ComputationType| {
            if t == ComputationType::Localization {
                Err(EncodeError::Invalid {
                    field: "computation",
                    reason: "type 1 has its own layout: use the localization variant",
                })
            } else {
                Ok(u8::from(t))
            }
        };
        match self {
            TypeQuery {} => w.u8(0),
            TypeReply {
                computation,
                enabled,
                rate_hz,
            } => {
                w.u8(0)?;
                w.u8((*computation).into())?;
                w.u8(u8::from(*enabled))?;
                w.u16(*rate_hz)
            }
            LocalizationData {
                src_agent,
                x_hat_m,
                y_hat_m,
                z_hat_m,
                alpha,
                beta,
                gamma,
                range_m,
            } => {
                w.u8(1)?;
                w.u8(*src_agent)?;
                w.f32_finite(*x_hat_m, "x_hat_m")?;
                w.f32_finite(*y_hat_m, "y_hat_m")?;
                w.f32_finite(*z_hat_m, "z_hat_m")?;
                w.f32_finite(*alpha, "alpha")?;
                w.f32_finite(*beta, "beta")?;
                w.f32_finite(*gamma, "gamma")?;
                w.f32(*range_m)
            }
            Data {
                computation,
                src_agent,
                data,
            } => {
                w.u8(not_localization(*computation)?)?;
                w.u8(*src_agent)?;
                w.bytes(data)
            }
            Enable { enable } => {
                w.u8(0)?;
                w.u8(u8::from(*enable))
            }
            UpdateLocalization {
                step_h,
                k1,
                k2,
                k3,
                agent,
                tdma_slot,
            } => {
                w.u8(1)?;
                w.u8(1)?;
                w.f32_finite(*step_h, "step_h")?;
                w.f32_finite(*k1, "k1")?;
                w.f32_finite(*k2, "k2")?;
                w.f32_finite(*k3, "k3")?;
                w.u8(*agent)?;
                w.u8(*tdma_slot)?;
                check_update(*step_h, [*k1, *k2, *k3], *agent, *tdma_slot)
                    .map_err(|(field, reason)| EncodeError::Invalid { field, reason })
            }
            Update { computation, data } => {
                w.u8(1)?;
                w.u8(not_localization(*computation)?)?;
                w.bytes(data)
            }
            SetRate { rate_hz } => {
                check_rate(*rate_hz)
                    .map_err(|(field, reason)| EncodeError::Invalid { field, reason })?;
                w.u8(2)?;
                w.u16(*rate_hz)
            }
            SetEncoding {
                computation,
                encoding,
            } => {
                w.u8(3)?;
                w.u8((*computation).into())?;
                write_encoding(w, *encoding, false)
            }
            SetBiasEstimation {
                computation,
                mode,
                gain,
                hold_s,
                gate,
            } => {
                check_bias_gain(*gain, *hold_s)
                    .and_then(|()| gate.check())
                    .map_err(|(field, reason)| EncodeError::Invalid { field, reason })?;
                w.u8(4)?;
                w.u8((*computation).into())?;
                w.u8(mode.wire())?;
                w.f32_finite(*gain, "gain")?;
                if *hold_s == 0.0 && gate.is_off() {
                    return Ok(());
                }
                w.f32_finite(*hold_s, "hold_s")?;
                if gate.is_off() {
                    return Ok(());
                }
                w.f32_finite(gate.speed_m_s, "gate speed_m_s")?;
                w.f32_finite(gate.residual_m, "gate residual_m")
            }
            SetTelemetry { period_ms } => {
                check_telemetry_period(*period_ms)
                    .map_err(|(field, reason)| EncodeError::Invalid { field, reason })?;
                w.u8(5)?;
                w.u16(*period_ms)
            }
            ConfigureReply { opcode, status } => {
                w.u8(*opcode)?;
                w.u8((*status).into())
            }
            LocalizationCompactTelemetry {
                encoding,
                state,
                range_m,
                telemetry,
            } => {
                write_compact_state(w, *encoding, state, *range_m)?;
                telemetry.write(w)
            }
            Telemetry { telemetry } => {
                w.u8(0)?;
                telemetry.write(w)
            }
            LocalizationCompact {
                encoding,
                state,
                range_m,
            } => write_compact_state(w, *encoding, state, *range_m),
            LocalizationPacked { encoding, items } => {
                if items.is_empty() {
                    return Err(EncodeError::Invalid {
                        field: "items",
                        reason: "a packed packet carries at least one state",
                    });
                }
                w.u8(1)?;
                write_encoding(w, *encoding, true)?;
                items.iter().try_for_each(|s| s.write(w, *encoding))
            }
        }
    }
}

/// Bit 0 of the setpoint flags: reset every controller's integrators.
pub const FLAG_RESET_CONTROLLERS: u8 = 0x01;
/// Bit 1 of the setpoint flags: this setpoint may arm a disarmed vehicle (a takeoff). Without
/// it a setpoint only steers a vehicle that is armed already (`docs/protocol.md`).
pub const FLAG_ARM: u8 = 0x02;
/// The flags this codec names; the others are reserved.
const KNOWN_FLAGS: u8 = FLAG_RESET_CONTROLLERS | FLAG_ARM;

/// Port 12 (send-only, NED frame).
#[derive(Debug, Clone, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(tag = "kind", rename_all = "snake_case"))]
pub enum ThesisCommander {
    /// Ch 0: the vehicle's pose from motion capture.
    PositionData {
        x_m: f32,
        y_m: f32,
        z_m: f32,
        yaw_rad: f32,
    },
    /// Ch 1: the position setpoint.
    Setpoint {
        x_m: f32,
        y_m: f32,
        z_m: f32,
        yaw_rad: f32,
        base_thrust: u16,
        /// Flags bit 0: clear integrators and skip the derivative on the next step.
        reset_controllers: bool,
        /// Flags bit 1 ([`FLAG_ARM`]): a takeoff; only such a setpoint arms a disarmed
        /// vehicle.
        #[cfg_attr(feature = "serde", serde(default))]
        arm: bool,
        /// Flags bits 2–7 in place (bits 0 and 1 clear); reserved, normally 0, kept so bytes
        /// round-trip.
        #[cfg_attr(feature = "serde", serde(default))]
        reserved_flags: u8,
    },
    /// Ch 2: position data for up to three vehicles in one (broadcast) packet; each vehicle
    /// takes the item whose `id` is the low byte of its radio address.
    PositionPacked {
        items: ArrayVec<PackedPosition, MAX_PACKED_POSITIONS>,
    },
}

/// Items in one port-12 channel-2 packet: 3 × 9 bytes fit in 30.
pub const MAX_PACKED_POSITIONS: usize = 3;

/// One vehicle's item in [`ThesisCommander::PositionPacked`]: `{id u8, x, y, z i16 mm,
/// yaw i16 in 1e-4 rad}`. Millimetres cover ±32.767 m; 1e-4 rad covers ±π with room to spare.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct PackedPosition {
    /// Low byte of the target vehicle's radio address.
    pub id: u8,
    pub x_mm: i16,
    pub y_mm: i16,
    pub z_mm: i16,
    /// Yaw in units of 1e-4 rad.
    pub yaw_e4rad: i16,
}

impl PackedPosition {
    /// From metres and radians, rounded to the wire's resolution. Refuses non-finite values
    /// and values the wire cannot carry.
    pub fn from_si(id: u8, pos_m: [f32; 3], yaw_rad: f32) -> Result<PackedPosition, EncodeError> {
        fn scaled(v: f32, scale: f32, field: &'static str) -> Result<i16, EncodeError> {
            if !v.is_finite() {
                return Err(EncodeError::NonFinite { field });
            }
            let s = (v * scale).round();
            if s < f32::from(i16::MIN) || s > f32::from(i16::MAX) {
                return Err(EncodeError::Invalid {
                    field,
                    reason: "outside the packed range",
                });
            }
            // In range and integral: the cast is exact.
            Ok(s as i16)
        }
        Ok(PackedPosition {
            id,
            x_mm: scaled(pos_m[0], 1000.0, "x_m")?,
            y_mm: scaled(pos_m[1], 1000.0, "y_m")?,
            z_mm: scaled(pos_m[2], 1000.0, "z_m")?,
            yaw_e4rad: scaled(yaw_rad, 10_000.0, "yaw_rad")?,
        })
    }

    /// Metres and radians.
    pub fn to_si(&self) -> ([f32; 3], f32) {
        (
            [
                f32::from(self.x_mm) / 1000.0,
                f32::from(self.y_mm) / 1000.0,
                f32::from(self.z_mm) / 1000.0,
            ],
            f32::from(self.yaw_e4rad) / 10_000.0,
        )
    }
}

impl Service for ThesisCommander {
    const PORT: Port = Port::THESIS_COMMANDER;

    fn decode(_dir: Direction, channel: Channel, payload: &[u8]) -> Result<Self, DecodeError> {
        let mut r = Reader::new(payload);
        let m = match channel.get() {
            0 => ThesisCommander::PositionData {
                x_m: r.f32_finite("x_m")?,
                y_m: r.f32_finite("y_m")?,
                z_m: r.f32_finite("z_m")?,
                yaw_rad: r.f32_finite("yaw_rad")?,
            },
            1 => {
                let x_m = r.f32_finite("x_m")?;
                let y_m = r.f32_finite("y_m")?;
                let z_m = r.f32_finite("z_m")?;
                let yaw_rad = r.f32_finite("yaw_rad")?;
                let base_thrust = r.u16("base_thrust")?;
                let flags = r.u8("flags")?;
                ThesisCommander::Setpoint {
                    x_m,
                    y_m,
                    z_m,
                    yaw_rad,
                    base_thrust,
                    reset_controllers: flags & FLAG_RESET_CONTROLLERS != 0,
                    arm: flags & FLAG_ARM != 0,
                    reserved_flags: flags & !KNOWN_FLAGS,
                }
            }
            2 => {
                if payload.is_empty() || !payload.len().is_multiple_of(9) {
                    return Err(DecodeError::Invalid {
                        field: "packed positions",
                        reason: "not a whole number of 9-byte items",
                    });
                }
                let mut items = ArrayVec::new();
                while r.remaining() > 0 {
                    let item = PackedPosition {
                        id: r.u8("id")?,
                        x_mm: r.i16("x_mm")?,
                        y_mm: r.i16("y_mm")?,
                        z_mm: r.i16("z_mm")?,
                        yaw_e4rad: r.i16("yaw_e4rad")?,
                    };
                    items.try_push(item).map_err(|_| DecodeError::TooLong {
                        what: "packed positions",
                        len: payload.len() / 9,
                        max: MAX_PACKED_POSITIONS,
                    })?;
                }
                ThesisCommander::PositionPacked { items }
            }
            _ => return Err(unknown_channel(Self::PORT, channel)),
        };
        r.finish("thesis commander packet")?;
        Ok(m)
    }

    fn channel(&self) -> Channel {
        match self {
            ThesisCommander::PositionData { .. } => Channel::C0,
            ThesisCommander::Setpoint { .. } => Channel::C1,
            ThesisCommander::PositionPacked { .. } => Channel::C2,
        }
    }

    fn encode_payload(&self, w: &mut Writer) -> Result<(), EncodeError> {
        match *self {
            ThesisCommander::PositionPacked { ref items } => {
                if items.is_empty() {
                    return Err(EncodeError::Invalid {
                        field: "items",
                        reason: "a packed position packet needs at least one item",
                    });
                }
                for it in items {
                    w.u8(it.id)?;
                    w.i16(it.x_mm)?;
                    w.i16(it.y_mm)?;
                    w.i16(it.z_mm)?;
                    w.i16(it.yaw_e4rad)?;
                }
                Ok(())
            }
            ThesisCommander::PositionData {
                x_m,
                y_m,
                z_m,
                yaw_rad,
            } => {
                w.f32_finite(x_m, "x_m")?;
                w.f32_finite(y_m, "y_m")?;
                w.f32_finite(z_m, "z_m")?;
                w.f32_finite(yaw_rad, "yaw_rad")
            }
            ThesisCommander::Setpoint {
                x_m,
                y_m,
                z_m,
                yaw_rad,
                base_thrust,
                reset_controllers,
                arm,
                reserved_flags,
            } => {
                if reserved_flags & KNOWN_FLAGS != 0 {
                    return Err(EncodeError::Invalid {
                        field: "reserved_flags",
                        reason: "bit 0 is reset_controllers and bit 1 arm",
                    });
                }
                w.f32_finite(x_m, "x_m")?;
                w.f32_finite(y_m, "y_m")?;
                w.f32_finite(z_m, "z_m")?;
                w.f32_finite(yaw_rad, "yaw_rad")?;
                w.u16(base_thrust)?;
                let mut flags = reserved_flags | u8::from(reset_controllers);
                if arm {
                    flags |= FLAG_ARM;
                }
                w.u8(flags)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::message::Message;
    use proptest::prelude::*;

    const UP: Direction = Direction::Uplink;
    const DOWN: Direction = Direction::Downlink;

    fn f(v: &[f32]) -> Vec<u8> {
        v.iter().flat_map(|x| x.to_le_bytes()).collect()
    }

    fn check<S: Service + PartialEq + std::fmt::Debug>(dir: Direction, m: S, payload: &[u8]) {
        let raw = m.to_raw().unwrap();
        assert_eq!(raw.payload.as_slice(), payload, "{m:?}");
        assert_eq!(S::decode(dir, raw.header.channel, payload).unwrap(), m);
    }

    #[test]
    fn golden_controller() {
        use Controller::*;
        check(UP, TypeQuery {}, &[0]);
        check(
            DOWN,
            TypeReply {
                controller: ControllerType::Sgsf,
            },
            &[0, 2],
        );
        check(
            UP,
            Select {
                controller: ControllerType::Pid,
            },
            &[1, 1],
        );
        check(
            UP,
            Select {
                controller: ControllerType::Other(9),
            },
            &[1, 9],
        );
        check(
            DOWN,
            SelectReply {
                controller: ControllerType::Bypass,
                status: Status::Einval,
            },
            &[1, 0, 22],
        );
        let mut pid = vec![1, 6];
        pid.extend(f(&[250.0, 500.0, 2.5, 33.3]));
        check(
            UP,
            PidGains {
                index: PidIndex::RollRate,
                kp: 250.0,
                ki: 500.0,
                kd: 2.5,
                i_limit: 33.3,
            },
            &pid,
        );
        check(
            DOWN,
            PidReply {
                index: 9,
                status: Status::Erange,
            },
            &[1, 9, 34],
        );
        let mut sgsf = vec![2, 3, 18, 6];
        sgsf.extend(f(&[1.0, 2.0, 3.0, 4.0, 5.0, 40000.0]));
        check(
            UP,
            SgsfGains {
                row: 3,
                col: 18,
                k: [1.0, 2.0, 3.0, 4.0, 5.0, 40000.0].into_iter().collect(),
            },
            &sgsf,
        );
        check(
            DOWN,
            SgsfReply {
                row: 3,
                col: 18,
                status: Status::Ok,
            },
            &[2, 3, 18, 0],
        );
        check(UP, ThrustControl { enable: true }, &[1]);
        check(
            DOWN,
            ThrustControlReply {
                enable: false,
                status: Status::Ok,
            },
            &[0, 0],
        );
        // Header: port 10 channel 1 with cflib link bits.
        let b = Message::Controller(ThrustControl { enable: false })
            .to_bytes()
            .unwrap();
        assert_eq!(b.as_slice(), &[0xAE, 0]);
    }

    #[test]
    fn controller_errors() {
        let d = |dir, ch, p: &[u8]| Controller::decode(dir, Channel::new(ch).unwrap(), p);
        let mut pid = vec![1, 9];
        pid.extend(f(&[1.0, 1.0, 1.0, 1.0]));
        assert!(matches!(
            d(UP, 1, &pid),
            Err(DecodeError::Invalid { field: "index", .. })
        ));
        pid[1] = 0;
        pid[14..18].copy_from_slice(&(-1.0f32).to_le_bytes());
        assert!(matches!(
            d(UP, 1, &pid),
            Err(DecodeError::Invalid {
                field: "i_limit",
                ..
            })
        ));
        pid[2..6].copy_from_slice(&f32::NAN.to_le_bytes());
        assert_eq!(d(UP, 1, &pid), Err(DecodeError::NonFinite { field: "kp" }));
        assert!(matches!(
            d(UP, 1, &pid[..17]),
            Err(DecodeError::Truncated { .. }) | Err(DecodeError::NonFinite { .. })
        ));
        assert!(matches!(
            d(UP, 1, &[0, 0]),
            Err(DecodeError::UnknownType {
                what: "controller",
                value: 0,
                ..
            })
        ));
        assert!(matches!(
            d(UP, 0, &[2, 0]),
            Err(DecodeError::UnknownType { .. })
        ));
        assert!(matches!(
            d(UP, 0, &[0, 0]),
            Err(DecodeError::TooLong { .. })
        ));
        assert!(matches!(d(UP, 2, &[2]), Err(DecodeError::Invalid { .. })));
        assert!(matches!(
            d(UP, 3, &[0]),
            Err(DecodeError::UnknownChannel {
                port: 10,
                channel: 3
            })
        ));
        // SGSF block bounds.
        assert!(matches!(
            d(UP, 1, &[2, 4, 0, 1, 0, 0, 0, 0]),
            Err(DecodeError::Invalid { field: "row", .. })
        ));
        assert!(matches!(
            d(UP, 1, &[2, 0, 23, 2, 0, 0, 0, 0, 0, 0, 0, 0]),
            Err(DecodeError::Invalid { field: "col", .. })
        ));
        assert!(matches!(
            d(UP, 1, &[2, 0, 0, 0]),
            Err(DecodeError::Invalid { field: "n", .. })
        ));
        assert!(matches!(
            d(UP, 1, &[2, 0, 0, 2, 0, 0, 0, 0]),
            Err(DecodeError::Truncated { .. })
        ));
        let bad = Controller::SgsfGains {
            row: 0,
            col: 20,
            k: [0.0; 5].into_iter().collect(),
        };
        assert!(bad.to_raw().is_err());
        let empty = Controller::SgsfGains {
            row: 0,
            col: 0,
            k: ArrayVec::new(),
        };
        assert!(empty.to_raw().is_err());
    }

    #[test]
    fn golden_computation() {
        use Computation::*;
        check(UP, TypeQuery {}, &[0]);
        check(
            DOWN,
            TypeReply {
                computation: ComputationType::Localization,
                enabled: true,
                rate_hz: 50,
            },
            &[0, 1, 1, 50, 0],
        );
        let mut loc = vec![1, 3];
        loc.extend(f(&[1.0, 2.0, -0.5, 0.1, 0.2, 0.3, 4.5]));
        assert_eq!(loc.len(), 30);
        let m = LocalizationData {
            src_agent: 3,
            x_hat_m: 1.0,
            y_hat_m: 2.0,
            z_hat_m: -0.5,
            alpha: 0.1,
            beta: 0.2,
            gamma: 0.3,
            range_m: 4.5,
        };
        check(UP, m.clone(), &loc);
        check(DOWN, m, &loc);
        check(
            DOWN,
            Data {
                computation: ComputationType::Other(7),
                src_agent: 2,
                data: [0xAA, 0xBB].into_iter().collect(),
            },
            &[7, 2, 0xAA, 0xBB],
        );
        check(UP, Enable { enable: true }, &[0, 1]);
        let mut upd = vec![1, 1];
        upd.extend(f(&[0.01, 1.0, 2.0, 0.0]));
        upd.extend([5, 7]);
        assert_eq!(upd.len(), 20);
        check(
            UP,
            UpdateLocalization {
                step_h: 0.01,
                k1: 1.0,
                k2: 2.0,
                k3: 0.0,
                agent: 5,
                tdma_slot: 7,
            },
            &upd,
        );
        check(
            UP,
            Update {
                computation: ComputationType::Other(4),
                data: [1u8, 2, 3].into_iter().collect(),
            },
            &[1, 4, 1, 2, 3],
        );
        check(UP, SetRate { rate_hz: 1000 }, &[2, 0xE8, 0x03]);
        check(
            DOWN,
            ConfigureReply {
                opcode: 9,
                status: Status::Enoexec,
            },
            &[9, 8],
        );
    }

    /// The 16-bit layouts, against bytes from an independent packer: CPython's `struct`
    /// (`'<6e'` for binary16, `'<6h'` for the scaled integers), not our encoder.
    #[test]
    fn golden_compact_states() {
        use Computation::*;
        let state = |src_agent| LocState {
            src_agent,
            x_hat_m: 1.0,
            y_hat_m: 2.0,
            z_hat_m: -0.5,
            alpha: 0.1,
            beta: 0.2,
            gamma: 0.3,
        };
        // struct.pack('<6e', 1.0, 2.0, -0.5, 0.1, 0.2, 0.3), struct.pack('<e', 4.5)
        let f16_vals = [0, 60, 0, 64, 0, 184, 102, 46, 102, 50, 205, 52];
        let mut compact = vec![1, 1, 0, 3];
        compact.extend(f16_vals);
        compact.extend([128, 68]);
        assert_eq!(compact.len(), 18);
        let m = Computation::decode(DOWN, Channel::C3, &compact).unwrap();
        let LocalizationCompact {
            encoding,
            state: s,
            range_m,
        } = m.clone()
        else {
            panic!("{m:?}")
        };
        assert_eq!(encoding, StateEncoding::F16);
        assert_eq!(
            (s.src_agent, s.x_hat_m, s.z_hat_m, range_m),
            (3, 1.0, -0.5, 4.5)
        );
        // binary16 of 0.1 is 0.0999755859375: within half a step (2^-14 here).
        assert!((s.alpha - 0.1).abs() <= 2f32.powi(-14));
        assert_eq!(m.to_raw().unwrap().payload.as_slice(), compact.as_slice());
        // Two states packed: [type, encoding, scale_exp, 2 x {src, 6 values}].
        let mut packed = vec![1, 1, 0, 3];
        packed.extend(f16_vals);
        packed.push(9);
        packed.extend(f16_vals);
        assert_eq!(packed.len(), 29);
        let frame = pack_states(StateEncoding::F16, &[state(3), state(9)]).unwrap();
        assert_eq!(frame[0] & 0xF3, 0xB3, "port 11 channel 3");
        assert_eq!(&frame[1..], packed.as_slice());
        let Ok(LocalizationPacked { items, .. }) = Computation::decode(UP, Channel::C3, &packed)
        else {
            panic!()
        };
        assert_eq!(
            items.iter().map(|s| s.src_agent).collect::<Vec<_>>(),
            [3, 9]
        );
        // struct.pack('<6h', 1024, 2048, -512, 102, 205, 307): steps of 2^-10 m.
        let i16_vals = [0, 4, 0, 8, 0, 254, 102, 0, 205, 0, 51, 1];
        let mut packed = vec![1, 2, 0xF6, 3];
        packed.extend(i16_vals);
        let enc = StateEncoding::I16 { scale_exp: -10 };
        let frame = pack_states(enc, &[state(3)]).unwrap();
        assert_eq!(&frame[1..], packed.as_slice());
        check(
            UP,
            SetEncoding {
                computation: ComputationType::Localization,
                encoding: enc,
            },
            &[3, 1, 2, 0xF6],
        );
        check(
            UP,
            SetEncoding {
                computation: ComputationType::Localization,
                encoding: StateEncoding::F32,
            },
            &[3, 1, 0, 0],
        );
        check(
            UP,
            SetBiasEstimation {
                computation: ComputationType::Localization,
                mode: BiasMode::Shared,
                gain: 0.5,
                hold_s: 0.0,
                gate: BiasGate::OFF,
            },
            &[4, 1, 2, 0, 0, 0, 0x3F],
        );
        check(
            UP,
            SetBiasEstimation {
                computation: ComputationType::Localization,
                mode: BiasMode::Shared,
                gain: 0.5,
                hold_s: 2.0,
                gate: BiasGate::OFF,
            },
            &[4, 1, 2, 0, 0, 0, 0x3F, 0, 0, 0, 0x40],
        );
        check(
            UP,
            SetBiasEstimation {
                computation: ComputationType::Localization,
                mode: BiasMode::Shared,
                gain: 0.5,
                hold_s: 0.0,
                gate: BiasGate {
                    speed_m_s: 2.0,
                    residual_m: 0.5,
                },
            },
            &[
                4, 1, 2, 0, 0, 0, 0x3F, 0, 0, 0, 0, 0, 0, 0, 0x40, 0, 0, 0, 0x3F,
            ],
        );
        // What a compact vehicle sent becomes the receiver's packed item unchanged.
        let mut sent = vec![0xBF];
        sent.extend(&compact);
        let (e, got) = compact_state(&sent).unwrap();
        assert_eq!(e, StateEncoding::F16);
        assert!(got.fits(e));
        assert_eq!(&pack_states(e, &[got]).unwrap()[4..], &compact[3..16]);
        assert!(compact_state(&[0xB1, 1, 1]).is_none());
    }

    #[test]
    fn compact_state_errors() {
        let d = |dir, p: &[u8]| Computation::decode(dir, Channel::C3, p);
        let mut p = vec![1, 1, 0, 3];
        p.extend([0u8; 14]);
        assert!(d(DOWN, &p).is_ok());
        assert!(matches!(
            d(DOWN, &p[..17]),
            Err(DecodeError::Truncated { .. })
        ));
        // One byte more is the start of a telemetry record (opcode 5), 13 more one too many.
        let mut long = p.clone();
        long.push(0);
        assert!(matches!(d(DOWN, &long), Err(DecodeError::Truncated { .. })));
        long.extend([0u8; TELEMETRY_BYTES]);
        assert!(matches!(d(DOWN, &long), Err(DecodeError::TooLong { .. })));
        // f32 has no 16-bit form; f16 with an exponent; i16 beyond the exponents; unknown.
        for (e, x) in [(0u8, 0u8), (1, 1), (2, 9), (2, 0xE7), (3, 0)] {
            let mut q = p.clone();
            q[1] = e;
            q[2] = x;
            assert!(
                matches!(
                    d(DOWN, &q),
                    Err(DecodeError::Invalid {
                        field: "encoding",
                        ..
                    })
                ),
                "{e} {x}"
            );
        }
        // A binary16 infinity (0x7C00) in x_hat is refused.
        let mut inf = p.clone();
        inf[4..6].copy_from_slice(&[0x00, 0x7C]);
        assert!(matches!(
            d(DOWN, &inf),
            Err(DecodeError::NonFinite { field: "x_hat_m" })
        ));
        // Packed: one or two whole items, nothing else.
        let mut up = vec![1, 1, 0];
        assert!(matches!(d(UP, &up), Err(DecodeError::Truncated { .. })));
        up.extend([0u8; 13]);
        assert!(d(UP, &up).is_ok());
        up.extend([0u8; 5]);
        assert!(matches!(d(UP, &up), Err(DecodeError::Truncated { .. })));
        up.extend([0u8; 8]);
        assert!(d(UP, &up).is_ok());
        up.extend([0u8; 1]);
        assert!(d(UP, &up).is_err());
        assert!(matches!(
            d(UP, &[2, 1, 0, 0]),
            Err(DecodeError::UnknownType { .. })
        ));
        // The encoder refuses what the form cannot carry instead of saturating.
        let big = LocState {
            src_agent: 1,
            x_hat_m: 70000.0,
            y_hat_m: 0.0,
            z_hat_m: 0.0,
            alpha: 0.0,
            beta: 0.0,
            gamma: 0.0,
        };
        assert!(pack_states(StateEncoding::F16, &[big]).is_err());
        assert!(pack_states(StateEncoding::I16 { scale_exp: -10 }, &[big]).is_err());
        assert!(pack_states(StateEncoding::I16 { scale_exp: 4 }, &[big]).is_ok());
        assert!(pack_states(StateEncoding::F16, &[]).is_err());
        assert!(pack_states(StateEncoding::F16, &[big; 3]).is_err());
        assert!(pack_states(StateEncoding::F32, &[big]).is_err());
        let bad = Computation::SetEncoding {
            computation: ComputationType::Localization,
            encoding: StateEncoding::I16 { scale_exp: 9 },
        };
        assert!(bad.to_raw().is_err());
        assert!(matches!(
            Computation::decode(UP, Channel::C2, &[3, 1, 1, 2]),
            Err(DecodeError::Invalid {
                field: "encoding",
                ..
            })
        ));
    }

    #[test]
    fn encodings_round_values() {
        let f16 = StateEncoding::F16;
        // Round to nearest even: 1 + 2^-11 lies halfway between 1 and 1 + 2^-10.
        assert_eq!(f16.encode16(1.0 + 2f32.powi(-11)), Some(0x3C00));
        assert_eq!(f16.encode16(1.0 + 3.0 * 2f32.powi(-11)), Some(0x3C02));
        assert_eq!(f16.encode16(65504.0), Some(0x7BFF));
        assert_eq!(f16.encode16(65520.0), None);
        assert_eq!(f16.encode16(f32::NAN), None);
        let i = StateEncoding::I16 { scale_exp: -10 };
        assert_eq!(i.encode16(0.5 / 1024.0), Some(1), "halves away from zero");
        assert_eq!(i.encode16(-0.5 / 1024.0), Some(0xFFFF));
        assert_eq!(i.decode16(0x8000), Some(-32.0));
        assert_eq!(i.encode16(32767.0 / 1024.0), Some(0x7FFF));
        assert_eq!(i.encode16(32767.6 / 1024.0), None);
        assert_eq!(StateEncoding::F32.encode16(1.0), None);
    }

    #[test]
    fn computation_errors() {
        let d = |dir, ch, p: &[u8]| Computation::decode(dir, Channel::new(ch).unwrap(), p);
        assert!(matches!(
            d(UP, 2, &[2, 0, 0]),
            Err(DecodeError::Invalid {
                field: "rate_hz",
                ..
            })
        ));
        assert!(matches!(
            d(UP, 2, &[2, 0xE9, 0x03]),
            Err(DecodeError::Invalid { .. })
        ));
        assert!(matches!(
            d(UP, 2, &[6]),
            Err(DecodeError::UnknownType { value: 6, .. })
        ));
        // Opcode 4: a mode beyond 2, a gain outside 0..=10 or not finite, a short packet.
        assert!(matches!(
            d(UP, 2, &[4, 1, 3, 0, 0, 0, 0]),
            Err(DecodeError::Invalid { .. })
        ));
        for gain in [-0.5f32, 10.5, f32::NAN] {
            let mut b = vec![4, 1, 1];
            b.extend(gain.to_le_bytes());
            assert!(d(UP, 2, &b).is_err(), "{gain}");
        }
        assert!(d(UP, 2, &[4, 1, 1, 0, 0]).is_err());
        // The hold: negative, beyond 60 s, not finite, or cut short.
        for hold in [-1.0f32, 60.5, f32::INFINITY] {
            let mut b = vec![4, 1, 1, 0, 0, 0, 0];
            b.extend(hold.to_le_bytes());
            assert!(d(UP, 2, &b).is_err(), "{hold}");
        }
        assert!(d(UP, 2, &[4, 1, 1, 0, 0, 0, 0, 0, 0]).is_err());
        assert!(d(UP, 2, &[4, 1, 1, 0, 0, 0, 0, 0, 0, 0, 0, 0]).is_err());
        // A gate needs both of its values.
        assert!(d(UP, 2, &[4, 1, 2, 0, 0, 0, 0x3F, 0, 0, 0, 0, 0, 0, 0, 0x40]).is_err());
        assert!(d(
            UP,
            2,
            &[4, 1, 2, 0, 0, 0, 0x3F, 0, 0, 0, 0, 0, 0, 0, 0x40, 0, 0, 0, 0x3F, 0]
        )
        .is_err());
        // An explicit off gate decodes, and is sent in the short form.
        let off = d(
            UP,
            2,
            &[4, 1, 2, 0, 0, 0, 0x3F, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0],
        )
        .unwrap();
        assert_eq!(off.to_raw().unwrap().payload.len(), 7);
        // An explicit hold of 0 decodes, and is sent in the short form.
        let zero = d(UP, 2, &[4, 1, 1, 0, 0, 0, 0, 0, 0, 0, 0]).unwrap();
        assert_eq!(zero.to_raw().unwrap().payload.len(), 7);
        for (gain, hold_s, speed_m_s, residual_m) in [
            (11.0, 0.0, 0.0, 0.0),
            (0.1, 61.0, 0.0, 0.0),
            (0.1, 0.0, 11.0, 0.0),
            (0.1, 0.0, 0.0, -0.5),
            (0.1, 0.0, f32::NAN, 0.5),
        ] {
            let bad = Computation::SetBiasEstimation {
                computation: ComputationType::Localization,
                mode: BiasMode::Own,
                gain,
                hold_s,
                gate: BiasGate {
                    speed_m_s,
                    residual_m,
                },
            };
            assert!(
                bad.to_raw().is_err(),
                "{gain} {hold_s} {speed_m_s} {residual_m}"
            );
        }
        assert!(matches!(
            d(UP, 0, &[1]),
            Err(DecodeError::UnknownType { .. })
        ));
        let mut upd = vec![1, 1];
        upd.extend(f(&[0.0, 1.0, 2.0, 0.0]));
        upd.extend([5, 7]);
        assert!(matches!(
            d(UP, 2, &upd),
            Err(DecodeError::Invalid {
                field: "step_h",
                ..
            })
        ));
        upd[2..6].copy_from_slice(&0.1f32.to_le_bytes());
        upd[18] = 16;
        assert!(matches!(
            d(UP, 2, &upd),
            Err(DecodeError::Invalid { field: "agent", .. })
        ));
        upd[18] = 0;
        upd[19] = 15;
        assert!(d(UP, 2, &upd).is_ok(), "slot 15 is the last");
        upd[19] = 16;
        assert!(matches!(
            d(UP, 2, &upd),
            Err(DecodeError::Invalid {
                field: "tdma_slot",
                ..
            })
        ));
        upd[19] = 0;
        upd[6..10].copy_from_slice(&(-1.0f32).to_le_bytes());
        assert!(matches!(
            d(UP, 2, &upd),
            Err(DecodeError::Invalid { field: "k", .. })
        ));
        assert!(matches!(
            d(UP, 2, &upd[..19]),
            Err(DecodeError::Truncated { .. })
        ));
        let mut loc = vec![1, 3];
        loc.extend(f(&[1.0, f32::INFINITY, -0.5, 0.1, 0.2, 0.3, 4.5]));
        assert_eq!(
            d(UP, 1, &loc),
            Err(DecodeError::NonFinite { field: "y_hat_m" })
        );
        assert!(matches!(
            d(UP, 1, &loc[..29]),
            Err(DecodeError::NonFinite { .. })
        ));
        loc[6..10].copy_from_slice(&0.0f32.to_le_bytes());
        assert!(matches!(
            d(UP, 1, &loc[..29]),
            Err(DecodeError::Truncated { .. })
        ));
        assert!(matches!(d(UP, 1, &[5]), Err(DecodeError::Truncated { .. })));
        assert!(matches!(d(UP, 3, &[]), Err(DecodeError::Truncated { .. })));
        let m = Computation::Data {
            computation: ComputationType::Localization,
            src_agent: 0,
            data: ArrayVec::new(),
        };
        assert!(m.to_raw().is_err());
        assert!(Computation::SetRate { rate_hz: 0 }.to_raw().is_err());
    }

    #[test]
    fn golden_thesis_commander() {
        let m = ThesisCommander::PositionData {
            x_m: 1.0,
            y_m: -2.0,
            z_m: -0.3,
            yaw_rad: 0.5,
        };
        check(UP, m, &f(&[1.0, -2.0, -0.3, 0.5]));
        let mut sp = f(&[0.0, 0.0, -1.0, 0.0]);
        sp.extend([0x30, 0x75, 0x83]);
        let m = ThesisCommander::Setpoint {
            x_m: 0.0,
            y_m: 0.0,
            z_m: -1.0,
            yaw_rad: 0.0,
            base_thrust: 30000,
            reset_controllers: true,
            arm: true,
            reserved_flags: 0x80,
        };
        check(UP, m.clone(), &sp);
        let b = Message::ThesisCommander(m).to_bytes().unwrap();
        assert_eq!(b.first(), Some(&0xCD));
        let mut nan = sp.clone();
        nan[0..4].copy_from_slice(&f32::NAN.to_le_bytes());
        assert_eq!(
            ThesisCommander::decode(UP, Channel::C1, &nan),
            Err(DecodeError::NonFinite { field: "x_m" })
        );
        assert!(matches!(
            ThesisCommander::decode(UP, Channel::C1, &sp[..18]),
            Err(DecodeError::Truncated { .. })
        ));
        assert!(matches!(
            ThesisCommander::decode(UP, Channel::C3, &sp),
            Err(DecodeError::UnknownChannel { .. })
        ));
        // Packed: whole 9-byte items, one to three.
        assert!(ThesisCommander::decode(UP, Channel::C2, &sp).is_err());
        assert!(ThesisCommander::decode(UP, Channel::C2, &[]).is_err());
        assert!(ThesisCommander::decode(UP, Channel::C2, &[0; 10]).is_err());
        let packed = ThesisCommander::decode(
            UP,
            Channel::C2,
            &[0xE7, 0xDC, 0x05, 0x06, 0xFF, 0x18, 0xFC, 0x5C, 0x3D],
        )
        .unwrap();
        let ThesisCommander::PositionPacked { items } = &packed else {
            panic!("{packed:?}")
        };
        assert_eq!(
            items.as_slice(),
            &[PackedPosition {
                id: 0xE7,
                x_mm: 1500,
                y_mm: -250,
                z_mm: -1000,
                yaw_e4rad: 15708
            }]
        );
        assert_eq!(
            PackedPosition::from_si(0xE7, [1.5, -0.25, -1.0], std::f32::consts::FRAC_PI_2).unwrap(),
            items[0]
        );
        assert!(PackedPosition::from_si(1, [40.0, 0.0, 0.0], 0.0).is_err());
        assert!(PackedPosition::from_si(1, [f32::NAN, 0.0, 0.0], 0.0).is_err());
        let bad = ThesisCommander::Setpoint {
            x_m: 0.0,
            y_m: 0.0,
            z_m: 0.0,
            yaw_rad: 0.0,
            base_thrust: 0,
            reset_controllers: false,
            arm: false,
            reserved_flags: 1,
        };
        assert!(bad.to_raw().is_err());
        // Bit 1 is `arm`, not a reserved bit.
        let bad = ThesisCommander::Setpoint {
            x_m: 0.0,
            y_m: 0.0,
            z_m: 0.0,
            yaw_rad: 0.0,
            base_thrust: 0,
            reset_controllers: false,
            arm: false,
            reserved_flags: FLAG_ARM,
        };
        assert!(bad.to_raw().is_err());
    }

    #[cfg(feature = "serde")]
    #[test]
    fn json() {
        let m = Message::Controller(Controller::PidGains {
            index: PidIndex::YawRate,
            kp: 1.0,
            ki: 0.0,
            kd: 0.0,
            i_limit: 0.0,
        });
        let j = serde_json::to_string(&m).unwrap();
        assert_eq!(
            j,
            r#"{"service":"controller","kind":"pid_gains","index":"yaw_rate","kp":1.0,"ki":0.0,"kd":0.0,"i_limit":0.0}"#
        );
        assert_eq!(serde_json::from_str::<Message>(&j).unwrap(), m);
        let r = Message::Controller(Controller::SelectReply {
            controller: ControllerType::Other(7),
            status: Status::Other(99),
        });
        let j = serde_json::to_string(&r).unwrap();
        assert_eq!(
            j,
            r#"{"service":"controller","kind":"select_reply","controller":{"other":7},"status":99}"#
        );
        assert_eq!(serde_json::from_str::<Message>(&j).unwrap(), r);
        let s: Message = serde_json::from_str(
            r#"{"service":"thesis_commander","kind":"setpoint","x_m":0,"y_m":0,"z_m":-1,"yaw_rad":0,"base_thrust":100,"reset_controllers":false}"#,
        )
        .unwrap();
        assert!(s.encode().is_ok());
        let c: Message = serde_json::from_str(
            r#"{"service":"computation","kind":"data","computation":"none","src_agent":1,"data":"0102"}"#,
        )
        .unwrap();
        assert_eq!(c.to_bytes().unwrap().as_slice(), &[0xBD, 0, 1, 1, 2]);
    }

    #[test]
    fn enums_round_trip() {
        for b in 0..=255u8 {
            assert_eq!(u8::from(Status::from(b)), b);
            assert_eq!(u8::from(ControllerType::from(b)), b);
            assert_eq!(u8::from(ComputationType::from(b)), b);
            if let Some(i) = PidIndex::new(b) {
                assert_eq!(i.get(), b);
            } else {
                assert!(b > 8);
            }
        }
    }

    fn fin() -> impl Strategy<Value = f32> + Clone {
        -1e6f32..1e6
    }
    fn nonneg() -> impl Strategy<Value = f32> + Clone {
        0.0f32..1e6
    }

    fn arb_controller() -> impl Strategy<Value = (Direction, Controller)> {
        use Controller::*;
        let ct = any::<u8>().prop_map(ControllerType::from);
        let st = any::<u8>().prop_map(Status::from);
        prop_oneof![
            Just((UP, TypeQuery {})),
            ct.clone()
                .prop_map(|controller| (DOWN, TypeReply { controller })),
            ct.clone()
                .prop_map(|controller| (UP, Select { controller })),
            (ct, st.clone())
                .prop_map(|(controller, status)| (DOWN, SelectReply { controller, status })),
            (0u8..9, fin(), fin(), fin(), nonneg()).prop_map(|(i, kp, ki, kd, i_limit)| (
                UP,
                PidGains {
                    index: PidIndex::new(i).unwrap(),
                    kp,
                    ki,
                    kd,
                    i_limit
                }
            )),
            (any::<u8>(), st.clone())
                .prop_map(|(index, status)| (DOWN, PidReply { index, status })),
            (0u8..4, 1usize..=6)
                .prop_flat_map(|(row, n)| (
                    Just(row),
                    0u8..=(24 - n as u8),
                    prop::collection::vec(fin(), n)
                ))
                .prop_map(|(row, col, k)| (
                    UP,
                    SgsfGains {
                        row,
                        col,
                        k: k.into_iter().collect()
                    }
                )),
            (any::<u8>(), any::<u8>(), st.clone())
                .prop_map(|(row, col, status)| (DOWN, SgsfReply { row, col, status })),
            any::<bool>().prop_map(|enable| (UP, ThrustControl { enable })),
            (any::<bool>(), st)
                .prop_map(|(enable, status)| (DOWN, ThrustControlReply { enable, status })),
        ]
    }

    fn arb_computation() -> impl Strategy<Value = (Direction, Computation)> {
        use Computation::*;
        let other = any::<u8>()
            .prop_filter("not localization", |&t| t != 1)
            .prop_map(ComputationType::from);
        let data = prop::collection::vec(any::<u8>(), 0..=28)
            .prop_map(|v| v.into_iter().collect::<ArrayVec<u8, 28>>());
        let dir = prop_oneof![Just(UP), Just(DOWN)];
        prop_oneof![
            Just((UP, TypeQuery {})),
            (any::<u8>(), any::<bool>(), any::<u16>()).prop_map(|(t, enabled, rate_hz)| (
                DOWN,
                TypeReply {
                    computation: t.into(),
                    enabled,
                    rate_hz
                }
            )),
            (dir.clone(), any::<u8>(), prop::array::uniform7(fin())).prop_map(
                |(d, src_agent, v)| (
                    d,
                    LocalizationData {
                        src_agent,
                        x_hat_m: v[0],
                        y_hat_m: v[1],
                        z_hat_m: v[2],
                        alpha: v[3],
                        beta: v[4],
                        gamma: v[5],
                        range_m: v[6]
                    }
                )
            ),
            (dir, other.clone(), any::<u8>(), data.clone()).prop_map(
                |(d, computation, src_agent, data)| (
                    d,
                    Data {
                        computation,
                        src_agent,
                        data
                    }
                )
            ),
            any::<bool>().prop_map(|enable| (UP, Enable { enable })),
            (
                0.001f32..10.0,
                nonneg(),
                nonneg(),
                nonneg(),
                0u8..16,
                0u8..8
            )
                .prop_map(|(step_h, k1, k2, k3, agent, tdma_slot)| (
                    UP,
                    UpdateLocalization {
                        step_h,
                        k1,
                        k2,
                        k3,
                        agent,
                        tdma_slot
                    }
                )),
            (other, data).prop_map(|(computation, data)| (UP, Update { computation, data })),
            (1u16..=1000).prop_map(|rate_hz| (UP, SetRate { rate_hz })),
            (any::<u8>(), any::<u8>()).prop_map(|(opcode, s)| (
                DOWN,
                ConfigureReply {
                    opcode,
                    status: s.into()
                }
            )),
            (
                any::<u8>(),
                0u8..3,
                0.0f32..=10.0,
                prop_oneof![Just(0.0f32), 0.0f32..=60.0],
                prop_oneof![Just((0.0f32, 0.0f32)), (0.0f32..=10.0, 0.0f32..=10.0)]
            )
                .prop_map(|(t, m, gain, hold_s, (speed_m_s, residual_m))| (
                    UP,
                    SetBiasEstimation {
                        computation: t.into(),
                        mode: BiasMode::from_wire(m).unwrap_or_default(),
                        gain,
                        hold_s,
                        gate: BiasGate {
                            speed_m_s,
                            residual_m
                        }
                    }
                )),
            (any::<u8>(), arb_encoding(true)).prop_map(|(t, encoding)| (
                UP,
                SetEncoding {
                    computation: t.into(),
                    encoding
                }
            )),
            (arb_encoding(false), any::<u8>(), any::<u16>()).prop_map(|(encoding, src, c)| {
                let v = |k: u16| encoding.decode16(c.wrapping_add(k) & 0x3FFF).unwrap_or(0.0);
                (
                    DOWN,
                    LocalizationCompact {
                        encoding,
                        state: arb_state(src, v),
                        range_m: v(7),
                    },
                )
            }),
            (
                arb_encoding(false),
                any::<u8>(),
                any::<u16>(),
                arb_telemetry()
            )
                .prop_map(|(encoding, src, c, telemetry)| {
                    let v = |k: u16| encoding.decode16(c.wrapping_add(k) & 0x3FFF).unwrap_or(0.0);
                    (
                        DOWN,
                        LocalizationCompactTelemetry {
                            encoding,
                            state: arb_state(src, v),
                            range_m: v(7),
                            telemetry,
                        },
                    )
                }),
            arb_telemetry().prop_map(|telemetry| (DOWN, Telemetry { telemetry })),
            prop_oneof![Just(0u16), TELEMETRY_PERIOD_MS]
                .prop_map(|period_ms| (UP, SetTelemetry { period_ms })),
            (
                arb_encoding(false),
                prop::collection::vec((any::<u8>(), any::<u16>()), 1..=2)
            )
                .prop_map(|(encoding, items)| (
                    UP,
                    LocalizationPacked {
                        encoding,
                        items: items
                            .into_iter()
                            .map(|(src, c)| arb_state(src, |k: u16| encoding
                                .decode16(c.wrapping_add(k) & 0x3FFF)
                                .unwrap_or(0.0)))
                            .collect(),
                    }
                )),
        ]
    }

    fn arb_telemetry() -> impl Strategy<Value = TelemetryRecord> + Clone {
        (
            0u32..=0x00FF_FFFF,
            any::<u8>(),
            any::<u16>(),
            any::<u16>(),
            any::<u16>(),
            any::<u16>(),
        )
            .prop_map(
                |(timestamp_ms, mode, watchdog_fallbacks, watchdog_cuts, base_thrust, vbat_mv)| {
                    TelemetryRecord {
                        timestamp_ms,
                        mode,
                        watchdog_fallbacks,
                        watchdog_cuts,
                        base_thrust,
                        vbat_mv,
                    }
                },
            )
    }

    #[test]
    fn golden_telemetry_record() {
        use Computation::*;
        // The firmware host test's packet (test_loc_telemetry_record): f16 state of agent 3,
        // then 11 ms, mode 0, 65535 fallbacks (saturated), 3 cuts, thrust 41000, 3700 mV.
        let f16_vals = [0, 60, 0, 64, 0, 184, 102, 46, 102, 50, 205, 52];
        let mut state = vec![1, 1, 0, 3];
        state.extend(f16_vals);
        state.extend([128, 68]);
        // struct.pack('<I', 11)[:3] + struct.pack('<BHHHH', 0, 65535, 3, 41000, 3700)
        let record = [11, 0, 0, 0, 255, 255, 3, 0, 0x28, 0xA0, 0x74, 0x0E];
        let mut with = state.clone();
        with.extend(record);
        assert_eq!(
            with.len(),
            crate::header::MAX_PAYLOAD,
            "the CRTP limit, exactly"
        );
        let t = TelemetryRecord {
            timestamp_ms: 11,
            mode: 0,
            watchdog_fallbacks: 65535,
            watchdog_cuts: 3,
            base_thrust: 41000,
            vbat_mv: 3700,
        };
        let m = Computation::decode(DOWN, Channel::C3, &with).unwrap();
        let LocalizationCompactTelemetry {
            telemetry,
            state: s,
            range_m,
            ..
        } = m.clone()
        else {
            panic!("{m:?}")
        };
        assert_eq!((telemetry, s.src_agent, range_m), (t, 3, 4.5));
        assert_eq!(m.to_raw().unwrap().payload.as_slice(), with.as_slice());
        let mut alone = vec![0];
        alone.extend(record);
        let m = Computation::decode(DOWN, Channel::C3, &alone).unwrap();
        assert_eq!(m, Telemetry { telemetry: t });
        assert_eq!(m.to_raw().unwrap().payload.as_slice(), alone.as_slice());
        // The health block's names and values; the battery as its f32 reads.
        let v = t.health_values();
        assert_eq!(v[0], ("rfw.mode", 0.0));
        assert_eq!(v[4], ("pm.vbat", f64::from(3.7f32)));
        // Split: the 18-byte state frame as it came, and the record.
        let mut frame = vec![0xB3];
        frame.extend(&with);
        let sp = split_telemetry(&frame).unwrap();
        assert_eq!(sp.telemetry, t);
        assert_eq!(sp.state.as_deref(), Some(&frame[..19]));
        assert!(compact_state(sp.state.as_deref().unwrap()).is_some());
        let mut frame = vec![0xB3];
        frame.extend(&alone);
        assert_eq!(split_telemetry(&frame).map(|s| s.state), Some(None));
        // A plain compact state and other frames carry no record.
        let mut frame = vec![0xB3];
        frame.extend(&state);
        assert_eq!(split_telemetry(&frame), None);
        assert_eq!(split_telemetry(&[0xB1, 0]), None);
        // Opcode 5: [0x05, period_ms u16]; 0 is off, 10-10000 ms, else invalid both ways.
        check(UP, SetTelemetry { period_ms: 100 }, &[5, 100, 0]);
        check(UP, SetTelemetry { period_ms: 0 }, &[5, 0, 0]);
        assert!(Computation::decode(UP, Channel::C2, &[5, 9, 0]).is_err());
        assert!(Computation::decode(UP, Channel::C2, &[5, 100]).is_err());
        assert!(SetTelemetry { period_ms: 10_001 }.to_raw().is_err());
        // Short, long, an uplink type 0, and a 25-bit timestamp.
        assert!(Computation::decode(DOWN, Channel::C3, &with[..29]).is_err());
        assert!(Computation::decode(DOWN, Channel::C3, &alone[..12]).is_err());
        let mut long = alone.clone();
        long.push(0);
        assert!(Computation::decode(DOWN, Channel::C3, &long).is_err());
        assert!(Computation::decode(UP, Channel::C3, &alone).is_err());
        let big = TelemetryRecord {
            timestamp_ms: 1 << 24,
            ..t
        };
        assert!(Telemetry { telemetry: big }.to_raw().is_err());
    }

    fn arb_encoding(with_f32: bool) -> impl Strategy<Value = StateEncoding> + Clone {
        let compact = prop_oneof![
            Just(StateEncoding::F16),
            SCALE_EXP.prop_map(|scale_exp| StateEncoding::I16 { scale_exp }),
        ];
        if with_f32 {
            prop_oneof![Just(StateEncoding::F32), compact].boxed()
        } else {
            compact.boxed()
        }
    }

    /// A state whose values are 16-bit codes (`v(k)` decodes the k-th), so it round-trips.
    fn arb_state(src_agent: u8, v: impl Fn(u16) -> f32) -> LocState {
        LocState {
            src_agent,
            x_hat_m: v(1),
            y_hat_m: v(2),
            z_hat_m: v(3),
            alpha: v(4),
            beta: v(5),
            gamma: v(6),
        }
    }

    fn arb_commander() -> impl Strategy<Value = ThesisCommander> {
        prop_oneof![
            prop::array::uniform4(fin()).prop_map(|v| ThesisCommander::PositionData {
                x_m: v[0],
                y_m: v[1],
                z_m: v[2],
                yaw_rad: v[3]
            }),
            (prop::array::uniform4(fin()), any::<u16>(), any::<u8>()).prop_map(
                |(v, base_thrust, flags)| ThesisCommander::Setpoint {
                    x_m: v[0],
                    y_m: v[1],
                    z_m: v[2],
                    yaw_rad: v[3],
                    base_thrust,
                    reset_controllers: flags & 1 != 0,
                    arm: flags & 2 != 0,
                    reserved_flags: flags & 0xFC
                }
            ),
            prop::collection::vec(
                (
                    any::<u8>(),
                    any::<i16>(),
                    any::<i16>(),
                    any::<i16>(),
                    any::<i16>()
                ),
                1..=MAX_PACKED_POSITIONS
            )
            .prop_map(|v| ThesisCommander::PositionPacked {
                items: v
                    .into_iter()
                    .map(|(id, x_mm, y_mm, z_mm, yaw_e4rad)| PackedPosition {
                        id,
                        x_mm,
                        y_mm,
                        z_mm,
                        yaw_e4rad
                    })
                    .collect()
            }),
        ]
    }

    fn rt<S: Service + PartialEq + std::fmt::Debug>(
        dir: Direction,
        m: &S,
    ) -> Result<(), TestCaseError> {
        let raw = m.to_raw().unwrap();
        prop_assert_eq!(
            &S::decode(dir, raw.header.channel, &raw.payload).unwrap(),
            m
        );
        Ok(())
    }

    proptest! {
        #[test]
        fn controller_round_trip((dir, m) in arb_controller()) {
            rt(dir, &m)?;
            #[cfg(feature = "serde")]
            prop_assert_eq!(serde_json::from_str::<Controller>(&serde_json::to_string(&m).unwrap()).unwrap(), m);
        }

        #[test]
        fn computation_round_trip((dir, m) in arb_computation()) {
            rt(dir, &m)?;
            #[cfg(feature = "serde")]
            prop_assert_eq!(serde_json::from_str::<Computation>(&serde_json::to_string(&m).unwrap()).unwrap(), m);
        }

        #[test]
        fn commander_round_trip(m in arb_commander()) {
            rt(UP, &m)?;
            #[cfg(feature = "serde")]
            prop_assert_eq!(serde_json::from_str::<ThesisCommander>(&serde_json::to_string(&m).unwrap()).unwrap(), m);
        }

        #[test]
        fn never_panics(up in any::<bool>(), ch in 0u8..4, bytes in prop::collection::vec(any::<u8>(), 0..40)) {
            let dir = if up { UP } else { DOWN };
            let ch = Channel::new(ch).unwrap();
            let _ = Controller::decode(dir, ch, &bytes);
            let _ = Computation::decode(dir, ch, &bytes);
            let _ = ThesisCommander::decode(dir, ch, &bytes);
        }
    }
}
