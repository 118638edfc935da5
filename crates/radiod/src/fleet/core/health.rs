//! Health: what the firmware says about itself, and what the core does about it.
//!
//! radiod's own view of a flight (the state machine in `core.rs`) is only what it asked for.
//! The firmware can disagree: the thesis core's position watchdog falls back 300 ms after its
//! last position (level attitude, a closed-loop descent at 0.3 m/s on its IMU) and ends that on
//! the floor (motors off: IDLE) or, if its descent budget from the last height runs out in the
//! air, with a cut (at most [`FIRMWARE_POSITION_CUTOFF`] after the last position), and the
//! stock supervisor locks the motors after a crash, a tumble or 2 s without setpoints. The
//! session reads the firmware's own report of that (a log block set up at startup:
//! `rfw.mode`, `rfw.wdFallbacks`, `rfw.wdCuts` on the thesis firmware, `supervisor.info` on
//! stock firmware) and hands it in as [`Event::Firmware`]; this module makes the reported
//! state follow it:
//!
//! - a **cut** (thesis mode CUT after a report that was not, or the cut counter went up since
//!   the last report; stock: the supervisor locked, crashed or tumbled) in the air ends the
//!   flight: the state becomes
//!   `Landed` with [`FirmwareFault::WatchdogCut`] / [`FirmwareFault::SupervisorLocked`], the setpoint's base
//!   thrust becomes 0 and its stream stops after a few repeats, and from then on nothing that
//!   could spin the motors is sent until a client takes off again (no re-arm when mocap comes
//!   back). The thesis core also arms only on a takeoff's setpoints (the arm flag, set only
//!   while `TakingOff`), so a setpoint that goes out before radiod has seen the cut, or a
//!   fallback's touchdown, or a reboot, does not restart it;
//! - a **fallback** (thesis mode FALLBACK, or the fallback counter went up) while taking off
//!   or flying starts a landing ([`FirmwareFault::WatchdogFallback`]): the firmware is descending on
//!   its own, and if positions come back it follows radiod's landing ramp instead of climbing
//!   back to the old setpoint;
//! - a landing ends (`Landed`) when the firmware says its motors have stopped; a fallback that
//!   ends on the floor (thesis mode IDLE after FALLBACK) ends a flight the same way;
//! - at connect, a vehicle the firmware reports airborne is never `Ready`:
//!   [`SessionCore::handle_airborne_at_connect`] takes it over or lands it
//!   ([`OnAirborne`]);
//! - a **reboot** ([`Event::Rebooted`]: the session found the firmware's log clock gone back
//!   since its last report, [`firmware_restarted`]) is [`FirmwareFault::Rebooted`]: its motors
//!   stopped, so a flight it was in is over (`Landed`, or airborne if the firmware says so), and
//!   nothing that could spin them goes out until a client takes off again. The session notices
//!   a reboot in flight because the report stops: a rebooted Crazyflie has lost its log blocks
//!   and its Safelink bits, so after [`FIRMWARE_SILENCE`] without a report it treats the link as
//!   lost, restarts it and runs the startup again, which compares the clocks.
//!
//! Without any report (a firmware whose TOC lacks the variables), the motors are presumed off
//! once mocap has been stale for [`FIRMWARE_POSITION_CUTOFF`]: by then the fallback has ended,
//! on the floor or with a cut.
//!
//! The watchdog's timing is stated here once, as constants: the app exposes no parameter for
//! it, and these are the C core's defaults (`rfw_config_default`, `docs/firmware.md`, "Port 12
//! and the position watchdog"); a test with the `sim` feature checks them against the core
//! itself.

use super::*;

/// The thesis core's position watchdog: fallback after this long without a position...
pub const FIRMWARE_POSITION_TIMEOUT: Duration = Duration::from_millis(300);
/// ...the earliest its fallback can cut the motors in the air: its descent budget from a
/// height of 0 (2 s) after the fallback began...
pub const FIRMWARE_EARLIEST_CUT: Duration = Duration::from_millis(300 + 2000);
/// ...and the longest it flies without positions (`position_cutoff_ms`): by then it has
/// touched down or cut its motors, and stays off until a setpoint re-arms it.
pub const FIRMWARE_POSITION_CUTOFF: Duration = Duration::from_secs(10);

