//! Named vehicle parameter profiles, every number with its unit in its name and its source in a
//! doc comment.
//!
//! | name | source | mass |
//! |---|---|---|
//! | `thesis-none` | thesis table 6.1, 6.2a, 6.2b (no battery; bench supply) | 0.0211 kg |
//! | `thesis-240mah` | thesis table 6.1, 6.2a, 6.2c (stock 240 mAh LiPo) | 0.0284 kg |
//! | `thesis-380mah` | thesis table 6.1, 6.2a, 6.2d (380 mAh LiPo) | 0.0317 kg |
//! | `cf2x` | gym-pybullet-drones `cf2x.urdf` (+ derived motor lag, see [`CF2X`]) | 0.027 kg |
//! | `cf2-realistic` | `thesis-240mah` plus rotor drag, ground effect and per-motor variation ([`CF2_REALISTIC`]) | 0.0284 kg |
//!
//! Readings of the thesis that `docs/thesis.md` states, and which the tests check:
//! - K_Q (1466.1) is an *inverse* torque constant: motor torque = current / K_Q. Only then does
//!   τ_r = R_m·K_v·K_Q·J_r give table 6.2a's 0.0703 s.
//! - The rotors are in an X: every hub is 0.033 m from the centre of mass along both b_x and b_y
//!   (arm ≈ 0.0467 m), which is what the mixer of eq 5.3 needs.
//! - K_t's table unit (kg·m/rad²) is N/(rad/s)²; K_d's (kg/rad) is read as N·m/(rad/s)², the
//!   only unit that makes K_d·ω² a torque.

use crate::math::Vec3;
use thiserror::Error;

/// Standard gravity used everywhere in the model (m/s²).
pub const GRAVITY_M_S2: f64 = 9.81;

/// (rad/s)² per rpm²: converts the URDF's per-rpm² coefficients to the thesis's per-(rad/s)².
const RPM2_TO_RAD2: f64 =
    (60.0 / (2.0 * core::f64::consts::PI)) * (60.0 / (2.0 * core::f64::consts::PI));

/// Where the rotor hubs are. Rotor `i` sits at `(±x, ±y, −z)` in the body frame (NED: z down, so
/// the hubs are above the centre of mass), numbered as the mixer of eq 5.3 requires:
/// 1 front-right, 2 rear-right, 3 rear-left, 4 front-left (clockwise seen from above).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Geometry {
    /// r_x: hub distance from the centre of mass along b_x (m).
    pub hub_offset_x_m: f64,
    /// r_y: hub distance from the centre of mass along b_y (m).
    pub hub_offset_y_m: f64,
    /// r_z: hub distance above the centre of mass along −b_z (m). Pure-z thrust makes no torque
    /// through it; it is kept for completeness.
    pub hub_offset_z_m: f64,
}

impl Geometry {
    /// Centre-to-hub distance in the rotor plane (m).
    pub fn arm_length_m(&self) -> f64 {
        self.hub_offset_x_m.hypot(self.hub_offset_y_m)
    }

    /// Hub positions in the body frame, rotors 1..4.
    pub fn hub_positions_body_m(&self) -> [Vec3; 4] {
        let (x, y, z) = (
            self.hub_offset_x_m,
            self.hub_offset_y_m,
            -self.hub_offset_z_m,
        );
        [
            Vec3::new(x, y, z),
            Vec3::new(-x, y, z),
            Vec3::new(-x, -y, z),
            Vec3::new(x, -y, z),
        ]
    }
}

/// Rotor aerodynamics and inertia (thesis §3.3.1, table 6.2a).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RotorParams {
    /// K_t: thrust = K_t·ω² (N per (rad/s)²).
    pub thrust_coeff_n_per_rad2_s2: f64,
    /// K_d: drag torque = K_d·ω² (N·m per (rad/s)²).
    pub drag_coeff_nm_per_rad2_s2: f64,
    /// J_r: motor and rotor moment of inertia (kg·m²).
    pub inertia_kg_m2: f64,
}

