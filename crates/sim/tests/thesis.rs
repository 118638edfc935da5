//! Thesis chapter 7 (and 5.3.1) reproduced with the C firmware in the loop. The figures these
//! tests assert are the qualitative facts; `examples/thesis_report.rs` writes the full records
//! and `docs/sim.md` compares them with the thesis. Times are simulated, never wall time.

use sim::firmware::thesis::{
    bypass_motor_commands, discharge, step_response, Axis, DischargeExperiment, StepExperiment,
    StepRun,
};
use sim::firmware::{ControllerType, FirmwareConfig, Port12Setpoint, Scenario, ThrustCompensation};
use sim::params::{GRAVITY_M_S2, THESIS_240MAH};
use sim::powertrain::Powertrain;
use sim::{ImuConfig, SimTime, Vec3, WorldConfig};

fn sgsf() -> FirmwareConfig {
    FirmwareConfig {
        controller: ControllerType::Sgsf,
        ..FirmwareConfig::default()
    }
}

/// Attitude from the integrated gyro alone (Mahony kp = ki = 0) with an ideal IMU: the
/// diagnostic variant of docs/sim.md.
fn gyro_only(c: FirmwareConfig) -> (FirmwareConfig, WorldConfig) {
    let mut e = StepExperiment::new(c, Axis::X);
    e.world.imu = ImuConfig::ideal();
    (
        FirmwareConfig {
            mahony_kp: 0.0,
            mahony_ki: 0.0,
            ..c
        },
        e.world,
    )
}

fn step(c: FirmwareConfig, axis: Axis) -> StepRun {
    step_response(&StepExperiment::new(c, axis)).unwrap()
}

fn step_in(c: FirmwareConfig, w: WorldConfig, axis: Axis) -> StepRun {
    let mut e = StepExperiment::new(c, axis);
    e.world = w;
    step_response(&e).unwrap()
}

