//! Motor commands → rotor speeds → body force and torque (thesis §3.3, §6.5, eq 5.3).
//!
//! - Command: a `u16` PWM command; below P_⊥ (1400) the duty is 0, otherwise
//!   `duty = command / P_⊤` with P_⊤ = 65 536 (table 6.2a).
//! - Motor (profile `DcMotor`, §3.3.2 with K_Q as a divisor, errata):
//!   `J_r·ω̇ = i_m/K_Q − i_f/K_Q − K_d·ω²`, `i_m = (duty·V_b − ω/K_v)/R_m`.
//!   `i_m` is clamped at ≥ 0: the Crazyflie's low-side MOSFET with a flyback diode cannot drive
//!   current backwards, so a motor coasts down on drag and friction rather than braking. The
//!   no-load current i_f acts as Coulomb friction: it stops a motor but never turns it backwards.
//!   Battery current is `duty·i_m` (averaged PWM conserves power).
//! - Rotor: thrust `K_t·ω²` along −b_z; drag torque `Q = −K_d·ω²·Γ_i` (§3.3.1).
//! - Spin directions (errata 2): the mixer of eq 5.3 pairs the diagonals 1–3 and 2–4 in its yaw
//!   column (+1, −1, +1, −1), and a positive u_R must give a positive yaw torque (nose right,
//!   about +b_z in NED). So rotors 1 and 3 spin about −b_z (counter-clockwise seen from above)
//!   with Γ = (0, 0, −1), giving reaction torque +K_d·ω² on the body; rotors 2 and 4 spin about +b_z.
//!   Section 6.5's "1 and 2 / 3 and 4" pairing is not used.
//! - Geometry (errata 1): the X layout of [`Geometry`](crate::params::Geometry); roll torque is
//!   `L = −Σ y_i·T_i`, pitch torque `M = Σ x_i·T_i`.
//!
//! Deliberately absent, as in eq 3.6: the reaction torque of rotor acceleration (J_r·ω̇) and
//! gyroscopic precession of the rotors; J_r enters only the motor ODE. K_H and δT are 0 (§6.5).

use crate::math::Vec3;
use crate::params::{CommandLimits, MotorModel, Profile};
use crate::rng::Rng;

/// Γ_i · b_z for rotors 1..4: −1 spins about −b_z (CCW from above), +1 about +b_z.
pub const SPIN_AXIS_Z: [f64; 4] = [-1.0, 1.0, -1.0, 1.0];

const RPM_TO_RAD_S: f64 = 2.0 * core::f64::consts::PI / 60.0;

/// Per-rotor drive held over a step: for the DC motor `duty·V_b` (V), for a first-order motor
/// the target speed (rad/s). Computed once per step by [`Powertrain::drive`] so that the RK4
/// stages do no division and no command decoding.
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub struct Drive(pub [f64; 4]);

/// The motor constants, pre-divided (the RK4 inner loop runs 16 times per vehicle per step).
#[derive(Clone, Copy, Debug, PartialEq)]
enum Fast {
    Dc {
        inv_kv: f64,
        inv_r: f64,
        i_f: f64,
        /// 1 / (K_Q·J_r) per rotor: current → angular acceleration.
        inv_kq_jr: [f64; 4],
        /// K_d / J_r per rotor.
        kd_over_jr: [f64; 4],
    },
    FirstOrder {
        /// 1/τ per rotor.
        inv_tau: [f64; 4],
    },
}

/// One vehicle's four motors and rotors (the constants only; speeds live in the vehicle state).
#[derive(Clone, Debug, PartialEq)]
pub struct Powertrain {
    /// K_t per rotor (equal unless the profile has a motor spread).
    kt: [f64; 4],
    /// The profile's K_t.
    kt_nominal: f64,
    kd: f64,
    motor: MotorModel,
    fast: Fast,
    limits: CommandLimits,
    inv_full_scale: f64,
    hubs_body_m: [Vec3; 4],
}