/// The brushed DC motor of thesis §3.3.2 / table 6.1.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DcMotorParams {
    /// K_v: back-EMF constant, ω per volt (rad/(V·s)).
    pub kv_rad_per_v_s: f64,
    /// K_Q: *inverse* torque constant, current per torque (A/(N·m)); torque = current / K_Q.
    pub kq_a_per_nm: f64,
    /// R_m: winding resistance (Ω).
    pub winding_resistance_ohm: f64,
    /// i_f: no-load (friction) current (A).
    pub no_load_current_a: f64,
}

impl DcMotorParams {
    /// The small-signal time constant R_m·K_v·K_Q·J_r of thesis §6.4.4 (s), drag neglected.
    pub fn electromechanical_time_constant_s(&self, rotor_inertia_kg_m2: f64) -> f64 {
        self.winding_resistance_ohm * self.kv_rad_per_v_s * self.kq_a_per_nm * rotor_inertia_kg_m2
    }
}

/// A first-order lag from a command to a steady-state rotor speed, for profiles that have no
/// electrical motor model. The steady state is `rpm = rpm_per_command·cmd + rpm_offset` for
/// commands at or above the spin threshold, 0 below it; it does not depend on battery voltage.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FirstOrderMotorParams {
    /// τ of `ω̇ = (ω_ss − ω)/τ` (s).
    pub time_constant_s: f64,
    /// Slope of the command → rpm map (rpm per command unit).
    pub rpm_per_command: f64,
    /// Offset of the command → rpm map (rpm).
    pub rpm_offset: f64,
    /// Electrical constants used only to estimate battery current from shaft torque.
    pub electrical: DcMotorParams,
}

/// How rotor speed responds to a motor command.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum MotorModel {
    /// The thesis's ODE (§3.3.2), driven by PWM duty × battery voltage.
    DcMotor(DcMotorParams),
    /// A first-order lag to a command → speed map.
    FirstOrder(FirstOrderMotorParams),
}

/// Software motor command limits (table 6.2a).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CommandLimits {
    /// P_⊥: the smallest command that turns the motor; below it the duty is 0.
    pub min_to_spin: u16,
    /// P̃_⊥: the smallest command the firmware sends (0).
    pub min: u16,
    /// P_⊤: full-scale command; duty = command / full_scale (65536, so 65535 is 99.998 %).
    pub full_scale: u32,
}

/// A 1S LiPo pack (see [`crate::battery`] for the model).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LipoParams {
    /// Rated capacity (mAh).
    pub capacity_mah: f64,
    /// Internal resistance, cell plus connector (Ω). Chosen, not measured in the thesis: 0.1 Ω
    /// turns a ≈ 2.7–3.1 A hover into a ≈ 0.3 V sag, so a flight runs from 4.1 V at rest to
    /// 3.2 V under load as thesis §5.3.1 describes.
    pub internal_resistance_ohm: f64,
}

/// What powers the motors.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum PowerSource {
    /// An ideal bench supply (the thesis's rotor tests, §6.4.1), at a fixed voltage.
    Bench {
        voltage_v: f64,
    },
    Lipo(LipoParams),
}

/// Rotor drag as Förster identified it for the Crazyflie 2.0 (J. Förster, "System
/// Identification of the Crazyflie 2.0 Nano Quadrocopter", BSc thesis, ETH Zürich, 2015): a
/// body-frame force `F_a = K_aero · ω_sum · ᴮv`, with ω_sum the sum of the four rotor speeds
/// (rad/s), ᴮv the body velocity relative to still air (m/s) and K_aero diagonal (kg/rad), its
/// entries ≤ 0 so that the force opposes the motion. Applied at the centre of mass (no drag
/// moment).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RotorDragParams {
    /// The diagonal of K_aero (kg/rad), body x, y, z; each finite and ≤ 0.
    pub k_aero_kg_per_rad: Vec3,
}

