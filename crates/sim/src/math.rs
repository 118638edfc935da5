//! The model's linear algebra: nalgebra's fixed-size `Vector3<f64>` and `Quaternion<f64>` under
//! the model's names, plus the few operations nalgebra lacks in the model's convention
//! ([`Vec3Ext`], [`QuatExt`]).
//!
//! [`Quat`] is a plain `Quaternion`, not a `UnitQuaternion`: RK4 adds scaled derivative
//! quaternions to the attitude, which is not unit between stages, and the model renormalises it
//! itself at the end of a step ([`QuatExt::normalized`]) and checks the norm as a step invariant.
//!
//! One operation stays hand-written: the rotation of a vector ([`QuatExt::rotate`],
//! [`QuatExt::rotate_inv`]), `v + 2w (u × v) + u × (2 u × v)` with `u` the vector part copied
//! out. nalgebra's `UnitQuaternion * Vector3` (the same formula over a strided view of the
//! quaternion) cost 6.7–8.3 % of a `cf2-realistic` vehicle step in the world bench (1–3 % of a
//! thesis one; four rotations per RK4 step, one more for the specific force), above the 5 %
//! past which issue 18 keeps the hand-written form; no other operation showed a cost above the
//! bench's noise (`docs/BENCHMARKS.md`, "The sim's math on nalgebra").
//!
//! Determinism rests on a fixed operation order, and nalgebra's 3- and 4-vector operations are
//! plain unrolled expressions, so a build replays bit for bit as the hand-written types did.
//! Where nalgebra's order differs from the one this module hand-wrote before, results moved in
//! their last bits once: the quaternion norm sums `i² + j² + k² + w²` (storage order) and the
//! normalisation divides by the norm instead of multiplying by its reciprocal. The Hamilton
//! product, dot and cross products, the Euler construction and the vector norm are the same
//! expressions in the same order.

use nalgebra::{Quaternion, UnitQuaternion, Vector3};

/// A 3-vector. Frames are named by the field or variable holding it (`_body`, `_ned`, `_sensor`).
pub type Vec3 = Vector3<f64>;

/// A Hamilton quaternion `w + i x + j y + k z`, scalar first in [`Quaternion::new`] (the thesis's
/// `q0..q3`); its vector part is read as `q.i`, `q.j`, `q.k`.
///
/// As an attitude it rotates body-frame vectors into the inertial NED frame: `v_ned = q v_body
/// q*`. Its world-to-body matrix is the one printed in thesis §3.1.2, and [`QuatExt::to_euler`]
/// uses that section's formulas (yaw → pitch → roll, ψ → θ → φ). `Quat::default()` is nalgebra's
/// zero quaternion, not the identity: a struct holding an attitude implements `Default` itself.
pub type Quat = Quaternion<f64>;

/// What the model needs of a 3-vector beyond nalgebra's own operations.
pub trait Vec3Ext {
    /// Whether every component is finite.
    fn is_finite(&self) -> bool;
    /// Each component rounded to `f32`, the firmware's number type.
    fn to_f32(&self) -> [f32; 3];
}

impl Vec3Ext for Vec3 {
    fn is_finite(&self) -> bool {
        self.x.is_finite() && self.y.is_finite() && self.z.is_finite()
    }

    fn to_f32(&self) -> [f32; 3] {
        [self.x as f32, self.y as f32, self.z as f32]
    }
}

/// What the model needs of an attitude quaternion beyond nalgebra's own operations.
pub trait QuatExt: Sized {
    /// From roll φ, pitch θ, yaw ψ (radians), applied yaw first (thesis §3.1.1). This is
    /// nalgebra's `UnitQuaternion::from_euler_angles`, whose convention is the thesis's.
    fn from_euler(roll: f64, pitch: f64, yaw: f64) -> Self;
    /// `(roll φ, pitch θ, yaw ψ)` in radians by the formulas of thesis §3.1.2 (with the minus
    /// sign on pitch that appendix A's inconsistency 3 restores). The `asin` argument is clamped
    /// so that rounding at ±90° pitch gives ±π/2, not NaN. (nalgebra's `euler_angles` goes
    /// through the rotation matrix, a different formula.)
    fn to_euler(&self) -> (f64, f64, f64);
    /// Yaw ψ alone (the third formula of [`QuatExt::to_euler`]).
    fn yaw(&self) -> f64;
    /// The unit quaternion in the same direction; the identity if the norm is zero or not
    /// finite (so a corrupted attitude never propagates NaN into the next step).
    fn normalized(&self) -> Self;
    /// Whether every component is finite.
    fn is_finite(&self) -> bool;
    /// Body → NED: `q v q*`, for a unit `q` (not checked: the model keeps its attitude unit).
    fn rotate(&self, v: Vec3) -> Vec3;
    /// NED → body: `q* v q`, for a unit `q`.
    fn rotate_inv(&self, v: Vec3) -> Vec3;
    /// `q̇ = ½ q ⊗ (0, ω_body)`: the attitude kinematics for body angular rates.
    fn derivative(&self, rate_body: Vec3) -> Self;
}

