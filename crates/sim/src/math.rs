//! The little linear algebra the model needs: 3-vectors and Hamilton quaternions, in `f64`.
//!
//! Hand-written rather than taken from `nalgebra`: the model needs a dozen operations, the
//! arithmetic order is then explicit (which is what bit-for-bit determinism rests on), and the
//! crate stays quick to build on a 2-core CI machine. The optional aerodynamic terms
//! ([`crate::aero`]: a drag matrix, hub heights) use nalgebra's fixed-size types, which the
//! workspace builds for sysid anyway; the thesis model's path does not touch them.

use core::ops::{Add, AddAssign, Mul, Neg, Sub};

/// A 3-vector. Frames are named by the field or variable holding it (`_body`, `_ned`, `_sensor`).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Vec3 {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

impl Vec3 {
    pub const ZERO: Vec3 = Vec3::new(0.0, 0.0, 0.0);

    pub const fn new(x: f64, y: f64, z: f64) -> Self {
        Self { x, y, z }
    }

    pub fn dot(self, o: Vec3) -> f64 {
        self.x * o.x + self.y * o.y + self.z * o.z
    }

    pub fn cross(self, o: Vec3) -> Vec3 {
        Vec3::new(
            self.y * o.z - self.z * o.y,
            self.z * o.x - self.x * o.z,
            self.x * o.y - self.y * o.x,
        )
    }

    pub fn norm(self) -> f64 {
        self.dot(self).sqrt()
    }

    /// Element-wise product (a diagonal matrix times a vector).
    pub fn hadamard(self, o: Vec3) -> Vec3 {
        Vec3::new(self.x * o.x, self.y * o.y, self.z * o.z)
    }

    pub fn is_finite(self) -> bool {
        self.x.is_finite() && self.y.is_finite() && self.z.is_finite()
    }

    pub const fn to_array(self) -> [f64; 3] {
        [self.x, self.y, self.z]
    }

    /// Each component rounded to `f32`, the firmware's number type.
    pub fn to_f32(self) -> [f32; 3] {
        [self.x as f32, self.y as f32, self.z as f32]
    }
}

impl Add for Vec3 {
    type Output = Vec3;
    fn add(self, o: Vec3) -> Vec3 {
        Vec3::new(self.x + o.x, self.y + o.y, self.z + o.z)
    }
}

impl AddAssign for Vec3 {
    fn add_assign(&mut self, o: Vec3) {
        *self = *self + o;
    }
}

impl Sub for Vec3 {
    type Output = Vec3;
    fn sub(self, o: Vec3) -> Vec3 {
        Vec3::new(self.x - o.x, self.y - o.y, self.z - o.z)
    }
}

impl Mul<f64> for Vec3 {
    type Output = Vec3;
    fn mul(self, k: f64) -> Vec3 {
        Vec3::new(self.x * k, self.y * k, self.z * k)
    }
}

impl Neg for Vec3 {
    type Output = Vec3;
    fn neg(self) -> Vec3 {
        Vec3::new(-self.x, -self.y, -self.z)
    }
}

/// A Hamilton quaternion `w + xi + yj + zk`, scalar first (the thesis's `q0..q3`).
///
/// As an attitude it rotates body-frame vectors into the inertial NED frame: `v_ned = q v_body
/// q*`. Its world-to-body matrix is the one printed in thesis §3.1.2, and [`Quat::to_euler`] uses
/// that section's formulas (yaw → pitch → roll, ψ → θ → φ).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Quat {
    pub w: f64,
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

impl Default for Quat {
    fn default() -> Self {
        Self::IDENTITY
    }
}

impl Quat {
    pub const IDENTITY: Quat = Quat {
        w: 1.0,
        x: 0.0,
        y: 0.0,
        z: 0.0,
    };

    pub const fn new(w: f64, x: f64, y: f64, z: f64) -> Self {
        Self { w, x, y, z }
    }

    /// From roll φ, pitch θ, yaw ψ (radians), applied yaw first (thesis §3.1.1).
    pub fn from_euler(roll: f64, pitch: f64, yaw: f64) -> Quat {
        let (sr, cr) = (roll * 0.5).sin_cos();
        let (sp, cp) = (pitch * 0.5).sin_cos();
        let (sy, cy) = (yaw * 0.5).sin_cos();
        Quat::new(
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        )
    }

