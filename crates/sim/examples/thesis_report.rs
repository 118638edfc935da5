//! Flies the thesis's chapter 7 experiments with the C firmware in the loop and writes CSVs
//! for `scripts/plots.py`, plus a summary table on stdout.
//!
//!     cargo run -p sim --release --example thesis_report -- --out docs/img
//!
//! Files: `step_{pid,sgsf,sgsf_half}_{x,y,z}.csv` (t, x, y, z, roll, pitch, yaw, target),
//! `discharge_{scale,stock,none}.csv` (t, z, battery, u_t, z_thrust, motor mean, rotor speed),
//! `steps.csv` (the metrics table).

use sim::firmware::thesis::{discharge, step_response, Axis, DischargeExperiment, StepExperiment};
use sim::firmware::{ControllerType, FirmwareConfig, ThrustCompensation};
use std::fmt::Write as _;
use std::path::PathBuf;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut out = PathBuf::from("docs/img");
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        match a.as_str() {
            "--out" => out = PathBuf::from(args.next().ok_or("--out needs a directory")?),
            other => return Err(format!("unknown argument {other:?} (try --out DIR)").into()),
        }
    }
    std::fs::create_dir_all(&out)?;

    let pid = FirmwareConfig::default();
    let sgsf = FirmwareConfig {
        controller: ControllerType::Sgsf,
        ..FirmwareConfig::default()
    };
    // The `_gyro` variants are diagnostics, not the thesis's set-up: an ideal IMU and a Mahony
    // filter without its accelerometer correction (kp = ki = 0), i.e. attitude from the
    // integrated gyro alone. They isolate the one effect of the drag-free model that the
    // default variants suffer (docs/sim.md, "Disagreements").
    let gyro = |c: FirmwareConfig| FirmwareConfig {
        mahony_kp: 0.0,
        mahony_ki: 0.0,
        ..c
    };
    let variants = [
        ("pid", pid, false),
        ("sgsf", sgsf, false),
        ("sgsf_half", sgsf.with_sgsf_xy_halved(), false),
        ("pid_gyro", gyro(pid), true),
        ("sgsf_half_gyro", gyro(sgsf.with_sgsf_xy_halved()), true),
    ];
    let mut table = String::from(
        "controller,axis,step_m,rise_s,overshoot_pct,settling2_s,settling5_s,final_error_pct,diverged_at_s\n",
    );
    println!(
        "{:<15} {:>4} {:>6} {:>7} {:>10} {:>9} {:>9} {:>9}",
        "controller", "axis", "step", "rise", "overshoot", "settle2%", "settle5%", "diverged"
    );
    for (name, cfg, ideal_imu) in variants {
        for axis in [Axis::X, Axis::Y, Axis::Z] {
            let mut e = StepExperiment::new(cfg, axis);
            if ideal_imu {
                e.world.imu = sim::ImuConfig::ideal();
            }
            let r = step_response(&e)?;
            let mut csv = String::from("t_s,x_m,y_m,z_m,roll_deg,pitch_deg,yaw_deg,target_m\n");
            for s in &r.run.samples {
                let target = if s.t_s >= r.t_step_s {
                    r.target_m
                } else {
                    r.initial_m
                };
                let [x, y, z] = s.position_ned_m;
                let [ro, pi, ya] = s.attitude_deg;
                writeln!(
                    csv,
                    "{:.3},{x:.5},{y:.5},{z:.5},{ro:.3},{pi:.3},{ya:.3},{target:.3}",
                    s.t_s
                )?;
            }
            std::fs::write(out.join(format!("step_{name}_{}.csv", axis.name())), csv)?;
            let m = r.metrics;
            let f = |v: Option<f64>| v.map_or("".to_owned(), |v| format!("{v:.3}"));
            writeln!(
                table,
                "{name},{},{},{},{:.1},{},{},{:.1},{}",
                axis.name(),
                e.step_m,
                f(m.rise_time_s),
                m.overshoot * 100.0,
                f(m.settling_time_s),
                f(m.settling_time_5pct_s),
                m.final_error * 100.0,
                f(r.run.diverged_at_s)
            )?;
            println!(
                "{name:<15} {:>4} {:>6.2} {:>7} {:>9.1}% {:>9} {:>9} {:>9}",
                axis.name(),
                e.step_m,
                f(m.rise_time_s),
                m.overshoot * 100.0,
                f(m.settling_time_s),
                f(m.settling_time_5pct_s),
                f(r.run.diverged_at_s)
            );
        }
    }
    std::fs::write(out.join("steps.csv"), table)?;

    for (name, comp) in [
        ("scale", ThrustCompensation::Scale),
        ("stock", ThrustCompensation::Stock),
        ("none", ThrustCompensation::None),
    ] {
        let e = DischargeExperiment::new(FirmwareConfig {
            thrust_compensation: comp,
            ..FirmwareConfig::default()
        });
        let run = discharge(&e)?;
        let mut csv =
            String::from("t_s,z_m,battery_v,u_t,z_thrust,motor_mean,rotor_rad_s,thrust_scale\n");
        let mut worst: f64 = 0.0;
        for s in &run.samples {
            let m = s.motors.iter().map(|&m| f64::from(m)).sum::<f64>() / 4.0;
            // After the first 5 s, so the figure is the discharge's, not the start's.
            if s.t_s > 5.0 {
                worst = worst.max((s.position_ned_m[2] + 1.0).abs());
            }
            writeln!(
                csv,
                "{:.3},{:.5},{:.4},{:.1},{:.1},{m:.1},{:.2},{:.4}",
                s.t_s,
                s.position_ned_m[2],
                s.battery_v,
                s.u_t,
                s.z_thrust,
                s.rotor_speed_rad_s,
                s.thrust_scale
            )?;
        }
        std::fs::write(out.join(format!("discharge_{name}.csv",)), csv)?;
        let last = run.samples.last().copied().unwrap_or_default();
        println!(
            "discharge {name:<6}: {:.1} s, battery {:.3} V at the end, worst |z error| {:.3} m, z loop {:.0} at the end, diverged {:?}",
            last.t_s, last.battery_v, worst, last.z_thrust, run.diverged_at_s
        );
    }
    Ok(())
}