#[test]
fn hover_thrust_command_and_rotor_speed_agree_with_table_6_2() {
    // Table 6.2c/6.2a: m·g = 0.0284 · 9.81 = 0.27860 N, 0.069651 N per rotor;
    // ω² = 0.069651 / 1.7449e-8 = 3.9917e6, ω = 1997.9 rad/s.
    // Motor steady state (§3.3.2, K_Q a divisor): i_m = 0.0182 + 1466.1 · 1.6881e-10 · 3.9917e6
    // = 1.00611 A; u·V_b = 1997.9/1466.1 + 1.1 · 1.00611 = 2.46947 V. So at battery voltage V_b
    // the motor command is 2.46947 / V_b · 65536, and the firmware's u_T (before eq 5.2's
    // scale s = 1 + (3.7 − V_b)/3.7) is that divided by s.
    // Noise-free sensors: with the default noise the controllers' command jitter (±2000 units
    // from mocap noise through the D terms) is rectified by the motor's nonlinearity and the
    // mean duty·V_b comes out 0.6 % below the steady-state figure (measured: 2.4546 V) while
    // the mean rotor speed still matches to 0.01 %.
    let world = WorldConfig {
        imu: ImuConfig::ideal(),
        mocap: Some(sim::MocapConfig {
            position_noise_std_m: 0.0,
            attitude_noise_std_rad: 0.0,
            dropout_probability: 0.0,
            ..sim::MocapConfig::default()
        }),
        ..WorldConfig::default()
    };
    let mut s = Scenario::new(world, |_| FirmwareConfig::default()).unwrap();
    // Deliberately off-trim base thrust: the z loop has to find the hover itself.
    s.start_hovering(0, Vec3::new(0.0, 0.0, -1.0)).unwrap();
    s.set_setpoint(
        0,
        Port12Setpoint {
            position_ned_m: [0.0, 0.0, -1.0],
            base_thrust: 42_000,
            // It replaces start_hovering's setpoint before that one goes out: the takeoff.
            flags: crtp::thesis::FLAG_ARM,
            ..Port12Setpoint::default()
        },
    )
    .unwrap();
    s.run_until(SimTime::from_millis(15_000)).unwrap();
    // Averaged as motor voltages (duty · V_b): the terminal voltage sags with each command's
    // current, so command and voltage co-vary from step to step and only their product is the
    // steady quantity.
    let (mut w, mut uv, mut ut_uv, mut v, mut n) = (0.0, 0.0, 0.0, 0.0, 0.0);
    while s.now() < SimTime::from_millis(20_000) {
        s.step().unwrap();
        let t = s.world().truth(0).unwrap();
        let l = s.log(0).unwrap();
        let vb = t.battery_voltage_v;
        w += t.rotor_speed_rad_s.iter().sum::<f64>() / 4.0;
        let cmd = t.motor_commands.iter().map(|&m| f64::from(m)).sum::<f64>() / 4.0;
        uv += cmd / 65536.0 * vb;
        // The firmware measured the voltage of the step before; its scale is in the log.
        ut_uv += f64::from(l.mixer_input.u_t) * f64::from(l.thrust_scale) / 65536.0 * vb;
        v += vb;
        n += 1.0;
    }
    let (w, uv, ut_uv, v) = (w / n, uv / n, ut_uv / n, v / n);
    let w_hover = (0.0284 * GRAVITY_M_S2 / (4.0 * 1.7449e-8)).sqrt();
    assert!((w_hover - 1997.9).abs() < 0.1);
    assert!(
        (w / w_hover - 1.0).abs() < 1e-4,
        "rotor {w:.2} vs {w_hover:.2}"
    );
    assert!(
        (uv / 2.46947 - 1.0).abs() < 5e-4,
        "duty·V_b {uv:.4} V vs 2.46947 V (at a mean {v:.3} V: command {:.0})",
        uv / v * 65536.0
    );
    // u_T · s is what went into the mixer: the same within the mixer's rounding.
    assert!((ut_uv / uv - 1.0).abs() < 0.002, "{ut_uv} vs {uv}");
    let cmd_expected = 2.46947 / v * 65536.0;
    // The same through the crate's own powertrain model.
    let pt = Powertrain::new(&THESIS_240MAH);
    let c = f64::from(pt.hover_command(THESIS_240MAH.mass_kg, v).unwrap());
    assert!((c - cmd_expected).abs() < 2.0, "{c} vs {cmd_expected}");
}

#[test]
fn stock_remap_ceiling_lifts_37_g_and_eq_5_2_lifts_49_g_at_3v7() {
    // §5.3.1: with the stock remap "the Crazyflie can only lift 37 grams (including itself)
    // with the battery at 3.7V"; with eq 5.2, "49 grams". Full base thrust through the C core
    // (bypass controller), then the motor model's steady-state thrust for that command.
    let lift_g = |comp| {
        let m = bypass_motor_commands(comp, u16::MAX, 3.7).unwrap();
        let pt = Powertrain::new(&THESIS_240MAH);
        m.iter()
            .map(|&c| pt.thrust_n(pt.steady_state_speed_rad_s(c, 3.7)))
            .sum::<f64>()
            / GRAVITY_M_S2
            * 1000.0
    };
    let stock = lift_g(ThrustCompensation::Stock);
    let scale = lift_g(ThrustCompensation::Scale);
    assert!((stock - 37.0).abs() < 1.5, "stock lifts {stock:.1} g");
    assert!((scale - 49.0).abs() < 1.5, "eq 5.2 lifts {scale:.1} g");
}

#[test]
fn pid_steps_in_x_y_z_settle_with_bounded_overshoot() {
    for axis in [Axis::X, Axis::Y] {
        let r = step(FirmwareConfig::default(), axis);
        let m = r.metrics;
        assert!(r.run.diverged_at_s.is_none());
        assert!(m.rise_time_s.unwrap() < 1.0, "{axis:?} {m:?}");
        assert!(m.overshoot < 0.4, "{axis:?} {m:?}");
        assert!(m.settling_time_5pct_s.unwrap() < 8.0, "{axis:?} {m:?}");
        assert!(m.final_error < 0.05, "{axis:?} {m:?}");
    }
    // z: table 7.1's z loop is slow (ki/kp = 0.2 /s): it overshoots, then creeps back.
    let m = step(FirmwareConfig::default(), Axis::Z).metrics;
    assert!(m.rise_time_s.unwrap() < 2.5, "{m:?}");
    assert!(m.overshoot < 0.3, "{m:?}");
    assert!(m.final_error < 0.1, "{m:?}");
}

