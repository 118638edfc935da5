//! One simulated vehicle: rigid body + four rotors integrated jointly by RK4, the battery, ground
//! contact and its sensors.
//!
//! Within a step the motor commands and the battery voltage are held (zero-order hold, as the
//! firmware's PWM and the battery's slow dynamics are); rotor speeds are part of the RK4 state,
//! so thrust changes smoothly inside the step.

use crate::aero::Aero;
use crate::battery::Battery;
use crate::ground::{self, Contact};
use crate::hash::Fnv;
use crate::math::{QuatExt, Vec3};
use crate::params::{Profile, GRAVITY_M_S2};
use crate::powertrain::{Drive, Powertrain};
use crate::rigid_body::{self, InverseMass, MassProperties, RigidBodyState};
use crate::rng::Rng;
use crate::sensors::{ImuModel, ImuSample, MocapModel, UwbModel, UwbRange};
use crate::time::SimTime;

/// Tolerance on |q| − 1 at a step boundary (after renormalisation it is ~1e-16).
pub const QUAT_NORM_TOLERANCE: f64 = 1e-9;

/// Why a vehicle's state failed its invariants.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Violation {
    NonFiniteState,
    QuaternionNotUnit,
    NegativeRotorSpeed,
    BelowFloor,
    NonFiniteBattery,
}

impl core::fmt::Display for Violation {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(match self {
            Violation::NonFiniteState => "state is not finite",
            Violation::QuaternionNotUnit => "attitude quaternion is not unit",
            Violation::NegativeRotorSpeed => "a rotor speed is negative or not finite",
            Violation::BelowFloor => "vehicle is below the floor (z > 0)",
            Violation::NonFiniteBattery => "battery state is not finite",
        })
    }
}

#[derive(Clone, Copy, Debug, PartialEq)]
struct Joint {
    body: RigidBodyState,
    omega: [f64; 4],
}

impl Joint {
    #[inline(always)]
    fn axpy(&self, k: &Joint, h: f64) -> Joint {
        let mut omega = self.omega;
        for (o, k) in omega.iter_mut().zip(k.omega) {
            *o += k * h;
        }
        Joint {
            body: self.body.axpy(&k.body, h),
            omega,
        }
    }
}

/// Samples a vehicle's sensors produced on one step (at most one of each).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub(crate) struct StepSamples {
    pub(crate) imu: Option<ImuSample>,
    pub(crate) uwb: Option<UwbRange>,
}

#[derive(Clone, Debug)]
pub(crate) struct Vehicle {
    pub(crate) name: String,
    pub(crate) mass: MassProperties,
    inv_mass: InverseMass,
    pub(crate) powertrain: Powertrain,
    /// Drag and ground effect, for a profile with them; `None` is the thesis model.
    aero: Option<Aero>,
    pub(crate) body: RigidBodyState,
    pub(crate) omega: [f64; 4],
    pub(crate) commands: [u16; 4],
    pub(crate) battery: Battery,
    pub(crate) contact: Contact,
    /// True specific force (non-gravitational force / mass) at the end of the last step, body axes.
    pub(crate) specific_force_body: Vec3,
    pub(crate) imu: ImuModel,
    pub(crate) mocap: Option<MocapModel>,
    pub(crate) uwb: Option<UwbModel>,
}

