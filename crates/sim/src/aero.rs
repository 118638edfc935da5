//! The aerodynamic terms of [`AeroParams`] that the thesis model leaves out: rotor drag
//! (Förster 2015) and ground effect (Cheeseman–Bennett), evaluated inside the RK4 stages.
//!
//! Only a profile with `aero: Some(..)` builds an [`Aero`]; a vehicle without one runs exactly
//! the thesis model's arithmetic (the same operations in the same order, so the same hashes).
//! The per-motor spread of [`AeroParams::motor_variation`] lives in the powertrain
//! ([`crate::powertrain::Powertrain::with_variation`]), since it changes the motor constants,
//! not the forces' form.
//!
//! The matrix arithmetic uses nalgebra's fixed-size types (no allocation; a 3×3 and a 3×4).

use crate::math::Vec3;
use crate::params::{AeroParams, Geometry, GroundEffectParams};
use crate::rigid_body::RigidBodyState;
use nalgebra::{Matrix3, Matrix3x4, RowVector3};

/// One vehicle's aerodynamic terms, with the constants laid out for the RK4 stages.
#[derive(Clone, Debug, PartialEq)]
pub struct Aero {
    /// K_aero as a matrix (kg/rad); `None` without rotor drag.
    drag_kg_per_rad: Option<Matrix3<f64>>,
    ground: Option<Ground>,
}

#[derive(Clone, Debug, PartialEq)]
struct Ground {
    /// (R/4)² (m²).
    quarter_radius_sq_m2: f64,
    /// The lowest height the formula is evaluated at (m).
    min_height_m: f64,
    /// Hub positions in the body frame, one per column (m).
    hubs_body_m: Matrix3x4<f64>,
}

impl Aero {
    /// The terms of `params` for a vehicle of `geometry`, or `None` when neither drag nor
    /// ground effect is on (the thesis model).
    pub fn new(params: &AeroParams, geometry: &Geometry) -> Option<Aero> {
        let drag_kg_per_rad = params
            .rotor_drag
            .map(|d| Matrix3::from_diagonal(&d.k_aero_kg_per_rad));
        let ground = params.ground_effect.map(|g| Ground::new(&g, geometry));
        (drag_kg_per_rad.is_some() || ground.is_some()).then_some(Aero {
            drag_kg_per_rad,
            ground,
        })
    }

    /// Förster's drag force in the body frame (N): K_aero · ω_sum · ᴮv, rotor speeds below 0
    /// counted as 0 (as the thrust does).
    #[inline]
    pub fn drag_force_body_n(&self, omega_rad_s: &[f64; 4], velocity_body_m_s: Vec3) -> Vec3 {
        let Some(k) = &self.drag_kg_per_rad else {
            return Vec3::zeros();
        };
        let omega_sum: f64 = omega_rad_s.iter().map(|w| w.max(0.0)).sum();
        k * velocity_body_m_s * omega_sum
    }

    /// Each rotor's thrust ratio T_IGE/T_OGE at the body's position and attitude (1 without
    /// ground effect or high above the floor).
    #[inline]
    pub fn ground_effect_ratios(&self, body: &RigidBodyState) -> [f64; 4] {
        let Some(g) = &self.ground else {
            return [1.0; 4];
        };
        // A hub's NED z is p_z + (third row of R_body→NED) · hub; height above the floor is −z.
        let (w, x, y, z) = (
            body.attitude.w,
            body.attitude.i,
            body.attitude.j,
            body.attitude.k,
        );
        let row = RowVector3::new(
            2.0 * (x * z - w * y),
            2.0 * (y * z + w * x),
            w * w - x * x - y * y + z * z,
        );
        let hub_z = row * g.hubs_body_m;
        let p_z = body.position_ned_m.z;
        let mut out = [1.0; 4];
        for (o, hz) in out.iter_mut().zip(hub_z.iter()) {
            *o = g.ratio(-(p_z + hz));
        }
        out
    }

    /// Whether the ratios can differ from 1 (ground effect is on).
    pub fn has_ground_effect(&self) -> bool {
        self.ground.is_some()
    }
}

impl Ground {
    fn new(g: &GroundEffectParams, geometry: &Geometry) -> Ground {
        let hubs = geometry.hub_positions_body_m();
        let quarter = g.rotor_radius_m / 4.0;
        Ground {
            quarter_radius_sq_m2: quarter * quarter,
            min_height_m: g.min_height_over_radius * g.rotor_radius_m,
            hubs_body_m: Matrix3x4::from_columns(&hubs),
        }
    }

    /// 1 / (1 − (R/(4h))²), with h held at or above the bound (a NaN height gives the bound's
    /// ratio, never a division by zero).
    #[inline]
    fn ratio(&self, height_m: f64) -> f64 {
        let h = height_m.max(self.min_height_m);
        1.0 / (1.0 - self.quarter_radius_sq_m2 / (h * h))
    }
}

