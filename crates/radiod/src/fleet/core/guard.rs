//! The guard: what the core does on its own, whatever an operator or a lease asked, when a
//! measurement says the flight cannot go on as commanded.
//!
//! - **Battery.** `pm.vbat` in flight below [`GuardConfig::battery_warn_v`] for
//!   [`BATTERY_SUSTAIN`] sets a warning reason; below [`GuardConfig::battery_land_v`] for as
//!   long starts a landing; one reading [`BATTERY_CRITICAL_BELOW_LAND_V`] under the landing
//!   voltage starts it at once (a sag that deep is a failing pack or connector, not a
//!   manoeuvre, and the thrust it leaves is falling away). A landing is not undone by
//!   anything but an emergency stop (a go-to, a hold or a lease's end all need `Flying`), and
//!   a takeoff is refused while the last reading is below the landing voltage.
//! - **Geofence on measured positions.** A pose outside the box by more than
//!   [`Geofence::margin_m`] (on any axis) while taking off or flying stops the running motion
//!   and, per [`Geofence::on_breach`], either sets the setpoint to the nearest point inside the
//!   box (return) or lands from that point (land). Commanded points are checked against the
//!   box itself (`check_fence`); the margin is only for what the vehicle really does (tracking
//!   error, wind, a bad controller), so an overshoot at the edge does not trip it.
//!
//! Every action leaves a [`GuardReason`] in the status, which the API shows as the state's
//! reason. Inputs are measurements with `now` passed in; nothing here reads a clock.

use std::time::Duration;

use serde::{Deserialize, Serialize};

use super::{Geofence, SessionCore, SessionState};
use crate::scheduler::Position;

/// A battery reading must stay below a threshold this long before the guard acts: a climb or
/// a go-to's acceleration sags a 1S LiPo for a fraction of a second (internal resistance), and
/// one low sample must not land a vehicle. The stock firmware waits 5 s for its own low-power
/// state; 1 s reacts sooner while still ignoring a manoeuvre's sag.
pub const BATTERY_SUSTAIN: Duration = Duration::from_secs(1);

/// A reading this far under [`GuardConfig::battery_land_v`] in flight lands at once, without
/// [`BATTERY_SUSTAIN`]: 3.0 V with the defaults, the stock firmware's critical level (its
/// `CRITICAL_LOW_VOLTAGE`, below which it shuts down after 5 s). A manoeuvre does not sag a
/// pack that far: full thrust draws about 5.5 A against a hover's 2.7 A, 0.3 V more across
/// the cell's 0.1 Ω, so a pack at the warning voltage in hover reads about 3.0 V at full
/// thrust. A step that deep costs the motors a quarter of their thrust or more (thrust goes
/// with the square of the voltage they get), so the second of [`BATTERY_SUSTAIN`] is flown
/// with next to no margin, and radiod would report FLYING while the vehicle sinks.
pub const BATTERY_CRITICAL_BELOW_LAND_V: f32 = 0.2;

/// Default warning voltage, loaded (in flight). The sim's LiPo and the firmware's charge curve
/// put a resting cell's last 10 % between 3.65 V and 3.30 V; a hovering Crazyflie sags about
/// 0.3 V below rest, so 3.3 V in hover is about 10–15 % left: a minute or so of flight.
/// Also the value below which the API reports "battery low".
pub const DEFAULT_BATTERY_WARN_V: f32 = 3.3;
/// Default landing voltage, loaded: the stock firmware's own low-battery threshold (3.2 V,
/// its `LOW_VOLTAGE`; it cuts at 3.0 V). A landing from 2.5 m at the default 0.3 m/s takes
/// about 8 s, which a cell at 3.2 V under load still supplies before the 3.0 V cut.
pub const DEFAULT_BATTERY_LAND_V: f32 = 3.2;
/// Default `[geofence] margin_m`: well above the sim's and a tuned Crazyflie's tracking error
/// at a go-to's end (a few cm) and mocap noise (under 1 mm), well below the room's walls.
pub const DEFAULT_FENCE_MARGIN_M: f64 = 0.1;

/// `[geofence] on_breach`: what to do with a vehicle measured outside the box by more than
/// the margin.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum OnBreach {
    /// Stop where it is and fly back to the nearest point inside the box, then hold there.
    Return,
    /// Stop, come back to the nearest point inside and land there (the default: a vehicle
    /// that left its box is not doing what it is told, so it is brought down).
    #[default]
    Land,
}

