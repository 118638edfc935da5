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
use std::sync::{Mutex, PoisonError, RwLock};
use std::time::Duration;

use crtp::uri::{Address, DataRate, RadioChannel, Uri};
use tokio::sync::watch;
use tokio_util::sync::CancellationToken;

pub use self::core::{
    Command, CoreStatus, Event, FlightCommander, GoTo, LeaseEnd, MotionKind, PilotIntent,
    PositionSetpoint, SessionCore, SessionCoreConfig, SessionError, SessionState, StreamSetpoint,
    TakeOver, SETPOINT_TIMEOUT,
};
pub use self::session::{CfEvent, Health, Session, SessionConfig, SessionHandle, SessionStatus};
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
/// them through [`Sessions::start_with`] then.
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

/// One member of the fleet.
#[derive(Debug, Clone)]
struct Member {
    handle: SessionHandle,
    config: CrazyflieConfig,
    /// The session's own token (a child of the fleet's): cancelling it stops this session.
    token: CancellationToken,
    scheduler: SchedulerHandle,
}

/// All sessions. Crazyflies can be added and removed while it runs; every accessor returns a
/// snapshot (handles are cheap clones).
#[derive(Debug)]
pub struct Sessions {
    members: RwLock<BTreeMap<String, Member>>,
    /// Crazyflies that could not even be added to a scheduler, and why.
    failed: RwLock<BTreeMap<String, SessionError>>,
    /// Every scheduler a session was started on (at startup or by [`Sessions::add`]), for
    /// [`Sessions::emergency_stop_all`].
    schedulers: RwLock<Vec<SchedulerHandle>>,
    progress_tx: watch::Sender<FleetProgress>,
    progress: watch::Receiver<FleetProgress>,
    /// Bumped at every add and remove.
    generation: watch::Sender<u64>,
    /// [`Sessions::by_body`]'s index, as of a `generation` (`u64::MAX`: not built): each
    /// body's first session in name order. A mocap frame of 1000 bodies looked each one up by
    /// a pass over the sessions, half a million name comparisons per frame (docs/BENCHMARKS.md).
    body_index: Mutex<(u64, BTreeMap<String, String>)>,
    /// The next free [`CfId`].
    next_id: std::sync::atomic::AtomicU32,
    shutdown: CancellationToken,
}

impl Sessions {
    /// Start a session for every Crazyflie in `config`, each on the scheduler of its
    /// `radio` (by name), all at once.
    pub async fn start(
        config: &Config,
        schedulers: &BTreeMap<String, SchedulerHandle>,
        shutdown: CancellationToken,
    ) -> Sessions {
        Sessions::start_with(
            config,
            schedulers,
            shutdown,
            |cf| default_target(&cf.uri),
            |_| {},
        )
        .await
    }