/// Ground effect after Cheeseman and Bennett ("The effect of the ground on a helicopter rotor
/// in forward flight", ARC R&M 3021, 1955): a rotor at height z above the floor gives
/// `T_IGE / T_OGE = 1 / (1 − (R/(4z))²)` times its free-air thrust. The formula diverges at
/// z = R/4, so below `min_height_over_radius`·R the ratio is held at its value there (a bound
/// chosen to keep the model finite, not a measured saturation). Each rotor's height is its
/// hub's, from the vehicle's position and attitude; the model's floor is where the centre of
/// mass rests, so a landed vehicle's rotors are `hub_offset_z_m` above it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GroundEffectParams {
    /// R: rotor radius (m), finite and > 0.
    pub rotor_radius_m: f64,
    /// The lowest z/R the formula is evaluated at; finite and > 0.25 (where it diverges).
    pub min_height_over_radius: f64,
}

/// Seeded manufacturing spread between a vehicle's four motors: each rotor's thrust constant
/// K_t and motor time constant τ are scaled by `1 + σ·n`, n a standard normal drawn from the
/// vehicle's own stream ([`crate::rng::Stream::Motors`]) and clipped to ±3, so the same world
/// seed gives the same vehicle. For the DC motor, τ is scaled through the rotor inertia J_r,
/// which changes the lag and leaves the steady-state speed alone.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MotorVariationParams {
    /// σ of K_t's relative spread; finite, in [0, 0.2].
    pub thrust_coeff_rel_std: f64,
    /// σ of τ's relative spread; finite, in [0, 0.2].
    pub time_constant_rel_std: f64,
}

/// The aerodynamic and manufacturing terms that eq 3.6 and §6.5 leave out. Each part is
/// optional; the thesis profiles have none of them (`Profile::aero` is `None`), so their runs
/// and state hashes are the thesis model's.
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub struct AeroParams {
    pub rotor_drag: Option<RotorDragParams>,
    pub ground_effect: Option<GroundEffectParams>,
    pub motor_variation: Option<MotorVariationParams>,
}

/// Förster 2015's identified K_aero: −9.1785·10⁻⁷ kg/rad along body x and y, −10.311·10⁻⁷
/// kg/rad along z, in the form `F_a = K_aero·ω_sum·ᴮv` with ω_sum in rad/s (the values and form
/// as the issue quotes them; the thesis text itself was not at hand to check the table against). At the thesis hover (ω_sum = 4 × 1997.9
/// rad/s) that is 7.34 mN per m/s sideways, a linear damping of 0.26 /s on the 28.4 g vehicle.
pub const FORSTER_ROTOR_DRAG: RotorDragParams = RotorDragParams {
    k_aero_kg_per_rad: Vec3::new(-9.1785e-7, -9.1785e-7, -10.311e-7),
};

/// Ground effect for the Crazyflie 2.x's propellers, R = 0.023 m (a 46 mm disc; the stock
/// 45 mm propeller rounded up), evaluated down to z = R/2 (ratio 4/3).
pub const CF2_GROUND_EFFECT: GroundEffectParams = GroundEffectParams {
    rotor_radius_m: 0.023,
    min_height_over_radius: 0.5,
};

/// Chosen, not measured: a few per cent of spread between motors of one vehicle (2 % on K_t,
/// 5 % on τ), enough that a vehicle needs trim and its yaw is not perfectly balanced.
pub const CF2_MOTOR_VARIATION: MotorVariationParams = MotorVariationParams {
    thrust_coeff_rel_std: 0.02,
    time_constant_rel_std: 0.05,
};

/// Everything that distinguishes one simulated vehicle type from another.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Profile {
    pub name: &'static str,
    /// Mass including battery, without mocap markers (kg).
    pub mass_kg: f64,
    /// Diagonal inertia (I_xx, I_yy, I_zz) about the body axes (kg·m²).
    pub inertia_kg_m2: Vec3,
    pub geometry: Geometry,
    pub rotor: RotorParams,
    pub motor: MotorModel,
    pub commands: CommandLimits,
    pub power: PowerSource,
    /// Terms beyond the thesis model (drag, ground effect, motor spread); `None` leaves the
    /// thesis model exactly as it is.
    pub aero: Option<AeroParams>,
}

/// Table 6.1 motor constants: K_v from the datasheet (14 000 rpm/V = 1466.1 rad/(V·s)), K_Q set
/// equal to it (§6.2), R_m and i_f measured.
pub const THESIS_MOTOR: DcMotorParams = DcMotorParams {
    kv_rad_per_v_s: 1466.1,
    kq_a_per_nm: 1466.1,
    winding_resistance_ohm: 1.1,
    no_load_current_a: 0.0182,
};