/// No firmware report (the startup's health block, every 100 ms) for this long while the link
/// reads up: the session stops trusting the link (module docs). Four periods: a report or
/// two lost to a full TX queue do not trip it, and a reboot in flight is off FLYING well
/// within half a second.
pub const FIRMWARE_SILENCE: Duration = Duration::from_millis(400);
/// The same over `udp://` (cfsim): a simulation under load runs slower than real time, and
/// the report's period with it, so ten periods there.
pub const FIRMWARE_SILENCE_UDP: Duration = Duration::from_millis(1000);

/// A report of motors running confirms that a takeoff armed the core (its setpoints then stop
/// carrying the arm flag, `TakeoffProgress::armed`) only if it arrives at least this long after
/// the takeoff began: a report sampled before the takeoff's first setpoint reached the core
/// (one still in flight from the flight before) says nothing about this takeoff. It covers the
/// uplink and downlink latency together (a few ms on a Crazyradio, tens over a loaded udp://
/// loopback); the report comes every 100 ms, so a takeoff arms for 0.2-0.3 s.
pub const TAKEOFF_ARM_CONFIRM: Duration = Duration::from_millis(200);

/// The log clock (`Log::Data::timestamp_ms`) counts milliseconds in 24 bits.
const LOG_CLOCK_WRAP_MS: u64 = 1 << 24;
/// How much less the firmware's clock may advance than radiod's between two reports (the later
/// sample's delays on the way) before it counts as restarted.
const LOG_CLOCK_TOLERANCE_MS: u64 = 1000;
/// How much more it may advance: the earlier sample was late by the difference (it waited in
/// the firmware's TX queue or the downlink while the link was congested; `radiod --sim 200`
/// showed samples 3.5 s late). Past this the clock went back and came round the 24-bit wrap.
const LOG_SAMPLE_MAX_LATE_MS: u64 = 30_000;

/// Whether the firmware restarted between two of its log samples, each `(arrival on radiod's
/// clock, the firmware's log timestamp)`. A restarted clock counts again from 0, so it
/// advanced less than the time that passed here, by at least its uptime at the earlier sample:
/// that is a restart when the shortfall is over [`LOG_CLOCK_TOLERANCE_MS`], or when the clock
/// went back (modulo the 24-bit wrap, an advance of more than [`LOG_SAMPLE_MAX_LATE_MS`]
/// beyond the time that passed). An advance of more than the time that passed, within that
/// bound, is an earlier sample that arrived late, not a restart. `None` when it cannot tell:
/// the samples are a wrap period (4.7 h) or more apart, or out of order.
pub fn firmware_restarted(earlier: (Duration, u32), later: (Duration, u32)) -> Option<bool> {
    let elapsed_ms = u64::try_from(later.0.checked_sub(earlier.0)?.as_millis()).ok()?;
    if elapsed_ms.saturating_add(LOG_SAMPLE_MAX_LATE_MS) >= LOG_CLOCK_WRAP_MS {
        return None;
    }
    let advanced_ms =
        u64::from(later.1).wrapping_sub(u64::from(earlier.1)) & (LOG_CLOCK_WRAP_MS - 1);
    Some(if advanced_ms >= elapsed_ms {
        advanced_ms - elapsed_ms > LOG_SAMPLE_MAX_LATE_MS
    } else {
        elapsed_ms - advanced_ms > LOG_CLOCK_TOLERANCE_MS
    })
}

/// `rfw.mode` values (the thesis core's `rfw_mode`).
pub const MODE_IDLE: u8 = 0;
pub const MODE_FLY: u8 = 1;
pub const MODE_FALLBACK: u8 = 2;
pub const MODE_CUT: u8 = 3;

/// `supervisor.info` bits (the stock firmware's `supervisor.c`; bit n − 1 is info n).
pub const SUPERVISOR_IS_FLYING: u16 = 1 << 4;
pub const SUPERVISOR_IS_TUMBLED: u16 = 1 << 5;
pub const SUPERVISOR_IS_LOCKED: u16 = 1 << 6;
pub const SUPERVISOR_IS_CRASHED: u16 = 1 << 7;

/// One report of the firmware's own state.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FirmwareState {
    /// The thesis core: `rfw.mode` and, when the block carries them, its watchdog counters.
    Thesis {
        mode: u8,
        fallbacks: Option<u32>,
        cuts: Option<u32>,
        /// `rfw.baseThrust`: the base thrust of the setpoint it is flying.
        base_thrust: Option<u16>,
    },
    /// The stock supervisor's `supervisor.info` bitfield.
    Stock { info: u16 },
}

