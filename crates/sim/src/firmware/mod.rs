//! Firmware-in-the-loop: the real C firmware core (`firmware/core`, compiled by `build.rs`)
//! behind a safe API.
//!
//! - [`Firmware`]: one `rfw_vehicle`, driven by the core's three entry points
//!   ([`Firmware::handle_packet`], [`Firmware::step_500hz`], [`Firmware::computation_step`]) plus
//!   the UWB range and a log snapshot. It knows nothing about the simulator, so other layers (the
//!   CRTP service emulation, `sim::crazyflie`) can wrap it too.
//! - [`FirmwareController`]: a [`Firmware`] as the world's [`FlightController`]: IMU samples in
//!   (sensor axes, converted to the core's °/s and g), motor commands out, CRTP ports 10–12 in,
//!   replies and computation packets out through a bounded queue.
//! - [`Scenario`]: a world whose vehicles fly the firmware, fed by a ground station that does
//!   what radiod does: every mocap frame becomes a port 12 ch 0 position packet (NED, yaw), and
//!   setpoints go up on port 12 ch 1 once, when they change (thesis 4.1.4.1).
//! - [`metrics`]: rise time, overshoot and settling time of a recorded step response.
//! - [`thesis`]: the chapter 7 experiments (step responses, battery discharge) as functions.
//!
//! # Units and axes at the boundary
//! The sim's [`ImuSample`] is in the MPU-9250's own axes (x left, y back, z up) in rad/s and
//! m/s²; `rfw_step_500hz` wants the same axes in °/s and g (it applies appendix A's conversion
//! itself). Motor commands are `[m1, m2, m3, m4]` on both sides: front-right, rear-right,
//! rear-left, front-left, m1 and m3 counter-clockwise seen from above (`docs/firmware.md`,
//! [`crate::powertrain`]); `tests/firmware.rs` checks it by stepping roll, pitch and yaw through
//! the whole loop. Time is [`SimTime`] truncated to whole microseconds.
//!
//! # Invariants
//! - The core is called only from `&mut self` methods: it is not reentrant and holds no global
//!   state, so one [`Firmware`] per vehicle is all the isolation needed.
//! - No allocation after [`Firmware::new`]; packet payloads are `ArrayVec<u8, 30>`.
//! - Bad input (oversized payloads, unknown ports, non-finite values) is a status, never a panic.

mod ffi;
pub mod metrics;
mod scenario;
pub mod thesis;

pub use scenario::{encode_position, Port12Setpoint, Scenario, ScenarioError};

use crate::sensors::{ImuSample, UwbRange};
use crate::time::SimTime;
use crate::world::FlightController;
use arrayvec::ArrayVec;
pub use crtp::value::Errno;
use std::collections::VecDeque;
use thiserror::Error;

/// Largest CRTP payload (bytes).
pub const MAX_PAYLOAD: usize = ffi::MAX_PAYLOAD;
/// The longest gap between two calls of the core's computation step (µs), whatever its rate:
/// the core's contract (`rfw_computation_step` in `vehicle.h`), so that a telemetry record
/// sent alone keeps its period.
const COMPUTATION_CALL_MAX_US: u32 = 10_000;
/// A CRTP payload to or from the firmware.
pub type Payload = ArrayVec<u8, MAX_PAYLOAD>;

/// The controller selected at start (port 10 ch 0's type byte).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum ControllerType {
    /// Motors follow the base thrust only.
    Bypass,
    /// Nine nested PIDs (thesis 7.1, table 7.1).
    #[default]
    Pid,
    /// 4×24 static-gain state feedback (thesis 7.2).
    Sgsf,
}

impl ControllerType {
    /// The wire value.
    pub fn wire(self) -> u8 {
        match self {
            ControllerType::Bypass => 0,
            ControllerType::Pid => 1,
            ControllerType::Sgsf => 2,
        }
    }

    fn from_c(v: u32) -> Option<ControllerType> {
        match v {
            0 => Some(ControllerType::Bypass),
            1 => Some(ControllerType::Pid),
            2 => Some(ControllerType::Sgsf),
            _ => None,
        }
    }
}

/// Battery-sag compensation (thesis 5.3.1).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum ThrustCompensation {
    /// None: the mixer output goes to the motors as is.
    None,
    /// Eq 5.2: `u_T · (1 + (3.7 − V_b)/3.7)` before the mixer (the thesis's method).
    #[default]
    Scale,
    /// The stock firmware's per-motor remap (figure 5.3a).
    Stock,
}

