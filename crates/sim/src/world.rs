//! [`World`]: a sans-IO, fixed-step stepper over N vehicles.
//!
//! Inputs are each vehicle's four motor commands ([`World::set_motor_commands`]) or, once one is
//! attached, a [`FlightController`] that turns IMU samples into motor commands. Outputs are
//! polled: [`World::poll_imu`], [`World::poll_mocap`] (after latency), [`World::poll_uwb`], and
//! ground truth through [`World::truth`].
//!
//! Order within [`World::step`], per vehicle: physics over `dt` (commands and battery voltage
//! held) → invariants → sensors due at the new time → the controller, if any, on a new IMU
//! sample, whose commands apply from the next step (one step of actuation delay, as on the real
//! vehicle where the motors are written after the stabilizer runs) → the controller's UWB range,
//! if one is new → the controller's [`FlightController::tick`] → the driver's own per-vehicle
//! work, if it steps with [`World::step_each`].
//!
//! # Threads
//! With [`WorldConfig::threads`] > 1 the world owns `threads − 1` helper threads (a
//! `rayon_core` pool, whose scoped jobs may borrow the vehicles) and splits each step's vehicles
//! into contiguous chunks (about four per thread, at least [`MIN_CHUNK_VEHICLES`] each; one
//! thread per [`MIN_VEHICLES_PER_THREAD`] vehicles at most). The caller's
//! thread and the helpers each take the next free chunk until none is left, so a helper that
//! the OS runs late costs the step at most one chunk. Vehicles are independent within a step
//! (UWB ranges to a fixed node, mocap frames are per vehicle), so neither the thread count nor
//! which thread steps a chunk changes a bit of the result; anything that reads several
//! vehicles belongs between steps. A call allocates nothing but one small job per helper.
//!
//! A call still waits for every helper it handed a job to, even one the OS has not run yet
//! (up to a scheduler time slice on a loaded machine, longer than a small world's whole
//! call). So when no helper took a single chunk of a call (the caller stepped every vehicle
//! itself and then waited), the following calls run on the caller's thread alone: one call
//! after the first such call, then two, four, … up to [`MAX_CALLS_ALONE`] while they keep
//! coming; the first call whose helpers take a chunk ends it. What the helpers did decides
//! only which thread steps a vehicle, never what its step computes.
//!
//! The threads meet once per call. [`World::step_each_n`] takes up to
//! [`MAX_STEPS_PER_CALL`] steps in one call, each chunk stepping each of its vehicles through
//! all of them before the next vehicle, for a driver that knows nothing crosses between
//! vehicles in between ([`FlightController::quiet_until`]): the same result as one step per
//! call, with one meeting instead of several and a vehicle's state kept in cache.
//!
//! # Where the firmware plugs in
//! The firmware core (C, called at 500 Hz with an IMU sample, returning four motor commands) is
//! wrapped by whoever builds the firmware-in-the-loop as an implementation of
//! [`FlightController`] and attached per vehicle with [`World::attach_controller`]; that is
//! [`crate::firmware::FirmwareController`]. Position data reaches the firmware over CRTP, which
//! the world does not model: a ground station (e.g. [`crate::firmware::Scenario`]) polls
//! [`World::poll_mocap`], encodes frames as radiod would, and delivers them with
//! [`World::handle_packet`].

use crate::battery::{Battery, BatteryConfig};
use crate::hash::Fnv;
use crate::math::{Vec3, Vec3Ext};
use crate::params::{InvalidProfile, Profile, THESIS_240MAH};
use crate::rigid_body::{RigidBodyState, State12};
use crate::rng::{Rng, Stream};
use crate::sensors::{
    ImuConfig, ImuModel, ImuSample, MocapConfig, MocapFrame, MocapModel, UwbConfig, UwbModel,
    UwbRange, MOCAP_PIPELINE,
};
use crate::time::SimTime;
use crate::vehicle::{Vehicle, Violation};
use core::fmt;
use std::sync::Mutex;
use thiserror::Error;

/// Shortest step accepted (ns): 20 kHz.
pub const DT_MIN_NS: u64 = 50_000;
/// Longest step accepted (ns): 1 kHz, the slowest rate at which RK4 resolves the motor lag and
/// the firmware's 500 Hz loop.
pub const DT_MAX_NS: u64 = 1_000_000;
/// Most vehicles in one world (a bound, so that a config cannot ask for unbounded memory):
/// `cfsim --count 1000` holds 30 MB resident and `radiod --sim 1000` 132 MB, so the bound is
/// about 120 MB of cfsim or 540 MB of radiod (`docs/BENCHMARKS.md`, "sim at swarm scale").
pub const MAX_VEHICLES: usize = 4096;
/// Most threads one world steps its vehicles on.
pub const MAX_THREADS: usize = 64;
/// Fewest vehicles a thread is given: below it the hand-over to another thread (a few
/// microseconds on a quiet machine) costs more than the vehicles' steps, so a small world
/// stays on fewer threads. 16, so that 50 vehicles use two threads (120–122× real time
/// against 66× on one in a trial on the quiet 2-vCPU machine); on a loaded one, where a
/// helper the OS has not run yet holds up every call that handed it a job, the world stops
/// handing over for a while instead ([`MAX_CALLS_ALONE`]; docs/BENCHMARKS.md, "sim at swarm
/// scale").
pub const MIN_VEHICLES_PER_THREAD: usize = 16;
/// Most calls in a row a multi-threaded world steps on the caller's thread alone after calls
/// in which no helper took a chunk (module docs, "Threads"). The calls alone double from one
/// with each such call in a row, up to this; one call in which a helper takes a chunk ends
/// them. A bound on how long a world that has given up on its helpers takes to use them again
/// once the machine is quiet: 256 calls of ten steps of 50 vehicles, at the 40–66× real time
/// one thread measured, are 40–65 ms of wall time.
pub const MAX_CALLS_ALONE: u32 = 256;
/// Fewest vehicles in a chunk handed to a thread (a step's unit of work; module docs).
pub const MIN_CHUNK_VEHICLES: usize = 8;
/// Most steps one [`World::step_each_n`] call takes: a bound on what a driver collects per
/// vehicle over one call (a [`crate::crazyflie::Fleet`]'s mocap frames, for instance).
pub const MAX_STEPS_PER_CALL: u32 = 32;

