//! The daemon: everything `radiod` runs, wired together from a [`Config`].
//!
//! ```text
//!  radios (rusb threads or the simulated air) ─▶ one scheduler task per radio
//!  sessions (one per Crazyflie) ─▶ their radio's scheduler
//!  mocap source ─▶ PoseRouter ─▶ SessionHandle::set_pose (latest wins) + recorder
//!  sessions' events ─▶ recorder pump ─▶ Recording (MCAP)
//!                                        └─▶ live view (Foxglove WebSocket; try_send, counted)
//! ```
//!
//! [`Daemon::start`] builds it all and returns once every session has been started (not once
//! every Crazyflie is connected: a missing one never holds the others up; see
//! [`Daemon::wait_started`]). [`Daemon::stop`] cancels everything and finishes the recording,
//! so a SIGTERM or SIGINT leaves a complete MCAP file.
//!
//! # Simulated radios
//! A config whose radios are all `kind = "sim"` runs over [`crate::sim_fleet::SimRadios`]: one
//! simulated world with the C firmware core in every vehicle, in tokio's clock (virtual under a
//! paused test runtime, real in the binary). `sim://k` is vehicle `k − 1`, and it listens on
//! the channel of the simulated radio its `radio` names (radio `r` of the config's simulated
//! radios on channel `sim_fleet::sim_channel(r)`, its own): the config's layout is the air's, whatever it
//! is. `radiod --sim N` lays its fleet out by load ([`Config::sim_by_load`]). The simulated mocap source
//! (`kind = "sim"`) reads the world's motion-capture model and feeds the [`PoseRouter`] like
//! any other source. All of this is the `sim` backend ([`air`]), built with the `sim` feature
//! only: without it such a config is refused with [`StartError::NoSimulator`].
//!
//! # Crazyflies over UDP
//! `udp://host:port` Crazyflies (`cfsim`'s vehicles) need no `[[radio]]`: they all run on one
//! extra scheduler named [`UDP_RADIO`], over a [`crate::radio::sim::SimRadio`] whose air is a
//! [`crate::radio::udp::UdpAir`] (one socket per Crazyflie, real time; see that module for how
//! acks, Safelink and timing are modelled). They mix with simulated or real radios. Positions
//! go to them unicast, like any other Crazyflie's, so run cfsim with `--no-mocap-feed`: the
//! vehicles are then positioned only through radiod, as in a lab. Their poses come from a
//! `[[mocap]] kind = "sim"` source: for a udp:// Crazyflie that is cfsim's ground truth, the
//! `sim.x`, `sim.y`, `sim.z` log variables (validation asks for a log block with them), with
//! the yaw from `stateEstimate.yaw` if the block has it (else 0). A `natnet` or `vrpn` source
//! reading cfsim's `--natnet`/`--vrpn` streams works too (bodies `cf1`..`cfN`, matched by
//! `rigid_body`), with the sim's mocap noise and latency. Without any source they have no
//! pose and cannot take off.
//!
//! [`Daemon::add_cf`] adds udp:// Crazyflies at run time too: the link goes into the running
//! air through a [`crate::radio::udp::UdpAirHandle`], and when no udp:// Crazyflie was
//! configured the [`UDP_RADIO`] scheduler starts then, on the first such add (refused when a
//! `[[radio]]` is named [`UDP_RADIO`]). A `kind = "sim"` source gives it truth poses like the
//! configured ones. [`Daemon::remove_cf`] takes the link off the air, so the URI can be added
//! again.
//!
//! # Invariants
//! - Every task hangs off one [`CancellationToken`]; [`Daemon::stop`] (or cancelling the token
//!   given to [`Daemon::start`]) stops them all.
//! - Poses reach the scheduler only through sessions (the local frame translates them).
//! - Nothing here blocks a radio: the recorder and every subscriber sit behind bounded,
//!   drop-counting queues.

pub mod air;
pub mod pose;
pub mod recording;
// Over the in-process simulated air.
#[cfg(all(test, feature = "sim"))]
mod tests;

use std::collections::BTreeMap;
use std::sync::{Arc, Mutex, PoisonError, RwLock};
use std::time::Duration;

