//! The 12-state rigid-body model of thesis eq 3.6, integrated with a quaternion attitude.
//!
//! Eq 3.6 (centre of mass at the body origin, diagonal J):
//! ```text
//! ᴮv̇ = ᴮF/m − ᴮΩ × ᴮv          (u, v, w: body velocity)
//! ᴮΩ̇ = J⁻¹(ᴮQ − ᴮΩ × J ᴮΩ)     (p, q, r: body rates)
//! ᴱṙ = L_EB ᴮv                 (x, y, z: NED position)
//! Θ̇  = A_EB ᴮΩ                 (φ, θ, ψ: Euler angles)
//! ```
//! The last row is replaced by `q̇ = ½ q ⊗ (0, ᴮΩ)`: a quaternion has no gimbal lock at θ = ±90°
//! (where A_EB divides by cos θ), its kinematics are polynomial (no trigonometry inside RK4), and
//! drift off the unit sphere is removed by one cheap renormalisation per step. Euler angles are
//! read out with the thesis's §3.1.2 formulas ([`QuatExt::to_euler`]), and [`State12`] gives the
//! thesis's state vector. [`eq36_derivative`] keeps the Euler-angle form so that tests can check
//! the two agree.
//!
//! ᴮF here includes gravity (m·g along +z NED, rotated into the body frame).

use crate::math::{Quat, QuatExt, Vec3, Vec3Ext};

/// Mass properties (kg, kg·m² diagonal).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MassProperties {
    pub mass_kg: f64,
    pub inertia_kg_m2: Vec3,
}

/// Mass properties with their reciprocals, for [`derivative_inv`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct InverseMass {
    pub inv_mass_per_kg: f64,
    pub inertia_kg_m2: Vec3,
    pub inv_inertia: Vec3,
}

impl MassProperties {
    pub fn inverse(&self) -> InverseMass {
        let j = self.inertia_kg_m2;
        InverseMass {
            inv_mass_per_kg: 1.0 / self.mass_kg,
            inertia_kg_m2: j,
            inv_inertia: Vec3::new(1.0 / j.x, 1.0 / j.y, 1.0 / j.z),
        }
    }
}

/// The integrated state: NED position, body velocity, attitude (body → NED), body rates.
/// The default is at rest at the origin, level, heading north.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RigidBodyState {
    pub position_ned_m: Vec3,
    pub velocity_body_m_s: Vec3,
    pub attitude: Quat,
    pub rate_body_rad_s: Vec3,
}

impl Default for RigidBodyState {
    // Not derived: nalgebra's default quaternion is zero, not the identity.
    fn default() -> Self {
        Self::at_rest(Vec3::zeros(), 0.0)
    }
}

/// The thesis's 12-state vector Λ = [u v w p q r x y z φ θ ψ]ᵀ (eq 3.4), SI units, radians.
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub struct State12 {
    pub u: f64,
    pub v: f64,
    pub w: f64,
    pub p: f64,
    pub q: f64,
    pub r: f64,
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub phi: f64,
    pub theta: f64,
    pub psi: f64,
}

impl State12 {
    pub fn to_array(&self) -> [f64; 12] {
        [
            self.u, self.v, self.w, self.p, self.q, self.r, self.x, self.y, self.z, self.phi,
            self.theta, self.psi,
        ]
    }
}

impl RigidBodyState {
    /// At rest at `position_ned_m`, level, heading `yaw_rad`.
    pub fn at_rest(position_ned_m: Vec3, yaw_rad: f64) -> Self {
        Self {
            position_ned_m,
            velocity_body_m_s: Vec3::zeros(),
            attitude: Quat::from_euler(0.0, 0.0, yaw_rad),
            rate_body_rad_s: Vec3::zeros(),
        }
    }

    pub fn from_state12(s: &State12) -> Self {
        Self {
            position_ned_m: Vec3::new(s.x, s.y, s.z),
            velocity_body_m_s: Vec3::new(s.u, s.v, s.w),
            attitude: Quat::from_euler(s.phi, s.theta, s.psi),
            rate_body_rad_s: Vec3::new(s.p, s.q, s.r),
        }
    }

