//! The tokio side of one Crazyflie: a [`Session`] task drives a [`SessionCore`] against a
//! [`SchedulerHandle`], and a [`SessionHandle`] is everyone else's way in.
//!
//! ```text
//!  SessionHandle ─ops (takeoff, land, go_to, gains, …)─▶ bounded mpsc + oneshot ─▶ task
//!        ├─set_pose─▶ watch (latest wins) ─────────────────────────────────────▶ task
//!        ├─emergency_stop─▶ SchedulerHandle::emergency_stop (no queue) + watch ─▶ task
//!        └─status()◀─ watch<SessionStatus> ◀──────────────────────────────────── task
//!  task ─ SessionCore commands ─▶ scheduler slots (set_position / set_setpoint / request)
//!       ◀─ scheduler stats watch (link state, acks, RSSI) and the CF's downlink ring
//! ```
//!
//! # Backpressure, flow by flow
//! - **Operations**: a bounded mpsc ([`SessionConfig::command_capacity`]); callers **wait**
//!   when it is full. An operation that talks to the Crazyflie (gains, controller, computation)
//!   runs in its own small task so it never stalls the loop that runs the takeoff table.
//! - **Poses**: a `watch`; the freshest pose wins, older ones are superseded, never queued.
//! - **Emergency stop**: straight to the scheduler's estop flag (top priority, no queue);
//!   the session's state follows through a `watch`.
//! - **Status**: a `watch`, overwritten at every change and every tick.
//! - **Events** (log samples, console lines, computation packets from the Crazyflie): a
//!   `broadcast` of [`EVENT_CAPACITY`] ([`SessionHandle::subscribe`]). A subscriber that falls
//!   behind loses the oldest events and is told how many (`RecvError::Lagged`); the session
//!   never waits for a subscriber.
//! - **Internal replies** (thrust-control results, startup outcome, echo latency): a bounded
//!   mpsc of [`INTERNAL_CAPACITY`]; at most a handful are ever in flight, and a reply that does
//!   not fit is dropped with a warning (the next one supersedes it).
//!
//! # Reconnecting
//! The scheduler re-handshakes a lost link on its own; the session watches the link state in
//! the scheduler's stats. A loss makes the session `Lost`; when the link is back, startup runs
//! again after a backoff that doubles from `backoff_min` to `backoff_max` with every loss or
//! failed startup and resets after a successful one. A Crazyflie that never answers becomes
//! `Lost` after `connect_timeout` and keeps being retried, without holding anyone else up.
//!
//! A Crazyflie that goes quiet while the link still reads up (no sample of the startup's
//! health block for [`SessionConfig::firmware_silence`]: it rebooted, say, and lost its log blocks and its
//! Safelink bits) is treated the same way: `Lost`, the scheduler restarts its link
//! ([`SchedulerHandle::restart_link`]) and the startup runs again, re-creating the log blocks.
//! The startup's first health sample, against the last one before, tells whether the firmware
//! restarted meanwhile ([`firmware_restarted`]): then the core hears [`Event::Rebooted`] and
//! [`SessionStatus::reboots`] counts it.

use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::Duration;

use crtp::safelink::LinkState;
use crtp::thesis::PidIndex;
use tokio::sync::{broadcast, mpsc, oneshot, watch};
use tokio::task::JoinHandle;
use tokio_util::sync::CancellationToken;

use super::core::{
    firmware_restarted, Command, Event, FirmwareFault, FirmwareState, FlightCommander, GoTo,
    LeaseEnd, MotionKind, PilotIntent, PositionSetpoint, SessionCore, SessionCoreConfig,
    SessionError, SessionState, StreamSetpoint, FIRMWARE_SILENCE, FIRMWARE_SILENCE_UDP,
};
pub use super::startup::SgsfMatrix;
use super::startup::{self, BlockLayout, InitError, InitReport, InitStage, Startup};
use super::toc_cache::TocCache;
use crate::config::{
    Config, ControllerKind, CrazyflieConfig, FirmwareKind, LocalizationParams, PidGains,
};
use crate::radio::Target;
use crate::scheduler::{
    CfConfig, CfId, DownlinkReceiver, EstopTarget, Position, ReplyMatcher, RequestOptions,
    SchedulerHandle,
};
use crtp::header::{Channel, Port};
use crtp::log::Log;
use crtp::message::Message;
use crtp::Direction;

/// Internal replies in flight at most (module docs).
pub const INTERNAL_CAPACITY: usize = 16;

/// Events buffered per session for its subscribers (module docs): 2 s of a 20 ms log block,
/// a 100 Hz computation stream and console traffic together.
pub const EVENT_CAPACITY: usize = 512;

/// The longest console line kept; a longer one is split.
pub const CONSOLE_LINE_MAX: usize = 256;

/// Console lines a session keeps for late readers (the API's backlog), oldest dropped first.
pub const CONSOLE_BACKLOG: usize = 1000;

/// A session's recent console lines, with their arrival on the wall clock.
type ConsoleBacklog =
    Arc<std::sync::Mutex<std::collections::VecDeque<(std::time::SystemTime, String)>>>;

/// Something a Crazyflie sent that others may want: the recorder, telemetry and log
/// streams, the computation network.
#[derive(Debug, Clone, PartialEq)]
pub enum CfEvent {
    /// One decoded log data packet of a block set up at startup.
    Log {
        block: String,
        /// The firmware's timestamp (ms since boot).
        timestamp_ms: u32,
        /// Arrival on the scheduler's clock.
        at: Duration,
        values: Vec<(String, f64)>,
    },
    /// One complete console line, without its newline.
    Console { at: Duration, line: String },
    /// A computation packet (port 11, channel 1, or 3 for a compact state), the whole CRTP
    /// packet, header first.
    Computation { at: Duration, packet: Vec<u8> },
    /// One log data packet of a block startup did not create (the API's log subscriptions
    /// create their own), undecoded: only its creator knows the layout.
    LogRaw {
        block_id: u8,
        /// The firmware's timestamp (ms since boot).
        timestamp_ms: u32,
        /// Arrival on the scheduler's clock.
        at: Duration,
        /// The packed values, at most 26 bytes.
        data: Vec<u8>,
    },
    /// A high-level commander reply (port 8, downlink: a command's result), the whole CRTP
    /// packet, header first. The gateway forwards it to the client that drives the vehicle.
    HighLevelReply { at: Duration, packet: Vec<u8> },
}

/// One session's settings.
#[derive(Debug, Clone)]
pub struct SessionConfig {
    pub name: String,
    pub id: CfId,
    /// How the scheduler reaches the Crazyflie.
    pub cf: CfConfig,
    pub crazyflie: CrazyflieConfig,
    pub core: SessionCoreConfig,
    pub toc_cache: Option<TocCache>,
    pub request: RequestOptions,
    /// `Connecting` this long without a link: `Lost` (and still retried).
    pub connect_timeout: Duration,
    pub backoff_min: Duration,
    pub backoff_max: Duration,
    /// The takeoff/landing/staleness clock.
    pub tick: Duration,
    /// How often a link echo measures the round trip; `None`: never.
    pub echo_interval: Option<Duration>,
    /// No firmware report for this long with the link up: the link is restarted (module
    /// docs); [`FIRMWARE_SILENCE`], or [`FIRMWARE_SILENCE_UDP`] over `udp://`.
    pub firmware_silence: Duration,
    pub command_capacity: usize,
}

