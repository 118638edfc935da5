//! What the recorder records: one plain struct per kind of event, gathered in [`Event`].
//!
//! These are radiod's view of what happened, not wire formats: the recorder maps each to an
//! MCAP channel and a protobuf message (see [`encode`](super::encode::encode)). Values are
//! kept exactly as radiod saw them; nothing here validates or clamps, because a recording that
//! hides a NaN setpoint is a recording that cannot explain a crash.

use std::collections::BTreeMap;

use crtp::thesis::ControllerType;

pub use super::scene::EdgeRate;

/// Wall-clock time as nanoseconds since the Unix epoch (UTC).
///
/// The recorder never reads a clock: callers stamp each event, so tests and simulated runs
/// produce the same file for the same input.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Default)]
pub struct WallTime {
    /// Nanoseconds since 1970-01-01T00:00:00Z.
    pub unix_ns: u64,
}

impl WallTime {
    /// From nanoseconds since the Unix epoch.
    pub const fn from_unix_ns(unix_ns: u64) -> Self {
        Self { unix_ns }
    }

    /// From a [`std::time::SystemTime`]; times before 1970 become the epoch and times past
    /// the year 2554 saturate (`u64` nanoseconds).
    pub fn from_system_time(t: std::time::SystemTime) -> Self {
        let unix_ns = t
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| u64::try_from(d.as_nanos()).unwrap_or(u64::MAX))
            .unwrap_or(0);
        Self { unix_ns }
    }

    /// Whole seconds since the epoch.
    pub const fn unix_secs(self) -> u64 {
        self.unix_ns / 1_000_000_000
    }

    /// The nanoseconds past [`Self::unix_secs`].
    pub const fn subsec_ns(self) -> u32 {
        // The remainder is below 1e9 and fits a u32.
        (self.unix_ns % 1_000_000_000) as u32
    }
}

/// A Crazyflie's pose from motion capture, in the world frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Pose {
    /// The CF's name; also its frame id in `/tf`.
    pub cf: String,
    /// Position, m.
    pub position_m: [f64; 3],
    /// Orientation as a quaternion, scalar last: `[x, y, z, w]`.
    pub orientation: [f64; 4],
}

/// A setpoint radiod sent to a CF.
#[derive(Debug, Clone, PartialEq)]
pub struct SetpointSent {
    /// The CF's name.
    pub cf: String,
    /// Position setpoint, m (the packet's frame).
    pub x_m: f64,
    /// See `x_m`.
    pub y_m: f64,
    /// See `x_m`.
    pub z_m: f64,
    /// Yaw, rad.
    pub yaw_rad: f64,
    /// Base thrust, firmware units.
    pub base_thrust: u16,
    /// The packet's flags byte.
    pub flags: u8,
    /// The controller active when it was sent.
    pub controller: ControllerType,
    /// The CRTP packet as sent, header byte first.
    pub raw_packet: Vec<u8>,
}

/// One sample of a log block.
#[derive(Debug, Clone, PartialEq)]
pub struct LogSample {
    /// The CF's name.
    pub cf: String,
    /// The log block's name.
    pub block: String,
    /// The CF's own timestamp, ms.
    pub firmware_timestamp_ms: u32,
    /// `(variable name, value)`, in block order.
    pub variables: Vec<(String, f64)>,
}

/// Severity of a console line (Foxglove's `Log.Level`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum LogLevel {
    /// Unknown (the Crazyflie console has no levels).
    #[default]
    Unknown,
    /// Debug.
    Debug,
    /// Info.
    Info,
    /// Warning.
    Warning,
    /// Error.
    Error,
    /// Fatal.
    Fatal,
}

/// A line of console text from a CF.
#[derive(Debug, Clone, PartialEq)]
pub struct ConsoleLine {
    /// The CF's name.
    pub cf: String,
    /// Its level, when known.
    pub level: LogLevel,
    /// The text, without the trailing newline.
    pub text: String,
}

/// One PID's gains (port 10 ch 1).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PidGain {
    /// The port-10 PID index (0 = x … 8 = yaw rate).
    pub index: u8,
    /// Proportional gain.
    pub kp: f64,
    /// Integral gain.
    pub ki: f64,
    /// Derivative gain.
    pub kd: f64,
    /// Integrator limit.
    pub i_limit: f64,
}

/// A run of one SGSF gain-matrix row: `K[row][col .. col + values.len()]`.
#[derive(Debug, Clone, PartialEq)]
pub struct SgsfRow {
    /// Row.
    pub row: u8,
    /// First column.
    pub col: u8,
    /// The gains.
    pub values: Vec<f64>,
}

/// A change to a CF's controller configuration.
#[derive(Debug, Clone, PartialEq)]
pub struct ControllerChange {
    /// The CF's name.
    pub cf: String,
    /// The controller selected (or still active).
    pub controller: ControllerType,
    /// PID gains set by this change.
    pub pid_gains: Vec<PidGain>,
    /// SGSF rows set by this change.
    pub sgsf_rows: Vec<SgsfRow>,
    /// The thrust controller's new state, when this change set it.
    pub thrust_controller_enabled: Option<bool>,
}

