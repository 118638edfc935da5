//! [`SessionCore`]: one Crazyflie's flight state machine, sans-IO.
//!
//! Inputs are [`SessionCore::handle_event`] (link up/down, startup finished, a pose, a request
//! reply, a tick) and the operator calls ([`SessionCore::takeoff`], [`SessionCore::land`],
//! [`SessionCore::go_to`], …), each with `now` passed in; outputs are [`Command`]s taken with
//! [`SessionCore::poll_command`]. Nothing here reads a clock or touches a radio, so every
//! transition is unit-tested without tokio.
//!
//! # Frames
//! Everything is in the firmware's NED frame (x forward, y right, z **down**; thesis-errata):
//! "up" is negative z, the floor is z = 0, and the takeoff condition `height_m = 0.3` means
//! `z < −0.3`. The geofence is configured in the world frame (z up) and checked through
//! [`Geofence::contains_ned`].
//!
//! The local frame (thesis 4.1.4.3) is an offset `origin` subtracted from both the pose and
//! the setpoint before they go on the air. Switching it on or off re-sends both at once, so
//! the error the firmware's controllers see (setpoint − position) does not change and the
//! vehicle does not move. Setpoints the operator gives while it is on are local coordinates.
//!
//! # Commanders
//! With the thesis firmware ([`FlightCommander::Thesis`]) the core streams port-12 setpoints and
//! runs the takeoff table itself (thrust controller off, port 10 ch 2, until the final step;
//! then the closed-loop climb, until the vehicle is at the hover height).
//! With stock firmware ([`FlightCommander::HighLevel`]) it sends high-level-commander packets
//! (port 8: takeoff2, land2, go_to2) and times the manoeuvres; the stock frame is z up, so
//! positions are converted `(x, −y, −z)` and yaw negated on the way out. The local frame needs
//! streamed setpoints, so it is refused there.
//!
//! # Motion
//! Go-tos, setpoint streams and what a lease's end asks for are the core's own state
//! ([`Motion`], in `motion.rs`), advanced on every tick and pose: the gRPC layer only sends
//! one operation per request, and the speed limit is [`SessionCoreConfig::max_speed_mps`].
//!
//! # Invariants
//! - Every setpoint that leaves the core is finite and inside the geofence (the operator's are
//!   checked and refused with [`SessionError::InvalidArgument`]; derived ones, such as the
//!   landing ramp, only move towards the floor below an already-checked point, and a go-to's
//!   points lie on the line between two checked ones). A streamed velocity (stock firmware)
//!   becomes zero velocity before the look-ahead would leave the box.
//! - `Emergency` is terminal: nothing but another emergency stop is accepted after it.
//! - The command queue is bounded ([`MAX_PENDING_COMMANDS`]): setpoints and positions are
//!   latest-wins, so when it is full the oldest superseded setpoint/position is dropped first.

use std::collections::VecDeque;
use std::time::Duration;

use crtp::hlc::{GroupMask, HighLevel};
use crtp::message::Service;
use crtp::thesis::ThesisCommander;

use crate::scheduler::Position;

mod domain;
mod guard;
mod health;
mod motion;
mod pilot;
pub use self::domain::{
    Geofence, OnStale, TakeoffRoutine, TakeoffStep, Until, DEFAULT_MOCAP_STALE, DEFAULT_STALE_HOLD,
};
pub use self::guard::{
    clamp_into_ned, outside_by_m, GuardConfig, GuardReason, OnBreach,
    BATTERY_CRITICAL_BELOW_LAND_V, BATTERY_LANDING_SPEED_FACTOR, BATTERY_SUSTAIN,
    DEFAULT_BATTERY_LAND_V, DEFAULT_BATTERY_WARN_V, DEFAULT_FENCE_MARGIN_M,
};
pub use self::health::{
    firmware_restarted, FirmwareFault, FirmwareState, OnAirborne, FIRMWARE_EARLIEST_CUT,
    FIRMWARE_POSITION_CUTOFF, FIRMWARE_POSITION_TIMEOUT, FIRMWARE_SILENCE, FIRMWARE_SILENCE_UDP,
    MODE_CUT, MODE_FALLBACK, MODE_FLY, MODE_IDLE, SUPERVISOR_IS_CRASHED, SUPERVISOR_IS_FLYING,
    SUPERVISOR_IS_LOCKED, SUPERVISOR_IS_TUMBLED, TAKEOFF_ARM_CONFIRM,
};
pub use self::motion::{
    wrap_angle, GoTo, LeaseEnd, Motion, MotionKind, StreamSetpoint, Trajectory,
    GOTO_DEFAULT_SPEED_MPS, GOTO_DURATION_MAX, GOTO_DURATION_MIN, SETPOINT_TIMEOUT,
    VELOCITY_LOOKAHEAD,
};
pub use self::pilot::{PilotIntent, TakeOver};

/// Commands waiting for [`SessionCore::poll_command`]. The driver drains the queue after every
/// input, so this is only reached by a driver bug; then superseded setpoints/positions go
/// first, and a request or an estop is never dropped.
pub const MAX_PENDING_COMMANDS: usize = 32;

/// How long a zero-thrust setpoint keeps streaming after touchdown before the slot is cleared
/// (so the vehicle sees a few of them even if some are lost).
const LANDED_HOLD: Duration = Duration::from_millis(500);
/// Without mocap, landing gives up waiting for the pose to confirm touchdown after the ramp
/// has sat at the floor this long. With mocap, a vehicle that has sat still this long with
/// the ramp at the floor, above the press band, is pressed to tell a raised floor from a
/// hover ([`SessionCore::advance_landing`]); and one that has sat still this long under the
/// full press is down.
const LANDING_FLOOR_TIMEOUT: Duration = Duration::from_secs(2);
/// A landing vehicle moving less than this in z counts as sitting still.
const LANDING_STILL_M: f32 = 0.02;
/// The landing ramp moves on only with a pose this young (a few mocap frames): without
/// positions the firmware holds its last one, and a ramp moving on would be a growing error
/// it flies blind (`docs/daemon.md`, "Landing").
pub const RAMP_POSE_MAX_AGE: Duration = Duration::from_millis(60);
/// The landing ramp waits while the vehicle sinks faster than the landing speed by this
/// much (m/s). Such a vehicle is not following the ramp, it cannot hold itself up (a battery
/// sag with the motors at full command); a setpoint moving on down beside it only tells its
/// z loop to push less (chaos seed 13: a ramp leading by 1–2 cm let a sagged vehicle reach
/// 0.65 m/s; with its setpoint held it settled at 0.3 m/s). A normal descent follows the
/// ramp within a few cm/s.
pub const RAMP_SINK_MARGIN_MPS: f32 = 0.1;
/// The sink speed is measured over at least this long (mocap noise over one 10 ms frame is
/// about 0.1 m/s).
const SINK_WINDOW: Duration = Duration::from_millis(50);
/// The final approach (`docs/daemon.md`, "Landing"): once the ramp is at the floor and the
/// pose below `landed_height_m`, the base thrust is taken down by this fraction of itself
/// per second ("pressing" the vehicle onto the floor, as the setpoint may not go below it),
/// while the vehicle sinks no faster than [`PRESS_SINK_MPS`]; it is held while it sinks
/// faster, and eased off at the same rate while it sinks faster than the landing speed...
pub const PRESS_RATE_PER_S: f32 = 0.5;
/// The press deepens only while the vehicle sinks no faster than this (m/s). A vehicle in
/// the air comes down under the press; deepening it further would only speed that up (from
/// 11 cm under the full press it would meet the floor at about 0.5 m/s, the z loop's
/// braking being 15 000 units per m/s against 8 800 of press).
pub const PRESS_SINK_MPS: f32 = 0.1;
/// ...to this fraction below it. In the air the z loop would need 1 m of error (10 000
/// units per metre) to make up for it, so a vehicle that stays within the band and still
/// under the full press is on the floor.
pub const PRESS_DEPTH: f32 = 0.2;
/// Still: the pose stays within this much in z...
pub const TOUCHDOWN_STILL_M: f32 = 0.005;
/// ...for this long under the full press: then it has touched down and the motors stop.
/// Stopped earlier, at the band's top (5 cm) with the descent's 0.3 m/s, a vehicle fell onto
/// the floor at 0.64 m/s (chaos seeds 2 and 5); hovering still 2 cm up (the z loop settling
/// on a setpoint at the floor), at 0.54 m/s.
pub const TOUCHDOWN_DWELL: Duration = Duration::from_millis(250);

