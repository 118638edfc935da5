//! The controller design step after the identification: the vehicle model linearised at hover,
//! an LQR with integral states on it, and the result in the 4×24 form the firmware's SGSF takes
//! over port 10 (thesis §7.2, `docs/protocol.md`).
//!
//! # The model (thesis §7.2.1, read as the firmware reads it)
//! States, in the SGSF's column order (`docs/thesis.md` item 3): `[u v w p q r x y z φ θ ψ]`,
//! SI units (m/s, rad/s, m, rad), NED; inputs `[u_T u_A u_E u_R]` in motor-command units, as
//! the firmware's mixer takes them (u_T the thrust correction added to the base thrust). The
//! rotor speeds are left out, as in the thesis: each motor sits at its steady state for its
//! command (the DC motor's closed form, or a first-order motor's map), so
//! `∂ω/∂m` is the slope of that map at hover.
//!
//! At hover (level, at rest, ψ = 0, every rotor at ω_h = √(m·g/4K_t)) eq 3.6 linearises to
//! `ẋ = u, ẏ = v, ż = w, φ̇ = p, θ̇ = q, ψ̇ = r, u̇ = −g·θ, v̇ = g·φ`, and the inputs act
//! through the mixer of eq 5.3 (with its halved u_A and u_E) and, for u_T, the firmware's
//! battery compensation (eq 5.2's scale at the design voltage): `ẇ = −ΣδT/m`, `ṗ = −Σ y_i δT_i
//! / I_xx`, `q̇ = Σ x_i δT_i / I_yy`, `ṙ = Σ −Γ_i δQ_i / I_zz`, with `δT_i = 2K_tω_h·∂ω/∂m·δm_i`
//! and `δQ_i = 2K_dω_h·∂ω/∂m·δm_i`. This is the structure of the thesis's (7.6); its numbers
//! follow from the profile (thesis-240mah at 3.7 V gives B(w, u_T) = −3.13·10⁻⁴ against the
//! printed −0.0003).
//!
//! # Rotor drag, when the profile has it (`cf2-realistic`)
//! A profile with [`sim::params::AeroParams::rotor_drag`] has Förster's body force
//! `F = K_aero·ω_sum·ᴮv`. At hover ω_sum = 4ω_h and the force's derivative with respect to the
//! rotor speeds is `K_aero·ᴮv = 0`, so it enters A alone, as a linear damping on the body
//! velocity: `u̇ += K_x·4ω_h/m · u`, and likewise v (K_y) and w (K_z). For cf2-realistic that
//! is −0.258 /s on u and v and −0.290 /s on w ([`Hover::drag_per_s`]). The profile's other
//! terms stay out of the model: ground effect depends on the height, which the hover model
//! does not fix (at the 1 m of chapter 7 its ratio is 1.00003, its slope 10⁻⁴ /m of thrust),
//! and the seeded motor spread is one vehicle's, not the type's; the design is for the
//! nominal vehicle out of ground effect.
//!
//! # The control law and the integrators (thesis §7.2.3, `firmware/core`'s sgsf.h)
//! The firmware computes `u = −K_s(s − r) − K_i ∫(r − s) dt`. For the design the integrator
//! states are `ξ_i = ∫(r − s)`, so `ξ̇_i = −(s − r)`: the augmented system
//! `A = [A_s 0; −E 0]`, `B = [B_s; 0]` of §7.2.3, with E selecting the integrated states, and
//! the LQR's `u = −Kξ` is the firmware's law with K's columns in place. Only integrators the
//! inputs can reach may be chosen: x, y, z and ψ. The integrals of φ and θ (which the thesis
//! hand-tuned) and of the velocities and rates are not independent of the other states in the
//! linear model (∫φ = v/g + const), so the LQR cannot place them: asking for one is the typed
//! error [`LqrError::Uncontrollable`]. Those columns stay 0.
//!
//! # Continuous, not discrete
//! The SGSF runs at 500 Hz; the design is continuous (as the thesis's and python-control's
//! `lqr`), and [`Design::fastest_pole_rad_s`] tells how far the closed loop is from that rate:
//! the design is only valid well below it (the tool warns above 50 rad/s; the Nyquist rate is
//! 1571 rad/s).

