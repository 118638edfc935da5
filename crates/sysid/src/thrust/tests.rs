use super::*;
use seedrng::Xoshiro256StarStar;
use sim::params::THESIS_240MAH;
use sim::powertrain::Powertrain;

/// The thesis's procedure (§6.4.1.3) on the simulator's own motor: 21 commands from 15 000 to
/// 65 000 at five supply voltages, each rotor run to steady state by the sim's DC-motor ODE,
/// then seeded noise on the speeds (σ 2 rad/s) and the load cell (σ 3 mN).
fn stand(profile: &sim::Profile, seed: u64) -> Vec<StandRow> {
    let pt = Powertrain::new(profile);
    let mut rng = Xoshiro256StarStar::from_seed(seed);
    let mut rows = Vec::new();
    for v in [3.2, 3.5, 3.7, 4.0, 4.2] {
        for i in 0..21 {
            let command = 15_000 + i * 2500;
            let mut w = 0.0;
            for _ in 0..4000 {
                w += 2e-4 * pt.rotor_acceleration(w, command, v);
            }
            let thrust = 4.0 * pt.thrust_n(w);
            rows.push(StandRow {
                command: f64::from(command),
                vbat_v: v,
                omega_rad_s: [0; 4].map(|_| w + 2.0 * rng.normal()),
                thrust_n: thrust + 0.003 * rng.normal(),
            });
        }
    }
    rows
}

#[test]
fn recovers_the_sims_rotor_constants_within_two_standard_errors() {
    let p = THESIS_240MAH;
    let rows = stand(&p, 11);
    assert_eq!(rows.len(), 105);
    let r = identify(&rows, &ThrustOptions::default()).unwrap();
    assert_eq!(r.drag_equations, 420);
    let kt = p.rotor.thrust_coeff_n_per_rad2_s2;
    let kd = p.rotor.drag_coeff_nm_per_rad2_s2;
    assert!(
        (r.thrust_coeff_n_per_rad2_s2 - kt).abs() < 2.0 * r.thrust_coeff_se,
        "K_t {:e} ± {:e}",
        r.thrust_coeff_n_per_rad2_s2,
        r.thrust_coeff_se
    );
    assert!(
        (r.drag_coeff_nm_per_rad2_s2 - kd).abs() < 2.0 * r.drag_coeff_se,
        "K_d {:e} ± {:e}",
        r.drag_coeff_nm_per_rad2_s2,
        r.drag_coeff_se
    );
    // The standard errors are sane: K_t's is the load cell's 3 mN over √Σx² (within 25 %),
    // and both are small but not zero.
    let sxx: f64 = rows
        .iter()
        .map(|r| r.omega_rad_s.iter().map(|w| w * w).sum::<f64>().powi(2))
        .sum();
    let expected = 0.003 / sxx.sqrt();
    assert!(
        (r.thrust_coeff_se / expected - 1.0).abs() < 0.25,
        "{:e}",
        r.thrust_coeff_se
    );
    assert!(r.drag_coeff_se > 0.0 && r.drag_coeff_se < 0.01 * kd);
    assert!((r.thrust_residual_rms_n - 0.003).abs() < 0.001);
}

#[test]
fn wrong_motor_constants_give_a_wrong_drag_constant() {
    let rows = stand(&THESIS_240MAH, 12);
    let wrong = ThrustOptions {
        winding_resistance_ohm: 1.3,
        ..ThrustOptions::default()
    };
    let r = identify(&rows, &wrong).unwrap();
    let kd = THESIS_240MAH.rotor.drag_coeff_nm_per_rad2_s2;
    assert!((r.drag_coeff_nm_per_rad2_s2 - kd).abs() > 10.0 * r.drag_coeff_se);
}

#[test]
fn a_load_cell_bias_is_found_with_the_offset() {
    let mut rows = stand(&THESIS_240MAH, 13);
    for r in &mut rows {
        r.thrust_n += 0.02;
    }
    let plain = identify(&rows, &ThrustOptions::default()).unwrap();
    let kt = THESIS_240MAH.rotor.thrust_coeff_n_per_rad2_s2;
    assert!((plain.thrust_coeff_n_per_rad2_s2 - kt).abs() > 2.0 * plain.thrust_coeff_se);
    let with = identify(
        &rows,
        &ThrustOptions {
            offset: true,
            ..ThrustOptions::default()
        },
    )
    .unwrap();
    assert!((with.thrust_coeff_n_per_rad2_s2 - kt).abs() < 2.0 * with.thrust_coeff_se);
    let off = with.thrust_offset_n.unwrap();
    assert!(
        (off - 0.02).abs() < 2.0 * with.thrust_offset_se.unwrap(),
        "{off}"
    );
}

#[test]
fn bad_rows_are_typed_errors() {
    let text = "command,vbat_v,omega1_rad_s,omega2_rad_s,omega3_rad_s,omega4_rad_s,thrust_n\n\
                30000,3.7,1000,1000,1000,1000,0.07\n";
    let rows = parse(text).unwrap();
    assert!(matches!(
        identify(&rows, &ThrustOptions::default()),
        Err(ThrustError::Thrust(FitError::TooFewSamples { .. }))
    ));
    let mut bad = rows.clone();
    bad[0].vbat_v = -1.0;
    assert!(matches!(
        identify(&bad, &ThrustOptions::default()),
        Err(ThrustError::Value {
            field: "vbat_v",
            ..
        })
    ));
    assert!(parse("command,thrust_n\n1,2\n").is_err());
}