/// The final approach's press onto the floor.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Press {
    /// When `depth` was last updated.
    at: Duration,
    /// The fraction of `base` taken off, 0 to [`PRESS_DEPTH`].
    depth: f32,
    /// The base thrust before the press.
    base: u16,
    /// Since when the press has been at [`PRESS_DEPTH`].
    full_at: Option<Duration>,
}
/// The takeoff has arrived (TakingOff → Flying) once the pose is this close to the hover
/// height in z, in the table's final, closed-loop step.
pub const TAKEOFF_ARRIVAL_M: f32 = 0.05;
/// The final step's climb gives up waiting for arrival after this long and reports Flying
/// anyway (with a warning): the vehicle is under closed-loop control by then.
pub const TAKEOFF_CLIMB_TIMEOUT: Duration = Duration::from_secs(5);

/// A session's state.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum SessionState {
    /// Waiting for the radio link.
    #[default]
    Connecting,
    /// Link up; the startup sequence (version, TOCs, gains, log blocks) is running.
    Initializing,
    /// On the ground, configured, ready for takeoff.
    Ready,
    /// Running the takeoff table (thrust controller off until the final step), then climbing
    /// under position control until within [`TAKEOFF_ARRIVAL_M`] of the hover height.
    TakingOff,
    /// Airborne under position control, at the hover height or wherever it was sent since.
    Flying,
    /// Descending to the floor.
    Landing,
    /// Down, motors at base thrust 0; may take off again.
    Landed,
    /// The link was lost (or never came up in time); reconnecting.
    Lost,
    /// Emergency-stopped. Terminal.
    Emergency,
}

impl SessionState {
    /// In the air, or possibly (takeoff, landing).
    pub fn is_airborne(self) -> bool {
        matches!(
            self,
            SessionState::TakingOff | SessionState::Flying | SessionState::Landing
        )
    }
}

/// Typed errors the gRPC layer maps onto status codes.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum SessionError {
    #[error("no such Crazyflie: {0}")]
    NotFound(String),
    #[error("invalid argument: {0}")]
    InvalidArgument(String),
    #[error("failed precondition: {0}")]
    FailedPrecondition(String),
    #[error("unavailable: {0}")]
    Unavailable(String),
}

/// A position setpoint (global NED, metres and radians) with its base thrust.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PositionSetpoint {
    pub pos_m: [f32; 3],
    pub yaw_rad: f32,
    pub base_thrust: u16,
}

/// What the core wants done.
#[derive(Debug, Clone, PartialEq)]
pub enum Command {
    /// Put this (already frame-translated) position in the scheduler's position slot.
    SetPosition(Position),
    /// Put these bytes (a port-12 ch-1 setpoint) in the scheduler's setpoint slot.
    SetSetpoint(crtp::safelink::Frame),
    /// Stop streaming setpoints.
    ClearSetpoint,
    /// Port 10 ch 2 request: thrust controller on or off. Report the outcome with
    /// [`Event::ThrustControlDone`].
    ThrustControl { enable: bool },
    /// Emergency stop this Crazyflie, at top priority.
    EmergencyStop,
    /// Send once (reliably, no reply awaited): high-level commander packets.
    SendOnly(crtp::safelink::Frame),
}

/// Which commander flies the vehicle (module docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum FlightCommander {
    /// Port 12 setpoints and the takeoff table (thesis firmware).
    #[default]
    Thesis,
    /// The stock high-level commander (port 8).
    HighLevel,
}

/// Inputs besides the operator's calls.
#[derive(Debug, Clone, PartialEq)]
pub enum Event {
    /// The radio link is up (handshake done).
    Connected,
    /// The startup sequence finished.
    Initialized,
    /// The startup sequence failed; back to waiting for the link.
    InitFailed,
    /// The radio link is gone.
    LinkLost,
    /// A mocap pose, global NED, stamped on the scheduler's clock.
    Pose(Position),
    /// A battery reading (`pm.vbat`), volts.
    Battery { volts: f32 },
    /// A thrust-control request finished.
    ThrustControlDone { enable: bool, ok: bool },
    /// The firmware's report of its own state (`health.rs`). Before [`Event::Initialized`],
    /// the startup's first report: it decides whether the vehicle is airborne at connect.
    Firmware(FirmwareState),
    /// The firmware restarted since its last report (`health.rs`): before
    /// [`Event::Initialized`], from the startup that followed.
    Rebooted,
    /// Time passed: advance takeoff and landing, check mocap age.
    Tick,
}

/// Flight parameters of one session.
#[derive(Debug, Clone, PartialEq)]
pub struct SessionCoreConfig {
    pub takeoff: TakeoffRoutine,
    pub geofence: Geofence,
    /// Height above the floor (world, positive up) the takeoff setpoint asks for.
    pub hover_height_m: f32,
    /// How fast the landing setpoint descends.
    pub landing_speed_mps: f32,
    /// A pose below this height (world, up) counts as touched down.
    pub landed_height_m: f32,
    /// A pose older than this, in flight, triggers `on_stale`.
    pub mocap_stale: Duration,
    pub on_stale: OnStale,
    /// `OnStale::Hold` holds for at most this long after `mocap_stale`, then lands.
    pub stale_hold: Duration,
    /// What to do with a vehicle found airborne at connect.
    pub on_airborne: OnAirborne,
    pub commander: FlightCommander,
    /// High-level commander: go-to speed, which sets each manoeuvre's duration.
    pub hlc_speed_mps: f32,
    /// The highest mean speed a go-to may ask for (`[geofence] max_speed_mps`).
    pub max_speed_mps: f32,
    /// Battery thresholds (`[safety] battery_warn_v`, `battery_land_v`).
    pub guard: GuardConfig,
}