    pub fn to_state12(&self) -> State12 {
        let (phi, theta, psi) = self.attitude.to_euler();
        State12 {
            u: self.velocity_body_m_s.x,
            v: self.velocity_body_m_s.y,
            w: self.velocity_body_m_s.z,
            p: self.rate_body_rad_s.x,
            q: self.rate_body_rad_s.y,
            r: self.rate_body_rad_s.z,
            x: self.position_ned_m.x,
            y: self.position_ned_m.y,
            z: self.position_ned_m.z,
            phi,
            theta,
            psi,
        }
    }

    /// Velocity in the NED frame (m/s).
    pub fn velocity_ned_m_s(&self) -> Vec3 {
        self.attitude.rotate(self.velocity_body_m_s)
    }

    /// `a + k·h` component-wise (the RK4 stage combination; `k` is a derivative).
    #[inline(always)]
    pub fn axpy(&self, k: &RigidBodyState, h: f64) -> RigidBodyState {
        RigidBodyState {
            position_ned_m: self.position_ned_m + k.position_ned_m * h,
            velocity_body_m_s: self.velocity_body_m_s + k.velocity_body_m_s * h,
            attitude: self.attitude + k.attitude * h,
            rate_body_rad_s: self.rate_body_rad_s + k.rate_body_rad_s * h,
        }
    }

    pub fn is_finite(&self) -> bool {
        self.position_ned_m.is_finite()
            && self.velocity_body_m_s.is_finite()
            && self.attitude.is_finite()
            && self.rate_body_rad_s.is_finite()
    }

    /// Translational + rotational kinetic energy plus potential energy, with height −z (J).
    pub fn mechanical_energy_j(&self, m: &MassProperties, gravity_m_s2: f64) -> f64 {
        let v = self.velocity_body_m_s;
        let w = self.rate_body_rad_s;
        0.5 * m.mass_kg * v.dot(&v) + 0.5 * w.dot(&m.inertia_kg_m2.component_mul(&w))
            - m.mass_kg * gravity_m_s2 * self.position_ned_m.z
    }

    /// Angular momentum in the NED frame (kg·m²/s).
    pub fn angular_momentum_ned(&self, m: &MassProperties) -> Vec3 {
        self.attitude
            .rotate(m.inertia_kg_m2.component_mul(&self.rate_body_rad_s))
    }
}

/// Gravity as a body-frame force for attitude `q` (N): m·g times the third column of the
/// NED → body matrix of §3.1.2, which is cheaper than a general rotation.
#[inline]
pub fn gravity_body_n(q: Quat, mass_kg: f64, gravity_m_s2: f64) -> Vec3 {
    let mg = mass_kg * gravity_m_s2;
    let (w, x, y, z) = (q.w, q.i, q.j, q.k);
    Vec3::new(
        2.0 * (x * z - w * y) * mg,
        2.0 * (y * z + w * x) * mg,
        (w * w - x * x - y * y + z * z) * mg,
    )
}

/// The time derivative of the state (returned in the same struct; the attitude field is q̇).
/// `force_body_n` is the total force including gravity.
pub fn derivative(
    s: &RigidBodyState,
    m: &MassProperties,
    force_body_n: Vec3,
    torque_body_nm: Vec3,
) -> RigidBodyState {
    derivative_inv(s, &m.inverse(), force_body_n, torque_body_nm)
}

/// [`derivative`] with the divisions done once ([`MassProperties::inverse`]): the integrator
/// evaluates it four times a step per vehicle.
#[inline(always)]
pub fn derivative_inv(
    s: &RigidBodyState,
    m: &InverseMass,
    force_body_n: Vec3,
    torque_body_nm: Vec3,
) -> RigidBodyState {
    let v = s.velocity_body_m_s;
    let w = s.rate_body_rad_s;
    let rhs = torque_body_nm - w.cross(&m.inertia_kg_m2.component_mul(&w));
    RigidBodyState {
        position_ned_m: s.attitude.rotate(v),
        velocity_body_m_s: force_body_n * m.inv_mass_per_kg - w.cross(&v),
        attitude: s.attitude.derivative(w),
        rate_body_rad_s: rhs.component_mul(&m.inv_inertia),
    }
}

