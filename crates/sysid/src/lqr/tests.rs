// Matrix checks read clearer with (row, column) indices than with iterators.
#![allow(clippy::needless_range_loop)]

use super::*;
use sim::params::{CF2X, CF2_REALISTIC, THESIS_240MAH, THESIS_380MAH};
use sim::powertrain::Powertrain;
use sim::rigid_body::{eq36_derivative, MassProperties};
use sim::{QuatExt, State12};

fn thesis_model() -> LinearModel {
    linearise(&THESIS_240MAH, &OperatingPoint::for_profile(&THESIS_240MAH)).unwrap()
}

fn default_weights() -> Weights {
    weights_from_text(DEFAULT_Q, DEFAULT_R).unwrap()
}

/// The sim's own model, eq 3.6 in Euler angles with the powertrain's wrench and, for a profile
/// with it, the rotor drag of `sim::aero` (the same function the vehicle's RK4 stages call), at
/// motor commands `m` (each motor at its steady-state speed for its command, as the design
/// assumes).
fn sim_derivative(p: &Profile, s: &State12, m: [f64; 4], battery_v: f64) -> [f64; 12] {
    let pt = Powertrain::new(p);
    // The steady-state speed of a non-integer command, by linear interpolation between the
    // integer commands the sim takes (the map is smooth: its curvature over one unit is far
    // below what this test resolves).
    let omega = m.map(|c| {
        let lo = c.floor();
        let f = c - lo;
        let w0 = pt.steady_state_speed_rad_s(lo as u16, battery_v);
        let w1 = pt.steady_state_speed_rad_s(lo as u16 + 1, battery_v);
        w0 + f * (w1 - w0)
    });
    let (thrust, torque) = pt.wrench(&omega);
    let drag = p
        .aero
        .and_then(|a| sim::aero::Aero::new(&a, &p.geometry))
        .map_or(sim::Vec3::zeros(), |a| {
            a.drag_force_body_n(&omega, sim::Vec3::new(s.u, s.v, s.w))
        });
    let mass = MassProperties {
        mass_kg: p.mass_kg,
        inertia_kg_m2: p.inertia_kg_m2,
    };
    let q = sim::Quat::from_euler(s.phi, s.theta, s.psi);
    let force = thrust + drag + sim::rigid_body::gravity_body_n(q, p.mass_kg, GRAVITY_M_S2);
    eq36_derivative(s, &mass, force, torque).to_array()
}

fn state_from(v: &[f64; 12]) -> State12 {
    State12 {
        u: v[0],
        v: v[1],
        w: v[2],
        p: v[3],
        q: v[4],
        r: v[5],
        x: v[6],
        y: v[7],
        z: v[8],
        phi: v[9],
        theta: v[10],
        psi: v[11],
    }
}

fn check_against_sim(p: &Profile, op: &OperatingPoint) {
    let model = linearise(p, op).unwrap();
    let h = model.hover;
    let mix = |u: [f64; 4]| -> [f64; 4] {
        let t = h.thrust_scale * (h.base_thrust + u[0]);
        [
            t - 0.5 * u[1] + 0.5 * u[2] + u[3],
            t - 0.5 * u[1] - 0.5 * u[2] - u[3],
            t + 0.5 * u[1] - 0.5 * u[2] + u[3],
            t + 0.5 * u[1] + 0.5 * u[2] - u[3],
        ]
    };
    let zero = [0.0; 12];
    // At hover the sim's derivative vanishes.
    let d0 = sim_derivative(p, &state_from(&zero), mix([0.0; 4]), h.battery_v);
    for v in d0 {
        assert!(v.abs() < 1e-6, "hover is not an equilibrium: {d0:?}");
    }
    // B: central differences over ±50 command units.
    let du = 50.0;
    for j in 0..INPUTS {
        let mut up = [0.0; 4];
        let mut dn = [0.0; 4];
        up[j] = du;
        dn[j] = -du;
        let fu = sim_derivative(p, &state_from(&zero), mix(up), h.battery_v);
        let fd = sim_derivative(p, &state_from(&zero), mix(dn), h.battery_v);
        for i in 0..STATES {
            let fdiff = (fu[i] - fd[i]) / (2.0 * du);
            let b = model.b[(i, j)];
            let scale = model.b.column(j).amax();
            assert!(
                (fdiff - b).abs() <= 1e-4 * scale,
                "{} B({}, {}) = {b:e}, the sim gives {fdiff:e}",
                p.name,
                STATE_NAMES[i],
                INPUT_NAMES[j]
            );
        }
    }
    // A: central differences over ±1e-6 in each state.
    let dx = 1e-6;
    for j in 0..STATES {
        let mut up = zero;
        let mut dn = zero;
        up[j] = dx;
        dn[j] = -dx;
        let fu = sim_derivative(p, &state_from(&up), mix([0.0; 4]), h.battery_v);
        let fd = sim_derivative(p, &state_from(&dn), mix([0.0; 4]), h.battery_v);
        for i in 0..STATES {
            let fdiff = (fu[i] - fd[i]) / (2.0 * dx);
            assert!(
                (fdiff - model.a[(i, j)]).abs() < 1e-6,
                "A({}, {}) = {}, the sim gives {fdiff}",
                STATE_NAMES[i],
                STATE_NAMES[j],
                model.a[(i, j)]
            );
        }
    }
}