impl FirmwareState {
    /// The motors are off and stay off until re-armed or recovered.
    pub fn motors_cut(self) -> bool {
        match self {
            FirmwareState::Thesis { mode, .. } => mode == MODE_CUT,
            FirmwareState::Stock { info } => {
                info & (SUPERVISOR_IS_LOCKED | SUPERVISOR_IS_CRASHED | SUPERVISOR_IS_TUMBLED) != 0
            }
        }
    }

    /// The thesis core's fallback: no positions, level attitude, thrust ramping down.
    pub fn in_fallback(self) -> bool {
        matches!(self, FirmwareState::Thesis { mode, .. } if mode == MODE_FALLBACK)
    }

    /// The motors are running: flying, falling back, or (stock) the supervisor says flying.
    pub fn airborne(self) -> bool {
        match self {
            FirmwareState::Thesis { mode, .. } => mode == MODE_FLY || mode == MODE_FALLBACK,
            FirmwareState::Stock { info } => info & SUPERVISOR_IS_FLYING != 0 && !self.motors_cut(),
        }
    }

    fn counters(self) -> (Option<u32>, Option<u32>) {
        match self {
            FirmwareState::Thesis {
                fallbacks, cuts, ..
            } => (fallbacks, cuts),
            FirmwareState::Stock { .. } => (None, None),
        }
    }
}

/// Why the reported state is not what radiod last asked for (the status's reason).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum FirmwareFault {
    /// The firmware's position watchdog fell back in flight (no positions for 300 ms).
    WatchdogFallback,
    /// The firmware's position watchdog cut the motors: its descent without positions was
    /// still in the air when its budget ran out.
    WatchdogCut,
    /// The stock supervisor locked the motors (crash, tumble, or no setpoints).
    SupervisorLocked,
    /// The vehicle was already airborne when radiod connected to it.
    AirborneAtConnect,
    /// Mocap stayed stale past the hold time (`safety.stale_hold_ms`): landing blind.
    StaleHoldExpired,
    /// The firmware restarted (its log clock went back): the motors stopped, and it is
    /// configured and armed as after a boot.
    Rebooted,
}

impl FirmwareFault {
    /// The sentence the API's health issues carry.
    pub fn describe(self) -> &'static str {
        match self {
            FirmwareFault::WatchdogFallback => {
                "the firmware's position watchdog fell back (no positions for 300 ms): landing"
            }
            FirmwareFault::WatchdogCut => {
                "the firmware's position watchdog cut the motors; take off again to fly"
            }
            FirmwareFault::SupervisorLocked => {
                "the firmware's supervisor locked the motors (crash, tumble or no setpoints)"
            }
            FirmwareFault::AirborneAtConnect => "already airborne when radiod connected",
            FirmwareFault::StaleHoldExpired => {
                "mocap stale past the hold time: landing without positions"
            }
            FirmwareFault::Rebooted => {
                "vehicle rebooted: its motors stopped; take off again to fly"
            }
        }
    }
}

/// `safety.on_airborne`: what radiod does with a vehicle that is already in the air when it
/// connects (after a restart of radiod, or a link back after a long loss).
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Hash, Default, serde::Serialize, serde::Deserialize,
)]
#[serde(rename_all = "snake_case")]
pub enum OnAirborne {
    /// Land it where it is.
    #[default]
    Land,
    /// Hold it where it is, under control (FLYING); a client may then fly it.
    TakeOver,
}

impl SessionCore {
    /// The firmware's latest report of itself.
    pub fn firmware(&self) -> Option<FirmwareState> {
        self.firmware
    }

    /// Why the state is not what radiod last asked for, if it is not.
    pub fn fault(&self) -> Option<FirmwareFault> {
        self.fault
    }