use crate::riccati::{self, CareError, CareSolution};
use nalgebra::{DMatrix, SMatrix, SVector};
use serde::Serialize;
use sim::params::{MotorModel, Profile, GRAVITY_M_S2};
use sim::powertrain::SPIN_AXIS_Z;
use thiserror::Error;

/// States of the model, in the SGSF's column order.
pub const STATES: usize = 12;
/// Inputs `[u_T u_A u_E u_R]`.
pub const INPUTS: usize = 4;
/// Columns of the firmware's gain matrix: the states, then the integrals of their errors.
pub const SGSF_COLS: usize = 24;

/// State names, as the weights are given on the command line.
pub const STATE_NAMES: [&str; STATES] = [
    "u", "v", "w", "p", "q", "r", "x", "y", "z", "phi", "theta", "psi",
];
/// Input names.
pub const INPUT_NAMES: [&str; INPUTS] = ["u_t", "u_a", "u_e", "u_r"];
/// The states whose integrals the LQR can place (x, y, z, ψ).
pub const INTEGRABLE: [usize; 4] = [6, 7, 8, 11];

/// Gain entries smaller than this fraction of the largest are written as 0 (see [`design`]).
pub const ZERO_FLOOR: f64 = 1e-12;

/// The firmware's nominal battery voltage (eq 5.2's 3.7 V).
pub const NOMINAL_BATTERY_V: f64 = 3.7;

/// The 12-state dynamics matrix.
pub type StateMatrix = SMatrix<f64, STATES, STATES>;
/// The 12×4 input matrix.
pub type InputMatrix = SMatrix<f64, STATES, INPUTS>;
/// The firmware's 4×24 gain matrix `K = [K_s | K_i]`.
pub type SgsfMatrix = SMatrix<f64, INPUTS, SGSF_COLS>;

/// The firmware's battery compensation of u_T (thesis §5.3.1).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Compensation {
    /// u_T goes to the mixer as is.
    None,
    /// Eq 5.2: u_T · s(V_b) before the mixer (the firmware's default).
    #[default]
    Scale,
}

/// Where the model is linearised.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct OperatingPoint {
    /// Battery voltage under the hover load (V). Ignored by a first-order motor.
    pub battery_v: f64,
    pub compensation: Compensation,
}

impl OperatingPoint {
    /// A bench profile's supply voltage, else [`NOMINAL_BATTERY_V`]; eq 5.2.
    pub fn for_profile(p: &Profile) -> OperatingPoint {
        OperatingPoint {
            battery_v: match p.power {
                sim::params::PowerSource::Bench { voltage_v } => voltage_v,
                sim::params::PowerSource::Lipo(_) => NOMINAL_BATTERY_V,
            },
            compensation: Compensation::Scale,
        }
    }
}

/// The hover the model is linearised about.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Hover {
    pub rotor_speed_rad_s: f64,
    /// The command each motor gets (0..65535 scale, unrounded).
    pub motor_command: f64,
    /// Eq 5.2's factor at the design voltage (1 without compensation).
    pub thrust_scale: f64,
    /// The base thrust that gives it: motor command / thrust scale.
    pub base_thrust: f64,
    /// ∂ω/∂m at hover (rad/s per command unit).
    pub rotor_speed_per_command: f64,
    pub battery_v: f64,
    /// The rotor drag's linear damping at hover on u, v, w (1/s, ≤ 0; 0 without drag).
    pub drag_per_s: [f64; 3],
}

/// The linear model at hover.
#[derive(Debug, Clone, PartialEq)]
pub struct LinearModel {
    pub a: StateMatrix,
    pub b: InputMatrix,
    pub hover: Hover,
}