impl ThrustCompensation {
    fn to_c(self) -> u32 {
        match self {
            ThrustCompensation::None => 0,
            ThrustCompensation::Scale => 1,
            ThrustCompensation::Stock => 2,
        }
    }
}

/// One PID's gains in the loop's own units (`docs/firmware.md`, "Units").
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub struct PidGains {
    pub kp: f32,
    pub ki: f32,
    pub kd: f32,
    /// Bound on the integral state (error·s), ≥ 0.
    pub i_limit: f32,
}

/// PID indices (port 10 ch 1, figure 4.1's order).
pub mod pid_index {
    pub const X: usize = 0;
    pub const Y: usize = 1;
    pub const Z: usize = 2;
    pub const ROLL: usize = 3;
    pub const PITCH: usize = 4;
    pub const YAW: usize = 5;
    pub const ROLL_RATE: usize = 6;
    pub const PITCH_RATE: usize = 7;
    pub const YAW_RATE: usize = 8;
}

/// SGSF state columns `[u v w p q r x y z φ θ ψ]` (errata item 3); integrals at `+ 12`.
pub mod sgsf_col {
    pub const U: usize = 0;
    pub const V: usize = 1;
    pub const W: usize = 2;
    pub const X: usize = 6;
    pub const Y: usize = 7;
    pub const Z: usize = 8;
    pub const INTEGRAL: usize = 12;
}

/// What a [`Firmware`] starts with. [`FirmwareConfig::default`] is the core's own
/// `rfw_config_default` (table 7.1 PID, the thesis's K_s/K_i, eq 5.2, address byte 0xE7).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FirmwareConfig {
    pub controller: ControllerType,
    /// Low byte of the radio address: picks this vehicle's item out of port 12 ch 2 packets.
    pub address_id: u8,
    pub thrust_compensation: ThrustCompensation,
    /// `u_T = base + controller thrust` (port 10 ch 2); off, `u_T` is the base thrust.
    pub thrust_controller: bool,
    /// Start of the watchdog fallback (ms without position data).
    pub position_timeout_ms: u32,
    /// The longest flight without position data (ms): motors cut if still airborne. The
    /// fallback's own budget, from the height at its start, usually ends it sooner.
    pub position_cutoff_ms: u32,
    /// The fallback's target descent rate (m/s), held closed-loop on the IMU's vertical speed.
    pub fallback_descent_m_s: f32,
    /// Table 7.1, indexed by [`pid_index`].
    pub pid: [PidGains; 9],
    /// `K = [K_s | K_i]`, rows `u_T u_A u_E u_R`, columns as [`sgsf_col`].
    pub sgsf_k: [[f32; 24]; 4],
    /// Localization agent number (< 16) and UWB TDMA slot (< 8).
    pub agent: u8,
    pub tdma_slot: u8,
    /// Computation rate (Hz, 1..=1000).
    pub computation_rate_hz: u16,
    /// Mahony filter gains (eq 5.1): proportional (1/s) and integral (1/s²) on the gravity
    /// error. 0.8 and 0.002 by default.
    pub mahony_kp: f32,
    pub mahony_ki: f32,
}

impl Default for FirmwareConfig {
    fn default() -> Self {
        Self::from_c(&ffi::RfwConfig::default_from_c())
    }
}

impl FirmwareConfig {
    fn from_c(c: &ffi::RfwConfig) -> Self {
        let tc = match c.thrust_comp {
            0 => ThrustCompensation::None,
            2 => ThrustCompensation::Stock,
            _ => ThrustCompensation::Scale,
        };
        Self {
            controller: ControllerType::from_c(c.controller).unwrap_or_default(),
            address_id: c.address_id,
            thrust_compensation: tc,
            thrust_controller: c.thrust_ctrl_enabled != 0,
            position_timeout_ms: c.position_timeout_ms,
            position_cutoff_ms: c.position_cutoff_ms,
            fallback_descent_m_s: c.fallback_descent_m_s,
            pid: c.pid.map(|g| PidGains {
                kp: g.kp,
                ki: g.ki,
                kd: g.kd,
                i_limit: g.i_limit,
            }),
            sgsf_k: c.sgsf_k,
            agent: c.loc.agent,
            tdma_slot: c.loc.tdma_slot,
            computation_rate_hz: c.computation_rate_hz,
            mahony_kp: c.mahony_kp,
            mahony_ki: c.mahony_ki,
        }
    }