#[test]
fn the_linear_model_is_the_sims_model_differentiated() {
    check_against_sim(&THESIS_240MAH, &OperatingPoint::for_profile(&THESIS_240MAH));
    check_against_sim(
        &THESIS_380MAH,
        &OperatingPoint {
            battery_v: 3.9,
            compensation: Compensation::None,
        },
    );
    check_against_sim(&CF2X, &OperatingPoint::for_profile(&CF2X));
    check_against_sim(&CF2_REALISTIC, &OperatingPoint::for_profile(&CF2_REALISTIC));
}

#[test]
fn rotor_drag_is_a_damping_on_the_body_velocity_and_nothing_else() {
    let op = OperatingPoint::for_profile(&CF2_REALISTIC);
    let real = linearise(&CF2_REALISTIC, &op).unwrap();
    let bare = linearise(&THESIS_240MAH, &op).unwrap();
    // cf2-realistic is thesis-240mah plus its aero terms: only A's velocity diagonal differs.
    assert_eq!(real.b, bare.b);
    assert_eq!(bare.hover.drag_per_s, [0.0; 3]);
    let mut diff = real.a - bare.a;
    let d = diff.fixed_view::<3, 3>(0, 0).diagonal();
    // 0.26 /s sideways (params.rs's figure), 0.29 /s vertically: K_aero·4ω_h/m.
    assert!((d[0] + 0.2583).abs() < 1e-4 && d[0] == d[1], "{d}");
    assert!((d[2] + 0.2901).abs() < 1e-4, "{d}");
    assert_eq!(real.hover.drag_per_s, [d[0], d[1], d[2]]);
    diff.fixed_view_mut::<3, 3>(0, 0).fill_diagonal(0.0);
    assert_eq!(diff, StateMatrix::zeros());
    // The drag-aware design is a different gain, and still stabilises.
    let w = default_weights();
    let (dr, db) = (design(&real, &w).unwrap(), design(&bare, &w).unwrap());
    assert!(dr.slowest_decay_per_s() < 0.0);
    assert!((dr.gain - db.gain).amax() > 1e-3 * db.gain.amax());
}

#[test]
fn the_model_has_the_structure_and_size_of_thesis_eq_7_6() {
    let m = thesis_model();
    // (7.6): u̇ = −9.81 θ, v̇ = 9.81 φ, pure integrators elsewhere.
    assert_eq!(m.a[(0, 10)], -9.81);
    assert_eq!(m.a[(1, 9)], 9.81);
    let nonzero_a = m.a.iter().filter(|v| **v != 0.0).count();
    assert_eq!(nonzero_a, 8);
    // B: u_T only on w, u_A only on p, u_E only on q, u_R only on r, as (7.6).
    for i in 0..STATES {
        for j in 0..INPUTS {
            let expected = matches!((i, j), (2, 0) | (3, 1) | (4, 2) | (5, 3));
            assert_eq!(
                m.b[(i, j)].abs() > 1e-12,
                expected,
                "B({}, {}) = {}",
                STATE_NAMES[i],
                INPUT_NAMES[j],
                m.b[(i, j)]
            );
        }
    }
    // The printed values are −0.0003, 0.0092, 0.0091, 0.0029: the same signs and sizes (the
    // thesis did not say at what voltage or speed it linearised; here 3.7 V with eq 5.2).
    let printed = [-0.0003, 0.0092, 0.0091, 0.0029];
    for (j, p) in printed.iter().enumerate() {
        let b = m.b[(2 + j, j)];
        assert!(
            b * p > 0.0 && (b / p) > 0.8 && (b / p) < 1.3,
            "{j}: {b} vs {p}"
        );
    }
    assert!((m.b[(2, 0)] + 3.13e-4).abs() < 0.01e-4, "{}", m.b[(2, 0)]);
    // Hover: table 6.2's 1997.9 rad/s.
    assert!((m.hover.rotor_speed_rad_s - 1997.9).abs() < 0.1);
}