/// The seam for the on-board control loop (the firmware core, later). Implementations must be
/// deterministic: no clock, no randomness of their own, no IO.
pub trait FlightController: Send {
    /// Called once per IMU sample (500 Hz by default), like the firmware's stabilizer task, with
    /// the battery's terminal voltage (what `pmGetBatteryVoltage()` reads). Returns the motor
    /// commands to hold until the next call, in eq 5.3's order `[m1, m2, m3, m4]`: front-right,
    /// rear-right, rear-left, front-left (clockwise seen from above; m1 and m3 spin
    /// counter-clockwise).
    fn handle_imu(&mut self, now: SimTime, imu: &ImuSample, battery_voltage_v: f32) -> [u16; 4];

    /// A CRTP packet from the ground (external position, setpoints, parameters, computation
    /// traffic), as the radio delivered it. The default drops it.
    fn handle_packet(&mut self, now: SimTime, packet: &crtp::RawPacket) {
        let _ = (now, packet);
    }

    /// The next CRTP packet the firmware has for the ground (log data, console, replies), if
    /// any; the radio emulation decides when it is carried. The default has none.
    fn poll_packet(&mut self, now: SimTime) -> Option<crtp::RawPacket> {
        let _ = now;
        None
    }

    /// Called at the end of every world step, after any IMU sample and UWB range of that step,
    /// for work on the firmware's own schedule (the computation task of thesis 4.2.3 runs at
    /// 1–1000 Hz, independent of the 500 Hz stabilizer). The default does nothing.
    fn tick(&mut self, now: SimTime) {
        let _ = now;
    }

    /// A new UWB range from this vehicle's ranging node (what the firmware's localization reads
    /// through `rfw_set_range`). It also stays available to [`World::poll_uwb`]. The default
    /// ignores it.
    fn handle_uwb(&mut self, now: SimTime, range: &UwbRange) {
        let _ = (now, range);
    }

    /// The earliest time at which this controller may queue a packet for the ground by itself
    /// (from [`FlightController::tick`] or [`FlightController::handle_imu`]), if no packet
    /// reaches it before then: a driver that passes packets between vehicles at step
    /// boundaries may step the world up to that time in one [`World::step_each_n`] call. The
    /// default, [`SimTime::ZERO`], promises nothing (the driver looks after every step).
    fn quiet_until(&self) -> SimTime {
        SimTime::ZERO
    }

    /// The controller as [`Any`](core::any::Any), so that [`World::controller_as`] can hand a
    /// test or scenario its concrete type (its logs, counters). The default opts out.
    fn as_any_mut(&mut self) -> Option<&mut dyn core::any::Any> {
        None
    }
}

struct ControllerSlot(Option<Box<dyn FlightController>>);

impl fmt::Debug for ControllerSlot {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(if self.0.is_some() {
            "Controller"
        } else {
            "Manual"
        })
    }
}

/// Everything a world is made from.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct WorldConfig {
    pub profile: Profile,
    pub vehicle_count: usize,
    /// Fixed step (ns), in [`DT_MIN_NS`, `DT_MAX_NS`]. Default 1 ms; 0.5 ms also works well.
    pub dt_ns: u64,
    /// The only source of randomness.
    pub seed: u64,
    /// Vehicles start on the floor on a square-ish grid with this spacing (m). Default 0.5.
    pub grid_spacing_m: f64,
    pub battery: BatteryConfig,
    pub imu: ImuConfig,
    /// `None` turns motion capture off. Default on.
    pub mocap: Option<MocapConfig>,
    /// `None` (the default) turns UWB ranging off.
    pub uwb: Option<UwbConfig>,
    /// Threads that step the vehicles, in 1..=[`MAX_THREADS`] (default 1: the caller's thread
    /// only). Never changes a result: see [`World::step_each`].
    pub threads: usize,
}

impl Default for WorldConfig {
    fn default() -> Self {
        Self {
            profile: THESIS_240MAH,
            vehicle_count: 1,
            dt_ns: 1_000_000,
            seed: 0,
            grid_spacing_m: 0.5,
            battery: BatteryConfig::default(),
            imu: ImuConfig::default(),
            mocap: Some(MocapConfig::default()),
            uwb: None,
            threads: 1,
        }
    }
}

/// A configuration that cannot make a world.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum ConfigError {
    #[error(transparent)]
    Profile(#[from] InvalidProfile),
    #[error("step size {dt_ns} ns is outside [{DT_MIN_NS}, {DT_MAX_NS}] ns")]
    StepSize { dt_ns: u64 },
    #[error("vehicle count {count} is outside 1..={MAX_VEHICLES}")]
    VehicleCount { count: usize },
    #[error("{sensor} rate {rate_hz} Hz must be finite, > 0 and at most the step rate ({step_rate_hz} Hz)")]
    SensorRate {
        sensor: &'static str,
        rate_hz: f64,
        step_rate_hz: f64,
    },
    #[error("mocap latency {latency_ns} ns at {rate_hz} Hz needs more than {MOCAP_PIPELINE} frames in flight")]
    MocapLatency { latency_ns: u64, rate_hz: f64 },
    #[error("thread count {threads} is outside 1..={MAX_THREADS}")]
    Threads { threads: usize },
    #[error("cannot start the world's {threads} threads: {reason}")]
    ThreadPool { threads: usize, reason: String },
    #[error("{field} = {value} is out of range ({expected})")]
    Invalid {
        field: &'static str,
        value: f64,
        expected: &'static str,
    },
}

/// A call the world cannot honour, or a simulation that has gone wrong.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum WorldError {
    #[error("no vehicle {index} (the world has {count})")]
    NoSuchVehicle { index: usize, count: usize },
    #[error("vehicle {index} failed its invariants at {time}: {violation}")]
    Diverged {
        index: usize,
        time: SimTime,
        violation: Violation,
    },
    #[error("rejected vehicle state: {reason}")]
    InvalidState { reason: &'static str },
    #[error("vehicle {index} has no flight controller attached")]
    NoController { index: usize },
    #[error("{got} per-vehicle items for {count} vehicles")]
    PerVehicleCount { got: usize, count: usize },
    #[error("{steps} steps in one call is outside 1..={MAX_STEPS_PER_CALL}")]
    StepCount { steps: u32 },
}

