//! A flight flown by someone else through the stock commanders: a gateway client holding the
//! vehicle's lease (`docs/gateway.md`, "Leases"). radiod sends no setpoint of its own then,
//! but the session still reports the vehicle's real state and still guards it.
//!
//! - [`SessionCore::pilot_begin`] (the gateway took the lease for a client): only on the
//!   ground (Ready or Landed), never under a flight of radiod's own. With the thesis
//!   firmware the thrust controller goes on: the stock commanders' setpoints carry the hover
//!   command as base thrust and leave height to the core's z loop, while radiod's startup
//!   (and every touchdown of its own) leaves it off for its takeoff table. Off, base thrust
//!   alone flies the vehicle open loop in z (an HLC takeoff to 0.5 m climbed on to 2.5 m).
//! - The state follows the firmware's own report ([`Event::Firmware`]): motors running
//!   (`rfw.mode` FLY/FALLBACK, the stock supervisor's "flying") on the ground is `TakingOff`,
//!   motors stopped in the air is `Landed`. What the pilot asked for
//!   ([`SessionCore::pilot_intent`], the gateway reads it from the client's packets) gives
//!   the phase within the flight: `TakingOff` becomes `Flying` within
//!   [`TAKEOFF_ARRIVAL_M`] of the takeoff's height (or on a go-to or streamed setpoint, or
//!   after [`TAKEOFF_CLIMB_TIMEOUT`]); a landing command makes it `Landing`.
//! - Whenever radiod acts on a piloted vehicle in the air (the battery or geofence guard, the
//!   firmware's fallback, a stop of radiod, the lease's end), it takes the flight over
//!   ([`SessionCore::take_over`]): its own setpoint at the vehicle's pose with the base thrust
//!   the firmware reports flying, and the pilot's control ends ([`CoreStatus::piloted`] goes
//!   false, so the gateway refuses the client's moving packets from then on).
//!   If the thrust controller does not turn on, the pilot's control ends (on the ground) or
//!   radiod lands it (in the air).
//! - [`SessionCore::pilot_end`] (the lease ended): in the air radiod takes over and applies
//!   the lease's end action; on the ground the thrust controller goes back off.
//! - Positions stale in the air (older than `mocap_stale`, taking off or flying) make radiod
//!   take the flight over too, then apply `on_stale` as to a flight of its own: hold for at
//!   most `stale_hold`, then land (or land at once).
//! - From a take-over until the vehicle is down (Ready, Landed, Emergency) or held (Flying,
//!   positions fresh, inside the fence) [`CoreStatus::taken_over`] says why radiod flies it:
//!   the gateway holds the vehicle's lease under radiod's name meanwhile, so no client can
//!   command it while radiod brings it down.

use super::*;

/// The pilot's flight, as far as the core follows it.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub(super) struct StockPilot {
    /// The height (NED z) the pilot's takeoff asked for, if it sent one.
    target_z: Option<f32>,
    /// When the firmware first reported the motors running in this flight.
    airborne_since: Option<Duration>,
}

/// What a pilot's packet asks for, as the gateway reads it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PilotIntent {
    /// A high-level takeoff to `height_m` above the floor (world, up).
    Takeoff { height_m: f32 },
    /// A high-level landing.
    Land,
    /// Anything else that moves it (a go-to, a streamed setpoint).
    Move,
}

/// Why radiod took a piloted flight over ([`CoreStatus::taken_over`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum TakeOver {
    /// The battery or geofence guard acted.
    Guard(GuardReason),
    /// The firmware's report (its position watchdog's fallback).
    Fault(FirmwareFault),
    /// Positions went stale in the air (`on_stale`).
    MocapStale,
    /// The thrust controller a stock-commander flight needs did not turn on.
    ThrustControl,
    /// The pilot's lease ended in the air (its client went quiet, say).
    LeaseEnded,
    /// radiod was asked to land it (a stop of radiod lands everything in the air).
    Land,
}

impl core::fmt::Display for TakeOver {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            TakeOver::Guard(r) => write!(f, "{r}"),
            TakeOver::Fault(x) => f.write_str(x.describe()),
            TakeOver::MocapStale => f.write_str("mocap stale in flight"),
            TakeOver::ThrustControl => f.write_str("the thrust controller did not turn on"),
            TakeOver::LeaseEnded => f.write_str("the pilot's lease ended in the air"),
            TakeOver::Land => f.write_str("radiod was asked to land it"),
        }
    }
}

impl SessionCore {
    /// A stock-commander pilot flies the vehicle now.
    pub fn piloted(&self) -> bool {
        self.pilot.is_some()
    }