impl Vehicle {
    // Each argument is one part the world builds from its own config or seeded stream.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn new(
        name: String,
        profile: &Profile,
        mut motors_rng: Rng,
        start_ned_m: Vec3,
        battery: Battery,
        imu: ImuModel,
        mocap: Option<MocapModel>,
        uwb: Option<UwbModel>,
    ) -> Self {
        let mass = MassProperties {
            mass_kg: profile.mass_kg,
            inertia_kg_m2: profile.inertia_kg_m2,
        };
        let mut v = Self {
            name,
            mass,
            inv_mass: mass.inverse(),
            powertrain: Powertrain::with_variation(profile, &mut motors_rng),
            aero: profile.aero.and_then(|a| Aero::new(&a, &profile.geometry)),
            body: RigidBodyState::at_rest(start_ned_m, 0.0),
            omega: [0.0; 4],
            commands: [0; 4],
            battery,
            contact: Contact::Grounded,
            specific_force_body: Vec3::zeros(),
            imu,
            mocap,
            uwb,
        };
        v.place(v.body);
        v
    }

    pub(crate) fn weight_n(&self) -> f64 {
        self.mass.mass_kg * GRAVITY_M_S2
    }

    /// Puts the body in state `s` (already validated finite, z ≤ 0): grounded if on the floor.
    pub(crate) fn place(&mut self, s: RigidBodyState) {
        self.body = s;
        self.body.attitude = self.body.attitude.normalized();
        if self.body.position_ned_m.z >= 0.0 {
            ground::settle(&mut self.body);
            self.contact = Contact::Grounded;
        } else {
            self.contact = Contact::Airborne;
        }
        self.specific_force_body = self.current_specific_force();
    }

    /// Total rotor thrust at the current state (N), ground effect included.
    #[inline]
    fn total_thrust_n(&self, omega: &[f64; 4]) -> f64 {
        match &self.aero {
            Some(a) if a.has_ground_effect() => self
                .powertrain
                .total_thrust_scaled_n(omega, &a.ground_effect_ratios(&self.body)),
            _ => self.powertrain.total_thrust_n(omega),
        }
    }

    fn current_specific_force(&self) -> Vec3 {
        self.specific_force_with_thrust(None)
    }

    /// The specific force now, with the total thrust `thrust_n` if the caller has it for the
    /// present state (else worked out here).
    #[inline]
    fn specific_force_with_thrust(&self, thrust_n: Option<f64>) -> Vec3 {
        match self.contact {
            // The floor pushes up with whatever the rotors do not carry: total = m·g up.
            Contact::Grounded => self
                .body
                .attitude
                .rotate_inv(Vec3::new(0.0, 0.0, -GRAVITY_M_S2)),
            Contact::Airborne => {
                let total = thrust_n.unwrap_or_else(|| self.total_thrust_n(&self.omega));
                let thrust = Vec3::new(0.0, 0.0, -total * self.inv_mass.inv_mass_per_kg);
                match &self.aero {
                    // Drag is a non-gravitational force: the accelerometer reads it, which is
                    // what lets it see tilt while the vehicle accelerates.
                    Some(a) => {
                        thrust
                            + a.drag_force_body_n(&self.omega, self.body.velocity_body_m_s)
                                * self.inv_mass.inv_mass_per_kg
                    }
                    None => thrust,
                }
            }
        }
    }

    /// Body force (without gravity) and torque from the rotors at state `x`.
    #[inline(always)]
    fn rotor_wrench(&self, x: &Joint) -> (Vec3, Vec3) {
        let Some(a) = &self.aero else {
            return self.powertrain.wrench(&x.omega);
        };
        let (thrust, torque) = if a.has_ground_effect() {
            self.powertrain
                .wrench_scaled(&x.omega, &a.ground_effect_ratios(&x.body))
        } else {
            self.powertrain.wrench(&x.omega)
        };
        (
            thrust + a.drag_force_body_n(&x.omega, x.body.velocity_body_m_s),
            torque,
        )
    }

    #[inline(always)]
    fn derivative(&self, x: &Joint, drive: &Drive) -> Joint {
        let (thrust, torque) = self.rotor_wrench(x);
        let force =
            thrust + rigid_body::gravity_body_n(x.body.attitude, self.mass.mass_kg, GRAVITY_M_S2);
        Joint {
            body: rigid_body::derivative_inv(&x.body, &self.inv_mass, force, torque),
            omega: self.powertrain.rotor_accelerations(&x.omega, drive),
        }
    }

    fn rotor_derivative(&self, omega: &[f64; 4], drive: &Drive) -> [f64; 4] {
        self.powertrain.rotor_accelerations(omega, drive)
    }

    /// Advances the physics by `dt_s`.
    pub(crate) fn step_physics(&mut self, dt_s: f64) {
        let v_b = self.battery.terminal_voltage_v();
        let duties = self.powertrain.duties(&self.commands);
        let drive = self
            .powertrain
            .drive_with_duties(&self.commands, &duties, v_b);
        let held = self.contact == Contact::Grounded
            && self.total_thrust_n(&self.omega) <= self.weight_n();
        if held {
            // Only the rotors move; RK4 on the four motor ODEs.
            let w0 = self.omega;
            let add = |a: &[f64; 4], k: &[f64; 4], h: f64| {
                let mut o = *a;
                for (o, k) in o.iter_mut().zip(k) {
                    *o += k * h;
                }
                o
            };
            let k1 = self.rotor_derivative(&w0, &drive);
            let k2 = self.rotor_derivative(&add(&w0, &k1, dt_s * 0.5), &drive);
            let k3 = self.rotor_derivative(&add(&w0, &k2, dt_s * 0.5), &drive);
            let k4 = self.rotor_derivative(&add(&w0, &k3, dt_s), &drive);
            let h = dt_s / 6.0;
            self.omega = add(
                &add(&add(&add(&w0, &k1, h), &k2, 2.0 * h), &k3, 2.0 * h),
                &k4,
                h,
            );
        } else {
            self.contact = Contact::Airborne;
            let x0 = Joint {
                body: self.body,
                omega: self.omega,
            };
            let k1 = self.derivative(&x0, &drive);
            let k2 = self.derivative(&x0.axpy(&k1, dt_s * 0.5), &drive);
            let k3 = self.derivative(&x0.axpy(&k2, dt_s * 0.5), &drive);
            let k4 = self.derivative(&x0.axpy(&k3, dt_s), &drive);
            let h = dt_s / 6.0;
            self.body =
                rigid_body::combine_rk4(&x0.body, &k1.body, &k2.body, &k3.body, &k4.body, dt_s);
            let ks = x0
                .omega
                .iter()
                .zip(k1.omega)
                .zip(k2.omega)
                .zip(k3.omega)
                .zip(k4.omega);
            for (w, ((((&x, a), b), c), d)) in self.omega.iter_mut().zip(ks) {
                *w = x + h * (a + 2.0 * (b + c) + d);
            }
            self.body.attitude = self.body.attitude.normalized();
        }
        // The motor can't run backwards (see powertrain); RK4 can overshoot zero on spin-down.
        // A NaN is left alone for the invariant check to report.
        for w in &mut self.omega {
            if *w < 0.0 {
                *w = 0.0;
            }
        }
        let mut thrust_now = None;
        if self.contact == Contact::Airborne {
            let thrust = self.total_thrust_n(&self.omega);
            let weight = self.weight_n();
            self.contact = ground::resolve(&mut self.body, thrust, weight);
            // Without aero terms the thrust is the rotor speeds' alone, which `resolve` leaves
            // alone (ground effect would change with the height it may reset).
            if self.aero.is_none() {
                thrust_now = Some(thrust);
            }
        }
        self.specific_force_body = self.specific_force_with_thrust(thrust_now);
        let current = self
            .powertrain
            .battery_current_with_duties_a(&self.omega, &duties, v_b);
        self.battery.draw(current, dt_s);
    }

    /// Runs the sensors due at `now` (after the physics of this step).
    pub(crate) fn step_sensors(&mut self, now: SimTime) -> StepSamples {
        let mut out = StepSamples::default();
        if self.imu.schedule.fire(now) {
            out.imu = Some(self.imu.sample(
                now,
                self.body.rate_body_rad_s,
                self.specific_force_body,
            ));
        }
        if let Some(m) = &mut self.mocap {
            if m.schedule.fire(now) {
                m.capture(now, self.body.position_ned_m, self.body.attitude);
            }
        }
        if let Some(u) = &mut self.uwb {
            if u.schedule.fire(now) {
                out.uwb = Some(u.measure(now, self.body.position_ned_m));
            }
        }
        out
    }

    #[inline]
    pub(crate) fn check_invariants(&self) -> Result<(), Violation> {
        // Run after every step of every vehicle, so the finiteness tests are one expression
        // each, without a branch per value: `x · 0` is ±0 for a finite `x` and NaN for an
        // infinite or NaN one, so a sum of those is 0 exactly when every value is finite
        // (and, a sum of zeros, it cannot overflow).
        let z = |x: f64| x * 0.0;
        let b = &self.body;
        let (p, v, q, r, f) = (
            b.position_ned_m,
            b.velocity_body_m_s,
            b.attitude,
            b.rate_body_rad_s,
            self.specific_force_body,
        );
        let state = z(p.x)
            + z(p.y)
            + z(p.z)
            + z(v.x)
            + z(v.y)
            + z(v.z)
            + z(q.w)
            + z(q.i)
            + z(q.j)
            + z(q.k)
            + z(r.x)
            + z(r.y)
            + z(r.z)
            + z(f.x)
            + z(f.y)
            + z(f.z);
        if state != 0.0 {
            return Err(Violation::NonFiniteState);
        }
        // |q|² − 1 ≈ 2(|q| − 1) near 1: the same test without a square root.
        let n2 = q.norm_squared();
        if (n2 - 1.0).abs() > 2.0 * QUAT_NORM_TOLERANCE {
            return Err(Violation::QuaternionNotUnit);
        }
        // Each speed finite (as above) and none below 0.
        let [w1, w2, w3, w4] = self.omega;
        let finite = z(w1) + z(w2) + z(w3) + z(w4) == 0.0;
        let negative = (w1 < 0.0) | (w2 < 0.0) | (w3 < 0.0) | (w4 < 0.0);
        if !finite || negative {
            return Err(Violation::NegativeRotorSpeed);
        }
        if p.z > 0.0 {
            return Err(Violation::BelowFloor);
        }
        let [soc, current, used] = self.battery.state_words();
        if z(soc) + z(current) + z(used) != 0.0 {
            return Err(Violation::NonFiniteBattery);
        }
        Ok(())
    }

    pub(crate) fn hash_into(&self, h: &mut Fnv) {
        let b = &self.body;
        h.vec3(b.position_ned_m);
        h.vec3(b.velocity_body_m_s);
        let q = b.attitude;
        h.f64(q.w);
        h.f64(q.i);
        h.f64(q.j);
        h.f64(q.k);
        h.vec3(b.rate_body_rad_s);
        for w in self.omega {
            h.f64(w);
        }
        for c in self.commands {
            h.u64(u64::from(c));
        }
        for v in self.battery.state_words() {
            h.f64(v);
        }
        // Only while a fault sags the battery, so that every run without one keeps its hash.
        if self.battery.fault_drop_v() != 0.0 {
            h.f64(self.battery.fault_drop_v());
        }
        h.u64(u64::from(self.contact == Contact::Grounded));
        h.vec3(self.specific_force_body);
        self.imu.hash_into(h);
        if let Some(m) = &self.mocap {
            m.hash_into(h);
        }
        if let Some(u) = &self.uwb {
            u.hash_into(h);
        }
    }
}
