//! `sysid lqr`'s default design flown in the sim through the C core: chapter 7's step set-up
//! (thesis-240mah, every sensor's noise on, seed 7, hover at 1 m, 0.5 m steps; `docs/sim.md`),
//! with the LQR's 4×24 gain in the SGSF. Lives here rather than in `crates/sim` because the
//! design is sysid's and sysid depends on the sim, not the other way round.
//!
//! The printed SGSF gains diverge in x and y on this drag-free model and table 7.1's PID
//! overshoots x by about 30 % (`docs/sim.md`); the LQR, designed on the linearised model, flies
//! both steps. The three 13 s flights take well under a second of test time.

use sim::firmware::thesis::{step_response, Axis, StepExperiment, StepRun};
use sim::firmware::{ControllerType, FirmwareConfig};
use sim::params::THESIS_240MAH;
use sysid::lqr;

fn lqr_firmware() -> FirmwareConfig {
    let model = lqr::linearise(
        &THESIS_240MAH,
        &lqr::OperatingPoint::for_profile(&THESIS_240MAH),
    )
    .unwrap();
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
