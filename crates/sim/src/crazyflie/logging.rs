//! The log service (port 5): a TOC v2 of named variables, up to [`MAX_BLOCKS`] blocks holding
//! up to [`MAX_OPS`] variables in all, started with a period in 10 ms units (START_BLOCK) or in
//! ms (START_BLOCK_V2), and typed data packets stamped with the 24-bit millisecond clock.
//!
//! Variables read a [`Telemetry`] snapshot that the vehicle refreshes every stabilizer tick,
//! so a block samples the same consistent state a firmware log task would.

use super::onboard::{CoreLog, CoreMode};
use crate::time::SimTime;
use arrayvec::ArrayVec;
use crtp::log::{Log, LogVariable, MAX_DATA_BYTES};
use crtp::toc::{TocCrc, TocName};
use crtp::value::{Errno, LogType, LogValue};
use crtp::wire::Writer;

/// Log blocks, as the firmware's `LOG_MAX_BLOCKS`.
pub const MAX_BLOCKS: usize = 16;
/// Variables over all blocks, as the firmware's `LOG_MAX_OPS`.
pub const MAX_OPS: usize = 128;

/// Everything a log variable can read. ENU (cflib's frame: x forward, y left, z up) for the
/// stock names; the thesis core's own values (`rfw.*`) stay NED as the core has them.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Telemetry {
    pub position_enu_m: [f32; 3],
    pub velocity_enu_m_s: [f32; 3],
    /// Roll, pitch, yaw (deg) with z up: roll right side down positive, pitch nose up
    /// positive, yaw counter-clockwise seen from above positive.
    pub attitude_enu_deg: [f32; 3],
    /// The same attitude as a quaternion `[x, y, z, w]`, body FLU to world ENU.
    pub attitude_enu_quat: [f32; 4],
    /// Setpoint the commander gives the core, ENU (m, deg).
    pub target_enu: [f32; 4],
    pub battery_v: f32,
    /// Stock `pm.state`: 0 battery, 3 low power.
    pub pm_state: i8,
    pub battery_level_pct: u8,
    pub rssi_dbm_abs: u8,
    pub connected: bool,
    pub supervisor_bits: u16,
    pub armed: bool,
    pub core: CoreLog,
    pub tx_dropped: u32,
    /// Computation steps whose packet was not queued (`comp.txSkipped`).
    pub computation_tx_skipped: u32,
    pub rx_errors: u32,
    /// Ground truth (ENU m), sim only: what a lab's motion-capture system would measure, for
    /// scripts that must forward positions themselves (`--no-mocap-feed`).
    pub truth_enu_m: [f32; 3],
    /// The last IMU sample in the stock firmware's body axes (x forward, y left, z up):
    /// specific force in g (+1 on z at rest) and rate in °/s.
    pub acc_g: [f32; 3],
    pub gyro_dps: [f32; 3],
}

type Getter = fn(&Telemetry) -> f64;

/// One entry of the log TOC.
#[derive(Clone, Copy, Debug)]
pub struct LogVarDef {
    pub group: &'static str,
    pub name: &'static str,
    pub ty: LogType,
    get: Getter,
}

macro_rules! v {
    ($g:literal, $n:literal, $t:ident, |$x:ident| $e:expr) => {
        LogVarDef {
            group: $g,
            name: $n,
            ty: LogType::$t,
            get: |$x: &Telemetry| f64::from($e),
        }
    };
}