/// A CF session's state transition.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StateTransition {
    /// The CF's name.
    pub cf: String,
    /// The state left.
    pub from: String,
    /// The state entered.
    pub to: String,
    /// Why.
    pub reason: String,
}

/// A CF's radio link health over the last reporting window.
#[derive(Debug, Clone, PartialEq)]
pub struct RadioHealth {
    /// The CF's name.
    pub cf: String,
    /// Fraction of packets acknowledged, 0..1.
    pub ack_rate: f64,
    /// Retransmissions in the window.
    pub retries: u32,
    /// Received signal strength, when the radio reports it.
    pub rssi_dbm: Option<f64>,
    /// Downlink packets per second.
    pub downlink_rate_hz: f64,
    /// Round-trip latency, ms.
    pub latency_ms: f64,
    /// Age of the newest mocap pose sent, when there is one.
    pub mocap_age_ms: Option<f64>,
}

/// A CF's battery as its own log reports it, once a second.
#[derive(Debug, Clone, PartialEq)]
pub struct Battery {
    /// The CF's name.
    pub cf: String,
    /// `pm.vbat`, volts.
    pub voltage_v: f64,
    /// The stock firmware's `pm.state`, when a log block carries it.
    pub pm_state: Option<i8>,
}

/// The decoded fields of a localization computation packet.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Localization {
    /// The agent whose state this is.
    pub src_agent: u8,
    /// Estimated x, m (NED).
    pub x_hat_m: f64,
    /// Estimated y, m.
    pub y_hat_m: f64,
    /// Estimated z, m.
    pub z_hat_m: f64,
    /// Estimator state alpha.
    pub alpha: f64,
    /// Estimator state beta.
    pub beta: f64,
    /// Estimator state gamma.
    pub gamma: f64,
    /// Measured range, m (for logging only).
    pub range_m: f64,
}

/// A computation packet routed between agents (port 11 ch 1): the thesis's computation log.
#[derive(Debug, Clone, PartialEq)]
pub struct ComputationPacket {
    /// The sending agent.
    pub source_agent: u8,
    /// The agents it is delivered to.
    pub destination_agents: Vec<u8>,
    /// The payload as on the air.
    pub payload: Vec<u8>,
    /// The decoded fields, when the payload is localization data.
    pub localization: Option<Localization>,
}

/// The geofence, as the config's `[geofence]` box says it (world frame, z up), once a second.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Geofence {
    /// The box's lower corner, m.
    pub min_m: [f64; 3],
    /// The box's upper corner, m.
    pub max_m: [f64; 3],
}

/// The computation network over the last second: each edge's traffic, and where its two
/// agents were.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct NetworkScene {
    /// Every edge of the graph, with what it carried over the window.
    pub edges: Vec<EdgeRate>,
    /// Agent → its vehicle's latest pose (the pose frame, NED), for the agents that have one.
    pub positions: BTreeMap<u8, [f64; 3]>,
}

/// Anything the recorder records. Each variant is one MCAP channel per CF (or one global
/// channel for [`Event::Computation`], [`Event::Mark`], [`Event::Geofence`] and
/// [`Event::Network`]); a pose and a setpoint are two.
#[derive(Debug, Clone, PartialEq)]
pub enum Event {
    /// `/cf/<name>/pose`, and a transform on `/tf`.
    Pose(Pose),
    /// `/cf/<name>/setpoint`, and the same as a pose on `/cf/<name>/setpoint_pose`.
    Setpoint(SetpointSent),
    /// `/cf/<name>/log`.
    Log(LogSample),
    /// `/cf/<name>/console`.
    Console(ConsoleLine),
    /// `/cf/<name>/controller`.
    Controller(ControllerChange),
    /// `/cf/<name>/state`.
    State(StateTransition),
    /// `/cf/<name>/radio`.
    Radio(RadioHealth),
    /// `/cf/<name>/battery`.
    Battery(Battery),
    /// `/computation`.
    Computation(ComputationPacket),
    /// `/marks`: a labelled point in the timeline.
    Mark(String),
    /// `/geofence`: the box as a `foxglove.SceneUpdate`.
    Geofence(Geofence),
    /// `/network`: the edges as lines between their agents, a `foxglove.SceneUpdate`.
    Network(NetworkScene),
}

macro_rules! event_from {
    ($($ty:ident => $variant:ident),* $(,)?) => {
        $(impl From<$ty> for Event {
            fn from(e: $ty) -> Self {
                Event::$variant(e)
            }
        })*
    };
}

event_from!(
    Pose => Pose,
    SetpointSent => Setpoint,
    LogSample => Log,
    ConsoleLine => Console,
    ControllerChange => Controller,
    StateTransition => State,
    RadioHealth => Radio,
    Battery => Battery,
    ComputationPacket => Computation,
    Geofence => Geofence,
    NetworkScene => Network,
);