    fn to_c(self) -> ffi::RfwConfig {
        let mut c = ffi::RfwConfig::default_from_c();
        c.controller = u32::from(self.controller.wire());
        c.address_id = self.address_id;
        c.thrust_comp = self.thrust_compensation.to_c();
        c.thrust_ctrl_enabled = u8::from(self.thrust_controller);
        c.position_timeout_ms = self.position_timeout_ms;
        c.position_cutoff_ms = self.position_cutoff_ms;
        c.fallback_descent_m_s = self.fallback_descent_m_s;
        c.pid = self.pid.map(|g| ffi::RfwPidGains {
            kp: g.kp,
            ki: g.ki,
            kd: g.kd,
            i_limit: g.i_limit,
        });
        c.sgsf_k = self.sgsf_k;
        c.loc.agent = self.agent;
        c.loc.tdma_slot = self.tdma_slot;
        c.computation_rate_hz = self.computation_rate_hz;
        c.mahony_kp = self.mahony_kp;
        c.mahony_ki = self.mahony_ki;
        c
    }

    /// The SGSF variant the firmware's own closed-loop test flies: K_s's x and y position gains
    /// halved (K(u_E, x) −5000 → −2500, K(u_A, y) 5119 → 2559.5), which satisfies the Routh
    /// condition `K_θ K_u > K_q K_x` that the printed gains miss on a drag-free model
    /// (`docs/firmware.md`, "SGSF"). Everything else stays as printed.
    pub fn with_sgsf_xy_halved(mut self) -> Self {
        for (row, col) in [(2, sgsf_col::X), (1, sgsf_col::Y)] {
            if let Some(k) = self.sgsf_k.get_mut(row).and_then(|r| r.get_mut(col)) {
                *k *= 0.5;
            }
        }
        self
    }
}

/// Why a [`Firmware`] could not be made.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum FirmwareError {
    /// The Rust mirror of `rfw_config` does not match the compiled C (a header changed).
    #[error("rfw_config is {c} bytes in C but {rust} in the Rust mirror")]
    Layout { c: usize, rust: usize },
    /// `rfw_init` rejected a value (errno in `status`).
    #[error("rfw_init rejected the configuration (status {status})")]
    InvalidConfig { status: i32 },
}

/// What [`Firmware::handle_packet`] returns: the status and the reply to send down, if any
/// (ports 10 and 11 ch 0/2 reply; port 12 and 11 ch 1 never do).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct PacketResult {
    /// The core's errno (`docs/protocol.md`), in the codec's one errno type.
    pub status: Errno,
    pub reply: Option<Payload>,
}

/// Flight mode (the position watchdog's state).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum FlightMode {
    #[default]
    Idle,
    Fly,
    Fallback,
    Cut,
}

impl FlightMode {
    fn from_c(v: u32) -> Self {
        match v {
            1 => FlightMode::Fly,
            2 => FlightMode::Fallback,
            3 => FlightMode::Cut,
            _ => FlightMode::Idle,
        }
    }
}

/// Mixer inputs in motor-command units.
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub struct MixerInput {
    pub u_t: f32,
    pub u_a: f32,
    pub u_e: f32,
    pub u_r: f32,
}

/// The firmware's view of the setpoint (port 12 ch 1).
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub struct FirmwareSetpoint {
    pub position_ned_m: [f32; 3],
    pub yaw_rad: f32,
    pub base_thrust: u16,
    pub flags: u8,
}

/// The localization computation's estimate (thesis 8.4.2's shared variables plus a, μ).
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub struct LocalizationEstimate {
    pub target_ned_m: [f32; 3],
    pub duals: [f32; 3],
    pub a: f32,
    pub mu: f32,
    pub range_m: f32,
    /// The range-bias estimate (m; 0 with the bias estimation off).
    pub bias_m: f32,
    pub neighbours: u8,
}