impl Powertrain {
    /// The profile's nominal powertrain: four identical motors and rotors (a profile's
    /// `motor_variation` is applied only by [`Powertrain::with_variation`]).
    pub fn new(profile: &Profile) -> Self {
        Self::with_scales(profile, [1.0; 4], [1.0; 4])
    }

    /// The powertrain of one vehicle of `profile`: with the profile's per-motor spread
    /// ([`crate::params::MotorVariationParams`]) drawn from `rng` (eight normals, rotor 1's K_t and τ
    /// first), else [`Powertrain::new`] without touching `rng`.
    pub fn with_variation(profile: &Profile, rng: &mut Rng) -> Self {
        let Some(v) = profile.aero.and_then(|a| a.motor_variation) else {
            return Self::new(profile);
        };
        let (mut kt, mut tau) = ([1.0; 4], [1.0; 4]);
        for (k, t) in kt.iter_mut().zip(&mut tau) {
            *k = 1.0 + v.thrust_coeff_rel_std * rng.normal().clamp(-3.0, 3.0);
            *t = 1.0 + v.time_constant_rel_std * rng.normal().clamp(-3.0, 3.0);
        }
        Self::with_scales(profile, kt, tau)
    }

    /// K_t and τ of each rotor scaled (by factors ≥ 0.4, as `with_variation` draws them).
    fn with_scales(profile: &Profile, kt_scale: [f64; 4], tau_scale: [f64; 4]) -> Self {
        let jr = profile.rotor.inertia_kg_m2;
        let kd = profile.rotor.drag_coeff_nm_per_rad2_s2;
        let fast = match &profile.motor {
            // τ = R_m·K_v·K_Q·J_r: the spread goes through J_r, so the steady state is kept.
            MotorModel::DcMotor(m) => Fast::Dc {
                inv_kv: 1.0 / m.kv_rad_per_v_s,
                inv_r: 1.0 / m.winding_resistance_ohm,
                i_f: m.no_load_current_a,
                inv_kq_jr: tau_scale.map(|s| 1.0 / (m.kq_a_per_nm * jr * s)),
                kd_over_jr: tau_scale.map(|s| kd / (jr * s)),
            },
            MotorModel::FirstOrder(f) => Fast::FirstOrder {
                inv_tau: tau_scale.map(|s| 1.0 / (f.time_constant_s * s)),
            },
        };
        // A scale of 1 multiplies exactly, so a vehicle without a spread has the profile's
        // constants bit for bit.
        Self {
            kt: kt_scale.map(|s| profile.rotor.thrust_coeff_n_per_rad2_s2 * s),
            kt_nominal: profile.rotor.thrust_coeff_n_per_rad2_s2,
            kd,
            motor: profile.motor,
            fast,
            limits: profile.commands,
            inv_full_scale: 1.0 / f64::from(profile.commands.full_scale),
            hubs_body_m: profile.geometry.hub_positions_body_m(),
        }
    }

    /// PWM duty in [0, 1) for a command: 0 below P_⊥, else command / P_⊤.
    pub fn duty(&self, command: u16) -> f64 {
        if command < self.limits.min_to_spin || command <= self.limits.min {
            0.0
        } else {
            (f64::from(command) * self.inv_full_scale).min(1.0)
        }
    }

    /// [`Powertrain::duty`] of each command.
    pub fn duties(&self, commands: &[u16; 4]) -> [f64; 4] {
        commands.map(|c| self.duty(c))
    }

    /// The drive of each rotor for `commands` at battery voltage `v_b`, held over a step.
    pub fn drive(&self, commands: &[u16; 4], v_b: f64) -> Drive {
        self.drive_with_duties(commands, &self.duties(commands), v_b)
    }

    /// [`Powertrain::drive`] with the commands' duties already worked out
    /// ([`Powertrain::duties`]): a vehicle's step needs them twice, here and for the battery
    /// current.
    pub(crate) fn drive_with_duties(
        &self,
        commands: &[u16; 4],
        duties: &[f64; 4],
        v_b: f64,
    ) -> Drive {
        match self.fast {
            Fast::Dc { .. } => Drive(duties.map(|d| d * v_b)),
            Fast::FirstOrder { .. } => Drive(commands.map(|c| self.first_order_target_rad_s(c))),
        }
    }

