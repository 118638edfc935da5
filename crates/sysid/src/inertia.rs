//! The bifilar pendulum of thesis §6.3: one axis's moment of inertia from the swing.
//!
//! The vehicle hangs on two parallel wires of length h, D apart, centred on its centre of
//! mass, and swings about the vertical axis through it. Eq 6.1 (quadratic air drag K, viscous
//! damping C) describes the swing:
//!
//! `θ̈ + (K/I)·θ̇|θ̇| + (C/I)·θ̇ + ω_n²·sin θ / √(1 − ½(D/h)²(1 − cos θ)) = 0`, with
//! `ω_n² = m·g·D²/(4·I·h)`, so `I = m·g·D²/(4·h·ω_n²)` (eq 6.3), which with the period
//! `T = 2π/ω_n` is `I = m·g·D²·T²/(16·π²·h)`.
//!
//! The thesis tuned K, C and I by hand until a simulation of eq 6.1 overlaid the record. Here
//! that is a least-squares fit, in three stages:
//! 1. the zero crossings of the record about its mean give a first period;
//! 2. a damped sinusoid `c + e^(−σt)(a cos ω_d t + b sin ω_d t)` (the linearised eq 6.2) is
//!    fitted by Levenberg–Marquardt, giving `ω_n² ≈ ω_d² + σ²`;
//! 3. eq 6.1 itself, integrated by RK4 at the sample times, is fitted for
//!    `(ω_n², K/I, C/I, θ₀, θ̇₀, offset)`, started from stage 2. The sine and the wire term
//!    matter: at a 0.5 rad swing the linear model's period is about 1.6 % long, 3 % in I.
//!
//! The record is either the angle (mocap yaw, rad) or the rate about the swing axis (a gyro,
//! rad/s); the offset is then the mocap zero or the gyro bias.

use crate::csv::{CsvError, Table};
use crate::fit::{levenberg_marquardt, FitError};
use crate::GRAVITY_M_S2;
use core::f64::consts::PI;
use nalgebra::{Matrix2, SVector, Vector2};
use serde::{Deserialize, Serialize};
use thiserror::Error;

/// What the record measures.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Signal {
    /// Column `angle_rad`: the swing angle.
    Angle,
    /// Column `rate_rad_s`: the angular rate about the swing axis.
    Rate,
}

/// The pendulum as built, with the standard uncertainty of each measurement (0 if not known).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Geometry {
    /// m: mass of what swings (kg).
    pub mass_kg: f64,
    /// D: distance between the two wires (m).
    pub wire_separation_m: f64,
    /// h: wire length, from the attachment points at the centre of mass to the ceiling (m).
    pub wire_length_m: f64,
    pub mass_sigma_kg: f64,
    pub wire_separation_sigma_m: f64,
    pub wire_length_sigma_m: f64,
}