/// The TOC, in TOC order (ids are indices). Groups are contiguous, as the firmware's linker
/// sections make them.
pub static VARIABLES: &[LogVarDef] = &[
    v!("stateEstimate", "x", F32, |t| t.position_enu_m[0]),
    v!("stateEstimate", "y", F32, |t| t.position_enu_m[1]),
    v!("stateEstimate", "z", F32, |t| t.position_enu_m[2]),
    v!("stateEstimate", "vx", F32, |t| t.velocity_enu_m_s[0]),
    v!("stateEstimate", "vy", F32, |t| t.velocity_enu_m_s[1]),
    v!("stateEstimate", "vz", F32, |t| t.velocity_enu_m_s[2]),
    v!("stateEstimate", "roll", F32, |t| t.attitude_enu_deg[0]),
    v!("stateEstimate", "pitch", F32, |t| t.attitude_enu_deg[1]),
    v!("stateEstimate", "yaw", F32, |t| t.attitude_enu_deg[2]),
    v!("stateEstimate", "qx", F32, |t| t.attitude_enu_quat[0]),
    v!("stateEstimate", "qy", F32, |t| t.attitude_enu_quat[1]),
    v!("stateEstimate", "qz", F32, |t| t.attitude_enu_quat[2]),
    v!("stateEstimate", "qw", F32, |t| t.attitude_enu_quat[3]),
    v!("stabilizer", "roll", F32, |t| t.attitude_enu_deg[0]),
    v!("stabilizer", "pitch", F32, |t| t.attitude_enu_deg[1]),
    v!("stabilizer", "yaw", F32, |t| t.attitude_enu_deg[2]),
    v!("stabilizer", "thrust", F32, |t| t.core.mixer_in[0]),
    v!("acc", "x", F32, |t| t.acc_g[0]),
    v!("acc", "y", F32, |t| t.acc_g[1]),
    v!("acc", "z", F32, |t| t.acc_g[2]),
    v!("gyro", "x", F32, |t| t.gyro_dps[0]),
    v!("gyro", "y", F32, |t| t.gyro_dps[1]),
    v!("gyro", "z", F32, |t| t.gyro_dps[2]),
    v!("ctrltarget", "x", F32, |t| t.target_enu[0]),
    v!("ctrltarget", "y", F32, |t| t.target_enu[1]),
    v!("ctrltarget", "z", F32, |t| t.target_enu[2]),
    v!("ctrltarget", "yaw", F32, |t| t.target_enu[3]),
    v!("pm", "vbat", F32, |t| t.battery_v),
    v!("pm", "state", I8, |t| t.pm_state),
    v!("pm", "batteryLevel", U8, |t| t.battery_level_pct),
    v!("motor", "m1", U16, |t| t.core.motors[0]),
    v!("motor", "m2", U16, |t| t.core.motors[1]),
    v!("motor", "m3", U16, |t| t.core.motors[2]),
    v!("motor", "m4", U16, |t| t.core.motors[3]),
    v!("radio", "rssi", U8, |t| t.rssi_dbm_abs),
    v!("radio", "isConnected", U8, |t| u8::from(t.connected)),
    v!("supervisor", "info", U16, |t| t.supervisor_bits),
    v!("sys", "armed", U8, |t| u8::from(t.armed)),
    v!("crtp", "txDropped", U32, |t| t.tx_dropped),
    v!("crtp", "rxErrors", U32, |t| t.rx_errors),
    // The thesis core (NED, the core's units).
    v!("rfw", "mode", U8, |t| t.core.mode.code()),
    v!("rfw", "ctrl", U8, |t| t.core.controller),
    v!("rfw", "thrustCtrl", U8, |t| u8::from(
        t.core.thrust_ctrl_enabled
    )),
    v!("rfw", "x", F32, |t| t.core.position_ned_m[0]),
    v!("rfw", "y", F32, |t| t.core.position_ned_m[1]),
    v!("rfw", "z", F32, |t| t.core.position_ned_m[2]),
    v!("rfw", "vx", F32, |t| t.core.velocity_ned_m_s[0]),
    v!("rfw", "vy", F32, |t| t.core.velocity_ned_m_s[1]),
    v!("rfw", "vz", F32, |t| t.core.velocity_ned_m_s[2]),
    v!("rfw", "roll", F32, |t| t.core.attitude_rad[0]),
    v!("rfw", "pitch", F32, |t| t.core.attitude_rad[1]),
    v!("rfw", "yaw", F32, |t| t.core.attitude_rad[2]),
    v!("rfw", "p", F32, |t| t.core.rate_rad_s[0]),
    v!("rfw", "q", F32, |t| t.core.rate_rad_s[1]),
    v!("rfw", "r", F32, |t| t.core.rate_rad_s[2]),
    v!("rfw", "spX", F32, |t| t.core.setpoint[0]),
    v!("rfw", "spY", F32, |t| t.core.setpoint[1]),
    v!("rfw", "spZ", F32, |t| t.core.setpoint[2]),
    v!("rfw", "spYaw", F32, |t| t.core.setpoint[3]),
    v!("rfw", "baseThrust", U16, |t| t.core.base_thrust),
    v!("rfw", "rollRef", F32, |t| t.core.roll_ref_deg),
    v!("rfw", "pitchRef", F32, |t| t.core.pitch_ref_deg),
    v!("rfw", "yawRateRef", F32, |t| t.core.yaw_rate_ref_dps),
    v!("rfw", "rollRateRef", F32, |t| t.core.roll_rate_ref_dps),
    v!("rfw", "pitchRateRef", F32, |t| t.core.pitch_rate_ref_dps),
    v!("rfw", "zThrust", F32, |t| t.core.z_thrust),
    v!("rfw", "pidX", F32, |t| t.core.pid_out[0]),
    v!("rfw", "pidY", F32, |t| t.core.pid_out[1]),
    v!("rfw", "pidZ", F32, |t| t.core.pid_out[2]),
    v!("rfw", "pidRoll", F32, |t| t.core.pid_out[3]),
    v!("rfw", "pidPitch", F32, |t| t.core.pid_out[4]),
    v!("rfw", "pidYaw", F32, |t| t.core.pid_out[5]),
    v!("rfw", "pidRollRate", F32, |t| t.core.pid_out[6]),
    v!("rfw", "pidPitchRate", F32, |t| t.core.pid_out[7]),
    v!("rfw", "pidYawRate", F32, |t| t.core.pid_out[8]),
    v!("rfw", "uT", F32, |t| t.core.mixer_in[0]),
    v!("rfw", "uA", F32, |t| t.core.mixer_in[1]),
    v!("rfw", "uE", F32, |t| t.core.mixer_in[2]),
    v!("rfw", "uR", F32, |t| t.core.mixer_in[3]),
    v!("rfw", "thrustScale", F32, |t| t.core.thrust_scale),
    v!("rfw", "rejected", U32, |t| t.core.rejected),
    v!("rfw", "wdFallbacks", U32, |t| t.core.watchdog_fallbacks),
    v!("rfw", "wdCuts", U32, |t| t.core.watchdog_cuts),
    // The firmware app feeds the stock supervisor a keep-alive setpoint unless the core cut.
    v!("rfw", "keepAlive", U8, |t| u8::from(
        t.core.mode != CoreMode::Cut
    )),
    // The thesis's computation (distributed localization, NED).
    v!("comp", "xHat", F32, |t| t.core.loc_estimate_ned_m[0]),
    v!("comp", "yHat", F32, |t| t.core.loc_estimate_ned_m[1]),
    v!("comp", "zHat", F32, |t| t.core.loc_estimate_ned_m[2]),
    v!("comp", "range", F32, |t| t.core.loc_range_m),
    v!("comp", "bias", F32, |t| t.core.loc_bias_m),
    v!("comp", "neighbours", U8, |t| t.core.loc_neighbours),
    v!("comp", "steps", U32, |t| t.core.computation_steps),
    v!("comp", "txSkipped", U32, |t| t.computation_tx_skipped),
    // Sim only: ground truth (not on a real Crazyflie).
    v!("sim", "x", F32, |t| t.truth_enu_m[0]),
    v!("sim", "y", F32, |t| t.truth_enu_m[1]),
    v!("sim", "z", F32, |t| t.truth_enu_m[2]),
];

