//! Hand-written `extern "C"` declarations for `firmware/core/include/rfw/*.h`.
//!
//! Every struct that crosses the boundary by value or pointer and whose fields Rust reads or
//! writes is mirrored with `#[repr(C)]`; `rfw_vehicle` stays opaque (an 8-byte-aligned buffer of
//! `rfw_vehicle_size()` bytes). C enums are `u32` here, never Rust enums, so that a value the C
//! side writes can never be an invalid Rust enum. The layouts are checked against the C
//! compiler's `sizeof`/`offsetof` by [`layout`] (a probe compiled from `csrc/rfw_layout.c`) in
//! the tests below and again at [`super::Firmware::new`].
//!
//! This is the only module of the crate allowed `unsafe`; the safe API is [`super::Firmware`].
#![allow(unsafe_code)]

use core::ffi::c_int;

pub(crate) const PID_COUNT: usize = 9;
pub(crate) const SGSF_INPUTS: usize = 4;
pub(crate) const SGSF_COLS: usize = 24;
pub(crate) const MAX_PAYLOAD: usize = 30;

/// `rfw_imu_sample` (sensing.h).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub(crate) struct RfwImuSample {
    pub(crate) gyro_dps: [f32; 3],
    pub(crate) acc_g: [f32; 3],
    pub(crate) vbat_v: f32,
}

/// `rfw_motor_out` (mixer.h).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub(crate) struct RfwMotorOut {
    pub(crate) m: [u16; 4],
}

/// `rfw_pid_gains` (pid.h).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub(crate) struct RfwPidGains {
    pub(crate) kp: f32,
    pub(crate) ki: f32,
    pub(crate) kd: f32,
    pub(crate) i_limit: f32,
}

/// `rfw_loc_params` (localization.h).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub(crate) struct RfwLocParams {
    pub(crate) step_h: f32,
    pub(crate) k1: f32,
    pub(crate) k2: f32,
    pub(crate) k3: f32,
    pub(crate) agent: u8,
    pub(crate) tdma_slot: u8,
    pub(crate) bias_mode: u8,
    pub(crate) bias_gain: f32,
    pub(crate) bias_hold_s: f32,
    pub(crate) bias_gate_speed_m_s: f32,
    pub(crate) bias_gate_residual_m: f32,
}

/// `rfw_config` (vehicle.h), mirrored so that [`super::FirmwareConfig`] can set its fields.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct RfwConfig {
    pub(crate) controller: u32,
    pub(crate) thrust_comp: u32,
    pub(crate) thrust_ctrl_enabled: u8,
    pub(crate) position_timeout_ms: u32,
    pub(crate) position_cutoff_ms: u32,
    pub(crate) fallback_descent_m_s: f32,
    pub(crate) mahony_kp: f32,
    pub(crate) mahony_ki: f32,
    pub(crate) pid: [RfwPidGains; PID_COUNT],
    pub(crate) sgsf_k: [[f32; SGSF_COLS]; SGSF_INPUTS],
    pub(crate) computation: u32,
    pub(crate) computation_rate_hz: u16,
    pub(crate) loc: RfwLocParams,
    pub(crate) neighbour_timeout_ms: u32,
    pub(crate) address_id: u8,
}

impl RfwConfig {
    /// The C defaults (`rfw_config_default`).
    pub(crate) fn default_from_c() -> RfwConfig {
        let mut c = RfwConfig {
            controller: 0,
            thrust_comp: 0,
            thrust_ctrl_enabled: 0,
            position_timeout_ms: 0,
            position_cutoff_ms: 0,
            fallback_descent_m_s: 0.0,
            mahony_kp: 0.0,
            mahony_ki: 0.0,
            pid: [RfwPidGains::default(); PID_COUNT],
            sgsf_k: [[0.0; SGSF_COLS]; SGSF_INPUTS],
            computation: 0,
            computation_rate_hz: 0,
            loc: RfwLocParams::default(),
            neighbour_timeout_ms: 0,
            address_id: 0,
        };
        if layout(Layout::ConfigSize) == core::mem::size_of::<RfwConfig>() {
            // SAFETY: `c` is a live, writable RfwConfig whose size equals sizeof(rfw_config) (just
            // checked; the field layout is checked by the tests), and rfw_config_default only
            // writes the struct (memset then field stores; every C enum value it stores is a
            // valid u32).
            unsafe { rfw_config_default(&mut c) };
        }
        c
    }
}