/// Eq 3.6 exactly as printed, in Euler angles, for cross-checking the quaternion form.
pub fn eq36_derivative(
    s: &State12,
    m: &MassProperties,
    force_body_n: Vec3,
    torque_body_nm: Vec3,
) -> State12 {
    let v = Vec3::new(s.u, s.v, s.w);
    let w = Vec3::new(s.p, s.q, s.r);
    let j = m.inertia_kg_m2;
    let vdot = force_body_n * (1.0 / m.mass_kg) - w.cross(&v);
    let rhs = torque_body_nm - w.cross(&j.component_mul(&w));
    let (sf, cf) = s.phi.sin_cos();
    let (st, ct) = s.theta.sin_cos();
    let (sp, cp) = s.psi.sin_cos();
    // L_EB = R1(ψ) R2(θ) R3(φ), body → inertial (§3.1.1).
    let pos_dot = Vec3::new(
        ct * cp * v.x + (sf * st * cp - cf * sp) * v.y + (cf * st * cp + sf * sp) * v.z,
        ct * sp * v.x + (sf * st * sp + cf * cp) * v.y + (cf * st * sp - sf * cp) * v.z,
        -st * v.x + sf * ct * v.y + cf * ct * v.z,
    );
    // A_EB of eq 3.3.
    let tt = st / ct;
    State12 {
        u: vdot.x,
        v: vdot.y,
        w: vdot.z,
        p: rhs.x / j.x,
        q: rhs.y / j.y,
        r: rhs.z / j.z,
        x: pos_dot.x,
        y: pos_dot.y,
        z: pos_dot.z,
        phi: w.x + sf * tt * w.y + cf * tt * w.z,
        theta: cf * w.y - sf * w.z,
        psi: (sf * w.y + cf * w.z) / ct,
    }
}

/// One classical fourth-order Runge–Kutta step for a constant body wrench (gravity added here),
/// with the attitude renormalised afterwards. The vehicle integrates rotor speeds jointly and has
/// its own loop; this one is for the model's own tests and for users of the bare rigid body.
pub fn rk4_step_constant_wrench(
    s: &RigidBodyState,
    m: &MassProperties,
    thrust_body_n: Vec3,
    torque_body_nm: Vec3,
    gravity_m_s2: f64,
    dt_s: f64,
) -> RigidBodyState {
    let f = |x: &RigidBodyState| {
        let force = thrust_body_n + gravity_body_n(x.attitude, m.mass_kg, gravity_m_s2);
        derivative(x, m, force, torque_body_nm)
    };
    let k1 = f(s);
    let k2 = f(&s.axpy(&k1, dt_s * 0.5));
    let k3 = f(&s.axpy(&k2, dt_s * 0.5));
    let k4 = f(&s.axpy(&k3, dt_s));
    let mut out = combine_rk4(s, &k1, &k2, &k3, &k4, dt_s);
    out.attitude = out.attitude.normalized();
    out
}