    /// `(roll φ, pitch θ, yaw ψ)` in radians by the formulas of thesis §3.1.2 (with the minus sign
    /// on pitch that appendix A's inconsistency 3 restores). The `asin` argument is clamped so
    /// that rounding at ±90° pitch gives ±π/2, not NaN.
    pub fn to_euler(self) -> (f64, f64, f64) {
        let Quat { w, x, y, z } = self;
        let pitch = (-2.0 * (x * z - w * y)).clamp(-1.0, 1.0).asin();
        let roll = (2.0 * (w * x + y * z)).atan2(w * w - x * x - y * y + z * z);
        let yaw = (2.0 * (w * z + x * y)).atan2(w * w + x * x - y * y - z * z);
        (roll, pitch, yaw)
    }

    /// Yaw ψ alone (the third formula of [`Quat::to_euler`]).
    pub fn yaw(self) -> f64 {
        let Quat { w, x, y, z } = self;
        (2.0 * (w * z + x * y)).atan2(w * w + x * x - y * y - z * z)
    }

    pub fn norm(self) -> f64 {
        (self.w * self.w + self.x * self.x + self.y * self.y + self.z * self.z).sqrt()
    }

    /// The unit quaternion in the same direction; the identity if the norm is zero or not finite
    /// (so a corrupted attitude never propagates NaN into the next step).
    pub fn normalized(self) -> Quat {
        let n = self.norm();
        if n > 0.0 && n.is_finite() {
            self * (1.0 / n)
        } else {
            Quat::IDENTITY
        }
    }

    pub fn conjugate(self) -> Quat {
        Quat::new(self.w, -self.x, -self.y, -self.z)
    }

    pub fn is_finite(self) -> bool {
        self.w.is_finite() && self.x.is_finite() && self.y.is_finite() && self.z.is_finite()
    }

    /// Hamilton product `self ⊗ o`.
    pub fn mul_quat(self, o: Quat) -> Quat {
        Quat::new(
            self.w * o.w - self.x * o.x - self.y * o.y - self.z * o.z,
            self.w * o.x + self.x * o.w + self.y * o.z - self.z * o.y,
            self.w * o.y - self.x * o.z + self.y * o.w + self.z * o.x,
            self.w * o.z + self.x * o.y - self.y * o.x + self.z * o.w,
        )
    }

    /// Body → NED: `q v q*`, for a unit `q`.
    pub fn rotate(self, v: Vec3) -> Vec3 {
        let u = Vec3::new(self.x, self.y, self.z);
        let t = u.cross(v) * 2.0;
        v + t * self.w + u.cross(t)
    }

    /// NED → body: `q* v q`, for a unit `q`.
    pub fn rotate_inv(self, v: Vec3) -> Vec3 {
        self.conjugate().rotate(v)
    }

    /// `q̇ = ½ q ⊗ (0, ω_body)`: the attitude kinematics for body angular rates.
    pub fn derivative(self, rate_body: Vec3) -> Quat {
        let Quat { w, x, y, z } = self;
        let (p, q, r) = (rate_body.x, rate_body.y, rate_body.z);
        Quat::new(
            0.5 * (-x * p - y * q - z * r),
            0.5 * (w * p + y * r - z * q),
            0.5 * (w * q - x * r + z * p),
            0.5 * (w * r + x * q - y * p),
        )
    }
}

impl Add for Quat {
    type Output = Quat;
    fn add(self, o: Quat) -> Quat {
        Quat::new(self.w + o.w, self.x + o.x, self.y + o.y, self.z + o.z)
    }
}

impl Mul<f64> for Quat {
    type Output = Quat;
    fn mul(self, k: f64) -> Quat {
        Quat::new(self.w * k, self.x * k, self.y * k, self.z * k)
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
        let Quat { w, x, y, z } = q;
        let row0 = Vec3::new(
            w * w + x * x - y * y - z * z,
            2.0 * (x * y + w * z),
            2.0 * (x * z - w * y),
        );
        let e = Vec3::new(0.2, -0.7, 1.3);
        assert!(close(q.rotate_inv(e).x, row0.dot(e), 1e-12));
        // Yaw of +90° turns body x (forward) into NED y (east).
        let v = Quat::from_euler(0.0, 0.0, core::f64::consts::FRAC_PI_2)
            .rotate(Vec3::new(1.0, 0.0, 0.0));
        assert!(close(v.x, 0.0, 1e-12) && close(v.y, 1.0, 1e-12));
    }
}
