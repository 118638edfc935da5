//! Federation: several radiod hosts of one lab sharing one fleet view over Zenoh
//! (`docs/federation.md`).
//!
//! ```text
//!  this host's fleet ─▶ liveliness tokens radiod/<lab>/host/<host>[/cf/<name> | /radio/<name>]
//!                    └▶ radiod/<lab>/cf/<name>/state (CfState, state_rate_hz, drop on congestion)
//!  other hosts' tokens and states ─▶ Zenoh callbacks ─▶ FleetView (a mutex) ◀─ gRPC services
//!  network copy for another host's agent ─▶ net::Bridge ─▶ radiod/<lab>/net/agent/<n>/in
//!  radiod/<lab>/net/agent/<mine>/in ─▶ Zenoh callback ─▶ NetworkHandle::deliver_remote
//! ```
//!
//! [`keys`] builds and parses every key, [`view`] is the federated fleet (pure, `now` passed
//! in); [`session`] (feature `federation`) is the one part with Zenoh: [`start`] opens the
//! session, declares this host's tokens, subscribes, and runs one tokio task that follows the
//! fleet (tokens for Crazyflies added or removed at run time), publishes each local
//! Crazyflie's state at the configured rate and lets time pass in the view.
//!
//! [`mocap`] shares each room's motion capture: the host with the room's source publishes its
//! frames (`radiod/<lab>/mocap/<room>/frame`), a `kind = "federation"` source on another host
//! takes them into its own pose router (its module docs: order, queues, a vanished publisher).
//!
//! # Emergency stop
//! Flight.EmergencyStop on any host stops that host's part of the target at once, then asks
//! every other live host's queryable (`radiod/<lab>/estop/<host>`) to stop its part, and waits
//! at most [`ESTOP_QUERY_TIMEOUT`] for their answers: the response lists every Crazyflie
//! stopped on any host; those of a host that did not answer in time, or has vanished, are
//! listed unreachable. A host carries out any stop it is asked for (no lease is needed to
//! stop, as on one host), logs it with the asking host's name and marks it in its recording.
//!
//! # Commands and leases across hosts
//! A unary call on named Crazyflies (the Lease calls and KeepAlive; Flight Arm, Takeoff, Land,
//! GoTo, SetLocalFrame; Params, Controller, the Computation settings, Log.GetLogToc,
//! Fleet.ReconnectCf: [`forward::Method`]) whose Crazyflies are all another host's is
//! forwarded to that host, which runs it through its own service and lease table and answers
//! ([`forward`]; at most [`forward::COMMAND_QUERY_TIMEOUT`] per call,
//! [`forward::MAX_FORWARDED_PER_HOST`] in flight per owner). A target naming several hosts'
//! Crazyflies is refused. A setpoint stream whose first message is for another host's
//! Crazyflie is flown there, through one publisher per stream ([`stream`]: the owner runs it
//! through its own stream code, and ends it with a local stream's hold when the client, the
//! forwarding host or the setpoints go); a console stream naming only another host's
//! Crazyflies is served there, its lines brought back ([`stream`]); the other server streams
//! on another host's Crazyflies are refused naming the owner.
//! `ListLeases` asks every live host for its table ([`forward::lab_leases`]).
//!
//! # Computation across hosts
//! [`net`]: every host is given the same graph over the lab's agents (`[federation] agents`);
//! a copy for another host's agent leaves after its edge's link model, and its owner hands it
//! to the vehicle as it came. An agent whose host has vanished (no subscriber matches its
//! key) is unreachable: its copies are counted lost on their edges, until the host is back.
//!
//! # Queues and what happens when they are full
//! - Incoming (tokens, states): no queue of ours. Zenoh's callbacks update the view under a
//!   `std` mutex held for one map update; no reader holds it across an `.await`. A state
//!   replaces the previous one (latest wins).
//! - Outgoing states: Zenoh's own bounded transmission queue, with congestion control
//!   `Drop`: a slow or stalled subscriber loses states, never holds up the publisher. What
//!   `put` refuses is counted ([`FederationStats::publish_errors`]).
//! - Mocap frames: bounded queues on both sides of Zenoh, each full one dropping and
//!   counting the newest frame; real-time priority, express, congestion control `Drop`
//!   ([`mocap`]).
//! - Computation packets: out through a bounded queue to one publishing thread, then Zenoh's
//!   queue (congestion control `Drop`); in through the network's bounded remote
//!   queue, full: dropped and counted ([`net`]).
//! - Tokens: one per host, radio and Crazyflie, declared and dropped by the task; Zenoh
//!   drops all of a host's at once when its session closes or its lease runs out.
//!
//! # Invariants
//! - A remote Crazyflie is flown only through its owner, under the owner's lease: the
//!   commands [`forward`] passes on are checked there (the owner's table is the only one that
//!   holds its leases), the others are refused here; the emergency stop goes to every host.
//!   A name two live hosts claim is refused for takeoff and leases on both until one lets go
//!   ([`Federation::check_unclaimed`]).
//! - A vanished host's vehicles are shown unreachable within `lease_ms` of its last word (at
//!   once when its TCP connection closes, as on a crash); they are in their firmware's hands.
//! - Nothing here runs without `[federation] enabled = true`.

