//! Chapter 7's step experiments and §5.3.1's lift figures on the thesis profile and on
//! `cf2-realistic` (rotor drag, ground effect, motor spread), side by side: the figures of
//! `docs/sim.md`, "The realistic profile".
//!
//!     cargo run -p sim --release --example aero_report
//!
//! Prints one row per (profile, controller, axis) with rise time, overshoot, settling times,
//! final error and, if it left the bounds, when; then the lift at full thrust and 3.7 V.

use sim::firmware::thesis::{bypass_motor_commands, step_response, Axis, StepExperiment};
use sim::firmware::{ControllerType, FirmwareConfig, ThrustCompensation};
use sim::params::{AeroParams, CF2_REALISTIC, GRAVITY_M_S2, THESIS_240MAH};
use sim::powertrain::Powertrain;
use sim::rng::{Rng, Stream};
use sim::Profile;

/// The seed every row flies (chapter 7's set-up in docs/sim.md).
const SEED: u64 = 7;

fn opt(v: Option<f64>) -> String {
    v.map_or("—".to_owned(), |s| format!("{s:.2}"))
}

/// The lift (g) of the four motors at full base thrust through the C core at 3.7 V, with the
/// given powertrain's steady-state speeds and each rotor's own K_t.
fn lift_g(pt: &Powertrain, comp: ThrustCompensation) -> Result<f64, Box<dyn std::error::Error>> {
    let m = bypass_motor_commands(comp, u16::MAX, 3.7)?;
    let n: f64 = m
        .iter()
        .enumerate()
        .map(|(i, &c)| pt.rotor_thrust_n(i, pt.steady_state_speed_rad_s(c, 3.7)))
        .sum();
    Ok(n / GRAVITY_M_S2 * 1000.0)
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let sgsf = FirmwareConfig {
        controller: ControllerType::Sgsf,
        ..FirmwareConfig::default()
    };
    let rows: [(&str, FirmwareConfig, &[Axis]); 3] = [
        (
            "PID",
            FirmwareConfig::default(),
            &[Axis::X, Axis::Y, Axis::Z],
        ),
        ("SGSF as printed", sgsf, &[Axis::X, Axis::Y, Axis::Z]),
        (
            "SGSF x/y halved",
            sgsf.with_sgsf_xy_halved(),
            &[Axis::X, Axis::Y],
        ),
    ];
    println!("| profile | controller | axis | rise (s) | overshoot | settle ±2 % (s) | settle ±5 % (s) | final error | diverged at (s) |");
    println!("|---|---|---|---|---|---|---|---|---|");
    for profile in [THESIS_240MAH, CF2_REALISTIC] {
        for (name, fw, axes) in rows {
            for &axis in axes {
                let mut e = StepExperiment::new(fw, axis);
                e.world.seed = SEED;
                e.world.profile = profile;
                let r = step_response(&e)?;
                let m = r.metrics;
                let diverged = r.run.diverged_at_s.map(|t| t - r.t_step_s);
                println!(
                    "| {} | {name} | {} | {} | {:.0} % | {} | {} | {:.1} % | {} |",
                    profile.name,
                    axis.name(),
                    opt(m.rise_time_s),
                    m.overshoot * 100.0,
                    opt(m.settling_time_s),
                    opt(m.settling_time_5pct_s),
                    m.final_error * 100.0,
                    opt(diverged),
                );
            }
        }
    }
    // Which term does what: cf2-realistic's parts one at a time, and its drag doubled.
    println!();
    println!("| variant | controller | axis | rise (s) | overshoot | settle ±5 % (s) | final error | diverged at (s) |");
    println!("|---|---|---|---|---|---|---|---|");
    let aero = CF2_REALISTIC.aero.unwrap_or_default();
    let doubled = aero.rotor_drag.map(|mut d| {
        d.k_aero_kg_per_rad *= 2.0;
        d
    });
    let variants = [
        (
            "drag only",
            AeroParams {
                rotor_drag: aero.rotor_drag,
                ..AeroParams::default()
            },
        ),
        (
            "drag + ground effect",
            AeroParams {
                motor_variation: None,
                ..aero
            },
        ),
        (
            "motor spread only",
            AeroParams {
                motor_variation: aero.motor_variation,
                ..AeroParams::default()
            },
        ),
        (
            "drag ×2 only",
            AeroParams {
                rotor_drag: doubled,
                ..AeroParams::default()
            },
        ),
    ];
    let variants = variants.map(|(l, a)| {
        let p = Profile {
            aero: Some(a),
            ..CF2_REALISTIC
        };
        (l, p, false)
    });
    // The diagnostic of docs/sim.md: ideal IMU, attitude from the gyro alone (Mahony kp = ki = 0).
    let gyro_only = [("cf2-realistic, gyro-only attitude", CF2_REALISTIC, true)];
    for (label, profile, gyro) in variants.into_iter().chain(gyro_only) {
        for (name, fw, axes) in rows.iter().skip(1) {
            for &axis in axes.iter().filter(|a| **a != Axis::Z) {
                let fw = if gyro {
                    FirmwareConfig {
                        mahony_kp: 0.0,
                        mahony_ki: 0.0,
                        ..*fw
                    }
                } else {
                    *fw
                };
                let mut e = StepExperiment::new(fw, axis);
                e.world.seed = SEED;
                e.world.profile = profile;
                if gyro {
                    e.world.imu = sim::ImuConfig::ideal();
                }
                let r = step_response(&e)?;
                let m = r.metrics;
                println!(
                    "| {label} | {name} | {} | {} | {:.0} % | {} | {:.1} % | {} |",
                    axis.name(),
                    opt(m.rise_time_s),
                    m.overshoot * 100.0,
                    opt(m.settling_time_5pct_s),
                    m.final_error * 100.0,
                    opt(r.run.diverged_at_s.map(|t| t - r.t_step_s)),
                );
            }
        }
    }
    println!();
    println!("| profile | vehicle | stock remap (g) | eq 5.2 (g) |");
    println!("|---|---|---|---|");
    let nominal = |p: &Profile| Powertrain::new(p);
    for (label, p, pt) in [
        ("thesis-240mah", "nominal", nominal(&THESIS_240MAH)),
        ("cf2-realistic", "nominal", nominal(&CF2_REALISTIC)),
        (
            "cf2-realistic",
            "cf1 of seed 7",
            // The stream the world draws vehicle 1's motors from (paths start at 1).
            Powertrain::with_variation(
                &CF2_REALISTIC,
                &mut Rng::derived(SEED, &[1, Stream::Motors as u64]),
            ),
        ),
    ] {
        println!(
            "| {label} | {p} | {:.1} | {:.1} |",
            lift_g(&pt, ThrustCompensation::Stock)?,
            lift_g(&pt, ThrustCompensation::Scale)?
        );
    }
    let pt = Powertrain::with_variation(
        &CF2_REALISTIC,
        &mut Rng::derived(SEED, &[1, Stream::Motors as u64]),
    );
    let kt = pt
        .thrust_coeffs()
        .map(|k| k / THESIS_240MAH.rotor.thrust_coeff_n_per_rad2_s2);
    println!("\ncf1 of seed 7: K_t / nominal = {kt:.4?}");
    Ok(())
}