impl SessionConfig {
    /// The session of `cf` in `config`, reached at `target`.
    pub fn new(config: &Config, cf: &CrazyflieConfig, id: CfId, target: Target) -> SessionConfig {
        let mut core = SessionCoreConfig {
            geofence: config.geofence.clone(),
            mocap_stale: Duration::from_millis(u64::from(config.safety.mocap_stale_ms)),
            on_stale: config.safety.on_stale,
            stale_hold: Duration::from_millis(u64::from(config.safety.stale_hold_ms)),
            on_airborne: config.safety.on_airborne,
            max_speed_mps: config.geofence.max_speed_mps as f32,
            guard: crate::fleet::core::GuardConfig {
                battery_warn_v: config.safety.battery_warn_v as f32,
                battery_land_v: config.safety.battery_land_v as f32,
            },
            ..SessionCoreConfig::default()
        };
        if let Some(t) = config.takeoff_for(cf) {
            core.takeoff = t;
        }
        let mut cfc = CfConfig::new(target);
        let udp = matches!(cf.uri, crtp::uri::Uri::Udp(_));
        if udp {
            // No acks over UDP, so no retries: re-sends alone must survive loss.
            cfc.setpoint_keepalive = crate::scheduler::core::SETPOINT_KEEPALIVE_UNACKED;
        }
        cfc.link.loss.max_silence =
            Some(Duration::from_millis(u64::from(config.safety.link_lost_ms)));
        cfc.downlink_busy =
            !cf.log.is_empty() || cf.computation.kind != crate::config::ComputationKind::None;
        match cf.firmware {
            FirmwareKind::Thesis => {
                cfc.position_format = crate::scheduler::PositionFormat::ThesisUnicast;
            }
            FirmwareKind::Stock => core.commander = FlightCommander::HighLevel,
        }
        SessionConfig {
            name: cf.name.clone(),
            id,
            cf: cfc,
            crazyflie: cf.clone(),
            core,
            toc_cache: Some(TocCache::for_daemon(&config.daemon)),
            request: RequestOptions::default(),
            connect_timeout: Duration::from_secs(3),
            backoff_min: Duration::from_millis(u64::from(config.safety.reconnect_backoff_min_ms)),
            backoff_max: Duration::from_millis(u64::from(config.safety.reconnect_backoff_max_ms)),
            tick: Duration::from_millis(10),
            echo_interval: Some(Duration::from_secs(1)),
            firmware_silence: if udp {
                FIRMWARE_SILENCE_UDP
            } else {
                FIRMWARE_SILENCE
            },
            command_capacity: 32,
        }
    }
}

/// Link and traffic health, from the scheduler's stats and the session's own counters.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Health {
    pub link_up: bool,
    /// The dongle this Crazyflie is scheduled on is gone (unplugged, or failing): why the link
    /// is down. The scheduler is looking for it again.
    pub radio_unplugged: bool,
    /// Acked / attempted exchanges, 0–1, over the last full second; `None` before the first
    /// second, or when that second had no exchange.
    pub ack_rate: Option<f32>,
    /// The radio's retransmissions over acked transfers.
    pub retries: u64,
    /// Safelink resends (a transfer the radio reported unacknowledged, sent again) per
    /// acknowledged transfer over the last full second; `None` before the first second, or
    /// when that second had no ack.
    pub retries_per_packet: Option<f32>,
    pub link_quality: Option<f32>,
    pub rssi_dbm: Option<u8>,
    /// Downlink packets per second over the last second.
    pub downlink_hz: f32,
    /// The latest link-echo round trip.
    pub latency: Option<Duration>,
    pub request_timeouts: u64,
    /// Packets the downlink ring dropped because the session read too slowly.
    pub downlink_dropped: u64,
}

/// What a session publishes.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct SessionStatus {
    pub state: SessionState,
    /// A gateway client flies it through the stock commanders (`core/pilot.rs`).
    pub piloted: bool,
    /// radiod took a gateway client's flight over and brings it down: why
    /// (`CoreStatus::taken_over`).
    pub taken_over: Option<crate::fleet::core::TakeOver>,
    pub init_stage: Option<InitStage>,
    /// The last startup error, kept until the next success.
    pub last_error: Option<String>,
    /// Latest pose, global NED.
    pub pose: Option<Position>,
    /// Current setpoint, global NED.
    pub setpoint: Option<PositionSetpoint>,
    pub local_origin: Option<[f32; 3]>,
    pub takeoff_step: Option<usize>,
    /// The motion running: a go-to, a setpoint stream, or none.
    pub motion: MotionKind,
    pub health: Health,
    /// `pm.vbat`, volts, if a log block carries it.
    pub battery_v: Option<f32>,
    /// Why the core acted on its own (battery, geofence), until the next takeoff.
    pub reason: Option<crate::fleet::core::GuardReason>,
    /// The stock firmware's power-management state `pm.state` (0 on battery, 1 charging,
    /// 2 charged, 3 low power, 4 shut down), if a log block carries it.
    pub pm_state: Option<i8>,
    pub mocap_age: Option<Duration>,
    /// Finite poses the session has accepted since it started (see `CoreStatus`).
    pub poses_accepted: u64,
    /// `mocap_age` is over the session's staleness limit (`safety.mocap_stale_ms`).
    pub mocap_stale: bool,
    /// Startup results: protocol version and whether the TOCs came from the cache.
    pub protocol_version: Option<i32>,
    pub toc_cached: Option<(bool, bool)>,
    /// Startups begun (the first and every reconnect).
    pub init_attempts: u32,
    /// What radiod last wrote to ports 10 and 11 since the last startup.
    pub configured: Configured,
    /// Why the state is not what radiod last asked for (a firmware watchdog, a vehicle found
    /// airborne at connect, an expired hold); cleared by the next takeoff.
    pub fault: Option<FirmwareFault>,
    /// The firmware's latest report of its own state (startup's health block).
    pub firmware: Option<FirmwareState>,
    /// Times the firmware's report stopped for [`SessionConfig::firmware_silence`] while the link read up,
    /// and the link was restarted (module docs).
    pub report_losses: u32,
    /// Reboots of the Crazyflie found since the session started (module docs).
    pub reboots: u32,
}

/// The controller and computation settings radiod last wrote (and the Crazyflie accepted)
/// since the last successful startup, which writes the config's. The firmware cannot be asked
/// for the thrust controller's state, gains or localization parameters, so this record is the
/// only way to know them; a reconnect runs the startup again and resets it to the config's.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Configured {
    pub controller: Option<ControllerKind>,
    pub thrust_controller: Option<bool>,
    pub computation_enabled: Option<bool>,
    pub computation_rate_hz: Option<u16>,
    /// The localization's state encoding (port 11 ch 2 opcode 3).
    pub computation_encoding: Option<crtp::thesis::StateEncoding>,
    /// The localization's bias estimation (port 11 ch 2 opcode 4).
    pub bias: Option<crate::config::BiasSetting>,
    /// The agent number and parameters of the last localization update.
    pub localization: Option<(u8, LocalizationParams)>,
}

/// One accepted change to [`Configured`].
#[derive(Debug, Clone, Copy, PartialEq)]
enum ConfigChange {
    Controller(ControllerKind),
    Thrust(bool),
    ComputationEnabled(bool),
    ComputationRate(u16),
    ComputationEncoding(crtp::thesis::StateEncoding),
    Bias(crate::config::BiasSetting),
    Localization(u8, LocalizationParams),
}