    /// [`Sessions::start`] with the targets and the session settings chosen by the caller.
    pub async fn start_with(
        config: &Config,
        schedulers: &BTreeMap<String, SchedulerHandle>,
        shutdown: CancellationToken,
        target: impl Fn(&CrazyflieConfig) -> Option<Target>,
        tune: impl Fn(&mut SessionConfig),
    ) -> Sessions {
        let mut set = tokio::task::JoinSet::new();
        let mut failed = BTreeMap::new();
        let mut used = Vec::new();
        let n = config.crazyflies.len();
        for (i, cf) in config.crazyflies.iter().enumerate() {
            let name = cf.name.clone();
            let (Some(sched), Some(t)) = (scheduler_for(cf, schedulers), target(cf)) else {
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
            if !used
                .iter()
                .any(|s: &SchedulerHandle| s.same_scheduler(&sched))
            {
                used.push(sched.clone());
            }
            let token = shutdown.child_token();
            let cfc = cf.clone();
            set.spawn(async move {
                let r = Session::spawn(sc, sched.clone(), token.clone()).await;
                (name, cfc, sched, token, r)
            });
        }
        let mut members = BTreeMap::new();
        while let Some(r) = set.join_next().await {
            match r {
                Ok((name, config, scheduler, token, Ok(handle))) => {
                    members.insert(
                        name,
                        Member {
                            handle,
                            config,
                            token,
                            scheduler,
                        },
                    );
                }
                Ok((name, _, _, _, Err(e))) => {
                    failed.insert(name, e);
                }
                Err(e) => tracing::error!(%e, "session start task failed"),
            }
        }
        let initial: FleetProgress = members
            .keys()
            .map(|n| (n.clone(), Progress::default()))
            .collect();
        let (progress_tx, progress) = watch::channel(initial);
        for (name, m) in &members {
            spawn_progress(name, &m.handle, &progress_tx, &m.token);
        }
        Sessions {
            members: RwLock::new(members),
            failed: RwLock::new(failed),
            schedulers: RwLock::new(used),
            progress_tx,
            progress,
            generation: watch::channel(0).0,
            body_index: Mutex::new((u64::MAX, BTreeMap::new())),
            next_id: std::sync::atomic::AtomicU32::new(u32::try_from(n).unwrap_or(u32::MAX)),
            shutdown,
        }
    }

    fn read(&self) -> std::sync::RwLockReadGuard<'_, BTreeMap<String, Member>> {
        self.members.read().unwrap_or_else(PoisonError::into_inner)
    }