    /// A report of the firmware's own state (module docs).
    pub(super) fn handle_firmware(&mut self, now: Duration, fw: FirmwareState) {
        let prev = self.firmware.replace(fw);
        let grew = |a: Option<u32>, b: Option<u32>| matches!((a, b), (Some(a), Some(b)) if b > a);
        let (new_fallback, new_cut) = match prev {
            Some(p) => {
                let (f0, c0) = p.counters();
                let (f1, c1) = fw.counters();
                (grew(f0, f1), grew(c0, c1))
            }
            None => (false, false),
        };
        self.confirm_takeoff_armed(now, fw);
        // Only a change into the cut counts: a takeoff after a cut re-arms the firmware, and
        // the reports sampled before its first setpoint arrived still say CUT.
        let entered_cut = fw.motors_cut() && !prev.is_some_and(FirmwareState::motors_cut);
        match self.state {
            SessionState::TakingOff | SessionState::Flying | SessionState::Landing
                if entered_cut || new_cut =>
            {
                self.firmware_cut(now, cut_fault(fw));
            }
            // The fallback ended on the floor before radiod saw it: down, as the firmware says.
            SessionState::TakingOff | SessionState::Flying
                if !fw.airborne() && prev.is_some_and(FirmwareState::in_fallback) =>
            {
                tracing::warn!(state = ?self.state, "the firmware's fallback touched down");
                self.fault = Some(FirmwareFault::WatchdogFallback);
                self.touched_down(now);
            }
            SessionState::TakingOff | SessionState::Flying if fw.in_fallback() || new_fallback => {
                tracing::warn!(state = ?self.state, "the firmware's watchdog fell back: landing");
                self.fault = Some(FirmwareFault::WatchdogFallback);
                self.start_landing(now);
            }
            // The motors have stopped: whatever the landing ramp says, it is down.
            SessionState::Landing if !fw.airborne() && self.landing_started_reported(fw) => {
                self.touched_down(now);
            }
            _ => {}
        }
    }

    /// The firmware says its motors run, late enough in a takeoff to be this takeoff's doing
    /// ([`TAKEOFF_ARM_CONFIRM`]): the takeoff has armed it, and its setpoints stop carrying the
    /// arm flag. Until then a core that rebooted would re-arm on them; after it, one that
    /// reboots stays off until radiod notices (the report's silence) and a client takes off
    /// again. The current setpoint goes out again without the flag at once, as the scheduler
    /// repeats the last one as its keepalive.
    fn confirm_takeoff_armed(&mut self, now: Duration, fw: FirmwareState) {
        if self.state != SessionState::TakingOff || self.hlc() || !fw.airborne() {
            return;
        }
        let Some(mut t) = self.takeoff else { return };
        if t.armed || now.saturating_sub(t.began) < TAKEOFF_ARM_CONFIRM {
            return;
        }
        t.armed = true;
        self.takeoff = Some(t);
        self.emit_setpoint(false);
    }

    /// A stock vehicle reports "not flying" until its motors have run a while, so a landing
    /// begun right after the takeoff command must not end on a report from before it.
    fn landing_started_reported(&self, fw: FirmwareState) -> bool {
        match fw {
            FirmwareState::Thesis { mode, .. } => mode == MODE_IDLE,
            FirmwareState::Stock { .. } => self.airborne_seen,
        }
    }

    /// The firmware stopped the motors in the air: the flight is over, and nothing that could
    /// re-arm them goes out until the next takeoff.
    pub(super) fn firmware_cut(&mut self, now: Duration, fault: FirmwareFault) {
        tracing::warn!(state = ?self.state, ?fault, "{}", fault.describe());
        self.fault = Some(fault);
        self.takeoff = None;
        self.motion = Motion::Idle;
        self.hlc_until = None;
        self.at_floor_since = None;
        if self.hlc() {
            self.end_generic();
            self.push(Command::ClearSetpoint);
            self.cleared = true;
        } else if let Some(mut sp) = self.setpoint {
            // A zero base thrust arms nothing that can fly; it repeats for `LANDED_HOLD` so
            // the firmware sees it, then the stream stops.
            sp.base_thrust = 0;
            self.setpoint = Some(sp);
            self.emit_setpoint(false);
        } else {
            self.push(Command::ClearSetpoint);
            self.cleared = true;
        }
        self.landed_at = Some(now);
        self.set_state(SessionState::Landed);
    }

    /// The firmware restarted since its last report ([`Event::Rebooted`]). Normally seen by
    /// the startup after the link was given up (module docs), so the flight, if any, is
    /// already over here (`Initialized` then ends it as Landed, or airborne if the firmware
    /// says so); seen in the air, it ends the flight like a cut.
    pub(super) fn handle_reboot(&mut self, now: Duration) {
        tracing::warn!(state = ?self.state, "{}", FirmwareFault::Rebooted.describe());
        if self.state.is_airborne() {
            self.firmware_cut(now, FirmwareFault::Rebooted);
        }
        self.fault = Some(FirmwareFault::Rebooted);
    }