/// `s + dt/6·(k1 + 2k2 + 2k3 + k4)`, in one pass per component.
#[inline(always)]
pub fn combine_rk4(
    s: &RigidBodyState,
    k1: &RigidBodyState,
    k2: &RigidBodyState,
    k3: &RigidBodyState,
    k4: &RigidBodyState,
    dt_s: f64,
) -> RigidBodyState {
    let h = dt_s / 6.0;
    // x + h (a + 2 (b + c) + d), the same order for every component; nalgebra's operators are
    // element-wise, so the vectors and the quaternion share it.
    let v = |x: Vec3, a: Vec3, b: Vec3, cc: Vec3, d: Vec3| x + (a + (b + cc) * 2.0 + d) * h;
    let c = |x: Quat, a: Quat, b: Quat, cc: Quat, d: Quat| x + (a + (b + cc) * 2.0 + d) * h;
    RigidBodyState {
        position_ned_m: v(
            s.position_ned_m,
            k1.position_ned_m,
            k2.position_ned_m,
            k3.position_ned_m,
            k4.position_ned_m,
        ),
        velocity_body_m_s: v(
            s.velocity_body_m_s,
            k1.velocity_body_m_s,
            k2.velocity_body_m_s,
            k3.velocity_body_m_s,
            k4.velocity_body_m_s,
        ),
        attitude: c(
            s.attitude,
            k1.attitude,
            k2.attitude,
            k3.attitude,
            k4.attitude,
        ),
        rate_body_rad_s: v(
            s.rate_body_rad_s,
            k1.rate_body_rad_s,
            k2.rate_body_rad_s,
            k3.rate_body_rad_s,
            k4.rate_body_rad_s,
        ),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::params::{GRAVITY_M_S2, THESIS_240MAH};

    fn mass() -> MassProperties {
        MassProperties {
            mass_kg: THESIS_240MAH.mass_kg,
            inertia_kg_m2: THESIS_240MAH.inertia_kg_m2,
        }
    }

    #[test]
    fn free_fall_is_g_and_conserves_energy() {
        let m = mass();
        let mut s = RigidBodyState::at_rest(Vec3::new(0.0, 0.0, -10.0), 0.3);
        let e0 = s.mechanical_energy_j(&m, GRAVITY_M_S2);
        for _ in 0..1000 {
            s = rk4_step_constant_wrench(&s, &m, Vec3::zeros(), Vec3::zeros(), GRAVITY_M_S2, 0.001);
        }
        // z(t) = z0 + g t²/2 exactly (RK4 is exact for a quadratic).
        assert!((s.position_ned_m.z - (-10.0 + 0.5 * GRAVITY_M_S2)).abs() < 1e-9);
        assert!((s.velocity_ned_m_s().z - GRAVITY_M_S2).abs() < 1e-9);
        let e1 = s.mechanical_energy_j(&m, GRAVITY_M_S2);
        assert!((e1 - e0).abs() < 1e-9, "energy drift {}", e1 - e0);
    }

    #[test]
    fn torque_free_tumbling_conserves_energy_and_momentum() {
        let m = mass();
        let mut s = RigidBodyState::at_rest(Vec3::zeros(), 0.0);
        // Spin mostly about the intermediate axis-ish with a mix: a genuinely tumbling body.
        s.rate_body_rad_s = Vec3::new(3.0, -20.0, 7.0);
        s.velocity_body_m_s = Vec3::new(0.5, 0.0, -0.2);
        let e0 = s.mechanical_energy_j(&m, 0.0);
        let h0 = s.angular_momentum_ned(&m);
        for _ in 0..5000 {
            s = rk4_step_constant_wrench(&s, &m, Vec3::zeros(), Vec3::zeros(), 0.0, 0.001);
            assert!((s.attitude.norm() - 1.0).abs() < 1e-12);
        }
        let e1 = s.mechanical_energy_j(&m, 0.0);
        let h1 = s.angular_momentum_ned(&m);
        assert!(((e1 - e0) / e0).abs() < 1e-6, "energy {e0} → {e1}");
        assert!(
            (h1 - h0).norm() / h0.norm() < 1e-6,
            "momentum {h0:?} → {h1:?}"
        );
    }

    #[test]
    fn looping_through_vertical_pitch_has_no_gimbal_lock() {
        // A full loop about b_y (θ passes ±90°, where eq 3.6's A_EB divides by cos θ = 0).
        let m = mass();
        let mut s = RigidBodyState::at_rest(Vec3::zeros(), 0.5);
        s.rate_body_rad_s = Vec3::new(0.0, core::f64::consts::TAU, 0.0);
        let mut max_pitch: f64 = 0.0;
        for _ in 0..1000 {
            s = rk4_step_constant_wrench(&s, &m, Vec3::zeros(), Vec3::zeros(), 0.0, 0.001);
            let e = s.to_state12();
            assert!(e.to_array().iter().all(|v| v.is_finite()));
            max_pitch = max_pitch.max(e.theta);
        }
        assert!(
            (max_pitch - core::f64::consts::FRAC_PI_2).abs() < 1e-3,
            "max θ {max_pitch}"
        );
        // Back where it started after one revolution.
        let q0 = Quat::from_euler(0.0, 0.0, 0.5);
        let dq = s.attitude * q0.conjugate();
        assert!((dq.w.abs() - 1.0).abs() < 1e-9, "{:?}", s.attitude);
    }

    #[test]
    fn rk4_converges_at_fourth_order() {
        // Halving dt should cut the error by ≈ 16 against a fine reference.
        let m = mass();
        let run = |dt: f64, n: usize| {
            let mut s = RigidBodyState::at_rest(Vec3::zeros(), 0.0);
            s.rate_body_rad_s = Vec3::new(4.0, -9.0, 2.0);
            for _ in 0..n {
                s = rk4_step_constant_wrench(
                    &s,
                    &m,
                    Vec3::new(0.0, 0.0, -0.3),
                    Vec3::new(1e-6, -2e-6, 0.0),
                    GRAVITY_M_S2,
                    dt,
                );
            }
            s
        };
        let reference = run(0.000_125, 8000);
        let e1 = (run(0.002, 500).position_ned_m - reference.position_ned_m).norm();
        let e2 = (run(0.001, 1000).position_ned_m - reference.position_ned_m).norm();
        let ratio = e1 / e2;
        assert!(
            ratio > 10.0 && ratio < 24.0,
            "error ratio {ratio} ({e1} / {e2})"
        );
    }

    #[test]
    fn quaternion_form_matches_eq_3_6() {
        // Away from gimbal lock, the derivative of the Euler angles read from the quaternion
        // must equal eq 3.6's A_EB·Ω, and the other rows must agree exactly.
        let m = mass();
        let s12 = State12 {
            u: 0.3,
            v: -0.2,
            w: 0.1,
            p: 0.7,
            q: -1.1,
            r: 0.4,
            x: 1.0,
            y: 2.0,
            z: -0.5,
            phi: 0.2,
            theta: -0.3,
            psi: 1.0,
        };
        let force = Vec3::new(0.01, -0.02, -0.25);
        let torque = Vec3::new(1e-6, 2e-6, -3e-7);
        let expected = eq36_derivative(&s12, &m, force, torque);
        let s = RigidBodyState::from_state12(&s12);
        let d = derivative(&s, &m, force, torque);
        assert!((d.position_ned_m - Vec3::new(expected.x, expected.y, expected.z)).norm() < 1e-12);
        assert!(
            (d.velocity_body_m_s - Vec3::new(expected.u, expected.v, expected.w)).norm() < 1e-12
        );
        let h = 1e-6;
        let a = s.attitude.derivative(s.rate_body_rad_s);
        let plus = (s.attitude + a * h).normalized().to_euler();
        let minus = (s.attitude + a * -h).normalized().to_euler();
        let rates = [
            (plus.0 - minus.0) / (2.0 * h),
            (plus.1 - minus.1) / (2.0 * h),
            (plus.2 - minus.2) / (2.0 * h),
        ];
        for (got, want) in rates
            .iter()
            .zip([expected.phi, expected.theta, expected.psi])
        {
            assert!((got - want).abs() < 1e-6, "{got} vs {want}");
        }
    }

    #[test]
    fn integrating_both_forms_agrees() {
        let m = mass();
        let mut s12 = State12 {
            p: 1.0,
            q: 0.5,
            r: -0.3,
            u: 0.2,
            ..State12::default()
        };
        let mut s = RigidBodyState::from_state12(&s12);
        let (force, torque) = (Vec3::new(0.0, 0.0, -0.2786), Vec3::new(1e-6, 0.0, 2e-7));
        let dt = 0.001;
        for _ in 0..500 {
            s = rk4_step_constant_wrench(&s, &m, force, torque, GRAVITY_M_S2, dt);
            // Euler-form RK4 of eq 3.6, gravity in body axes from the current Euler angles.
            let f = |x: &State12| {
                let g = gravity_body_n(
                    Quat::from_euler(x.phi, x.theta, x.psi),
                    m.mass_kg,
                    GRAVITY_M_S2,
                );
                eq36_derivative(x, &m, force + g, torque)
            };
            let add = |a: &State12, k: &State12, h: f64| {
                let (a, k) = (a.to_array(), k.to_array());
                let mut o = [0.0; 12];
                for i in 0..12 {
                    o[i] = a[i] + h * k[i];
                }
                State12 {
                    u: o[0],
                    v: o[1],
                    w: o[2],
                    p: o[3],
                    q: o[4],
                    r: o[5],
                    x: o[6],
                    y: o[7],
                    z: o[8],
                    phi: o[9],
                    theta: o[10],
                    psi: o[11],
                }
            };
            let k1 = f(&s12);
            let k2 = f(&add(&s12, &k1, dt / 2.0));
            let k3 = f(&add(&s12, &k2, dt / 2.0));
            let k4 = f(&add(&s12, &k3, dt));
            s12 = add(
                &add(
                    &add(&add(&s12, &k1, dt / 6.0), &k2, dt / 3.0),
                    &k3,
                    dt / 3.0,
                ),
                &k4,
                dt / 6.0,
            );
        }
        let q = s.to_state12();
        for (a, b) in q.to_array().iter().zip(s12.to_array()) {
            assert!((a - b).abs() < 1e-8, "{a} vs {b}");
        }
    }
}