    fn write(&self) -> std::sync::RwLockWriteGuard<'_, BTreeMap<String, Member>> {
        self.members.write().unwrap_or_else(PoisonError::into_inner)
    }

    pub fn session(&self, name: &str) -> Result<SessionHandle, SessionError> {
        self.read()
            .get(name)
            .map(|m| m.handle.clone())
            .ok_or_else(|| SessionError::NotFound(name.to_owned()))
    }

    /// Every session, by name.
    pub fn sessions(&self) -> Vec<(String, SessionHandle)> {
        self.read()
            .iter()
            .map(|(n, m)| (n.clone(), m.handle.clone()))
            .collect()
    }

    /// The names, sorted.
    pub fn names(&self) -> Vec<String> {
        self.read().keys().cloned().collect()
    }

    /// How a Crazyflie was configured (its URI, groups, rigid body, agent…).
    pub fn crazyflie_config(&self, name: &str) -> Result<CrazyflieConfig, SessionError> {
        self.read()
            .get(name)
            .map(|m| m.config.clone())
            .ok_or_else(|| SessionError::NotFound(name.to_owned()))
    }

    /// The session whose mocap body is `body` (its `rigid_body`, else its name).
    /// Where two share a body (the config refuses that), the first in name order.
    pub fn by_body(&self, body: &str) -> Option<SessionHandle> {
        fn body_of(m: &Member) -> &str {
            m.config.rigid_body.as_deref().unwrap_or(&m.config.name)
        }
        let generation = *self.generation.borrow();
        let members = self.read();
        let mut index = self
            .body_index
            .lock()
            .unwrap_or_else(PoisonError::into_inner);
        if index.0 != generation {
            let mut by_body = BTreeMap::new();
            for (name, m) in members.iter() {
                by_body
                    .entry(body_of(m).to_owned())
                    .or_insert_with(|| name.clone());
            }
            *index = (generation, by_body);
        }
        // Checked against the members: one removed since the index was built is not found.
        let m = members.get(index.1.get(body)?)?;
        (body_of(m) == body).then(|| m.handle.clone())
    }

    pub fn failed(&self) -> BTreeMap<String, SessionError> {
        self.failed
            .read()
            .unwrap_or_else(PoisonError::into_inner)
            .clone()
    }

    /// Bumped at every add and remove: watchers resynchronise on a change.
    pub fn generation(&self) -> watch::Receiver<u64> {
        self.generation.subscribe()
    }

    /// Add one Crazyflie at run time on `scheduler` at `target`, and start its session.
    /// ALREADY_EXISTS-like errors are `FailedPrecondition` (the name is taken).
    pub async fn add(
        &self,
        config: &Config,
        cf: CrazyflieConfig,
        scheduler: &SchedulerHandle,
        target: Target,
        tune: impl Fn(&mut SessionConfig),
    ) -> Result<SessionHandle, SessionError> {
        if self.read().contains_key(&cf.name) {
            return Err(SessionError::FailedPrecondition(format!(
                "a Crazyflie named {:?} is already in the fleet",
                cf.name
            )));
        }
        let id = CfId(
            self.next_id
                .fetch_add(1, std::sync::atomic::Ordering::Relaxed),
        );
        let mut sc = SessionConfig::new(config, &cf, id, target);
        tune(&mut sc);
        let token = self.shutdown.child_token();
        let handle = Session::spawn(sc, scheduler.clone(), token.clone()).await?;
        spawn_progress(&cf.name, &handle, &self.progress_tx, &token);
        let name = cf.name.clone();
        let member = Member {
            handle: handle.clone(),
            config: cf,
            token,
            scheduler: scheduler.clone(),
        };
        {
            let mut w = self.write();
            if w.contains_key(&name) {
                // Lost a race with another add of the same name: undo this one.
                member.token.cancel();
                let sched = member.scheduler.clone();
                tokio::spawn(async move {
                    let _ = sched.remove_cf(id).await;
                });
                return Err(SessionError::FailedPrecondition(format!(
                    "a Crazyflie named {name:?} is already in the fleet"
                )));
            }
            w.insert(name, member);
        }
        {
            // A scheduler started after the fleet (the daemon's "udp") joins the estop list.
            let mut used = self
                .schedulers
                .write()
                .unwrap_or_else(PoisonError::into_inner);
            if !used.iter().any(|s| s.same_scheduler(scheduler)) {
                used.push(scheduler.clone());
            }
        }
        self.generation.send_modify(|g| *g += 1);
        Ok(handle)
    }

    /// Stop a Crazyflie's session and take it off its radio. Its last setpoint is cleared;
    /// the caller decides beforehand whether it should land.
    pub async fn remove(&self, name: &str) -> Result<(), SessionError> {
        let m = self
            .write()
            .remove(name)
            .ok_or_else(|| SessionError::NotFound(name.to_owned()))?;
        m.token.cancel();
        let _ = m.scheduler.remove_cf(m.handle.id()).await;
        self.progress_tx.send_modify(|p| {
            p.remove(name);
        });
        self.generation.send_modify(|g| *g += 1);
        Ok(())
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
        self.sessions()
            .into_iter()
            .map(|(n, h)| (n, h.state()))
            .collect()
    }

    /// Emergency stop every Crazyflie on every radio, at top priority.
    pub fn emergency_stop_all(&self) {
        let schedulers = self
            .schedulers
            .read()
            .unwrap_or_else(PoisonError::into_inner)
            .clone();
        for s in &schedulers {
            s.emergency_stop(EstopTarget::All);
        }
        for (_, h) in self.sessions() {
            h.emergency_stop();
        }
    }

    pub fn shutdown(&self) {
        self.shutdown.cancel();
    }
}

/// The scheduler of `cf`'s `radio` (by name); with one radio, `radio` may be left out.
pub fn scheduler_for<'a>(
    cf: &CrazyflieConfig,
    schedulers: &'a BTreeMap<String, SchedulerHandle>,
) -> Option<&'a SchedulerHandle> {
    cf.radio
        .as_ref()
        .and_then(|r| schedulers.get(r))
        .or_else(|| {
            (schedulers.len() == 1)
                .then(|| schedulers.values().next())
                .flatten()
        })
}

/// One small forwarder per session copies its state into the fleet's progress `watch`
/// (latest wins, so a slow reader costs nothing). It ends with the session.
fn spawn_progress(
    name: &str,
    h: &SessionHandle,
    tx: &watch::Sender<FleetProgress>,
    token: &CancellationToken,
) {
    let mut status = h.status();
    let tx = tx.clone();
    let name = name.to_owned();
    let token = token.clone();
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
