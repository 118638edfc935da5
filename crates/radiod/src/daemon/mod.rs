//! The daemon: everything `radiod` runs, wired together from a [`Config`].
//!
//! ```text
//!  radios (rusb threads or the simulated air) ─▶ one scheduler task per radio
//!  sessions (one per Crazyflie) ─▶ their radio's scheduler
//!  mocap source ─▶ PoseRouter ─▶ SessionHandle::set_pose (latest wins) + recorder
//!  sessions' events ─▶ recorder pump ─▶ Recording (MCAP)
//! ```
//!
//! [`Daemon::start`] builds it all and returns once every session has been started (not once
//! every Crazyflie is connected: a missing one never holds the others up; see
//! [`Daemon::wait_started`]). [`Daemon::stop`] cancels everything and finishes the recording,
//! so a SIGTERM or SIGINT leaves a complete MCAP file.
//!
//! # Simulated radios
//! A config whose radios are all `kind = "sim"` runs over [`crate::sim_fleet::SimAir`]: one
//! simulated world with the C firmware core in every vehicle, in tokio's clock (virtual under a
//! paused test runtime, real in the binary). Its layout is [`Config::sim`]'s: `sim://k` is
//! vehicle `k − 1`, four per radio, radio `r` named `sim<r>`; a config that puts a `sim://`
//! Crazyflie elsewhere is refused with [`StartError::SimLayout`]. The simulated mocap source
//! (`kind = "sim"`) reads the world's motion-capture model.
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

pub mod pose;
pub mod recording;
#[cfg(test)]
mod tests;

use std::collections::BTreeMap;
use std::sync::{Arc, Mutex, PoisonError, RwLock};
use std::time::Duration;

use tokio::task::JoinHandle;
use tokio_util::sync::CancellationToken;

pub use self::pose::{PoseRouter, PoseStats};
pub use self::recording::{Recording, RecordingError, RecordingInfo};
use crate::config::{Config, CrazyflieConfig, MocapKind, RadioKind};
use crate::fleet::{Fleet, SessionConfig, SessionError, SessionState};
use crate::mocap::BodyPose;
use crate::radio::udp::{UdpAirError, UdpAirHandle};
use crate::radio::Target;
use crate::scheduler::{PositionFormat, SchedulerConfig, SchedulerHandle};

/// How the simulated parts behave (ignored without simulated radios).
#[derive(Debug, Clone, PartialEq)]
pub struct SimOptions {
    pub seed: u64,
    pub profile: sim::Profile,
    pub dongle: crate::radio::sim::SimDongle,
    pub link: crate::radio::sim::LinkModel,
    /// Overrides of the world (sensors, UWB target, start positions); `vehicle_count`, `seed`
    /// and `profile` always come from the fields above and the config.
    pub world: sim::WorldConfig,
}

impl Default for SimOptions {
    fn default() -> Self {
        SimOptions {
            seed: 1,
            profile: sim::params::THESIS_240MAH,
            dongle: crate::radio::sim::SimDongle::Pa,
            link: crate::radio::sim::LinkModel::default(),
            world: sim::WorldConfig::default(),
        }
    }
}

/// Everything [`Daemon::start`] needs besides the config.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct DaemonOptions {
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
    #[error("the simulated fleet: {0}")]
    Sim(#[from] crate::sim_fleet::SimFleetError),
    #[error(
        "simulated Crazyflie {name}: the simulated layout puts {uri} on radio {want}, not {got} \
         (use `radiod --sim N`, or follow examples/sim.toml)"
    )]
    SimLayout {
        name: String,
        uri: String,
        want: String,
        got: String,
    },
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
}