/// The battery thresholds (from `[safety]`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GuardConfig {
    pub battery_warn_v: f32,
    pub battery_land_v: f32,
}

impl Default for GuardConfig {
    fn default() -> Self {
        GuardConfig {
            battery_warn_v: DEFAULT_BATTERY_WARN_V,
            battery_land_v: DEFAULT_BATTERY_LAND_V,
        }
    }
}

/// Why the core acted (or warns) on its own: the status's reason.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum GuardReason {
    /// In flight below the warning voltage (still flying).
    BatteryLow { volts: f32 },
    /// Below the landing voltage: landed, or landing.
    BatteryLand { volts: f32 },
    /// Measured outside the geofence by `by_m` (more than its margin).
    OutsideFence { by_m: f32, action: OnBreach },
}

impl core::fmt::Display for GuardReason {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            GuardReason::BatteryLow { volts } => {
                write!(f, "battery low: {volts:.2} V in flight")
            }
            GuardReason::BatteryLand { volts } => {
                write!(f, "battery {volts:.2} V below the landing voltage: landing")
            }
            GuardReason::OutsideFence { by_m, action } => {
                let what = match action {
                    OnBreach::Return => "returning inside",
                    OnBreach::Land => "landing inside",
                };
                write!(
                    f,
                    "measured {by_m:.2} m outside the geofence (more than its margin): {what}"
                )
            }
        }
    }
}

/// While the battery reads below the landing voltage the landing ramp runs at this fraction
/// of the landing speed (and the sink rule and the press go by that speed). A sagged battery
/// leaves the motors the least headroom: at 2.49 V full command carried 1.01 of the weight,
/// and the ramp leading at 0.3 m/s pulled enough thrust off for the vehicle to reach 0.50
/// m/s before the sink rule held it, from where full command could not brake it (chaos seed
/// 99).
pub const BATTERY_LANDING_SPEED_FACTOR: f32 = 0.5;

/// The guard's state inside a [`SessionCore`].
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub(super) struct Guard {
    /// The latest battery reading.
    volts: Option<f32>,
    /// Since when the readings have been below the warning / landing voltage.
    below_warn_since: Option<Duration>,
    below_land_since: Option<Duration>,
    /// The fence was acted on; cleared once a pose is inside the box again.
    fence_handled: bool,
    reason: Option<GuardReason>,
}

/// How far a world-frame point lies outside the box: the largest excess over any bound, 0
/// inside (bounds included).
pub fn outside_by_m(fence: &Geofence, world_m: [f64; 3]) -> f64 {
    let mut by = 0.0f64;
    for ((lo, hi), v) in fence.min_m.iter().zip(&fence.max_m).zip(&world_m) {
        by = by.max(lo - v).max(v - hi);
    }
    by
}

/// The nearest point inside the box to an NED point, in NED.
pub fn clamp_into_ned(fence: &Geofence, p_ned: [f32; 3]) -> [f32; 3] {
    let world = [
        f64::from(p_ned[0]),
        -f64::from(p_ned[1]),
        -f64::from(p_ned[2]),
    ];
    let mut c = [0.0f64; 3];
    for (i, out) in c.iter_mut().enumerate() {
        let (Some(&v), Some(&lo), Some(&hi)) =
            (world.get(i), fence.min_m.get(i), fence.max_m.get(i))
        else {
            continue;
        };
        *out = v.clamp(lo, hi.max(lo));
    }
    [c[0] as f32, -(c[1] as f32), -(c[2] as f32)]
}

impl SessionCore {
    /// The landing's speed: the configured one, or [`BATTERY_LANDING_SPEED_FACTOR`] of it while
    /// the battery reads below the landing voltage.
    pub(super) fn landing_speed_mps(&self) -> f32 {
        let speed = self.config.landing_speed_mps;
        if self
            .guard
            .volts
            .is_some_and(|v| v < self.config.guard.battery_land_v)
        {
            speed * BATTERY_LANDING_SPEED_FACTOR
        } else {
            speed
        }
    }