/// Diagonal LQR weights.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Weights {
    /// On each state's squared error (`1/m²`, `s²/m²`, `1/rad²`, …).
    pub state: SVector<f64, STATES>,
    /// On each state error's squared integral; a state with weight 0 gets no integrator.
    pub integral: SVector<f64, STATES>,
    /// On each input's square (1/command²); all > 0.
    pub input: SVector<f64, INPUTS>,
}

/// Why there is no design.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum LqrError {
    #[error("the operating point's battery voltage {0} V is not finite and > 0")]
    BadVoltage(f64),
    #[error("the hover needs a motor command of {command:.0}, outside {min_to_spin}..=65535 (at {battery_v} V)")]
    NoHover {
        command: f64,
        min_to_spin: u16,
        battery_v: f64,
    },
    #[error("the motor's command-to-speed slope at hover is {0}, not finite and > 0")]
    FlatMotor(f64),
    #[error("weight {name} = {value} is not finite and >= 0")]
    BadStateWeight { name: String, value: f64 },
    #[error("input weight {name} = {value} is not finite and > 0")]
    BadInputWeight { name: String, value: f64 },
    #[error("{name} cannot be stabilised at hover: no input reaches that mode of the linear model (only x, y, z and psi can be integrated)")]
    Uncontrollable { name: String },
    #[error("{name} is part of a mode at hover that no weight sees: give it (or what it integrates to) a weight")]
    Undetectable { name: String },
    #[error("Riccati equation: {0}")]
    Riccati(CareError),
}

/// The names of the augmented state vector: the 12 states, then `int_<state>` for each
/// integrated one.
pub fn augmented_names(integrated: &[usize]) -> Vec<String> {
    let mut v: Vec<String> = STATE_NAMES.iter().map(|s| (*s).to_owned()).collect();
    v.extend(
        integrated
            .iter()
            .map(|&i| format!("int_{}", STATE_NAMES[i])),
    );
    v
}

/// Eq 5.2's scale as the firmware computes it (`rfw_thrust_scale`): `1 + (3.7 − V)/3.7` from
/// 3.2 V up, continued below 3.2 V with 1/V.
pub fn thrust_scale_eq_5_2(battery_v: f64) -> f64 {
    const LINEAR_MIN_V: f64 = 3.2;
    if battery_v < LINEAR_MIN_V {
        (1.0 + (NOMINAL_BATTERY_V - LINEAR_MIN_V) / NOMINAL_BATTERY_V) * (LINEAR_MIN_V / battery_v)
    } else {
        1.0 + (NOMINAL_BATTERY_V - battery_v) / NOMINAL_BATTERY_V
    }
}

/// The hover of `p` at `op`.
pub fn hover(p: &Profile, op: &OperatingPoint) -> Result<Hover, LqrError> {
    let v = op.battery_v;
    if !(v.is_finite() && v > 0.0) {
        return Err(LqrError::BadVoltage(v));
    }
    let w = p.hover_rotor_speed_rad_s();
    let kd = p.rotor.drag_coeff_nm_per_rad2_s2;
    let full = f64::from(p.commands.full_scale);
    let (command, slope) = match &p.motor {
        MotorModel::DcMotor(m) => {
            // Steady state: duty·V = ω/K_v + R_m·(i_f + K_Q·K_d·ω²), duty = m / full scale.
            let uv = w / m.kv_rad_per_v_s
                + m.winding_resistance_ohm * (m.no_load_current_a + m.kq_a_per_nm * kd * w * w);
            let duv_dw =
                1.0 / m.kv_rad_per_v_s + 2.0 * m.winding_resistance_ohm * m.kq_a_per_nm * kd * w;
            (uv / v * full, v / full / duv_dw)
        }
        MotorModel::FirstOrder(f) => {
            let rad_s_per_rpm = 2.0 * core::f64::consts::PI / 60.0;
            (
                (w / rad_s_per_rpm - f.rpm_offset) / f.rpm_per_command,
                f.rpm_per_command * rad_s_per_rpm,
            )
        }
    };
    if !(command.is_finite()
        && command >= f64::from(p.commands.min_to_spin)
        && command <= f64::from(u16::MAX))
    {
        return Err(LqrError::NoHover {
            command,
            min_to_spin: p.commands.min_to_spin,
            battery_v: v,
        });
    }
    if !(slope.is_finite() && slope > 0.0) {
        return Err(LqrError::FlatMotor(slope));
    }
    let thrust_scale = match op.compensation {
        Compensation::None => 1.0,
        Compensation::Scale => thrust_scale_eq_5_2(v),
    };
    // Förster's F = K_aero·ω_sum·v at ω_sum = 4ω_h, per unit mass.
    let drag_per_s = p.aero.and_then(|a| a.rotor_drag).map_or([0.0; 3], |d| {
        (d.k_aero_kg_per_rad * (4.0 * w / p.mass_kg)).into()
    });
    Ok(Hover {
        rotor_speed_rad_s: w,
        motor_command: command,
        thrust_scale,
        base_thrust: command / thrust_scale,
        rotor_speed_per_command: slope,
        battery_v: v,
        drag_per_s,
    })
}