/// Table 6.2a rotor constants (§6.4.2–6.4.4).
pub const THESIS_ROTOR: RotorParams = RotorParams {
    thrust_coeff_n_per_rad2_s2: 1.7449e-8,
    drag_coeff_nm_per_rad2_s2: 1.6881e-10,
    inertia_kg_m2: 2.9747e-8,
};

/// Table 6.2a: r_x = r_y = 0.033 m, r_z = 0.010 m (X layout, errata 1).
pub const THESIS_GEOMETRY: Geometry = Geometry {
    hub_offset_x_m: 0.033,
    hub_offset_y_m: 0.033,
    hub_offset_z_m: 0.010,
};

/// Table 6.2a: P_⊥ = 1400, P̃_⊥ = 0, P_⊤ = 65 536.
pub const THESIS_COMMANDS: CommandLimits = CommandLimits {
    min_to_spin: 1400,
    min: 0,
    full_scale: 65_536,
};

/// Thesis, no battery (table 6.2b), on a 3.7 V bench supply (the nominal voltage of §5.3.1).
pub const THESIS_NONE: Profile = thesis_profile(
    "thesis-none",
    0.0211,
    Vec3::new(1.310e-5, 1.290e-5, 2.175e-5),
    PowerSource::Bench { voltage_v: 3.7 },
);

/// A thesis vehicle: table 6.2's mass and inertia for one battery option, on the airframe,
/// rotors, motors and commands all its options share.
const fn thesis_profile(
    name: &'static str,
    mass_kg: f64,
    inertia_kg_m2: Vec3,
    power: PowerSource,
) -> Profile {
    Profile {
        name,
        mass_kg,
        inertia_kg_m2,
        geometry: THESIS_GEOMETRY,
        rotor: THESIS_ROTOR,
        motor: MotorModel::DcMotor(THESIS_MOTOR),
        commands: THESIS_COMMANDS,
        power,
        aero: None,
    }
}

/// Thesis, standard 240 mAh battery (table 6.2c).
pub const THESIS_240MAH: Profile = thesis_profile(
    "thesis-240mah",
    0.0284,
    Vec3::new(1.329e-5, 1.333e-5, 2.640e-5),
    PowerSource::Lipo(LipoParams {
        capacity_mah: 240.0,
        internal_resistance_ohm: 0.1,
    }),
);

/// Thesis, 380 mAh battery (table 6.2d).
pub const THESIS_380MAH: Profile = thesis_profile(
    "thesis-380mah",
    0.0317,
    Vec3::new(1.433e-5, 1.473e-5, 2.670e-5),
    PowerSource::Lipo(LipoParams {
        capacity_mah: 380.0,
        internal_resistance_ohm: 0.1,
    }),
);

