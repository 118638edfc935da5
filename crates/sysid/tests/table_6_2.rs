//! Thesis table 6.2 (and 6.1) from the measurements the text prints.
//!
//! What the thesis gives besides the table: K_v's datasheet figure (14 000 rpm/V, §6.2), the
//! motor step's τ = 0.0703 s (§6.4.4), and the pendulum's geometry, D = 6.35 cm and
//! h = 222.25 cm (§6.3.2), with the masses of tables 6.2b–d. It prints neither the 105 thrust
//! stand points behind K_t and K_d (only figure 6.5's plot) nor the swings' periods, so those
//! rows cannot be recomputed; for I_xx and I_yy the test checks that the table, the geometry
//! and eq 6.3 agree through the tool (the period each printed inertia implies, swung and fitted,
//! gives the printed inertia back). The I_zz mounting's wire separation is not printed.

use std::f64::consts::PI;
use sysid::inertia::{identify, Geometry, Signal};
use sysid::motor::MotorResult;
use sysid::profile::{combine, Results, RotorInertiaRule};

/// Table 6.2a / 6.1, as printed.
const TABLE_KV: f64 = 1.4661e3;
const TABLE_JR: f64 = 2.9747e-8;

#[test]
fn kv_is_the_datasheets_14000_rpm_per_volt() {
    let kv = 14_000.0 * 2.0 * PI / 60.0;
    assert!((kv - TABLE_KV).abs() < 0.05, "{kv}");
}

fn step(tau: f64) -> MotorResult {
    MotorResult {
        samples: 1200,
        step_time_s: 0.1,
        pre_step_s: 0.1,
        post_step_s: 0.5,
        initial_rad_s: 520.0,
        final_rad_s: 2480.0,
        time_constant_s: tau,
        time_constant_se: 1e-4,
        crossing_time_constant_s: None,
        static_gain_rad_s_per_command: None,
        residual_rms_rad_s: 0.0,
    }
}

#[test]
fn rotor_inertia_from_the_measured_time_constant() {
    // §6.4.4: J_r = τ / (R_m K_v K_Q) with τ = 0.0703 s and table 6.1's constants.
    let r = Results {
        motor: Some(step(0.0703)),
        rotor_inertia: RotorInertiaRule::Thesis,
        ..Results::default()
    };
    let jr = combine(&sim::params::THESIS_240MAH, "t", &r)
        .unwrap()
        .rotor
        .inertia_kg_m2;
    // 2.9733e-8: 0.05 % under the table, whose J_r came from τ before rounding to 0.0703.
    assert!((jr / TABLE_JR - 1.0).abs() < 1e-3, "{jr:e}");

    // With the rotor drag the thesis's own model includes, the same step needs a J_r about
    // 2.6 times the table's (docs/sysid.md): the table's J_r makes the sim's motors faster
    // than the vehicle the thesis measured.
    let r = Results {
        rotor_inertia: RotorInertiaRule::Step,
        ..r
    };
    let matched = combine(&sim::params::THESIS_240MAH, "t", &r)
        .unwrap()
        .rotor
        .inertia_kg_m2;
    println!("step-matched J_r for tau = 0.0703 s: {matched:e}");
    assert!(
        matched / TABLE_JR > 2.0 && matched / TABLE_JR < 3.5,
        "{matched:e}"
    );
}

#[test]
fn printed_inertias_agree_with_the_printed_pendulum() {
    // (mass, I_xx, I_yy): tables 6.2b, 6.2c, 6.2d.
    let rows = [
        (0.0211, 1.310e-5, 1.290e-5),
        (0.0284, 1.329e-5, 1.333e-5),
        (0.0317, 1.433e-5, 1.473e-5),
    ];
    for (m, ixx, iyy) in rows {
        for i in [ixx, iyy] {
            let g = Geometry {
                mass_kg: m,
                wire_separation_m: 0.0635,
                wire_length_m: 2.2225,
                mass_sigma_kg: 0.0,
                wire_separation_sigma_m: 0.0,
                wire_length_sigma_m: 0.0,
            };
            // Eq 6.3 backwards: the period this inertia implies.
            let wn = (g.stiffness_nm() / i).sqrt();
            let period = 2.0 * PI / wn;
            assert!(period > 1.9 && period < 2.5, "{m} kg, {i:e}: T = {period}");
            // A small (0.02 rad) lightly damped swing at that period, 20 s at 100 Hz.
            let sigma = 0.01;
            let wd = (wn * wn - sigma * sigma).sqrt();
            let t: Vec<f64> = (0..2000).map(|k| f64::from(k) * 0.01).collect();
            let y: Vec<f64> = t
                .iter()
                .map(|t| 0.02 * (-sigma * t).exp() * (wd * t).cos())
                .collect();
            let r = identify(&t, &y, Signal::Angle, g).unwrap();
            assert!(
                (r.inertia_kg_m2 / i - 1.0).abs() < 2e-3,
                "{:e} vs {i:e}",
                r.inertia_kg_m2
            );
        }
    }
}
