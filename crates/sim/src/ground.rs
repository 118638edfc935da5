//! Ground contact: the floor is the plane z = 0 of the NED frame; the air is z < 0.
//!
//! The contact is a constraint, not a spring: a spring stiff enough to hold a 28 g vehicle to a
//! fraction of a millimetre would ring at hundreds of Hz and leave a resting vehicle jittering,
//! which is the opposite of what a firmware test on the ground wants. The model is hybrid:
//!
//! - **Grounded.** The body is held still, level, at z = 0 with its heading kept: the legs take
//!   the weight and (infinite) static friction stops sliding and yawing. Only the rotors are
//!   integrated. The accelerometer reads the normal force: −g along the body z axis.
//! - **Lift-off** happens on the step that starts with total rotor thrust above the weight.
//! - **Airborne.** The full model. If a step ends below the floor the vehicle is put back on it
//!   (z = 0) and its downward velocity removed; if thrust is then below the weight it becomes
//!   grounded: horizontal velocity and rates go to zero and the attitude is levelled, keeping yaw.
//!   This is a legs-down landing by assumption: tip-overs and crashes are not modelled.
//!
//! So a vehicle can never be below the floor at a step boundary (checked by the invariants).

use crate::math::{Quat, QuatExt, Vec3};
use crate::rigid_body::RigidBodyState;

/// Whether the vehicle is standing on the floor.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Contact {
    Airborne,
    Grounded,
}

/// Puts a vehicle standing on the floor: z = 0, level with its heading kept, motionless.
pub fn settle(s: &mut RigidBodyState) {
    let (_, _, yaw) = s.attitude.to_euler();
    s.position_ned_m.z = 0.0;
    s.attitude = Quat::from_euler(0.0, 0.0, yaw);
    s.velocity_body_m_s = Vec3::zeros();
    s.rate_body_rad_s = Vec3::zeros();
}

/// Resolves the end of an airborne step against the floor. Returns the new contact state.
pub fn resolve(s: &mut RigidBodyState, thrust_n: f64, weight_n: f64) -> Contact {
    if s.position_ned_m.z <= 0.0 {
        return Contact::Airborne;
    }
    if thrust_n <= weight_n {
        settle(s);
        return Contact::Grounded;
    }
    // Still lifting: back onto the floor, with only the downward motion removed.
    s.position_ned_m.z = 0.0;
    let mut v = s.velocity_ned_m_s();
    v.z = v.z.min(0.0);
    s.velocity_body_m_s = s.attitude.rotate_inv(v);
    Contact::Airborne
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn landing_below_the_floor_settles_level_keeping_yaw() {
        let mut s = RigidBodyState::at_rest(Vec3::new(1.0, 2.0, 0.01), 0.0);
        s.attitude = Quat::from_euler(0.1, -0.05, 0.7);
        s.velocity_body_m_s = Vec3::new(0.3, 0.0, 1.0);
        assert_eq!(resolve(&mut s, 0.0, 0.28), Contact::Grounded);
        assert_eq!(s.position_ned_m, Vec3::new(1.0, 2.0, 0.0));
        let (r, p, y) = s.attitude.to_euler();
        assert!(r.abs() < 1e-12 && p.abs() < 1e-12 && (y - 0.7).abs() < 1e-12);
        assert_eq!(s.velocity_body_m_s, Vec3::zeros());
    }

    #[test]
    fn lifting_vehicle_keeps_upward_velocity() {
        let mut s = RigidBodyState::at_rest(Vec3::new(0.0, 0.0, 0.001), 0.0);
        s.velocity_body_m_s = Vec3::new(0.1, 0.0, 0.5);
        assert_eq!(resolve(&mut s, 0.5, 0.28), Contact::Airborne);
        assert_eq!(s.position_ned_m.z, 0.0);
        assert!(s.velocity_ned_m_s().z.abs() < 1e-15);
        assert!((s.velocity_ned_m_s().x - 0.1).abs() < 1e-15);
    }
}