#[test]
fn sgsf_printed_xy_gains_diverge_on_the_drag_free_model() {
    // docs/firmware.md: K_θ K_u < K_q K_x for both printed rows (Routh), so without the drag
    // the real vehicle has, the x and y loops are unstable. The sim has no drag; reported, not
    // hidden.
    for axis in [Axis::X, Axis::Y] {
        let r = step(sgsf(), axis);
        assert!(r.run.diverged_at_s.is_some(), "{axis:?} did not diverge");
    }
}

#[test]
fn sgsf_z_is_faster_than_pid_with_more_overshoot_and_recovers_sooner() {
    // Thesis 7.2.4: "With the z axes response, the SGSF controller responds faster, with
    // slightly more overshoot, but recovers to the setpoint quicker than the PID."
    let pid = step(FirmwareConfig::default(), Axis::Z).metrics;
    let sg = step(sgsf(), Axis::Z).metrics;
    assert!(
        sg.rise_time_s.unwrap() < pid.rise_time_s.unwrap(),
        "{sg:?} vs {pid:?}"
    );
    assert!(sg.overshoot > pid.overshoot, "{sg:?} vs {pid:?}");
    let sg_settle = sg.settling_time_5pct_s.unwrap();
    assert!(pid.settling_time_5pct_s.is_none_or(|p| sg_settle < p));
    assert!(sg.final_error < pid.final_error);
}

#[test]
fn sgsf_halved_xy_needs_the_attitude_the_drag_free_accelerometer_cannot_give() {
    // With x/y position gains halved (Routh satisfied) but the default Mahony filter, the x
    // loop still does not settle: in a drag-free model a tilted, accelerating vehicle's
    // accelerometer reads thrust along body z only, so the filter's correction pulls the
    // attitude estimate towards level and the slow x/θ loop is fed a wrong θ.
    let r = step(sgsf().with_sgsf_xy_halved(), Axis::X);
    assert!(r.metrics.settling_time_5pct_s.is_none(), "{:?}", r.metrics);
    // With attitude from the gyro alone the same gains settle, and oscillate more than PID
    // (the thesis's "more oscillations around the setpoint").
    for axis in [Axis::X, Axis::Y] {
        let (c, w) = gyro_only(sgsf().with_sgsf_xy_halved());
        let sg = step_in(c, w, axis).metrics;
        let (c, w) = gyro_only(FirmwareConfig::default());
        let pid = step_in(c, w, axis).metrics;
        assert!(sg.settling_time_5pct_s.is_some(), "{axis:?} {sg:?}");
        assert!(
            sg.overshoot > 2.0 * pid.overshoot,
            "{axis:?} {sg:?} vs {pid:?}"
        );
    }
}

fn worst_z_error_after_5_s(run: &sim::firmware::thesis::Run) -> f64 {
    run.samples
        .iter()
        .filter(|s| s.t_s > 5.0)
        .map(|s| (s.position_ned_m[2] + 1.0).abs())
        .fold(0.0, f64::max)
}

fn discharge_with(comp: ThrustCompensation) -> sim::firmware::thesis::Run {
    discharge(&DischargeExperiment::new(FirmwareConfig {
        thrust_compensation: comp,
        ..FirmwareConfig::default()
    }))
    .unwrap()
}