impl Configured {
    fn apply(&mut self, c: ConfigChange) {
        match c {
            ConfigChange::Controller(k) => self.controller = Some(k),
            ConfigChange::Thrust(on) => self.thrust_controller = Some(on),
            ConfigChange::ComputationEnabled(on) => self.computation_enabled = Some(on),
            ConfigChange::ComputationRate(hz) => self.computation_rate_hz = Some(hz),
            ConfigChange::ComputationEncoding(e) => self.computation_encoding = Some(e),
            ConfigChange::Bias(b) => self.bias = Some(b),
            ConfigChange::Localization(a, p) => self.localization = Some((a, p)),
        }
    }

    /// What a successful startup wrote.
    fn from_startup(cf: &CrazyflieConfig) -> Configured {
        if cf.firmware != FirmwareKind::Thesis {
            return Configured::default();
        }
        let c = &cf.computation;
        let running = c.kind != crate::config::ComputationKind::None;
        Configured {
            controller: Some(cf.controller.kind),
            thrust_controller: Some(false),
            computation_enabled: running.then_some(c.enabled),
            computation_rate_hz: running.then_some(c.rate_hz),
            computation_encoding: c.state_encoding().filter(|_| running),
            bias: c
                .bias_setting()
                .ok()
                .filter(|_| c.kind == crate::config::ComputationKind::Localization),
            localization: match (c.kind, cf.agent) {
                (crate::config::ComputationKind::Localization, Some(a)) => {
                    Some((a, c.localization.unwrap_or_default()))
                }
                _ => None,
            },
        }
    }
}

type Reply = oneshot::Sender<Result<(), SessionError>>;

enum Op {
    Takeoff,
    TakeoffTo(f32),
    CheckTakeoffTo(f32),
    Land,
    GoTo { pos_m: [f32; 3], yaw_rad: f32 },
    FlyTo(GoTo),
    Stream(StreamSetpoint),
    StreamEnd { failed: bool },
    LeaseEnd(LeaseEnd),
    LocalOrigin(Option<[f32; 3]>),
    SgsfGains(Box<SgsfMatrix>),
    Localization(u8, LocalizationParams),
    Hover,
    Hold,
    LocalFrame(bool),
    PidGains(PidIndex, PidGains),
    SelectController(ControllerKind),
    ThrustController(bool),
    ComputationEnabled(bool),
    ComputationRate(u16),
    ComputationEncoding(crtp::thesis::StateEncoding),
    Bias(crate::config::BiasSetting),
    ComputationParams(LocalizationParams),
    PilotBegin,
    PilotIntent(PilotIntent),
}

enum Internal {
    Init(Result<InitReport, InitError>),
    ThrustControl {
        enable: bool,
        ok: bool,
    },
    Echo(Duration),
    /// A port-10/11 write finished: record what it changed, then answer the caller.
    Configured {
        change: Option<ConfigChange>,
        result: Result<(), SessionError>,
        reply: Reply,
    },
}

/// Everyone else's way into one session. Cheap to clone.
#[derive(Debug, Clone)]
pub struct SessionHandle {
    name: Arc<str>,
    id: CfId,
    ops: mpsc::Sender<(Op, Reply)>,
    pose: Arc<watch::Sender<Option<Position>>>,
    estop: Arc<watch::Sender<bool>>,
    scheduler: SchedulerHandle,
    status: watch::Receiver<SessionStatus>,
    events: broadcast::Sender<CfEvent>,
    report: watch::Receiver<Option<Arc<InitReport>>>,
    console_backlog: ConsoleBacklog,
}

impl std::fmt::Debug for Op {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Op::Takeoff => "Takeoff",
            Op::TakeoffTo(_) => "TakeoffTo",
            Op::CheckTakeoffTo(_) => "CheckTakeoffTo",
            Op::Land => "Land",
            Op::PilotBegin => "PilotBegin",
            Op::PilotIntent(_) => "PilotIntent",
            Op::GoTo { .. } => "GoTo",
            Op::FlyTo(_) => "FlyTo",
            Op::Stream(_) => "Stream",
            Op::StreamEnd { .. } => "StreamEnd",
            Op::LeaseEnd(_) => "LeaseEnd",
            Op::LocalOrigin(_) => "LocalOrigin",
            Op::SgsfGains(_) => "SgsfGains",
            Op::Localization(..) => "Localization",
            Op::Hover => "Hover",
            Op::Hold => "Hold",
            Op::LocalFrame(_) => "LocalFrame",
            Op::PidGains(..) => "PidGains",
            Op::SelectController(_) => "SelectController",
            Op::ThrustController(_) => "ThrustController",
            Op::ComputationEnabled(_) => "ComputationEnabled",
            Op::ComputationRate(_) => "ComputationRate",
            Op::ComputationEncoding(_) => "ComputationEncoding",
            Op::Bias(_) => "Bias",
            Op::ComputationParams(_) => "ComputationParams",
        })
    }
}

impl SessionHandle {
    pub fn name(&self) -> &str {
        &self.name
    }

    pub fn id(&self) -> CfId {
        self.id
    }

    async fn op(&self, op: Op) -> Result<(), SessionError> {
        let (tx, rx) = oneshot::channel();
        // Errors name no Crazyflie: whoever reports them does (`server::convert::named`).
        let gone = || SessionError::Unavailable("its session has stopped".into());
        self.ops.send((op, tx)).await.map_err(|_| gone())?;
        rx.await.map_err(|_| gone())?
    }

    /// Run the takeoff table (Ready or Landed, with a fresh pose).
    pub async fn takeoff(&self) -> Result<(), SessionError> {
        self.op(Op::Takeoff).await
    }

    /// Run the takeoff table to `height_m` above the floor (instead of the configured hover
    /// height).
    pub async fn takeoff_to(&self, height_m: f32) -> Result<(), SessionError> {
        self.op(Op::TakeoffTo(height_m)).await
    }

    /// Put the local frame's origin at `origin` (global NED), or switch it off with `None`.
    /// Pose and setpoint are re-sent together, so the vehicle does not move.
    pub async fn set_local_origin(&self, origin: Option<[f32; 3]>) -> Result<(), SessionError> {
        self.op(Op::LocalOrigin(origin)).await
    }

    /// Write the whole SGSF matrix (16 port-10 packets).
    pub async fn set_sgsf_gains(&self, k: SgsfMatrix) -> Result<(), SessionError> {
        if !k.iter().flatten().all(|v| v.is_finite()) {
            return Err(SessionError::InvalidArgument(
                "SGSF gains must be finite".into(),
            ));
        }
        self.op(Op::SgsfGains(Box::new(k))).await
    }

    /// The localization update with an explicit agent number (port 11 opcode 1).
    pub async fn set_localization(
        &self,
        agent: u8,
        p: LocalizationParams,
    ) -> Result<(), SessionError> {
        let slot_ok = p.tdma_slot.unwrap_or(agent) < crtp::thesis::MAX_TDMA_SLOTS;
        if agent >= crtp::thesis::MAX_AGENTS || !slot_ok {
            return Err(SessionError::InvalidArgument(
                "agent must be 0-15 and the TDMA slot 0-15".into(),
            ));
        }
        let ok = p.step_h.is_finite()
            && p.step_h > 0.0
            && [p.k1, p.k2, p.k3]
                .iter()
                .all(|k| k.is_finite() && *k >= 0.0);
        if !ok {
            return Err(SessionError::InvalidArgument(
                "step_h > 0 and finite gains ≥ 0".into(),
            ));
        }
        self.op(Op::Localization(agent, p)).await
    }

    /// Ask the firmware which controller is active (port 10 ch 0 type query).
    pub async fn query_controller(&self) -> Result<crtp::thesis::ControllerType, SessionError> {
        use crtp::thesis::Controller;
        match self.query(&Controller::TypeQuery {}).await? {
            Message::Controller(Controller::TypeReply { controller }) => Ok(controller),
            m => Err(SessionError::FailedPrecondition(format!(
                "unexpected reply to the controller type query: {m:?}"
            ))),
        }
    }