    /// dω/dt of each rotor (rad/s²) at speeds `omega` under `drive`.
    #[inline(always)]
    pub fn rotor_accelerations(&self, omega_rad_s: &[f64; 4], drive: &Drive) -> [f64; 4] {
        let mut out = [0.0; 4];
        match self.fast {
            Fast::Dc {
                inv_kv,
                inv_r,
                i_f,
                inv_kq_jr,
                kd_over_jr,
            } => {
                let each = omega_rad_s
                    .iter()
                    .zip(&drive.0)
                    .zip(inv_kq_jr)
                    .zip(kd_over_jr);
                for (o, (((&omega, &dv), inv_kq_jr), kd_over_jr)) in out.iter_mut().zip(each) {
                    let w = omega.max(0.0);
                    let i_m = ((dv - w * inv_kv) * inv_r).max(0.0);
                    *o = if w <= 0.0 {
                        // Static: friction holds the rotor until the drive exceeds it.
                        (i_m - i_f).max(0.0) * inv_kq_jr
                    } else {
                        (i_m - i_f) * inv_kq_jr - kd_over_jr * w * w
                    };
                }
            }
            Fast::FirstOrder { inv_tau } => {
                let each = omega_rad_s.iter().zip(&drive.0).zip(inv_tau);
                for (o, ((&omega, &target), inv_tau)) in out.iter_mut().zip(each) {
                    *o = (target - omega.max(0.0)) * inv_tau;
                }
            }
        }
        out
    }

    /// dω/dt of one rotor (rad/s²) at speed `omega` under `command` and battery voltage `v_b`.
    pub fn rotor_acceleration(&self, omega_rad_s: f64, command: u16, v_b: f64) -> f64 {
        let d = self.drive(&[command; 4], v_b);
        self.rotor_accelerations(&[omega_rad_s; 4], &d)[0]
    }

    fn first_order_target_rad_s(&self, command: u16) -> f64 {
        match &self.motor {
            MotorModel::FirstOrder(f) if self.duty(command) > 0.0 => {
                (f.rpm_per_command * f64::from(command) + f.rpm_offset) * RPM_TO_RAD_S
            }
            _ => 0.0,
        }
    }

    /// Thrust of one rotor with the profile's nominal K_t at `omega` (N); with a motor
    /// spread, [`Powertrain::rotor_thrust_n`] gives each rotor's own.
    pub fn thrust_n(&self, omega_rad_s: f64) -> f64 {
        let w = omega_rad_s.max(0.0);
        self.kt_nominal * w * w
    }

    /// Thrust of rotor `index` (0..4, clamped) at `omega` (N).
    pub fn rotor_thrust_n(&self, index: usize, omega_rad_s: f64) -> f64 {
        let w = omega_rad_s.max(0.0);
        self.kt
            .get(index.min(3))
            .copied()
            .unwrap_or(self.kt_nominal)
            * w
            * w
    }

    /// K_t of each rotor (N per (rad/s)²).
    pub fn thrust_coeffs(&self) -> [f64; 4] {
        self.kt
    }

    /// Total thrust of the four rotors (N).
    #[inline]
    pub fn total_thrust_n(&self, omega_rad_s: &[f64; 4]) -> f64 {
        omega_rad_s
            .iter()
            .zip(self.kt)
            .map(|(&w, kt)| {
                let w = w.max(0.0);
                kt * w * w
            })
            .sum()
    }

    /// [`Powertrain::total_thrust_n`] with rotor `i`'s thrust times `ratio[i]` (ground effect).
    #[inline]
    pub fn total_thrust_scaled_n(&self, omega_rad_s: &[f64; 4], ratio: &[f64; 4]) -> f64 {
        omega_rad_s
            .iter()
            .zip(self.kt)
            .zip(ratio)
            .map(|((&w, kt), r)| {
                let w = w.max(0.0);
                kt * w * w * r
            })
            .sum()
    }

