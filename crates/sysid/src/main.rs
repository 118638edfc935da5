//! `sysid`: thesis chapter 6's identification steps on recorded CSVs (`docs/sysid.md`).
//!
//! Each fit prints a summary and, with `--out`, writes its result as TOML; `sysid profile`
//! combines result files into a sim profile file; `sysid check` reads one back as the sim would.
//! Exit status: 0 on success, 2 for bad input (a file, a column, a number, a fit without an
//! answer), 1 for anything else.

use anyhow::Context;
use clap::{Parser, Subcommand, ValueEnum};
use serde::{de::DeserializeOwned, Serialize};
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use sysid::profile::{combine, MotorFile, ProfileFile, Results, RotorInertiaRule};
use sysid::{inertia, lqr, motor, thrust};

/// The largest input file read (a 2-minute record at 1 kHz is a few MB).
const MAX_FILE_BYTES: u64 = 64 << 20;

#[derive(Parser, Debug)]
#[command(
    name = "sysid",
    version,
    about = "Crazyflie system identification (thesis chapter 6) from bench recordings"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand, Debug)]
enum Cmd {
    /// Bifilar pendulum (§6.3): one axis's moment of inertia from its swing.
    Inertia {
        /// CSV with `t_s` and `angle_rad` or `rate_rad_s`.
        #[arg(long)]
        csv: PathBuf,
        /// Mass of what swings (kg).
        #[arg(long)]
        mass_kg: f64,
        /// D: distance between the wires (m).
        #[arg(long)]
        wire_separation_m: f64,
        /// h: wire length, centre of mass to the ceiling attachment (m).
        #[arg(long)]
        wire_length_m: f64,
        /// Standard uncertainties of the three measurements (default 0: not included).
        #[arg(long, default_value_t = 0.0)]
        mass_sigma_kg: f64,
        #[arg(long, default_value_t = 0.0)]
        wire_separation_sigma_m: f64,
        #[arg(long, default_value_t = 0.0)]
        wire_length_sigma_m: f64,
        /// Write the result here (TOML), for `sysid profile`.
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Thrust stand (§6.4.2–6.4.3): K_t and K_d with standard errors.
    Thrust {
        /// CSV with `command,vbat_v,omega1_rad_s..omega4_rad_s,thrust_n`.
        #[arg(long)]
        csv: PathBuf,
        /// Also fit a constant load-cell offset (N).
        #[arg(long)]
        offset: bool,
        /// Motor constants of eq 6.4 (defaults: table 6.1).
        #[arg(long, default_value_t = sim::params::THESIS_MOTOR.kv_rad_per_v_s)]
        kv_rad_per_v_s: f64,
        #[arg(long, default_value_t = sim::params::THESIS_MOTOR.kq_a_per_nm)]
        kq_a_per_nm: f64,
        #[arg(long, default_value_t = sim::params::THESIS_MOTOR.winding_resistance_ohm)]
        winding_resistance_ohm: f64,
        #[arg(long, default_value_t = sim::params::THESIS_MOTOR.no_load_current_a)]
        no_load_current_a: f64,
        /// Command full scale: duty = command / full_scale (table 6.2a).
        #[arg(long, default_value_t = 65536.0)]
        full_scale: f64,
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Motor step (§6.4.4, figure 6.6): the first-order time constant τ.
    Motor {
        /// CSV with `t_s,omega_rad_s` and optionally `command`.
        #[arg(long)]
        csv: PathBuf,
        /// Step time (s); else the first change of the `command` column.
        #[arg(long)]
        step_at_s: Option<f64>,
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Combine result files into a sim profile file.
    Profile {
        /// Built-in profile for what was not identified: thesis-none, thesis-240mah, thesis-380mah.
        #[arg(long, default_value = "thesis-240mah")]
        base: String,
        /// The profile's name (kept in the file).
        #[arg(long, default_value = "identified")]
        name: String,
        /// Mass (kg); else the inertia results' mass, else the base's.
        #[arg(long)]
        mass_kg: Option<f64>,
        #[arg(long)]
        inertia_x: Option<PathBuf>,
        #[arg(long)]
        inertia_y: Option<PathBuf>,
        #[arg(long)]
        inertia_z: Option<PathBuf>,
        #[arg(long)]
        thrust: Option<PathBuf>,
        #[arg(long)]
        motor: Option<PathBuf>,
        /// How J_r follows from τ (docs/sysid.md).
        #[arg(long, value_enum, default_value_t = Rule::Step)]
        rotor_inertia: Rule,
        #[arg(long)]
        out: PathBuf,
    },
    /// Read a profile file as the sim would and print what it implies.
    Check { file: PathBuf },
    /// LQR design (thesis §7.2): the profile linearised at hover, integral states on x, y, z,
    /// psi, the 4×24 SGSF gain as a file for `crazyctl controller sgsf --file` or radiod's
    /// `[crazyflie.controller.sgsf]`.
    Lqr {
        /// A profile file (`sysid profile`), or a built-in name (thesis-none, thesis-240mah,
        /// thesis-380mah, cf2x).
        #[arg(long)]
        profile: String,
        /// Diagonal state weights, `name=value,...` (u v w p q r x y z phi theta psi, and
        /// int_x int_y int_z int_psi for the integrators; unnamed ones 0, and an integrator
        /// with weight 0 is left out). SI units: weight = 1/(largest acceptable error)².
        #[arg(long, default_value = lqr::DEFAULT_Q)]
        q: String,
        /// Diagonal input weights, `u_t=..,u_a=..,u_e=..,u_r=..` (1/command units²; all four).
        #[arg(long, default_value = lqr::DEFAULT_R)]
        r: String,
        /// Battery voltage to linearise at (V); default: a bench profile's supply, else 3.7.
        #[arg(long)]
        battery_v: Option<f64>,
        /// The firmware's battery compensation of u_T.
        #[arg(long, value_enum, default_value_t = Comp::Scale)]
        compensation: Comp,
        /// Write the gain file (TOML: k_s, k_i).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Write the linear model, the weights, X and K as JSON (full precision).
        #[arg(long)]
        json: Option<PathBuf>,
    },
}

#[derive(Clone, Copy, Debug, ValueEnum)]
enum Comp {
    /// Eq 5.2's scale (the firmware's default).
    Scale,
    None,
}

#[derive(Clone, Copy, Debug, ValueEnum)]
enum Rule {
    Step,
    Thesis,
}

/// Why a run failed: the input (exit status 2) or writing the output (1).
enum Failure {
    Input(anyhow::Error),
    Output(anyhow::Error),
}

fn input<T, E: Into<anyhow::Error>>(r: Result<T, E>, what: &Path) -> Result<T, Failure> {
    r.map_err(|e| Failure::Input(e.into().context(what.display().to_string())))
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(Failure::Input(e)) => {
            eprintln!("sysid: error: {e:#}");
            ExitCode::from(2)
        }
        Err(Failure::Output(e)) => {
            eprintln!("sysid: error: {e:#}");
            ExitCode::from(1)
        }
    }
}

fn read(path: &Path) -> Result<String, Failure> {
    let len = input(std::fs::metadata(path), path)?.len();
    if len > MAX_FILE_BYTES {
        return Err(Failure::Input(anyhow::anyhow!(
            "{}: {len} bytes, more than the {MAX_FILE_BYTES} sysid reads",
            path.display()
        )));
    }
    input(std::fs::read_to_string(path), path)
}

fn read_result<T: DeserializeOwned>(path: &Path) -> Result<T, Failure> {
    let text = read(path)?;
    input(toml::from_str(&text), path)
}

fn write_result<T: Serialize>(value: &T, out: Option<&Path>) -> Result<(), Failure> {
    let Some(path) = out else { return Ok(()) };
    let text = toml::to_string(value)
        .context("encoding the result")
        .map_err(Failure::Output)?;
    std::fs::write(path, text)
        .with_context(|| format!("writing {}", path.display()))
        .map_err(Failure::Output)?;
    println!("wrote {}", path.display());
    Ok(())
}

fn run(cli: Cli) -> Result<(), Failure> {
    match cli.cmd {
        Cmd::Inertia {
            csv,
            mass_kg,
            wire_separation_m,
            wire_length_m,
            mass_sigma_kg,
            wire_separation_sigma_m,
            wire_length_sigma_m,
            out,
        } => {
            let (t, y, signal) = input(inertia::parse(&read(&csv)?), &csv)?;
            let g = inertia::Geometry {
                mass_kg,
                wire_separation_m,
                wire_length_m,
                mass_sigma_kg,
                wire_separation_sigma_m,
                wire_length_sigma_m,
            };
            let r = input(inertia::identify(&t, &y, signal, g), &csv)?;
            println!(
                "{} samples ({:?}), amplitude {:.3} rad",
                r.samples, r.signal, r.amplitude_rad
            );
            println!(
                "natural frequency {:.5} rad/s, period {:.5} s",
                r.natural_frequency_rad_s, r.period_s
            );
            println!(
                "inertia {:.5e} kg m^2 ± {:.2e} (fit alone ± {:.2e}); linearised model {:.5e}",
                r.inertia_kg_m2,
                r.inertia_sigma_kg_m2,
                r.inertia_fit_sigma_kg_m2,
                r.linear_inertia_kg_m2
            );
            println!(
                "damping K/I {:.4} 1/rad, C/I {:.4} 1/s; residual RMS {:.3e}",
                r.quadratic_damping_per_rad, r.viscous_damping_per_s, r.residual_rms
            );
            write_result(&r, out.as_deref())
        }
        Cmd::Thrust {
            csv,
            offset,
            kv_rad_per_v_s,
            kq_a_per_nm,
            winding_resistance_ohm,
            no_load_current_a,
            full_scale,
            out,
        } => {
            let rows = input(thrust::parse(&read(&csv)?), &csv)?;
            let o = thrust::ThrustOptions {
                kv_rad_per_v_s,
                kq_a_per_nm,
                winding_resistance_ohm,
                no_load_current_a,
                full_scale,
                offset,
            };
            let r = input(thrust::identify(&rows, &o), &csv)?;
            println!(
                "{} operating points, {} rotor equations",
                r.rows, r.drag_equations
            );
            println!(
                "K_t = {:.5e} ± {:.2e} N/(rad/s)^2 (residual RMS {:.2e} N)",
                r.thrust_coeff_n_per_rad2_s2, r.thrust_coeff_se, r.thrust_residual_rms_n
            );
            if let (Some(v), Some(se)) = (r.thrust_offset_n, r.thrust_offset_se) {
                println!("thrust offset = {v:.5} ± {se:.2e} N");
            }
            println!(
                "K_d = {:.5e} ± {:.2e} N m/(rad/s)^2 (residual RMS {:.2e} N m)",
                r.drag_coeff_nm_per_rad2_s2, r.drag_coeff_se, r.drag_residual_rms_nm
            );
            write_result(&r, out.as_deref())
        }
        Cmd::Motor {
            csv,
            step_at_s,
            out,
        } => {
            let rec = input(motor::parse(&read(&csv)?), &csv)?;
            let r = input(motor::identify(&rec, step_at_s), &csv)?;
            println!(
                "{} samples, step at {:.4} s: {:.1} -> {:.1} rad/s",
                r.samples, r.step_time_s, r.initial_rad_s, r.final_rad_s
            );
            println!(
                "tau = {:.5} ± {:.1e} s (residual RMS {:.2} rad/s)",
                r.time_constant_s, r.time_constant_se, r.residual_rms_rad_s
            );
            if let Some(c) = r.crossing_time_constant_s {
                println!("63.2 % crossing after {c:.5} s");
            }
            if let Some(g) = r.static_gain_rad_s_per_command {
                println!("static gain {g:.5e} rad/s per command unit");
            }
            write_result(&r, out.as_deref())
        }
        Cmd::Profile {
            base,
            name,
            mass_kg,
            inertia_x,
            inertia_y,
            inertia_z,
            thrust,
            motor,
            rotor_inertia,
            out,
        } => {
            let base = sim::Profile::by_name(&base).map_err(|e| Failure::Input(e.into()))?;
            let opt = |p: &Option<PathBuf>| -> Result<Option<inertia::InertiaResult>, Failure> {
                p.as_deref().map(read_result).transpose()
            };
            let results = Results {
                mass_kg,
                inertia: [opt(&inertia_x)?, opt(&inertia_y)?, opt(&inertia_z)?],
                thrust: thrust.as_deref().map(read_result).transpose()?,
                motor: motor.as_deref().map(read_result).transpose()?,
                rotor_inertia: match rotor_inertia {
                    Rule::Step => RotorInertiaRule::Step,
                    Rule::Thesis => RotorInertiaRule::Thesis,
                },
            };
            let f = combine(&base, &name, &results).map_err(|e| Failure::Input(e.into()))?;
            let text = f
                .to_toml()
                .context("encoding the profile")
                .map_err(Failure::Output)?;
            std::fs::write(&out, text)
                .with_context(|| format!("writing {}", out.display()))
                .map_err(Failure::Output)?;
            println!("wrote {} (base {})", out.display(), base.name);
            summary(&f)
        }
        Cmd::Check { file } => {
            let f = input(ProfileFile::load(&read(&file)?), &file)?;
            summary(&f)
        }
        Cmd::Lqr {
            profile,
            q,
            r,
            battery_v,
            compensation,
            out,
            json,
        } => lqr_command(&profile, &q, &r, battery_v, compensation, out, json),
    }
}

/// A built-in profile by name, else a profile file.
fn load_profile(arg: &str) -> Result<sim::Profile, Failure> {
    if let Ok(p) = sim::Profile::by_name(arg) {
        return Ok(p);
    }
    let path = Path::new(arg);
    let f = input(ProfileFile::load(&read(path)?), path)?;
    f.to_sim()
        .map_err(|e| Failure::Input(anyhow::Error::from(e).context(arg.to_owned())))
}

fn lqr_command(
    profile_arg: &str,
    q: &str,
    r: &str,
    battery_v: Option<f64>,
    compensation: Comp,
    out: Option<PathBuf>,
    json: Option<PathBuf>,
) -> Result<(), Failure> {
    let bad = |e: anyhow::Error| Failure::Input(e);
    let profile = load_profile(profile_arg)?;
    let mut op = lqr::OperatingPoint::for_profile(&profile);
    if let Some(v) = battery_v {
        op.battery_v = v;
    }
    op.compensation = match compensation {
        Comp::Scale => lqr::Compensation::Scale,
        Comp::None => lqr::Compensation::None,
    };
    let weights =
        lqr::weights_from_text(q, r).map_err(|e| bad(anyhow::Error::from(e).context("--q/--r")))?;
    let model = lqr::linearise(&profile, &op).map_err(|e| bad(e.into()))?;
    let d = lqr::design(&model, &weights).map_err(|e| bad(e.into()))?;
    let h = &model.hover;
    println!(
        "hover: {:.1} rad/s per rotor, motor command {:.0} at {} V (base thrust {:.0}, eq 5.2 scale {:.4})",
        h.rotor_speed_rad_s, h.motor_command, h.battery_v, h.base_thrust, h.thrust_scale
    );
    println!(
        "B: w/u_t {:.4e}, p/u_a {:.4e}, q/u_e {:.4e}, r/u_r {:.4e}",
        model.b[(2, 0)],
        model.b[(3, 1)],
        model.b[(4, 2)],
        model.b[(5, 3)]
    );
    if h.drag_per_s != [0.0; 3] {
        let [du, dv, dw] = h.drag_per_s;
        println!("A: rotor drag {du:.4} /s on u, {dv:.4} on v, {dw:.4} on w");
    }
    let names = lqr::augmented_names(&d.integrated);
    for (row, input_name) in lqr::INPUT_NAMES.iter().enumerate() {
        let cells: Vec<String> = (0..d.solution.k.ncols())
            .filter(|&c| d.solution.k[(row, c)].abs() > 1e-9 * d.solution.k.amax())
            .map(|c| format!("{} {:.1}", names[c], d.solution.k[(row, c)]))
            .collect();
        println!("K {input_name}: {}", cells.join(", "));
    }
    println!(
        "closed loop: slowest decay {:.3} 1/s, fastest pole {:.2} rad/s; Riccati residual {:.1e} ({} sign + {} Newton iterations)",
        d.slowest_decay_per_s(),
        d.fastest_pole_rad_s(),
        d.solution.residual,
        d.solution.sign_iterations,
        d.solution.newton_iterations
    );
    if d.fastest_pole_rad_s() > 50.0 {
        eprintln!(
            "sysid: warning: a closed-loop pole at {:.0} rad/s is not far below the SGSF's 500 Hz: the continuous design may not hold there",
            d.fastest_pole_rad_s()
        );
    }
    if let Some(path) = json {
        let report = lqr::Report::new(&model, &op, &d);
        let text = serde_json::to_string_pretty(&report)
            .context("encoding the report")
            .map_err(Failure::Output)?;
        std::fs::write(&path, text)
            .with_context(|| format!("writing {}", path.display()))
            .map_err(Failure::Output)?;
        println!("wrote {}", path.display());
    }
    if let Some(path) = out {
        let header = format!(
            "SGSF gains K = [K_s | K_i] from `sysid lqr` (docs/sysid.md); u = -K_s (s - r) - K_i int(r - s).\n\
             Rows u_T u_A u_E u_R; columns u v w p q r x y z phi theta psi (K_i: their error integrals).\n\
             profile {profile_arg}, linearised at {} V, compensation {:?}\n\
             q = {q}\n\
             r = {r}\n\
             Load: crazyctl controller sgsf CF --file THIS, or paste into [crazyflie.controller.sgsf].",
            op.battery_v, op.compensation
        );
        let text = lqr::GainFile::from_matrix(&d.gain).to_toml(&header);
        std::fs::write(&path, text)
            .with_context(|| format!("writing {}", path.display()))
            .map_err(Failure::Output)?;
        println!("wrote {}", path.display());
    }
    Ok(())
}

fn summary(f: &ProfileFile) -> Result<(), Failure> {
    let p = f.to_sim().map_err(|e| Failure::Input(e.into()))?;
    let MotorFile::Dc {
        kv_rad_per_v_s,
        kq_a_per_nm,
        winding_resistance_ohm,
        ..
    } = f.motor;
    let tau0 = winding_resistance_ohm * kv_rad_per_v_s * kq_a_per_nm * p.rotor.inertia_kg_m2;
    let w_h = p.hover_rotor_speed_rad_s();
    let tau_h = p.rotor.inertia_kg_m2
        / (p.rotor.inertia_kg_m2 / tau0 + 2.0 * p.rotor.drag_coeff_nm_per_rad2_s2 * w_h);
    println!(
        "profile {:?}: mass {} kg, inertia ({:e}, {:e}, {:e}) kg m^2",
        f.name, p.mass_kg, p.inertia_kg_m2.x, p.inertia_kg_m2.y, p.inertia_kg_m2.z
    );
    println!(
        "K_t {:e}, K_d {:e}, J_r {:e}; hover at {:.0} rad/s per rotor",
        p.rotor.thrust_coeff_n_per_rad2_s2,
        p.rotor.drag_coeff_nm_per_rad2_s2,
        p.rotor.inertia_kg_m2,
        w_h
    );
    println!(
        "motor time constant: R_m K_v K_Q J_r = {tau0:.4} s; linearised at hover, with drag, {tau_h:.4} s"
    );
    Ok(())
}
