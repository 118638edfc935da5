//! The motor step of thesis §6.4.4 / figure 6.6: the rotor's time constant τ.
//!
//! The thesis read τ off the step as the time to cross "67 %" of the final value. Here a
//! first-order step `ω(t) = ω₀` before the step time t_s and
//! `ω(t) = ω₀ + Δ·(1 − e^(−(t − t_s)/τ))` after it is fitted to every sample by
//! Levenberg–Marquardt, for (ω₀, Δ, τ); the thesis has no dead time and none is fitted. The
//! crossing of 1 − 1/e ≈ 63.2 % of the fitted step (the definition of τ for a first-order lag)
//! is reported beside it. The static gain Δ/Δcommand is reported when the record has its
//! command.
//!
//! The thesis then took J_r = τ/(R_m·K_v·K_Q), which leaves the rotor drag out of the time
//! constant; [`crate::profile`] explains the choice it offers.

use crate::csv::{CsvError, Table};
use crate::fit::{levenberg_marquardt, FitError};
use core::f64::consts::E;
use nalgebra::SVector;
use serde::{Deserialize, Serialize};
use thiserror::Error;

/// Why a step record has no answer.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum MotorError {
    #[error(transparent)]
    Csv(#[from] CsvError),
    #[error(transparent)]
    Fit(#[from] FitError),
    #[error("no step time: give one, or a `command` column that changes")]
    NoStepTime,
    #[error("the step time {0} s is not inside the record")]
    StepOutside(f64),
    #[error("fewer than 5 samples after the step")]
    TooShort,
    #[error("the fitted time constant {0} s is not > 0")]
    BadTimeConstant(f64),
}

/// A motor step record.
#[derive(Debug, Clone, PartialEq)]
pub struct StepRecord {
    pub time_s: Vec<f64>,
    pub omega_rad_s: Vec<f64>,
    pub command: Option<Vec<f64>>,
}

/// The fitted step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MotorResult {
    pub samples: usize,
    pub step_time_s: f64,
    /// Record length before and after the step (s).
    pub pre_step_s: f64,
    pub post_step_s: f64,
    pub initial_rad_s: f64,
    pub final_rad_s: f64,
    pub time_constant_s: f64,
    pub time_constant_se: f64,
    /// The time from the step to the record's first crossing of 63.2 % of the fitted step (s).
    pub crossing_time_constant_s: Option<f64>,
    /// Δω / Δcommand (rad/s per command unit), if the record has its command.
    pub static_gain_rad_s_per_command: Option<f64>,
    pub residual_rms_rad_s: f64,
}

/// Reads a step CSV: `t_s`, `omega_rad_s`, and optionally `command`.
pub fn parse(text: &str) -> Result<StepRecord, MotorError> {
    let t = Table::parse(text, &["t_s", "omega_rad_s"], &["command"])?;
    t.increasing("t_s")?;
    Ok(StepRecord {
        time_s: t.required("t_s")?.to_vec(),
        omega_rad_s: t.required("omega_rad_s")?.to_vec(),
        command: t.column("command").map(<[f64]>::to_vec),
    })
}

/// Fits the step; `step_time_s` or else the first change of the command marks the step.
pub fn identify(rec: &StepRecord, step_time_s: Option<f64>) -> Result<MotorResult, MotorError> {
    let t = &rec.time_s;
    let w = &rec.omega_rad_s;
    let n = t.len().min(w.len());
    let (Some(&t_first), Some(&t_last)) = (t.first(), t.get(n.saturating_sub(1))) else {
        return Err(MotorError::TooShort);
    };
    let command_change = rec.command.as_ref().and_then(|c| {
        let c0 = *c.first()?;
        let i = c.iter().position(|v| *v != c0)?;
        Some((c0, *c.get(i)?, *t.get(i)?))
    });
    let ts = match (step_time_s, command_change) {
        (Some(s), _) => s,
        (None, Some((_, _, s))) => s,
        (None, None) => return Err(MotorError::NoStepTime),
    };
    if !(t_first..t_last).contains(&ts) {
        return Err(MotorError::StepOutside(ts));
    }
    let after: Vec<usize> = (0..n).filter(|&i| t[i] >= ts).collect();
    if after.len() < 5 {
        return Err(MotorError::TooShort);
    }
    let before: Vec<f64> = (0..n).filter(|&i| t[i] < ts).map(|i| w[i]).collect();
    let w0 = if before.is_empty() {
        w.first().copied().unwrap_or_default()
    } else {
        before.iter().sum::<f64>() / before.len() as f64
    };
    let tail = after.len() / 10 + 1;
    let w_end = after.iter().rev().take(tail).map(|&i| w[i]).sum::<f64>() / tail as f64;
    let guess_tau = crossing(t, w, ts, w0, w_end - w0).unwrap_or((t_last - ts) / 5.0);
    let start = SVector::<f64, 3>::new(w0, w_end - w0, guess_tau.max(1e-6));
    let fit = levenberg_marquardt(n, start, |p, out| {
        if p[2].is_nan() || p[2] <= 0.0 {
            return false;
        }
        for ((o, t), w) in out.iter_mut().zip(t).zip(w) {
            *o = w - step_model(p, *t - ts);
        }
        true
    })?;
    let (w0, dw, tau) = (fit.estimate[0], fit.estimate[1], fit.estimate[2]);
    if !(tau.is_finite() && tau > 0.0) {
        return Err(MotorError::BadTimeConstant(tau));
    }
    Ok(MotorResult {
        samples: n,
        step_time_s: ts,
        pre_step_s: ts - t_first,
        post_step_s: t_last - ts,
        initial_rad_s: w0,
        final_rad_s: w0 + dw,
        time_constant_s: tau,
        time_constant_se: fit.standard_error(2),
        crossing_time_constant_s: crossing(t, w, ts, w0, dw),
        static_gain_rad_s_per_command: command_change
            .filter(|(a, b, _)| a != b)
            .map(|(a, b, _)| dw / (b - a)),
        residual_rms_rad_s: fit.residual_variance.sqrt(),
    })
}

