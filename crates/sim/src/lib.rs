//! Deterministic, sans-IO physics of a simulated Crazyflie 2.x fleet.
//!
//! The model is the one of the MS thesis (chapter 3, parameters of chapter 6), read as
//! `docs/thesis.md` states: NED axes (z down, the floor is z = 0 and "up" is negative z), K_Q
//! as an inverse torque constant, the X rotor layout, and rotor spin directions that agree with
//! the mixer of eq 5.3.
//!
//! # Map
//! - [`params`]: named vehicle profiles (`thesis-none`, `thesis-240mah`, `thesis-380mah`, `cf2x`,
//!   `cf2-realistic`).
//! - [`aero`]: what `cf2-realistic` adds to the thesis model: Förster's rotor drag and
//!   Cheeseman–Bennett ground effect in the RK4 stages (nalgebra's fixed-size types); its seeded
//!   motor spread is the powertrain's ([`powertrain::Powertrain::with_variation`]).
//! - [`profile_file`]: a vehicle's parameters as a TOML file (what `sysid profile` writes), its
//!   checked loader, and `--profile`'s name-or-file rule for the binaries.
//! - [`math`]: [`Vec3`] and [`Quat`], nalgebra's `Vector3<f64>` and `Quaternion<f64>`, with
//!   [`Vec3Ext`] and [`QuatExt`] for what nalgebra lacks in the model's convention (the thesis's
//!   Euler formulas, the rotation, the attitude kinematics).
//! - [`rigid_body`]: eq 3.6 with a quaternion attitude, RK4.
//! - [`powertrain`]: PWM command → DC motor (§3.3.2) → thrust and drag torque; the mixer of
//!   eq 5.3 and the thrust compensations of §5.3.1 as reference functions.
//! - [`battery`]: 1S LiPo with internal resistance and an OCV(SoC) curve.
//! - [`ground`]: the floor as a constraint.
//! - [`sensors`]: IMU (MPU-9250 axes), motion capture, UWB ranging; all seeded.
//! - [`rng`]: the workspace's `seedrng` (xoshiro256**) with per-vehicle, per-sensor streams.
//! - [`world`]: [`World`], the fixed-step stepper, and [`FlightController`], the seam where the
//!   firmware's control loop is attached.
//! - [`firmware`]: the real C firmware core (`firmware/core`, built by `build.rs`) in the loop:
//!   [`firmware::Firmware`] (safe FFI wrapper), [`firmware::FirmwareController`] (the seam) and
//!   [`firmware::Scenario`] (a world flown by the firmware, fed like radiod feeds it).
//! - [`crazyflie`]: every stock CRTP service a Crazyflie's firmware answers, emulated around the
//!   C core: [`crazyflie::Crazyflie`] (one vehicle's packet interface, half duplex like the
//!   radio) and [`crazyflie::Fleet`] (a world whose vehicles each carry one). The `cfsim` binary
//!   serves a fleet to cflib over UDP; it is the crate's only code with a clock or sockets.
//! - [`fault`]: faults to inject (mocap cuts and garbage, radio loss, USB faults, reboots,
//!   battery sags), scheduled in simulated time: [`fault::FaultPlan`] (files, the short form,
//!   seeded random plans) and [`fault::FaultInjector`], which the code owning each simulated
//!   part asks at the time it is at.
//! - [`mocap_stream`]: the world's mocap output as a NatNet/VRPN server streams it (bodies
//!   `cf1`..`cfN`, z up), which `cfsim --natnet/--vrpn` sends.
//!
//! ```
//! use sim::{World, WorldConfig, SimTime};
//!
//! let mut world = World::new(WorldConfig { vehicle_count: 2, seed: 7, ..WorldConfig::default() })?;
//! world.set_motor_commands(0, [50_000; 4])?; // cf1 takes off, cf2 stays on the floor
//! while world.now() < SimTime::from_millis(1000) {
//!     world.step()?;
//!     if let Some(imu) = world.poll_imu(0)? {
//!         let _gyro_sensor_axes = imu.gyro_sensor_rad_s; // what the firmware would read
//!     }
//!     while let Some(_frame) = world.poll_mocap(0)? {}
//! }
//! assert!(world.truth(0)?.body.position_ned_m.z < -0.1); // up is negative z
//! assert!(world.truth(1)?.grounded);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```
//!
//! # Invariants
//! - No IO, no wall clock, no OS randomness. Time is [`SimTime`], advanced only by
//!   [`World::step`] in fixed steps; every random number comes from one seeded
//!   [`rng::Rng`] per (vehicle, sensor) stream derived from the world seed, so adding a vehicle
//!   or a sensor leaves every other stream unchanged.
//! - The only threads are a world's own helpers ([`WorldConfig::threads`], started with it and
//!   ended with it), and they never change a result: the vehicles are split into contiguous
//!   chunks stepped in index order, a vehicle's step touches only that vehicle, and whatever
//!   reads several vehicles happens at the step boundary on the caller's thread
//!   ([`World::step_each`]).
//! - The same seed and the same inputs give the same run, bit for bit ([`World::state_hash`]),
//!   whatever the thread count, on a given platform and toolchain. (The physics uses only IEEE-exact operations; the noise
//!   and Euler conversions call libm's `exp`/`ln`/`sin`/`atan2`, which other platforms may round
//!   differently in the last bit.)
//! - At every step boundary each vehicle's state is finite, its attitude quaternion is unit
//!   (renormalised each step, checked within [`QUAT_NORM_TOLERANCE`]), its rotor speeds are ≥ 0
//!   and it is at or above the floor (z ≤ 0). A violation is a [`WorldError::Diverged`], never a
//!   panic.
//! - Bad input is a typed error or is clamped, never a panic. Stepping allocates nothing on one
//!   thread (on more, one small job per helper thread per step); every
//!   queue is bounded (mocap [`sensors::MOCAP_PIPELINE`], latest-wins slots for IMU and UWB).
//!
//! # Deliberately absent
//! In the thesis profiles: aerodynamic drag and blade flapping (K_H = δT = 0, as the thesis sets
//! them, §6.5) and ground effect; `cf2-realistic` adds rotor drag and ground effect
//! ([`params::AeroParams`]) and nothing else. In every profile: blade flapping, drag moments,
//! rotor gyroscopic and acceleration-reaction torques (eq 3.6 has none), wind, tip-overs and
//! crashes (landings are legs-down, see [`ground`]), and a CRTP link model (packets reach the
//! firmware instantly and losslessly).
#![cfg_attr(
    not(test),
    deny(
        clippy::unwrap_used,
        clippy::expect_used,
        clippy::panic,
        clippy::indexing_slicing
    )
)]

pub mod aero;
pub mod battery;
pub mod crazyflie;
pub mod fault;
pub mod firmware;
pub mod ground;
mod hash;
pub mod math;
pub mod mocap_stream;
pub mod params;
pub mod powertrain;
pub mod profile_file;
pub mod rigid_body;
pub mod rng;
pub mod sensors;
pub mod time;
mod vehicle;
pub mod world;

pub use battery::BatteryConfig;
pub use math::{Quat, QuatExt, Vec3, Vec3Ext};
pub use params::{Profile, UnknownProfile};
pub use rigid_body::{RigidBodyState, State12};
pub use sensors::{ImuConfig, ImuSample, MocapConfig, MocapFrame, UwbConfig, UwbRange};
pub use time::SimTime;
pub use vehicle::{Violation, QUAT_NORM_TOLERANCE};
pub use world::{
    ConfigError, FlightController, SensorCounters, Truth, VehicleStep, World, WorldConfig,
    WorldError, MAX_STEPS_PER_CALL,
};