impl QuatExt for Quat {
    fn from_euler(roll: f64, pitch: f64, yaw: f64) -> Quat {
        UnitQuaternion::from_euler_angles(roll, pitch, yaw).into_inner()
    }

    fn to_euler(&self) -> (f64, f64, f64) {
        let (w, x, y, z) = (self.w, self.i, self.j, self.k);
        let pitch = (-2.0 * (x * z - w * y)).clamp(-1.0, 1.0).asin();
        let roll = (2.0 * (w * x + y * z)).atan2(w * w - x * x - y * y + z * z);
        (roll, pitch, self.yaw())
    }

    fn yaw(&self) -> f64 {
        let (w, x, y, z) = (self.w, self.i, self.j, self.k);
        (2.0 * (w * z + x * y)).atan2(w * w + x * x - y * y - z * z)
    }

    fn normalized(&self) -> Quat {
        let n = self.norm();
        if n > 0.0 && n.is_finite() {
            self / n
        } else {
            Quat::identity()
        }
    }

    fn is_finite(&self) -> bool {
        self.w.is_finite() && self.i.is_finite() && self.j.is_finite() && self.k.is_finite()
    }

    #[inline]
    fn rotate(&self, v: Vec3) -> Vec3 {
        // Hand-written (see the module doc): nalgebra's form costs more than 5 % of a step.
        let u = Vec3::new(self.i, self.j, self.k);
        let t = u.cross(&v) * 2.0;
        v + t * self.w + u.cross(&t)
    }

    #[inline]
    fn rotate_inv(&self, v: Vec3) -> Vec3 {
        self.conjugate().rotate(v)
    }

    fn derivative(&self, rate_body: Vec3) -> Quat {
        self * Quat::from_imag(rate_body) * 0.5
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64, tol: f64) -> bool {
        (a - b).abs() <= tol
    }

    #[test]
    fn euler_round_trip() {
        for &(r, p, y) in &[(0.1, -0.2, 0.3), (-1.0, 0.5, -2.5), (0.0, 0.0, 3.0)] {
            let (r2, p2, y2) = Quat::from_euler(r, p, y).to_euler();
            assert!(close(r, r2, 1e-12) && close(p, p2, 1e-12) && close(y, y2, 1e-12));
        }
    }

    #[test]
    fn rotation_matches_thesis_matrix() {
        // Thesis §3.1.2 prints the NED→body matrix; check its first row against rotate_inv.
        let q = Quat::from_euler(0.3, -0.4, 1.1);
        let (w, x, y, z) = (q.w, q.i, q.j, q.k);
        let row0 = Vec3::new(
            w * w + x * x - y * y - z * z,
            2.0 * (x * y + w * z),
            2.0 * (x * z - w * y),
        );
        let e = Vec3::new(0.2, -0.7, 1.3);
        assert!(close(q.rotate_inv(e).x, row0.dot(&e), 1e-12));
        // rotate undoes rotate_inv, and agrees with nalgebra's rotation.
        assert!((q.rotate(q.rotate_inv(e)) - e).norm() < 1e-12);
        let unit = nalgebra::Unit::new_unchecked(q);
        assert!((q.rotate(e) - unit * e).norm() < 1e-15);
        assert!((q.rotate_inv(e) - unit.inverse_transform_vector(&e)).norm() < 1e-15);
        // Yaw of +90° turns body x (forward) into NED y (east).
        let v = Quat::from_euler(0.0, 0.0, core::f64::consts::FRAC_PI_2)
            .rotate(Vec3::new(1.0, 0.0, 0.0));
        assert!(close(v.x, 0.0, 1e-12) && close(v.y, 1.0, 1e-12));
    }

    #[test]
    fn derivative_is_the_hamilton_product_with_the_rate() {
        // The component form of ½ q ⊗ (0, ω), written out, against nalgebra's product.
        let q = Quat::from_euler(0.3, -0.4, 1.1);
        let (w, x, y, z) = (q.w, q.i, q.j, q.k);
        let (p, r_q, r) = (0.7, -1.2, 2.5);
        let d = q.derivative(Vec3::new(p, r_q, r));
        let want = [
            0.5 * (-x * p - y * r_q - z * r),
            0.5 * (w * p + y * r - z * r_q),
            0.5 * (w * r_q - x * r + z * p),
            0.5 * (w * r + x * r_q - y * p),
        ];
        for (a, b) in [d.w, d.i, d.j, d.k].into_iter().zip(want) {
            assert!(close(a, b, 1e-15), "{a} vs {b}");
        }
    }

    #[test]
    fn normalized_falls_back_to_identity() {
        assert_eq!(Quat::new(0.0, 0.0, 0.0, 0.0).normalized(), Quat::identity());
        assert_eq!(
            Quat::new(f64::NAN, 0.0, 0.0, 1.0).normalized(),
            Quat::identity()
        );
        let n = Quat::new(2.0, 0.0, 0.0, 0.0).normalized();
        assert_eq!(n, Quat::identity());
        assert!(!Quat::new(1.0, f64::INFINITY, 0.0, 0.0).is_finite());
        assert!(!Vec3::new(0.0, f64::NAN, 0.0).is_finite());
    }
}
