//! A takeoff, a hover and a landing through the stock emulation's high-level commander path,
//! as `radiod --sim N --profile P` flies them: a [`Fleet`] of one vehicle running the C core,
//! fed mocap, sent `Takeoff2` and later `Land2` as packets, measured on the world's truth
//! (`docs/sim.md`, "Takeoff and landing"). Ground effect acts at lift-off and touchdown on a
//! profile that has it (`cf2-realistic`), so this is where a vehicle that bounced or climbed
//! on it would show.

use super::fleet::{firmware_config_of, Fleet, FleetConfig};
use crate::firmware::{Firmware, FirmwareError};
use crate::time::SimTime;
use crate::world::{ConfigError, WorldConfig, WorldError};
use crtp::hlc::{GroupMask, HighLevel};
use crtp::Message;
use thiserror::Error;

/// The flight: `Takeoff2` to `height_m` over `takeoff_s` at t = 0, hold until `land_at_s`,
/// then `Land2` to 0 m over `land_s`, recorded until `end_s`.
#[derive(Clone, Debug, PartialEq)]
pub struct TakeoffExperiment {
    /// One vehicle is flown (vehicle 0); the profile and seed are the world's.
    pub world: WorldConfig,
    pub height_m: f32,
    pub takeoff_s: f32,
    pub land_at_s: f64,
    pub land_s: f32,
    pub end_s: f64,
}

impl TakeoffExperiment {
    /// `crazyctl takeoff`'s shape: 0.5 m over 2 s, 6 s in the air, a 2 s landing.
    pub fn new(world: WorldConfig) -> Self {
        Self {
            world: WorldConfig {
                vehicle_count: 1,
                ..world
            },
            height_m: 0.5,
            takeoff_s: 2.0,
            land_at_s: 6.0,
            land_s: 2.0,
            end_s: 10.0,
        }
    }
}

/// What the flight did, on the true height of the centre of mass above the floor.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TakeoffRun {
    /// The first step airborne after the takeoff command (s).
    pub lift_off_s: Option<f64>,
    /// Floor contacts between the lift-off and the landing command: a bounce at lift-off.
    pub contacts_in_flight: u32,
    /// The highest point before the landing command (m).
    pub peak_height_m: f64,
    /// `peak_height_m − height_m` (m; negative if it never got there).
    pub overshoot_m: f64,
    /// From the takeoff command to the time after which the height stays within ±5 cm of the
    /// target until the landing command (s); `None` if it is not within at the landing.
    pub within_5cm_s: Option<f64>,
    /// |height − target| at the landing command (m).
    pub hover_error_m: f64,
    /// The first floor contact after the landing command, from that command (s).
    pub touchdown_s: Option<f64>,
    /// Downward speed on the step before that contact (m/s).
    pub touchdown_speed_m_s: f64,
    /// When the commander stopped the motors, from the landing command (s).
    pub motors_off_s: Option<f64>,
    /// The height when they stopped (m): what the vehicle then falls.
    pub height_at_motors_off_m: f64,
    /// The highest point after the first contact (m): a bounce or a climb on ground effect.
    pub rebound_height_m: f64,
    /// Whether the vehicle stands on the floor at the end.
    pub grounded_at_end: bool,
}

#[derive(Debug, Error)]
pub enum TakeoffError {
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error(transparent)]
    World(#[from] WorldError),
    #[error(transparent)]
    Firmware(#[from] FirmwareError),
    #[error("the high-level command did not encode: {0}")]
    Encode(String),
}

fn send(f: &mut Fleet, m: Message) -> Result<(), TakeoffError> {
    let bytes = m
        .to_bytes()
        .map_err(|e| TakeoffError::Encode(e.to_string()))?;
    f.handle_uplink(0, &bytes)?;
    Ok(())
}

/// Flies `e` and measures it. Simulated time only: a 10 s flight is about 10⁴ steps.
pub fn takeoff_hover_land(e: &TakeoffExperiment) -> Result<TakeoffRun, TakeoffError> {
    // The core is built first so a bad configuration is an error, not a panic in the closure.
    let mut core = Some(Firmware::new(firmware_config_of(0))?);
    let mut f = Fleet::new(
        FleetConfig {
            world: e.world,
            ..FleetConfig::default()
        },
        |_| match core.take() {
            Some(c) => Box::new(c),
            // Only one vehicle (TakeoffExperiment::new); any other gets no core of its own.
            None => Box::new(super::NullCore::default()),
        },
    )?;
    send(
        &mut f,
        Message::HighLevel(HighLevel::Takeoff2 {
            group_mask: GroupMask::ALL,
            height_m: e.height_m,
            yaw_rad: 0.0,
            use_current_yaw: true,
            duration_s: e.takeoff_s,
        }),
    )?;
    let target = f64::from(e.height_m);
    let land_at = SimTime::from_millis((e.land_at_s * 1000.0).round() as u64);
    let end = SimTime::from_millis((e.end_s * 1000.0).round() as u64);
    let mut out = TakeoffRun {
        lift_off_s: None,
        contacts_in_flight: 0,
        peak_height_m: 0.0,
        overshoot_m: -target,
        within_5cm_s: None,
        hover_error_m: f64::INFINITY,
        touchdown_s: None,
        touchdown_speed_m_s: 0.0,
        motors_off_s: None,
        height_at_motors_off_m: 0.0,
        rebound_height_m: 0.0,
        grounded_at_end: false,
    };
    let mut landed = false;
    let mut last_outside_s = 0.0;
    let mut prev_vz = 0.0;
    let mut on_floor = false;
    while f.now() < end {
        f.step()?;
        while f.poll_downlink(0)?.is_some() {}
        let now = f.now();
        let t = now.as_secs_f64();
        let truth = f.world().truth(0)?;
        let h = -truth.body.position_ned_m.z;
        let vz = truth.velocity_ned_m_s.z;
        if !landed {
            if out.lift_off_s.is_none() && !truth.grounded {
                out.lift_off_s = Some(t);
            } else if out.lift_off_s.is_some() && h <= 0.0 && !on_floor {
                out.contacts_in_flight += 1;
            }
            on_floor = out.lift_off_s.is_some() && h <= 0.0;
            out.peak_height_m = out.peak_height_m.max(h);
            if (h - target).abs() > 0.05 {
                last_outside_s = t;
            }
            if now >= land_at {
                landed = true;
                out.hover_error_m = (h - target).abs();
                out.within_5cm_s = (out.hover_error_m <= 0.05).then_some(last_outside_s);
                send(
                    &mut f,
                    Message::HighLevel(HighLevel::Land2 {
                        group_mask: GroupMask::ALL,
                        height_m: 0.0,
                        yaw_rad: 0.0,
                        use_current_yaw: true,
                        duration_s: e.land_s,
                    }),
                )?;
            }
        } else {
            let since = t - land_at.as_secs_f64();
            if out.touchdown_s.is_none() && (truth.grounded || h <= 0.0) {
                out.touchdown_s = Some(since);
                out.touchdown_speed_m_s = prev_vz;
            } else if out.touchdown_s.is_some() {
                out.rebound_height_m = out.rebound_height_m.max(h);
            }
            if out.motors_off_s.is_none() && !f.crazyflie(0)?.motors_enabled() {
                out.motors_off_s = Some(since);
                out.height_at_motors_off_m = h;
            }
        }
        prev_vz = vz;
    }
    out.overshoot_m = out.peak_height_m - target;
    out.grounded_at_end = f.world().truth(0)?.grounded;
    Ok(out)
}