/// Why a swing has no inertia.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum InertiaError {
    #[error(transparent)]
    Csv(#[from] CsvError),
    #[error(transparent)]
    Fit(#[from] FitError),
    #[error("{field} = {value} must be finite and > 0")]
    Geometry { field: &'static str, value: f64 },
    #[error("the record crosses its mean {crossings} times; at least 4 (two periods) are needed")]
    NotOscillating { crossings: usize },
    #[error("the record needs {steps} integration steps, more than {max}: samples too far apart for the swing")]
    TooSparse { steps: usize, max: usize },
    #[error("the fitted natural frequency squared is {0}, not > 0")]
    NoRestoringForce(f64),
}

/// The most RK4 steps one simulation of eq 6.1 may take.
pub const MAX_STEPS: usize = 4_000_000;

/// The result of one axis's swing.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct InertiaResult {
    pub geometry: Geometry,
    pub signal: Signal,
    pub samples: usize,
    /// ω_n from eq 6.1's fit (rad/s), and the period 2π/ω_n (s).
    pub natural_frequency_rad_s: f64,
    pub period_s: f64,
    /// I from eq 6.3 with the eq 6.1 fit (kg·m²).
    pub inertia_kg_m2: f64,
    /// Its standard uncertainty: the fit's standard error of ω_n² and the geometry's
    /// uncertainties, combined in quadrature.
    pub inertia_sigma_kg_m2: f64,
    /// The fit's part of that alone.
    pub inertia_fit_sigma_kg_m2: f64,
    /// I from the linearised damped sinusoid (stage 2), for comparison.
    pub linear_inertia_kg_m2: f64,
    /// K/I (1/rad) and C/I (1/s) of eq 6.1.
    pub quadratic_damping_per_rad: f64,
    pub viscous_damping_per_s: f64,
    /// Initial amplitude of the fitted swing (rad), and the residuals' RMS (record units).
    pub amplitude_rad: f64,
    pub residual_rms: f64,
}

impl Geometry {
    fn check(&self) -> Result<(), InertiaError> {
        for (field, value) in [
            ("mass_kg", self.mass_kg),
            ("wire_separation_m", self.wire_separation_m),
            ("wire_length_m", self.wire_length_m),
        ] {
            if !(value.is_finite() && value > 0.0) {
                return Err(InertiaError::Geometry { field, value });
            }
        }
        for (field, value) in [
            ("mass_sigma_kg", self.mass_sigma_kg),
            ("wire_separation_sigma_m", self.wire_separation_sigma_m),
            ("wire_length_sigma_m", self.wire_length_sigma_m),
        ] {
            if !(value.is_finite() && value >= 0.0) {
                return Err(InertiaError::Geometry { field, value });
            }
        }
        Ok(())
    }

    /// m·g·D²/(4h): I·ω_n² (N·m).
    pub fn stiffness_nm(&self) -> f64 {
        self.mass_kg * GRAVITY_M_S2 * self.wire_separation_m.powi(2) / (4.0 * self.wire_length_m)
    }
}

/// Reads a swing CSV: `t_s` and `angle_rad` or `rate_rad_s` (the angle wins if both).
pub fn parse(text: &str) -> Result<(Vec<f64>, Vec<f64>, Signal), InertiaError> {
    let t = Table::parse(text, &["t_s"], &["angle_rad", "rate_rad_s"])?;
    t.increasing("t_s")?;
    let time = t.required("t_s")?.to_vec();
    let (y, s) = match (t.column("angle_rad"), t.column("rate_rad_s")) {
        (Some(a), _) => (a.to_vec(), Signal::Angle),
        (None, Some(r)) => (r.to_vec(), Signal::Rate),
        (None, None) => {
            return Err(CsvError::MissingColumn {
                name: "angle_rad or rate_rad_s".into(),
                header: "t_s".into(),
            }
            .into())
        }
    };
    Ok((time, y, s))
}

/// Fits one swing.
pub fn identify(
    time_s: &[f64],
    y: &[f64],
    signal: Signal,
    geometry: Geometry,
) -> Result<InertiaResult, InertiaError> {
    geometry.check()?;
    let n = time_s.len().min(y.len());
    let t0 = time_s.first().copied().unwrap_or_default();
    let t: Vec<f64> = time_s.iter().take(n).map(|v| v - t0).collect();
    let y = y.get(..n).unwrap_or_default();
    if n < 8 {
        return Err(FitError::TooFewSamples {
            samples: n,
            parameters: 6,
        }
        .into());
    }

    // Stage 1: zero crossings about the mean.
    let mean = y.iter().sum::<f64>() / n as f64;
    let mut crossings = Vec::new();
    for i in 1..n {
        let (a, b) = (y[i - 1] - mean, y[i] - mean);
        if (a < 0.0) != (b < 0.0) && a != b {
            crossings.push(t[i - 1] + (t[i] - t[i - 1]) * a / (a - b));
        }
    }
    let (Some(first), Some(last)) = (crossings.first(), crossings.last()) else {
        return Err(InertiaError::NotOscillating { crossings: 0 });
    };
    if crossings.len() < 4 {
        return Err(InertiaError::NotOscillating {
            crossings: crossings.len(),
        });
    }
    let half_period = (last - first) / (crossings.len() - 1) as f64;
    let w_d0 = PI / half_period;

    // Stage 2: a damped sinusoid, linear in (c, a, b): start them by linear least squares.
    let amp0 = y.iter().map(|v| (v - mean).abs()).fold(0.0, f64::max);
    let start = SVector::<f64, 5>::new(mean, amp0, 0.0, 0.01 * w_d0, w_d0);
    // Phase: pick a and b from the first quarter period.
    let start = {
        let mut best = start;
        let mut best_cost = f64::INFINITY;
        for k in 0..8 {
            let ph = f64::from(k) * PI / 4.0;
            let s = SVector::<f64, 5>::new(mean, amp0 * ph.cos(), amp0 * ph.sin(), start[3], w_d0);
            let c: f64 = t
                .iter()
                .zip(y)
                .map(|(t, y)| (y - damped(&s, *t)).powi(2))
                .sum();
            if c < best_cost {
                best_cost = c;
                best = s;
            }
        }
        best
    };
    let lin = levenberg_marquardt(n, start, |p, out| {
        if p[4] <= 0.0 {
            return false;
        }
        for ((o, t), y) in out.iter_mut().zip(&t).zip(y) {
            *o = y - damped(p, *t);
        }
        true
    })?;
    let (c, a, b, sigma, w_d) = (
        lin.estimate[0],
        lin.estimate[1],
        lin.estimate[2],
        lin.estimate[3],
        lin.estimate[4],
    );
    let k_lin = w_d * w_d + sigma * sigma;
    // The state at t = 0 of the linear fit.
    let (theta0, rate0) = match signal {
        Signal::Angle => (a, -sigma * a + w_d * b),
        Signal::Rate => {
            // rate = e^(−σt)(a cos + b sin) is the derivative of e^(−σt)(a' cos + b' sin).
            let m = Matrix2::new(-sigma, w_d, -w_d, -sigma);
            let ab = m
                .try_inverse()
                .map(|mi| mi * Vector2::new(a, b))
                .ok_or(FitError::RankDeficient)?;
            (ab[0], a)
        }
    };

    // Stage 3: eq 6.1.
    let dh2 = (geometry.wire_separation_m / geometry.wire_length_m).powi(2);
    let duration = t.last().copied().unwrap_or_default();
    let start = SVector::<f64, 6>::new(k_lin, 0.0, 2.0 * sigma, theta0, rate0, c);
    let steps_needed = (duration * k_lin.sqrt() / (2.0 * PI) * 100.0) as usize + n;
    if steps_needed > MAX_STEPS {
        return Err(InertiaError::TooSparse {
            steps: steps_needed,
            max: MAX_STEPS,
        });
    }
    let mut sim = vec![0.0; n];
    let full = levenberg_marquardt(n, start, |p, out| {
        if !simulate(p, dh2, &t, signal, &mut sim) {
            return false;
        }
        for ((o, m), y) in out.iter_mut().zip(&sim).zip(y) {
            *o = y - m;
        }
        true
    })?;
    let k = full.estimate[0];
    if !(k.is_finite() && k > 0.0) {
        return Err(InertiaError::NoRestoringForce(k));
    }
    let stiffness = geometry.stiffness_nm();
    let inertia = stiffness / k;
    let rel_fit = full.standard_error(0) / k;
    let rel_geom2 = (geometry.mass_sigma_kg / geometry.mass_kg).powi(2)
        + (2.0 * geometry.wire_separation_sigma_m / geometry.wire_separation_m).powi(2)
        + (geometry.wire_length_sigma_m / geometry.wire_length_m).powi(2);
    let amplitude = full.estimate[3].hypot(full.estimate[4] / k.sqrt());
    Ok(InertiaResult {
        geometry,
        signal,
        samples: n,
        natural_frequency_rad_s: k.sqrt(),
        period_s: 2.0 * PI / k.sqrt(),
        inertia_kg_m2: inertia,
        inertia_sigma_kg_m2: inertia * (rel_fit * rel_fit + rel_geom2).sqrt(),
        inertia_fit_sigma_kg_m2: inertia * rel_fit,
        linear_inertia_kg_m2: stiffness / k_lin,
        quadratic_damping_per_rad: full.estimate[1],
        viscous_damping_per_s: full.estimate[2],
        amplitude_rad: amplitude,
        residual_rms: full.residual_variance.sqrt(),
    })
}

fn damped(p: &SVector<f64, 5>, t: f64) -> f64 {
    let (c, a, b, s, w) = (p[0], p[1], p[2], p[3], p[4]);
    c + (-s * t).exp() * (a * (w * t).cos() + b * (w * t).sin())
}

/// Eq 6.1's acceleration for `p = (ω_n², K/I, C/I, …)`.
fn accel(p: &SVector<f64, 6>, dh2: f64, theta: f64, rate: f64) -> f64 {
    let wire = (1.0 - 0.5 * dh2 * (1.0 - theta.cos())).max(1e-9).sqrt();
    -p[1] * rate * rate.abs() - p[2] * rate - p[0] * theta.sin() / wire
}

/// Integrates eq 6.1 from `(θ₀, θ̇₀) = (p[3], p[4])` at t[0] and writes the observed signal plus
/// the offset p[5] at each sample time. False if the parameters leave the model's domain.
fn simulate(p: &SVector<f64, 6>, dh2: f64, t: &[f64], signal: Signal, out: &mut [f64]) -> bool {
    let k = p[0];
    if !(k.is_finite() && k > 0.0) {
        return false;
    }
    let h_max = 2.0 * PI / k.sqrt() / 100.0;
    let mut x = Vector2::new(p[3], p[4]);
    let mut now = t.first().copied().unwrap_or_default();
    let f = |x: &Vector2<f64>| Vector2::new(x[1], accel(p, dh2, x[0], x[1]));
    for (o, &ti) in out.iter_mut().zip(t) {
        let span = ti - now;
        if span > 0.0 {
            let steps = (span / h_max).ceil().max(1.0);
            let h = span / steps;
            for _ in 0..steps as usize {
                let k1 = f(&x);
                let k2 = f(&(x + k1 * (h / 2.0)));
                let k3 = f(&(x + k2 * (h / 2.0)));
                let k4 = f(&(x + k3 * h));
                x += (k1 + k2 * 2.0 + k3 * 2.0 + k4) * (h / 6.0);
            }
            now = ti;
        }
        if !(x[0].is_finite() && x[1].is_finite()) {
            return false;
        }
        *o = p[5]
            + match signal {
                Signal::Angle => x[0],
                Signal::Rate => x[1],
            };
    }
    true
}

#[cfg(test)]
mod tests;