/// `rfw_setpoint` (vehicle.h).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub(crate) struct RfwSetpoint {
    pub(crate) x: f32,
    pub(crate) y: f32,
    pub(crate) z: f32,
    pub(crate) yaw: f32,
    pub(crate) base_thrust: u16,
    pub(crate) flags: u8,
}

/// `rfw_mixer_in` (mixer.h).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub(crate) struct RfwMixerIn {
    pub(crate) u_t: f32,
    pub(crate) u_a: f32,
    pub(crate) u_e: f32,
    pub(crate) u_r: f32,
}

/// `rfw_loc_shared` (localization.h).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub(crate) struct RfwLocShared {
    pub(crate) x_hat: f32,
    pub(crate) y_hat: f32,
    pub(crate) z_hat: f32,
    pub(crate) alpha: f32,
    pub(crate) beta: f32,
    pub(crate) gamma: f32,
}

/// `rfw_vec3` (types.h).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub(crate) struct RfwVec3 {
    pub(crate) x: f32,
    pub(crate) y: f32,
    pub(crate) z: f32,
}

/// `rfw_euler` (sensing.h).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub(crate) struct RfwEuler {
    pub(crate) roll: f32,
    pub(crate) pitch: f32,
    pub(crate) yaw: f32,
}

/// `rfw_state` (vehicle.h): what the computation hooks read.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub(crate) struct RfwState {
    pub(crate) have_position: c_int,
    pub(crate) pos_m: RfwVec3,
    pub(crate) vel_m_s: RfwVec3,
    pub(crate) yaw_mocap: f32,
    pub(crate) attitude: RfwEuler,
    pub(crate) rate_rad_s: RfwVec3,
    pub(crate) mode: u32,
}

/// `rfw_log` (vehicle.h).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub(crate) struct RfwLog {
    pub(crate) mode: u32,
    pub(crate) controller: u32,
    pub(crate) setpoint: RfwSetpoint,
    pub(crate) roll_ref_deg: f32,
    pub(crate) pitch_ref_deg: f32,
    pub(crate) yaw_rate_ref_dps: f32,
    pub(crate) roll_rate_ref_dps: f32,
    pub(crate) pitch_rate_ref_dps: f32,
    pub(crate) z_thrust: f32,
    pub(crate) pid_out: [f32; PID_COUNT],
    pub(crate) pid_p: [f32; PID_COUNT],
    pub(crate) pid_i: [f32; PID_COUNT],
    pub(crate) pid_d: [f32; PID_COUNT],
    pub(crate) sgsf_u: [f32; SGSF_INPUTS],
    pub(crate) sgsf_xi: [f32; SGSF_COLS],
    pub(crate) u: RfwMixerIn,
    pub(crate) thrust_scale: f32,
    pub(crate) motors: [u16; 4],
    pub(crate) loc: RfwLocShared,
    pub(crate) loc_a: f32,
    pub(crate) loc_mu: f32,
    pub(crate) loc_range_m: f32,
    pub(crate) loc_bias_m: f32,
    pub(crate) loc_neighbours: u8,
}

/// `rfw_counters` (vehicle.h).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub(crate) struct RfwCounters {
    pub(crate) rejected: u32,
    pub(crate) nonfinite: u32,
    pub(crate) position_rx: u32,
    pub(crate) setpoint_rx: u32,
    pub(crate) neighbour_rx: u32,
    pub(crate) watchdog_fallbacks: u32,
    pub(crate) watchdog_cuts: u32,
    pub(crate) watchdog_landings: u32,
}

/// Opaque `rfw_vehicle`: only ever behind a pointer into [`VehicleBuf`].
#[repr(C)]
pub(crate) struct RfwVehicle {
    _private: [u8; 0],
}

