//! The profile file: what the identification found, in the form of the simulator's vehicle
//! parameters (`sim::params::Profile`), as TOML. [`ProfileFile::load`] reads one back and
//! [`ProfileFile::to_sim`] turns it into the sim's struct, checked by the sim's own
//! `Profile::validate`.
//!
//! [`combine`] builds a file from a built-in base profile (for what a bench does not measure:
//! rotor geometry, command limits, the power source) and the results of the other steps.
//!
//! # The rotor inertia J_r
//! The sim's DC motor needs J_r, not τ. The thesis took J_r = τ/(R_m·K_v·K_Q)
//! ([`RotorInertiaRule::Thesis`]), which is the time constant of the motor with the rotor's drag
//! left out. In the thesis's own model the drag speeds the response up: with table 6.2a's J_r
//! the sim answers a step from barely spinning to near full speed in about 0.028 s, not the
//! 0.0703 s measured. [`RotorInertiaRule::Step`] (the default) instead chooses the J_r for which
//! the sim's DC motor, with the identified K_d and motor constants, run over the recorded step
//! (same start and final speeds, same window and sample count) and fitted the same way, gives
//! the measured τ. The motor ODE's time scales with J_r, so one simulation fixes it.

use crate::motor::{self, MotorResult, StepRecord};
use crate::{inertia::InertiaResult, thrust::ThrustResult};
use sim::params::{DcMotorParams, InvalidProfile, Profile};
pub use sim::profile_file::{
    CommandsFile, Estimate, GeometryFile, Identified, InertiaFile, MotorFile, PowerFile,
    ProfileFile, ProfileFileError, RotorFile, RotorInertiaRule, PROFILE_NAME,
};
use thiserror::Error;

/// The most samples the J_r step simulation takes.
pub const MAX_STEP_SAMPLES: usize = 200_000;

