//! The thrust stand of thesis §6.4.2–6.4.3: the rotor thrust constant K_t and drag constant
//! K_d by closed-form least squares, `x = (AᵀA)⁻¹Aᵀb`, with standard errors `√(s²(AᵀA)⁻¹)`.
//!
//! - K_t: each row is one operating point with all four motors at one command; the load cell
//!   reads the four rotors' thrust together, so `T = K_t·Σᵢωᵢ²` (one equation per row; with
//!   [`ThrustOptions::offset`] a constant load-cell bias is fitted beside it).
//! - K_d: the stand measures no torque. As the thesis does, K_d comes from each rotor's
//!   steady-state torque balance (eq 6.4, K_Q read as an inverse torque constant):
//!   `(u·V_b − ω/K_v)/(R_m·K_Q) − i_f/K_Q = K_d·ω²`, one equation per rotor per row, with
//!   `u = command / full_scale`. A rotor at ω = 0 is held by friction, not in balance, and is
//!   left out of this fit.

use crate::csv::{CsvError, Table};
use crate::fit::{least_squares, FitError};
use nalgebra::{DMatrix, DVector};
use serde::{Deserialize, Serialize};
use sim::params::DcMotorParams;
use thiserror::Error;

/// The columns of a thrust-stand CSV.
pub const COLUMNS: [&str; 7] = [
    "command",
    "vbat_v",
    "omega1_rad_s",
    "omega2_rad_s",
    "omega3_rad_s",
    "omega4_rad_s",
    "thrust_n",
];

/// The motor constants eq 6.4 needs (table 6.1 by default) and the command scale.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ThrustOptions {
    pub kv_rad_per_v_s: f64,
    pub kq_a_per_nm: f64,
    pub winding_resistance_ohm: f64,
    pub no_load_current_a: f64,
    /// P_⊤: duty = command / full_scale (table 6.2a: 65 536).
    pub full_scale: f64,
    /// Fit a constant thrust offset (N) beside K_t; the thesis fits none.
    pub offset: bool,
}

impl Default for ThrustOptions {
    fn default() -> Self {
        let m = sim::params::THESIS_MOTOR;
        Self {
            kv_rad_per_v_s: m.kv_rad_per_v_s,
            kq_a_per_nm: m.kq_a_per_nm,
            winding_resistance_ohm: m.winding_resistance_ohm,
            no_load_current_a: m.no_load_current_a,
            full_scale: f64::from(sim::params::THESIS_COMMANDS.full_scale),
            offset: false,
        }
    }
}

impl ThrustOptions {
    /// The motor constants as the sim takes them.
    pub fn motor(&self) -> DcMotorParams {
        DcMotorParams {
            kv_rad_per_v_s: self.kv_rad_per_v_s,
            kq_a_per_nm: self.kq_a_per_nm,
            winding_resistance_ohm: self.winding_resistance_ohm,
            no_load_current_a: self.no_load_current_a,
        }
    }
}

/// Why a thrust-stand record has no answer.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum ThrustError {
    #[error(transparent)]
    Csv(#[from] CsvError),
    #[error("K_t: {0}")]
    Thrust(FitError),
    #[error("K_d: {0}")]
    Drag(FitError),
    #[error("line {row} (data row): {field} = {value} is out of range ({expected})")]
    Value {
        row: usize,
        field: &'static str,
        value: f64,
        expected: &'static str,
    },
    #[error("option {field} = {value} must be finite and > 0")]
    Option { field: &'static str, value: f64 },
}

/// One operating point of the stand.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StandRow {
    pub command: f64,
    pub vbat_v: f64,
    pub omega_rad_s: [f64; 4],
    pub thrust_n: f64,
}

/// K_t and K_d with their standard errors.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ThrustResult {
    pub options: ThrustOptions,
    /// Operating points (K_t equations) and rotor equations used for K_d.
    pub rows: usize,
    pub drag_equations: usize,
    pub thrust_coeff_n_per_rad2_s2: f64,
    pub thrust_coeff_se: f64,
    /// The fitted load-cell offset (N), if asked for.
    pub thrust_offset_n: Option<f64>,
    pub thrust_offset_se: Option<f64>,
    /// RMS of the thrust residuals (N).
    pub thrust_residual_rms_n: f64,
    pub drag_coeff_nm_per_rad2_s2: f64,
    pub drag_coeff_se: f64,
    /// RMS of the torque residuals (N·m).
    pub drag_residual_rms_nm: f64,
}