extern "C" {
    fn rfw_vehicle_size() -> usize;
    fn rfw_config_size() -> usize;
    fn rfw_config_default(cfg: *mut RfwConfig);
    fn rfw_init(v: *mut RfwVehicle, cfg: *const RfwConfig) -> c_int;
    #[allow(clippy::too_many_arguments)]
    fn rfw_handle_packet(
        v: *mut RfwVehicle,
        now_us: u64,
        port: u8,
        channel: u8,
        payload: *const u8,
        len: usize,
        reply_buf: *mut u8,
        reply_len: *mut usize,
    ) -> c_int;
    fn rfw_step_500hz(
        v: *mut RfwVehicle,
        now_us: u64,
        imu: *const RfwImuSample,
        out: *mut RfwMotorOut,
    );
    fn rfw_computation_step(
        v: *mut RfwVehicle,
        now_us: u64,
        out_packet: *mut u8,
        out_len: *mut usize,
    ) -> c_int;
    fn rfw_computation_period_us(v: *const RfwVehicle) -> u32;
    fn rfw_set_range(v: *mut RfwVehicle, now_us: u64, range_m: f32);
    fn rfw_get_state(v: *const RfwVehicle, s: *mut RfwState);
    fn rfw_get_setpoint(v: *const RfwVehicle, sp: *mut RfwSetpoint);
    fn rfw_get_log(v: *const RfwVehicle, log: *mut RfwLog);
    fn rfw_get_log_telemetry(v: *const RfwVehicle, log: *mut RfwLog);
    fn rfw_sim_layout(what: u32) -> usize;
    fn rfw_sim_thrust_ctrl_enabled(v: *const RfwVehicle) -> u8;
    fn rfw_sim_computation_steps(v: *const RfwVehicle) -> u32;
    fn rfw_sim_counters(v: *const RfwVehicle, out: *mut RfwCounters);
}

/// What [`layout`] can ask the C compiler (the `case`s of `csrc/rfw_layout.c`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u32)]
#[cfg_attr(not(test), allow(dead_code))] // only ConfigSize is needed outside the layout test
pub(crate) enum Layout {
    ConfigSize = 0,
    ImuSize = 1,
    MotorOutSize = 2,
    LogSize = 3,
    StateSize = 4,
    ConfigPid = 5,
    ConfigSgsf = 6,
    ConfigLoc = 7,
    ConfigAddressId = 8,
    LogMotors = 9,
    LogLocNeighbours = 10,
    StateMode = 11,
    SetpointSize = 12,
    LogU = 13,
    VehicleAlign = 14,
    CountersSize = 15,
}

/// `sizeof`/`offsetof` as the C compiler laid the structs out.
pub(crate) fn layout(what: Layout) -> usize {
    // SAFETY: a pure function of its argument; reads and writes no memory.
    unsafe { rfw_sim_layout(what as u32) }
}

/// Nonzero, 8-byte-aligned storage for one `rfw_vehicle` (it holds `uint64_t`s; no member of
/// the core needs more than 8-byte alignment, which [`Layout::VehicleAlign`] checks).
#[derive(Clone)]
pub(crate) struct VehicleBuf {
    words: Box<[u64]>,
}

impl core::fmt::Debug for VehicleBuf {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(f, "rfw_vehicle({} bytes)", self.words.len() * 8)
    }
}

/// `rfw_init` refused the configuration (an out-of-range value).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct InitRejected(pub(crate) c_int);

impl VehicleBuf {
    /// `rfw_vehicle_size()` and `rfw_config_size()` as the core reports them.
    pub(crate) fn c_sizes() -> (usize, usize) {
        // SAFETY: both functions return a sizeof and touch no memory.
        unsafe { (rfw_vehicle_size(), rfw_config_size()) }
    }