#[test]
fn the_default_design_solves_the_riccati_equation_and_stabilises() {
    let m = thesis_model();
    let d = design(&m, &default_weights()).unwrap();
    assert_eq!(d.integrated, vec![6, 7, 8, 11]);
    // The residual, recomputed here from the returned X.
    let g = &d.b * d.r.clone().try_inverse().unwrap() * d.b.transpose();
    let res = d.a.transpose() * &d.solution.x + &d.solution.x * &d.a
        - &d.solution.x * &g * &d.solution.x
        + &d.q;
    let rel = res.norm() / (d.solution.x.norm() * d.a.norm() + d.q.norm());
    assert!(rel < 1e-12, "relative residual {rel:e}");
    assert!(d.solution.residual < 1e-12, "{:e}", d.solution.residual);
    // X symmetric positive definite.
    assert!((&d.solution.x - d.solution.x.transpose()).amax() <= 1e-12 * d.solution.x.amax());
    assert!(d.solution.x.clone().cholesky().is_some());
    // Every closed-loop eigenvalue in the open left half-plane, recomputed from K.
    let k = &d.solution.k;
    let closed = &d.a - &d.b * k;
    for (re, im) in riccati::eigenvalues(&closed) {
        assert!(re < -1e-3, "closed-loop eigenvalue {re} + {im}i");
    }
    assert!(d.slowest_decay_per_s() < 0.0);
    // Well below the SGSF's 500 Hz.
    assert!(d.fastest_pole_rad_s() < 50.0, "{}", d.fastest_pole_rad_s());
    // K is the LQR's: the optimal cost gradient condition RK = BᵀX.
    let lhs = &d.r * k;
    let rhs = d.b.transpose() * &d.solution.x;
    assert!((lhs - &rhs).amax() <= 1e-12 * rhs.amax());
}

#[test]
fn the_gain_has_the_saw_tooth_of_section_7_2_3_and_the_firmwares_signs() {
    let d = design(&thesis_model(), &default_weights()).unwrap();
    let k = &d.gain;
    let scale = k.amax();
    // Which columns each input may use: §7.2.3's pattern, plus the integrators.
    let allowed: [&[usize]; 4] = [
        &[2, 8, 12 + 8],
        &[1, 3, 7, 9, 12 + 7],
        &[0, 4, 6, 10, 12 + 6],
        &[5, 11, 12 + 11],
    ];
    for (row, cols) in allowed.iter().enumerate() {
        for col in 0..SGSF_COLS {
            let v = k[(row, col)];
            if cols.contains(&col) {
                assert!(
                    v.abs() > 1e-6 * scale,
                    "K({row}, {col}) = {v} should not be 0"
                );
            } else {
                assert!(v.abs() <= 1e-9 * scale, "K({row}, {col}) = {v} should be 0");
            }
        }
    }
    // The thesis's K_s signs (u = −K(s − r)): z → u_T negative (z down: below the setpoint,
    // more thrust); y → u_A positive; x → u_E negative; ψ → u_R positive. The integrators
    // carry the opposite sign of their state (ξ_i = ∫(r − s)), as the firmware's defaults.
    assert!(k[(0, 8)] < 0.0 && k[(0, 2)] < 0.0 && k[(0, 20)] > 0.0);
    assert!(k[(1, 7)] > 0.0 && k[(1, 9)] > 0.0 && k[(1, 19)] < 0.0);
    assert!(k[(2, 6)] < 0.0 && k[(2, 10)] > 0.0 && k[(2, 18)] > 0.0);
    assert!(k[(3, 11)] > 0.0 && k[(3, 5)] > 0.0 && k[(3, 23)] < 0.0);
    // The columns nothing integrates stay exactly 0 in the file.
    for row in 0..INPUTS {
        for col in [12, 13, 14, 15, 16, 17, 21, 22] {
            assert_eq!(k[(row, col)], 0.0);
        }
    }
}