    /// Someone else will fly the vehicle through the stock commanders (module docs).
    pub fn pilot_begin(&mut self, _now: Duration) -> Result<(), SessionError> {
        if self.pilot.is_some() {
            return Ok(());
        }
        match self.state {
            SessionState::Ready | SessionState::Landed => {}
            SessionState::Lost => return Err(SessionError::Unavailable("link lost".into())),
            s if s.is_airborne() => {
                return Err(SessionError::FailedPrecondition(format!(
                    "radiod is flying it ({s:?}): land it first"
                )))
            }
            s => {
                return Err(SessionError::FailedPrecondition(format!(
                    "cannot be flown while {s:?}"
                )))
            }
        }
        self.pilot = Some(StockPilot::default());
        self.taken_over = None;
        // A new flight: what ended the last one is over.
        self.fault = None;
        self.airborne_seen = false;
        self.guard_new_flight();
        self.motion = Motion::Idle;
        if !self.cleared {
            // radiod's own setpoints (a touchdown's zero thrust) would end the pilot's.
            self.push(Command::ClearSetpoint);
            self.cleared = true;
        }
        self.setpoint = None;
        if !self.hlc() {
            self.push(Command::ThrustControl { enable: true });
        }
        Ok(())
    }

    /// What the pilot's latest moving packet asks for (module docs).
    pub fn pilot_intent(&mut self, now: Duration, intent: PilotIntent) {
        let Some(mut pilot) = self.pilot else { return };
        match intent {
            PilotIntent::Takeoff { height_m } if height_m.is_finite() => {
                pilot.target_z = Some(-height_m);
                if self.state == SessionState::Landing {
                    // Up again before it was down.
                    self.set_state(SessionState::TakingOff);
                }
            }
            PilotIntent::Takeoff { .. } => {}
            PilotIntent::Land => {
                if matches!(self.state, SessionState::TakingOff | SessionState::Flying) {
                    self.set_state(SessionState::Landing);
                }
            }
            PilotIntent::Move => {
                pilot.target_z = None;
                if matches!(self.state, SessionState::TakingOff | SessionState::Landing) {
                    self.set_state(SessionState::Flying);
                }
            }
        }
        self.pilot = Some(pilot);
        self.advance_pilot(now);
    }

    /// The pilot's lease ended with `end` (module docs).
    pub fn pilot_end(&mut self, now: Duration, end: LeaseEnd) -> Result<(), SessionError> {
        if self.pilot.is_none() {
            return Ok(());
        }
        if self.state.is_airborne() {
            let was_landing = self.state == SessionState::Landing;
            self.take_over(now, TakeOver::LeaseEnded);
            if self.setpoint.is_none() {
                // No pose: `take_over` left it to the firmware's watchdog, reported Landing.
                return Ok(());
            }
            return match end {
                // The pilot was landing it: radiod finishes the landing.
                _ if was_landing => self.land(now),
                // Its own setpoint at the pose (`take_over`) is the hold.
                LeaseEnd::Stop | LeaseEnd::Hold => Ok(()),
                LeaseEnd::Land => self.land(now),
            };
        }
        self.pilot = None;
        if !self.hlc() {
            // Back as the startup leaves it, for radiod's own takeoff table.
            self.push(Command::ThrustControl { enable: false });
        }
        Ok(())
    }

    /// The thrust controller a pilot's flight needs could not be turned on: on the ground the
    /// pilot's control ends before it flies (the gateway refuses its packets); in the air radiod
    /// takes the flight over and lands it.
    pub(super) fn pilot_thrust_control_failed(&mut self, now: Duration) {
        if self.state.is_airborne() {
            self.take_over(now, TakeOver::ThrustControl);
            self.start_landing(now);
        } else {
            tracing::warn!(
                "the thrust controller did not turn on: the gateway's client may not fly"
            );
            self.pilot = None;
        }
    }

    /// radiod takes over a piloted flight in the air: its own setpoint where the vehicle is,
    /// with the base thrust the firmware reports flying (the same z loop, so nothing jumps),
    /// and the pilot's control ends. A no-op unless a pilot flies it in the air.
    pub(super) fn take_over(&mut self, now: Duration, why: TakeOver) {
        if self.pilot.is_none() || !self.state.is_airborne() {
            return;
        }
        tracing::warn!(state = ?self.state, %why, "radiod takes over a flight flown through the gateway");
        self.pilot = None;
        self.taken_over = Some(why);
        let base = self.flying_base_thrust();
        let here = self
            .pose
            .map(|p| ([p.x, p.y, p.z.min(0.0)], p.yaw))
            .filter(|(pos, _)| finite3(*pos));
        match here {
            Some((pos, yaw)) => {
                self.setpoint = Some(PositionSetpoint {
                    pos_m: pos,
                    yaw_rad: yaw,
                    base_thrust: base,
                });
                if self.state != SessionState::Flying {
                    // Radiod's landing and hold start from Flying.
                    self.set_state(SessionState::Flying);
                }
                if self.hlc() {
                    self.emit_hlc_go_to(pos, pos, yaw);
                } else {
                    self.emit_setpoint(false);
                }
            }
            None => {
                // No pose to hold it at: the firmware's own watchdog brings it down; radiod
                // reports the landing and ends it when the firmware says the motors stopped.
                self.setpoint = None;
                self.at_floor_since = None;
                self.floor_z = None;
                self.ramp_at = now;
                self.set_state(SessionState::Landing);
            }
        }
    }