    /// Allocates and initialises a vehicle. The caller has checked that `RfwConfig`'s size
    /// matches the C one (see [`super::Firmware::new`]).
    pub(crate) fn init(cfg: &RfwConfig) -> Result<VehicleBuf, InitRejected> {
        let (size, _) = Self::c_sizes();
        let mut buf = VehicleBuf {
            words: vec![0u64; size.div_ceil(8).max(1)].into_boxed_slice(),
        };
        // SAFETY: the buffer holds at least rfw_vehicle_size() bytes, is 8-byte aligned and
        // exclusively borrowed; cfg points to a live RfwConfig with the C layout. rfw_init
        // writes only *v and reads only *cfg.
        let st = unsafe { rfw_init(buf.ptr_mut(), cfg) };
        if st == 0 {
            Ok(buf)
        } else {
            Err(InitRejected(st))
        }
    }

    fn ptr_mut(&mut self) -> *mut RfwVehicle {
        self.words.as_mut_ptr().cast()
    }

    fn ptr(&self) -> *const RfwVehicle {
        self.words.as_ptr().cast()
    }

    /// `rfw_handle_packet`; returns the status and writes the reply length (≤ 30) to `reply_len`.
    pub(crate) fn handle_packet(
        &mut self,
        now_us: u64,
        port: u8,
        channel: u8,
        payload: &[u8],
        reply: &mut [u8; MAX_PAYLOAD],
    ) -> (c_int, usize) {
        let mut reply_len = 0usize;
        // SAFETY: the vehicle was initialised by rfw_init and is exclusively borrowed; payload
        // is valid for payload.len() bytes (the core rejects > 30 with E2BIG before reading);
        // reply holds RFW_MAX_PAYLOAD bytes as the header requires; reply_len is a live usize.
        let st = unsafe {
            rfw_handle_packet(
                self.ptr_mut(),
                now_us,
                port,
                channel,
                payload.as_ptr(),
                payload.len(),
                reply.as_mut_ptr(),
                &mut reply_len,
            )
        };
        (st, reply_len.min(MAX_PAYLOAD))
    }

    pub(crate) fn step_500hz(&mut self, now_us: u64, imu: &RfwImuSample) -> RfwMotorOut {
        let mut out = RfwMotorOut::default();
        // SAFETY: initialised, exclusively borrowed vehicle; imu and out are live structs with
        // the C layout; the core reads *imu and writes *out only.
        unsafe { rfw_step_500hz(self.ptr_mut(), now_us, imu, &mut out) };
        out
    }

    /// `rfw_computation_step`: `Some((channel, len))` when a packet of `len` bytes for port 11
    /// `channel` (1 or 3) was written to `out`.
    pub(crate) fn computation_step(
        &mut self,
        now_us: u64,
        out: &mut [u8; MAX_PAYLOAD],
    ) -> Option<(u8, usize)> {
        let mut len = 0usize;
        // SAFETY: initialised, exclusively borrowed vehicle; out holds RFW_MAX_PAYLOAD bytes
        // as the header requires; len is a live usize.
        let sent =
            unsafe { rfw_computation_step(self.ptr_mut(), now_us, out.as_mut_ptr(), &mut len) };
        let channel = u8::try_from(sent).ok().filter(|c| matches!(c, 1 | 3))?;
        Some((channel, len.min(MAX_PAYLOAD)))
    }

    pub(crate) fn computation_period_us(&self) -> u32 {
        // SAFETY: initialised vehicle, only read.
        unsafe { rfw_computation_period_us(self.ptr()) }
    }

    pub(crate) fn set_range(&mut self, now_us: u64, range_m: f32) {
        // SAFETY: initialised, exclusively borrowed vehicle; the core validates the value.
        unsafe { rfw_set_range(self.ptr_mut(), now_us, range_m) }
    }

    pub(crate) fn state(&self) -> RfwState {
        let mut s = RfwState::default();
        // SAFETY: initialised vehicle, only read; s is a live RfwState with the C layout.
        unsafe { rfw_get_state(self.ptr(), &mut s) };
        s
    }

    pub(crate) fn setpoint(&self) -> RfwSetpoint {
        let mut s = RfwSetpoint::default();
        // SAFETY: initialised vehicle, only read; s is a live RfwSetpoint with the C layout.
        unsafe { rfw_get_setpoint(self.ptr(), &mut s) };
        s
    }

