//! Flies the thesis's chapter 7 experiments with the C firmware in the loop and writes CSVs
//! for `scripts/plots.py`, plus a summary table on stdout.
//!
//!     cargo run -p sim --release --example thesis_report -- --out docs/img
//!
//! Files: `step_{pid,sgsf,sgsf_half}_{x,y,z}.csv` (t, x, y, z, roll, pitch, yaw, target),
//! `discharge_{scale,stock,none}.csv` (t, z, battery, u_t, z_thrust, motor mean, rotor speed),
//! `steps.csv` (the metrics table), `fig_5_3.csv` (motor command against commanded thrust for
//! both compensation methods at 3.2, 3.7 and 4.1 V).

use sim::firmware::thesis::{
    bypass_motor_commands, discharge, step_response, Axis, DischargeExperiment, StepExperiment,
};
use sim::firmware::{ControllerType, FirmwareConfig, Scenario, ThrustCompensation};
use sim::params::{THESIS_240MAH, THESIS_380MAH};
use sim::{Profile, WorldConfig};
use std::fmt::Write as _;
use std::path::PathBuf;

/// One controller set-up of the step table.
struct Variant {
    name: &'static str,
    firmware: FirmwareConfig,
    axes: &'static [Axis],
    ideal_imu: bool,
    profile: Profile,
    base_thrust: Option<u16>,
    settle_s: f64,
}

impl Variant {
    fn new(name: &'static str, firmware: FirmwareConfig, axes: &'static [Axis]) -> Self {
        Self {
            name,
            firmware,
            axes,
            ideal_imu: false,
            profile: THESIS_240MAH,
            base_thrust: None,
            settle_s: 3.0,
        }
    }
}

/// The motor command the core writes for base thrust `cmd` at `vbat_v`, level and in hover.
fn bypass_motor_command(
    comp: ThrustCompensation,
    cmd: u16,
    vbat_v: f32,
) -> Result<u16, Box<dyn std::error::Error>> {
    Ok(if cmd == 0 {
        0
    } else {
        bypass_motor_commands(comp, cmd, vbat_v)?[0]
    })
}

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
    // `pid_380mah*`: 7.1.4 blames the z discrepancy on extra mass (the trackable frame). The
    // 380 mAh profile is 3.3 g heavier; flown in z with its own trim, and with the 240 mAh
    // vehicle's trim (what a ground station tuned on the model would send), hovering 10 s
    // first so the z integral has taken up most of the difference.
    let trim_240 = Scenario::new(WorldConfig::default(), |_| pid)?.hover_base_thrust(0)?;
    let xyz = &[Axis::X, Axis::Y, Axis::Z][..];
    let z = &[Axis::Z][..];
    let variants = [
        Variant::new("pid", pid, xyz),
        Variant::new("sgsf", sgsf, xyz),
        Variant::new("sgsf_half", sgsf.with_sgsf_xy_halved(), xyz),
        Variant {
            ideal_imu: true,
            ..Variant::new("pid_gyro", gyro(pid), xyz)
        },
        Variant {
            ideal_imu: true,
            ..Variant::new("sgsf_half_gyro", gyro(sgsf.with_sgsf_xy_halved()), xyz)
        },
        Variant {
            profile: THESIS_380MAH,
            ..Variant::new("pid_380mah", pid, z)
        },
        Variant {
            profile: THESIS_380MAH,
            base_thrust: Some(trim_240),
            settle_s: 10.0,
            ..Variant::new("pid_380mah_trim240", pid, z)
        },
    ];
    let mut table = String::from(
        "controller,axis,step_m,rise_s,overshoot_pct,settling2_s,settling5_s,final_error_pct,diverged_at_s\n",
    );
    println!(
        "{:<15} {:>4} {:>6} {:>7} {:>10} {:>9} {:>9} {:>9}",
        "controller", "axis", "step", "rise", "overshoot", "settle2%", "settle5%", "diverged"
    );
    for v in variants {
        let name = v.name;
        for &axis in v.axes {
            let mut e = StepExperiment::new(v.firmware, axis);
            e.world.profile = v.profile;
            e.base_thrust = v.base_thrust;
            e.settle_s = v.settle_s;
            if v.ideal_imu {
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

    // Figure 5.3: the motor command each method writes for a commanded thrust at three battery
    // voltages, through the C core (bypass controller, so the motors get the base thrust).
    let mut csv = String::from("method,battery_v,command,motor_command\n");
    for (name, comp) in [
        ("stock", ThrustCompensation::Stock),
        ("scale", ThrustCompensation::Scale),
    ] {
        for v in [3.2f32, 3.7, 4.1] {
            for k in 0..=64u32 {
                let cmd = (k * 1024).min(65535) as u16;
                writeln!(
                    csv,
                    "{name},{v},{cmd},{}",
                    bypass_motor_command(comp, cmd, v)?
                )?;
            }
        }
    }
    std::fs::write(out.join("fig_5_3.csv"), csv)?;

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