    /// Body force (thrust only; gravity is the rigid body's) and torque for rotor speeds (rad/s).
    #[inline(always)]
    pub fn wrench(&self, omega_rad_s: &[f64; 4]) -> (Vec3, Vec3) {
        let mut thrust = 0.0;
        let mut torque = Vec3::zeros();
        let each = omega_rad_s.iter().zip(&self.hubs_body_m).zip(SPIN_AXIS_Z);
        for (((&omega, hub), spin), kt) in each.zip(self.kt) {
            let w = omega.max(0.0);
            let t = kt * w * w;
            thrust += t;
            // r × (0, 0, −T) = (−y·T, x·T, 0), plus the drag reaction −K_d·ω²·Γ_i.
            torque += Vec3::new(-hub.y * t, hub.x * t, -self.kd * w * w * spin);
        }
        (Vec3::new(0.0, 0.0, -thrust), torque)
    }

    /// [`Powertrain::wrench`] with rotor `i`'s thrust times `ratio[i]` (ground effect; the
    /// drag torque is left at its free-air value).
    #[inline(always)]
    pub fn wrench_scaled(&self, omega_rad_s: &[f64; 4], ratio: &[f64; 4]) -> (Vec3, Vec3) {
        let mut thrust = 0.0;
        let mut torque = Vec3::zeros();
        let each = omega_rad_s.iter().zip(&self.hubs_body_m).zip(SPIN_AXIS_Z);
        for ((((&omega, hub), spin), kt), r) in each.zip(self.kt).zip(ratio) {
            let w = omega.max(0.0);
            let t = kt * w * w * r;
            thrust += t;
            torque += Vec3::new(-hub.y * t, hub.x * t, -self.kd * w * w * spin);
        }
        (Vec3::new(0.0, 0.0, -thrust), torque)
    }

    /// Current drawn from the battery by all four motors (A).
    pub fn battery_current_a(&self, omega_rad_s: &[f64; 4], commands: &[u16; 4], v_b: f64) -> f64 {
        self.battery_current_with_duties_a(omega_rad_s, &self.duties(commands), v_b)
    }

    /// [`Powertrain::battery_current_a`] with the commands' duties ([`Powertrain::duties`]).
    pub(crate) fn battery_current_with_duties_a(
        &self,
        omega_rad_s: &[f64; 4],
        duties: &[f64; 4],
        v_b: f64,
    ) -> f64 {
        let mut total = 0.0;
        for (&omega, &duty) in omega_rad_s.iter().zip(duties) {
            let w = omega.max(0.0);
            total += match (&self.motor, self.fast) {
                (_, Fast::Dc { inv_kv, inv_r, .. }) => {
                    duty * ((duty * v_b - w * inv_kv) * inv_r).max(0.0)
                }
                (MotorModel::DcMotor(_), Fast::FirstOrder { .. }) => 0.0,
                (MotorModel::FirstOrder(f), Fast::FirstOrder { .. }) => {
                    // Shaft torque (drag) in current terms, and the duty that voltage needs.
                    let m = &f.electrical;
                    if w <= 0.0 || v_b <= 0.0 {
                        0.0
                    } else {
                        let i_m = m.no_load_current_a + m.kq_a_per_nm * self.kd * w * w;
                        let v_m = w / m.kv_rad_per_v_s + i_m * m.winding_resistance_ohm;
                        (v_m / v_b).min(1.0) * i_m
                    }
                }
            };
        }
        total
    }