#[test]
fn eq_5_2_holds_hover_height_from_4v1_to_3v2_and_no_compensation_drifts() {
    let scale = discharge_with(ThrustCompensation::Scale);
    let none = discharge_with(ThrustCompensation::None);
    for r in [&scale, &none] {
        assert!(r.diverged_at_s.is_none());
        assert!(r.samples.first().unwrap().battery_v > 3.8);
        assert!(r.samples.last().unwrap().battery_v < 3.2);
    }
    let ws = worst_z_error_after_5_s(&scale);
    let wn = worst_z_error_after_5_s(&none);
    assert!(ws < 0.05, "eq 5.2: {ws:.3} m");
    assert!(wn > 3.0 * ws, "none {wn:.3} m vs eq 5.2 {ws:.3} m");
    // Uncompensated, the z loop carries the whole sag: its output ends several times larger.
    let end_effort = |r: &sim::firmware::thesis::Run| {
        let n = r.samples.len();
        r.samples[n - 100..]
            .iter()
            .map(|s| f64::from(s.z_thrust))
            .sum::<f64>()
            / 100.0
    };
    assert!(end_effort(&none) > 3.0 * end_effort(&scale).abs());
}

#[test]
fn stock_remap_also_holds_height_in_the_dc_motor_model() {
    // The stock remap outputs volts(thrust)/V_b as the duty, i.e. it commands a motor voltage,
    // which in the DC-motor model cancels the sag exactly (below its ceiling). So the height
    // does not drift; what differs from eq 5.2 is the ceiling (test above) and a lower
    // effective z-loop gain (d volts/d thrust ≈ 0.7 of the linear map near hover), which makes
    // the start transient larger. docs/sim.md discusses this against figure 5.3.
    let stock = discharge_with(ThrustCompensation::Stock);
    assert!(stock.diverged_at_s.is_none());
    assert!(stock.samples.last().unwrap().battery_v < 3.25);
    let w = worst_z_error_after_5_s(&stock);
    assert!(w < 0.05, "stock: {w:.3} m");
}

/// A step on `cf2-realistic` (Förster's drag, ground effect, seed 7's motor spread).
fn realistic_step(c: FirmwareConfig, axis: Axis) -> StepRun {
    let mut e = StepExperiment::new(c, axis);
    e.world.profile = sim::params::CF2_REALISTIC;
    step_response(&e).unwrap()
}

#[test]
fn sgsf_printed_x_gain_still_diverges_with_forsters_drag() {
    // docs/sim.md, "The realistic profile": Förster's drag (≈ 0.26 /s at hover) is not the
    // damping the printed x row needs; it diverges later than without drag, but diverges.
    let r = realistic_step(sgsf(), Axis::X);
    let at = r.run.diverged_at_s.expect("x diverges") - r.t_step_s;
    let drag_free = step(sgsf(), Axis::X);
    let drag_free_at = drag_free.run.diverged_at_s.unwrap() - drag_free.t_step_s;
    assert!(at > drag_free_at, "{at} s vs {drag_free_at} s");
}

#[test]
fn drag_damps_the_pid_and_halved_sgsf_xy_steps() {
    // PID x: less overshoot than on the drag-free model (measured 23 % vs 31 %), still rising
    // within 0.1 s of it. Halved SGSF x: less than half the drag-free overshoot (94 % vs 229 %).
    let pid = realistic_step(FirmwareConfig::default(), Axis::X).metrics;
    let pid0 = step(FirmwareConfig::default(), Axis::X).metrics;
    assert!(pid.overshoot < pid0.overshoot - 0.05, "{pid:?} vs {pid0:?}");
    assert!((pid.rise_time_s.unwrap() - pid0.rise_time_s.unwrap()).abs() < 0.1);
    assert!(pid.settling_time_5pct_s.unwrap() < 8.0, "{pid:?}");
    let half = realistic_step(sgsf().with_sgsf_xy_halved(), Axis::X);
    let half0 = step(sgsf().with_sgsf_xy_halved(), Axis::X);
    assert!(half.run.diverged_at_s.is_none());
    assert!(
        half.metrics.overshoot < 0.5 * half0.metrics.overshoot,
        "{:?} vs {:?}",
        half.metrics,
        half0.metrics
    );
}