/// Linearises `p` at hover (see the module docs).
pub fn linearise(p: &Profile, op: &OperatingPoint) -> Result<LinearModel, LqrError> {
    let h = hover(p, op)?;
    let g = GRAVITY_M_S2;
    let mut a = StateMatrix::zeros();
    // Kinematics: position and Euler-angle rates (body = yaw-aligned = NED at hover).
    for i in 0..3 {
        a[(6 + i, i)] = 1.0;
        a[(9 + i, 3 + i)] = 1.0;
    }
    // Gravity through the tilt.
    a[(0, 10)] = -g;
    a[(1, 9)] = g;
    // Rotor drag: a damping on the body velocity (module docs).
    a.fixed_view_mut::<3, 3>(0, 0)
        .set_diagonal(&SVector::<f64, 3>::from(h.drag_per_s));

    // Motor commands from the inputs: the firmware's mixer (eq 5.3, u_A and u_E halved), u_T
    // through the battery compensation.
    let s = h.thrust_scale;
    #[rustfmt::skip]
    let mix = SMatrix::<f64, 4, INPUTS>::new(
        s, -0.5,  0.5,  1.0,
        s, -0.5, -0.5, -1.0,
        s,  0.5, -0.5,  1.0,
        s,  0.5,  0.5, -1.0,
    );
    // Force and torques from each motor's command: [F_z, L, M, N] per unit δm_i.
    let dw = h.rotor_speed_per_command;
    let dt = 2.0 * p.rotor.thrust_coeff_n_per_rad2_s2 * h.rotor_speed_rad_s * dw;
    let dq = 2.0 * p.rotor.drag_coeff_nm_per_rad2_s2 * h.rotor_speed_rad_s * dw;
    let hubs = p.geometry.hub_positions_body_m();
    let mut wrench = SMatrix::<f64, 4, 4>::zeros();
    for (i, (hub, spin)) in hubs.iter().zip(SPIN_AXIS_Z).enumerate() {
        wrench[(0, i)] = -dt;
        wrench[(1, i)] = -hub.y * dt;
        wrench[(2, i)] = hub.x * dt;
        wrench[(3, i)] = -spin * dq;
    }
    let per_input = wrench * mix;
    let inv = SVector::<f64, 4>::new(
        1.0 / p.mass_kg,
        1.0 / p.inertia_kg_m2.x,
        1.0 / p.inertia_kg_m2.y,
        1.0 / p.inertia_kg_m2.z,
    );
    let mut b = InputMatrix::zeros();
    for (row, state) in [2usize, 3, 4, 5].into_iter().enumerate() {
        for col in 0..INPUTS {
            b[(state, col)] = per_input[(row, col)] * inv[row];
        }
    }
    Ok(LinearModel { a, b, hover: h })
}