    /// The steady-state rotor speed for a command at battery voltage `v_b` (rad/s): the closed
    /// form at the end of thesis §3.3.2 for the DC motor, the map for a first-order motor.
    pub fn steady_state_speed_rad_s(&self, command: u16, v_b: f64) -> f64 {
        match &self.motor {
            MotorModel::DcMotor(m) => {
                let duty = self.duty(command);
                let a = m.winding_resistance_ohm * m.kv_rad_per_v_s * m.kq_a_per_nm * self.kd;
                let drive = m.kv_rad_per_v_s
                    * (duty * v_b - m.winding_resistance_ohm * m.no_load_current_a);
                if drive <= 0.0 {
                    0.0
                } else if a == 0.0 {
                    drive
                } else {
                    (-1.0 + (1.0 + 4.0 * a * drive).sqrt()) / (2.0 * a)
                }
            }
            MotorModel::FirstOrder(_) => self.first_order_target_rad_s(command),
        }
    }

    /// The smallest command whose steady-state speed is at least `omega` at `v_b`, or `None` if
    /// full scale cannot reach it.
    pub fn command_for_speed(&self, omega_rad_s: f64, v_b: f64) -> Option<u16> {
        let exact = match &self.motor {
            MotorModel::DcMotor(m) => {
                // Steady state of the ODE solved for duty: u·V = ω/K_v + R_m·(i_f + K_Q·K_d·ω²).
                let uv = omega_rad_s / m.kv_rad_per_v_s
                    + m.winding_resistance_ohm
                        * (m.no_load_current_a
                            + m.kq_a_per_nm * self.kd * omega_rad_s * omega_rad_s);
                uv / v_b * f64::from(self.limits.full_scale)
            }
            MotorModel::FirstOrder(f) => {
                (omega_rad_s / RPM_TO_RAD_S - f.rpm_offset) / f.rpm_per_command
            }
        };
        if !exact.is_finite() {
            return None;
        }
        let cmd = exact.ceil().max(f64::from(self.limits.min_to_spin));
        if cmd > f64::from(u16::MAX) {
            None
        } else {
            Some(cmd as u16)
        }
    }

    /// The equal command on all four motors that hovers `mass_kg` at `v_b`, if reachable.
    pub fn hover_command(&self, mass_kg: f64, v_b: f64) -> Option<u16> {
        // The nominal K_t: a motor spread is for the vehicle's controller to trim out.
        let w = (mass_kg * crate::params::GRAVITY_M_S2 / (4.0 * self.kt_nominal)).sqrt();
        self.command_for_speed(w, v_b)
    }
}

/// The thesis's mixer (eq 5.3), with its firmware quirk of halving u_A and u_E:
/// `m = [u_T − u_A/2 + u_E/2 + u_R, u_T − u_A/2 − u_E/2 − u_R, u_T + u_A/2 − u_E/2 + u_R,
/// u_T + u_A/2 + u_E/2 − u_R]`, each saturated to the `u16` range. Provided here so that the
/// spin directions can be tested against it; the firmware has its own.
pub fn mix_eq_5_3(u_t: f64, u_a: f64, u_e: f64, u_r: f64) -> [u16; 4] {
    let sat = |v: f64| -> u16 {
        if v.is_nan() {
            0
        } else {
            v.clamp(0.0, f64::from(u16::MAX)).round() as u16
        }
    };
    [
        sat(u_t - u_a / 2.0 + u_e / 2.0 + u_r),
        sat(u_t - u_a / 2.0 - u_e / 2.0 - u_r),
        sat(u_t + u_a / 2.0 - u_e / 2.0 + u_r),
        sat(u_t + u_a / 2.0 + u_e / 2.0 - u_r),
    ]
}

/// The thesis's thrust compensation (eq 5.2): `s = 1 + (3.7 − V_b)/3.7`, `T_a = s·T_c`,
/// saturated to the `u16` range. At 3.7 V full software thrust is full motor command.
pub fn thrust_compensation_eq_5_2(thrust_command: f64, battery_voltage_v: f64) -> u16 {
    let s = 1.0 + (3.7 - battery_voltage_v) / 3.7;
    let t = s * thrust_command;
    if t.is_nan() {
        0
    } else {
        t.clamp(0.0, f64::from(u16::MAX)) as u16
    }
}

