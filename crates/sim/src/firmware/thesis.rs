//! The thesis's chapter 7 experiments, flown by the C firmware in the simulator: step
//! responses in x, y and z (7.1.4, 7.2.4) and a hover through a whole battery discharge
//! (5.3.1, figure 5.3). Pure functions that return recorded samples; writing them out is the
//! caller's business (`examples/thesis_report.rs`).

use super::metrics::{step_metrics, StepMetrics};
use super::{
    encode_position, ControllerType, Firmware, FirmwareConfig, FirmwareError, Port12Setpoint,
    Scenario, ScenarioError, ThrustCompensation,
};
use crate::battery::BatteryConfig;
use crate::math::Vec3;
use crate::sensors::ImuSample;
use crate::time::SimTime;
use crate::world::WorldConfig;

/// One recorded instant (every 10 ms).
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub struct Sample {
    pub t_s: f64,
    /// True position, NED (m).
    pub position_ned_m: [f64; 3],
    /// True roll, pitch, yaw (°).
    pub attitude_deg: [f64; 3],
    pub motors: [u16; 4],
    /// Mean rotor speed (rad/s).
    pub rotor_speed_rad_s: f64,
    pub battery_v: f64,
    /// Mixer thrust input before compensation and the z loop's share of it.
    pub u_t: f32,
    pub z_thrust: f32,
    pub thrust_scale: f32,
}

/// A recorded flight.
#[derive(Clone, Debug, PartialEq, Default)]
pub struct Run {
    pub samples: Vec<Sample>,
    /// When the vehicle left the bounds (3 m from the setpoint or 80° tilt), if it did; the
    /// record stops there.
    pub diverged_at_s: Option<f64>,
}

/// A position axis, NED.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Axis {
    X,
    Y,
    Z,
}

impl Axis {
    pub fn index(self) -> usize {
        match self {
            Axis::X => 0,
            Axis::Y => 1,
            Axis::Z => 2,
        }
    }

    /// This axis's component of `v`.
    pub fn of(self, v: [f64; 3]) -> f64 {
        let [x, y, z] = v;
        match self {
            Axis::X => x,
            Axis::Y => y,
            Axis::Z => z,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Axis::X => "x",
            Axis::Y => "y",
            Axis::Z => "z",
        }
    }
}

/// Where every experiment hovers before its step (NED, m): 1 m above the floor.
pub const HOVER_NED_M: Vec3 = Vec3::new(0.0, 0.0, -1.0);

/// A step experiment: hover at [`HOVER_NED_M`] for `settle_s`, then move the setpoint by
/// `step_m` along `axis` (for z, negative is up) and record `record_s` more.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepExperiment {
    pub firmware: FirmwareConfig,
    pub world: WorldConfig,
    pub axis: Axis,
    pub step_m: f64,
    pub settle_s: f64,
    pub record_s: f64,
    /// Fly with this base thrust instead of the vehicle's own hover trim (e.g. the trim of a
    /// lighter vehicle: 7.1.4's heavier-than-modelled flight); the z integral makes up the rest.
    pub base_thrust: Option<u16>,
}

impl StepExperiment {
    /// The defaults used for chapter 7: thesis-240mah with every sensor's noise on, 0.5 m
    /// (z: 0.5 m up), 3 s of hover first, 10 s recorded.
    pub fn new(firmware: FirmwareConfig, axis: Axis) -> Self {
        Self {
            firmware,
            world: WorldConfig {
                seed: 7,
                ..WorldConfig::default()
            },
            axis,
            step_m: if axis == Axis::Z { -0.5 } else { 0.5 },
            settle_s: 3.0,
            record_s: 10.0,
            base_thrust: None,
        }
    }
}

/// A step experiment's record and figures.
#[derive(Clone, Debug, PartialEq)]
pub struct StepRun {
    pub run: Run,
    pub t_step_s: f64,
    pub initial_m: f64,
    pub target_m: f64,
    /// On the true position along the axis.
    pub metrics: StepMetrics,
}

fn sample(s: &mut Scenario) -> Result<Sample, ScenarioError> {
    let t = s.world().truth(0)?;
    let log = s.log(0).unwrap_or_default();
    let p = t.body.position_ned_m;
    Ok(Sample {
        t_s: s.now().as_secs_f64(),
        position_ned_m: [p.x, p.y, p.z],
        attitude_deg: [
            t.state12.phi.to_degrees(),
            t.state12.theta.to_degrees(),
            t.state12.psi.to_degrees(),
        ],
        motors: t.motor_commands,
        rotor_speed_rad_s: t.rotor_speed_rad_s.iter().sum::<f64>() / 4.0,
        battery_v: t.battery_voltage_v,
        u_t: log.mixer_input.u_t,
        z_thrust: log.z_thrust,
        thrust_scale: log.thrust_scale,
    })
}

/// Runs `s` until `until`, sampling every 10 ms into `run`; false once diverged.
fn fly(
    s: &mut Scenario,
    until: SimTime,
    setpoint: Vec3,
    run: &mut Run,
) -> Result<bool, ScenarioError> {
    while s.now() < until {
        s.step()?;
        if s.now().as_nanos().is_multiple_of(10_000_000) {
            let smp = sample(s)?;
            let p = smp.position_ned_m;
            let off = (Vec3::new(p[0], p[1], p[2]) - setpoint).norm();
            let tilt = smp.attitude_deg[0].abs().max(smp.attitude_deg[1].abs());
            run.samples.push(smp);
            if off > 3.0 || tilt > 80.0 {
                run.diverged_at_s = Some(smp.t_s);
                return Ok(false);
            }
        }
    }
    Ok(true)
}