/// The widely used Crazyflie 2.x model of gym-pybullet-drones (`assets/cf2x.urdf`), for
/// comparison with the thesis:
/// - mass 0.027 kg, arm 0.0397 m (X layout, so hubs at 0.0397/√2 = 0.02807 m on each axis),
///   I_xx = I_yy = 1.4e-5, I_zz = 2.17e-5 kg·m²;
/// - kf = 3.16e-10 N/rpm² → K_t = 2.8816e-8 N/(rad/s)²; km = 7.94e-12 N·m/rpm² →
///   K_d = 7.2404e-10 N·m/(rad/s)² (× (60/2π)²);
/// - command → speed: the same project's `DSLPIDControl` map, rpm = 0.2685·PWM + 4070.3
///   (full scale 65535 → 21 666 rpm, ≈ its `MAX_RPM` for thrust-to-weight 2.25).
///
/// The URDF has no motor dynamics (speeds are set instantly), so a time constant is derived:
/// linearise the thesis's DC-motor ODE (§3.3.2) about cf2x hover, with the CF2.x motor and rotor
/// inertia of tables 6.1/6.2a (the same hardware) and cf2x's own drag coefficient:
/// `1/τ = 1/(R_m·K_v·K_Q·J_r) + 2·K_d·ω_h/J_r`, with ω_h = √(m·g/(4·K_t)) = 1515.9 rad/s, gives
/// `1/τ = 14.218 + 73.79 = 88.01 s⁻¹`, so **τ = 0.01136 s**. (`tests::cf2x_time_constant`
/// recomputes this.) The battery is the stock 240 mAh pack that the 27 g includes; its current is
/// estimated from shaft torque with the thesis motor constants.
pub const CF2X: Profile = Profile {
    name: "cf2x",
    mass_kg: 0.027,
    inertia_kg_m2: Vec3::new(1.4e-5, 1.4e-5, 2.17e-5),
    geometry: Geometry {
        hub_offset_x_m: 0.0397 * core::f64::consts::FRAC_1_SQRT_2,
        hub_offset_y_m: 0.0397 * core::f64::consts::FRAC_1_SQRT_2,
        hub_offset_z_m: 0.0,
    },
    rotor: RotorParams {
        thrust_coeff_n_per_rad2_s2: 3.16e-10 * RPM2_TO_RAD2,
        drag_coeff_nm_per_rad2_s2: 7.94e-12 * RPM2_TO_RAD2,
        inertia_kg_m2: 2.9747e-8,
    },
    motor: MotorModel::FirstOrder(FirstOrderMotorParams {
        time_constant_s: 0.01136,
        rpm_per_command: 0.2685,
        rpm_offset: 4070.3,
        electrical: THESIS_MOTOR,
    }),
    commands: THESIS_COMMANDS,
    power: PowerSource::Lipo(LipoParams {
        capacity_mah: 240.0,
        internal_resistance_ohm: 0.1,
    }),
    aero: None,
};

/// `thesis-240mah` with the terms the thesis model leaves out: Förster's rotor drag
/// ([`FORSTER_ROTOR_DRAG`]), ground effect ([`CF2_GROUND_EFFECT`]) and a seeded spread
/// between the motors ([`CF2_MOTOR_VARIATION`]). Mass, inertia, rotors, motors and battery
/// are the thesis's, so a difference against `thesis-240mah` is these terms' doing.
pub const CF2_REALISTIC: Profile = Profile {
    name: "cf2-realistic",
    aero: Some(AeroParams {
        rotor_drag: Some(FORSTER_ROTOR_DRAG),
        ground_effect: Some(CF2_GROUND_EFFECT),
        motor_variation: Some(CF2_MOTOR_VARIATION),
    }),
    ..THESIS_240MAH
};

/// Every built-in profile, in the order of [`Profile::NAMES`].
pub const PROFILES: [Profile; 5] = [
    THESIS_NONE,
    THESIS_240MAH,
    THESIS_380MAH,
    CF2X,
    CF2_REALISTIC,
];

/// A profile name that is not built in.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
#[error(
    "unknown vehicle profile {name:?} (known: thesis-none, thesis-240mah, thesis-380mah, cf2x, cf2-realistic)"
)]
pub struct UnknownProfile {
    pub name: String,
}

/// A profile whose numbers cannot describe a vehicle.
#[derive(Debug, Clone, PartialEq, Error)]
#[error("profile parameter {field} = {value} is out of range ({expected})")]
pub struct InvalidProfile {
    pub field: &'static str,
    pub value: f64,
    pub expected: &'static str,
}

impl Profile {
    /// The names [`Profile::by_name`] accepts.
    pub const NAMES: [&'static str; 5] = [
        "thesis-none",
        "thesis-240mah",
        "thesis-380mah",
        "cf2x",
        "cf2-realistic",
    ];

    pub fn by_name(name: &str) -> Result<Profile, UnknownProfile> {
        PROFILES
            .iter()
            .find(|p| p.name == name)
            .copied()
            .ok_or_else(|| UnknownProfile {
                name: name.to_owned(),
            })
    }