/// Counters of sensor data that was lost, per vehicle.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct SensorCounters {
    /// IMU samples replaced by a newer one before being polled (latest wins).
    pub imu_overwritten: u64,
    /// UWB ranges replaced by a newer one before being polled (latest wins).
    pub uwb_overwritten: u64,
    /// Mocap frames lost to simulated occlusion.
    pub mocap_dropouts: u64,
    /// Mocap frames dropped because nobody polled and the pipeline was full (oldest first).
    pub mocap_overflows: u64,
}

#[derive(Clone, Copy, Debug, Default)]
struct Outbox {
    imu: Option<ImuSample>,
    uwb: Option<UwbRange>,
    imu_overwritten: u64,
    uwb_overwritten: u64,
}

/// Ground truth of one vehicle.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Truth {
    pub body: RigidBodyState,
    /// The thesis's 12-state vector (eq 3.4), Euler angles in its convention.
    pub state12: State12,
    pub velocity_ned_m_s: Vec3,
    pub rotor_speed_rad_s: [f64; 4],
    pub motor_commands: [u16; 4],
    /// Terminal voltage under the present load (V).
    pub battery_voltage_v: f64,
    /// Open-circuit voltage at the present state of charge (V).
    pub battery_open_circuit_v: f64,
    pub battery_soc: f64,
    pub battery_current_a: f64,
    pub grounded: bool,
    /// What a perfect accelerometer would read, body axes (m/s²).
    pub specific_force_body_m_s2: Vec3,
    pub gyro_bias_body_rad_s: Vec3,
    pub accel_bias_body_m_s2: Vec3,
}

/// The simulated fleet. See the module docs for the step order and the firmware seam.
#[derive(Debug)]
pub struct World {
    time: SimTime,
    dt_ns: u64,
    dt_s: f64,
    seed: u64,
    vehicles: Vec<Vehicle>,
    outboxes: Vec<Outbox>,
    controllers: Vec<ControllerSlot>,
    uwb_target: Option<Vec3>,
    threads: usize,
    /// The `threads - 1` helpers (the caller's thread is the last one); `None` for one thread.
    pool: Option<Pool>,
    /// One slot per chunk, reused every step: the chunk's first error.
    chunk_errors: Vec<Option<ChunkError>>,
    hand_over: HandOver,
}

/// Whether the next call hands chunks to the helpers (module docs, "Threads"). Which thread
/// steps a vehicle never changes its result, so this record is no part of the state (nor of
/// [`World::state_hash`]).
#[derive(Clone, Copy, Debug)]
struct HandOver {
    /// Calls still to run on the caller's thread alone.
    alone_left: u32,
    /// Calls alone after the next call in which no helper takes a chunk (0: none yet).
    back_off: u32,
    /// Off: every call hands over (for tests that must exercise the split).
    enabled: bool,
    /// Calls run alone so far, for a bench to report.
    calls_alone: u64,
}

impl HandOver {
    const fn new() -> Self {
        Self {
            alone_left: 0,
            back_off: 0,
            enabled: true,
            calls_alone: 0,
        }
    }

    /// Whether this call is to run on the caller's thread alone (and counts it if so).
    fn alone(&mut self) -> bool {
        if self.alone_left == 0 {
            return false;
        }
        self.alone_left -= 1;
        self.calls_alone += 1;
        true
    }

    /// After a call handed to the helpers: whether any of them took a chunk.
    fn record(&mut self, helpers_took_a_chunk: bool) {
        if helpers_took_a_chunk || !self.enabled {
            self.back_off = 0;
        } else {
            self.back_off = (self.back_off * 2).clamp(1, MAX_CALLS_ALONE);
            self.alone_left = self.back_off;
        }
    }
}

/// The world's helper threads, started once with it and ended when it is dropped.
struct Pool(rayon_core::ThreadPool);

impl fmt::Debug for Pool {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "Pool({} helpers)", self.0.current_num_threads())
    }
}

/// One vehicle during [`World::step_each`], after its physics, sensors and controller have
/// run for the step: what the world's `poll_*`/`truth`/`set_*` calls give for this vehicle,
/// usable from the thread that stepped it.
#[derive(Debug)]
pub struct VehicleStep<'a> {
    index: usize,
    now: SimTime,
    vehicle: &'a mut Vehicle,
    outbox: &'a mut Outbox,
    controller: &'a mut ControllerSlot,
}

impl VehicleStep<'_> {
    pub fn index(&self) -> usize {
        self.index
    }

    /// The world's time after this step.
    pub fn now(&self) -> SimTime {
        self.now
    }

    /// As [`World::poll_imu`].
    pub fn poll_imu(&mut self) -> Option<ImuSample> {
        self.outbox.imu.take()
    }

    /// As [`World::poll_mocap`].
    pub fn poll_mocap(&mut self) -> Option<MocapFrame> {
        let now = self.now;
        self.vehicle.mocap.as_mut().and_then(|m| m.poll(now))
    }

    /// As [`World::poll_uwb`].
    pub fn poll_uwb(&mut self) -> Option<UwbRange> {
        self.outbox.uwb.take()
    }

    /// As [`World::truth`].
    pub fn truth(&self) -> Truth {
        truth_of(self.vehicle)
    }

    /// The true position (NED, m): [`Truth`]'s, without its Euler angles' trigonometry.
    pub fn position_ned_m(&self) -> Vec3 {
        self.vehicle.body.position_ned_m
    }

    /// The battery's terminal voltage under the present load (V), as in [`Truth`].
    pub fn battery_voltage_v(&self) -> f64 {
        self.vehicle.battery.terminal_voltage_v()
    }

    /// As [`World::set_motor_commands`].
    pub fn set_motor_commands(&mut self, commands: [u16; 4]) {
        self.vehicle.commands = commands;
    }

    /// As [`World::handle_packet`].
    pub fn handle_packet(&mut self, packet: &crtp::RawPacket) -> Result<(), WorldError> {
        let (now, index) = (self.now, self.index);
        self.controller
            .0
            .as_deref_mut()
            .ok_or(WorldError::NoController { index })?
            .handle_packet(now, packet);
        Ok(())
    }

    /// As [`World::poll_packet`].
    pub fn poll_packet(&mut self) -> Result<Option<crtp::RawPacket>, WorldError> {
        let (now, index) = (self.now, self.index);
        Ok(self
            .controller
            .0
            .as_deref_mut()
            .ok_or(WorldError::NoController { index })?
            .poll_packet(now))
    }
}