/// Flies a step experiment.
pub fn step_response(e: &StepExperiment) -> Result<StepRun, ScenarioError> {
    let mut s = Scenario::new(e.world, |_| e.firmware)?;
    let mut base = s.start_hovering(0, HOVER_NED_M)?;
    if let Some(b) = e.base_thrust {
        base = b;
        let h = HOVER_NED_M;
        s.set_setpoint(
            0,
            Port12Setpoint {
                position_ned_m: [h.x as f32, h.y as f32, h.z as f32],
                yaw_rad: 0.0,
                base_thrust: b,
                flags: crtp::thesis::FLAG_RESET_CONTROLLERS | crtp::thesis::FLAG_ARM,
            },
        )?;
    }
    let mut run = Run::default();
    let t_step = SimTime::from_millis((e.settle_s * 1000.0).round() as u64);
    let mut alive = fly(&mut s, t_step, HOVER_NED_M, &mut run)?;
    let mut target = HOVER_NED_M;
    match e.axis {
        Axis::X => target.x += e.step_m,
        Axis::Y => target.y += e.step_m,
        Axis::Z => target.z += e.step_m,
    }
    if alive {
        s.set_setpoint(
            0,
            Port12Setpoint {
                position_ned_m: [target.x as f32, target.y as f32, target.z as f32],
                yaw_rad: 0.0,
                base_thrust: base,
                flags: 0,
            },
        )?;
        let end = SimTime::from_millis(((e.settle_s + e.record_s) * 1000.0).round() as u64);
        alive = fly(&mut s, end, target, &mut run)?;
    }
    let initial = e.axis.of(HOVER_NED_M.into());
    let goal = initial + e.step_m;
    let t_step_s = t_step.as_secs_f64();
    let series: Vec<(f64, f64)> = run
        .samples
        .iter()
        .map(|smp| (smp.t_s, e.axis.of(smp.position_ned_m)))
        .collect();
    let mut metrics = step_metrics(&series, t_step_s, initial, goal);
    if !alive {
        metrics.settling_time_s = None;
        metrics.settling_time_5pct_s = None;
    }
    Ok(StepRun {
        run,
        t_step_s,
        initial_m: initial,
        target_m: goal,
        metrics,
    })
}

/// A hover at [`HOVER_NED_M`] while the battery drains from its default 4.1 V start to about
/// 3.2 V, sped up `speedup`× so a whole flight fits in `duration_s` of simulated time.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DischargeExperiment {
    pub firmware: FirmwareConfig,
    pub speedup: f64,
    pub duration_s: f64,
}

impl DischargeExperiment {
    /// 10× speed-up: a 240 mAh hover (4–5 minutes from 4.1 V to 3.2 V, see the physics test
    /// `a_compensated_hover_drains_the_battery_from_4v1_to_3v2`) takes about 30 s of simulated
    /// time, slow enough next to the z loop that the sag is a disturbance, not a step.
    pub fn new(firmware: FirmwareConfig) -> Self {
        Self {
            firmware,
            speedup: 10.0,
            duration_s: 60.0,
        }
    }
}

/// Flies a discharge experiment; stops early if the vehicle diverges or the battery is below
/// 3.2 V (loaded).
pub fn discharge(e: &DischargeExperiment) -> Result<Run, ScenarioError> {
    let world = WorldConfig {
        seed: 11,
        battery: BatteryConfig {
            initial_soc: 0.9,
            discharge_speedup: e.speedup,
        },
        ..WorldConfig::default()
    };
    let mut s = Scenario::new(world, |_| e.firmware)?;
    s.start_hovering(0, HOVER_NED_M)?;
    let mut run = Run::default();
    let end = SimTime::from_millis((e.duration_s * 1000.0).round() as u64);
    while s.now() < end {
        let next = SimTime::from_millis(s.now().as_nanos() / 1_000_000 + 100);
        if !fly(&mut s, next, HOVER_NED_M, &mut run)? {
            break;
        }
        if run.samples.last().is_some_and(|x| x.battery_v < 3.2) {
            break;
        }
    }
    Ok(run)
}

/// The four motor commands the C core writes for `base_thrust` at `battery_v`, armed, level and
/// at its position setpoint, with the bypass controller and the given thrust compensation: one
/// 500 Hz step of a fresh core. Section 5.3.1's lift figures and the thrust-compensation
/// checks start from it.
pub fn bypass_motor_commands(
    thrust_compensation: ThrustCompensation,
    base_thrust: u16,
    battery_v: f32,
) -> Result<[u16; 4], FirmwareError> {
    let mut fw = Firmware::new(FirmwareConfig {
        controller: ControllerType::Bypass,
        thrust_compensation,
        ..FirmwareConfig::default()
    })?;
    let now = SimTime::from_millis(10);
    fw.handle_packet(now, 12, 0, &encode_position([0.0, 0.0, -1.0], 0.0));
    let sp = Port12Setpoint {
        position_ned_m: [0.0, 0.0, -1.0],
        base_thrust,
        flags: crtp::thesis::FLAG_ARM,
        ..Port12Setpoint::default()
    };
    fw.handle_packet(now, 12, 1, &sp.encode());
    let level = ImuSample {
        time: now,
        gyro_sensor_rad_s: [0.0; 3],
        accel_sensor_m_s2: [0.0, 0.0, 9.81],
    };
    Ok(fw.step_500hz(now, &level, battery_v))
}