/// The first-order step at time `dt` after the step.
pub fn step_model(p: &SVector<f64, 3>, dt: f64) -> f64 {
    if dt < 0.0 {
        p[0]
    } else {
        p[0] + p[1] * (1.0 - (-dt / p[2]).exp())
    }
}

/// Time from the step to the first crossing of ω₀ + (1 − 1/e)·Δ, linearly interpolated.
fn crossing(t: &[f64], w: &[f64], ts: f64, w0: f64, dw: f64) -> Option<f64> {
    let level = w0 + (1.0 - 1.0 / E) * dw;
    let above = |v: f64| if dw >= 0.0 { v >= level } else { v <= level };
    let mut prev: Option<(f64, f64)> = None;
    for (&ti, &wi) in t.iter().zip(w).filter(|(ti, _)| **ti >= ts) {
        if above(wi) {
            return Some(match prev {
                Some((tp, wp)) if wi != wp => tp + (ti - tp) * (level - wp) / (wi - wp) - ts,
                _ => ti - ts,
            });
        }
        prev = Some((ti, wi));
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;
    use seedrng::Xoshiro256StarStar;

    fn record(tau: f64, noise: f64, seed: u64) -> StepRecord {
        let mut rng = Xoshiro256StarStar::from_seed(seed);
        let mut rec = StepRecord {
            time_s: vec![],
            omega_rad_s: vec![],
            command: Some(vec![]),
        };
        // 2 kHz for 0.1 s before and 0.5 s after a step at 0.1 s, 500 → 2400 rad/s.
        for i in 0..1200 {
            let t = f64::from(i) * 0.0005;
            let p = SVector::<f64, 3>::new(500.0, 1900.0, tau);
            rec.time_s.push(t);
            rec.omega_rad_s
                .push(step_model(&p, t - 0.1) + noise * rng.normal());
            if let Some(c) = rec.command.as_mut() {
                c.push(if t < 0.1 { 8000.0 } else { 60000.0 });
            }
        }
        rec
    }

    #[test]
    fn recovers_the_thesis_time_constant_within_five_percent() {
        let rec = record(0.0703, 30.0, 7);
        let r = identify(&rec, None).unwrap();
        let err = (r.time_constant_s - 0.0703) / 0.0703;
        assert!(err.abs() < 0.05, "tau {} ({err:.4})", r.time_constant_s);
        assert!((r.step_time_s - 0.1).abs() < 1e-12);
        assert!(r.time_constant_se > 0.0 && r.time_constant_se < 0.002);
        let gain = r.static_gain_rad_s_per_command.unwrap();
        assert!((gain - 1900.0 / 52000.0).abs() < 1e-3, "{gain}");
        // The thesis's reading, the first crossing, comes early under noise (here 30 rad/s).
        let c = r.crossing_time_constant_s.unwrap();
        assert!(c > 0.8 * 0.0703 && c < 1.02 * 0.0703, "crossing {c}");
        // A step time given 20 ms late is a different (wrong) answer.
        let late = identify(&rec, Some(0.12)).unwrap();
        assert!((late.time_constant_s - 0.0703).abs() > 0.01);
    }

    #[test]
    fn bad_records_are_typed_errors() {
        let mut rec = record(0.05, 0.0, 1);
        rec.command = None;
        assert_eq!(identify(&rec, None), Err(MotorError::NoStepTime));
        assert_eq!(identify(&rec, Some(5.0)), Err(MotorError::StepOutside(5.0)));
        assert!(parse("t_s,omega_rad_s\n0,1\n0,2\n").is_err());
    }
}