/// An LQR design and what it was made from.
#[derive(Debug, Clone, PartialEq)]
pub struct Design {
    /// The firmware's `K = [K_s | K_i]`: the LQR's K in the SGSF's columns, with entries below
    /// [`ZERO_FLOOR`] of the largest set to 0.
    pub gain: SgsfMatrix,
    /// The integrated states (indices into [`STATE_NAMES`]), in the augmented order.
    pub integrated: Vec<usize>,
    /// The augmented system and weights the Riccati equation was solved for.
    pub a: DMatrix<f64>,
    pub b: DMatrix<f64>,
    pub q: DMatrix<f64>,
    pub r: DMatrix<f64>,
    pub solution: CareSolution,
}

impl Design {
    /// The largest |λ| of the closed loop (rad/s).
    pub fn fastest_pole_rad_s(&self) -> f64 {
        self.solution
            .closed_loop_eigenvalues
            .iter()
            .map(|(re, im)| re.hypot(*im))
            .fold(0.0, f64::max)
    }

    /// The real part of the slowest closed-loop eigenvalue (1/s, negative).
    pub fn slowest_decay_per_s(&self) -> f64 {
        self.solution
            .closed_loop_eigenvalues
            .iter()
            .map(|e| e.0)
            .fold(f64::NEG_INFINITY, f64::max)
    }
}

/// The LQR for `model` with integrators where `w.integral` is non-zero.
pub fn design(model: &LinearModel, w: &Weights) -> Result<Design, LqrError> {
    for (i, &v) in w.state.iter().enumerate() {
        if !(v.is_finite() && v >= 0.0) {
            return Err(LqrError::BadStateWeight {
                name: STATE_NAMES[i].to_owned(),
                value: v,
            });
        }
    }
    for (i, &v) in w.integral.iter().enumerate() {
        if !(v.is_finite() && v >= 0.0) {
            return Err(LqrError::BadStateWeight {
                name: format!("int_{}", STATE_NAMES[i]),
                value: v,
            });
        }
    }
    for (i, &v) in w.input.iter().enumerate() {
        if !(v.is_finite() && v > 0.0) {
            return Err(LqrError::BadInputWeight {
                name: INPUT_NAMES[i].to_owned(),
                value: v,
            });
        }
    }
    let integrated: Vec<usize> = (0..STATES).filter(|&i| w.integral[i] > 0.0).collect();
    let n = STATES + integrated.len();
    let mut a = DMatrix::zeros(n, n);
    a.view_mut((0, 0), (STATES, STATES)).copy_from(&model.a);
    for (k, &i) in integrated.iter().enumerate() {
        a[(STATES + k, i)] = -1.0;
    }
    let mut b = DMatrix::zeros(n, INPUTS);
    b.view_mut((0, 0), (STATES, INPUTS)).copy_from(&model.b);
    let mut qd: Vec<f64> = w.state.iter().copied().collect();
    qd.extend(integrated.iter().map(|&i| w.integral[i]));
    let q = DMatrix::from_diagonal(&nalgebra::DVector::from_vec(qd));
    let r = DMatrix::from_diagonal(&nalgebra::DVector::from_iterator(
        INPUTS,
        w.input.iter().copied(),
    ));
    let names = augmented_names(&integrated);
    let name = |index: usize| names.get(index).cloned().unwrap_or_default();
    let solution = riccati::solve(&a, &b, &q, &r).map_err(|e| match e {
        CareError::Uncontrollable { index } => LqrError::Uncontrollable { name: name(index) },
        CareError::Undetectable { index } => LqrError::Undetectable { name: name(index) },
        e => LqrError::Riccati(e),
    })?;
    let mut gain = SgsfMatrix::zeros();
    for row in 0..INPUTS {
        for col in 0..STATES {
            gain[(row, col)] = solution.k[(row, col)];
        }
        for (k, &i) in integrated.iter().enumerate() {
            gain[(row, STATES + i)] = solution.k[(row, STATES + k)];
        }
    }
    // Entries that the model's structure makes zero come out of the solve as rounding noise
    // (1e-24 beside 1e5); the file gets exact zeros. The threshold is far below the f32 the
    // gains travel in (6e-8 relative).
    let floor = ZERO_FLOOR * gain.amax();
    gain.apply(|v| {
        if v.abs() < floor {
            *v = 0.0;
        }
    });
    Ok(Design {
        gain,
        integrated,
        a,
        b,
        q,
        r,
        solution,
    })
}