/// A copy of the core's internals after the last call (`rfw_get_log` + `rfw_get_state`).
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub struct FirmwareLog {
    pub mode: FlightMode,
    pub controller: ControllerType,
    pub setpoint: FirmwareSetpoint,
    /// Outer-loop outputs: attitude references (°) and the yaw-rate reference (°/s).
    pub roll_ref_deg: f32,
    pub pitch_ref_deg: f32,
    pub yaw_rate_ref_dps: f32,
    pub roll_rate_ref_dps: f32,
    pub pitch_rate_ref_dps: f32,
    /// The z loop's output (thrust units added to the base thrust).
    pub z_thrust: f32,
    /// Per PID ([`pid_index`]): output and its P, I, D terms.
    pub pid_out: [f32; 9],
    pub pid_p: [f32; 9],
    pub pid_i: [f32; 9],
    pub pid_d: [f32; 9],
    pub sgsf_u: [f32; 4],
    pub sgsf_xi: [f32; 24],
    /// Mixer input applied (before thrust compensation).
    pub mixer_input: MixerInput,
    pub thrust_scale: f32,
    pub motors: [u16; 4],
    pub localization: LocalizationEstimate,
    /// What the core believes: mocap position and its derivative (NED), Mahony roll/pitch/yaw
    /// (rad), body rates (rad/s).
    pub have_position: bool,
    pub position_ned_m: [f32; 3],
    pub velocity_ned_m_s: [f32; 3],
    pub attitude_rad: [f32; 3],
    pub rate_rad_s: [f32; 3],
    /// Whether the thrust controller is on (port 10 ch 2): `u_T = base + controller thrust`.
    pub thrust_controller: bool,
    /// Computation steps run (port 11) since start.
    pub computation_steps: u32,
    /// The core's input counters.
    pub counters: FirmwareCounters,
}

/// The core's counters of received and rejected input (`rfw_counters`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub struct FirmwareCounters {
    /// Packets answered with an error or dropped.
    pub rejected: u32,
    /// Dropped for a NaN/inf field.
    pub nonfinite: u32,
    pub position_rx: u32,
    pub setpoint_rx: u32,
    pub neighbour_rx: u32,
    pub watchdog_fallbacks: u32,
    /// Fallbacks that ended in the air (the descent budget spent): motors cut.
    pub watchdog_cuts: u32,
    /// Fallbacks that ended on the floor (touchdown): motors off, disarmed.
    pub watchdog_landings: u32,
}

/// One vehicle's firmware core. See the module docs.
#[derive(Debug, Clone)]
pub struct Firmware {
    v: ffi::VehicleBuf,
    /// Hint for [`Firmware::computation_due`]: the core keeps the real schedule.
    next_computation_us: u64,
    /// What it was started with, so that [`Firmware::reboot`] starts it again the same way.
    config: FirmwareConfig,
}

fn micros(t: SimTime) -> u64 {
    t.as_nanos() / 1000
}

impl Firmware {
    pub fn new(config: FirmwareConfig) -> Result<Firmware, FirmwareError> {
        let (_, c_size) = ffi::VehicleBuf::c_sizes();
        let rust = core::mem::size_of::<ffi::RfwConfig>();
        if c_size != rust {
            return Err(FirmwareError::Layout { c: c_size, rust });
        }
        let v = ffi::VehicleBuf::init(&config.to_c())
            .map_err(|e| FirmwareError::InvalidConfig { status: e.0 })?;
        Ok(Firmware {
            v,
            next_computation_us: 0,
            config,
        })
    }

    /// A power cycle: the core starts again from the configuration it was built with, all its
    /// state (controllers, watchdogs, mode, localization, computation) gone. The configuration
    /// was accepted once, so `rfw_init` accepts it again; were it ever to refuse, the core
    /// would keep its state and the refusal is returned.
    pub fn reboot(&mut self) -> Result<(), FirmwareError> {
        let v = ffi::VehicleBuf::init(&self.config.to_c())
            .map_err(|e| FirmwareError::InvalidConfig { status: e.0 })?;
        self.v = v;
        self.next_computation_us = 0;
        Ok(())
    }

    /// One CRTP payload for `port`/`channel` (ports 10–12 are the core's; others are
    /// [`Errno::Enoent`]).
    pub fn handle_packet(
        &mut self,
        now: SimTime,
        port: u8,
        channel: u8,
        payload: &[u8],
    ) -> PacketResult {
        if payload.len() > MAX_PAYLOAD {
            // The core would say the same without reading; deciding here keeps the pointer
            // handed to C within a 30-byte promise.
            return PacketResult {
                status: Errno::E2big,
                reply: None,
            };
        }
        let mut buf = [0u8; MAX_PAYLOAD];
        let (st, len) = self
            .v
            .handle_packet(micros(now), port, channel, payload, &mut buf);
        if port == 11 {
            // A rate or enable change: let the next computation_due() ask the core.
            self.next_computation_us = 0;
        }
        let reply = (len > 0).then(|| buf.iter().take(len).copied().collect());
        PacketResult {
            // The core's codes are small positive errnos; anything else is reported as 255.
            status: u8::try_from(st).map_or(Errno::Other(u8::MAX), Errno::from_code),
            reply,
        }
    }