    /// Ask the firmware for its computation: type, whether it runs, its rate (port 11 ch 0).
    pub async fn query_computation(
        &self,
    ) -> Result<(crtp::thesis::ComputationType, bool, u16), SessionError> {
        use crtp::thesis::Computation;
        match self.query(&Computation::TypeQuery {}).await? {
            Message::Computation(Computation::TypeReply {
                computation,
                enabled,
                rate_hz,
            }) => Ok((computation, enabled, rate_hz)),
            m => Err(SessionError::FailedPrecondition(format!(
                "unexpected reply to the computation type query: {m:?}"
            ))),
        }
    }

    /// A request whose reply echoes its first payload byte, decoded.
    async fn query<S: crtp::message::Service>(&self, m: &S) -> Result<Message, SessionError> {
        let raw = m
            .to_raw()
            .map_err(|e| SessionError::InvalidArgument(e.to_string()))?;
        let packet: Vec<u8> = raw.to_bytes().iter().copied().collect();
        let matcher = ReplyMatcher::echo_prefix(&packet, 1)
            .ok_or_else(|| SessionError::InvalidArgument("empty request".into()))?;
        let reply = self
            .scheduler
            .request(self.id, &packet, matcher, RequestOptions::default())
            .await
            .map_err(|e| SessionError::Unavailable(e.to_string()))?;
        Message::decode(Direction::Downlink, &reply)
            .map_err(|e| SessionError::FailedPrecondition(format!("undecodable reply: {e}")))
    }

    pub async fn land(&self) -> Result<(), SessionError> {
        self.op(Op::Land).await
    }

    /// Whether a takeoff to `height_m` would be accepted now (the session core's own checks),
    /// commanding nothing.
    pub async fn check_takeoff_to(&self, height_m: f32) -> Result<(), SessionError> {
        self.op(Op::CheckTakeoffTo(height_m)).await
    }

    /// Fly a straight line to a goal over a duration (the session core interpolates it).
    pub async fn fly_to(&self, g: GoTo) -> Result<(), SessionError> {
        self.op(Op::FlyTo(g)).await
    }

    /// One setpoint of a stream; without a next one within
    /// [`SETPOINT_TIMEOUT`](super::SETPOINT_TIMEOUT) the vehicle is held.
    pub async fn stream_setpoint(&self, sp: StreamSetpoint) -> Result<(), SessionError> {
        self.op(Op::Stream(sp)).await
    }

    /// The stream driving this vehicle ended; `failed`: hold it now.
    pub async fn end_stream(&self, failed: bool) -> Result<(), SessionError> {
        self.op(Op::StreamEnd { failed }).await
    }

    /// A lease covering this vehicle ended: stop its motion and hold or land it.
    /// A gateway client will fly the vehicle through the stock commanders
    /// (`core/pilot.rs`): refused unless it is on the ground under no flight of radiod's.
    pub async fn pilot_begin(&self) -> Result<(), SessionError> {
        self.op(Op::PilotBegin).await
    }

    /// What the gateway client's latest moving packet asks for.
    pub async fn pilot_intent(&self, intent: PilotIntent) -> Result<(), SessionError> {
        self.op(Op::PilotIntent(intent)).await
    }

    pub async fn end_lease(&self, end: LeaseEnd) -> Result<(), SessionError> {
        self.op(Op::LeaseEnd(end)).await
    }

    /// NED metres (local coordinates while the local frame is on) and radians.
    pub async fn go_to(&self, pos_m: [f32; 3], yaw_rad: f32) -> Result<(), SessionError> {
        self.op(Op::GoTo { pos_m, yaw_rad }).await
    }

    pub async fn hover(&self) -> Result<(), SessionError> {
        self.op(Op::Hover).await
    }

    /// Keep the current setpoint ([`SessionCore::hold`]).
    pub async fn hold(&self) -> Result<(), SessionError> {
        self.op(Op::Hold).await
    }

    pub async fn set_local_frame(&self, on: bool) -> Result<(), SessionError> {
        self.op(Op::LocalFrame(on)).await
    }

    pub async fn set_pid_gains(&self, index: PidIndex, g: PidGains) -> Result<(), SessionError> {
        let finite = [g.kp, g.ki, g.kd, g.i_limit].iter().all(|v| v.is_finite());
        if !finite || g.i_limit < 0.0 {
            return Err(SessionError::InvalidArgument(
                "gains must be finite and i_limit ≥ 0".into(),
            ));
        }
        self.op(Op::PidGains(index, g)).await
    }

    pub async fn select_controller(&self, kind: ControllerKind) -> Result<(), SessionError> {
        self.op(Op::SelectController(kind)).await
    }

    pub async fn set_thrust_controller(&self, enable: bool) -> Result<(), SessionError> {
        self.op(Op::ThrustController(enable)).await
    }

    pub async fn set_computation_enabled(&self, enable: bool) -> Result<(), SessionError> {
        self.op(Op::ComputationEnabled(enable)).await
    }

    pub async fn set_computation_rate(&self, rate_hz: u16) -> Result<(), SessionError> {
        if !crtp::thesis::RATE_HZ.contains(&rate_hz) {
            return Err(SessionError::InvalidArgument(format!(
                "rate {rate_hz} Hz is outside 1–1000"
            )));
        }
        self.op(Op::ComputationRate(rate_hz)).await
    }

    /// Port 11 ch 2 opcode 3: how the localization's state goes on the wire.
    pub async fn set_computation_encoding(
        &self,
        encoding: crtp::thesis::StateEncoding,
    ) -> Result<(), SessionError> {
        if let crtp::thesis::StateEncoding::I16 { scale_exp } = encoding {
            if !crtp::thesis::SCALE_EXP.contains(&scale_exp) {
                return Err(SessionError::InvalidArgument(format!(
                    "scale_exp {scale_exp} is outside -24..=8"
                )));
            }
        }
        self.op(Op::ComputationEncoding(encoding)).await
    }

    /// Port 11 ch 2 opcode 4: the localization's bias estimation. The setting comes from
    /// [`crate::config::BiasSetting::new`], so it is in range; it takes effect from the next
    /// step, and the hold counts from the last enable.
    pub async fn set_bias_estimation(
        &self,
        bias: crate::config::BiasSetting,
    ) -> Result<(), SessionError> {
        self.op(Op::Bias(bias)).await
    }

    pub async fn set_computation_params(&self, p: LocalizationParams) -> Result<(), SessionError> {
        let ok = p.step_h.is_finite()
            && p.step_h > 0.0
            && [p.k1, p.k2, p.k3]
                .iter()
                .all(|k| k.is_finite() && *k >= 0.0);
        if !ok {
            return Err(SessionError::InvalidArgument(
                "step_h > 0 and finite gains ≥ 0".into(),
            ));
        }
        self.op(Op::ComputationParams(p)).await
    }

    /// Emergency stop: goes to the scheduler's estop flag first (never queued), then the
    /// session moves to `Emergency`. Never blocks.
    pub fn emergency_stop(&self) {
        self.scheduler.emergency_stop(EstopTarget::One(self.id));
        self.estop.send_replace(true);
    }

    /// The latest mocap pose (global NED, stamped on the scheduler's clock). Latest wins.
    pub fn set_pose(&self, p: Position) {
        self.pose.send_replace(Some(p));
    }

    pub fn status(&self) -> watch::Receiver<SessionStatus> {
        self.status.clone()
    }