/// The stock firmware's brushed-motor remap quoted in thesis §5.3.1, for comparison:
/// `thrust = cmd/65536·60; volts = −0.0006239·thrust² + 0.088·thrust;
/// ratio = min(volts / V_b, 1)·65535`.
pub fn stock_thrust_remap(thrust_command: u16, battery_voltage_v: f64) -> u16 {
    let thrust = f64::from(thrust_command) / 65536.0 * 60.0;
    let volts = -0.0006239 * thrust * thrust + 0.088 * thrust;
    let percentage = (volts / battery_voltage_v).min(1.0);
    if percentage.is_nan() {
        0
    } else {
        (percentage.max(0.0) * f64::from(u16::MAX)) as u16
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::params::{CF2X, GRAVITY_M_S2, THESIS_240MAH, THESIS_380MAH, THESIS_NONE};

    #[test]
    fn hover_arithmetic_thesis_240mah() {
        // Table 6.2c: m = 0.0284 kg, so m·g = 0.0284 · 9.81 = 0.27860 N, 0.069651 N per rotor.
        // Table 6.2a: K_t = 1.7449e-8 → ω² = 0.069651 / 1.7449e-8 = 3.9917e6, ω = 1997.9 rad/s.
        let p = THESIS_240MAH;
        let w = p.hover_rotor_speed_rad_s();
        assert!((w - 1997.9).abs() < 0.1, "ω_hover = {w}");
        assert!(
            (4.0 * p.rotor.thrust_coeff_n_per_rad2_s2 * w * w - 0.0284 * GRAVITY_M_S2).abs()
                < 1e-12
        );
        // Motor steady state (eq 6.4 with K_Q as a divisor):
        //   i_m = i_f + K_Q·K_d·ω² = 0.0182 + 1466.1 · 1.6881e-10 · 3.9917e6 = 1.00611 A,
        //   u·V = ω/K_v + R_m·i_m = 1997.9/1466.1 + 1.1 · 1.00611 = 1.36274 + 1.10672 = 2.46947 V,
        //   at the nominal 3.7 V: u = 0.66742, command = 0.66742 · 65536 = 43 741.
        let pt = Powertrain::new(&p);
        let cmd = pt.hover_command(p.mass_kg, 3.7).unwrap();
        assert_eq!(cmd, 43_741);
        // The closed-form steady state at that command is the hover speed (within one count).
        let w_ss = pt.steady_state_speed_rad_s(cmd, 3.7);
        assert!(w_ss >= w && w_ss - w < 0.05, "ω_ss = {w_ss}");
        // And integrating the ODE converges to it: the model's steady state, not only the formula.
        let mut om = 0.0;
        for _ in 0..2000 {
            om += pt.rotor_acceleration(om, cmd, 3.7) * 0.0005;
        }
        assert!((om - w_ss).abs() < 0.01, "integrated {om} vs {w_ss}");
        // Battery side: 4 motors · duty · i_m = 4 · 0.66742 · 1.00611 = 2.686 A.
        let i = pt.battery_current_a(&[om; 4], &[cmd; 4], 3.7);
        assert!((i - 2.686).abs() < 0.005, "hover current {i}");
    }

    #[test]
    fn hover_commands_for_all_profiles_are_reachable() {
        for p in [THESIS_NONE, THESIS_240MAH, THESIS_380MAH, CF2X] {
            let pt = Powertrain::new(&p);
            let cmd = pt.hover_command(p.mass_kg, 3.7).unwrap();
            let w = pt.steady_state_speed_rad_s(cmd, 3.7);
            let thrust = 4.0 * pt.thrust_n(w);
            assert!(
                thrust >= p.weight_n() && thrust < p.weight_n() * 1.001,
                "{}",
                p.name
            );
        }
        // Full thrust at 3.7 V lifts ≈ 49 g (thesis §5.3.1: "49 grams (including itself)").
        let pt = Powertrain::new(&THESIS_240MAH);
        let max = 4.0 * pt.thrust_n(pt.steady_state_speed_rad_s(u16::MAX, 3.7)) / GRAVITY_M_S2;
        assert!((max - 0.049).abs() < 0.001, "max lift {max} kg");
        // cf2x: rpm = 0.2685·cmd + 4070.3, hover at 14 476 rpm → cmd ≈ 38 755.
        let cf = Powertrain::new(&CF2X)
            .hover_command(CF2X.mass_kg, 3.7)
            .unwrap();
        assert!((38_700..38_800).contains(&cf), "cf2x hover cmd {cf}");
    }

    #[test]
    fn thrust_compensation_lift_figures_of_section_5_3_1() {
        let pt = Powertrain::new(&THESIS_240MAH);
        let lift_kg =
            |cmd: u16| 4.0 * pt.thrust_n(pt.steady_state_speed_rad_s(cmd, 3.7)) / GRAVITY_M_S2;
        // "the Crazyflie can only lift 37 grams (including itself) with the battery at 3.7V"
        let stock = lift_kg(stock_thrust_remap(u16::MAX, 3.7));
        assert!(
            (stock - 0.037).abs() < 0.001,
            "stock remap lifts {stock} kg"
        );
        // "This allows the Crazyflie to lift 49 grams (including itself) with the battery at 3.7V."
        let eq52 = lift_kg(thrust_compensation_eq_5_2(f64::from(u16::MAX), 3.7));
        assert!((eq52 - 0.049).abs() < 0.001, "eq 5.2 lifts {eq52} kg");
        // Eq 5.2 scales up as the battery drops: s(3.2 V) = 1 + 0.5/3.7.
        assert_eq!(thrust_compensation_eq_5_2(40_000.0, 3.2), 45_405);
        assert_eq!(thrust_compensation_eq_5_2(f64::NAN, 3.2), 0);
    }

    #[test]
    fn time_constant_of_small_steps_matches_table() {
        // Without drag the small-signal response is first order with τ = R_m·K_v·K_Q·J_r.
        let mut p = THESIS_240MAH;
        p.rotor.drag_coeff_nm_per_rad2_s2 = 0.0;
        let pt = Powertrain::new(&p);
        let (c0, c1) = (20_000u16, 22_000u16);
        let (w0, w1) = (
            pt.steady_state_speed_rad_s(c0, 3.7),
            pt.steady_state_speed_rad_s(c1, 3.7),
        );
        let mut w = w0;
        let dt = 1e-5;
        let mut t = 0.0;
        while w < w0 + (1.0 - (-1.0f64).exp()) * (w1 - w0) {
            w += pt.rotor_acceleration(w, c1, 3.7) * dt;
            t += dt;
        }
        assert!((t - 0.0703).abs() < 0.001, "τ = {t}");
    }

    #[test]
    fn below_min_command_the_motor_stops_and_never_reverses() {
        let pt = Powertrain::new(&THESIS_240MAH);
        assert_eq!(pt.duty(1399), 0.0);
        assert!(pt.duty(1400) > 0.0);
        assert_eq!(pt.rotor_acceleration(0.0, 0, 4.2), 0.0);
        assert!(pt.rotor_acceleration(500.0, 0, 4.2) < 0.0);
        assert_eq!(pt.steady_state_speed_rad_s(0, 4.2), 0.0);
    }

    #[test]
    fn mixer_and_spin_directions_agree() {
        // Each of eq 5.3's inputs must produce torque of its own sign about its own axis,
        // and (by symmetry of the thesis geometry) none about the others.
        let pt = Powertrain::new(&THESIS_240MAH);
        let base = 40_000.0;
        let torque = |cmds: [u16; 4]| {
            let w = cmds.map(|c| pt.steady_state_speed_rad_s(c, 3.7));
            pt.wrench(&w).1
        };
        let t0 = torque(mix_eq_5_3(base, 0.0, 0.0, 0.0));
        assert!(t0.norm() < 1e-12, "balanced hover has no torque: {t0:?}");
        let roll = torque(mix_eq_5_3(base, 2000.0, 0.0, 0.0));
        assert!(
            roll.x > 0.0 && roll.y.abs() < 1e-12 && roll.z.abs() < 1e-12,
            "u_A: {roll:?}"
        );
        let pitch = torque(mix_eq_5_3(base, 0.0, 2000.0, 0.0));
        assert!(
            pitch.y > 0.0 && pitch.x.abs() < 1e-12 && pitch.z.abs() < 1e-12,
            "u_E: {pitch:?}"
        );
        let yaw = torque(mix_eq_5_3(base, 0.0, 0.0, 2000.0));
        assert!(
            yaw.z > 0.0 && yaw.x.abs() < 1e-9 && yaw.y.abs() < 1e-9,
            "u_R: {yaw:?}"
        );
    }

    #[test]
    fn yaw_torque_sign_per_rotor() {
        // Errata 2: rotors 1 and 3 push the body's yaw positive, 2 and 4 negative.
        let pt = Powertrain::new(&THESIS_240MAH);
        for i in 0..4 {
            let mut w = [0.0; 4];
            w[i] = 2000.0;
            let tz = pt.wrench(&w).1.z;
            let expect = if i % 2 == 0 { 1.0 } else { -1.0 };
            assert!(tz * expect > 0.0, "rotor {} yaw torque {tz}", i + 1);
            assert!((tz.abs() - 1.6881e-10 * 4.0e6).abs() < 1e-12);
        }
    }

    #[test]
    fn mixer_saturates_instead_of_wrapping() {
        assert_eq!(mix_eq_5_3(70_000.0, 0.0, 0.0, 0.0), [u16::MAX; 4]);
        assert_eq!(mix_eq_5_3(-5.0, 0.0, 0.0, 0.0), [0; 4]);
        assert_eq!(mix_eq_5_3(f64::NAN, 0.0, 0.0, 0.0), [0; 4]);
    }

    #[test]
    fn the_motor_spread_is_drawn_per_seed_and_leaves_other_profiles_alone() {
        use crate::params::CF2_REALISTIC;
        use crate::rng::{Rng, Stream};
        let draw = |seed, vehicle| {
            let mut rng = Rng::derived(seed, &[vehicle, Stream::Motors as u64]);
            Powertrain::with_variation(&CF2_REALISTIC, &mut rng)
        };
        let a = draw(7, 1);
        assert_eq!(a, draw(7, 1));
        assert_ne!(a.thrust_coeffs(), draw(8, 1).thrust_coeffs());
        assert_ne!(a.thrust_coeffs(), draw(7, 2).thrust_coeffs());
        // A few per cent around the nominal K_t (σ = 2 %, clipped at 3σ), and not all equal.
        let kt0 = CF2_REALISTIC.rotor.thrust_coeff_n_per_rad2_s2;
        for seed in 0..50 {
            let k = draw(seed, 1).thrust_coeffs();
            assert!(
                k.iter().all(|k| (k / kt0 - 1.0).abs() <= 0.06 + 1e-12),
                "{k:?}"
            );
            assert!(k.iter().any(|&x| x != k[0]), "{k:?}");
        }
        // τ through J_r: the same steady state, another lag.
        let nominal = Powertrain::new(&CF2_REALISTIC);
        let d = Drive([2.4; 4]);
        let acc = a.rotor_accelerations(&[1000.0; 4], &d);
        let acc0 = nominal.rotor_accelerations(&[1000.0; 4], &d);
        assert!(acc.iter().zip(acc0).all(|(x, y)| x != &y), "{acc:?}");
        let w_ss = nominal.steady_state_speed_rad_s(40_000, 3.8);
        let d = nominal.drive(&[40_000; 4], 3.8);
        for x in a.rotor_accelerations(&[w_ss; 4], &d) {
            assert!(x.abs() < 1e-6, "{x}");
        }
        // A profile without a spread ignores the stream: the nominal powertrain.
        let mut rng = Rng::from_seed(1);
        assert_eq!(
            Powertrain::with_variation(&THESIS_240MAH, &mut rng),
            Powertrain::new(&THESIS_240MAH)
        );
        assert_eq!(rng.next_u64(), Rng::from_seed(1).next_u64());
    }
}