    /// One 500 Hz stabilizer step: sensor-axes IMU sample (converted to °/s and g) and the
    /// battery's terminal voltage in, motor commands `[m1..m4]` out.
    pub fn step_500hz(&mut self, now: SimTime, imu: &ImuSample, battery_v: f32) -> [u16; 4] {
        let (gyro_dps, acc_g) = imu.firmware_units();
        let s = ffi::RfwImuSample {
            gyro_dps,
            acc_g,
            vbat_v: battery_v,
        };
        self.v.step_500hz(micros(now), &s).m
    }

    /// Whether [`Firmware::computation_step`] may have work at `now`: at most one call per
    /// computation period is useful. Calling more often is harmless (the core keeps its own
    /// schedule).
    pub fn computation_due(&self, now: SimTime) -> bool {
        micros(now) >= self.next_computation_us
    }

    /// The first time at which [`Firmware::computation_due`] is true (it stays false before,
    /// unless a packet changes the computation's rate or enable).
    pub fn next_computation_at(&self) -> SimTime {
        SimTime::from_micros(self.next_computation_us)
    }

    /// Runs the installed computation if enabled and due; returns the port-11 channel (1 for
    /// f32, 3 for a compact state) and the payload to send to the neighbours.
    pub fn computation_step(&mut self, now: SimTime) -> Option<(u8, Payload)> {
        let now_us = micros(now);
        // The core asks to be called at least every 10 ms: a telemetry record (port 11
        // opcode 5) goes alone at its own period when no state is coming to carry it.
        let hint_us = self.v.computation_period_us().min(COMPUTATION_CALL_MAX_US);
        self.next_computation_us = now_us.saturating_add(u64::from(hint_us));
        let mut buf = [0u8; MAX_PAYLOAD];
        let (channel, len) = self.v.computation_step(now_us, &mut buf)?;
        Some((channel, buf.iter().take(len).copied().collect()))
    }

    /// Microseconds between computation steps at the present rate.
    pub fn computation_period_us(&self) -> u32 {
        self.v.computation_period_us()
    }

    /// This agent's measured UWB range to the localization target (m), used by the next
    /// computation step. Non-finite or negative values are ignored by the core.
    pub fn set_range(&mut self, now: SimTime, range_m: f32) {
        self.v.set_range(micros(now), range_m);
    }

    /// A copy of the internals (setpoints, PID terms, mixer inputs, motors, mode, estimates).
    pub fn log(&self) -> FirmwareLog {
        self.log_from(self.v.log())
    }

    /// [`Firmware::log`] without the PID terms (`pid_p`, `pid_i`, `pid_d`), the SGSF vectors
    /// and the localization's `a` and `mu`, which are zero: what the stock emulation's
    /// telemetry reads on every tick, for less than the whole log's copy.
    pub(crate) fn telemetry_log(&self) -> FirmwareLog {
        self.log_from(self.v.telemetry_log())
    }

