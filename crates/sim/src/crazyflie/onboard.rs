//! The seam to the on-board controller: the thesis's C core (ports 10–12) or a test double.
//!
//! [`OnboardCore`] is the shape of the core's three entry points (`rfw_handle_packet`,
//! `rfw_step_500hz`, `rfw_computation_step`) plus its logging accessor. The CRTP emulation in
//! [`super`] is written against this trait only, so it works the same over the C core
//! (firmware-in-the-loop) and over test doubles such as [`NullCore`].

use crate::sensors::ImuSample;
use crate::time::SimTime;
use arrayvec::ArrayVec;
use crtp::MAX_PAYLOAD;

/// A CRTP payload (at most 30 bytes).
pub type Payload = ArrayVec<u8, MAX_PAYLOAD>;

/// What the core did with one packet.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct CoreReply {
    /// `0` or the errno the core put in its reply (or that caused a silent drop).
    pub status: u8,
    /// The reply to send on the same port and channel, if any.
    pub reply: Option<Payload>,
}

/// The core's flight mode, as `rfw_mode`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum CoreMode {
    /// Not armed, no position or base thrust 0: motors off.
    #[default]
    Idle,
    Fly,
    /// Position stale: level attitude, thrust ramp down.
    Fallback,
    /// Position lost for the cutoff time: motors off until re-armed.
    Cut,
}

impl CoreMode {
    pub const fn code(self) -> u8 {
        match self {
            CoreMode::Idle => 0,
            CoreMode::Fly => 1,
            CoreMode::Fallback => 2,
            CoreMode::Cut => 3,
        }
    }
}

/// A snapshot of the core's internals for the log service. NED frame, SI units unless named.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct CoreLog {
    pub mode: CoreMode,
    /// Active controller type (0 bypass, 1 PID, 2 SGSF).
    pub controller: u8,
    pub thrust_ctrl_enabled: bool,
    /// Whether the core has position data at all.
    pub have_position: bool,
    /// Position from the last port-12 position data (m, NED).
    pub position_ned_m: [f32; 3],
    /// Numerical derivative of the position (m/s, NED).
    pub velocity_ned_m_s: [f32; 3],
    /// Attitude estimate roll, pitch, yaw (rad, NED convention).
    pub attitude_rad: [f32; 3],
    /// Body rates p, q, r (rad/s).
    pub rate_rad_s: [f32; 3],
    /// Setpoint x, y, z, yaw (m, rad; NED) and base thrust.
    pub setpoint: [f32; 4],
    pub base_thrust: u16,
    /// Outer-loop outputs.
    pub roll_ref_deg: f32,
    pub pitch_ref_deg: f32,
    pub yaw_rate_ref_dps: f32,
    pub roll_rate_ref_dps: f32,
    pub pitch_rate_ref_dps: f32,
    pub z_thrust: f32,
    /// PID outputs in wire index order (x, y, z, roll, pitch, yaw, roll rate, pitch rate, yaw rate).
    pub pid_out: [f32; 9],
    /// Mixer inputs u_T, u_A, u_E, u_R.
    pub mixer_in: [f32; 4],
    pub thrust_scale: f32,
    pub motors: [u16; 4],
    /// Localization computation: the target estimate (m, NED) and the measured range (m).
    pub loc_estimate_ned_m: [f32; 3],
    pub loc_range_m: f32,
    /// The localization's range-bias estimate (m), `comp.bias`.
    pub loc_bias_m: f32,
    pub loc_neighbours: u8,
    pub computation_steps: u32,
    /// Packets the core rejected or dropped.
    pub rejected: u32,
    /// Position-watchdog events: fallbacks entered (300 ms) and cuts (2 s).
    pub watchdog_fallbacks: u32,
    pub watchdog_cuts: u32,
}

/// The on-board control loop. Implementations are deterministic: no clock, no IO.
pub trait OnboardCore: Send {
    /// One CRTP payload for ports 10, 11 or 12.
    fn handle_packet(&mut self, now: SimTime, port: u8, channel: u8, payload: &[u8]) -> CoreReply;
    /// One 500 Hz stabilizer tick; returns the motor commands `[m1, m2, m3, m4]`.
    fn step_500hz(&mut self, now: SimTime, imu: &ImuSample, battery_v: f32) -> [u16; 4];
    /// The computation task's tick: the port-11 channel (1: f32, 3: compact, with or without
    /// the telemetry record of opcode 5, or the record alone) and payload, if due.
    fn computation_step(&mut self, now: SimTime) -> Option<(u8, Payload)>;
    /// This agent's measured range to the localization target (m).
    fn set_range(&mut self, now: SimTime, range_m: f32);
    fn log(&self) -> CoreLog;
    /// A power cycle: the core forgets everything and starts as it was built.
    fn reboot(&mut self);
}

