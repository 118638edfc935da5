use super::*;
use crate::inertia::{Geometry as Pendulum, InertiaResult, Signal};
use seedrng::Xoshiro256StarStar;
use sim::params::{THESIS_240MAH, THESIS_NONE};
use sim::powertrain::Powertrain;
use sim::Vec3;

#[test]
fn a_built_in_profile_survives_the_file_round_trip() {
    for base in [THESIS_NONE, THESIS_240MAH] {
        let text = ProfileFile::from_sim(&base, "copy")
            .unwrap()
            .to_toml()
            .unwrap();
        let back = ProfileFile::load(&text).unwrap().to_sim().unwrap();
        assert_eq!(
            back,
            Profile {
                name: PROFILE_NAME,
                ..base
            }
        );
    }
    assert!(matches!(
        ProfileFile::from_sim(&sim::params::CF2X, "x"),
        Err(ProfileFileError::NotDcMotor(_))
    ));
}

#[test]
fn bad_files_are_typed_errors() {
    let good = ProfileFile::from_sim(&THESIS_240MAH, "lab")
        .unwrap()
        .to_toml()
        .unwrap();
    let typo = good.replace("mass_kg", "mas_kg");
    let e = ProfileFile::load(&typo).unwrap_err();
    assert!(
        matches!(&e, ProfileFileError::Parse { field: Some(f), .. } if f == "mas_kg"),
        "{e}"
    );
    let negative = good.replace("mass_kg = 0.0284", "mass_kg = -0.0284");
    assert_ne!(negative, good);
    let e = ProfileFile::load(&negative).unwrap_err();
    assert!(
        matches!(
            e,
            ProfileFileError::Invalid(InvalidProfile {
                field: "mass_kg",
                ..
            })
        ),
        "{e}"
    );
}

fn swing_result(axis_inertia: f64, mass_kg: f64) -> InertiaResult {
    InertiaResult {
        geometry: Pendulum {
            mass_kg,
            wire_separation_m: 0.0635,
            wire_length_m: 2.2225,
            mass_sigma_kg: 0.0,
            wire_separation_sigma_m: 0.0,
            wire_length_sigma_m: 0.0,
        },
        signal: Signal::Angle,
        samples: 1000,
        natural_frequency_rad_s: 2.7,
        period_s: 2.3,
        inertia_kg_m2: axis_inertia,
        inertia_sigma_kg_m2: 1e-8,
        inertia_fit_sigma_kg_m2: 1e-8,
        linear_inertia_kg_m2: axis_inertia,
        quadratic_damping_per_rad: 0.0,
        viscous_damping_per_s: 0.0,
        amplitude_rad: 0.3,
        residual_rms: 0.001,
    }
}

#[test]
fn identified_values_reach_the_sims_struct() {
    let r = Results {
        inertia: [
            Some(swing_result(1.5e-5, 0.030)),
            Some(swing_result(1.6e-5, 0.030)),
            Some(swing_result(2.8e-5, 0.030)),
        ],
        ..Results::default()
    };
    let f = combine(&THESIS_240MAH, "lab-cf7", &r).unwrap();
    let p = ProfileFile::load(&f.to_toml().unwrap())
        .unwrap()
        .to_sim()
        .unwrap();
    assert_eq!(p.mass_kg, 0.030);
    assert_eq!(p.inertia_kg_m2, Vec3::new(1.5e-5, 1.6e-5, 2.8e-5));
    assert_eq!(p.rotor, THESIS_240MAH.rotor);
    assert_eq!(p.power, THESIS_240MAH.power);
    // Different masses on different swings need an explicit mass.
    let mut bad = r.clone();
    bad.inertia[2] = Some(swing_result(2.8e-5, 0.031));
    assert_eq!(
        combine(&THESIS_240MAH, "x", &bad).unwrap_err(),
        ProfileError::MassDisagrees(0.030, 0.031)
    );
    bad.mass_kg = Some(0.0305);
    assert_eq!(combine(&THESIS_240MAH, "x", &bad).unwrap().mass_kg, 0.0305);
}

/// A step recorded on the sim's own DC motor (thesis constants, bench 3.7 V), from barely
/// spinning (command 8000) to near full speed (60 000), 2 kHz with σ 10 rad/s.
fn sim_step(profile: &Profile, seed: u64) -> StepRecord {
    let pt = Powertrain::new(profile);
    let mut rng = Xoshiro256StarStar::from_seed(seed);
    let mut w = 0.0;
    for _ in 0..20_000 {
        w += 1e-4 * pt.rotor_acceleration(w, 8000, 3.7);
    }
    let mut rec = StepRecord {
        time_s: vec![],
        omega_rad_s: vec![],
        command: Some(vec![]),
    };
    let h = 1e-5;
    for i in 0..1200 {
        let t = f64::from(i) * 0.0005;
        let cmd = if t < 0.1 { 8000 } else { 60_000 };
        rec.time_s.push(t);
        rec.omega_rad_s.push(w + 10.0 * rng.normal());
        if let Some(c) = rec.command.as_mut() {
            c.push(f64::from(cmd));
        }
        for _ in 0..50 {
            let k1 = pt.rotor_acceleration(w, cmd, 3.7);
            let k2 = pt.rotor_acceleration(w + h / 2.0 * k1, cmd, 3.7);
            let k3 = pt.rotor_acceleration(w + h / 2.0 * k2, cmd, 3.7);
            let k4 = pt.rotor_acceleration(w + h * k3, cmd, 3.7);
            w += h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4);
        }
    }
    rec
}

#[test]
fn the_step_rule_recovers_the_sims_rotor_inertia_and_the_thesis_rule_does_not() {
    let truth = THESIS_NONE.rotor.inertia_kg_m2;
    let m = motor::identify(&sim_step(&THESIS_NONE, 5), None).unwrap();
    // The thesis model's own motor answers this step much faster than table 6.2a's 0.0703 s.
    println!("tau of the sim's own step: {} s", m.time_constant_s);
    assert!(m.time_constant_s < 0.035, "tau {}", m.time_constant_s);
    let mut r = Results {
        motor: Some(m),
        ..Results::default()
    };
    let step = combine(&THESIS_NONE, "x", &r).unwrap().rotor.inertia_kg_m2;
    assert!((step / truth - 1.0).abs() < 0.02, "step rule J_r {step:e}");
    r.rotor_inertia = RotorInertiaRule::Thesis;
    let thesis = combine(&THESIS_NONE, "x", &r).unwrap().rotor.inertia_kg_m2;
    assert!(thesis / truth < 0.5, "thesis rule J_r {thesis:e}");
}