#[test]
fn integrators_the_inputs_cannot_reach_are_refused_by_name() {
    let m = thesis_model();
    for (text, name) in [
        ("int_phi=1", "int_phi"),
        ("int_theta=1", "int_theta"),
        ("int_u=1", "int_u"),
    ] {
        let q = format!("{DEFAULT_Q},{text}");
        let e = design(&m, &weights_from_text(&q, DEFAULT_R).unwrap()).unwrap_err();
        let LqrError::Uncontrollable { name: got } = &e else {
            panic!("{text}: {e:?}")
        };
        // ∫φ and v/g are one mode; the name is the state with the largest share of it.
        assert_eq!(got, name, "{e}");
    }
    // No weight on x: its mode at 0 is invisible, so there is no stabilising solution.
    let q = "u=1,v=1,w=1,y=1,z=1,phi=1,theta=1,psi=1,int_y=1,int_z=1,int_psi=1";
    let e = design(&m, &weights_from_text(q, DEFAULT_R).unwrap()).unwrap_err();
    assert!(matches!(e, LqrError::Undetectable { .. }), "{e:?}");
}

#[test]
fn bad_weights_are_typed_errors() {
    let m = thesis_model();
    let e = weights_from_text("x=1,bogus=2", DEFAULT_R).unwrap_err();
    assert!(matches!(e, WeightSyntax::UnknownName { .. }), "{e}");
    let e = weights_from_text("x=abc", DEFAULT_R).unwrap_err();
    assert!(matches!(e, WeightSyntax::NotANumber { .. }), "{e}");
    let e = weights_from_text("x", DEFAULT_R).unwrap_err();
    assert!(matches!(e, WeightSyntax::NotAPair(_)), "{e}");
    // An input without a weight is NaN, refused by the design.
    let w = weights_from_text(DEFAULT_Q, "u_t=1,u_a=1,u_e=1").unwrap();
    let e = design(&m, &w).unwrap_err();
    assert!(
        matches!(&e, LqrError::BadInputWeight { name, value } if name == "u_r" && value.is_nan()),
        "{e:?}"
    );
    let w = weights_from_text(&format!("{DEFAULT_Q},x=-1"), DEFAULT_R).unwrap();
    assert!(matches!(
        design(&m, &w).unwrap_err(),
        LqrError::BadStateWeight { .. }
    ));
}

#[test]
fn an_unreachable_hover_is_refused() {
    let mut p = THESIS_240MAH;
    p.mass_kg = 0.2; // 200 g on a Crazyflie's rotors
    let e = linearise(&p, &OperatingPoint::for_profile(&p)).unwrap_err();
    assert!(matches!(e, LqrError::NoHover { .. }), "{e:?}");
    let e = linearise(
        &THESIS_240MAH,
        &OperatingPoint {
            battery_v: 0.0,
            compensation: Compensation::Scale,
        },
    )
    .unwrap_err();
    assert_eq!(e, LqrError::BadVoltage(0.0));
}

#[test]
fn the_gain_file_round_trips_exactly_and_has_radiods_shape() {
    let d = design(&thesis_model(), &default_weights()).unwrap();
    let f = GainFile::from_matrix(&d.gain);
    let text = f.to_toml("made by a test\nsecond line");
    assert!(
        text.starts_with("# made by a test\n# second line\n"),
        "{text}"
    );
    let back: GainFile = toml::from_str(&text).unwrap();
    assert_eq!(back, f);
    assert_eq!(back.to_matrix().unwrap(), d.gain);
    // A wrong shape is no matrix.
    let mut short = f.clone();
    short.k_i.pop();
    assert!(short.to_matrix().is_none());
}

#[test]
fn eq_5_2_scale_is_the_firmwares() {
    assert_eq!(thrust_scale_eq_5_2(3.7), 1.0);
    assert!((thrust_scale_eq_5_2(4.1) - (1.0 - 0.4 / 3.7)).abs() < 1e-15);
    // Below 3.2 V the line continues as 1/V from its value at 3.2 V.
    let at = thrust_scale_eq_5_2(3.2);
    assert!((thrust_scale_eq_5_2(2.6) - at * 3.2 / 2.6).abs() < 1e-15);
}
