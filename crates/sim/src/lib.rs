//! Deterministic, sans-IO physics of a simulated Crazyflie 2.x fleet.
//!
//! The model is the one of the MS thesis in `shared/seeds/000_…` (chapter 3, parameters of
//! chapter 6), read as `shared/thesis-errata.md` settles: NED axes (z down, the floor is z = 0 and
//! "up" is negative z), K_Q as an inverse torque constant, the X rotor layout, and rotor spin
//! directions that agree with the mixer of eq 5.3.
//!
//! # Invariants
//! - No IO, no wall clock, no threads, no OS randomness. Time is [`SimTime`], advanced only by
//!   [`World::step`] in fixed steps; every random number comes from one seeded
//!   [`rng::Rng`] per (vehicle, sensor) stream derived from the world seed.
//! - The same seed and the same inputs give the same run, bit for bit
//!   ([`World::state_hash`]).
//! - At every step boundary each vehicle's state is finite, its attitude quaternion is unit
//!   (renormalised each step, checked within 1e-9), its rotor speeds are ≥ 0 and it is at or
//!   above the floor (z ≤ 0). A violation is a [`WorldError::Diverged`], never a panic.
//! - Bad input is a typed error or is clamped, never a panic; stepping allocates nothing.
#![cfg_attr(
    not(test),
    deny(
        clippy::unwrap_used,
        clippy::expect_used,
        clippy::panic,
        clippy::indexing_slicing
    )
)]

pub mod battery;
pub mod ground;
pub mod math;
pub mod params;
pub mod powertrain;
pub mod rigid_body;
pub mod rng;
pub mod sensors;
pub mod time;
mod vehicle;
pub mod world;

pub use battery::BatteryConfig;
pub use math::{Quat, Vec3};
pub use params::{Profile, UnknownProfile};
pub use rigid_body::{RigidBodyState, State12};
pub use sensors::{ImuConfig, ImuSample, MocapConfig, MocapFrame, UwbConfig, UwbRange};
pub use time::SimTime;
pub use vehicle::{Violation, QUAT_NORM_TOLERANCE};
pub use world::{
    ConfigError, FlightController, SensorCounters, Truth, World, WorldConfig, WorldError,
};