    /// This profile with its LiPo's capacity set to `capacity_mah`, and nothing else changed
    /// (mass, inertia and internal resistance stay the profile's): a pack that lasts a long
    /// run, not a real one. Refused for a bench supply and for a capacity that is not finite
    /// and > 0.
    pub fn with_capacity_mah(mut self, capacity_mah: f64) -> Result<Profile, InvalidProfile> {
        match &mut self.power {
            PowerSource::Lipo(l) => l.capacity_mah = capacity_mah,
            PowerSource::Bench { .. } => {
                return Err(InvalidProfile {
                    field: "power.capacity_mah",
                    value: capacity_mah,
                    expected: "a profile with a battery; this one runs on a bench supply",
                })
            }
        }
        self.validate()?;
        Ok(self)
    }

    /// Weight (N).
    pub fn weight_n(&self) -> f64 {
        self.mass_kg * GRAVITY_M_S2
    }

    /// The rotor speed at which four rotors carry the weight: m·g = 4·K_t·ω² (rad/s).
    pub fn hover_rotor_speed_rad_s(&self) -> f64 {
        (self.weight_n() / (4.0 * self.rotor.thrust_coeff_n_per_rad2_s2)).sqrt()
    }

    /// Checks every number is finite and physically meaningful, so a custom profile cannot
    /// make the integrator divide by zero.
    pub fn validate(&self) -> Result<(), InvalidProfile> {
        fn positive(field: &'static str, value: f64) -> Result<(), InvalidProfile> {
            if value.is_finite() && value > 0.0 {
                Ok(())
            } else {
                Err(InvalidProfile {
                    field,
                    value,
                    expected: "finite and > 0",
                })
            }
        }
        fn non_negative(field: &'static str, value: f64) -> Result<(), InvalidProfile> {
            if value.is_finite() && value >= 0.0 {
                Ok(())
            } else {
                Err(InvalidProfile {
                    field,
                    value,
                    expected: "finite and >= 0",
                })
            }
        }
        fn motor(m: &DcMotorParams) -> Result<(), InvalidProfile> {
            positive("motor.kv_rad_per_v_s", m.kv_rad_per_v_s)?;
            positive("motor.kq_a_per_nm", m.kq_a_per_nm)?;
            positive("motor.winding_resistance_ohm", m.winding_resistance_ohm)?;
            non_negative("motor.no_load_current_a", m.no_load_current_a)
        }
        positive("mass_kg", self.mass_kg)?;
        positive("inertia_kg_m2.x", self.inertia_kg_m2.x)?;
        positive("inertia_kg_m2.y", self.inertia_kg_m2.y)?;
        positive("inertia_kg_m2.z", self.inertia_kg_m2.z)?;
        positive("geometry.hub_offset_x_m", self.geometry.hub_offset_x_m)?;
        positive("geometry.hub_offset_y_m", self.geometry.hub_offset_y_m)?;
        non_negative("geometry.hub_offset_z_m", self.geometry.hub_offset_z_m)?;
        positive("rotor.thrust_coeff", self.rotor.thrust_coeff_n_per_rad2_s2)?;
        non_negative("rotor.drag_coeff", self.rotor.drag_coeff_nm_per_rad2_s2)?;
        positive("rotor.inertia_kg_m2", self.rotor.inertia_kg_m2)?;
        match &self.motor {
            MotorModel::DcMotor(m) => motor(m)?,
            MotorModel::FirstOrder(f) => {
                positive("motor.time_constant_s", f.time_constant_s)?;
                non_negative("motor.rpm_per_command", f.rpm_per_command)?;
                non_negative("motor.rpm_offset", f.rpm_offset)?;
                motor(&f.electrical)?;
            }
        }
        positive("commands.full_scale", f64::from(self.commands.full_scale))?;
        match self.power {
            PowerSource::Bench { voltage_v } => positive("power.voltage_v", voltage_v)?,
            PowerSource::Lipo(l) => {
                positive("power.capacity_mah", l.capacity_mah)?;
                non_negative("power.internal_resistance_ohm", l.internal_resistance_ohm)?;
            }
        }
        if let Some(a) = &self.aero {
            a.validate()?;
        }
        Ok(())
    }
}