    /// `v->thrust_ctrl_enabled` (not in `rfw_log`; read by the sim-only accessor in csrc/).
    pub(crate) fn thrust_ctrl_enabled(&self) -> bool {
        // SAFETY: initialised vehicle, only read.
        unsafe { rfw_sim_thrust_ctrl_enabled(self.ptr()) != 0 }
    }

    /// `v->comp_steps`.
    pub(crate) fn computation_steps(&self) -> u32 {
        // SAFETY: initialised vehicle, only read.
        unsafe { rfw_sim_computation_steps(self.ptr()) }
    }

    /// `v->count`.
    pub(crate) fn counters(&self) -> RfwCounters {
        let mut c = RfwCounters::default();
        // SAFETY: initialised vehicle, only read; c is a live RfwCounters with the C layout
        // (size checked by the layout test).
        unsafe { rfw_sim_counters(self.ptr(), &mut c) };
        c
    }

    /// [`VehicleBuf::log`] without the PID terms, the SGSF vectors and the localization's `a`
    /// and `mu` (left zero), for the telemetry read on every tick (the core's
    /// `rfw_get_log_telemetry`, which `rfw_get_log` builds on).
    pub(crate) fn telemetry_log(&self) -> RfwLog {
        let mut l = RfwLog::default();
        // SAFETY: initialised vehicle, only read; l is a live RfwLog with the C layout (size
        // checked by the layout test); the fields the C side leaves alone stay as set here.
        unsafe { rfw_get_log_telemetry(self.ptr(), &mut l) };
        l
    }

    pub(crate) fn log(&self) -> RfwLog {
        let mut l = RfwLog::default();
        // SAFETY: initialised vehicle, only read; l is a live RfwLog with the C layout (the
        // core memsets it first, so padding is written too).
        unsafe { rfw_get_log(self.ptr(), &mut l) };
        l
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use core::mem::{offset_of, size_of};

    #[test]
    fn mirrored_layouts_match_the_c_compiler() {
        assert_eq!(layout(Layout::ConfigSize), size_of::<RfwConfig>());
        assert_eq!(VehicleBuf::c_sizes().1, size_of::<RfwConfig>());
        assert_eq!(layout(Layout::ImuSize), size_of::<RfwImuSample>());
        assert_eq!(layout(Layout::MotorOutSize), size_of::<RfwMotorOut>());
        assert_eq!(layout(Layout::LogSize), size_of::<RfwLog>());
        assert_eq!(layout(Layout::StateSize), size_of::<RfwState>());
        assert_eq!(layout(Layout::SetpointSize), size_of::<RfwSetpoint>());
        assert_eq!(layout(Layout::ConfigPid), offset_of!(RfwConfig, pid));
        assert_eq!(layout(Layout::ConfigSgsf), offset_of!(RfwConfig, sgsf_k));
        assert_eq!(layout(Layout::ConfigLoc), offset_of!(RfwConfig, loc));
        assert_eq!(
            layout(Layout::ConfigAddressId),
            offset_of!(RfwConfig, address_id)
        );
        assert_eq!(layout(Layout::LogMotors), offset_of!(RfwLog, motors));
        assert_eq!(layout(Layout::LogU), offset_of!(RfwLog, u));
        assert_eq!(
            layout(Layout::LogLocNeighbours),
            offset_of!(RfwLog, loc_neighbours)
        );
        assert_eq!(layout(Layout::StateMode), offset_of!(RfwState, mode));
        assert!(layout(Layout::VehicleAlign) <= 8);
        assert_eq!(layout(Layout::CountersSize), size_of::<RfwCounters>());
    }

    #[test]
    fn c_defaults_arrive_through_the_mirror() {
        let c = RfwConfig::default_from_c();
        assert_eq!(c.controller, 1); // PID
        assert_eq!(c.thrust_comp, 1); // eq 5.2
        assert_eq!(c.position_timeout_ms, 300);
        assert_eq!(c.position_cutoff_ms, 10_000);
        assert_eq!(c.address_id, 0xE7);
        assert_eq!(c.pid[2].kp, -10000.0); // table 7.1, z
        assert_eq!(c.sgsf_k[3][11], 40000.0); // K_s(u_R, ψ)
        assert_eq!(c.computation_rate_hz, 100);
    }
}