    fn log_from(&self, l: ffi::RfwLog) -> FirmwareLog {
        let s = self.v.state();
        let sp = self.v.setpoint();
        FirmwareLog {
            mode: FlightMode::from_c(l.mode),
            controller: ControllerType::from_c(l.controller).unwrap_or_default(),
            setpoint: FirmwareSetpoint {
                position_ned_m: [sp.x, sp.y, sp.z],
                yaw_rad: sp.yaw,
                base_thrust: sp.base_thrust,
                flags: sp.flags,
            },
            roll_ref_deg: l.roll_ref_deg,
            pitch_ref_deg: l.pitch_ref_deg,
            yaw_rate_ref_dps: l.yaw_rate_ref_dps,
            roll_rate_ref_dps: l.roll_rate_ref_dps,
            pitch_rate_ref_dps: l.pitch_rate_ref_dps,
            z_thrust: l.z_thrust,
            pid_out: l.pid_out,
            pid_p: l.pid_p,
            pid_i: l.pid_i,
            pid_d: l.pid_d,
            sgsf_u: l.sgsf_u,
            sgsf_xi: l.sgsf_xi,
            mixer_input: MixerInput {
                u_t: l.u.u_t,
                u_a: l.u.u_a,
                u_e: l.u.u_e,
                u_r: l.u.u_r,
            },
            thrust_scale: l.thrust_scale,
            motors: l.motors,
            localization: LocalizationEstimate {
                target_ned_m: [l.loc.x_hat, l.loc.y_hat, l.loc.z_hat],
                duals: [l.loc.alpha, l.loc.beta, l.loc.gamma],
                a: l.loc_a,
                mu: l.loc_mu,
                range_m: l.loc_range_m,
                bias_m: l.loc_bias_m,
                neighbours: l.loc_neighbours,
            },
            have_position: s.have_position != 0,
            position_ned_m: [s.pos_m.x, s.pos_m.y, s.pos_m.z],
            velocity_ned_m_s: [s.vel_m_s.x, s.vel_m_s.y, s.vel_m_s.z],
            attitude_rad: [s.attitude.roll, s.attitude.pitch, s.attitude.yaw],
            rate_rad_s: [s.rate_rad_s.x, s.rate_rad_s.y, s.rate_rad_s.z],
            thrust_controller: self.v.thrust_ctrl_enabled(),
            computation_steps: self.v.computation_steps(),
            counters: {
                let c = self.v.counters();
                FirmwareCounters {
                    rejected: c.rejected,
                    nonfinite: c.nonfinite,
                    position_rx: c.position_rx,
                    setpoint_rx: c.setpoint_rx,
                    neighbour_rx: c.neighbour_rx,
                    watchdog_fallbacks: c.watchdog_fallbacks,
                    watchdog_cuts: c.watchdog_cuts,
                    watchdog_landings: c.watchdog_landings,
                }
            },
        }
    }
}

/// Most packets the controller holds for the ground; beyond it the oldest is dropped (and
/// counted): telemetry and computation data are only useful fresh.
pub const TX_QUEUE_CAPACITY: usize = 32;

/// Counters of a [`FirmwareController`].
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct ControllerCounters {
    /// Packets for ports the core does not own (dropped; the CRTP services layer handles those).
    pub unhandled: u64,
    /// Packets the core rejected (status other than OK).
    pub rejected: u64,
    /// Outgoing packets dropped because the queue was full (oldest first).
    pub tx_dropped: u64,
    /// Computation packets produced (port 11 ch 1).
    pub computation_packets: u64,
}

/// A [`Firmware`] attached to a simulated vehicle through the [`FlightController`] seam.
#[derive(Debug)]
pub struct FirmwareController {
    fw: Firmware,
    config: FirmwareConfig,
    tx: VecDeque<crtp::RawPacket>,
    counters: ControllerCounters,
    last_status: Option<Errno>,
}

impl FirmwareController {
    pub fn new(config: FirmwareConfig) -> Result<Self, FirmwareError> {
        Ok(Self {
            fw: Firmware::new(config)?,
            config,
            tx: VecDeque::with_capacity(TX_QUEUE_CAPACITY),
            counters: ControllerCounters::default(),
            last_status: None,
        })
    }

    /// The configuration it started with (port 10 traffic may have changed the core since).
    pub fn config(&self) -> &FirmwareConfig {
        &self.config
    }

    pub fn firmware(&self) -> &Firmware {
        &self.fw
    }

    pub fn firmware_mut(&mut self) -> &mut Firmware {
        &mut self.fw
    }

    pub fn log(&self) -> FirmwareLog {
        self.fw.log()
    }

    pub fn counters(&self) -> ControllerCounters {
        self.counters
    }

    /// The status of the last packet the core handled.
    pub fn last_status(&self) -> Option<Errno> {
        self.last_status
    }

    fn push(&mut self, port: u8, channel: u8, payload: &Payload) {
        let (Some(port), Some(channel)) = (crtp::Port::new(port), crtp::Channel::new(channel))
        else {
            return;
        };
        // Firmware sends link bits 0b00 (see crtp::Header).
        let header = crtp::Header {
            port,
            channel,
            link_bits: 0,
        };
        let mut p = crtp::RawPacket {
            header,
            payload: ArrayVec::new(),
        };
        if p.payload.try_extend_from_slice(payload).is_err() {
            return;
        }
        if self.tx.len() >= TX_QUEUE_CAPACITY {
            self.tx.pop_front();
            self.counters.tx_dropped += 1;
        }
        self.tx.push_back(p);
    }
}