// The refusals are the gRPC API's own `Status`, returned by value as everywhere in `server`.
#![allow(clippy::result_large_err)]

pub mod forward;
pub mod keys;
pub mod mocap;
#[cfg(feature = "federation")]
pub mod net;
#[cfg(feature = "federation")]
pub mod session;
pub mod stream;
pub mod tls;
pub mod view;

use std::sync::atomic::AtomicU64;
use std::sync::{Arc, Mutex, MutexGuard, PoisonError};
use std::time::{Duration, Instant};

use tonic::Status;

use self::keys::Keys;
pub use self::view::{FleetView, RemoteCf, ViewEvent};
use crate::config::FederationConfig;

#[cfg(feature = "federation")]
pub use self::session::start;

/// How long an emergency stop waits for the other hosts' answers (`docs/federation.md`).
pub const ESTOP_QUERY_TIMEOUT: Duration = Duration::from_secs(1);

/// Why federation did not start.
#[derive(Debug, thiserror::Error)]
pub enum FederationError {
    #[error(
        "[federation] is enabled, and this radiod was built without federation (cargo feature \
         `federation`)"
    )]
    NotBuilt,
    #[error("federation: Zenoh config {key}: {message}")]
    Config { key: String, message: String },
    /// A `[federation] tls_*` file that is missing, unreadable or not what its key says
    /// ([`tls::check`]).
    #[error("[federation] {key}: {}: {message}", path.display())]
    TlsFile {
        key: &'static str,
        path: std::path::PathBuf,
        message: String,
    },
    #[error("federation: cannot open the Zenoh session: {0}")]
    Open(String),
    #[error("federation: cannot declare {what}: {message}")]
    Declare { what: String, message: String },
}

/// Counters of this host's publishing.
#[derive(Debug, Default)]
pub struct FederationStats {
    /// States put (one per local Crazyflie per tick).
    pub published: AtomicU64,
    /// Puts Zenoh refused.
    pub publish_errors: AtomicU64,
    /// Samples under a state key that did not decode, named no host or another Crazyflie.
    pub bad_states: AtomicU64,
    /// Other hosts' emergency stops this host carried out.
    pub estops_served: AtomicU64,
    /// Emergency-stop queries whose payload did not decode (answered with an error).
    pub bad_estops: AtomicU64,
}

#[derive(Debug)]
struct Shared {
    keys: Keys,
    me: String,
    epoch: Instant,
    view: Mutex<FleetView>,
    stats: FederationStats,
    /// Commands for other hosts' Crazyflies ([`forward`]).
    forward: forward::Forwarding,
    /// Setpoint streams for other hosts' Crazyflies, both ways ([`stream`]).
    streams: stream::Streams,
    /// The Zenoh session, once [`start`] has opened it (the emergency stop's queries).
    #[cfg(feature = "federation")]
    session: std::sync::OnceLock<zenoh::Session>,
}

/// The running federation, as the gRPC services ask it. Cheap to clone.
#[derive(Debug, Clone)]
pub struct Federation {
    shared: Arc<Shared>,
}