/// The gain file: `k_s` and `k_i`, 4 rows of 12, exactly the table radiod's config takes as
/// `[crazyflie.controller.sgsf]` and that `crazyctl controller sgsf --file` reads.
#[derive(Debug, Clone, PartialEq, Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GainFile {
    pub k_s: Vec<Vec<f64>>,
    pub k_i: Vec<Vec<f64>>,
}

impl GainFile {
    pub fn from_matrix(k: &SgsfMatrix) -> GainFile {
        let rows = |off: usize| -> Vec<Vec<f64>> {
            (0..INPUTS)
                .map(|r| (0..STATES).map(|c| k[(r, off + c)]).collect())
                .collect()
        };
        GainFile {
            k_s: rows(0),
            k_i: rows(STATES),
        }
    }

    /// The matrix, if the file has 4 rows of 12 finite values in each table.
    pub fn to_matrix(&self) -> Option<SgsfMatrix> {
        let ok = |t: &Vec<Vec<f64>>| {
            t.len() == INPUTS
                && t.iter()
                    .all(|r| r.len() == STATES && r.iter().all(|v| v.is_finite()))
        };
        if !(ok(&self.k_s) && ok(&self.k_i)) {
            return None;
        }
        let mut k = SgsfMatrix::zeros();
        for (r, (s, i)) in self.k_s.iter().zip(&self.k_i).enumerate() {
            for c in 0..STATES {
                k[(r, c)] = s[c];
                k[(r, STATES + c)] = i[c];
            }
        }
        Some(k)
    }

    /// The file's text: `header` as `#` comment lines, then the two tables, one row per line.
    pub fn to_toml(&self, header: &str) -> String {
        let mut out = String::new();
        for line in header.lines() {
            out.push_str("# ");
            out.push_str(line);
            out.push('\n');
        }
        for (name, t) in [("k_s", &self.k_s), ("k_i", &self.k_i)] {
            out.push_str(name);
            out.push_str(" = [\n");
            for row in t {
                let cells: Vec<String> = row.iter().map(|v| format!("{v:?}")).collect();
                out.push_str("  [");
                out.push_str(&cells.join(", "));
                out.push_str("],\n");
            }
            out.push_str("]\n");
        }
        out
    }
}

/// Everything a check against another solver needs, for JSON: full-precision numbers.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Report {
    pub states: Vec<String>,
    pub inputs: Vec<String>,
    pub hover: Hover,
    pub operating_point: OperatingPoint,
    /// The 12-state model.
    pub a_s: Vec<Vec<f64>>,
    pub b_s: Vec<Vec<f64>>,
    /// The augmented system the Riccati equation was solved for.
    pub a: Vec<Vec<f64>>,
    pub b: Vec<Vec<f64>>,
    pub q: Vec<Vec<f64>>,
    pub r: Vec<Vec<f64>>,
    /// Its solution and gain (4 × n), u = −K·ξ.
    pub x: Vec<Vec<f64>>,
    pub k: Vec<Vec<f64>>,
    /// The firmware's 4×24 matrix.
    pub k_sgsf: Vec<Vec<f64>>,
    pub closed_loop_eigenvalues: Vec<(f64, f64)>,
    pub residual: f64,
    pub sign_iterations: usize,
    pub newton_iterations: usize,
}

fn rows<R: nalgebra::Dim, C: nalgebra::Dim, S: nalgebra::RawStorage<f64, R, C>>(
    m: &nalgebra::Matrix<f64, R, C, S>,
) -> Vec<Vec<f64>> {
    m.row_iter().map(|r| r.iter().copied().collect()).collect()
}