impl FlightController for FirmwareController {
    fn handle_imu(&mut self, now: SimTime, imu: &ImuSample, battery_voltage_v: f32) -> [u16; 4] {
        self.fw.step_500hz(now, imu, battery_voltage_v)
    }

    fn handle_packet(&mut self, now: SimTime, packet: &crtp::RawPacket) {
        let port = packet.header.port.get();
        let channel = packet.header.channel.get();
        if !(10..=12).contains(&port) {
            self.counters.unhandled += 1;
            return;
        }
        let r = self.fw.handle_packet(now, port, channel, &packet.payload);
        if !r.status.is_ok() {
            self.counters.rejected += 1;
        }
        self.last_status = Some(r.status);
        if let Some(reply) = r.reply {
            self.push(port, channel, &reply);
        }
    }

    fn poll_packet(&mut self, _now: SimTime) -> Option<crtp::RawPacket> {
        self.tx.pop_front()
    }

    fn tick(&mut self, now: SimTime) {
        if self.fw.computation_due(now) {
            if let Some((channel, p)) = self.fw.computation_step(now) {
                self.counters.computation_packets += 1;
                self.push(11, channel, &p);
            }
        }
    }

    fn handle_uwb(&mut self, now: SimTime, range: &UwbRange) {
        self.fw.set_range(now, range.range_m as f32);
    }

    /// Only the computation task queues packets by itself (replies follow packets), and only
    /// when it is due.
    fn quiet_until(&self) -> SimTime {
        self.fw.next_computation_at()
    }

    fn as_any_mut(&mut self) -> Option<&mut dyn core::any::Any> {
        Some(self)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{SimTime, UwbConfig, Vec3, WorldConfig};

    /// The stock emulation's per-tick copy has every field of the full log but the ones it
    /// documents as left out (which are zero), in flight, where those are not.
    #[test]
    fn the_telemetry_copy_is_the_log_without_the_terms_it_leaves_out() {
        let cfg = WorldConfig {
            vehicle_count: 1,
            seed: 4,
            uwb: Some(UwbConfig::default()),
            ..WorldConfig::default()
        };
        let mut s = Scenario::new(cfg, |_| FirmwareConfig::default()).unwrap();
        let p = s.world().truth(0).unwrap().body.position_ned_m;
        s.start_hovering(0, Vec3::new(p.x, p.y, -0.5)).unwrap();
        s.run_until(SimTime::from_millis(300)).unwrap();
        let fw = s.controller(0).unwrap().firmware();
        let (mut full, t) = (fw.log(), fw.telemetry_log());
        assert!(full.pid_p.iter().any(|x| *x != 0.0), "a flight's PID terms");
        assert_eq!((t.pid_p, t.pid_i, t.pid_d), ([0.0; 9], [0.0; 9], [0.0; 9]));
        assert!(t.sgsf_u.iter().chain(&t.sgsf_xi).all(|x| *x == 0.0));
        assert_eq!((t.localization.a, t.localization.mu), (0.0, 0.0));
        full.pid_p = t.pid_p;
        full.pid_i = t.pid_i;
        full.pid_d = t.pid_d;
        full.sgsf_u = t.sgsf_u;
        full.sgsf_xi = t.sgsf_xi;
        full.localization.a = t.localization.a;
        full.localization.mu = t.localization.mu;
        assert_eq!(full, t);
    }

    /// Port 11 opcode 5 with the computation off: the core's record goes alone every period,
    /// even at a 1 Hz computation rate, because the step is called at least every 10 ms.
    #[test]
    fn a_telemetry_record_keeps_its_period_whatever_the_computation_rate() {
        let mut fw = Firmware::new(FirmwareConfig::default()).unwrap();
        let t0 = SimTime::ZERO;
        assert_eq!(fw.handle_packet(t0, 11, 2, &[2, 1, 0]).status, Errno::Ok);
        assert_eq!(fw.handle_packet(t0, 11, 2, &[5, 100, 0]).status, Errno::Ok);
        let mut records = 0;
        let mut now = SimTime::from_millis(1);
        while now < SimTime::from_millis(1001) {
            if fw.computation_due(now) {
                if let Some((channel, p)) = fw.computation_step(now) {
                    assert_eq!((channel, p.len(), p[0]), (3, 13, 0), "{p:?}");
                    records += 1;
                }
            }
            now = now.saturating_add_nanos(1_000_000);
        }
        assert_eq!(records, 10);
    }
}