fn truth_of(v: &Vehicle) -> Truth {
    let (gyro_bias, accel_bias) = v.imu.biases_body();
    Truth {
        body: v.body,
        state12: v.body.to_state12(),
        velocity_ned_m_s: v.body.velocity_ned_m_s(),
        rotor_speed_rad_s: v.omega,
        motor_commands: v.commands,
        battery_voltage_v: v.battery.terminal_voltage_v(),
        battery_open_circuit_v: v.battery.open_circuit_voltage_v(),
        battery_soc: v.battery.state_of_charge(),
        battery_current_a: v.battery.load_current_a(),
        grounded: v.contact == crate::ground::Contact::Grounded,
        specific_force_body_m_s2: v.specific_force_body,
        gyro_bias_body_rad_s: gyro_bias,
        accel_bias_body_m_s2: accel_bias,
    }
}

fn threads_for(vehicles: usize, threads: usize) -> usize {
    (vehicles / MIN_VEHICLES_PER_THREAD).clamp(1, threads)
}

/// Vehicles per chunk on `threads` (> 1) threads: about four chunks per thread, so that the
/// threads balance, and never under [`MIN_CHUNK_VEHICLES`].
fn chunk_size(vehicles: usize, threads: usize) -> usize {
    vehicles.div_ceil(4 * threads).max(MIN_CHUNK_VEHICLES)
}

/// One vehicle's step (module docs' order); its violation, if any.
fn step_vehicle(
    v: &mut Vehicle,
    out: &mut Outbox,
    ctrl: &mut ControllerSlot,
    now: SimTime,
    dt_s: f64,
) -> Result<(), Violation> {
    v.step_physics(dt_s);
    let checked = v.check_invariants();
    let samples = v.step_sensors(now);
    if let Some(imu) = samples.imu {
        if out.imu.replace(imu).is_some() {
            out.imu_overwritten += 1;
        }
        if let Some(c) = ctrl.0.as_mut() {
            v.commands = c.handle_imu(now, &imu, v.battery.terminal_voltage_v() as f32);
        }
    }
    if let Some(r) = samples.uwb {
        if let Some(c) = ctrl.0.as_mut() {
            c.handle_uwb(now, &r);
        }
        if out.uwb.replace(r).is_some() {
            out.uwb_overwritten += 1;
        }
    }
    if let Some(c) = ctrl.0.as_mut() {
        c.tick(now);
    }
    checked
}

/// The first error of a chunk over one call: the step (1-based within the call) and the
/// vehicle it was found at, so that chunks combine into the call's first error in (step,
/// vehicle) order.
#[derive(Clone, Debug)]
struct ChunkError {
    step: u32,
    index: usize,
    error: WorldError,
}

impl ChunkError {
    /// Keeps the earlier of `self` and (`step`, `index`, `error`) in (step, vehicle) order.
    fn keep_first(slot: &mut Option<ChunkError>, step: u32, index: usize, error: WorldError) {
        let earlier = match slot {
            Some(c) => (step, index) < (c.step, c.index),
            None => true,
        };
        if earlier {
            *slot = Some(ChunkError { step, index, error });
        }
    }
}