/// Reads a thrust-stand CSV.
pub fn parse(text: &str) -> Result<Vec<StandRow>, ThrustError> {
    let t = Table::parse(text, &COLUMNS, &[])?;
    let c = |n: &str| t.required(n);
    let (cmd, v, t_n) = (c("command")?, c("vbat_v")?, c("thrust_n")?);
    let w = [
        c("omega1_rad_s")?,
        c("omega2_rad_s")?,
        c("omega3_rad_s")?,
        c("omega4_rad_s")?,
    ];
    let mut rows = Vec::with_capacity(t.len());
    for i in 0..t.len() {
        let get = |col: &[f64]| col.get(i).copied().unwrap_or_default();
        rows.push(StandRow {
            command: get(cmd),
            vbat_v: get(v),
            omega_rad_s: w.map(get),
            thrust_n: get(t_n),
        });
    }
    Ok(rows)
}

/// Fits K_t and K_d.
pub fn identify(rows: &[StandRow], o: &ThrustOptions) -> Result<ThrustResult, ThrustError> {
    for (field, value) in [
        ("kv_rad_per_v_s", o.kv_rad_per_v_s),
        ("kq_a_per_nm", o.kq_a_per_nm),
        ("winding_resistance_ohm", o.winding_resistance_ohm),
        ("full_scale", o.full_scale),
    ] {
        if !(value.is_finite() && value > 0.0) {
            return Err(ThrustError::Option { field, value });
        }
    }
    if !(o.no_load_current_a.is_finite() && o.no_load_current_a >= 0.0) {
        return Err(ThrustError::Option {
            field: "no_load_current_a",
            value: o.no_load_current_a,
        });
    }
    for (i, r) in rows.iter().enumerate() {
        let bad = |field, value, expected| ThrustError::Value {
            row: i + 1,
            field,
            value,
            expected,
        };
        if !(0.0..=o.full_scale).contains(&r.command) {
            return Err(bad("command", r.command, "0 ..= full_scale"));
        }
        if r.vbat_v <= 0.0 {
            return Err(bad("vbat_v", r.vbat_v, "> 0"));
        }
        if let Some(w) = r.omega_rad_s.iter().find(|w| **w < 0.0) {
            return Err(bad("omega_rad_s", *w, ">= 0"));
        }
    }

    // K_t (and the offset): one equation per operating point.
    let p = if o.offset { 2 } else { 1 };
    let a = DMatrix::from_fn(rows.len(), p, |i, j| match (rows.get(i), j) {
        (Some(r), 0) => r.omega_rad_s.iter().map(|w| w * w).sum(),
        _ => 1.0,
    });
    let b = DVector::from_iterator(rows.len(), rows.iter().map(|r| r.thrust_n));
    let kt = least_squares(&a, &b).map_err(ThrustError::Thrust)?;

    // K_d: eq 6.4, one equation per spinning rotor per operating point.
    let mut x = Vec::with_capacity(rows.len() * 4);
    let mut y = Vec::with_capacity(rows.len() * 4);
    let rk = o.winding_resistance_ohm * o.kq_a_per_nm;
    for r in rows {
        let u = r.command / o.full_scale;
        for &w in r.omega_rad_s.iter().filter(|w| **w > 0.0) {
            x.push(w * w);
            y.push(
                (u * r.vbat_v - w / o.kv_rad_per_v_s) / rk - o.no_load_current_a / o.kq_a_per_nm,
            );
        }
    }
    let kd = least_squares(
        &DMatrix::from_column_slice(x.len(), 1, &x),
        &DVector::from_vec(y),
    )
    .map_err(ThrustError::Drag)?;

    Ok(ThrustResult {
        options: *o,
        rows: rows.len(),
        drag_equations: x.len(),
        thrust_coeff_n_per_rad2_s2: kt.estimate[0],
        thrust_coeff_se: kt.standard_error(0),
        thrust_offset_n: o.offset.then(|| kt.estimate[1]),
        thrust_offset_se: o.offset.then(|| kt.standard_error(1)),
        thrust_residual_rms_n: kt.residual_variance.sqrt(),
        drag_coeff_nm_per_rad2_s2: kd.estimate[0],
        drag_coeff_se: kd.standard_error(0),
        drag_residual_rms_nm: kd.residual_variance.sqrt(),
    })
}

#[cfg(test)]
mod tests;