impl Report {
    pub fn new(model: &LinearModel, op: &OperatingPoint, d: &Design) -> Report {
        Report {
            states: augmented_names(&d.integrated),
            inputs: INPUT_NAMES.iter().map(|s| (*s).to_owned()).collect(),
            hover: model.hover,
            operating_point: *op,
            a_s: rows(&model.a),
            b_s: rows(&model.b),
            a: rows(&d.a),
            b: rows(&d.b),
            q: rows(&d.q),
            r: rows(&d.r),
            x: rows(&d.solution.x),
            k: rows(&d.solution.k),
            k_sgsf: rows(&d.gain),
            closed_loop_eigenvalues: d.solution.closed_loop_eigenvalues.clone(),
            residual: d.solution.residual,
            sign_iterations: d.solution.sign_iterations,
            newton_iterations: d.solution.newton_iterations,
        }
    }
}

/// Parses `name=value,name=value` into the weights whose names are in `names` (others are
/// errors); unnamed entries keep `default`.
pub fn parse_weights(text: &str, names: &[&str], default: f64) -> Result<Vec<f64>, WeightSyntax> {
    let mut out = vec![default; names.len()];
    for item in text.split(',').map(str::trim).filter(|s| !s.is_empty()) {
        let (name, value) = item
            .split_once('=')
            .ok_or_else(|| WeightSyntax::NotAPair(item.to_owned()))?;
        let (name, value) = (name.trim(), value.trim());
        let i = names
            .iter()
            .position(|n| *n == name)
            .ok_or_else(|| WeightSyntax::UnknownName {
                name: name.to_owned(),
                known: names.join(", "),
            })?;
        let v: f64 = value.parse().map_err(|_| WeightSyntax::NotANumber {
            name: name.to_owned(),
            value: value.to_owned(),
        })?;
        out[i] = v;
    }
    Ok(out)
}

/// A weight list that does not parse.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum WeightSyntax {
    #[error("{0:?} is not name=value")]
    NotAPair(String),
    #[error("unknown name {name:?} (known: {known})")]
    UnknownName { name: String, known: String },
    #[error("{name}: {value:?} is not a number")]
    NotANumber { name: String, value: String },
}

/// The names `--q` takes: the states, then `int_x`, `int_y`, `int_z`, `int_psi`, … for the
/// integral of each state's error (only x, y, z and psi can be placed).
pub fn q_names() -> Vec<String> {
    augmented_names(&(0..STATES).collect::<Vec<_>>())
}

/// The state weights of the default design, the one flown in `docs/sim.md`. By Bryson's rule
/// (weight = 1/largest²): 1 m of x/y error, 0.32 m of z, 0.32 rad of yaw, 2 m/s horizontally
/// and 1 m/s vertically, the tilt left almost free (3 rad) for the position loops to use, and
/// slow integrators (10 m·s on x/y, 1 m·s on z): the gains come out near the thesis's
/// hand-tuned K_s and K_i (K(u_A, y) 10 740 against 5 119, K_i(u_A, y) −1 000 against −1 000).
pub const DEFAULT_Q: &str = "u=0.25,v=0.25,w=1,x=1,y=1,z=10,phi=0.1,theta=0.1,psi=10,int_x=0.01,int_y=0.01,int_z=1,int_psi=1";
/// The input weights of the default design: 1/(10 000 command units)² on each.
pub const DEFAULT_R: &str = "u_t=1e-8,u_a=1e-8,u_e=1e-8,u_r=1e-8";

/// Builds [`Weights`] from the `--q` and `--r` forms.
pub fn weights_from_text(q: &str, r: &str) -> Result<Weights, WeightSyntax> {
    let names = q_names();
    let refs: Vec<&str> = names.iter().map(String::as_str).collect();
    let qv = parse_weights(q, &refs, 0.0)?;
    let rv = parse_weights(r, &INPUT_NAMES, f64::NAN)?;
    Ok(Weights {
        state: SVector::<f64, STATES>::from_iterator(qv.iter().copied().take(STATES)),
        integral: SVector::<f64, STATES>::from_iterator(qv.iter().copied().skip(STATES)),
        input: SVector::<f64, INPUTS>::from_iterator(rv.iter().copied()),
    })
}

#[cfg(test)]
mod tests;