/// Steps one contiguous chunk of vehicles (`base` is its first index) `steps` times from
/// `start`, each step of a vehicle followed by `after`; vehicle by vehicle, all of one
/// vehicle's steps before the next vehicle's (its state stays in cache). The chunk's first
/// error in (step, vehicle) order.
#[allow(clippy::too_many_arguments)]
fn step_chunk<T, F>(
    base: usize,
    start: SimTime,
    steps: u32,
    dt_ns: u64,
    dt_s: f64,
    vehicles: &mut [Vehicle],
    outboxes: &mut [Outbox],
    controllers: &mut [ControllerSlot],
    extra: &mut [T],
    after: &F,
) -> Option<ChunkError>
where
    F: Fn(&mut VehicleStep<'_>, &mut T) -> Result<(), WorldError>,
{
    let mut first = None;
    let parts = vehicles
        .iter_mut()
        .zip(outboxes.iter_mut())
        .zip(controllers.iter_mut())
        .zip(extra.iter_mut())
        .enumerate();
    for (k, (((vehicle, outbox), controller), x)) in parts {
        let index = base + k;
        let mut now = start;
        for step in 1..=steps {
            now = now.saturating_add_nanos(dt_ns);
            if let Err(violation) = step_vehicle(vehicle, outbox, controller, now, dt_s) {
                let error = WorldError::Diverged {
                    index,
                    time: now,
                    violation,
                };
                ChunkError::keep_first(&mut first, step, index, error);
            }
            let mut view = VehicleStep {
                index,
                now,
                vehicle,
                outbox,
                controller,
            };
            if let Err(e) = after(&mut view, x) {
                ChunkError::keep_first(&mut first, step, index, e);
            }
        }
    }
    first
}

fn period_ns(sensor: &'static str, rate_hz: f64, dt_ns: u64) -> Result<u64, ConfigError> {
    let step_rate_hz = 1e9 / dt_ns as f64;
    if !(rate_hz.is_finite() && rate_hz > 0.0 && rate_hz <= step_rate_hz * (1.0 + 1e-9)) {
        return Err(ConfigError::SensorRate {
            sensor,
            rate_hz,
            step_rate_hz,
        });
    }
    Ok(((1e9 / rate_hz).round() as u64).max(dt_ns))
}

fn check(
    field: &'static str,
    value: f64,
    ok: bool,
    expected: &'static str,
) -> Result<(), ConfigError> {
    if ok && value.is_finite() {
        Ok(())
    } else {
        Err(ConfigError::Invalid {
            field,
            value,
            expected,
        })
    }
}

impl World {
    pub fn new(config: WorldConfig) -> Result<World, ConfigError> {
        config.profile.validate()?;
        if !(DT_MIN_NS..=DT_MAX_NS).contains(&config.dt_ns) {
            return Err(ConfigError::StepSize {
                dt_ns: config.dt_ns,
            });
        }
        let n = config.vehicle_count;
        if n == 0 || n > MAX_VEHICLES {
            return Err(ConfigError::VehicleCount { count: n });
        }
        let g = config.grid_spacing_m;
        check("grid_spacing_m", g, g >= 0.0, "finite and >= 0")?;
        let b = config.battery;
        check(
            "battery.initial_soc",
            b.initial_soc,
            (0.0..=1.0).contains(&b.initial_soc),
            "in [0, 1]",
        )?;
        check(
            "battery.discharge_speedup",
            b.discharge_speedup,
            b.discharge_speedup >= 0.0,
            "finite and >= 0",
        )?;
        let imu_period = period_ns("imu", config.imu.rate_hz, config.dt_ns)?;
        for (field, v) in [
            (
                "imu.gyro_noise_density",
                config.imu.gyro_noise_density_rad_s_per_sqrt_hz,
            ),
            (
                "imu.gyro_bias_initial_std",
                config.imu.gyro_bias_initial_std_rad_s,
            ),
            (
                "imu.gyro_bias_walk",
                config.imu.gyro_bias_walk_rad_s_per_sqrt_s,
            ),
            (
                "imu.accel_noise_density",
                config.imu.accel_noise_density_m_s2_per_sqrt_hz,
            ),
            (
                "imu.accel_bias_initial_std",
                config.imu.accel_bias_initial_std_m_s2,
            ),
            (
                "imu.accel_bias_walk",
                config.imu.accel_bias_walk_m_s2_per_sqrt_s,
            ),
            ("imu.gyro_range", config.imu.gyro_range_rad_s),
            ("imu.accel_range", config.imu.accel_range_m_s2),
        ] {
            check(field, v, v >= 0.0, "finite and >= 0")?;
        }
        let mocap_period = match &config.mocap {
            Some(m) => {
                let p = period_ns("mocap", m.rate_hz, config.dt_ns)?;
                check(
                    "mocap.position_noise_std_m",
                    m.position_noise_std_m,
                    m.position_noise_std_m >= 0.0,
                    "finite and >= 0",
                )?;
                check(
                    "mocap.attitude_noise_std_rad",
                    m.attitude_noise_std_rad,
                    m.attitude_noise_std_rad >= 0.0,
                    "finite and >= 0",
                )?;
                check(
                    "mocap.dropout_probability",
                    m.dropout_probability,
                    (0.0..=1.0).contains(&m.dropout_probability),
                    "in [0, 1]",
                )?;
                if m.latency_ns / p + 2 > MOCAP_PIPELINE as u64 {
                    return Err(ConfigError::MocapLatency {
                        latency_ns: m.latency_ns,
                        rate_hz: m.rate_hz,
                    });
                }
                Some(p)
            }
            None => None,
        };
        let uwb_period = match &config.uwb {
            Some(u) => {
                let p = period_ns("uwb", u.rate_hz, config.dt_ns)?;
                check("uwb.bias_m", u.bias_m, true, "finite")?;
                check(
                    "uwb.noise_std_m",
                    u.noise_std_m,
                    u.noise_std_m >= 0.0,
                    "finite and >= 0",
                )?;
                if !u.target_position_ned_m.is_finite() {
                    return Err(ConfigError::Invalid {
                        field: "uwb.target_position_ned_m",
                        value: f64::NAN,
                        expected: "finite",
                    });
                }
                Some(p)
            }
            None => None,
        };

        let mut columns = 1usize;
        while columns * columns < n {
            columns += 1;
        }
        let mut vehicles = Vec::with_capacity(n);
        for i in 0..n {
            // Stream paths start at 1 so that vehicle 0's path differs from the empty path.
            let id = i as u64 + 1;
            let start = Vec3::new((i / columns) as f64 * g, (i % columns) as f64 * g, 0.0);
            let imu = ImuModel::new(
                config.imu,
                imu_period,
                Rng::derived(config.seed, &[id, Stream::Imu as u64]),
            );
            let mocap = config.mocap.zip(mocap_period).map(|(m, p)| {
                MocapModel::new(m, p, Rng::derived(config.seed, &[id, Stream::Mocap as u64]))
            });
            let uwb = config.uwb.zip(uwb_period).map(|(u, p)| {
                UwbModel::new(
                    u,
                    p,
                    i as u64,
                    Rng::derived(config.seed, &[id, Stream::Uwb as u64]),
                )
            });
            vehicles.push(Vehicle::new(
                format!("cf{}", i + 1),
                &config.profile,
                // Read only by a profile with a motor spread.
                Rng::derived(config.seed, &[id, Stream::Motors as u64]),
                start,
                Battery::new(config.profile.power, &config.battery),
                imu,
                mocap,
                uwb,
            ));
        }
        let mut controllers = Vec::with_capacity(n);
        controllers.resize_with(n, || ControllerSlot(None));
        let threads = config.threads;
        if !(1..=MAX_THREADS).contains(&threads) {
            return Err(ConfigError::Threads { threads });
        }
        let pool = if threads > 1 {
            let p = rayon_core::ThreadPoolBuilder::new()
                .num_threads(threads - 1)
                .thread_name(|i| format!("sim-world-{}", i + 1))
                .build()
                .map_err(|e| ConfigError::ThreadPool {
                    threads,
                    reason: e.to_string(),
                })?;
            Some(Pool(p))
        } else {
            None
        };
        Ok(World {
            time: SimTime::ZERO,
            dt_ns: config.dt_ns,
            dt_s: config.dt_ns as f64 * 1e-9,
            seed: config.seed,
            vehicles,
            outboxes: vec![Outbox::default(); n],
            controllers,
            uwb_target: config.uwb.map(|u| u.target_position_ned_m),
            threads,
            pool,
            // The most chunks a call makes: on every thread (chunk_size shrinks with threads).
            chunk_errors: vec![None; n.div_ceil(chunk_size(n, threads))],
            hand_over: HandOver::new(),
        })
    }

    /// Advances every vehicle by one step. On a failed invariant the step still completes for
    /// every vehicle (time stays consistent) and the first violation is returned.
    pub fn step(&mut self) -> Result<SimTime, WorldError> {
        // Zero-sized: this vector never allocates.
        let mut none = vec![(); self.vehicles.len()];
        self.step_each(&mut none, |_, _| Ok(()))
    }

    /// [`World::step`], then `after(vehicle, &mut per_vehicle[i])` for each vehicle `i` on the
    /// thread that stepped it (`per_vehicle` has one item per vehicle): the per-vehicle work of
    /// whoever drives the world (a ground station's mocap feed, a vehicle's CRTP side), done in
    /// parallel with the physics.
    ///
    /// # Determinism
    /// The vehicles are split into contiguous chunks in index order (about four per thread,
    /// at least [`MIN_CHUNK_VEHICLES`] vehicles each, and a thread only per
    /// [`MIN_VEHICLES_PER_THREAD`] vehicles); each free thread takes the next chunk and steps
    /// its vehicles in index order. A vehicle's step and its `after` read and write only that vehicle and its item, so
    /// the result is the same bit for bit on any thread count: work that reads several vehicles
    /// (forwarding one's packet to another) belongs after this call returns, at the step
    /// boundary, in a fixed order. The first error in vehicle order is returned (invariant
    /// violations and `after`'s errors alike); every vehicle is still stepped.
    pub fn step_each<T, F>(
        &mut self,
        per_vehicle: &mut [T],
        after: F,
    ) -> Result<SimTime, WorldError>
    where
        T: Send,
        F: Fn(&mut VehicleStep<'_>, &mut T) -> Result<(), WorldError> + Sync,
    {
        self.step_each_n(1, per_vehicle, after)
    }

    /// `steps` calls of [`World::step_each`] (1..=[`MAX_STEPS_PER_CALL`]) with nothing
    /// between them, in one hand-over to the threads: each chunk steps each of its vehicles
    /// `steps` times (with `after` after each step) before the next vehicle. The result is bit
    /// for bit that of `steps` calls of [`World::step_each`] whenever nothing between those
    /// calls would have read or written a vehicle, which is what a driver must know before it
    /// asks for more than one step (a [`FlightController::quiet_until`] in the future, no
    /// packet from the ground due). The threads meet once per call instead of once per step,
    /// and a vehicle's state stays in cache over its steps.
    ///
    /// Errors: the first in (step, vehicle) order; every vehicle is still stepped `steps`
    /// times, so after an error the world is `steps` steps on (the error carries its own
    /// time).
    pub fn step_each_n<T, F>(
        &mut self,
        steps: u32,
        per_vehicle: &mut [T],
        after: F,
    ) -> Result<SimTime, WorldError>
    where
        T: Send,
        F: Fn(&mut VehicleStep<'_>, &mut T) -> Result<(), WorldError> + Sync,
    {
        let n = self.vehicles.len();
        if per_vehicle.len() != n {
            return Err(WorldError::PerVehicleCount {
                got: per_vehicle.len(),
                count: n,
            });
        }
        if !(1..=MAX_STEPS_PER_CALL).contains(&steps) {
            return Err(WorldError::StepCount { steps });
        }
        let start = self.time;
        let (dt_ns, dt_s) = (self.dt_ns, self.dt_s);
        let threads = self.threads_used();
        let alone = threads > 1 && self.hand_over.alone();
        let first_error = match &self.pool {
            Some(pool) if threads > 1 && !alone => {
                let size = chunk_size(n, threads);
                let chunks = n.div_ceil(size);
                if self.chunk_errors.len() < chunks {
                    // Sized in `new` for the most chunks; this only guards the zip below.
                    self.chunk_errors.resize(chunks, None);
                }
                let parts = self
                    .vehicles
                    .chunks_mut(size)
                    .zip(self.outboxes.chunks_mut(size))
                    .zip(self.controllers.chunks_mut(size))
                    .zip(per_vehicle.chunks_mut(size))
                    .zip(self.chunk_errors.iter_mut())
                    .enumerate();
                // Whichever thread is free takes the next chunk, so a helper the OS has not
                // scheduled yet (a loaded machine) delays the step by at most the chunk it
                // holds, not by a fixed share. Who steps a chunk never changes its result.
                let queue = Mutex::new(parts);
                let after = &after;
                // Returns how many chunks this thread stepped.
                let work = || {
                    let mut taken = 0usize;
                    loop {
                        let next = match queue.lock() {
                            Ok(mut q) => q.next(),
                            Err(poisoned) => poisoned.into_inner().next(),
                        };
                        let Some((c, ((((v, o), k), x), e))) = next else {
                            break taken;
                        };
                        *e = step_chunk(c * size, start, steps, dt_ns, dt_s, v, o, k, x, after);
                        taken += 1;
                    }
                };
                let mine = pool.0.in_place_scope(|s| {
                    for _ in 1..threads {
                        s.spawn(|_| {
                            work();
                        });
                    }
                    work()
                });
                self.hand_over.record(mine < chunks);
                // Chunks are in vehicle order, so the first of equal steps is the lower index.
                let mut first: Option<ChunkError> = None;
                for e in &mut self.chunk_errors {
                    if let Some(e) = e.take() {
                        ChunkError::keep_first(&mut first, e.step, e.index, e.error);
                    }
                }
                first
            }
            _ => step_chunk(
                0,
                start,
                steps,
                dt_ns,
                dt_s,
                &mut self.vehicles,
                &mut self.outboxes,
                &mut self.controllers,
                per_vehicle,
                &after,
            ),
        };
        let now = (1..=steps).fold(start, |t, _| t.saturating_add_nanos(dt_ns));
        self.time = now;
        match first_error {
            Some(e) => Err(e.error),
            None => Ok(now),
        }
    }

    /// The earliest [`FlightController::quiet_until`] of the attached controllers (`None`
    /// with none attached): until then no controller queues a packet by itself.
    pub fn quiet_until(&self) -> Option<SimTime> {
        self.controllers
            .iter()
            .filter_map(|c| c.0.as_deref().map(|c| c.quiet_until()))
            .min()
    }

    /// Calls so far that ran on the caller's thread alone although [`World::threads_used`]
    /// is more than one, because the helpers took no chunk of a call before (module docs,
    /// "Threads"). Depends on the machine's load, never on the run.
    pub fn calls_alone(&self) -> u64 {
        self.hand_over.calls_alone
    }

    /// `false` makes every call hand chunks to the helpers, whatever they did in the calls
    /// before (for a test that must exercise the split); `true`, the default, lets calls run
    /// alone after calls the helpers missed (module docs, "Threads"). Never changes a result.
    pub fn set_hand_over_back_off(&mut self, on: bool) {
        self.hand_over.enabled = on;
        if !on {
            self.hand_over.alone_left = 0;
            self.hand_over.back_off = 0;
        }
    }

    /// The threads this world was built with ([`WorldConfig::threads`]).
    pub fn threads(&self) -> usize {
        self.threads
    }

    /// How many threads a call may use: [`WorldConfig::threads`], fewer for a world too small
    /// to give each [`MIN_VEHICLES_PER_THREAD`] vehicles. A call runs on the caller's thread
    /// alone after calls the helpers missed ([`World::calls_alone`]).
    pub fn threads_used(&self) -> usize {
        threads_for(self.vehicles.len(), self.threads)
    }

    /// Checks every vehicle's invariants now (the same check [`World::step`] makes after each
    /// step): finite state, unit quaternion, rotor speeds ≥ 0, on or above the floor.
    pub fn check_invariants(&self) -> Result<(), WorldError> {
        for (index, v) in self.vehicles.iter().enumerate() {
            v.check_invariants()
                .map_err(|violation| WorldError::Diverged {
                    index,
                    time: self.time,
                    violation,
                })?;
        }
        Ok(())
    }

    /// Steps until `until` (or past it by less than one step).
    pub fn run_until(&mut self, until: SimTime) -> Result<SimTime, WorldError> {
        while self.time < until {
            self.step()?;
        }
        Ok(self.time)
    }

    pub fn now(&self) -> SimTime {
        self.time
    }

    pub fn dt_ns(&self) -> u64 {
        self.dt_ns
    }

    pub fn seed(&self) -> u64 {
        self.seed
    }

    pub fn vehicle_count(&self) -> usize {
        self.vehicles.len()
    }

    fn vehicle(&self, index: usize) -> Result<&Vehicle, WorldError> {
        self.vehicles.get(index).ok_or(WorldError::NoSuchVehicle {
            index,
            count: self.vehicles.len(),
        })
    }

    fn vehicle_mut(&mut self, index: usize) -> Result<&mut Vehicle, WorldError> {
        let count = self.vehicles.len();
        self.vehicles
            .get_mut(index)
            .ok_or(WorldError::NoSuchVehicle { index, count })
    }

    /// `cf1` … `cfN`.
    pub fn vehicle_name(&self, index: usize) -> Result<&str, WorldError> {
        Ok(&self.vehicle(index)?.name)
    }

    pub fn vehicle_index(&self, name: &str) -> Option<usize> {
        self.vehicles.iter().position(|v| v.name == name)
    }

    /// Sets the four motor commands (rotors 1..4, eq 5.3's numbering: front-right, rear-right,
    /// rear-left, front-left), held until changed. With a
    /// controller attached they last only until its next IMU sample.
    pub fn set_motor_commands(
        &mut self,
        index: usize,
        commands: [u16; 4],
    ) -> Result<(), WorldError> {
        self.vehicle_mut(index)?.commands = commands;
        Ok(())
    }

    /// Sets vehicle `index`'s injected battery sag (V): the terminal voltage drops by that much
    /// (never below 0) until it is set back to 0. See `sim::fault`.
    pub fn set_battery_fault_drop_v(
        &mut self,
        index: usize,
        drop_v: f64,
    ) -> Result<(), WorldError> {
        self.vehicle_mut(index)?.battery.set_fault_drop_v(drop_v);
        Ok(())
    }

    /// The equal command that would hover vehicle `index` at its present battery voltage.
    pub fn hover_command(&self, index: usize) -> Result<Option<u16>, WorldError> {
        let v = self.vehicle(index)?;
        Ok(v.powertrain
            .hover_command(v.mass.mass_kg, v.battery.terminal_voltage_v()))
    }

    /// Moves a vehicle (for tests and scenario set-up): on the floor if `z ≥ 0`, else airborne.
    pub fn place_vehicle(&mut self, index: usize, state: RigidBodyState) -> Result<(), WorldError> {
        if !state.is_finite() {
            return Err(WorldError::InvalidState {
                reason: "non-finite state",
            });
        }
        if state.attitude.norm() < 1e-6 {
            return Err(WorldError::InvalidState {
                reason: "zero attitude quaternion",
            });
        }
        if state.position_ned_m.z > 0.0 {
            return Err(WorldError::InvalidState {
                reason: "below the floor (z > 0)",
            });
        }
        self.vehicle_mut(index)?.place(state);
        Ok(())
    }

    /// Sets the rotor speeds (rad/s, clamped at ≥ 0), e.g. to start a vehicle in hover.
    pub fn set_rotor_speeds(
        &mut self,
        index: usize,
        omega_rad_s: [f64; 4],
    ) -> Result<(), WorldError> {
        if omega_rad_s.iter().any(|w| !w.is_finite()) {
            return Err(WorldError::InvalidState {
                reason: "non-finite rotor speed",
            });
        }
        self.vehicle_mut(index)?.omega = omega_rad_s.map(|w| w.max(0.0));
        Ok(())
    }

    /// The IMU sample of the latest IMU tick, if not yet polled (latest wins).
    pub fn poll_imu(&mut self, index: usize) -> Result<Option<ImuSample>, WorldError> {
        let count = self.outboxes.len();
        Ok(self
            .outboxes
            .get_mut(index)
            .ok_or(WorldError::NoSuchVehicle { index, count })?
            .imu
            .take())
    }

    /// The oldest mocap frame whose latency has elapsed, if any.
    pub fn poll_mocap(&mut self, index: usize) -> Result<Option<MocapFrame>, WorldError> {
        let now = self.time;
        Ok(self
            .vehicle_mut(index)?
            .mocap
            .as_mut()
            .and_then(|m| m.poll(now)))
    }

    /// The latest UWB range, if not yet polled (latest wins).
    pub fn poll_uwb(&mut self, index: usize) -> Result<Option<UwbRange>, WorldError> {
        let count = self.outboxes.len();
        Ok(self
            .outboxes
            .get_mut(index)
            .ok_or(WorldError::NoSuchVehicle { index, count })?
            .uwb
            .take())
    }

    /// The UWB target node's true position (for scoring), if UWB is on.
    pub fn uwb_target_position_ned_m(&self) -> Option<Vec3> {
        self.uwb_target
    }

    pub fn sensor_counters(&self, index: usize) -> Result<SensorCounters, WorldError> {
        let v = self.vehicle(index)?;
        let o = self.outboxes.get(index).copied().unwrap_or_default();
        Ok(SensorCounters {
            imu_overwritten: o.imu_overwritten,
            uwb_overwritten: o.uwb_overwritten,
            mocap_dropouts: v.mocap.as_ref().map_or(0, |m| m.dropouts),
            mocap_overflows: v.mocap.as_ref().map_or(0, |m| m.overflows),
        })
    }

    pub fn truth(&self, index: usize) -> Result<Truth, WorldError> {
        Ok(truth_of(self.vehicle(index)?))
    }

    /// Attaches the on-board control loop of vehicle `index` (replacing any before it).
    pub fn attach_controller(
        &mut self,
        index: usize,
        controller: Box<dyn FlightController>,
    ) -> Result<(), WorldError> {
        let count = self.controllers.len();
        self.controllers
            .get_mut(index)
            .ok_or(WorldError::NoSuchVehicle { index, count })?
            .0 = Some(controller);
        Ok(())
    }

    /// Detaches and returns vehicle `index`'s controller; its last commands stay applied.
    pub fn detach_controller(
        &mut self,
        index: usize,
    ) -> Result<Option<Box<dyn FlightController>>, WorldError> {
        let count = self.controllers.len();
        Ok(self
            .controllers
            .get_mut(index)
            .ok_or(WorldError::NoSuchVehicle { index, count })?
            .0
            .take())
    }

    /// Delivers a CRTP packet to vehicle `index`'s controller at the present time.
    pub fn handle_packet(
        &mut self,
        index: usize,
        packet: &crtp::RawPacket,
    ) -> Result<(), WorldError> {
        let now = self.time;
        self.controller_or_err(index)?.handle_packet(now, packet);
        Ok(())
    }

    /// The next packet vehicle `index`'s controller has for the ground, if any.
    pub fn poll_packet(&mut self, index: usize) -> Result<Option<crtp::RawPacket>, WorldError> {
        let now = self.time;
        Ok(self.controller_or_err(index)?.poll_packet(now))
    }

    fn controller_or_err(
        &mut self,
        index: usize,
    ) -> Result<&mut (dyn FlightController + 'static), WorldError> {
        let count = self.controllers.len();
        self.controllers
            .get_mut(index)
            .ok_or(WorldError::NoSuchVehicle { index, count })?
            .0
            .as_deref_mut()
            .ok_or(WorldError::NoController { index })
    }

    /// The attached controller as its concrete type, if it is a `T` (and opted in through
    /// [`FlightController::as_any_mut`]).
    pub fn controller_as<T: FlightController + 'static>(&mut self, index: usize) -> Option<&mut T> {
        self.controllers
            .get_mut(index)?
            .0
            .as_deref_mut()?
            .as_any_mut()?
            .downcast_mut::<T>()
    }

    /// The attached controller, if any.
    pub fn controller_mut(
        &mut self,
        index: usize,
    ) -> Option<&mut (dyn FlightController + 'static)> {
        self.controllers.get_mut(index)?.0.as_deref_mut()
    }

    /// FNV-1a over the bit patterns of every state float and counter: time, and per vehicle the
    /// rigid body, rotors, commands, battery, contact, sensor biases, schedules, queued mocap
    /// frames and PRNG states. Equal hashes after the same steps mean bit-identical runs.
    pub fn state_hash(&self) -> u64 {
        let mut h = Fnv::new();
        h.u64(self.time.0);
        h.u64(self.vehicles.len() as u64);
        for (v, o) in self.vehicles.iter().zip(&self.outboxes) {
            v.hash_into(&mut h);
            h.u64(o.imu_overwritten);
            h.u64(o.uwb_overwritten);
        }
        h.finish()
    }
}

#[cfg(test)]
mod tests {
    use super::{HandOver, MAX_CALLS_ALONE};

    /// Runs `calls` calls, the helpers missing every call that hands over; returns how many
    /// ran alone.
    fn alone_of(h: &mut HandOver, calls: u32) -> u32 {
        (0..calls)
            .filter(|_| {
                let alone = h.alone();
                if !alone {
                    h.record(false);
                }
                alone
            })
            .count() as u32
    }

    #[test]
    fn missed_calls_back_off_doubling_to_the_bound_and_one_taken_chunk_ends_it() {
        let mut h = HandOver::new();
        // Hand over, 1 alone, hand over, 2 alone, hand over, 4 alone: 3 + 7 calls.
        assert_eq!(alone_of(&mut h, 10), 7);
        assert_eq!(h.calls_alone, 7);
        // The back-off stops doubling at the bound.
        let _ = alone_of(&mut h, 20 * MAX_CALLS_ALONE);
        assert_eq!(h.back_off, MAX_CALLS_ALONE);
        // Calls alone until the bound's run ends, then a call whose helpers take a chunk.
        while h.alone() {}
        h.record(true);
        assert_eq!((h.alone_left, h.back_off), (0, 0));
        assert!(!h.alone());
        // A miss after that starts again from one call alone.
        h.record(false);
        assert_eq!(h.alone_left, 1);
    }

    #[test]
    fn with_the_back_off_off_every_call_hands_over() {
        let mut h = HandOver::new();
        h.enabled = false;
        assert_eq!(alone_of(&mut h, 100), 0);
    }
}