/// Cheeseman–Bennett's T_IGE/T_OGE for a rotor of radius `rotor_radius_m` at `height_m`, with
/// the height held at or above `min_height_over_radius`·R (see [`GroundEffectParams`]).
pub fn ground_effect_ratio(g: &GroundEffectParams, height_m: f64) -> f64 {
    let quarter = g.rotor_radius_m / 4.0;
    Ground {
        quarter_radius_sq_m2: quarter * quarter,
        min_height_m: g.min_height_over_radius * g.rotor_radius_m,
        hubs_body_m: Matrix3x4::zeros(),
    }
    .ratio(height_m)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::{Quat, QuatExt};
    use crate::params::{CF2_GROUND_EFFECT, CF2_REALISTIC, FORSTER_ROTOR_DRAG, THESIS_GEOMETRY};

    fn realistic() -> Aero {
        Aero::new(&CF2_REALISTIC.aero.unwrap(), &THESIS_GEOMETRY).unwrap()
    }

    #[test]
    fn no_drag_and_no_ground_effect_builds_nothing() {
        assert_eq!(Aero::new(&AeroParams::default(), &THESIS_GEOMETRY), None);
    }

    #[test]
    fn drag_opposes_body_velocity_with_forsters_magnitude() {
        let a = realistic();
        let w = [2000.0; 4]; // ω_sum = 8000 rad/s
                             // 1 m/s forward: 9.1785e-7 · 8000 = 7.3428 mN backwards.
        let f = a.drag_force_body_n(&w, Vec3::new(1.0, 0.0, 0.0));
        assert!((f.x + 7.3428e-3).abs() < 1e-9, "{f:?}");
        assert_eq!((f.y, f.z), (0.0, 0.0));
        // Sideways and vertically: opposed, with the z coefficient.
        let f = a.drag_force_body_n(&w, Vec3::new(0.0, -0.5, 2.0));
        assert!((f.y - 0.5 * 7.3428e-3).abs() < 1e-9, "{f:?}");
        assert!((f.z + 2.0 * 10.311e-7 * 8000.0).abs() < 1e-9, "{f:?}");
        let v = Vec3::new(0.3, -0.7, 0.2);
        assert!(a.drag_force_body_n(&w, v).dot(&v) < 0.0);
        // Proportional to the rotor speeds: stopped rotors, no drag (negative ones count as 0).
        assert_eq!(
            a.drag_force_body_n(&[0.0, -5.0, 0.0, 0.0], v),
            Vec3::zeros()
        );
        let half = a.drag_force_body_n(&[1000.0; 4], v);
        let full = a.drag_force_body_n(&w, v);
        assert!((full.x - 2.0 * half.x).abs() < 1e-15);
        assert_eq!(FORSTER_ROTOR_DRAG.k_aero_kg_per_rad.y, -9.1785e-7);
    }

    #[test]
    fn ground_effect_raises_thrust_near_the_floor_and_fades_by_two_diameters() {
        let g = CF2_GROUND_EFFECT;
        let r = g.rotor_radius_m;
        // One radius up: 1/(1 − 1/16) = 16/15.
        assert!((ground_effect_ratio(&g, r) - 16.0 / 15.0).abs() < 1e-12);
        // Two diameters (4R) up: 1/(1 − 1/256), under 0.4 %.
        let far = ground_effect_ratio(&g, 4.0 * r);
        assert!(far > 1.0 && far < 1.004, "{far}");
        assert!((ground_effect_ratio(&g, 1.0) - 1.0).abs() < 1e-4);
        // Monotone decreasing with height, bounded at R/2 (4/3) below, finite for any input.
        let mut last = f64::INFINITY;
        for i in 0..200 {
            let h = f64::from(i) * 0.001;
            let k = ground_effect_ratio(&g, h);
            assert!(
                k <= last && (1.0..=4.0 / 3.0 + 1e-12).contains(&k),
                "{h} {k}"
            );
            last = k;
        }
        assert!((ground_effect_ratio(&g, 0.0) - 4.0 / 3.0).abs() < 1e-12);
        assert!((ground_effect_ratio(&g, f64::NAN) - 4.0 / 3.0).abs() < 1e-12);
    }

    #[test]
    fn ground_effect_follows_each_hub_height() {
        let a = realistic();
        // Level 5 cm up: the hubs are 1 cm higher than the centre of mass (r_z), all equal.
        let level = RigidBodyState::at_rest(Vec3::new(0.0, 0.0, -0.05), 0.0);
        let g = CF2_GROUND_EFFECT;
        let k = a.ground_effect_ratios(&level);
        for ki in k {
            assert!((ki - ground_effect_ratio(&g, 0.06)).abs() < 1e-12, "{k:?}");
        }
        // Rolled right (φ > 0, NED): the right-hand rotors (1, 2; +y) dip and gain thrust.
        let mut rolled = level;
        rolled.attitude = Quat::from_euler(0.3, 0.0, 0.0);
        let k = a.ground_effect_ratios(&rolled);
        assert!(k[0] > k[3] && k[1] > k[2], "{k:?}");
        assert!((k[0] - k[1]).abs() < 1e-12);
    }
}