/// Why a profile cannot be made, read or converted.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum ProfileError {
    #[error("profile file: {0}")]
    File(#[from] ProfileFileError),
    #[error("the sim refuses this profile: {0}")]
    Invalid(#[from] InvalidProfile),
    #[error("the inertia results were measured with different masses ({0} kg and {1} kg): give the mass")]
    MassDisagrees(f64, f64),
    #[error("the J_r step simulation failed: {0}")]
    Step(#[from] motor::MotorError),
}

/// What [`combine`] puts together.
#[derive(Debug, Clone, Default)]
pub struct Results {
    /// Overrides the mass (else the inertia results' mass, else the base's).
    pub mass_kg: Option<f64>,
    /// Inertia about x, y, z.
    pub inertia: [Option<InertiaResult>; 3],
    pub thrust: Option<ThrustResult>,
    pub motor: Option<MotorResult>,
    pub rotor_inertia: RotorInertiaRule,
}

/// A profile file: `base` with whatever `results` identified in its place.
pub fn combine(base: &Profile, name: &str, r: &Results) -> Result<ProfileFile, ProfileError> {
    let mut f = ProfileFile::from_sim(base, name)?;
    f.identified.base = Some(base.name.to_owned());
    let mut masses = r.inertia.iter().flatten().map(|i| i.geometry.mass_kg);
    let from_inertia = masses.next();
    if let Some(m0) = from_inertia {
        if let Some(m1) = masses.find(|m| (m - m0).abs() > 1e-12 * m0) {
            if r.mass_kg.is_none() {
                return Err(ProfileError::MassDisagrees(m0, m1));
            }
        }
    }
    if let Some(m) = r.mass_kg.or(from_inertia) {
        f.mass_kg = m;
    }
    let est = |v, se| {
        Some(Estimate {
            value: v,
            standard_error: se,
        })
    };
    let [x, y, z] = &r.inertia;
    if let Some(i) = x {
        f.inertia.xx_kg_m2 = i.inertia_kg_m2;
        f.identified.inertia_xx_kg_m2 = est(i.inertia_kg_m2, i.inertia_sigma_kg_m2);
    }
    if let Some(i) = y {
        f.inertia.yy_kg_m2 = i.inertia_kg_m2;
        f.identified.inertia_yy_kg_m2 = est(i.inertia_kg_m2, i.inertia_sigma_kg_m2);
    }
    if let Some(i) = z {
        f.inertia.zz_kg_m2 = i.inertia_kg_m2;
        f.identified.inertia_zz_kg_m2 = est(i.inertia_kg_m2, i.inertia_sigma_kg_m2);
    }
    if let Some(t) = &r.thrust {
        f.rotor.thrust_coeff_n_per_rad2_s2 = t.thrust_coeff_n_per_rad2_s2;
        f.rotor.drag_coeff_nm_per_rad2_s2 = t.drag_coeff_nm_per_rad2_s2;
        f.identified.thrust_coeff_n_per_rad2_s2 =
            est(t.thrust_coeff_n_per_rad2_s2, t.thrust_coeff_se);
        f.identified.drag_coeff_nm_per_rad2_s2 = est(t.drag_coeff_nm_per_rad2_s2, t.drag_coeff_se);
        let o = &t.options;
        f.motor = MotorFile::Dc {
            kv_rad_per_v_s: o.kv_rad_per_v_s,
            kq_a_per_nm: o.kq_a_per_nm,
            winding_resistance_ohm: o.winding_resistance_ohm,
            no_load_current_a: o.no_load_current_a,
        };
    }
    if let Some(m) = &r.motor {
        let MotorFile::Dc {
            kv_rad_per_v_s,
            kq_a_per_nm,
            winding_resistance_ohm,
            no_load_current_a,
        } = f.motor;
        let motor = DcMotorParams {
            kv_rad_per_v_s,
            kq_a_per_nm,
            winding_resistance_ohm,
            no_load_current_a,
        };
        let thesis_jr = m.time_constant_s / motor.electromechanical_time_constant_s(1.0);
        f.rotor.inertia_kg_m2 = match r.rotor_inertia {
            RotorInertiaRule::Thesis => thesis_jr,
            RotorInertiaRule::Step => {
                step_matched_inertia(m, &motor, f.rotor.drag_coeff_nm_per_rad2_s2, thesis_jr)?
            }
        };
        f.identified.motor_time_constant_s = est(m.time_constant_s, m.time_constant_se);
        f.identified.rotor_inertia_rule = Some(r.rotor_inertia);
    }
    f.to_sim()?;
    Ok(f)
}

/// [`RotorInertiaRule::Step`]: simulate the DC motor (`J·ω̇ = (v − ω/K_v)/(R_m·K_Q) − i_f/K_Q −
/// K_d·ω²`, the sim's ODE above zero speed) at `j_ref` from the record's initial speed under the
/// drive whose steady state is its final speed, fit it like the record, and scale.
fn step_matched_inertia(
    m: &MotorResult,
    motor: &DcMotorParams,
    kd: f64,
    j_ref: f64,
) -> Result<f64, ProfileError> {
    let rk = motor.winding_resistance_ohm * motor.kq_a_per_nm;
    let (w0, w1) = (m.initial_rad_s.max(0.0), m.final_rad_s.max(0.0));
    let drive = rk * (kd * w1 * w1 + motor.no_load_current_a / motor.kq_a_per_nm)
        + w1 / motor.kv_rad_per_v_s;
    let acc = |w: f64| {
        (((drive - w / motor.kv_rad_per_v_s) / rk).max(0.0)
            - motor.no_load_current_a / motor.kq_a_per_nm
            - kd * w * w)
            / j_ref
    };
    let n = m.samples.clamp(16, MAX_STEP_SAMPLES);
    let span = m.pre_step_s + m.post_step_s;
    let dt = span / (n - 1) as f64;
    let sub = ((dt / (m.time_constant_s / 200.0)).ceil() as usize).clamp(1, 1000);
    let h = dt / sub as f64;
    let mut rec = StepRecord {
        time_s: Vec::with_capacity(n),
        omega_rad_s: Vec::with_capacity(n),
        command: None,
    };
    let mut w = w0;
    for i in 0..n {
        let t = i as f64 * dt;
        rec.time_s.push(t);
        rec.omega_rad_s.push(w);
        if t + dt > m.pre_step_s {
            for k in 0..sub {
                if t + (k as f64) * h < m.pre_step_s {
                    continue;
                }
                let k1 = acc(w);
                let k2 = acc(w + h / 2.0 * k1);
                let k3 = acc(w + h / 2.0 * k2);
                let k4 = acc(w + h * k3);
                w += h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4);
            }
        }
    }
    let fit = motor::identify(&rec, Some(m.pre_step_s))?;
    Ok(j_ref * m.time_constant_s / fit.time_constant_s)
}

#[cfg(test)]
mod tests;
