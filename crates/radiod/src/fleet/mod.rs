//! The fleet: one session per Crazyflie, started in parallel.
//!
//! - [`core`]: [`SessionCore`], the sans-IO state machine (takeoff table, landing ramp,
//!   local frame, geofence/NaN checks, stale mocap, emergency stop). Unit-tested without tokio.
//! - [`startup`]: the connect sequence (protocol version, TOCs with the [`TocCache`], gains,
//!   computation, log blocks).
//! - [`toc_cache`]: one `%08X.json` per TOC CRC on disk.
//! - [`session`]: the tokio task that drives a core against a
//!   [`crate::scheduler::SchedulerHandle`], and the [`SessionHandle`].
//!
//! # State machine
//! | from | on | to |
//! |---|---|---|
//! | Connecting | link up (scheduler handshake done), backoff elapsed | Initializing |
//! | Connecting | no link for `connect_timeout` | Lost |
//! | Initializing | startup succeeded | Ready |
//! | Initializing | startup failed (backoff doubles) | Connecting |
//! | Ready, Landed | `takeoff` (needs a fresh pose) | TakingOff |
//! | TakingOff | the table reaches its final step (time or NED z < −height) | Flying |
//! | TakingOff, Flying | `land`, or stale mocap with `on_stale = land` (or mid-takeoff) | Landing |
//! | Landing | setpoint at the floor and the pose down (or 2 s at the floor) | Landed |
//! | any but Emergency, Connecting, Lost | link lost | Lost |
//! | Lost | link up, backoff elapsed | Initializing |
//! | any | emergency stop | Emergency (terminal) |
//!
//! # Invariants
//! - Every position handed to the air is NED; the geofence (world, z up) is checked through
//!   [`crate::config::Geofence::contains_ned`] for every operator setpoint, with finite values.
//! - An emergency stop goes to the scheduler's estop flag directly, never behind a queue.
//! - One Crazyflie that does not answer never delays another: each session is its own task,
//!   and startup is per session.
//! - No unbounded queue: each is listed with its policy in [`session`].

pub mod core;
pub mod session;
pub mod startup;
#[cfg(test)]
mod tests;
pub mod toc_cache;

use std::collections::BTreeMap;
use std::time::Duration;

use crtp::uri::{Address, DataRate, RadioChannel, Uri};
use tokio::sync::watch;
use tokio_util::sync::CancellationToken;

pub use self::core::{
    Command, CoreStatus, Event, FlightCommander, SessionCore, SessionCoreConfig, SessionError,
    SessionState, Setpoint,
};
pub use self::session::{Health, Session, SessionConfig, SessionHandle, SessionStatus};
pub use self::startup::{InitError, InitReport, InitStage};
pub use self::toc_cache::{CachedToc, TocCache};

use crate::config::{Config, CrazyflieConfig};
use crate::radio::Target;
use crate::scheduler::{CfId, EstopTarget, SchedulerHandle};

/// One Crazyflie's startup progress.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Progress {
    pub state: SessionState,
    pub stage: Option<InitStage>,
}

/// Every Crazyflie's progress, by name.
pub type FleetProgress = BTreeMap<String, Progress>;

/// Where a Crazyflie is on the air: its `radio://` URI, or for `sim://n` channel 80 at 2M
/// with address `E7E7E7E7xx` (xx = n). The sim backend may pick its own addresses; pass
/// them through [`Fleet::start_with`] then.
pub fn default_target(uri: &Uri) -> Option<Target> {
    match uri {
        Uri::Radio(r) => Some(Target::from(r)),
        Uri::Sim(n) => Some(Target {
            channel: RadioChannel::new(80)?,
            rate: DataRate::Rate2M,
            address: Address::new(0x00E7_E7E7_E700 | u64::from(u8::try_from(*n).ok()?))?,
        }),
        Uri::RadioBroadcast(_) | Uri::Udp(_) => None,
    }
}

/// All sessions.
#[derive(Debug)]
pub struct Fleet {
    sessions: BTreeMap<String, SessionHandle>,
    /// Crazyflies that could not even be added to a scheduler, and why.
    failed: BTreeMap<String, SessionError>,
    schedulers: Vec<SchedulerHandle>,
    progress: watch::Receiver<FleetProgress>,
    shutdown: CancellationToken,
}

impl Fleet {
    /// Start a session for every Crazyflie in `config`, each on the scheduler of its
    /// `radio` (by name), all at once.
    pub async fn start(
        config: &Config,
        schedulers: &BTreeMap<String, SchedulerHandle>,
        shutdown: CancellationToken,
    ) -> Fleet {
        Fleet::start_with(
            config,
            schedulers,
            shutdown,
            |cf| default_target(&cf.uri),
            |_| {},
        )
        .await
    }

