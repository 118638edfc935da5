//! `sysid lqr`'s default design flown in the sim through the C core: chapter 7's step set-up
//! (thesis-240mah, every sensor's noise on, seed 7, hover at 1 m, 0.5 m steps; `docs/sim.md`),
//! with the LQR's 4×24 gain in the SGSF. Lives here rather than in `crates/sim` because the
//! design is sysid's and sysid depends on the sim, not the other way round.
//!
//! The printed SGSF gains diverge in x and y on this drag-free model and table 7.1's PID
//! overshoots x by about 30 % (`docs/sim.md`); the LQR, designed on the linearised model, flies
//! both steps. On `cf2-realistic` (Förster's drag, ground effect, seeded motor spread) the
//! printed gains still diverge; the LQR designed on that profile's model (drag included) flies
//! x and y, and so does the drag-free design. The six 13 s flights take well under a second of
//! test time.

use sim::firmware::thesis::{step_response, Axis, StepExperiment, StepRun};
use sim::firmware::{ControllerType, FirmwareConfig};
use sim::params::{CF2_REALISTIC, THESIS_240MAH};
use sim::Profile;
use sysid::lqr;

fn lqr_firmware() -> FirmwareConfig {
    lqr_firmware_for(&THESIS_240MAH)
}

/// The default design made on `design`'s linear model.
fn lqr_firmware_for(design: &Profile) -> FirmwareConfig {
    let model = lqr::linearise(design, &lqr::OperatingPoint::for_profile(design)).unwrap();
    let w = lqr::weights_from_text(lqr::DEFAULT_Q, lqr::DEFAULT_R).unwrap();
    let d = lqr::design(&model, &w).unwrap();
    let mut fw = FirmwareConfig {
        controller: ControllerType::Sgsf,
        ..FirmwareConfig::default()
    };
    for (row, k) in fw.sgsf_k.iter_mut().enumerate() {
        for (col, v) in k.iter_mut().enumerate() {
            // What port 10 carries: f32.
            *v = d.gain[(row, col)] as f32;
        }
    }
    fw
}

fn step(fw: FirmwareConfig, axis: Axis) -> StepRun {
    let e = StepExperiment::new(fw, axis);
    assert_eq!(e.world.profile, THESIS_240MAH);
    step_response(&e).unwrap()
}

/// Chapter 7's step (seed 7) flown on `cf2-realistic`.
fn realistic_step(fw: FirmwareConfig, axis: Axis) -> StepRun {
    let mut e = StepExperiment::new(fw, axis);
    assert_eq!(e.world.seed, 7);
    e.world.profile = CF2_REALISTIC;
    step_response(&e).unwrap()
}

#[test]
fn on_cf2_realistic_the_drag_aware_lqr_flies_x_and_y_where_the_printed_sgsf_diverges() {
    let aware = lqr_firmware_for(&CF2_REALISTIC);
    let x = realistic_step(aware, Axis::X);
    let y = realistic_step(aware, Axis::Y);
    // Measured (docs/sim.md, seed 7): x 0.62 s, 5 %, ±5 % after 6.8 s, 3.1 % short after 10 s;
    // y 2.03 s (the motor spread's trim), 0 %, 4.9 s, 2.7 %.
    for (name, r, rise_max) in [("x", &x, 1.0), ("y", &y, 3.0)] {
        let m = r.metrics;
        assert_eq!(r.run.diverged_at_s, None, "{name}: {m:?}");
        let rise = m.rise_time_s.unwrap_or(f64::INFINITY);
        assert!(rise < rise_max, "{name}: rise {rise} s");
        let settle = m.settling_time_5pct_s.unwrap_or(f64::INFINITY);
        assert!(settle < 8.5, "{name}: ±5 % after {settle} s");
        assert!(m.overshoot < 0.15, "{name}: {m:?}");
        assert!(m.final_error < 0.05, "{name}: {m:?}");
    }
    // The drag-free design flies it too, rising later (measured 0.69 s against 0.62 s): the
    // drag-aware one leaves part of the damping to the drag (K(u_E, u) −7 275 against −7 675).
    let bare = realistic_step(lqr_firmware_for(&THESIS_240MAH), Axis::X);
    assert_eq!(bare.run.diverged_at_s, None, "{:?}", bare.metrics);
    assert!(bare.metrics.final_error < 0.05, "{:?}", bare.metrics);
    let (ra, rb) = (
        x.metrics.rise_time_s.unwrap(),
        bare.metrics.rise_time_s.unwrap_or(f64::INFINITY),
    );
    assert!(ra < rb, "drag-aware rise {ra} s, drag-free {rb} s");
    // Beside them, the printed SGSF on the same vehicle and seed leaves the bounds.
    let printed = FirmwareConfig {
        controller: ControllerType::Sgsf,
        ..FirmwareConfig::default()
    };
    let p = realistic_step(printed, Axis::X);
    assert!(p.run.diverged_at_s.is_some(), "{:?}", p.metrics);
}

#[test]
fn the_lqr_flies_x_and_z_steps_that_the_printed_sgsf_cannot() {
    let fw = lqr_firmware();
    let x = step(fw, Axis::X);
    let z = step(fw, Axis::Z);
    for (name, r) in [("x", &x), ("z", &z)] {
        let m = r.metrics;
        assert_eq!(r.run.diverged_at_s, None, "{name}: {m:?}");
        let rise = m.rise_time_s.unwrap_or(f64::INFINITY);
        assert!(rise < 1.0, "{name}: rise {rise} s");
        let settle = m.settling_time_5pct_s.unwrap_or(f64::INFINITY);
        assert!(settle < 6.0, "{name}: ±5 % after {settle} s");
        assert!(m.final_error < 0.05, "{name}: {m:?}");
    }
    // Measured (docs/sim.md): x 0.62 s, 5 %, ±5 % after 1.0 s; z 0.58 s, 12 %, 4.6 s.
    assert!(x.metrics.overshoot < 0.15, "x: {:?}", x.metrics);
    assert!(z.metrics.overshoot < 0.25, "z: {:?}", z.metrics);

    // Beside table 7.1's PID on the same set-up: less overshoot in x.
    let pid = step(FirmwareConfig::default(), Axis::X);
    assert!(
        x.metrics.overshoot < 0.5 * pid.metrics.overshoot,
        "LQR {:?} vs PID {:?}",
        x.metrics,
        pid.metrics
    );
}
