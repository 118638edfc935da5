//! Motion-capture sources: tasks that turn rigid-body poses into poses in radiod's NED world
//! frame (x forward, y right, z down: the thesis firmware's frame).
//!
//! - [`natnet`]: an OptiTrack/Motive NatNet client task (command-port handshake, model
//!   definitions for names, frames by unicast or multicast).
//! - [`vrpn`]: a VRPN tracker client task (TCP, the name tables, `Pos_Quat` reports).
//! - [`net`]: what both share: addresses, the frame transform, reconnect backoff, and the
//!   statistics published through a [`tokio::sync::watch`].
//! - `sim` (feature `sim`): the simulated source, which reads the sim world's mocap model and
//!   delivers to a [`PoseSink`] like the other two.
//! - A `federation` source is another host's frames of the room, over Zenoh
//!   (`crate::federation::mocap`); under `[federation]` every other source's sink also
//!   publishes its room's frames.
//!
//! The network sources decode with the sans-IO `mocap` crate and hand every frame (all bodies
//! at once) to a [`PoseSink`]: one [`PoseSink::poses`] call per frame. [`spawn_source`] picks
//! the task by [`MocapKind`]; a `sim` source needs the simulated world, so the daemon's sim
//! backend (`daemon::air::sim`) starts it instead.
//!
//! # Invariants
//! - A source never stops on bad input: garbage datagrams or bytes are a typed error that is
//!   counted ([`MocapStats::decode_errors`]) and logged, and the task carries on (a VRPN byte
//!   stream whose framing is lost is reconnected). When the server goes away the task
//!   reconnects with a bounded exponential backoff ([`net::NetTuning`]) until shut down.
//! - Bounded everything: one receive buffer per socket, the `mocap` crate's capped event and
//!   outgoing queues, its NatNet list limits and VRPN name tables, and statistics for at most
//!   [`net::MAX_TRACKED_BODIES`] bodies (others are still delivered, and counted as
//!   untracked). The sink is called synchronously from the task: it must not block (a
//!   latest-wins slot or `try_send` is the intended shape).
//! - No pose with a non-finite component or a zero quaternion reaches the sink.

use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::Duration;

use tokio::sync::watch;
use tokio::task::JoinHandle;
use tokio_util::sync::CancellationToken;

use crate::config::{MocapConfig, MocapKind};

pub mod natnet;
pub mod net;
#[cfg(feature = "sim")]
pub mod sim;
pub mod vrpn;

/// One rigid body's pose in radiod's NED world frame.
#[derive(Debug, Clone, PartialEq)]
pub struct BodyPose {
    /// The rigid body's name as the mocap system reports it (e.g. `cf1`).
    pub body: String,
    /// Metres, NED (after the source's frame transform).
    pub position_ned_m: [f32; 3],
    /// Attitude, body (FRD) to world (NED), `[x, y, z, w]`, unit length.
    pub quaternion: [f32; 4],
    /// ZYX Euler yaw of `quaternion`, radians in (−π, π].
    pub yaw_rad: f32,
    /// When the pose was captured, on tokio's clock: the receive time minus the latency the
    /// server reports (NatNet's camera mid-exposure to transmit); VRPN reports carry no
    /// latency the client can trust (the server's wall clock), so there it is the receive time.
    pub captured: tokio::time::Instant,
}

/// Where a source delivers its frames.
pub trait PoseSink: Send + Sync + 'static {
    /// One frame: every body seen in it (tracked bodies only), already in NED. Called from
    /// the source's task; must not block.
    fn poses(&self, frame: &[BodyPose]);
}

/// Per-body statistics.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct BodyStats {
    /// Poses delivered for this body.
    pub poses: u64,
    /// Poses per second over the last second.
    pub rate_hz: f64,
    /// Time since the last pose, when the statistics were published.
    pub last_age: Option<Duration>,
    /// `last_age` exceeds the source's `stale_after_ms`.
    pub stale: bool,
}

/// A source's counters, published through a [`watch`] at most every
/// [`net::NetTuning::stats_interval`] and on every connect, disconnect and error.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct MocapStats {
    /// A session with the server is up (NatNet: SERVERINFO received and no silence; VRPN:
    /// the server's cookie accepted).
    pub connected: bool,
    /// Sessions that reached the server.
    pub connects: u64,
    /// Sessions that ended (server silent or gone, IO error, lost framing).
    pub disconnects: u64,
    /// Frames handed to the sink.
    pub frames: u64,
    /// Poses handed to the sink.
    pub poses: u64,
    /// Datagrams or messages that did not decode (or were refused by the codec).
    pub decode_errors: u64,
    /// Socket errors and failed connection attempts.
    pub io_errors: u64,
    /// The last error, for display.
    pub last_error: Option<String>,
    /// Poses of bodies beyond [`net::MAX_TRACKED_BODIES`], delivered but not in `bodies`.
    pub untracked_poses: u64,
    /// A `federation` source's frames not newer than the newest taken (duplicates, late
    /// arrivals), dropped (`federation::mocap`).
    pub stale_frames: u64,
    /// A `federation` source's frames skipped by the publisher's sequence (lost on the way).
    pub lost_frames: u64,
    /// A `federation` source's samples dropped because its inbox was full.
    pub queue_drops: u64,
    pub bodies: BTreeMap<String, BodyStats>,
}

/// Why a source cannot start.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MocapError {
    #[error(
        "mocap kind `sim` is served by the simulated world (mocap::sim), not a network source"
    )]
    SimKind,
    #[error(
        "mocap kind `federation` is served by the federation (federation::mocap), not a \
         network source"
    )]
    FederationKind,
    #[error("mocap source {kind:?} needs an address")]
    MissingAddress { kind: MocapKind },
    #[error("mocap address {address:?} is not host[:port]")]
    BadAddress { address: String },
    #[error("mocap source of kind {found:?} given to the {expected:?} task")]
    WrongKind {
        expected: MocapKind,
        found: MocapKind,
    },
    #[error(
        "mocap frame transform must be a signed axis permutation for network sources \
         (presets are; general rotations are not supported yet): {0}"
    )]
    Frame(String),
    #[error("mocap sources must be spawned from inside a tokio runtime")]
    NoRuntime,
}

/// A running source: its task (it ends when the shutdown token is cancelled) and its
/// statistics.
#[derive(Debug)]
pub struct MocapSource {
    pub task: JoinHandle<()>,
    pub stats: watch::Receiver<MocapStats>,
}

/// Starts the network source `config` describes (NatNet or VRPN) with the default tuning.
/// `sim` sources are refused with [`MocapError::SimKind`]: the simulated world owns them.
pub fn spawn_source(
    config: &MocapConfig,
    sink: Arc<dyn PoseSink>,
    shutdown: CancellationToken,
) -> Result<MocapSource, MocapError> {
    match config.kind {
        MocapKind::Natnet => natnet::spawn(config, net::NetTuning::default(), sink, shutdown),
        MocapKind::Vrpn => vrpn::spawn(config, net::NetTuning::default(), sink, shutdown),
        MocapKind::Sim => Err(MocapError::SimKind),
        MocapKind::Federation => Err(MocapError::FederationKind),
    }
}