    /// Log samples, console lines and computation packets from now on (module docs: a
    /// lagging subscriber loses the oldest).
    pub fn subscribe(&self) -> broadcast::Receiver<CfEvent> {
        self.events.subscribe()
    }

    /// The scheduler that carries this Crazyflie, for request/response work of its own
    /// (parameters, log TOC) that the session does not need to know about.
    pub fn scheduler(&self) -> &SchedulerHandle {
        &self.scheduler
    }

    /// The last [`CONSOLE_BACKLOG`] console lines, oldest first, with their arrival time: kept
    /// from the session's start, so a reader that comes late still sees the boot banner.
    pub fn console_backlog(&self) -> Vec<(std::time::SystemTime, String)> {
        self.console_backlog
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
            .iter()
            .cloned()
            .collect()
    }

    /// What the last successful startup learnt: protocol version, log and param TOCs, the
    /// log blocks it created. `None` before the first one.
    pub fn init_report(&self) -> Option<Arc<InitReport>> {
        self.report.borrow().clone()
    }

    pub fn state(&self) -> SessionState {
        self.status.borrow().state
    }

    /// Wait until the state satisfies `f`.
    pub async fn wait_for(&self, f: impl Fn(SessionState) -> bool) -> SessionState {
        let mut rx = self.status.clone();
        loop {
            let s = rx.borrow_and_update().state;
            if f(s) {
                return s;
            }
            if rx.changed().await.is_err() {
                return rx.borrow().state;
            }
        }
    }
}

/// The session task.
#[derive(Debug)]
pub struct Session {
    config: SessionConfig,
    core: SessionCore,
    scheduler: SchedulerHandle,
    downlink: DownlinkReceiver,
    ops: mpsc::Receiver<(Op, Reply)>,
    pose: watch::Receiver<Option<Position>>,
    estop: watch::Receiver<bool>,
    status: watch::Sender<SessionStatus>,
    internal_tx: mpsc::Sender<Internal>,
    internal_rx: mpsc::Receiver<Internal>,
    progress: watch::Sender<InitStage>,
    progress_rx: watch::Receiver<InitStage>,
    init: Option<JoinHandle<()>>,
    init_running: bool,
    published: SessionStatus,
    link_up: bool,
    backoff: Duration,
    /// Do not start the next startup before this (scheduler clock).
    init_not_before: Duration,
    connecting_since: Duration,
    blocks: BTreeMap<u8, BlockLayout>,
    events: broadcast::Sender<CfEvent>,
    report: watch::Sender<Option<Arc<InitReport>>>,
    /// A console line being assembled.
    console: String,
    console_backlog: ConsoleBacklog,
    downlink_window: (Duration, u32),
    /// Start of the retry window and the Safelink resends and acks counted by then.
    retry_window: (Duration, u64, u64),
    /// Start of the ack-rate window and the transfer and ack counts then.
    ack_window: (Duration, u64, u64),
    next_echo: Duration,
    echo_in_flight: bool,
    /// The latest sample of the health block: its arrival and the firmware's log timestamp.
    /// Kept across startups: the next startup's first sample is compared with it.
    health_last: Option<(Duration, u32)>,
    /// The health block exists since the last startup, so its silence means something.
    health_live: bool,
    /// What the silence watch counts from: the latest health sample since the last startup
    /// ended, or that end itself. Not the startup's first sample: the log blocks, the
    /// controller and the computation steps that follow it take their time, and a sample that
    /// old at the startup's end would make a healthy link look silent at once.
    health_heard: Duration,
}

impl Session {
    /// Add the Crazyflie to its scheduler and start its task.
    pub async fn spawn(
        config: SessionConfig,
        scheduler: SchedulerHandle,
        shutdown: CancellationToken,
    ) -> Result<SessionHandle, SessionError> {
        let downlink = scheduler
            .add_cf(config.id, config.cf)
            .await
            .map_err(|e| SessionError::Unavailable(e.to_string()))?;
        let (ops_tx, ops) = mpsc::channel(config.command_capacity.max(1));
        let (pose_tx, pose) = watch::channel(None);
        let (estop_tx, estop) = watch::channel(false);
        let (status, status_rx) = watch::channel(SessionStatus::default());
        let (internal_tx, internal_rx) = mpsc::channel(INTERNAL_CAPACITY);
        let (progress, progress_rx) = watch::channel(InitStage::default());
        let (events, _) = broadcast::channel(EVENT_CAPACITY);
        let (report, report_rx) = watch::channel(None);
        let console_backlog = ConsoleBacklog::default();
        let now = scheduler.now();
        let handle = SessionHandle {
            name: config.name.as_str().into(),
            id: config.id,
            ops: ops_tx,
            pose: Arc::new(pose_tx),
            estop: Arc::new(estop_tx),
            scheduler: scheduler.clone(),
            status: status_rx,
            events: events.clone(),
            report: report_rx,
            console_backlog: Arc::clone(&console_backlog),
        };
        let session = Session {
            core: SessionCore::new(config.core.clone()),
            backoff: config.backoff_min,
            config,
            scheduler,
            downlink,
            ops,
            pose,
            estop,
            status,
            internal_tx,
            internal_rx,
            progress,
            progress_rx,
            init: None,
            init_running: false,
            published: SessionStatus::default(),
            link_up: false,
            init_not_before: now,
            connecting_since: now,
            blocks: BTreeMap::new(),
            events,
            report,
            console: String::new(),
            console_backlog,
            downlink_window: (now, 0),
            retry_window: (now, 0, 0),
            ack_window: (now, 0, 0),
            next_echo: now,
            echo_in_flight: false,
            health_last: None,
            health_live: false,
            health_heard: Duration::ZERO,
        };
        tokio::spawn(session.run(shutdown));
        Ok(handle)
    }

    async fn run(mut self, shutdown: CancellationToken) {
        let mut tick = tokio::time::interval(self.config.tick);
        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        let mut stats = self.scheduler.stats();
        // A closed watch answers `changed()` at once, every time: its branch is switched off
        // when it closes, or the loop would spin (and, under a paused clock, stop time).
        let mut stats_open = true;
        let mut estop_open = true;
        loop {
            tokio::select! {
                biased;
                _ = shutdown.cancelled() => break,
                r = self.estop.changed(), if estop_open => {
                    if r.is_err() {
                        estop_open = false;
                    } else if *self.estop.borrow_and_update() {
                        let now = self.scheduler.now();
                        self.core.emergency_stop(now);
                    }
                }
                Some(msg) = self.internal_rx.recv() => self.handle_internal(msg),
                r = self.pose.changed() => {
                    if r.is_err() {
                        // Every handle is gone: nobody can command this CF any more.
                        break;
                    }
                    let p = *self.pose.borrow_and_update();
                    if let Some(p) = p {
                        let now = self.scheduler.now();
                        self.core.handle_event(now, Event::Pose(p));
                    }
                }
                op = self.ops.recv() => match op {
                    Some((op, reply)) => self.handle_op(op, reply),
                    None => break,
                },
                r = stats.changed(), if stats_open => {
                    if r.is_err() {
                        // The scheduler stopped: the link is gone for good.
                        stats_open = false;
                        self.link_changed(false);
                    } else {
                        let up = stats
                            .borrow_and_update()
                            .cfs
                            .get(&self.config.id)
                            .and_then(|c| c.link_state)
                            .is_some_and(|s| matches!(s, LinkState::Connected));
                        self.link_changed(up);
                        self.update_health(&stats);
                    }
                }
                Some(packet) = self.downlink.recv() => self.handle_downlink(&packet),
                _ = tick.tick() => self.on_tick(),
            }
            self.execute();
            self.publish();
        }
        if let Some(h) = self.init.take() {
            h.abort();
        }
        let _ = self.scheduler.clear_setpoint(self.config.id);
    }

