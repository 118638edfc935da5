//! System identification of a Crazyflie from bench recordings: thesis chapter 6 as a tool.
//!
//! Each step reads a recording in a documented CSV form (`docs/sysid.md`) and returns a result
//! with its uncertainty:
//! - [`inertia`]: the bifilar pendulum of thesis §6.3 (eq 6.1–6.3). One axis's swing (angle or
//!   gyro rate over time) and the geometry give the natural frequency, then
//!   I = m·g·D²/(4·h·ω_n²).
//! - [`thrust`]: the thrust stand of §6.4.2–6.4.3. Closed-form least squares for K_t (thrust
//!   against the sum of the four ω²) and K_d (the motor's steady-state torque balance, eq 6.4),
//!   with standard errors from the residual variance and (AᵀA)⁻¹.
//! - [`motor`]: the motor step of §6.4.4 / figure 6.6: a first-order fit for τ.
//! - [`profile`]: a TOML profile file for the simulator, its loader, and the conversion to
//!   `sim::params::Profile`.
//! - [`lqr`]: the controller design step after them (thesis §7.2): the model linearised at
//!   hover, an LQR with integral states, and the 4×24 gain the firmware's SGSF takes;
//!   [`riccati`] is its solver (the continuous algebraic Riccati equation).
//! - [`rangels`]: not a bench step but the same kind of fit: the centralised range
//!   least-squares (R-LS) position of a ranging target, with an optional shared range bias, the
//!   baseline of the localization experiment (`docs/localization.md`).
//!
//! # Invariants
//! - No IO in the library (the `sysid` binary reads and writes the files), no clock, no
//!   randomness: the same input gives the same result bit for bit.
//! - Bad input (a missing column, a non-number, time running backwards, too few oscillations, a
//!   singular design matrix) is a typed error, never a panic.
//! - Everything is bounded: a CSV has at most [`csv::MAX_ROWS`] rows, every iterative fit at
//!   most [`fit::MAX_ITERATIONS`] iterations (then [`fit::FitError::NoConvergence`]), the
//!   Riccati solver at most [`riccati::MAX_SIGN_ITERATIONS`] and
//!   [`riccati::MAX_NEWTON_ITERATIONS`] (then a typed [`riccati::CareError`]).
// Unlike sim, `indexing_slicing` is not denied: the fits index nalgebra's fixed-size vectors
// and matrices (`p[2]`, `jtj[(i, i)]`) with indices below their compile-time size, and the
// sample slices only below the length they were cut to.
#![cfg_attr(
    not(test),
    deny(clippy::unwrap_used, clippy::expect_used, clippy::panic)
)]

pub mod csv;
pub mod fit;
pub mod inertia;
pub mod lqr;
pub mod motor;
pub mod profile;
pub mod rangels;
pub mod riccati;
pub mod thrust;

/// Standard gravity (m/s²), the simulator's own value.
pub const GRAVITY_M_S2: f64 = sim::params::GRAVITY_M_S2;