impl Default for SessionCoreConfig {
    fn default() -> Self {
        SessionCoreConfig {
            takeoff: TakeoffRoutine::default(),
            geofence: Geofence::default(),
            hover_height_m: 0.5,
            landing_speed_mps: 0.3,
            landed_height_m: 0.05,
            mocap_stale: DEFAULT_MOCAP_STALE,
            on_stale: OnStale::Land,
            stale_hold: DEFAULT_STALE_HOLD,
            on_airborne: OnAirborne::Land,
            commander: FlightCommander::Thesis,
            hlc_speed_mps: 0.5,
            max_speed_mps: 1.5,
            guard: GuardConfig::default(),
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
struct TakeoffProgress {
    step: usize,
    step_started: Duration,
    /// In the final step: the thrust controller has z and the vehicle climbs to the hover
    /// height under closed-loop control.
    closed: bool,
    /// When the takeoff began.
    began: Duration,
    /// The firmware has reported its motors running in this takeoff ([`TAKEOFF_ARM_CONFIRM`]):
    /// from then on the takeoff's setpoints go without the arm flag, so a core that reboots
    /// later in the takeoff stays off although radiod streams on until it notices.
    armed: bool,
}

/// What the core knows, for the session's status `watch`.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct CoreStatus {
    pub state: SessionState,
    /// Latest pose, global NED.
    pub pose: Option<Position>,
    /// Current setpoint, global NED.
    pub setpoint: Option<PositionSetpoint>,
    /// The local frame's origin (global NED) while it is on.
    pub local_origin: Option<[f32; 3]>,
    /// The takeoff table step being run.
    pub takeoff_step: Option<usize>,
    /// Mocap went stale in flight and `on_stale` was applied.
    pub mocap_stale: bool,
    /// The motion running (a go-to, a setpoint stream, or none).
    pub motion: MotionKind,
    /// Finite poses accepted since the session started (a counter, so a reader that samples
    /// the status can tell the pose rate however many updates it missed).
    pub poses_accepted: u64,
    /// Why the state is not what radiod last asked for (a firmware watchdog, an airborne
    /// vehicle at connect, an expired hold); cleared by the next takeoff.
    pub fault: Option<FirmwareFault>,
    /// The firmware's latest report of its own state.
    pub firmware: Option<FirmwareState>,
    /// Why the core acted on its own (battery, geofence), kept until the next takeoff.
    pub reason: Option<GuardReason>,
    /// Someone else flies it through the stock commanders (`pilot.rs`): radiod sends no
    /// setpoint of its own, and takes the flight over if it must act.
    pub piloted: bool,
    /// radiod took a piloted flight over and brings it down (or back inside, or holds it
    /// while positions are stale): why. Cleared once it is down or held (`pilot.rs`).
    pub taken_over: Option<TakeOver>,
}

/// The sans-IO state machine (module docs).
#[derive(Debug, Clone)]
pub struct SessionCore {
    config: SessionCoreConfig,
    state: SessionState,
    pose: Option<Position>,
    setpoint: Option<PositionSetpoint>,
    origin: Option<[f32; 3]>,
    takeoff: Option<TakeoffProgress>,
    /// When the landing ramp reached the floor.
    at_floor_since: Option<Duration>,
    /// The z the landing vehicle was at when `at_floor_since` last restarted.
    floor_z: Option<f32>,
    landed_at: Option<Duration>,
    /// Last time the landing ramp moved.
    ramp_at: Duration,
    /// The ramp stood still without fresh positions (it moves only with them); the first
    /// fresh pose after that moves it down to the vehicle if the vehicle is below it.
    ramp_blind: bool,
    /// Near the floor in a landing: the z the pose has stayed within
    /// [`TOUCHDOWN_STILL_M`] of, and since when.
    touch_ref: Option<(f32, Duration)>,
    /// A landing's reference pose for the sink speed: (z, mocap time), at least
    /// [`SINK_WINDOW`] before the latest.
    sink_ref: Option<(f32, Duration)>,
    /// The latest sink speed measured over it (m/s, down positive).
    sink_mps: Option<f32>,
    press: Option<Press>,
    /// The vehicle sat still above the press band for [`LANDING_FLOOR_TIMEOUT`] with the
    /// ramp at the floor: pressed wherever it is, until it is down.
    press_aloft: bool,
    cleared: bool,
    /// High-level commander: when the running takeoff or landing is done.
    hlc_until: Option<Duration>,
    stale_handled: bool,
    poses_accepted: u64,
    motion: Motion,
    /// High-level commander: the generic setpoint (port 7) being streamed, if any, and the
    /// world velocity (NED) it asks for, for the geofence look-ahead.
    generic: Option<[f32; 3]>,
    /// The firmware's CRTP protocol version, once the startup has read it: it picks the
    /// generic setpoint types (legacy ones before 9).
    protocol_version: Option<i32>,
    /// The firmware's latest report of itself, and what it made of the flight (`health.rs`).
    firmware: Option<FirmwareState>,
    fault: Option<FirmwareFault>,
    /// The stock supervisor said "flying" since the takeoff (so "not flying" means down).
    airborne_seen: bool,
    /// The link was lost while the vehicle was airborne (a dongle unplugged in flight, say):
    /// after the reconnect it is found airborne or it is down, never Ready.
    lost_airborne: bool,
    commands: VecDeque<Command>,
    guard: guard::Guard,
    /// A flight flown through the stock commanders by a gateway client (`pilot.rs`).
    pilot: Option<pilot::StockPilot>,
    /// radiod took the pilot's flight over, and why (`pilot.rs`); see
    /// [`SessionCore::taken_over`].
    taken_over: Option<TakeOver>,
}

fn finite3(p: [f32; 3]) -> bool {
    p.iter().all(|v| v.is_finite())
}

/// INVALID_ARGUMENT naming the bound an NED point breaks (in the world frame, where the box is
/// configured), if it does.
pub fn check_fence(fence: &Geofence, p_ned: [f32; 3], what: &str) -> Result<(), SessionError> {
    if !finite3(p_ned) {
        return Err(SessionError::InvalidArgument(format!(
            "{what}: the position must be finite"
        )));
    }
    let world = [
        f64::from(p_ned[0]),
        -f64::from(p_ned[1]),
        -f64::from(p_ned[2]),
    ];
    for (i, axis) in ["x", "y", "z"].iter().enumerate() {
        let (Some(v), Some(lo), Some(hi)) = (world.get(i), fence.min_m.get(i), fence.max_m.get(i))
        else {
            continue;
        };
        if v < lo {
            return Err(SessionError::InvalidArgument(format!(
                "{what}: {axis} = {v:.3} m is below the geofence's min {axis} = {lo} m"
            )));
        }
        if v > hi {
            return Err(SessionError::InvalidArgument(format!(
                "{what}: {axis} = {v:.3} m is above the geofence's max {axis} = {hi} m"
            )));
        }
    }
    Ok(())
}

impl SessionCore {
    pub fn new(config: SessionCoreConfig) -> SessionCore {
        SessionCore {
            config,
            state: SessionState::Connecting,
            pose: None,
            setpoint: None,
            origin: None,
            takeoff: None,
            at_floor_since: None,
            floor_z: None,
            landed_at: None,
            ramp_at: Duration::ZERO,
            ramp_blind: false,
            touch_ref: None,
            sink_ref: None,
            sink_mps: None,
            press: None,
            press_aloft: false,
            cleared: true,
            hlc_until: None,
            stale_handled: false,
            poses_accepted: 0,
            motion: Motion::Idle,
            generic: None,
            protocol_version: None,
            firmware: None,
            fault: None,
            airborne_seen: false,
            lost_airborne: false,
            commands: VecDeque::new(),
            guard: guard::Guard::default(),
            pilot: None,
            taken_over: None,
        }
    }

    pub fn state(&self) -> SessionState {
        self.state
    }

    pub fn config(&self) -> &SessionCoreConfig {
        &self.config
    }

    pub fn status(&self) -> CoreStatus {
        CoreStatus {
            state: self.state,
            pose: self.pose,
            setpoint: self.setpoint,
            local_origin: self.origin,
            takeoff_step: self.takeoff.map(|t| t.step),
            mocap_stale: self.stale_handled,
            motion: self.motion.kind(),
            poses_accepted: self.poses_accepted,
            fault: self.fault,
            firmware: self.firmware,
            reason: self.guard_reason(),
            piloted: self.piloted(),
            taken_over: self.taken_over(),
        }
    }

    /// The age of the latest pose at `now`.
    pub fn mocap_age(&self, now: Duration) -> Option<Duration> {
        self.pose.map(|p| now.saturating_sub(p.t_mocap))
    }

    /// The next command, if any.
    pub fn poll_command(&mut self) -> Option<Command> {
        self.commands.pop_front()
    }

    fn push(&mut self, c: Command) {
        if self.commands.len() >= MAX_PENDING_COMMANDS {
            // Latest-wins kinds are safe to lose: a newer one is behind them or the slot
            // already holds one.
            if let Some(i) = self
                .commands
                .iter()
                .position(|c| matches!(c, Command::SetPosition(_) | Command::SetSetpoint(_)))
            {
                self.commands.remove(i);
            }
        }
        self.commands.push_back(c);
    }

    fn origin_or_zero(&self) -> [f32; 3] {
        self.origin.unwrap_or([0.0; 3])
    }

    /// Encode and queue the current setpoint, translated into the local frame if it is on.
    /// Only a takeoff's setpoints carry the arm flag, and only until the firmware reports its
    /// motors running (`TakeoffProgress::armed`): the firmware arms on nothing else, so one
    /// that rebooted, cut or touched down under its fallback stays off whatever else this
    /// core still streams.
    fn emit_setpoint(&mut self, reset: bool) {
        let Some(sp) = self.setpoint else { return };
        let o = self.origin_or_zero();
        let msg = ThesisCommander::Setpoint {
            x_m: sp.pos_m[0] - o[0],
            y_m: sp.pos_m[1] - o[1],
            z_m: sp.pos_m[2] - o[2],
            yaw_rad: sp.yaw_rad,
            base_thrust: sp.base_thrust,
            reset_controllers: reset,
            arm: self.state == SessionState::TakingOff && self.takeoff.is_some_and(|t| !t.armed),
            reserved_flags: 0,
        };
        match msg.to_raw() {
            Ok(raw) => {
                self.cleared = false;
                self.push(Command::SetSetpoint(
                    raw.to_bytes().iter().copied().collect(),
                ));
            }
            // Unreachable for finite values; refusing to send is the safe side anyway.
            Err(e) => tracing::warn!(?e, "setpoint did not encode"),
        }
    }

    fn hlc(&self) -> bool {
        self.config.commander == FlightCommander::HighLevel
    }

    fn emit_hlc(&mut self, m: HighLevel) {
        // Streamed setpoints outrank the high-level commander on board: end them first.
        self.end_generic();
        match m.to_raw() {
            Ok(raw) => self.push(Command::SendOnly(raw.to_bytes().iter().copied().collect())),
            Err(e) => tracing::warn!(?e, "high-level command did not encode"),
        }
    }

    /// Stream a generic setpoint (port 7, stock frame: z up) through the setpoint slot.
    /// `vel_ned` is the world velocity it asks for (for the geofence look-ahead).
    fn emit_generic(&mut self, g: crtp::generic::GenericSetpoint, vel_ned: [f32; 3]) {
        match g.to_raw() {
            Ok(raw) => {
                self.cleared = false;
                self.generic = Some(vel_ned);
                self.push(Command::SetSetpoint(
                    raw.to_bytes().iter().copied().collect(),
                ));
            }
            Err(e) => tracing::warn!(?e, "generic setpoint did not encode"),
        }
    }

    /// Stop streaming generic setpoints and hand the vehicle back to the high-level commander
    /// (the firmware's notify-setpoints-stop).
    fn end_generic(&mut self) {
        if self.generic.take().is_none() {
            return;
        }
        self.push(Command::ClearSetpoint);
        self.cleared = true;
        let stop = crtp::generic::GenericSetpoint::NotifySetpointsStop { remain_valid_ms: 0 };
        match stop.to_raw() {
            Ok(raw) => self.push(Command::SendOnly(raw.to_bytes().iter().copied().collect())),
            Err(e) => tracing::warn!(?e, "notify-setpoints-stop did not encode"),
        }
    }

    /// The firmware's CRTP protocol version (from the startup).
    pub fn set_protocol_version(&mut self, version: i32) {
        self.protocol_version = Some(version);
    }

    /// A high-level go-to (stock frame: z up) lasting long enough for `hlc_speed_mps`.
    fn emit_hlc_go_to(&mut self, from: [f32; 3], to: [f32; 3], yaw_ned: f32) {
        let d = from
            .iter()
            .zip(&to)
            .map(|(a, b)| (a - b) * (a - b))
            .sum::<f32>()
            .sqrt();
        let duration_s = (d / self.config.hlc_speed_mps.max(0.05)).max(0.5);
        self.emit_hlc_go_to_over(to, yaw_ned, duration_s);
    }

    /// A high-level go-to (stock frame: z up) lasting `duration_s`.
    fn emit_hlc_go_to_over(&mut self, to: [f32; 3], yaw_ned: f32, duration_s: f32) {
        self.emit_hlc(HighLevel::GoTo2 {
            group_mask: GroupMask(0),
            relative: false,
            linear: false,
            x_m: to[0],
            y_m: -to[1],
            z_m: -to[2],
            yaw_rad: -yaw_ned,
            duration_s,
        });
    }

    fn emit_position(&mut self) {
        let Some(p) = self.pose else { return };
        let o = self.origin_or_zero();
        let p = Position {
            x: p.x - o[0],
            y: p.y - o[1],
            z: p.z - o[2],
            ..p
        };
        // The scheduler sends positions in the firmware's own frame: z up for stock.
        let p = if self.hlc() {
            Position {
                y: -p.y,
                z: -p.z,
                yaw: -p.yaw,
                ..p
            }
        } else {
            p
        };
        self.push(Command::SetPosition(p));
    }

    fn set_state(&mut self, s: SessionState) {
        if s != self.state {
            tracing::debug!(from = ?self.state, to = ?s, "session state");
            self.state = s;
        }
    }

    /// Check an operator position (in the current frame) and return it in the global frame:
    /// the one geofence check of every commanded point.
    fn check_target(
        &self,
        pos_m: [f32; 3],
        yaw_rad: f32,
        what: &str,
    ) -> Result<[f32; 3], SessionError> {
        if !finite3(pos_m) || !yaw_rad.is_finite() {
            return Err(SessionError::InvalidArgument(
                "position and yaw must be finite".into(),
            ));
        }
        let o = self.origin_or_zero();
        let g = [pos_m[0] + o[0], pos_m[1] + o[1], pos_m[2] + o[2]];
        if !finite3(g) {
            return Err(SessionError::InvalidArgument(
                "position overflows the frame".into(),
            ));
        }
        check_fence(&self.config.geofence, g, what)?;
        Ok(g)
    }

    fn fresh_pose(&self, now: Duration) -> Option<Position> {
        self.pose
            .filter(|p| now.saturating_sub(p.t_mocap) <= self.config.mocap_stale)
    }

    /// Start the takeoff table from the current pose.
    pub fn takeoff(&mut self, now: Duration) -> Result<(), SessionError> {
        if self.piloted() {
            return Err(SessionError::FailedPrecondition(
                "a gateway client flies it through the stock commanders".into(),
            ));
        }
        match self.state {
            SessionState::Ready | SessionState::Landed => {}
            // No link: the gRPC layer says "try again later".
            SessionState::Lost => return Err(SessionError::Unavailable("link lost".into())),
            s => {
                return Err(SessionError::FailedPrecondition(format!(
                    "cannot take off while {s:?}"
                )))
            }
        }
        let Some(p) = self.fresh_pose(now) else {
            return Err(SessionError::FailedPrecondition(
                "no fresh mocap pose to take off from".into(),
            ));
        };
        self.check_battery_for_takeoff()?;
        let Some(first) = self.config.takeoff.steps.first().copied() else {
            return Err(SessionError::FailedPrecondition(
                "the takeoff routine has no steps".into(),
            ));
        };
        let target = [p.x, p.y, -self.config.hover_height_m];
        // Checked in the global frame: the takeoff target is not an operator input in the
        // local one.
        check_fence(
            &self.config.geofence,
            target,
            &format!("takeoff to height {} m", self.config.hover_height_m),
        )?;
        self.setpoint = Some(PositionSetpoint {
            pos_m: target,
            yaw_rad: p.yaw,
            base_thrust: first.base_thrust,
        });
        self.takeoff = Some(TakeoffProgress {
            step: 0,
            step_started: now,
            closed: false,
            began: now,
            armed: false,
        });
        self.stale_handled = false;
        self.landed_at = None;
        // A new flight: whatever the firmware did to the last one is over.
        self.fault = None;
        self.airborne_seen = false;
        self.guard_new_flight();
        self.set_state(SessionState::TakingOff);
        if self.hlc() {
            self.takeoff = None;
            let duration_s =
                (self.config.hover_height_m / self.config.hlc_speed_mps.max(0.05)).max(1.0);
            self.hlc_until = Some(now + Duration::from_secs_f32(duration_s));
            // Streamed setpoints would override the high-level commander.
            self.push(Command::ClearSetpoint);
            self.cleared = true;
            self.emit_hlc(HighLevel::Takeoff2 {
                group_mask: GroupMask(0),
                height_m: self.config.hover_height_m,
                yaw_rad: 0.0,
                use_current_yaw: true,
                duration_s,
            });
            return Ok(());
        }
        // The table runs open loop in z: the thrust controller must be off first.
        self.push(Command::ThrustControl { enable: false });
        // Reset clears integrators left over from the last flight.
        self.emit_setpoint(true);
        // A table whose only step is final goes straight to closed loop.
        self.advance_takeoff(now);
        Ok(())
    }

    /// Start the takeoff table with `height_m` (above the floor, world up) as the hover height
    /// instead of the configured one.
    pub fn takeoff_to(&mut self, now: Duration, height_m: f32) -> Result<(), SessionError> {
        if !(height_m.is_finite() && height_m > 0.0) {
            return Err(SessionError::InvalidArgument(format!(
                "takeoff height {height_m} m must be finite and above 0"
            )));
        }
        let configured = self.config.hover_height_m;
        self.config.hover_height_m = height_m;
        let r = self.takeoff(now);
        self.config.hover_height_m = configured;
        r
    }

    /// Whether [`SessionCore::takeoff_to`] would accept `height_m` now, changing nothing: the
    /// same checks, so a call over several vehicles can check them all before moving any.
    pub fn check_takeoff_to(&self, now: Duration, height_m: f32) -> Result<(), SessionError> {
        self.clone().takeoff_to(now, height_m)
    }

    /// Land where it is.
    pub fn land(&mut self, now: Duration) -> Result<(), SessionError> {
        match self.state {
            SessionState::TakingOff | SessionState::Flying => {
                self.start_landing(now);
                Ok(())
            }
            SessionState::Landing => Ok(()),
            SessionState::Lost => Err(SessionError::Unavailable("link lost".into())),
            s => Err(SessionError::FailedPrecondition(format!(
                "cannot land while {s:?}"
            ))),
        }
    }

    fn start_landing(&mut self, now: Duration) {
        if self.piloted() && self.state.is_airborne() {
            self.take_over(now, self.landing_take_over());
            if self.setpoint.is_none() {
                // No pose to land it from: `take_over` left it to the firmware's watchdog.
                return;
            }
        }
        self.motion = Motion::Idle;
        if self.hlc() {
            // With neither a pose nor a setpoint (airborne at connect, say), the highest it
            // may be: the geofence's top, so the descent is never faster than the landing
            // speed.
            let z = self
                .fresh_pose(now)
                .map(|p| p.z)
                .or(self.setpoint.map(|s| s.pos_m[2]))
                .or(self.config.geofence.max_m.get(2).map(|z| -(*z as f32)))
                .unwrap_or(0.0);
            let duration_s = (-z / self.landing_speed_mps().max(0.05)).max(1.0);
            self.hlc_until = Some(now + Duration::from_secs_f32(duration_s));
            if let Some(sp) = &mut self.setpoint {
                sp.pos_m[2] = 0.0;
            }
            self.set_state(SessionState::Landing);
            self.emit_hlc(HighLevel::Land2 {
                group_mask: GroupMask(0),
                height_m: 0.0,
                yaw_rad: 0.0,
                use_current_yaw: true,
                duration_s,
            });
            return;
        }
        if self.state == SessionState::TakingOff && !self.takeoff.is_some_and(|t| t.closed) {
            // Mid-table the z loop is open; the descent needs it closed.
            self.push(Command::ThrustControl { enable: true });
        }
        self.takeoff = None;
        let base = self.setpoint.map(|s| s.base_thrust).unwrap_or(0);
        // Start the ramp where the vehicle is (if known) so it does not first climb back to
        // an old setpoint. One exception: a flying vehicle more than TAKEOFF_ARRIVAL_M (a
        // tracking error) below the height it is holding starts from that height. It is low
        // because it cannot hold it (a battery sag leaves the motors at full command with the
        // z loop pushing up); a ramp from where it is would take that push away at once and
        // it would sink faster than before (chaos seed 13: 0.26 m/s before the guard's
        // landing, 0.56 m/s at the touchdown). The ramp comes down to it at the landing speed
        // instead. A takeoff is not flying yet: its setpoint is the height it was climbing
        // to, which a landing must not go on to.
        let hold_z = self
            .setpoint
            .filter(|_| self.state == SessionState::Flying)
            .map(|s| s.pos_m[2]);
        let (pos, yaw) = match (self.fresh_pose(now), self.setpoint) {
            (Some(p), _) => {
                let z = match hold_z {
                    Some(h) if h + TAKEOFF_ARRIVAL_M < p.z => h,
                    _ => p.z,
                };
                ([p.x, p.y, z.min(0.0)], p.yaw)
            }
            (None, Some(s)) => (s.pos_m, s.yaw_rad),
            (None, None) => ([0.0; 3], 0.0),
        };
        self.setpoint = Some(PositionSetpoint {
            pos_m: pos,
            yaw_rad: yaw,
            base_thrust: base,
        });
        self.at_floor_since = None;
        self.floor_z = None;
        self.ramp_at = now;
        self.ramp_blind = false;
        self.touch_ref = None;
        self.sink_ref = None;
        self.sink_mps = None;
        self.press = None;
        self.press_aloft = false;
        self.set_state(SessionState::Landing);
        self.emit_setpoint(false);
    }

    /// Fly to `pos_m` (NED; local coordinates while the local frame is on) facing `yaw_rad`.
    pub fn go_to(
        &mut self,
        _now: Duration,
        pos_m: [f32; 3],
        yaw_rad: f32,
    ) -> Result<(), SessionError> {
        let g = self.check_target(pos_m, yaw_rad, "setpoint")?;
        self.require_flying()?;
        self.motion = Motion::Idle;
        let base = self.setpoint.map(|s| s.base_thrust).unwrap_or(0);
        let from = self.setpoint.map(|s| s.pos_m).unwrap_or(g);
        self.setpoint = Some(PositionSetpoint {
            pos_m: g,
            yaw_rad,
            base_thrust: base,
        });
        if self.hlc() {
            self.emit_hlc_go_to(from, g, yaw_rad);
        } else {
            self.emit_setpoint(false);
        }
        Ok(())
    }

    /// Hold the current position (the latest pose, or the current setpoint without one).
    pub fn hover(&mut self, now: Duration) -> Result<(), SessionError> {
        self.require_flying()?;
        self.motion = Motion::Idle;
        if let (Some(p), Some(sp)) = (self.fresh_pose(now), self.setpoint) {
            let pos = [p.x, p.y, p.z];
            if finite3(pos) && self.config.geofence.contains_ned(pos.map(f64::from)) {
                self.setpoint = Some(PositionSetpoint {
                    pos_m: pos,
                    yaw_rad: p.yaw,
                    ..sp
                });
                if self.hlc() {
                    self.emit_hlc_go_to(pos, pos, p.yaw);
                }
            }
        }
        if !self.hlc() {
            self.emit_setpoint(false);
        } else if self.generic.is_some() {
            // No position to hold it at: still stop it moving.
            self.emit_zero_velocity();
        }
        Ok(())
    }

    /// Stay where it was told to be: the current setpoint (a go-to's goal or the point its path
    /// had reached, a stream's last setpoint); a takeoff in progress goes on to its height. The
    /// high-level commander keeps flying a go-to on board, so there it stops at the vehicle's
    /// position ([`SessionCore::hover`]).
    pub fn hold(&mut self, now: Duration) -> Result<(), SessionError> {
        if self.state == SessionState::TakingOff {
            return Ok(());
        }
        if self.hlc() {
            return self.hover(now);
        }
        self.require_flying()?;
        // A go-to stops where its path has got to.
        self.advance_motion(now);
        self.motion = Motion::Idle;
        self.emit_setpoint(false);
        Ok(())
    }

    /// Moving the frame under a go-to would bend its path: the local frame waits for it.
    fn no_go_to_running(&self) -> Result<(), SessionError> {
        if matches!(self.motion, Motion::GoTo(_)) {
            return Err(SessionError::FailedPrecondition(
                "a go-to is in progress; wait for it to finish".into(),
            ));
        }
        Ok(())
    }

    fn require_flying(&self) -> Result<(), SessionError> {
        match self.state {
            SessionState::Flying => Ok(()),
            SessionState::Lost => Err(SessionError::Unavailable("link lost".into())),
            s => Err(SessionError::FailedPrecondition(format!(
                "not flying ({s:?})"
            ))),
        }
    }

    /// Switch the local frame on (origin = where the vehicle is now) or off.
    pub fn set_local_frame(&mut self, now: Duration, on: bool) -> Result<(), SessionError> {
        if self.state == SessionState::Emergency {
            return Err(SessionError::FailedPrecondition("emergency-stopped".into()));
        }
        self.no_go_to_running()?;
        if on == self.origin.is_some() {
            return Ok(());
        }
        if self.hlc() {
            // The high-level commander keeps its own hold point in the firmware's frame;
            // moving the frame under it would move the vehicle.
            return Err(SessionError::FailedPrecondition(
                "the local frame needs the thesis commander".into(),
            ));
        }
        self.origin = if on {
            let o = match (self.fresh_pose(now), self.setpoint) {
                (Some(p), _) => [p.x, p.y, p.z],
                (None, Some(s)) => s.pos_m,
                (None, None) => {
                    return Err(SessionError::FailedPrecondition(
                        "no pose or setpoint to put the local origin at".into(),
                    ))
                }
            };
            if !finite3(o) {
                return Err(SessionError::InvalidArgument("non-finite origin".into()));
            }
            Some(o)
        } else {
            None
        };
        // Both together, so the firmware's error (setpoint − position) is unchanged.
        self.emit_position();
        if !self.cleared {
            self.emit_setpoint(false);
        }
        Ok(())
    }

    /// Put the local frame's origin at `origin` (global NED), move it, or switch the frame off
    /// (`None`). Like [`SessionCore::set_local_frame`], pose and setpoint are re-sent together.
    pub fn set_local_origin(
        &mut self,
        _now: Duration,
        origin: Option<[f32; 3]>,
    ) -> Result<(), SessionError> {
        if self.state == SessionState::Emergency {
            return Err(SessionError::FailedPrecondition("emergency-stopped".into()));
        }
        self.no_go_to_running()?;
        if origin.is_some_and(|o| !finite3(o)) {
            return Err(SessionError::InvalidArgument(
                "the local origin must be finite".into(),
            ));
        }
        if origin == self.origin {
            return Ok(());
        }
        if self.hlc() {
            return Err(SessionError::FailedPrecondition(
                "the local frame needs the thesis commander".into(),
            ));
        }
        self.origin = origin;
        self.emit_position();
        if !self.cleared {
            self.emit_setpoint(false);
        }
        Ok(())
    }

    /// Stop the motors now.
    pub fn emergency_stop(&mut self, _now: Duration) {
        self.takeoff = None;
        self.motion = Motion::Idle;
        self.generic = None;
        self.hlc_until = None;
        self.pilot = None;
        self.set_state(SessionState::Emergency);
        self.push(Command::EmergencyStop);
        self.push(Command::ClearSetpoint);
        self.cleared = true;
    }

    pub fn handle_event(&mut self, now: Duration, event: Event) {
        self.handle(now, event);
        self.settle_take_over();
    }

    fn handle(&mut self, now: Duration, event: Event) {
        if self.state == SessionState::Emergency {
            // Keep the pose for the status, nothing else.
            if let Event::Pose(p) = event {
                self.pose = Some(p);
            }
            return;
        }
        match event {
            Event::Connected => {
                if matches!(self.state, SessionState::Connecting | SessionState::Lost) {
                    self.set_state(SessionState::Initializing);
                }
            }
            Event::Initialized => {
                if self.state == SessionState::Initializing {
                    let lost_airborne = core::mem::take(&mut self.lost_airborne);
                    if self.firmware.is_some_and(FirmwareState::airborne) {
                        self.handle_airborne_at_connect(now);
                    } else if lost_airborne {
                        self.down_after_lost_flight(now);
                    } else {
                        self.set_state(SessionState::Ready);
                    }
                }
            }
            Event::InitFailed => {
                if self.state == SessionState::Initializing {
                    self.set_state(SessionState::Connecting);
                }
            }
            Event::LinkLost => {
                self.lost_airborne |= self.state.is_airborne();
                // The next startup turns the thrust controller off again: a pilot begins anew.
                self.pilot = None;
                // The firmware's own watchdogs take over in the air; our setpoints would only
                // be stale on reconnect.
                self.takeoff = None;
                self.hlc_until = None;
                self.motion = Motion::Idle;
                self.generic = None;
                self.setpoint = None;
                self.push(Command::ClearSetpoint);
                self.cleared = true;
                // The next startup reads the firmware afresh.
                self.firmware = None;
                self.set_state(SessionState::Lost);
            }
            Event::Pose(p) => {
                if !(p.x.is_finite() && p.y.is_finite() && p.z.is_finite() && p.yaw.is_finite()) {
                    return;
                }
                // Garbage in time: a pose captured before the one already taken (out of
                // order), or older than the staleness limit, says where the vehicle was, not
                // where it is. It is neither kept nor sent: the vehicle's positions are
                // stale, handled as such (`on_stale`, the firmware's own fallback).
                let out_of_order = self.pose.is_some_and(|q| p.t_mocap < q.t_mocap);
                if out_of_order || now.saturating_sub(p.t_mocap) > self.config.mocap_stale {
                    return;
                }
                self.pose = Some(p);
                self.poses_accepted = self.poses_accepted.wrapping_add(1);
                // Fresh (a stale one returned above).
                if !self.state.is_airborne() || self.state == SessionState::Flying {
                    // Back in flight: a later loss is handled again.
                    self.stale_handled = false;
                }
                self.emit_position();
                self.step(now);
                self.guard_pose(now, p);
            }
            Event::Battery { volts } => self.handle_battery(now, volts),
            Event::ThrustControlDone { enable, ok } => {
                if !ok {
                    tracing::warn!(enable, "thrust control request failed");
                    if enable && self.piloted() {
                        // A stock-commander flight needs it (`pilot.rs`): none without it.
                        self.pilot_thrust_control_failed(now);
                    } else if enable && self.state == SessionState::Flying {
                        // Base thrust alone cannot hold height: come down.
                        self.start_landing(now);
                    }
                }
            }
            Event::Firmware(fw) => {
                if self.pilot_firmware(now, fw) {
                    self.firmware = Some(fw);
                    return;
                }
                if fw.airborne() && self.state.is_airborne() {
                    self.airborne_seen = true;
                }
                self.handle_firmware(now, fw);
            }
            Event::Rebooted => self.handle_reboot(now),
            Event::Tick => self.step(now),
        }
    }

    fn step(&mut self, now: Duration) {
        // The pilot's commanders fly it, until positions go stale in the air: then radiod
        // takes it over, and `check_stale` applies `on_stale` as to its own flights.
        if self.piloted() && !self.pilot_mocap_stale(now) {
            self.advance_pilot(now);
            return;
        }
        self.check_stale(now);
        self.check_presumed_cut(now);
        self.advance_motion(now);
        if self.hlc() {
            if self.hlc_until.is_some_and(|t| now >= t) {
                match self.state {
                    SessionState::TakingOff => {
                        self.hlc_until = None;
                        self.set_state(SessionState::Flying);
                    }
                    SessionState::Landing => self.hlc_landing_over(now),
                    _ => self.hlc_until = None,
                }
            }
            return;
        }
        match self.state {
            SessionState::TakingOff => self.advance_takeoff(now),
            SessionState::Landing => self.advance_landing(now),
            SessionState::Landed
                if !self.cleared
                    && self
                        .landed_at
                        .is_some_and(|t| now.saturating_sub(t) >= LANDED_HOLD) =>
            {
                self.push(Command::ClearSetpoint);
                self.cleared = true;
            }
            _ => {}
        }
    }

    /// The high-level commander's landing time is over. With supervisor reports it is down
    /// once the supervisor says it is not flying; without them, or if that does not come
    /// within [`LANDING_FLOOR_TIMEOUT`], the landing time decides (with a warning).
    fn hlc_landing_over(&mut self, now: Duration) {
        let Some(until) = self.hlc_until else { return };
        let reports = matches!(self.firmware, Some(FirmwareState::Stock { .. }));
        if reports && now.saturating_sub(until) < LANDING_FLOOR_TIMEOUT {
            // `handle_firmware` ends it on the first "not flying".
            return;
        }
        if reports {
            tracing::warn!(
                "landing: the supervisor still says flying {LANDING_FLOOR_TIMEOUT:?} after the \
                 landing time; reporting landed"
            );
        }
        self.hlc_until = None;
        self.landed_at = Some(now);
        self.set_state(SessionState::Landed);
    }

    fn check_stale(&mut self, now: Duration) {
        if !matches!(self.state, SessionState::TakingOff | SessionState::Flying) {
            return;
        }
        let age = self.mocap_age(now).unwrap_or(Duration::MAX);
        if self.stale_handled {
            // Holding: only until the hold time is over; then land while the firmware can
            // still be told where to go if positions come back.
            if age
                > self
                    .config
                    .mocap_stale
                    .saturating_add(self.config.stale_hold)
            {
                tracing::warn!(hold = ?self.config.stale_hold, "mocap stale past the hold time: landing");
                self.fault = Some(FirmwareFault::StaleHoldExpired);
                self.start_landing(now);
            }
            return;
        }
        if age <= self.config.mocap_stale {
            return;
        }
        self.stale_handled = true;
        tracing::warn!(state = ?self.state, on_stale = ?self.config.on_stale, "mocap stale in flight");
        match (self.config.on_stale, self.state) {
            // Holding means keeping the last setpoint (a go-to stops where it has got to);
            // the firmware's position timeout takes over if mocap does not come back.
            (OnStale::Hold, SessionState::Flying) => {
                self.advance_motion(now);
                self.motion = Motion::Idle;
                if self.generic.is_some() {
                    // A streamed velocity would fly on blind.
                    self.emit_zero_velocity();
                }
            }
            // The final climb is closed loop: holding is the same as in flight.
            (OnStale::Hold, SessionState::TakingOff) if self.takeoff.is_some_and(|t| t.closed) => {}
            // Earlier in the takeoff the z loop is open: holding is not possible, land.
            _ => self.start_landing(now),
        }
    }

    fn advance_takeoff(&mut self, now: Duration) {
        let Some(mut t) = self.takeoff else { return };
        loop {
            let Some(step) = self.config.takeoff.steps.get(t.step).copied() else {
                self.takeoff = None;
                return;
            };
            let done = match step.until {
                None => {
                    // The final step: hand z to the thrust controller, then climb to the
                    // hover height under it. FLYING means "there" (common.proto), so the
                    // state changes only on arrival.
                    if !t.closed {
                        t.closed = true;
                        t.step_started = now;
                        self.push(Command::ThrustControl { enable: true });
                    }
                    let target = self.setpoint.map(|s| s.pos_m[2]);
                    let arrived = match (target, self.fresh_pose(now)) {
                        (Some(z), Some(p)) => (p.z - z).abs() <= TAKEOFF_ARRIVAL_M,
                        _ => false,
                    };
                    let timed_out = now.saturating_sub(t.step_started) >= TAKEOFF_CLIMB_TIMEOUT;
                    if arrived || timed_out {
                        if !arrived {
                            tracing::warn!(
                                target_z = ?target,
                                "takeoff: not within {TAKEOFF_ARRIVAL_M} m of the hover height \
                                 after {TAKEOFF_CLIMB_TIMEOUT:?}; flying anyway"
                            );
                        }
                        self.takeoff = None;
                        self.set_state(SessionState::Flying);
                        // The same setpoint without the arm flag: the scheduler re-sends the
                        // slot's last one as its keepalive, and a takeoff's would re-arm a
                        // vehicle that reboots or cuts from now on.
                        self.emit_setpoint(false);
                    } else {
                        self.takeoff = Some(t);
                    }
                    return;
                }
                Some(Until::ElapsedS(s)) => now.saturating_sub(t.step_started).as_secs_f64() >= s,
                Some(until @ Until::HeightM(_)) => {
                    match (until.ned_z_threshold_m(), self.fresh_pose(now)) {
                        (Some(z), Some(p)) => f64::from(p.z) < z,
                        _ => false,
                    }
                }
            };
            if !done {
                self.takeoff = Some(t);
                return;
            }
            t = TakeoffProgress {
                step: t.step + 1,
                step_started: now,
                closed: false,
                ..t
            };
            self.takeoff = Some(t);
            if let (Some(next), Some(sp)) = (
                self.config.takeoff.steps.get(t.step).copied(),
                self.setpoint,
            ) {
                self.setpoint = Some(PositionSetpoint {
                    base_thrust: next.base_thrust,
                    ..sp
                });
                self.emit_setpoint(false);
            }
        }
    }

    /// Whether a landing vehicle at pose `p` sinks faster than the ramp by more than
    /// [`RAMP_SINK_MARGIN_MPS`], measured over [`SINK_WINDOW`] of mocap time.
    fn sinking_fast(&mut self, p: Position) -> bool {
        match self.sink_ref {
            Some((z, t)) if p.t_mocap >= t + SINK_WINDOW => {
                let dt = (p.t_mocap - t).as_secs_f32();
                self.sink_mps = Some((p.z - z) / dt);
                self.sink_ref = Some((p.z, p.t_mocap));
            }
            Some((_, t)) if p.t_mocap >= t => {}
            _ => self.sink_ref = Some((p.z, p.t_mocap)),
        }
        self.sink_mps
            .is_some_and(|v| v > self.landing_speed_mps() + RAMP_SINK_MARGIN_MPS)
    }

    fn advance_landing(&mut self, now: Duration) {
        let Some(mut sp) = self.setpoint else { return };
        // The ramp moves by speed × time since the last step, so it does not depend on how
        // often ticks and poses arrive.
        let dt = now.saturating_sub(self.ramp_at).as_secs_f32();
        self.ramp_at = now;
        let fresh = self.fresh_pose(now);
        // Without positions the firmware holds its last one: a ramp moving on would be a
        // growing error it flies blind for up to 300 ms, pulling thrust off (chaos seeds 2
        // and 7: 0.7 m/s by the time its fallback took over). So the ramp waits once the
        // pose is older than RAMP_POSE_MAX_AGE, until its firmware falls back (300 ms), from
        // when it descends on its own at the landing's rate, and the ramp with it, so that
        // positions coming back find the setpoint near the vehicle. A stock firmware (no
        // fallback of its own) keeps the ramp going.
        let age = self.mocap_age(now);
        let blind = age.is_none_or(|a| a > RAMP_POSE_MAX_AGE)
            && !matches!(self.firmware, Some(FirmwareState::Stock { .. }));
        let sinking = fresh.is_some_and(|p| self.sinking_fast(p));
        let hold = (blind && age.is_some_and(|a| a < FIRMWARE_POSITION_TIMEOUT)) || sinking;
        if blind {
            self.ramp_blind = true;
        } else if let Some(p) = fresh.filter(|_| core::mem::take(&mut self.ramp_blind)) {
            // Back after the wait: the firmware's fallback may have brought the vehicle
            // below the ramp; start again from there rather than climb back.
            sp.pos_m[2] = sp.pos_m[2].max(p.z.min(0.0));
            self.at_floor_since = None;
            self.floor_z = None;
        }
        if hold {
            // While it waits, the firmware's z loop flies on the last position it got, with
            // no speed to damp it: a setpoint below that position is a push down it keeps
            // for up to 300 ms (chaos seed 266: the ramp 3 cm under the vehicle's last
            // pose took it from 0.52 to 0.97 m/s down before its fallback, and it touched
            // down at 1.32 m/s). The wait holds no lower than the last pose.
            if let Some(p) = self.pose {
                sp.pos_m[2] = sp.pos_m[2].min(p.z.min(0.0));
            }
        }
        if sp.pos_m[2] < 0.0 {
            if !hold {
                let dz = self.landing_speed_mps() * dt;
                sp.pos_m[2] = (sp.pos_m[2] + dz).min(0.0);
            }
            self.setpoint = Some(sp);
            self.emit_setpoint(false);
            if fresh.is_some() {
                return;
            }
        } else if let Some(p) = fresh {
            if self.press_onto_floor(now, p, sp) {
                self.touched_down(now);
                return;
            }
        }
        // With a fresh pose the timeout counts from when the vehicle last moved by
        // [`LANDING_STILL_M`], so motors are never stopped while it is still coming down (a
        // slow z loop) and only once it sits still (a raised floor); without one, from when
        // the ramp reached the floor.
        let since = match (fresh, self.at_floor_since) {
            (Some(p), _)
                if self
                    .floor_z
                    .is_none_or(|z| (p.z - z).abs() > LANDING_STILL_M) =>
            {
                self.floor_z = Some(p.z);
                self.at_floor_since = Some(now);
                now
            }
            (_, Some(t)) => t,
            (_, None) => *self.at_floor_since.insert(now),
        };
        let timed_out = now.saturating_sub(since) >= LANDING_FLOOR_TIMEOUT;
        if let (true, Some(p)) = (timed_out, fresh) {
            // Still for the timeout with positions, the ramp at the floor. Still above the
            // press band, it is hovering or it sits on a raised floor: which, only a press
            // tells (chaos seed 827: hovering 11 cm up, its z integrator holding it there, it
            // was taken for a raised floor, its motors stopped, and it fell at 1.25 m/s). So
            // it is pressed where it is, and the clock starts again. Still under the full
            // press for the timeout (within LANDING_STILL_M, but not within the dwell's
            // TOUCHDOWN_STILL_M), it is down.
            let full_since = self.press.and_then(|p| p.full_at);
            if full_since.is_some_and(|f| now.saturating_sub(f) >= TOUCHDOWN_DWELL) {
                tracing::warn!(
                    "landing: still under the full press for {LANDING_FLOOR_TIMEOUT:?}, \
                     though not within {TOUCHDOWN_STILL_M} m; reporting landed"
                );
                self.touched_down(now);
            } else if !self.press_aloft {
                tracing::info!(
                    z_m = p.z,
                    "landing: still above the floor with the ramp on it; pressing to tell a \
                     raised floor from a hover"
                );
                self.press_aloft = true;
                self.at_floor_since = Some(now);
                self.floor_z = Some(p.z);
            }
            return;
        }
        // Without positions the thesis core descends on its own (its fallback) and says when
        // it is down; radiod's ramp reaching the floor says nothing, and a zero base thrust
        // now would stop the motors in the air. Its fallback ends within
        // FIRMWARE_POSITION_CUTOFF of the last pose; past that, the timeout decides.
        // With no report at all it may be doing the same (`check_presumed_cut` ends that).
        let firmware_descending = fresh.is_none()
            && match self.firmware {
                None => true,
                Some(fw @ FirmwareState::Thesis { .. }) => fw.airborne(),
                Some(FirmwareState::Stock { .. }) => false,
            }
            && self
                .mocap_age(now)
                .is_some_and(|a| a < FIRMWARE_POSITION_CUTOFF + LANDING_FLOOR_TIMEOUT);
        if timed_out && firmware_descending {
            return;
        }
        if timed_out {
            tracing::warn!(
                "landing: no pose confirmed touchdown {LANDING_FLOOR_TIMEOUT:?} after the \
                 vehicle stopped moving (or mocap went); reporting landed"
            );
            self.touched_down(now);
        }
    }

    /// The final approach, with the ramp at the floor: below `landed_height_m` (anywhere once
    /// `press_aloft`) the base thrust goes down to [`PRESS_DEPTH`] below itself, deepening
    /// only while the vehicle sinks no faster than [`PRESS_SINK_MPS`] and easing off while it
    /// sinks faster than the landing speed (back up if the pose leaves the band); whether the
    /// vehicle has then sat still (within [`TOUCHDOWN_STILL_M`]) for [`TOUCHDOWN_DWELL`] under
    /// the full press: on the floor.
    fn press_onto_floor(&mut self, now: Duration, p: Position, mut sp: PositionSetpoint) -> bool {
        if p.z <= -self.config.landed_height_m && !self.press_aloft {
            self.touch_ref = None;
            if let Some(press) = self.press.take() {
                sp.base_thrust = press.base;
                self.setpoint = Some(sp);
                self.emit_setpoint(false);
            }
            return false;
        }
        let mut press = *self.press.get_or_insert(Press {
            at: now,
            depth: 0.0,
            base: sp.base_thrust,
            full_at: None,
        });
        let step = PRESS_RATE_PER_S * now.saturating_sub(press.at).as_secs_f32();
        press.at = now;
        let sink = self.sink_mps.unwrap_or(0.0);
        if sink > self.landing_speed_mps() {
            press.depth -= step;
        } else if sink <= PRESS_SINK_MPS {
            press.depth += step;
        }
        press.depth = press.depth.clamp(0.0, PRESS_DEPTH);
        // At least 1: a zero base thrust is the firmware's "motors off".
        let base = (f32::from(press.base) * (1.0 - press.depth))
            .round()
            .max(1.0) as u16;
        if base != sp.base_thrust {
            sp.base_thrust = base;
            self.setpoint = Some(sp);
            self.emit_setpoint(false);
        }
        if press.depth < PRESS_DEPTH {
            press.full_at = None;
        } else if press.full_at.is_none() {
            press.full_at = Some(now);
        }
        self.press = Some(press);
        let still_since = match self.touch_ref {
            Some((z, since)) if (p.z - z).abs() <= TOUCHDOWN_STILL_M => since,
            _ => self.touch_ref.insert((p.z, now)).1,
        };
        press
            .full_at
            .is_some_and(|full| now.saturating_sub(still_since.max(full)) >= TOUCHDOWN_DWELL)
    }
}

#[cfg(test)]
mod tests;
