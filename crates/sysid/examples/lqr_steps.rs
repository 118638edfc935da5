//! Flies `sysid lqr`'s design in the sim: x, y and z steps of chapter 7's set-up (thesis-240mah,
//! sensor noise on, seed 7, 0.5 m steps from a 1 m hover) with the SGSF gains of an LQR, and
//! prints the step figures of `docs/sim.md`'s table.
//!
//!     cargo run -p sysid --release --example lqr_steps -- [--q Q] [--r R] [--profile NAME]
//!         [--design-profile NAME] [--seed N]
//!
//! `--profile` is the vehicle flown; the design is made on `--design-profile` (default: the
//! same), e.g. `--profile cf2-realistic --design-profile thesis-240mah` flies the drag-free
//! design on the vehicle with drag.

use sim::firmware::thesis::{step_response, Axis, StepExperiment};
use sim::firmware::{ControllerType, FirmwareConfig};
use sysid::lqr;

fn main() -> anyhow::Result<()> {
    let mut q = lqr::DEFAULT_Q.to_owned();
    let mut r = lqr::DEFAULT_R.to_owned();
    let mut profile = "thesis-240mah".to_owned();
    let mut design_profile = None;
    let mut seed = 7;
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        let v = args
            .next()
            .ok_or_else(|| anyhow::anyhow!("{a} needs a value"))?;
        match a.as_str() {
            "--q" => q = v,
            "--r" => r = v,
            "--profile" => profile = v,
            "--design-profile" => design_profile = Some(v),
            "--seed" => seed = v.parse()?,
            _ => anyhow::bail!("unknown argument {a}"),
        }
    }
    let p = sim::Profile::by_name(&profile)?;
    let dp = sim::Profile::by_name(design_profile.as_deref().unwrap_or(&profile))?;
    let model = lqr::linearise(&dp, &lqr::OperatingPoint::for_profile(&dp))?;
    let d = lqr::design(&model, &lqr::weights_from_text(&q, &r)?)?;
    let mut fw = FirmwareConfig {
        controller: ControllerType::Sgsf,
        ..FirmwareConfig::default()
    };
    for (row, k) in fw.sgsf_k.iter_mut().enumerate() {
        for (col, v) in k.iter_mut().enumerate() {
            *v = d.gain[(row, col)] as f32;
        }
    }
    println!(
        "flown on {}, seed {seed}; designed on {} (drag {:?} /s on u, v, w)",
        p.name, dp.name, model.hover.drag_per_s
    );
    println!(
        "slowest decay {:.3} 1/s, fastest pole {:.2} rad/s",
        d.slowest_decay_per_s(),
        d.fastest_pole_rad_s()
    );
    println!("| axis | rise (s) | overshoot | settle ±2 % (s) | settle ±5 % (s) | final error | diverged |");
    for axis in [Axis::X, Axis::Y, Axis::Z] {
        let mut e = StepExperiment::new(fw, axis);
        e.world.profile = p;
        e.world.seed = seed;
        let run = step_response(&e)?;
        let m = run.metrics;
        let f = |v: Option<f64>| v.map_or("—".to_owned(), |v| format!("{v:.2}"));
        println!(
            "| {} | {} | {:.0} % | {} | {} | {:.1} % | {} |",
            axis.name(),
            f(m.rise_time_s),
            m.overshoot * 100.0,
            f(m.settling_time_s),
            f(m.settling_time_5pct_s),
            m.final_error * 100.0,
            run.run
                .diverged_at_s
                .map_or("no".to_owned(), |t| format!("at {t:.1} s"))
        );
    }
    Ok(())
}