/// The TOC's CRC key, over the table with its group markers (reference §6.4).
pub fn toc_crc() -> u32 {
    let mut crc = TocCrc::new();
    let mut open: Option<&str> = None;
    for v in VARIABLES {
        if open != Some(v.group) {
            if let Some(g) = open {
                crc.group_stop(g.as_bytes());
            }
            crc.group_start(v.group.as_bytes());
            open = Some(v.group);
        }
        crc.entry(v.ty.code(), v.name.as_bytes());
    }
    if let Some(g) = open {
        crc.group_stop(g.as_bytes());
    }
    crc.finish()
}

/// Finds a variable's id by `group.name`.
pub fn var_id(full_name: &str) -> Option<u16> {
    let (g, n) = full_name.split_once('.')?;
    VARIABLES
        .iter()
        .position(|v| v.group == g && v.name == n)
        .and_then(|i| u16::try_from(i).ok())
}

#[derive(Clone, Debug)]
struct Block {
    id: u8,
    /// `(variable index, fetch type)`.
    vars: Vec<(usize, LogType)>,
    period_ns: Option<u64>,
    next_ns: u64,
}

impl Block {
    fn bytes(&self) -> usize {
        self.vars.iter().map(|(_, t)| t.size()).sum()
    }
}

/// Log blocks of one vehicle.
#[derive(Clone, Debug, Default)]
pub struct LogService {
    blocks: Vec<Block>,
    crc: u32,
    /// When the firmware booted: data timestamps count from here, as the firmware's tick
    /// count does, so a reboot shows as a clock that went back.
    booted_ns: u64,
}