    fn startup(&self) -> Startup {
        Startup {
            scheduler: self.scheduler.clone(),
            id: self.config.id,
            crazyflie: self.config.crazyflie.clone(),
            cache: self.config.toc_cache.clone(),
            options: self.config.request,
            progress: self.progress.clone(),
        }
    }

    fn grow_backoff(&mut self, now: Duration) {
        self.init_not_before = now + self.backoff;
        self.backoff = (self.backoff * 2).min(self.config.backoff_max);
    }

    fn link_changed(&mut self, up: bool) {
        if up == self.link_up {
            return;
        }
        self.link_up = up;
        let now = self.scheduler.now();
        if up {
            tracing::info!(cf = %self.config.name, "link up");
            return;
        }
        tracing::info!(cf = %self.config.name, state = ?self.core.state(), "link down");
        self.health_live = false;
        if let Some(h) = self.init.take() {
            h.abort();
        }
        self.init_running = false;
        if !matches!(
            self.core.state(),
            SessionState::Connecting | SessionState::Lost | SessionState::Emergency
        ) {
            self.core.handle_event(now, Event::LinkLost);
            self.grow_backoff(now);
        }
    }

    fn on_tick(&mut self) {
        let now = self.scheduler.now();
        // Downlink also arrives here in case a wake-up was missed; the ring is bounded.
        while let Some(p) = self.downlink.try_recv() {
            self.handle_downlink(&p);
        }
        self.core.handle_event(now, Event::Tick);
        self.check_firmware_silence(now);
        let state = self.core.state();
        if state == SessionState::Connecting
            && now.saturating_sub(self.connecting_since) >= self.config.connect_timeout
        {
            tracing::warn!(cf = %self.config.name, "no link: lost");
            self.core.handle_event(now, Event::LinkLost);
            self.grow_backoff(now);
        }
        if self.link_up
            && !self.init_running
            && matches!(state, SessionState::Connecting | SessionState::Lost)
            && now >= self.init_not_before
        {
            self.start_init();
        }
        self.maybe_echo(now);
    }

    /// No health sample for [`SessionConfig::firmware_silence`] since the last one (or since the
    /// startup ended) while the link reads up (module docs): the link is not to be trusted any
    /// more. Lost (the core stops the setpoint stream), the
    /// scheduler starts the link afresh, and the startup runs again after the backoff.
    fn check_firmware_silence(&mut self, now: Duration) {
        if !self.health_live || !self.link_up || !started(self.core.state()) {
            return;
        }
        let silent = now.saturating_sub(self.health_heard);
        if silent < self.config.firmware_silence {
            return;
        }
        tracing::warn!(cf = %self.config.name, state = ?self.core.state(), ?silent,
            "no firmware report although the link is up (a reboot?): restarting the link");
        self.health_live = false;
        self.published.report_losses = self.published.report_losses.saturating_add(1);
        self.core.handle_event(now, Event::LinkLost);
        if let Err(e) = self.scheduler.restart_link(self.config.id) {
            tracing::warn!(cf = %self.config.name, %e, "link restart refused");
        }
        self.grow_backoff(now);
    }

    fn start_init(&mut self) {
        let now = self.scheduler.now();
        self.core.handle_event(now, Event::Connected);
        self.init_running = true;
        self.published.init_attempts += 1;
        let s = self.startup();
        let tx = self.internal_tx.clone();
        self.init = Some(tokio::spawn(async move {
            let r = s.run().await;
            // The loop always has room for this one: one startup at a time.
            let _ = tx.send(Internal::Init(r)).await;
        }));
    }

    fn handle_internal(&mut self, msg: Internal) {
        let now = self.scheduler.now();
        match msg {
            Internal::Init(r) => {
                self.init = None;
                self.init_running = false;
                match r {
                    Ok(report) => {
                        tracing::info!(cf = %self.config.name, version = report.protocol_version,
                            log_cached = report.log_toc_cached, param_cached = report.param_toc_cached, "ready");
                        self.published.protocol_version = Some(report.protocol_version);
                        self.core.set_protocol_version(report.protocol_version);
                        self.published.toc_cached =
                            Some((report.log_toc_cached, report.param_toc_cached));
                        self.published.last_error = None;
                        self.blocks = report
                            .blocks
                            .iter()
                            .map(|b| (b.block_id, b.clone()))
                            .collect();
                        // A vehicle found airborne kept its controller as it was.
                        let airborne = report.firmware.is_some_and(|f| f.airborne());
                        self.published.configured = if airborne {
                            Configured::default()
                        } else {
                            Configured::from_startup(&self.config.crazyflie)
                        };
                        if let Some(fw) = report.firmware {
                            self.core.handle_event(now, Event::Firmware(fw));
                        }
                        if let Some(clock) = report.firmware_clock {
                            let restarted = self
                                .health_last
                                .and_then(|last| firmware_restarted(last, clock));
                            if restarted == Some(true) {
                                tracing::warn!(cf = %self.config.name, last = ?self.health_last,
                                    ?clock, "the firmware's clock went back: it rebooted");
                                self.published.reboots = self.published.reboots.saturating_add(1);
                                self.core.handle_event(now, Event::Rebooted);
                            }
                            self.health_last = Some(clock);
                        }
                        self.health_live = report.firmware_clock.is_some();
                        self.health_heard = now;
                        self.report.send_replace(Some(Arc::new(report)));
                        self.backoff = self.config.backoff_min;
                        self.core.handle_event(now, Event::Initialized);
                    }
                    Err(e) => {
                        tracing::warn!(cf = %self.config.name, %e, "startup failed");
                        self.published.last_error = Some(e.to_string());
                        self.core.handle_event(now, Event::InitFailed);
                        self.connecting_since = now;
                        self.grow_backoff(now);
                    }
                }
            }
            Internal::ThrustControl { enable, ok } => {
                if ok {
                    self.published
                        .configured
                        .apply(ConfigChange::Thrust(enable));
                }
                self.core
                    .handle_event(now, Event::ThrustControlDone { enable, ok });
            }
            Internal::Echo(rtt) => {
                self.echo_in_flight = false;
                self.published.health.latency = Some(rtt);
            }
            Internal::Configured {
                change,
                result,
                reply,
            } => {
                if let (Some(c), Ok(())) = (change, &result) {
                    self.published.configured.apply(c);
                    // Published before the caller hears back, so its next status read sees it.
                    self.publish();
                }
                let _ = reply.send(result);
            }
        }
    }

    fn connected(&self) -> Result<(), SessionError> {
        match self.core.state() {
            SessionState::Initializing => Err(SessionError::FailedPrecondition(
                "startup is still running".into(),
            )),
            SessionState::Connecting | SessionState::Lost => Err(SessionError::Unavailable(
                format!("{} is {:?}", self.config.name, self.core.state()),
            )),
            SessionState::Emergency => {
                Err(SessionError::FailedPrecondition("emergency-stopped".into()))
            }
            _ => Ok(()),
        }
    }