    /// A battery reading (`pm.vbat`, volts) at `now`.
    pub fn handle_battery(&mut self, now: Duration, volts: f32) {
        if !volts.is_finite() || self.state == SessionState::Emergency {
            return;
        }
        let cfg = self.config.guard;
        let g = &mut self.guard;
        g.volts = Some(volts);
        g.below_warn_since = if volts < cfg.battery_warn_v {
            Some(g.below_warn_since.unwrap_or(now))
        } else {
            None
        };
        g.below_land_since = if volts < cfg.battery_land_v {
            Some(g.below_land_since.unwrap_or(now))
        } else {
            None
        };
        if !matches!(self.state, SessionState::TakingOff | SessionState::Flying) {
            return;
        }
        let held = |since: Option<Duration>| {
            since.is_some_and(|t| now.saturating_sub(t) >= BATTERY_SUSTAIN)
        };
        let critical = volts < cfg.battery_land_v - BATTERY_CRITICAL_BELOW_LAND_V;
        if critical || held(self.guard.below_land_since) {
            tracing::warn!(
                volts,
                land_v = cfg.battery_land_v,
                "battery low in flight: landing"
            );
            self.guard.reason = Some(GuardReason::BatteryLand { volts });
            self.start_landing(now);
        } else if held(self.guard.below_warn_since)
            && !matches!(self.guard.reason, Some(GuardReason::BatteryLow { .. }))
        {
            tracing::warn!(volts, warn_v = cfg.battery_warn_v, "battery low in flight");
            self.guard.reason = Some(GuardReason::BatteryLow { volts });
        }
    }

    /// Refuse a takeoff on a battery already below the landing voltage.
    pub(super) fn check_battery_for_takeoff(&self) -> Result<(), super::SessionError> {
        match self.guard.volts {
            Some(v) if v < self.config.guard.battery_land_v => {
                Err(super::SessionError::FailedPrecondition(format!(
                    "battery {v:.2} V is below the landing voltage {} V",
                    self.config.guard.battery_land_v
                )))
            }
            _ => Ok(()),
        }
    }

    /// A takeoff starts a new flight: a reason from the last one no longer applies.
    pub(super) fn guard_new_flight(&mut self) {
        self.guard.reason = None;
        self.guard.fence_handled = false;
    }

    /// The fence was acted on and the vehicle is not back inside it yet.
    pub(super) fn guard_fence_handled(&self) -> bool {
        self.guard.fence_handled
    }

    /// Why the core acted on its own, if it did (kept until the next takeoff).
    pub fn guard_reason(&self) -> Option<GuardReason> {
        self.guard.reason
    }

    /// Check a measured pose against the fence and its margin (module docs).
    pub(super) fn guard_pose(&mut self, now: Duration, p: Position) {
        let fence = &self.config.geofence;
        let by = outside_by_m(fence, [f64::from(p.x), -f64::from(p.y), -f64::from(p.z)]);
        if by <= 0.0 {
            self.guard.fence_handled = false;
            return;
        }
        if self.guard.fence_handled
            || by <= fence.margin_m
            || !matches!(self.state, SessionState::TakingOff | SessionState::Flying)
        {
            return;
        }
        let action = fence.on_breach;
        let inside = clamp_into_ned(fence, [p.x, p.y, p.z]);
        self.guard.fence_handled = true;
        self.guard.reason = Some(GuardReason::OutsideFence {
            by_m: by as f32,
            action,
        });
        tracing::warn!(by_m = by, ?action, "vehicle outside the geofence");
        // A gateway client's flight: radiod's from here on.
        let why = super::TakeOver::Guard(GuardReason::OutsideFence {
            by_m: by as f32,
            action,
        });
        self.take_over(now, why);
        self.takeoff = None;
        self.motion = super::Motion::Idle;
        if self.state == SessionState::TakingOff {
            // The takeoff table may have the z loop open; the closed loop is needed to fly
            // back, and the takeoff is over either way.
            self.push(super::Command::ThrustControl { enable: true });
            self.set_state(SessionState::Flying);
        }
        let base = self.setpoint.map(|s| s.base_thrust).unwrap_or(0);
        self.setpoint = Some(super::PositionSetpoint {
            pos_m: inside,
            yaw_rad: p.yaw,
            base_thrust: base,
        });
        match action {
            OnBreach::Return => {
                if self.hlc() {
                    self.emit_hlc_go_to([p.x, p.y, p.z], inside, p.yaw);
                } else {
                    self.emit_setpoint(false);
                }
            }
            OnBreach::Land => {
                self.start_landing(now);
                // The ramp starts at the nearest point inside, not where the vehicle is.
                if let Some(sp) = &mut self.setpoint {
                    let top = sp.pos_m[2];
                    sp.pos_m = inside;
                    sp.pos_m[2] = top.max(inside[2]);
                }
                if !self.hlc() {
                    self.emit_setpoint(false);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests;