    /// Reconnected after the link was lost in flight, and the vehicle is not airborne any
    /// more: its firmware cut the motors (the fault says so), or it is down some other way
    /// (rebooted, say). The flight is over: Landed, never Ready, and nothing is sent that
    /// could spin a motor until a client takes off again.
    pub(super) fn down_after_lost_flight(&mut self, now: Duration) {
        match self.firmware {
            Some(fw) if fw.motors_cut() => self.fault = Some(cut_fault(fw)),
            // Idle, not cut, and its fallback has run: with no setpoints over the lost link,
            // that descent is what brought it down (a reboot would have zeroed the counter).
            Some(FirmwareState::Thesis {
                fallbacks: Some(n), ..
            }) if n > 0 => self.fault = Some(FirmwareFault::WatchdogFallback),
            _ => {}
        }
        tracing::warn!(fault = ?self.fault, "reconnected after a lost flight: down");
        self.landed_at = Some(now);
        self.set_state(SessionState::Landed);
    }

    /// The landing is over: motors to zero and the thrust controller off for the next
    /// takeoff's table.
    pub(super) fn touched_down(&mut self, now: Duration) {
        self.hlc_until = None;
        if !self.hlc() {
            if let Some(mut sp) = self.setpoint {
                sp.base_thrust = 0;
                self.setpoint = Some(sp);
                self.emit_setpoint(false);
            }
            self.push(Command::ThrustControl { enable: false });
        }
        self.landed_at = Some(now);
        self.at_floor_since = None;
        self.touch_ref = None;
        self.press = None;
        self.set_state(SessionState::Landed);
    }

    /// Called on every step: what the firmware must have done even if it did not say so.
    pub(super) fn check_presumed_cut(&mut self, now: Duration) {
        if self.hlc() || self.firmware.is_some() || !self.state.is_airborne() {
            return;
        }
        let age = self.mocap_age(now).unwrap_or(Duration::MAX);
        if age >= FIRMWARE_POSITION_CUTOFF {
            tracing::warn!(
                "no firmware report, and no positions for the firmware's longest blind flight"
            );
            self.firmware_cut(now, FirmwareFault::WatchdogCut);
        }
    }

    /// The startup found the vehicle in the air (`firmware().airborne()`): take it over or
    /// land it, as `on_airborne` says; it is never `Ready`.
    pub(super) fn handle_airborne_at_connect(&mut self, now: Duration) {
        tracing::warn!(on_airborne = ?self.config.on_airborne, "airborne at connect");
        self.fault = Some(FirmwareFault::AirborneAtConnect);
        self.stale_handled = false;
        self.airborne_seen = true;
        // The base thrust it is flying with, so taking over changes nothing in z.
        let hover_thrust = self.flying_base_thrust();
        let Some(p) = self.fresh_pose(now) else {
            if self.hlc() {
                // Stock firmware has no fallback of its own, but its high-level commander
                // lands on the vehicle's own estimate, which needs no pose from here: land,
                // whatever `on_airborne` says (there is nothing to take it over at).
                self.setpoint = None;
                self.start_landing(now);
                return;
            }
            // Nothing to hold it at: the firmware's own fallback brings it down; report the
            // landing and end it when the firmware says its motors stopped.
            self.setpoint = None;
            self.push(Command::ClearSetpoint);
            self.cleared = true;
            self.at_floor_since = None;
            self.floor_z = None;
            self.ramp_at = now;
            self.set_state(SessionState::Landing);
            return;
        };
        let here = [p.x, p.y, p.z.min(0.0)];
        self.setpoint = Some(PositionSetpoint {
            pos_m: here,
            yaw_rad: p.yaw,
            base_thrust: hover_thrust,
        });
        self.set_state(SessionState::Flying);
        if !self.hlc() {
            // Closed loop in z: the thrust controller's state after a restart is unknown.
            self.push(Command::ThrustControl { enable: true });
        }
        match self.config.on_airborne {
            OnAirborne::Land => self.start_landing(now),
            OnAirborne::TakeOver => {
                if self.hlc() {
                    self.emit_hlc_go_to(here, here, p.yaw);
                } else {
                    self.emit_setpoint(false);
                }
            }
        }
    }
}

/// How a firmware that has cut its motors names it.
pub(super) fn cut_fault(fw: FirmwareState) -> FirmwareFault {
    match fw {
        FirmwareState::Thesis { .. } => FirmwareFault::WatchdogCut,
        FirmwareState::Stock { .. } => FirmwareFault::SupervisorLocked,
    }
}

#[cfg(test)]
mod tests;