    /// Why radiod lands a piloted flight that nothing named a reason for: what the guard or
    /// the firmware said, else radiod was asked to.
    pub(super) fn landing_take_over(&self) -> TakeOver {
        match (self.guard_reason(), self.fault) {
            (Some(r @ (GuardReason::BatteryLand { .. } | GuardReason::OutsideFence { .. })), _) => {
                TakeOver::Guard(r)
            }
            (_, Some(f)) => TakeOver::Fault(f),
            _ => TakeOver::Land,
        }
    }

    /// Whether the flight radiod took over is down or held, so its lease may go
    /// (module docs): on the ground, or flying with fresh positions inside the fence.
    pub(super) fn take_over_settled(&self) -> bool {
        match self.state {
            SessionState::Ready | SessionState::Landed | SessionState::Emergency => true,
            SessionState::Flying => !self.stale_handled && !self.guard_fence_handled(),
            _ => false,
        }
    }

    /// The take-over's reason while it lasts (module docs).
    pub fn taken_over(&self) -> Option<TakeOver> {
        self.taken_over.filter(|_| !self.take_over_settled())
    }

    /// Forget a take-over that is settled, so that it never comes back.
    pub(super) fn settle_take_over(&mut self) {
        if self.taken_over.is_some() && self.take_over_settled() {
            tracing::info!("the flight radiod took over is down or held");
            self.taken_over = None;
        }
    }

    /// Positions stale in a piloted flight in the air: radiod takes it over, and `on_stale`
    /// applies as to its own flights (`check_stale`). `true` when it did.
    pub(super) fn pilot_mocap_stale(&mut self, now: Duration) -> bool {
        if !matches!(self.state, SessionState::TakingOff | SessionState::Flying) {
            return false;
        }
        let age = self.mocap_age(now).unwrap_or(Duration::MAX);
        if age <= self.config.mocap_stale {
            return false;
        }
        self.take_over(now, TakeOver::MocapStale);
        true
    }

    /// The base thrust the firmware flies with (thesis report), else the takeoff table's
    /// final (hover) step: what a take-over in the air (here, or of a vehicle found airborne at
    /// connect) starts from.
    pub(super) fn flying_base_thrust(&self) -> u16 {
        match self.firmware {
            Some(FirmwareState::Thesis {
                base_thrust: Some(b),
                ..
            }) if b > 0 => b,
            _ => self
                .config
                .takeoff
                .steps
                .last()
                .map(|s| s.base_thrust)
                .unwrap_or(0),
        }
    }

    /// A firmware report during a piloted flight; `true` when it was handled here.
    pub(super) fn pilot_firmware(&mut self, now: Duration, fw: FirmwareState) -> bool {
        let Some(mut pilot) = self.pilot else {
            return false;
        };
        let was = self.state;
        match was {
            SessionState::Ready | SessionState::Landed if fw.airborne() => {
                tracing::info!(
                    "a flight through the gateway: the firmware reports the motors running"
                );
                pilot.airborne_since = Some(now);
                self.airborne_seen = true;
                self.landed_at = None;
                self.set_state(SessionState::TakingOff);
                self.pilot = Some(pilot);
                self.advance_pilot(now);
                true
            }
            s if s.is_airborne() && fw.motors_cut() => {
                // The cut ends the flight as for radiod's own (`firmware_cut`); the pilot keeps
                // the lease, and only a new takeoff of its own spins the motors again.
                self.firmware_cut(now, health::cut_fault(fw));
                true
            }
            s if s.is_airborne() && fw.in_fallback() => {
                // No positions: radiod lands it (the firmware is descending already).
                self.fault = Some(FirmwareFault::WatchdogFallback);
                false
            }
            s if s.is_airborne() && !fw.airborne() => {
                tracing::info!(state = ?s, "a flight through the gateway: the motors stopped");
                pilot.airborne_since = None;
                pilot.target_z = None;
                self.pilot = Some(pilot);
                self.landed_at = Some(now);
                self.set_state(SessionState::Landed);
                true
            }
            _ => true,
        }
    }

    /// A piloted takeoff arrives (module docs).
    pub(super) fn advance_pilot(&mut self, now: Duration) {
        let Some(pilot) = self.pilot else { return };
        if self.state != SessionState::TakingOff {
            return;
        }
        let arrived = match (pilot.target_z, self.fresh_pose(now)) {
            (Some(z), Some(p)) => (p.z - z).abs() <= TAKEOFF_ARRIVAL_M,
            _ => false,
        };
        let timed_out = pilot
            .airborne_since
            .is_some_and(|t| now.saturating_sub(t) >= TAKEOFF_CLIMB_TIMEOUT);
        if arrived || timed_out {
            self.set_state(SessionState::Flying);
        }
    }
}

#[cfg(test)]
mod tests;