impl AeroParams {
    /// Checks each present part's numbers (see the parts' docs for the ranges).
    pub fn validate(&self) -> Result<(), InvalidProfile> {
        fn check(
            field: &'static str,
            value: f64,
            ok: bool,
            expected: &'static str,
        ) -> Result<(), InvalidProfile> {
            if value.is_finite() && ok {
                Ok(())
            } else {
                Err(InvalidProfile {
                    field,
                    value,
                    expected,
                })
            }
        }
        if let Some(d) = &self.rotor_drag {
            let k = d.k_aero_kg_per_rad;
            let e = "finite and <= 0 (drag opposes the motion)";
            check("aero.rotor_drag_x_kg_per_rad", k.x, k.x <= 0.0, e)?;
            check("aero.rotor_drag_y_kg_per_rad", k.y, k.y <= 0.0, e)?;
            check("aero.rotor_drag_z_kg_per_rad", k.z, k.z <= 0.0, e)?;
        }
        if let Some(g) = &self.ground_effect {
            let r = g.rotor_radius_m;
            check(
                "aero.ground_effect_rotor_radius_m",
                r,
                r > 0.0,
                "finite and > 0",
            )?;
            let h = g.min_height_over_radius;
            check(
                "aero.ground_effect_min_height_over_radius",
                h,
                h > 0.25,
                "finite and > 0.25 (the formula diverges at z = R/4)",
            )?;
        }
        if let Some(m) = &self.motor_variation {
            let e = "finite and in [0, 0.2]";
            let k = m.thrust_coeff_rel_std;
            check("aero.thrust_coeff_rel_std", k, (0.0..=0.2).contains(&k), e)?;
            let t = m.time_constant_rel_std;
            check("aero.time_constant_rel_std", t, (0.0..=0.2).contains(&t), e)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn by_name_knows_every_listed_name() {
        for name in Profile::NAMES {
            let p = Profile::by_name(name).unwrap();
            assert_eq!(p.name, name);
            p.validate().unwrap();
        }
        let err = Profile::by_name("cf3").unwrap_err();
        assert_eq!(err.name, "cf3");
    }

    #[test]
    fn a_larger_capacity_changes_the_capacity_only() {
        let big = THESIS_240MAH.with_capacity_mah(6000.0).unwrap();
        let PowerSource::Lipo(l) = big.power else {
            panic!("still a LiPo: {:?}", big.power)
        };
        assert_eq!(l.capacity_mah, 6000.0);
        let back = big.with_capacity_mah(240.0).unwrap();
        assert_eq!(back, THESIS_240MAH);
        // The thesis profile itself keeps its table's pack.
        assert_eq!(
            THESIS_240MAH.power,
            PowerSource::Lipo(LipoParams {
                capacity_mah: 240.0,
                internal_resistance_ohm: 0.1,
            })
        );
        for bad in [0.0, -1.0, f64::NAN, f64::INFINITY] {
            let e = THESIS_240MAH.with_capacity_mah(bad).unwrap_err();
            assert_eq!(e.field, "power.capacity_mah");
        }
        let e = THESIS_NONE.with_capacity_mah(6000.0).unwrap_err();
        assert!(e.to_string().contains("bench supply"), "{e}");
    }

    #[test]
    fn thesis_time_constant_needs_kq_as_divisor() {
        // Errata: τ = R_m·K_v·K_Q·J_r = 1.1 · 1466.1 · 1466.1 · 2.9747e-8 = 0.07033 s (table: 0.0703).
        let tau = THESIS_MOTOR.electromechanical_time_constant_s(THESIS_ROTOR.inertia_kg_m2);
        assert!((tau - 0.0703).abs() < 1e-4, "tau = {tau}");
    }

    #[test]
    fn thesis_arm_is_x_layout() {
        let arm = THESIS_GEOMETRY.arm_length_m();
        assert!((arm - 0.0467).abs() < 1e-4, "arm = {arm}");
        assert!((CF2X.geometry.arm_length_m() - 0.0397).abs() < 1e-12);
    }

    #[test]
    fn cf2x_time_constant() {
        let FirstOrderMotorParams {
            time_constant_s,
            electrical,
            ..
        } = match CF2X.motor {
            MotorModel::FirstOrder(f) => f,
            MotorModel::DcMotor(_) => panic!("cf2x is first-order"),
        };
        let jr = CF2X.rotor.inertia_kg_m2;
        let w_h = CF2X.hover_rotor_speed_rad_s();
        assert!((w_h - 1515.9).abs() < 0.1, "cf2x hover {w_h} rad/s");
        let inv_tau = 1.0 / electrical.electromechanical_time_constant_s(jr)
            + 2.0 * CF2X.rotor.drag_coeff_nm_per_rad2_s2 * w_h / jr;
        assert!(
            (1.0 / inv_tau - time_constant_s).abs() < 1e-5,
            "{}",
            1.0 / inv_tau
        );
        // The URDF's per-rpm² coefficients, converted.
        assert!((CF2X.rotor.thrust_coeff_n_per_rad2_s2 - 2.8816e-8).abs() < 1e-12);
        assert!((CF2X.rotor.drag_coeff_nm_per_rad2_s2 - 7.2404e-10).abs() < 1e-14);
    }

    #[test]
    fn the_realistic_profile_is_the_240mah_vehicle_plus_aero_and_the_thesis_ones_have_none() {
        assert_eq!(
            Profile {
                name: THESIS_240MAH.name,
                aero: None,
                ..CF2_REALISTIC
            },
            THESIS_240MAH
        );
        for p in [THESIS_NONE, THESIS_240MAH, THESIS_380MAH, CF2X] {
            assert_eq!(p.aero, None, "{}", p.name);
        }
        // Förster's lateral drag at the thesis hover: K·ω_sum = 9.1785e-7 · 4 · 1997.9.
        let per_m_s =
            -FORSTER_ROTOR_DRAG.k_aero_kg_per_rad.x * 4.0 * THESIS_240MAH.hover_rotor_speed_rad_s();
        assert!((per_m_s - 7.335e-3).abs() < 1e-5, "{per_m_s}");
        assert!((per_m_s / THESIS_240MAH.mass_kg - 0.258).abs() < 1e-3);
    }

    #[test]
    fn validate_rejects_bad_aero_numbers_by_field() {
        let bad = |a: AeroParams| {
            Profile {
                aero: Some(a),
                ..THESIS_240MAH
            }
            .validate()
            .unwrap_err()
            .field
        };
        let drag = |x| AeroParams {
            rotor_drag: Some(RotorDragParams {
                k_aero_kg_per_rad: Vec3::new(-1e-7, x, -1e-7),
            }),
            ..AeroParams::default()
        };
        assert_eq!(bad(drag(1e-7)), "aero.rotor_drag_y_kg_per_rad");
        assert_eq!(bad(drag(f64::NAN)), "aero.rotor_drag_y_kg_per_rad");
        let ge = |r, h| AeroParams {
            ground_effect: Some(GroundEffectParams {
                rotor_radius_m: r,
                min_height_over_radius: h,
            }),
            ..AeroParams::default()
        };
        assert_eq!(bad(ge(0.0, 0.5)), "aero.ground_effect_rotor_radius_m");
        assert_eq!(
            bad(ge(0.023, 0.25)),
            "aero.ground_effect_min_height_over_radius"
        );
        let mv = |k, t| AeroParams {
            motor_variation: Some(MotorVariationParams {
                thrust_coeff_rel_std: k,
                time_constant_rel_std: t,
            }),
            ..AeroParams::default()
        };
        assert_eq!(bad(mv(-0.01, 0.0)), "aero.thrust_coeff_rel_std");
        assert_eq!(bad(mv(0.0, 0.5)), "aero.time_constant_rel_std");
        CF2_REALISTIC.validate().unwrap();
        // Every part absent is the thesis model, and valid.
        Profile {
            aero: Some(AeroParams::default()),
            ..THESIS_240MAH
        }
        .validate()
        .unwrap();
    }

    #[test]
    fn validate_rejects_nonsense() {
        let mut p = THESIS_240MAH;
        p.mass_kg = f64::NAN;
        assert_eq!(p.validate().unwrap_err().field, "mass_kg");
        let mut p = THESIS_240MAH;
        p.inertia_kg_m2.z = 0.0;
        assert!(p.validate().is_err());
    }
}