impl Federation {
    /// A federation with an empty view (what [`start`] fills).
    pub fn new(config: &FederationConfig) -> Federation {
        Federation {
            shared: Arc::new(Shared {
                keys: Keys::new(&config.lab),
                me: config.host.clone(),
                epoch: Instant::now(),
                view: Mutex::new(FleetView::new(&config.host)),
                stats: FederationStats::default(),
                forward: forward::Forwarding::default(),
                streams: stream::Streams::default(),
                #[cfg(feature = "federation")]
                session: std::sync::OnceLock::new(),
            }),
        }
    }

    /// This host's name.
    pub fn host(&self) -> &str {
        &self.shared.me
    }

    pub fn keys(&self) -> &Keys {
        &self.shared.keys
    }

    pub fn stats(&self) -> &FederationStats {
        &self.shared.stats
    }

    /// The view's clock: time since this federation was made.
    pub fn now(&self) -> Duration {
        self.shared.epoch.elapsed()
    }

    /// The view, locked (held for a lookup, never across an `.await`).
    pub fn view(&self) -> MutexGuard<'_, FleetView> {
        self.shared
            .view
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
    }

    /// FAILED_PRECONDITION when any of `names` is claimed by two or more hosts.
    pub fn check_unclaimed(&self, names: &[String]) -> Result<(), Status> {
        let view = self.view();
        for n in names {
            if let Some(hosts) = view.conflict(n) {
                return Err(Status::failed_precondition(conflict_sentence(n, hosts)));
            }
        }
        Ok(())
    }

    /// FAILED_PRECONDITION for a command to `name` when another host flies it.
    pub fn remote_refusal(&self, name: &str) -> Option<Status> {
        let owner = self.view().owner(name)?;
        Some(Status::failed_precondition(format!(
            "{name} is flown by radiod host {owner:?} of lab {:?}: this host forwards the \
             unary commands, setpoint and console streams to it (docs/federation.md, \
             \"What goes to the owner\"), not the other streams, fleet changes, a setpoint on a \
             stream flown elsewhere or this host's own settings; send this one to {owner}'s \
             radiod",
            self.shared.keys.lab()
        )))
    }

    /// Log what changed in the view.
    pub fn log(&self, events: &[ViewEvent]) {
        for e in events {
            match e {
                ViewEvent::HostUp { host } => tracing::info!(%host, "federation: host joined"),
                ViewEvent::HostVanished { host, cfs } => tracing::warn!(
                    %host, ?cfs,
                    "federation: host vanished; its Crazyflies are unreachable, in their \
                     firmware's hands"
                ),
                ViewEvent::CfGone { host, cf } => {
                    tracing::info!(%host, %cf, "federation: Crazyflie removed by its host")
                }
                ViewEvent::Conflict { cf, hosts } => {
                    tracing::error!(%cf, ?hosts, "federation: {}", conflict_sentence(cf, hosts))
                }
                ViewEvent::ConflictCleared { cf } => {
                    tracing::warn!(%cf, "federation: claimed by one host again; it may fly")
                }
                ViewEvent::RoomConflict { room, hosts } => tracing::error!(
                    %room, ?hosts, "federation: {}", room_conflict_sentence(room, hosts)
                ),
                ViewEvent::RoomConflictCleared { room } => tracing::warn!(
                    %room, "federation: room's mocap is published by one host again"
                ),
            }
        }
    }
}

/// Why a conflicted name does not fly.
pub fn conflict_sentence(cf: &str, hosts: &[String]) -> String {
    format!(
        "{cf} is claimed by radiod hosts {}: neither flies it until all but one take it out \
         of their fleet (docs/federation.md, \"Conflicts\")",
        hosts.join(", ")
    )
}

/// Why two publishers of one room are an alarm.
pub fn room_conflict_sentence(room: &str, hosts: &[String]) -> String {
    format!(
        "room {room}'s mocap is published by radiod hosts {}: a subscribing host follows \
         whichever started last, so vehicles may take poses from the wrong system; keep one \
         mocap source per room in the lab (docs/federation.md, \"One publisher per room\")",
        hosts.join(", ")
    )
}

/// Starts nothing: this radiod was built without the feature.
#[cfg(not(feature = "federation"))]
pub async fn start(
    _api: &crate::server::Api,
    config: &FederationConfig,
    _shutdown: &tokio_util::sync::CancellationToken,
) -> Result<Option<Federation>, FederationError> {
    if config.enabled {
        Err(FederationError::NotBuilt)
    } else {
        Ok(None)
    }
}