fn name(s: &str) -> TocName {
    TocName::from(s).unwrap_or_default()
}

fn value_of(ty: LogType, v: f64) -> LogValue {
    // `as` saturates (and maps NaN to 0), which is the sensible wire value for a narrow type.
    match ty {
        LogType::U8 => LogValue::U8(v as u8),
        LogType::U16 => LogValue::U16(v as u16),
        LogType::U32 => LogValue::U32(v as u32),
        LogType::I8 => LogValue::I8(v as i8),
        LogType::I16 => LogValue::I16(v as i16),
        LogType::I32 => LogValue::I32(v as i32),
        LogType::F32 => LogValue::F32(v as f32),
        LogType::Fp16 => LogValue::Fp16(v as f32),
    }
}

impl LogService {
    pub fn new() -> Self {
        Self::booted_at(SimTime::ZERO)
    }

    /// A log service whose firmware booted at `now` (its data timestamps start there).
    pub fn booted_at(now: SimTime) -> Self {
        Self {
            blocks: Vec::new(),
            crc: toc_crc(),
            booted_ns: now.as_nanos(),
        }
    }

    pub fn crc(&self) -> u32 {
        self.crc
    }

    pub fn block_count(&self) -> usize {
        self.blocks.len()
    }

    fn ops(&self) -> usize {
        self.blocks.iter().map(|b| b.vars.len()).sum()
    }

    /// Deletes every block (RESET, and what the firmware does on a lost link).
    pub fn reset(&mut self) {
        self.blocks.clear();
    }

    /// Handles one uplink log message; returns the reply.
    pub fn handle(&mut self, now: SimTime, msg: &Log) -> Option<Log> {
        let reply = |command: u8, block_id: u8, result: Errno| Log::ControlReply {
            command,
            block_id,
            result,
        };
        match msg {
            Log::TocGetInfoV2 {} => Some(Log::TocGetInfoV2Reply {
                count: VARIABLES.len() as u16,
                crc: self.crc,
                max_blocks: MAX_BLOCKS as u8,
                max_ops: MAX_OPS as u8,
            }),
            Log::TocGetItemV2 { id } => Some(match VARIABLES.get(usize::from(*id)) {
                Some(v) => Log::TocGetItemV2Reply {
                    id: *id,
                    log_type: v.ty,
                    group: name(v.group),
                    name: name(v.name),
                },
                None => Log::TocGetItemV2OutOfRange {},
            }),
            Log::CreateBlockV2 {
                block_id,
                variables,
                ..
            } => {
                let r = if self.blocks.iter().any(|b| b.id == *block_id) {
                    Errno::Eexist
                } else if self.blocks.len() >= MAX_BLOCKS {
                    Errno::Enomem
                } else {
                    match self.check(0, variables) {
                        Ok(vars) => {
                            self.blocks.push(Block {
                                id: *block_id,
                                vars,
                                period_ns: None,
                                next_ns: 0,
                            });
                            Errno::Ok
                        }
                        Err(e) => e,
                    }
                };
                Some(reply(0x06, *block_id, r))
            }
            Log::AppendBlockV2 {
                block_id,
                variables,
                ..
            } => {
                let bytes = self
                    .blocks
                    .iter()
                    .find(|b| b.id == *block_id)
                    .map(Block::bytes);
                let r = match bytes.map(|n| self.check(n, variables)) {
                    None => Errno::Enoent,
                    Some(Err(e)) => e,
                    Some(Ok(vars)) => {
                        if let Some(b) = self.blocks.iter_mut().find(|b| b.id == *block_id) {
                            b.vars.extend(vars);
                        }
                        Errno::Ok
                    }
                };
                Some(reply(0x07, *block_id, r))
            }
            Log::DeleteBlock { block_id } => {
                let before = self.blocks.len();
                self.blocks.retain(|b| b.id != *block_id);
                let r = if self.blocks.len() < before {
                    Errno::Ok
                } else {
                    Errno::Enoent
                };
                Some(reply(0x02, *block_id, r))
            }
            Log::StartBlock {
                block_id,
                period_ms,
            } => Some(reply(
                0x03,
                *block_id,
                self.start(now, *block_id, *period_ms),
            )),
            Log::StartBlockV2 {
                block_id,
                period_ms,
            } => Some(reply(
                0x08,
                *block_id,
                self.start(now, *block_id, *period_ms),
            )),
            Log::StopBlock { block_id } => {
                let r = match self.blocks.iter_mut().find(|b| b.id == *block_id) {
                    Some(b) => {
                        b.period_ns = None;
                        Errno::Ok
                    }
                    None => Errno::Enoent,
                };
                Some(reply(0x04, *block_id, r))
            }
            Log::Reset {} => {
                self.reset();
                Some(reply(0x05, 0, Errno::Ok))
            }
            _ => None,
        }
    }