/// A core that never spins the motors and answers nothing: for service tests that do not fly.
#[derive(Clone, Debug, Default)]
pub struct NullCore {
    /// Every packet it was given, as `(port, channel, payload)`, most recent last (bounded).
    pub received: Vec<(u8, u8, Payload)>,
}

impl NullCore {
    const KEEP: usize = 256;
}

impl OnboardCore for NullCore {
    fn handle_packet(&mut self, _now: SimTime, port: u8, channel: u8, payload: &[u8]) -> CoreReply {
        if self.received.len() >= Self::KEEP {
            self.received.remove(0);
        }
        let mut p = Payload::new();
        let n = payload.len().min(MAX_PAYLOAD);
        p.try_extend_from_slice(payload.get(..n).unwrap_or_default())
            .ok();
        self.received.push((port, channel, p));
        CoreReply::default()
    }

    fn step_500hz(&mut self, _now: SimTime, _imu: &ImuSample, _battery_v: f32) -> [u16; 4] {
        [0; 4]
    }

    fn computation_step(&mut self, _now: SimTime) -> Option<(u8, Payload)> {
        None
    }

    fn set_range(&mut self, _now: SimTime, _range_m: f32) {}

    fn log(&self) -> CoreLog {
        CoreLog::default()
    }

    fn reboot(&mut self) {
        self.received.clear();
    }
}

/// The thesis's C core (firmware-in-the-loop) is the core the sim flies.
impl OnboardCore for crate::firmware::Firmware {
    fn handle_packet(&mut self, now: SimTime, port: u8, channel: u8, payload: &[u8]) -> CoreReply {
        let r = crate::firmware::Firmware::handle_packet(self, now, port, channel, payload);
        let status = r.status.code();
        CoreReply {
            status,
            reply: r.reply.map(|p| p.iter().copied().collect()),
        }
    }

    fn step_500hz(&mut self, now: SimTime, imu: &ImuSample, battery_v: f32) -> [u16; 4] {
        crate::firmware::Firmware::step_500hz(self, now, imu, battery_v)
    }

    fn computation_step(&mut self, now: SimTime) -> Option<(u8, Payload)> {
        if !self.computation_due(now) {
            return None;
        }
        crate::firmware::Firmware::computation_step(self, now)
            .map(|(channel, p)| (channel, p.iter().copied().collect()))
    }

    fn set_range(&mut self, now: SimTime, range_m: f32) {
        crate::firmware::Firmware::set_range(self, now, range_m);
    }

    fn reboot(&mut self) {
        // The configuration was accepted when the core was built; a refusal now would keep
        // the old state, which the core's own log then still shows.
        let _ = crate::firmware::Firmware::reboot(self);
    }

    fn log(&self) -> CoreLog {
        use crate::firmware::FlightMode as M;
        // Every field CoreLog takes is in the telemetry copy (checked by a test in firmware).
        let l = crate::firmware::Firmware::telemetry_log(self);
        let u = l.mixer_input;
        CoreLog {
            mode: match l.mode {
                M::Idle => CoreMode::Idle,
                M::Fly => CoreMode::Fly,
                M::Fallback => CoreMode::Fallback,
                M::Cut => CoreMode::Cut,
            },
            controller: l.controller.wire(),
            thrust_ctrl_enabled: l.thrust_controller,
            have_position: l.have_position,
            position_ned_m: l.position_ned_m,
            velocity_ned_m_s: l.velocity_ned_m_s,
            attitude_rad: l.attitude_rad,
            rate_rad_s: l.rate_rad_s,
            setpoint: [
                l.setpoint.position_ned_m[0],
                l.setpoint.position_ned_m[1],
                l.setpoint.position_ned_m[2],
                l.setpoint.yaw_rad,
            ],
            base_thrust: l.setpoint.base_thrust,
            roll_ref_deg: l.roll_ref_deg,
            pitch_ref_deg: l.pitch_ref_deg,
            yaw_rate_ref_dps: l.yaw_rate_ref_dps,
            roll_rate_ref_dps: l.roll_rate_ref_dps,
            pitch_rate_ref_dps: l.pitch_rate_ref_dps,
            z_thrust: l.z_thrust,
            pid_out: l.pid_out,
            mixer_in: [u.u_t, u.u_a, u.u_e, u.u_r],
            thrust_scale: l.thrust_scale,
            motors: l.motors,
            loc_estimate_ned_m: l.localization.target_ned_m,
            loc_range_m: l.localization.range_m,
            loc_bias_m: l.localization.bias_m,
            loc_neighbours: l.localization.neighbours,
            computation_steps: l.computation_steps,
            rejected: l.counters.rejected,
            watchdog_fallbacks: l.counters.watchdog_fallbacks,
            watchdog_cuts: l.counters.watchdog_cuts,
        }
    }
}