use tokio::task::JoinHandle;
use tokio_util::sync::CancellationToken;

#[cfg(feature = "sim")]
pub use self::air::sim::SimOptions;
pub use self::air::udp::UDP_RADIO;
use self::air::udp::{
    check_udp_radio_name, has_sim_mocap, is_udp, spawn_udp_scheduler, spawn_udp_truth_pose,
    start_udp_air, start_udp_truth_poses, udp_add_error,
};
pub use self::air::usb::open_config;
pub use self::pose::{PoseRouter, PoseStats};
pub use self::recording::{Recording, RecordingError, RecordingInfo};
use crate::config::{Config, CrazyflieConfig, MocapKind, RadioKind};
use crate::fleet::{SessionConfig, SessionError, SessionState, Sessions};
use crate::radio::udp::UdpAirHandle;
use crate::radio::Target;
use crate::scheduler::{PositionFormat, SchedulerConfig, SchedulerHandle};

/// Everything [`Daemon::start`] needs besides the config.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct DaemonOptions {
    /// How the simulated parts behave (feature `sim`).
    #[cfg(feature = "sim")]
    pub sim: SimOptions,
    /// Start recording at startup (into `daemon.recording_dir`).
    pub record: bool,
    pub scheduler: SchedulerConfig,
}

/// Why the daemon would not start.
#[derive(Debug, thiserror::Error)]
pub enum StartError {
    #[error("invalid configuration: {0}")]
    Config(#[from] crate::config::ConfigError),
    #[cfg(feature = "sim")]
    #[error("the simulated fleet: {0}")]
    Sim(#[from] crate::sim_fleet::SimFleetError),
    #[error(
        "radios of kind sim need the simulator, and this radiod was built without it (cargo \
         feature `sim`)"
    )]
    NoSimulator,
    /// Faults are a property of the simulated air only: never injected into real radios.
    #[cfg(feature = "sim")]
    #[error(
        "fault injection needs the simulated air (--sim N or radios of kind sim); this \
         configuration drives real radios, which faults never touch"
    )]
    FaultsNeedSim,
    #[error("radio {name}: {source}")]
    Radio {
        name: String,
        #[source]
        source: crate::radio::RadioError,
    },
    #[error("radios of kind sim and real Crazyradios cannot be mixed in one daemon")]
    MixedRadios,
    #[error("udp:// Crazyflies: {0}")]
    Udp(String),
    #[error("mocap source {index}: {what}")]
    Mocap { index: usize, what: String },
    #[error(transparent)]
    Recording(#[from] RecordingError),
    #[error("the computation network: {0}")]
    Network(#[from] crate::network::NetworkError),
    #[error(transparent)]
    LiveView(#[from] crate::live::LiveViewError),
}

/// The running daemon.
#[derive(Debug)]
pub struct Daemon {
    config: Arc<Config>,
    options: DaemonOptions,
    fleet: Arc<Sessions>,
    /// Grows once at most: by [`UDP_RADIO`], started on the first udp:// add at run time.
    schedulers: RwLock<BTreeMap<String, SchedulerHandle>>,
    /// The links of the [`UDP_RADIO`] scheduler's air, once it runs.
    udp: Mutex<Option<UdpAirHandle>>,
    recording: Recording,
    /// The Foxglove view, when `[daemon.live_view] enabled`.
    live: Option<crate::live::LiveView>,
    poses: PoseRouter,
    network: crate::network::NetworkHandle,
    #[cfg(feature = "sim")]
    world: Option<crate::sim_fleet::SharedWorld>,
    /// One per network mocap source (NatNet, VRPN), in config order.
    mocap_stats: Vec<tokio::sync::watch::Receiver<crate::mocap::MocapStats>>,
    /// The mocap sources' ends of the federation (crate::federation::mocap).
    mocap_links: crate::federation::mocap::MocapLinks,
    /// `sim://k` → (radio name, target), for Crazyflies added at run time.
    sim_slots: BTreeMap<u32, (String, Target)>,
    tasks: std::sync::Mutex<Vec<JoinHandle<()>>>,
    shutdown: CancellationToken,
}

impl Daemon {
    /// Build and start everything `config` describes. Everything stops when `shutdown` is
    /// cancelled or [`Daemon::stop`] is called.
    pub async fn start(
        config: Config,
        options: DaemonOptions,
        shutdown: CancellationToken,
    ) -> Result<Daemon, StartError> {
        config.validate()?;
        check_udp_radio_name(&config)?;
        let config = Arc::new(config);
        let sim_radios = config
            .radios
            .iter()
            .filter(|r| r.kind == RadioKind::Sim)
            .count();
        if sim_radios != 0 && sim_radios != config.radios.len() {
            return Err(StartError::MixedRadios);
        }
        warn_overloaded_radios(&config, &options);
        let recording = Recording::new(
            &config.daemon.recording_dir,
            config.daemon.recording.clone(),
        );
        if options.record {
            recording.start(None).await?;
        }

        let mut tasks = Vec::new();
        let started = if sim_radios > 0 {
            #[cfg(feature = "sim")]
            {
                air::sim::start(&config, &options, &shutdown, &mut tasks)?
            }
            #[cfg(not(feature = "sim"))]
            {
                return Err(air::no_simulator());
            }
        } else {
            #[cfg(feature = "sim")]
            if !options.sim.faults.faults.is_empty() {
                return Err(StartError::FaultsNeedSim);
            }
            air::usb::start(&config, &options, &shutdown).await?
        };
        let air::Started {
            mut schedulers,
            mut targets,
            sim_slots,
            #[cfg(feature = "sim")]
            world,
        } = started;
        #[cfg(feature = "sim")]
        let sim_packed = world.is_some();
        #[cfg(not(feature = "sim"))]
        let sim_packed = false;
        // udp:// Crazyflies: their own scheduler (see `start_udp_air`).
        let udp = start_udp_air(
            &config,
            &options,
            &shutdown,
            &mut tasks,
            &mut schedulers,
            &mut targets,
        )?;
        let (fleet_config, udp) = udp.unzip();

        let fleet = Sessions::start_with(
            fleet_config.as_ref().unwrap_or(config.as_ref()),
            &schedulers,
            shutdown.clone(),
            |cf| {
                targets
                    .get(&cf.name)
                    .copied()
                    .or_else(|| crate::fleet::default_target(&cf.uri))
            },
            |sc: &mut SessionConfig| {
                // One broadcast packet carries three thesis positions: the simulated radios
                // carry only thesis-firmware vehicles, all on their radio's channel.
                if sim_packed
                    && sc.cf.position_format == PositionFormat::ThesisUnicast
                    && !is_udp(&sc.crazyflie.uri)
                {
                    sc.cf.position_format = PositionFormat::ThesisPacked;
                }
            },
        )
        .await;
        let fleet = Arc::new(fleet);
        for (name, e) in fleet.failed() {
            tracing::error!(cf = %name, %e, "could not start a session");
        }

        let poses = PoseRouter::new(Arc::clone(&fleet), recording.clone());
        // Under [federation], each local source's frames are published too, and a
        // `federation` source takes another host's (crate::federation::mocap).
        let mut mocap_links = crate::federation::mocap::MocapLinks::new(&config);
        #[cfg(feature = "sim")]
        if let Some(w) = &world {
            air::sim::start_mocap(&config, w, &poses, &mocap_links, &shutdown, &mut tasks)?;
        }
        start_udp_truth_poses(&config, &fleet, &poses, &shutdown, &mut tasks);
        let mut mocap_stats = Vec::new();
        for (index, m) in config.mocap.iter().enumerate() {
            if m.kind == MocapKind::Sim {
                continue;
            }
            if m.kind == MocapKind::Federation {
                let stale = std::time::Duration::from_millis(u64::from(m.stale_after_ms));
                let (task, stats) = mocap_links
                    .spawn_inbox(
                        &m.room,
                        stale,
                        Arc::new(poses.clone()),
                        shutdown.child_token(),
                    )
                    .map_err(|e| StartError::Mocap {
                        index,
                        what: e.to_string(),
                    })?;
                mocap_stats.push(stats);
                tasks.push(tokio::spawn(async move {
                    let _ = task.await;
                }));
                continue;
            }
            let sink = mocap_links.tap(&m.room, Arc::new(poses.clone()));
            let source =
                crate::mocap::spawn_source(m, sink, shutdown.child_token()).map_err(|e| {
                    StartError::Mocap {
                        index,
                        what: e.to_string(),
                    }
                })?;
            mocap_stats.push(source.stats.clone());
            let task = source.task;
            tasks.push(tokio::spawn(async move {
                let _ = task.await;
            }));
        }
        tasks.extend(recording::spawn_pump(&fleet, &recording, &shutdown));
        // The computation network (netemu, issue 6): each session's `CfEvent::Computation`
        // goes to the router, deliveries to the receivers' schedulers (crate::network).
        let (network, net_tasks) =
            crate::network::daemon::start(&config, &fleet, &recording, None, &shutdown)?;
        tasks.extend(net_tasks);
        // The geofence and the network's edges, once a second, recorded and sent live alike.
        tasks.push(recording::spawn_scenes(
            &config,
            Arc::clone(&fleet),
            network.clone(),
            &recording,
            &shutdown,
        ));
        // The live view (off by default): fed through the recording's tap, so from the same
        // places as the recorder (crate::live).
        let live = if config.daemon.live_view.enabled {
            let (view, task) =
                crate::live::start(&config.daemon.live_view, &recording, shutdown.child_token())
                    .await?;
            tasks.push(task);
            Some(view)
        } else {
            None
        };

        Ok(Daemon {
            config,
            options,
            fleet,
            schedulers: RwLock::new(schedulers),
            udp: Mutex::new(udp),
            recording,
            live,
            poses,
            network,
            #[cfg(feature = "sim")]
            world,
            mocap_stats,
            mocap_links,
            sim_slots,
            tasks: std::sync::Mutex::new(tasks),
            shutdown,
        })
    }

    pub fn config(&self) -> &Arc<Config> {
        &self.config
    }

    pub fn fleet(&self) -> &Arc<Sessions> {
        &self.fleet
    }

    /// One session, by name.
    pub fn session(&self, name: &str) -> Result<crate::fleet::SessionHandle, SessionError> {
        self.fleet.session(name)
    }

    /// Add a Crazyflie at run time: the radio is the config's `radio`, else the radio that
    /// already serves the URI's channel and rate, else the only radio. A udp:// Crazyflie goes
    /// on the [`UDP_RADIO`] scheduler, which starts now if it does not run yet (module docs).
    /// Its session starts at once (watch its state for Ready).
    pub async fn add_cf(
        &self,
        cf: CrazyflieConfig,
    ) -> Result<crate::fleet::SessionHandle, SessionError> {
        if self.fleet.session(&cf.name).is_ok() {
            return Err(SessionError::FailedPrecondition(format!(
                "a Crazyflie named {:?} is already in the fleet",
                cf.name
            )));
        }
        let uri = cf.uri.to_string();
        if self.fleet.sessions().iter().any(|(n, _)| {
            self.fleet
                .crazyflie_config(n)
                .is_ok_and(|c| c.uri == cf.uri)
        }) {
            return Err(SessionError::FailedPrecondition(format!(
                "{uri} is already in the fleet"
            )));
        }
        let mut udp_link = None;
        let (radio, target) = match &cf.uri {
            crtp::uri::Uri::Udp(u) => {
                if let Some(r) = cf.radio.as_deref().filter(|r| *r != UDP_RADIO) {
                    return Err(SessionError::InvalidArgument(format!(
                        "{uri}: udp:// Crazyflies run on the scheduler {UDP_RADIO:?}, not {r:?} \
                         (leave `radio` out)"
                    )));
                }
                let air = self.udp_air()?;
                let target = air.add(u).await.map_err(|e| udp_add_error(&uri, e))?;
                udp_link = Some((air, u.clone()));
                (UDP_RADIO.to_owned(), target)
            }
            crtp::uri::Uri::Sim(k) => self.sim_slots.get(k).cloned().ok_or_else(|| {
                SessionError::FailedPrecondition(if self.sim_packed() {
                    format!(
                        "{uri}: the simulated world has vehicles sim://1..sim://{}",
                        self.sim_slots.len()
                    )
                } else {
                    format!("{uri}: this daemon runs no simulated world")
                })
            })?,
            _ => {
                let target = crate::fleet::default_target(&cf.uri).ok_or_else(|| {
                    SessionError::InvalidArgument(format!("{uri}: not a radio:// URI"))
                })?;
                let radio = match &cf.radio {
                    Some(r) => r.clone(),
                    None => self.radio_serving(target).ok_or_else(|| {
                        SessionError::FailedPrecondition(format!(
                            "no Crazyradio serves {uri}: name one in `radio`"
                        ))
                    })?,
                };
                (radio, target)
            }
        };
        let scheduler = self.schedulers_read().get(&radio).cloned();
        let Some(scheduler) = scheduler else {
            if let Some((air, u)) = &udp_link {
                air.remove(u);
            }
            return Err(SessionError::FailedPrecondition(format!(
                "no radio named {radio:?}"
            )));
        };
        let packed = self.sim_packed() && udp_link.is_none();
        let mut cf = cf;
        cf.radio = Some(radio);
        let name = cf.name.clone();
        let agent = cf.agent;
        let body = cf.rigid_body().to_owned();
        let added = self
            .fleet
            .add(&self.config, cf, &scheduler, target, |sc| {
                if packed && sc.cf.position_format == PositionFormat::ThesisUnicast {
                    sc.cf.position_format = PositionFormat::ThesisPacked;
                }
            })
            .await;
        let h = match added {
            Ok(h) => h,
            Err(e) => {
                if let Some((air, u)) = &udp_link {
                    air.remove(u);
                }
                return Err(e);
            }
        };
        if udp_link.is_some() && has_sim_mocap(&self.config) {
            // Ends with the session.
            let _truth = spawn_udp_truth_pose(body, &h, &self.poses, &self.shutdown);
        }
        // Runs until the session ends.
        let _pump =
            recording::spawn_pump_for(name, &h, self.recording.clone(), self.shutdown.clone());
        if let Some(agent) = agent {
            let route = crate::network::daemon::route(&h);
            if let Err(e) = self.network.set_agent(agent, route).await {
                tracing::error!(cf = %h.name(), %e, "not added to the computation network");
            }
            let _pump = crate::network::daemon::attach(&self.network, agent, &h, &self.shutdown);
        }
        Ok(h)
    }

    /// Remove a Crazyflie: emergency-stops nothing; an airborne one should be landed first
    /// (the API refuses to remove an airborne Crazyflie).
    /// A udp:// Crazyflie's link leaves the air too, so that its URI can be added again.
    pub async fn remove_cf(&self, name: &str) -> Result<(), SessionError> {
        let cf = self.fleet.crazyflie_config(name).ok();
        let agent = cf.as_ref().and_then(|c| c.agent);
        self.fleet.remove(name).await?;
        if let Some(crtp::uri::Uri::Udp(u)) = cf.map(|c| c.uri) {
            // The session is off the scheduler: nothing addresses the link any more.
            let air = self
                .udp
                .lock()
                .unwrap_or_else(PoisonError::into_inner)
                .clone();
            if let Some(air) = air {
                air.remove(&u);
            }
        }
        if let Some(agent) = agent {
            // Its copies are counted as unreachable from now on; its edges stay.
            let _ = self.network.remove_agent(agent).await;
        }
        Ok(())
    }

    fn schedulers_read(&self) -> std::sync::RwLockReadGuard<'_, BTreeMap<String, SchedulerHandle>> {
        self.schedulers
            .read()
            .unwrap_or_else(PoisonError::into_inner)
    }

    /// The links of the [`UDP_RADIO`] scheduler's air; starts that scheduler (over an air
    /// without links) if it does not run yet.
    fn udp_air(&self) -> Result<UdpAirHandle, SessionError> {
        use crate::radio::udp::{UdpAir, UdpAirConfig};
        let mut udp = self.udp.lock().unwrap_or_else(PoisonError::into_inner);
        if let Some(air) = &*udp {
            return Ok(air.clone());
        }
        if self.config.radios.iter().any(|r| r.name == UDP_RADIO) {
            return Err(SessionError::FailedPrecondition(format!(
                "udp:// Crazyflies run on a scheduler named {UDP_RADIO:?}: rename the \
                 [[radio]] of that name"
            )));
        }
        if self.shutdown.is_cancelled() {
            return Err(SessionError::Unavailable(
                "the daemon is stopping".to_owned(),
            ));
        }
        let mut schedulers = self
            .schedulers
            .write()
            .unwrap_or_else(PoisonError::into_inner);
        if schedulers.contains_key(UDP_RADIO) {
            return Err(SessionError::FailedPrecondition(format!(
                "a scheduler named {UDP_RADIO:?} already runs"
            )));
        }
        let air = UdpAir::new(UdpAirConfig::default());
        let handle = air.handle();
        let (scheduler, task) =
            spawn_udp_scheduler(&self.config, &self.options, &self.shutdown, air);
        self.tasks
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .push(task);
        schedulers.insert(UDP_RADIO.to_owned(), scheduler);
        tracing::info!("started the {UDP_RADIO:?} scheduler for udp:// Crazyflies");
        *udp = Some(handle.clone());
        Ok(handle)
    }

    /// The radio that already carries a Crazyflie on `target`'s channel and rate, else the only
    /// radio ([`UDP_RADIO`] aside: it carries only udp:// Crazyflies).
    fn radio_serving(&self, target: Target) -> Option<String> {
        for (n, _) in self.fleet.sessions() {
            let Ok(c) = self.fleet.crazyflie_config(&n) else {
                continue;
            };
            let Some(t) = crate::fleet::default_target(&c.uri) else {
                continue;
            };
            if t.channel == target.channel && t.rate == target.rate {
                if let Some(r) = c.radio {
                    return Some(r);
                }
            }
        }
        let schedulers = self.schedulers_read();
        let mut radios = schedulers.keys().filter(|n| n.as_str() != UDP_RADIO);
        match (radios.next(), radios.next()) {
            (Some(only), None) => Some(only.clone()),
            _ => None,
        }
    }

    /// The scheduler of each radio, by the radio's name in the config, and [`UDP_RADIO`]'s
    /// while it runs: a snapshot (handles are cheap clones), since the UDP scheduler may start
    /// at run time.
    pub fn schedulers(&self) -> BTreeMap<String, SchedulerHandle> {
        self.schedulers_read().clone()
    }

    pub fn recording(&self) -> &Recording {
        &self.recording
    }

    /// The live Foxglove view, when it runs (`[daemon.live_view]`).
    pub fn live_view(&self) -> Option<&crate::live::LiveView> {
        self.live.as_ref()
    }

    pub fn poses(&self) -> &PoseRouter {
        &self.poses
    }

    /// The computation network (graph, link models, statistics, live trace).
    pub fn network(&self) -> &crate::network::NetworkHandle {
        &self.network
    }

    /// Each network mocap source's rate, age and error counters (config order, sim left out).
    pub fn mocap_stats(&self) -> &[tokio::sync::watch::Receiver<crate::mocap::MocapStats>] {
        &self.mocap_stats
    }

    /// What the federation connects to publish and take mocap frames.
    pub fn mocap_links(&self) -> &crate::federation::mocap::MocapLinks {
        &self.mocap_links
    }

    /// Whether the radios are simulated (their Crazyflies then take packed thesis positions).
    fn sim_packed(&self) -> bool {
        #[cfg(feature = "sim")]
        {
            self.world.is_some()
        }
        #[cfg(not(feature = "sim"))]
        {
            false
        }
    }

    /// The simulated world, when the radios are simulated (tests inspect the truth here).
    #[cfg(feature = "sim")]
    pub fn sim_world(&self) -> Option<&crate::sim_fleet::SharedWorld> {
        self.world.as_ref()
    }

    pub fn shutdown_token(&self) -> &CancellationToken {
        &self.shutdown
    }

    /// Wait until every session has left Connecting/Initializing, or `timeout`.
    pub async fn wait_started(&self, timeout: Duration) -> BTreeMap<String, SessionState> {
        self.fleet.wait_started(timeout).await
    }

    /// Stop every task and finish the recording (if one is running). Returns the file, if any.
    /// A second call finds nothing left to stop.
    /// Lands every Crazyflie in the air (taking off or flying; one already landing goes on)
    /// and waits until none is airborne, for at most `within`: what a stop asks before the
    /// daemon lets go of the radios (`docs/daemon.md`, "Shutdown"). Returns the ones still
    /// airborne at the end, or out of reach (Lost: in the air or not, such a vehicle is in its
    /// firmware's hands, as after any link loss), with their state.
    pub async fn land_airborne(&self, within: Duration) -> Vec<(String, SessionState)> {
        let sessions = self.fleet.sessions();
        let started = tokio::time::Instant::now();
        let mut landing = 0usize;
        for (name, h) in &sessions {
            if matches!(h.state(), SessionState::TakingOff | SessionState::Flying) {
                match h.land().await {
                    Ok(()) => landing += 1,
                    Err(e) => {
                        tracing::warn!(cf = %name, %e, "could not start a landing on the way out")
                    }
                }
            }
        }
        if landing > 0 {
            tracing::info!(crazyflies = landing, "landing before the stop");
        }
        let _ = tokio::time::timeout(within, async {
            for (_, h) in &sessions {
                h.wait_for(|s| !s.is_airborne()).await;
            }
        })
        .await;
        let left: Vec<(String, SessionState)> = sessions
            .into_iter()
            .map(|(n, h)| (n, h.state()))
            .filter(|(_, s)| s.is_airborne() || *s == SessionState::Lost)
            .collect();
        if landing > 0 && left.is_empty() {
            tracing::info!(
                seconds = format!("{:.1}", started.elapsed().as_secs_f64()),
                "every vehicle is down"
            );
        }
        left
    }

    pub async fn stop(&self) -> Option<RecordingInfo> {
        self.shutdown.cancel();
        let tasks = std::mem::take(
            &mut *self
                .tasks
                .lock()
                .unwrap_or_else(std::sync::PoisonError::into_inner),
        );
        for t in tasks {
            let _ = t.await;
        }
        self.recording.stop().await.ok().flatten()
    }
}

/// Every scheduler's settings: `base` (the daemon's options) with the file's `[scheduler]`
/// keys and `[safety] estop_repeats` applied.
pub fn scheduler_config(config: &Config, base: SchedulerConfig) -> SchedulerConfig {
    let ms = |v: u32| Duration::from_millis(u64::from(v));
    let s = &config.scheduler;
    let mut out = base;
    let core = &mut out.core;
    core.estop_repeats = config.safety.estop_repeats;
    if let Some(b) = s.burst {
        core.burst = b;
    }
    if let Some(v) = s.defer_switch_max_ms {
        core.defer_switch_max = ms(v);
    }
    if let Some(v) = s.coalesce_window_ms {
        core.coalesce_window = ms(v);
    }
    if let Some(v) = s.poll_idle_ms {
        core.poll.idle_interval = ms(v);
    }
    if let Some(v) = s.poll_busy_ms {
        core.poll.busy_interval = ms(v);
    }
    out
}

/// A radio whose modelled load (`radio::budget`) does not fit in a 10 ms mocap frame still
/// flies, but something gives: computation packets are dropped oldest first, log comes late,
/// requests wait. Said once at start, with the figures.
fn warn_overloaded_radios(config: &Config, options: &DaemonOptions) {
    #[cfg(feature = "sim")]
    let sim = options.sim.dongle;
    #[cfg(not(feature = "sim"))]
    let sim = {
        let _ = options;
        crate::radio::sim::SimDongle::default()
    };
    for (radio, dongle, b) in crate::radio::budget::overloaded(config, sim) {
        tracing::warn!(
            radio,
            ?dongle,
            "this radio's load needs more than a 10 ms mocap frame of air time in the model \
             ({b}): expect dropped computation packets, late log and slow requests; put some \
             Crazyflies on another radio (docs/daemon.md, \"The simulated fleet's layout\")"
        );
    }
}