    /// The variables to add to a block already holding `bytes` bytes, if all of them fit.
    fn check(
        &self,
        bytes: usize,
        variables: &[LogVariable],
    ) -> Result<Vec<(usize, LogType)>, Errno> {
        let mut add = Vec::with_capacity(variables.len());
        for v in variables {
            match *v {
                LogVariable::Toc {
                    var_id, fetch_type, ..
                } if usize::from(var_id) < VARIABLES.len() => {
                    add.push((usize::from(var_id), fetch_type));
                }
                // No raw memory in the sim: an address names nothing here.
                _ => return Err(Errno::Enoent),
            }
        }
        if bytes + add.iter().map(|(_, t)| t.size()).sum::<usize>() > MAX_DATA_BYTES {
            return Err(Errno::E2big);
        }
        if self.ops() + add.len() > MAX_OPS {
            return Err(Errno::Enomem);
        }
        Ok(add)
    }

    fn start(&mut self, now: SimTime, block_id: u8, period_ms: u16) -> Errno {
        match self.blocks.iter_mut().find(|b| b.id == block_id) {
            Some(b) => {
                // Period 0 samples once: due now, then stopped by `poll`.
                b.period_ns = Some(u64::from(period_ms) * 1_000_000);
                b.next_ns = now.as_nanos();
                Errno::Ok
            }
            None => Errno::Enoent,
        }
    }

    /// The data packets due at `now` (each block at most once per call).
    pub fn poll(&mut self, now: SimTime, t: &Telemetry, out: &mut impl FnMut(Log)) {
        // The firmware's 24-bit millisecond clock since boot.
        let ms = (now.as_nanos().saturating_sub(self.booted_ns) / 1_000_000) as u32 & 0x00FF_FFFF;
        for b in &mut self.blocks {
            let Some(period) = b.period_ns else { continue };
            if now.as_nanos() < b.next_ns {
                continue;
            }
            if period == 0 {
                b.period_ns = None;
            } else {
                // From this sample, not from the due time: a block started between steps
                // then keeps exact periods (a due time that fell between steps would make
                // the first interval one step short).
                b.next_ns = now.as_nanos().saturating_add(period);
            }
            let mut w = Writer::new(MAX_DATA_BYTES);
            for (i, ty) in &b.vars {
                let v = VARIABLES.get(*i).map_or(0.0, |d| (d.get)(t));
                // Cannot overflow: `append` keeps a block within MAX_DATA_BYTES.
                let _ = value_of(*ty, v).encode(&mut w);
            }
            let mut values = ArrayVec::new();
            let _ = values.try_extend_from_slice(w.as_slice());
            out(Log::Data {
                block_id: b.id,
                timestamp_ms: ms,
                values,
            });
        }
    }
}