/// The running daemon.
#[derive(Debug)]
pub struct Daemon {
    config: Arc<Config>,
    options: DaemonOptions,
    fleet: Arc<Fleet>,
    /// Grows once at most: by [`UDP_RADIO`], started on the first udp:// add at run time.
    schedulers: RwLock<BTreeMap<String, SchedulerHandle>>,
    /// The links of the [`UDP_RADIO`] scheduler's air, once it runs.
    udp: Mutex<Option<UdpAirHandle>>,
    recording: Recording,
    poses: PoseRouter,
    network: crate::network::NetworkHandle,
    world: Option<crate::sim_fleet::SharedWorld>,
    /// One per network mocap source (NatNet, VRPN), in config order.
    mocap_stats: Vec<tokio::sync::watch::Receiver<crate::mocap::MocapStats>>,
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
        let recording = Recording::new(&config.daemon.recording_dir);
        if options.record {
            recording.start(None).await?;
        }

        let mut tasks = Vec::new();
        let (mut schedulers, mut targets, world, sim_slots) = if sim_radios > 0 {
            start_sim_air(&config, &options, &shutdown, &mut tasks)?
        } else {
            start_real_radios(&config, &options, &shutdown).await?
        };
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

        let sim_packed = world.is_some();
        let fleet = Fleet::start_with(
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
        if let Some(w) = &world {
            start_sim_mocap(&config, w, &poses, &shutdown, &mut tasks)?;
        }
        start_udp_truth_poses(&config, &fleet, &poses, &shutdown, &mut tasks);
        let mut mocap_stats = Vec::new();
        for (index, m) in config.mocap.iter().enumerate() {
            if m.kind == MocapKind::Sim {
                continue;
            }
            let sink: Arc<dyn crate::mocap::PoseSink> = Arc::new(poses.clone());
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

        Ok(Daemon {
            config,
            options,
            fleet,
            schedulers: RwLock::new(schedulers),
            udp: Mutex::new(udp),
            recording,
            poses,
            network,
            world,
            mocap_stats,
            sim_slots,
            tasks: std::sync::Mutex::new(tasks),
            shutdown,
        })
    }

    pub fn config(&self) -> &Arc<Config> {
        &self.config
    }

    pub fn fleet(&self) -> &Arc<Fleet> {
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
                SessionError::FailedPrecondition(format!(
                    "{uri}: the simulated world has vehicles sim://1..sim://{}",
                    self.sim_slots.len()
                ))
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
        let packed = self.world.is_some() && udp_link.is_none();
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

    /// The simulated world, when the radios are simulated (tests inspect the truth here).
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

type Started = (
    BTreeMap<String, SchedulerHandle>,
    BTreeMap<String, Target>,
    Option<crate::sim_fleet::SharedWorld>,
    BTreeMap<u32, (String, Target)>,
);

fn start_sim_air(
    config: &Config,
    options: &DaemonOptions,
    shutdown: &CancellationToken,
    tasks: &mut Vec<JoinHandle<()>>,
) -> Result<Started, StartError> {
    use crate::sim_fleet::{SimAir, SimFleetConfig};
    // The world has as many vehicles as the highest sim:// number.
    let count = config
        .crazyflies
        .iter()
        .filter_map(|c| match c.uri {
            crtp::uri::Uri::Sim(k) => usize::try_from(k).ok(),
            _ => None,
        })
        .max()
        .unwrap_or(0);
    let mut cfg = SimFleetConfig::new(
        count,
        options.sim.seed,
        options.sim.profile,
        options.sim.dongle,
    );
    cfg.link = options.sim.link;
    cfg.world = options.sim.world;
    cfg.scheduler = scheduler_config(config, options.scheduler);
    let air = SimAir::start(cfg, shutdown.child_token())?;
    let mut targets = BTreeMap::new();
    for c in &config.crazyflies {
        let crtp::uri::Uri::Sim(k) = c.uri else {
            continue;
        };
        let Some(slot) = usize::try_from(k)
            .ok()
            .and_then(|k| k.checked_sub(1))
            .and_then(|v| air.cfs.iter().find(|s| s.vehicle == v))
        else {
            continue;
        };
        let want = air.radio_names.get(slot.radio).cloned().unwrap_or_default();
        let got = c.radio.clone().unwrap_or_default();
        if want != got && !(got.is_empty() && air.radio_names.len() == 1) {
            return Err(StartError::SimLayout {
                name: c.name.clone(),
                uri: c.uri.to_string(),
                want,
                got,
            });
        }
        targets.insert(c.name.clone(), slot.target);
    }
    let schedulers = air
        .radio_names
        .iter()
        .cloned()
        .zip(air.handles.iter().cloned())
        .collect();
    let world = air.world.clone();
    let slots = air
        .cfs
        .iter()
        .filter_map(|c| {
            let k = u32::try_from(c.vehicle + 1).ok()?;
            Some((k, (air.radio_names.get(c.radio)?.clone(), c.target)))
        })
        .collect();
    tasks.push(air.driver);
    for s in air.schedulers {
        tasks.push(tokio::spawn(async move {
            let _ = s.await;
        }));
    }
    Ok((schedulers, targets, Some(world), slots))
}

async fn start_real_radios(
    config: &Config,
    options: &DaemonOptions,
    shutdown: &CancellationToken,
) -> Result<Started, StartError> {
    let mut schedulers = BTreeMap::new();
    if config.radios.is_empty() {
        return Ok((schedulers, BTreeMap::new(), None, BTreeMap::new()));
    }
    let ctx = rusb::Context::new().map_err(|e| StartError::Radio {
        name: "usb".to_owned(),
        source: crate::radio::RadioError::from_usb(e, "libusb"),
    })?;
    for r in &config.radios {
        let wanted = match &r.dongle {
            None => crtp::uri::Dongle::Any,
            Some(crate::config::DongleSpec::Index(n)) => crtp::uri::Dongle::Index(*n),
            Some(crate::config::DongleSpec::Serial(s)) => crtp::uri::Serial::new(s)
                .map(crtp::uri::Dongle::Serial)
                .map_err(|e| StartError::Radio {
                    name: r.name.clone(),
                    source: crate::radio::RadioError::NotFound {
                        wanted: format!("{s} ({e})"),
                        found: 0,
                    },
                })?,
        };
        let (handle, info) =
            crate::radio::usb_backend::open_dongle(&ctx, &wanted).map_err(|source| {
                StartError::Radio {
                    name: r.name.clone(),
                    source,
                }
            })?;
        tracing::info!(radio = %r.name, dongle = %info.describe(), "opening");
        let radio = crate::radio::RadioThread::open(handle, open_config(r))
            .await
            .map_err(|source| StartError::Radio {
                name: r.name.clone(),
                source,
            })?;
        let (h, _join) = crate::scheduler::spawn(
            radio,
            scheduler_config(config, options.scheduler),
            shutdown.child_token(),
        );
        schedulers.insert(r.name.clone(), h);
    }
    Ok((schedulers, BTreeMap::new(), None, BTreeMap::new()))
}

fn start_sim_mocap(
    config: &Config,
    world: &crate::sim_fleet::SharedWorld,
    poses: &PoseRouter,
    shutdown: &CancellationToken,
    tasks: &mut Vec<JoinHandle<()>>,
) -> Result<(), StartError> {
    let Some(index) = config.mocap.iter().position(|m| m.kind == MocapKind::Sim) else {
        return Ok(());
    };
    // The world's vehicles are named cf1..cfN after their sim:// number; the config's
    // Crazyflies track the vehicle of their URI, whatever their own name.
    let mut bodies = Vec::new();
    let mut names = Vec::new();
    for c in &config.crazyflies {
        if let crtp::uri::Uri::Sim(k) = c.uri {
            bodies.push(format!("cf{k}"));
            names.push(c.rigid_body.clone().unwrap_or_else(|| c.name.clone()));
        }
    }
    let router = poses.clone();
    let task = crate::mocap::sim::spawn_frames(
        world.clone(),
        &bodies,
        Duration::from_millis(10),
        move |frames| {
            let batch: Vec<BodyPose> = frames
                .iter()
                .filter_map(|f| {
                    let body = names.get(f.body)?;
                    let q = f.frame.attitude;
                    Some(BodyPose {
                        body: body.clone(),
                        position_ned_m: [
                            f.frame.position_ned_m.x as f32,
                            f.frame.position_ned_m.y as f32,
                            f.frame.position_ned_m.z as f32,
                        ],
                        quaternion: [q.x as f32, q.y as f32, q.z as f32, q.w as f32],
                        yaw_rad: f.frame.yaw_rad as f32,
                        captured: tokio::time::Instant::now()
                            .checked_sub(f.age)
                            .unwrap_or_else(tokio::time::Instant::now),
                    })
                })
                .collect();
            router.route(&batch);
        },
        shutdown.child_token(),
    )
    .map_err(|e| StartError::Mocap {
        index,
        what: e.to_string(),
    })?;
    tasks.push(tokio::spawn(async move {
        let _ = task.await;
    }));
    Ok(())
}

// ---------------------------------------------------------------------------------------------
// Crazyflies over UDP (module docs, "Crazyflies over UDP").

/// How to open the dongle of `[[radio]]` `r`: its `power_dbm` and `arc`, the rest default.
pub fn open_config(r: &crate::config::RadioSection) -> crate::radio::OpenConfig {
    use crtp::usb::Power;
    let mut o = crate::radio::OpenConfig::default();
    o.radio.arc = r.arc;
    // Validation allows only these four.
    o.radio.power = match r.power_dbm {
        -18 => Power::Neg18Dbm,
        -12 => Power::Neg12Dbm,
        -6 => Power::Neg6Dbm,
        _ => Power::Dbm0,
    };
    o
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

/// The name of the scheduler that carries every `udp://` Crazyflie.
pub const UDP_RADIO: &str = "udp";

fn is_udp(uri: &crtp::uri::Uri) -> bool {
    matches!(uri, crtp::uri::Uri::Udp(_))
}

/// udp:// Crazyflies run on the scheduler [`UDP_RADIO`]: no `[[radio]]` may have its name.
fn check_udp_radio_name(config: &Config) -> Result<(), StartError> {
    let udp = config.crazyflies.iter().any(|c| is_udp(&c.uri));
    if udp && config.radios.iter().any(|r| r.name == UDP_RADIO) {
        return Err(StartError::Udp(format!(
            "they run on a scheduler named {UDP_RADIO:?}: rename the [[radio]] of that name"
        )));
    }
    Ok(())
}

/// A runtime udp:// add's error as the API's: a duplicate is the fleet's "already in the
/// fleet"; a bad host an invalid argument; a full table a failed precondition.
fn udp_add_error(uri: &str, e: UdpAirError) -> SessionError {
    match e {
        UdpAirError::Duplicate { .. } => {
            SessionError::FailedPrecondition(format!("{uri} is already in the fleet"))
        }
        UdpAirError::Full { .. } => SessionError::FailedPrecondition(e.to_string()),
        UdpAirError::Resolve { .. } | UdpAirError::NoAddress { .. } => {
            SessionError::InvalidArgument(e.to_string())
        }
        UdpAirError::Socket { .. } => SessionError::Unavailable(e.to_string()),
    }
}

/// The [`UDP_RADIO`] scheduler over `air`, and the task that awaits it.
fn spawn_udp_scheduler(
    config: &Config,
    options: &DaemonOptions,
    shutdown: &CancellationToken,
    air: crate::radio::udp::UdpAir,
) -> (SchedulerHandle, JoinHandle<()>) {
    use crate::radio::sim::{SimRadio, SimRadioConfig};
    use crate::radio::udp::UdpAir;
    let radio = SimRadio::new(
        SimRadioConfig {
            dongle: UdpAir::dongle(),
            timing: UdpAir::timing(),
            seed: options.sim.seed,
            ..SimRadioConfig::default()
        },
        Box::new(air),
    );
    let (h, join) = crate::scheduler::spawn(
        radio,
        scheduler_config(config, options.scheduler),
        shutdown.child_token(),
    );
    let task = tokio::spawn(async move {
        let _ = join.await;
    });
    (h, task)
}

/// Start the UDP scheduler if the config has `udp://` Crazyflies: add it to `schedulers` and
/// their synthetic targets to `targets`, and return the config the fleet should start from
/// (the same, with `radio = "udp"` on those Crazyflies so that the fleet finds their scheduler
/// among several) and the handle to the air's links. `None`: no udp:// Crazyflie.
fn start_udp_air(
    config: &Config,
    options: &DaemonOptions,
    shutdown: &CancellationToken,
    tasks: &mut Vec<JoinHandle<()>>,
    schedulers: &mut BTreeMap<String, SchedulerHandle>,
    targets: &mut BTreeMap<String, Target>,
) -> Result<Option<(Config, UdpAirHandle)>, StartError> {
    use crate::radio::udp::{UdpAir, UdpAirConfig};
    if !config.crazyflies.iter().any(|c| is_udp(&c.uri)) {
        return Ok(None);
    }
    check_udp_radio_name(config)?;
    if schedulers.contains_key(UDP_RADIO) {
        return Err(StartError::Udp(format!(
            "a scheduler named {UDP_RADIO:?} already runs"
        )));
    }
    let mut air = UdpAir::new(UdpAirConfig::default());
    let mut fleet_config = config.clone();
    for c in &mut fleet_config.crazyflies {
        let crtp::uri::Uri::Udp(u) = &c.uri else {
            continue;
        };
        let target = air
            .add(u)
            .map_err(|e| StartError::Udp(format!("{}: {e}", c.name)))?;
        targets.insert(c.name.clone(), target);
        c.radio = Some(UDP_RADIO.to_owned());
    }
    let handle = air.handle();
    let (h, task) = spawn_udp_scheduler(config, options, shutdown, air);
    tasks.push(task);
    schedulers.insert(UDP_RADIO.to_owned(), h);
    Ok(Some((fleet_config, handle)))
}

/// Whether a `kind = "sim"` mocap source is configured (udp:// Crazyflies then take their
/// poses from their truth log block).
fn has_sim_mocap(config: &Config) -> bool {
    config.mocap.iter().any(|m| m.kind == MocapKind::Sim)
}

/// With a `kind = "sim"` mocap source, each udp:// Crazyflie of the config gets its truth-pose
/// task ([`spawn_udp_truth_pose`]).
fn start_udp_truth_poses(
    config: &Config,
    fleet: &Arc<Fleet>,
    poses: &PoseRouter,
    shutdown: &CancellationToken,
    tasks: &mut Vec<JoinHandle<()>>,
) {
    if !has_sim_mocap(config) {
        return;
    }
    for c in config.crazyflies.iter().filter(|c| is_udp(&c.uri)) {
        let Ok(h) = fleet.session(&c.name) else {
            continue;
        };
        tasks.push(spawn_udp_truth_pose(
            c.rigid_body().to_owned(),
            &h,
            poses,
            shutdown,
        ));
    }
}

/// One udp:// Crazyflie's poses from its ground-truth log block (`sim.x/y/z`, cfsim's ENU,
/// converted to NED; yaw from `stateEstimate.yaw`) as rigid body `body`: a small task reading
/// the session's events, which ends with the session or at shutdown. A lagging reader loses
/// the oldest samples (the session's broadcast), which only makes the next pose the freshest.
fn spawn_udp_truth_pose(
    body: String,
    h: &crate::fleet::SessionHandle,
    poses: &PoseRouter,
    shutdown: &CancellationToken,
) -> JoinHandle<()> {
    use tokio::sync::broadcast::error::RecvError;
    let mut events = h.subscribe();
    // The status watch closes when the session ends (the events channel would not: every
    // handle holds its sender).
    let mut status = h.status();
    let scheduler = h.scheduler().clone();
    let router = poses.clone();
    let token = shutdown.child_token();
    tokio::spawn(async move {
        loop {
            let e = tokio::select! {
                _ = token.cancelled() => break,
                r = status.changed() => {
                    if r.is_err() {
                        break;
                    }
                    continue;
                }
                e = events.recv() => e,
            };
            match e {
                Ok(crate::fleet::CfEvent::Log { at, values, .. }) => {
                    let age = scheduler.now().saturating_sub(at);
                    let now = tokio::time::Instant::now();
                    let captured = now.checked_sub(age).unwrap_or(now);
                    if let Some(p) = truth_pose(&body, &values, captured) {
                        router.route(std::slice::from_ref(&p));
                    }
                }
                Ok(_) | Err(RecvError::Lagged(_)) => {}
                Err(RecvError::Closed) => break,
            }
        }
    })
}

/// A pose from one log sample with `sim.x`, `sim.y`, `sim.z` (ENU metres), if it has them.
/// `captured`: when the sample arrived (the transport from cfsim is the only latency).
fn truth_pose(
    body: &str,
    values: &[(String, f64)],
    captured: tokio::time::Instant,
) -> Option<BodyPose> {
    let get = |n: &str| values.iter().find(|(k, _)| k == n).map(|(_, v)| *v);
    let (x, y, z) = (get("sim.x")?, get("sim.y")?, get("sim.z")?);
    // ENU degrees to NED radians: yaw negated.
    let yaw = get("stateEstimate.yaw").map_or(0.0, |d| -d.to_radians());
    let half = yaw / 2.0;
    Some(BodyPose {
        body: body.to_owned(),
        position_ned_m: [x as f32, -y as f32, -z as f32],
        quaternion: [0.0, 0.0, half.sin() as f32, half.cos() as f32],
        yaw_rad: yaw as f32,
        captured,
    })
}

#[cfg(test)]
mod udp_tests {
    use super::tests::config;
    use super::*;

    fn sample(vals: &[(&str, f64)]) -> Vec<(String, f64)> {
        vals.iter().map(|(k, v)| ((*k).to_owned(), *v)).collect()
    }

    #[test]
    fn truth_pose_is_enu_to_ned_with_the_estimated_yaw() {
        let v = sample(&[
            ("sim.x", 1.0),
            ("sim.y", 2.0),
            ("sim.z", 0.5),
            ("stateEstimate.yaw", 90.0),
        ]);
        let t = tokio::time::Instant::now();
        let p = truth_pose("cf1", &v, t).unwrap();
        assert_eq!(p.body, "cf1");
        assert_eq!(p.position_ned_m, [1.0, -2.0, -0.5]);
        assert!((p.yaw_rad + std::f32::consts::FRAC_PI_2).abs() < 1e-6);
        let [_, _, qz, qw] = p.quaternion;
        assert!((qz + 0.5f32.sqrt()).abs() < 1e-6 && (qw - 0.5f32.sqrt()).abs() < 1e-6);
        assert_eq!(p.captured, t);
        // No yaw in the block: 0. A block without the truth: no pose.
        let v = sample(&[("sim.x", 0.0), ("sim.y", 0.0), ("sim.z", 0.0)]);
        assert_eq!(truth_pose("cf1", &v, t).unwrap().yaw_rad, 0.0);
        assert!(truth_pose("cf1", &sample(&[("pm.vbat", 4.0)]), t).is_none());
    }

    /// A udp:// Crazyflie like cfsim's: no radio, no agent, a truth log block.
    fn udp_cf(name: &str, port: u16) -> CrazyflieConfig {
        let mut u = Config::sim(1).crazyflies[0].clone();
        u.name = name.to_owned();
        u.uri = format!("udp://127.0.0.1:{port}").parse().unwrap();
        u.radio = None;
        u.agent = None;
        u.rigid_body = None;
        u.computation = Default::default();
        u.log.push(crate::config::LogBlock {
            name: "truth".to_owned(),
            period_ms: 10,
            variables: vec!["sim.x".into(), "sim.y".into(), "sim.z".into()],
        });
        u
    }

    #[tokio::test]
    async fn a_runtime_udp_add_starts_the_udp_scheduler_and_remove_frees_the_uri() {
        let dir = tempfile::tempdir().unwrap();
        let mut c = config(1, dir.path());
        c.network = Default::default();
        let d = Daemon::start(c, DaemonOptions::default(), CancellationToken::new())
            .await
            .unwrap();
        assert_eq!(d.schedulers().keys().collect::<Vec<_>>(), vec!["sim0"]);
        // Nobody listens on port 9: the session starts and keeps trying, which is enough here.
        let h = d.add_cf(udp_cf("u1", 9)).await.unwrap();
        assert_eq!(h.name(), "u1");
        let names: Vec<_> = d.schedulers().keys().cloned().collect();
        assert_eq!(names, vec!["sim0".to_owned(), UDP_RADIO.to_owned()]);
        // A radio:// or sim:// add still finds the only real radio, not "udp".
        assert_eq!(
            d.radio_serving(
                crate::fleet::default_target(&"radio://0/80/2M".parse().unwrap()).unwrap()
            ),
            Some("sim0".to_owned())
        );
        // The same URI under another name: the fleet's duplicate error.
        let e = d.add_cf(udp_cf("u2", 9)).await.unwrap_err();
        assert!(e.to_string().contains("already in the fleet"), "{e}");
        // A host that does not resolve: an invalid argument, and nothing added.
        let mut bad = udp_cf("u3", 19850);
        bad.uri = "udp://no-such-host.invalid:19850".parse().unwrap();
        let e = d.add_cf(bad).await.unwrap_err();
        assert!(matches!(e, SessionError::InvalidArgument(_)), "{e}");
        assert!(d.session("u3").is_err());
        // Another radio for a udp:// Crazyflie is refused.
        let mut other = udp_cf("u4", 10);
        other.radio = Some("sim0".to_owned());
        let e = d.add_cf(other).await.unwrap_err();
        assert!(matches!(e, SessionError::InvalidArgument(_)), "{e}");
        // Removed, the URI can come back (the second add reuses the scheduler).
        d.remove_cf("u1").await.unwrap();
        assert!(d.udp_air().unwrap().is_empty());
        let h = d.add_cf(udp_cf("u2", 9)).await.unwrap();
        assert_eq!(h.name(), "u2");
        assert_eq!(d.udp_air().unwrap().len(), 1);
        assert_eq!(d.schedulers().len(), 2);
        d.stop().await;
    }

    #[tokio::test]
    async fn a_runtime_udp_add_is_refused_when_a_radio_is_named_udp() {
        let dir = tempfile::tempdir().unwrap();
        let mut c = config(1, dir.path());
        c.network = Default::default();
        c.radios[0].name = UDP_RADIO.to_owned();
        c.crazyflies[0].radio = None;
        let d = Daemon::start(c, DaemonOptions::default(), CancellationToken::new())
            .await
            .unwrap();
        let e = d.add_cf(udp_cf("u1", 9)).await.unwrap_err();
        assert!(matches!(e, SessionError::FailedPrecondition(_)), "{e}");
        assert!(e.to_string().contains("rename the [[radio]]"), "{e}");
        assert_eq!(d.fleet().sessions().len(), 1);
        d.stop().await;
    }

    #[tokio::test]
    async fn udp_crazyflies_get_their_own_scheduler_and_a_udp_radio_name_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let mut c = config(1, dir.path());
        c.crazyflies.push(udp_cf("u1", 9));
        c.network = Default::default();
        c.validate().unwrap();
        let shutdown = CancellationToken::new();
        let d = Daemon::start(c.clone(), DaemonOptions::default(), shutdown.clone())
            .await
            .unwrap();
        let names: Vec<_> = d.schedulers().keys().cloned().collect();
        assert_eq!(names, vec!["sim0".to_owned(), UDP_RADIO.to_owned()]);
        assert!(d.fleet().failed().is_empty(), "{:?}", d.fleet().failed());
        assert_eq!(d.fleet().sessions().len(), 2);
        // The config the daemon reports is the one it was given.
        assert_eq!(d.config().crazyflies[1].radio, None);
        d.stop().await;
        c.radios[0].name = UDP_RADIO.to_owned();
        c.crazyflies[0].radio = Some(UDP_RADIO.to_owned());
        let e = Daemon::start(c, DaemonOptions::default(), CancellationToken::new())
            .await
            .unwrap_err();
        assert!(matches!(e, StartError::Udp(_)), "{e}");
    }
}