    fn handle_op(&mut self, op: Op, reply: Reply) {
        let now = self.scheduler.now();
        let r = match op {
            Op::Takeoff => self.core.takeoff(now),
            Op::TakeoffTo(h) => self.core.takeoff_to(now, h),
            Op::CheckTakeoffTo(h) => self.core.check_takeoff_to(now, h),
            Op::Land => self.core.land(now),
            Op::GoTo { pos_m, yaw_rad } => self.core.go_to(now, pos_m, yaw_rad),
            Op::FlyTo(g) => self.core.fly_to(now, g),
            Op::Stream(sp) => self.core.stream_setpoint(now, sp),
            Op::StreamEnd { failed } => {
                self.core.end_stream(now, failed);
                Ok(())
            }
            Op::LeaseEnd(end) => self.core.end_lease(now, end),
            Op::PilotBegin => self.core.pilot_begin(now),
            Op::PilotIntent(i) => {
                self.core.pilot_intent(now, i);
                Ok(())
            }
            Op::LocalOrigin(o) => self.core.set_local_origin(now, o),
            Op::Hover => self.core.hover(now),
            Op::Hold => self.core.hold(now),
            Op::LocalFrame(on) => self.core.set_local_frame(now, on),
            op => {
                if let Err(e) = self.connected() {
                    let _ = reply.send(Err(e));
                    return;
                }
                if self.config.crazyflie.firmware != FirmwareKind::Thesis {
                    let _ = reply.send(Err(SessionError::FailedPrecondition(
                        "ports 10 and 11 need the thesis firmware".into(),
                    )));
                    return;
                }
                let s = self.startup();
                let agent = self.config.crazyflie.agent;
                let change = match &op {
                    Op::SelectController(k) => Some(ConfigChange::Controller(*k)),
                    Op::ThrustController(on) => Some(ConfigChange::Thrust(*on)),
                    Op::ComputationEnabled(on) => Some(ConfigChange::ComputationEnabled(*on)),
                    Op::ComputationRate(hz) => Some(ConfigChange::ComputationRate(*hz)),
                    Op::ComputationEncoding(e) => Some(ConfigChange::ComputationEncoding(*e)),
                    Op::Bias(b) => Some(ConfigChange::Bias(*b)),
                    Op::ComputationParams(p) => agent.map(|a| ConfigChange::Localization(a, *p)),
                    Op::Localization(a, p) => Some(ConfigChange::Localization(*a, *p)),
                    _ => None,
                };
                let internal = self.internal_tx.clone();
                let health_block = self
                    .blocks
                    .values()
                    .find(|b| b.name == startup::HEALTH_BLOCK)
                    .map(|b| b.block_id);
                tokio::spawn(async move {
                    let r = match op {
                        Op::PidGains(i, g) => startup::set_pid_gains(&s, i, g).await,
                        Op::SelectController(k) => startup::select_controller(&s, k).await,
                        Op::ThrustController(on) => startup::set_thrust_controller(&s, on).await,
                        Op::ComputationEnabled(on) => {
                            startup::set_computation_enabled(&s, on).await
                        }
                        Op::ComputationRate(hz) => startup::set_computation_rate(&s, hz).await,
                        Op::ComputationEncoding(e) => {
                            startup::set_computation_encoding(&s, e, health_block).await
                        }
                        Op::Bias(b) => startup::set_bias_estimation(&s, b).await,
                        Op::ComputationParams(p) => match agent {
                            Some(a) => startup::send_localization_params(&s, a, p).await,
                            None => Err(InitError::Config {
                                step: "computation params",
                                reason: "this Crazyflie has no agent number".into(),
                            }),
                        },
                        Op::SgsfGains(k) => startup::set_sgsf_gains(&s, &k).await,
                        Op::Localization(a, p) => startup::send_localization_params(&s, a, p).await,
                        _ => Ok(()),
                    };
                    let result = r.map_err(init_to_session);
                    // The loop records the change and answers; it always drains this queue.
                    if let Err(mpsc::error::SendError(Internal::Configured {
                        result, reply, ..
                    })) = internal
                        .send(Internal::Configured {
                            change,
                            result,
                            reply,
                        })
                        .await
                    {
                        let _ = reply.send(result);
                    }
                });
                return;
            }
        };
        // The caller may have given up waiting; the operation happened anyway.
        let _ = reply.send(r);
    }

    /// Carry out what the core asked for.
    fn execute(&mut self) {
        let id = self.config.id;
        while let Some(c) = self.core.poll_command() {
            let r = match c {
                Command::SetPosition(p) => self.scheduler.set_position(id, p),
                Command::SetSetpoint(bytes) => self.scheduler.set_setpoint(id, &bytes),
                Command::SendOnly(bytes) => self.scheduler.send_only(id, &bytes),
                Command::ClearSetpoint => self.scheduler.clear_setpoint(id),
                Command::EmergencyStop => {
                    // Possibly a second time (the handle already sent one): harmless.
                    self.scheduler.emergency_stop(EstopTarget::One(id));
                    Ok(())
                }
                Command::ThrustControl { enable } => {
                    if self.config.crazyflie.firmware == FirmwareKind::Thesis {
                        let s = self.startup();
                        let tx = self.internal_tx.clone();
                        tokio::spawn(async move {
                            let ok = startup::set_thrust_controller(&s, enable).await.is_ok();
                            if tx.try_send(Internal::ThrustControl { enable, ok }).is_err() {
                                tracing::warn!(enable, "thrust-control result dropped");
                            }
                        });
                    }
                    Ok(())
                }
            };
            if let Err(e) = r {
                tracing::warn!(cf = %self.config.name, %e, "scheduler refused a command");
            }
        }
    }

    fn handle_downlink(&mut self, packet: &[u8]) {
        self.downlink_window.1 = self.downlink_window.1.saturating_add(1);
        let at = self.scheduler.now();
        let Some((&header, payload)) = packet.split_first() else {
            return;
        };
        let header = crtp::Header::from_byte(header);
        match (header.port, header.channel) {
            (Port::LOG, Channel::C2) => {
                let Some(values) = startup::decode_block(&self.blocks, packet) else {
                    if let Ok(Message::Log(Log::Data {
                        block_id,
                        timestamp_ms,
                        values,
                    })) = Message::decode(Direction::Downlink, packet)
                    {
                        if !self.blocks.contains_key(&block_id) {
                            let _ = self.events.send(CfEvent::LogRaw {
                                block_id,
                                timestamp_ms,
                                at,
                                data: values.to_vec(),
                            });
                        }
                    }
                    return;
                };
                let (block, timestamp_ms) = match Message::decode(Direction::Downlink, packet) {
                    Ok(Message::Log(Log::Data {
                        block_id,
                        timestamp_ms,
                        ..
                    })) => (
                        self.blocks
                            .get(&block_id)
                            .map(|b| b.name.clone())
                            .unwrap_or_default(),
                        timestamp_ms,
                    ),
                    _ => return,
                };
                // Only once the startup that made the block is over: until then the startup's
                // own first sample is the one to compare with the last before (a reboot's
                // samples would otherwise hide it).
                if block == startup::HEALTH_BLOCK && self.health_live {
                    self.health_last = Some((at, timestamp_ms));
                    self.health_heard = at;
                }
                self.log_sample(at, block, timestamp_ms, values);
            }
            (Port::CONSOLE, _) => self.console_text(at, payload),
            (Port::COMPUTATION, Channel::C1 | Channel::C3) => {
                // A telemetry record (port 11 opcode 5) is the health block's sample: it goes
                // where a log sample of that block goes, and the state it rode on goes on as
                // a plain compact state. Only the silence clock hears it: the reboot check
                // compares log block timestamps, and the core's clock may differ from the log
                // task's (the simulator's does).
                let split = (header.channel == Channel::C3)
                    .then(|| crtp::thesis::split_telemetry(packet))
                    .flatten();
                let mut packet = packet.to_vec();
                if let Some(sp) = split {
                    if self.health_live {
                        self.health_heard = at;
                    }
                    let values = sp
                        .telemetry
                        .health_values()
                        .iter()
                        .map(|(n, v)| ((*n).to_owned(), *v))
                        .collect();
                    self.log_sample(
                        at,
                        startup::HEALTH_BLOCK.to_owned(),
                        sp.telemetry.timestamp_ms,
                        values,
                    );
                    match sp.state {
                        Some(state) => packet = state.to_vec(),
                        None => return,
                    }
                }
                let _ = self.events.send(CfEvent::Computation { at, packet });
            }
            (Port::HIGH_LEVEL, _) => {
                let _ = self.events.send(CfEvent::HighLevelReply {
                    at,
                    packet: packet.to_vec(),
                });
            }
            _ => {}
        }
    }