    /// [`Fleet::start`] with the targets and the session settings chosen by the caller.
    pub async fn start_with(
        config: &Config,
        schedulers: &BTreeMap<String, SchedulerHandle>,
        shutdown: CancellationToken,
        target: impl Fn(&CrazyflieConfig) -> Option<Target>,
        tune: impl Fn(&mut SessionConfig),
    ) -> Fleet {
        let mut set = tokio::task::JoinSet::new();
        let mut failed = BTreeMap::new();
        let mut used = Vec::new();
        for (i, cf) in config.crazyflies.iter().enumerate() {
            let name = cf.name.clone();
            let sched = cf
                .radio
                .as_ref()
                .and_then(|r| schedulers.get(r))
                .or_else(|| {
                    // One radio: the CF's `radio` may be left out.
                    (schedulers.len() == 1)
                        .then(|| schedulers.values().next())
                        .flatten()
                });
            let (Some(sched), Some(t)) = (sched, target(cf)) else {
                failed.insert(
                    name,
                    SessionError::NotFound("no scheduler or target for this Crazyflie".into()),
                );
                continue;
            };
            let id = CfId(u32::try_from(i).unwrap_or(u32::MAX));
            let mut sc = SessionConfig::new(config, cf, id, t);
            tune(&mut sc);
            let sched = sched.clone();
            used.push(sched.clone());
            let token = shutdown.child_token();
            set.spawn(async move { (name, Session::spawn(sc, sched, token).await) });
        }
        let mut sessions = BTreeMap::new();
        while let Some(r) = set.join_next().await {
            match r {
                Ok((name, Ok(h))) => {
                    sessions.insert(name, h);
                }
                Ok((name, Err(e))) => {
                    failed.insert(name, e);
                }
                Err(e) => tracing::error!(%e, "session start task failed"),
            }
        }
        let progress = spawn_progress(&sessions, &shutdown);
        Fleet {
            sessions,
            failed,
            schedulers: used,
            progress,
            shutdown,
        }
    }

    pub fn session(&self, name: &str) -> Result<&SessionHandle, SessionError> {
        self.sessions
            .get(name)
            .ok_or_else(|| SessionError::NotFound(name.to_owned()))
    }

    pub fn sessions(&self) -> impl Iterator<Item = (&str, &SessionHandle)> {
        self.sessions.iter().map(|(n, h)| (n.as_str(), h))
    }

    pub fn failed(&self) -> &BTreeMap<String, SessionError> {
        &self.failed
    }

    /// Every session's state and startup stage, updated as they change.
    pub fn progress(&self) -> watch::Receiver<FleetProgress> {
        self.progress.clone()
    }

    /// Wait until no session is connecting or initializing any more (each is Ready, Lost or
    /// Emergency), or `timeout`; returns the states then.
    pub async fn wait_started(&self, timeout: Duration) -> BTreeMap<String, SessionState> {
        let mut rx = self.progress.clone();
        let settled = |p: &FleetProgress| {
            p.values().all(|v| {
                !matches!(
                    v.state,
                    SessionState::Connecting | SessionState::Initializing
                )
            })
        };
        let _ = tokio::time::timeout(timeout, async {
            loop {
                if settled(&rx.borrow_and_update()) {
                    return;
                }
                if rx.changed().await.is_err() {
                    return;
                }
            }
        })
        .await;
        self.sessions
            .iter()
            .map(|(n, h)| (n.clone(), h.state()))
            .collect()
    }

    /// Emergency stop every Crazyflie on every radio, at top priority.
    pub fn emergency_stop_all(&self) {
        for s in &self.schedulers {
            s.emergency_stop(EstopTarget::All);
        }
        for h in self.sessions.values() {
            h.emergency_stop();
        }
    }

    pub fn shutdown(&self) {
        self.shutdown.cancel();
    }
}

/// One small forwarder per session copies its state into the fleet's progress `watch`
/// (latest wins, so a slow reader costs nothing).
fn spawn_progress(
    sessions: &BTreeMap<String, SessionHandle>,
    shutdown: &CancellationToken,
) -> watch::Receiver<FleetProgress> {
    let initial: FleetProgress = sessions
        .keys()
        .map(|n| (n.clone(), Progress::default()))
        .collect();
    let (tx, rx) = watch::channel(initial);
    for (name, h) in sessions {
        let mut status = h.status();
        let tx = tx.clone();
        let name = name.clone();
        let token = shutdown.clone();
        tokio::spawn(async move {
            loop {
                let p = {
                    let s = status.borrow_and_update();
                    Progress {
                        state: s.state,
                        stage: s.init_stage,
                    }
                };
                tx.send_if_modified(|m| {
                    if m.get(&name) == Some(&p) {
                        false
                    } else {
                        m.insert(name.clone(), p);
                        true
                    }
                });
                tokio::select! {
                    _ = token.cancelled() => return,
                    r = status.changed() => if r.is_err() { return },
                }
            }
        });
    }
    rx
}