    /// One decoded sample of a log block, or a telemetry record as the health block's: the
    /// firmware state and the battery to the core, the sample to the subscribers.
    fn log_sample(
        &mut self,
        at: Duration,
        block: String,
        timestamp_ms: u32,
        values: Vec<(String, f64)>,
    ) {
        if let Some(fw) = startup::firmware_state(&values) {
            self.core.handle_event(at, Event::Firmware(fw));
        }
        for (name, v) in &values {
            match name.as_str() {
                "pm.vbat" => {
                    let volts = *v as f32;
                    self.published.battery_v = Some(volts);
                    let now = self.scheduler.now();
                    self.core.handle_event(now, Event::Battery { volts });
                }
                // An i8 in the block: the cast cannot truncate.
                "pm.state" => self.published.pm_state = Some(*v as i8),
                _ => {}
            }
        }
        let _ = self.events.send(CfEvent::Log {
            block,
            timestamp_ms,
            at,
            values,
        });
    }

    /// Console text arrives in fragments; complete lines go out one by one.
    fn console_text(&mut self, at: Duration, text: &[u8]) {
        for ch in String::from_utf8_lossy(text).chars() {
            if ch == '\n' || self.console.len() >= CONSOLE_LINE_MAX {
                let line = std::mem::take(&mut self.console);
                {
                    let mut b = self
                        .console_backlog
                        .lock()
                        .unwrap_or_else(std::sync::PoisonError::into_inner);
                    if b.len() >= CONSOLE_BACKLOG {
                        b.pop_front();
                    }
                    b.push_back((std::time::SystemTime::now(), line.clone()));
                }
                let _ = self.events.send(CfEvent::Console { at, line });
                if ch == '\n' {
                    continue;
                }
            }
            if ch != '\r' {
                self.console.push(ch);
            }
        }
    }

    fn update_health(&mut self, stats: &watch::Receiver<crate::scheduler::SchedulerStats>) {
        let now = self.scheduler.now();
        let s = stats.borrow();
        let h = &mut self.published.health;
        h.link_up = self.link_up;
        h.radio_unplugged = s.radio.unplugged;
        if let Some(c) = s.cfs.get(&self.config.id) {
            let l = &c.link;
            // Over the last full second, as LinkHealth.ack_rate promises: a rate since the
            // start would hide a link that has just gone bad behind its good past.
            let (since, transfers, acks) = self.ack_window;
            if now.saturating_sub(since) >= Duration::from_secs(1) {
                let n = l.transfers.saturating_sub(transfers);
                let a = l.acks.saturating_sub(acks);
                h.ack_rate = (n > 0).then(|| a as f32 / n as f32);
                self.ack_window = (now, l.transfers, l.acks);
            }
            h.retries = l.retries;
            h.link_quality = l.link_quality;
            // The dongle's reading of the ack first; else the nRF's `null 01 rssi` reports.
            h.rssi_dbm = c.ack_rssi_dbm.or(l.rssi_dbm);
            h.request_timeouts = c.request_timeouts;
            h.downlink_dropped = c.downlink_dropped;
            let (since, resends, acks) = self.retry_window;
            if now.saturating_sub(since) >= Duration::from_secs(1) {
                let acked = l.acks.saturating_sub(acks);
                let resent = l.resends.saturating_sub(resends);
                h.retries_per_packet = (acked > 0).then(|| resent as f32 / acked as f32);
                self.retry_window = (now, l.resends, l.acks);
            }
        }
        let (since, n) = self.downlink_window;
        let dt = now.saturating_sub(since);
        if dt >= Duration::from_secs(1) {
            h.downlink_hz = n as f32 / dt.as_secs_f32();
            self.downlink_window = (now, 0);
        }
    }

    fn maybe_echo(&mut self, now: Duration) {
        let Some(every) = self.config.echo_interval else {
            return;
        };
        if self.echo_in_flight || now < self.next_echo || !started(self.core.state()) {
            return;
        }
        self.next_echo = now + every;
        self.echo_in_flight = true;
        let sched = self.scheduler.clone();
        let id = self.config.id;
        let tx = self.internal_tx.clone();
        let stamp = (now.as_micros() as u64).to_le_bytes();
        tokio::spawn(async move {
            let mut packet = vec![0xF0];
            packet.extend(stamp);
            let start = sched.now();
            let opts = RequestOptions {
                timeout: Duration::from_millis(200),
                retries: 0,
            };
            let Some(m) = ReplyMatcher::echo_prefix(&packet, 8) else {
                return;
            };
            let rtt = match sched.request(id, &packet, m, opts).await {
                Ok(_) => sched.now().saturating_sub(start),
                // A lost echo still ends the probe; report the timeout as the latency bound.
                Err(_) => opts.timeout,
            };
            let _ = tx.try_send(Internal::Echo(rtt));
        });
    }

    fn publish(&mut self) {
        let now = self.scheduler.now();
        let c = self.core.status();
        let p = &mut self.published;
        p.state = c.state;
        p.pose = c.pose;
        p.setpoint = c.setpoint;
        p.local_origin = c.local_origin;
        p.takeoff_step = c.takeoff_step;
        p.motion = c.motion;
        p.mocap_age = self.core.mocap_age(now);
        p.poses_accepted = c.poses_accepted;
        p.fault = c.fault;
        p.firmware = c.firmware;
        p.reason = c.reason;
        p.piloted = c.piloted;
        p.taken_over = c.taken_over;
        p.mocap_stale = p
            .mocap_age
            .is_some_and(|a| a > self.config.core.mocap_stale);
        p.init_stage = if c.state == SessionState::Initializing {
            Some(*self.progress_rx.borrow())
        } else {
            None
        };
        p.health.link_up = self.link_up;
        let next = p.clone();
        self.status.send_if_modified(|s| {
            if *s == next {
                false
            } else {
                *s = next;
                true
            }
        });
    }
}

fn init_to_session(e: InitError) -> SessionError {
    use crate::scheduler::RequestError as R;
    match e {
        InitError::Request {
            source: R::LinkLost | R::Timeout { .. } | R::Shutdown | R::Removed,
            ..
        } => SessionError::Unavailable(e.to_string()),
        InitError::Request { .. } | InitError::Config { .. } => {
            SessionError::InvalidArgument(e.to_string())
        }
        InitError::Status { .. } | InitError::BadReply { .. } | InitError::ProtocolTooOld(_) => {
            SessionError::FailedPrecondition(e.to_string())
        }
    }
}

/// Past the startup and not lost: the states in which the session watches its Crazyflie's
/// health report and echoes its link.
fn started(state: SessionState) -> bool {
    matches!(
        state,
        SessionState::Ready
            | SessionState::TakingOff
            | SessionState::Flying
            | SessionState::Landing
            | SessionState::Landed
    )
}
