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
use std::sync::Arc;
use std::time::Duration;

use tokio::task::JoinHandle;
use tokio_util::sync::CancellationToken;

pub use self::pose::{BodyPose, PoseRouter};
pub use self::recording::{Recording, RecordingError, RecordingInfo};
use crate::config::{Config, CrazyflieConfig, MocapKind, RadioKind};
use crate::fleet::{Fleet, SessionConfig, SessionError, SessionState};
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
    #[error("mocap source {index}: {what}")]
    Mocap { index: usize, what: String },
    #[error(transparent)]
    Recording(#[from] RecordingError),
}

/// The running daemon.
#[derive(Debug)]
pub struct Daemon {
    config: Arc<Config>,
    fleet: Arc<Fleet>,
    schedulers: BTreeMap<String, SchedulerHandle>,
    recording: Recording,
    poses: PoseRouter,
    world: Option<crate::sim_fleet::SharedWorld>,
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
        let (schedulers, targets, world, sim_slots) = if sim_radios > 0 {
            start_sim_air(&config, &options, &shutdown, &mut tasks)?
        } else {
            start_real_radios(&config, &options, &shutdown).await?
        };

        let sim_packed = world.is_some();
        let fleet = Fleet::start_with(
            &config,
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
                if sim_packed && sc.cf.position_format == PositionFormat::ThesisUnicast {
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
        for (index, m) in config.mocap.iter().enumerate() {
            if m.kind != MocapKind::Sim {
                tracing::warn!(
                    index,
                    kind = ?m.kind,
                    "this build has no client for this mocap kind yet; its poses will not arrive"
                );
            }
        }
        tasks.extend(recording::spawn_pump(&fleet, &recording, &shutdown));
        // NETWORK HOOK (netemu, issue 6): computation packets arrive on each session's event
        // bus as `CfEvent::Computation` (`SessionHandle::subscribe`); the network task goes
        // here, and Crazyflies added at run time (`add_cf`) must be given to it as well.

        Ok(Daemon {
            config,
            fleet,
            schedulers,
            recording,
            poses,
            world,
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
    /// already serves the URI's channel and rate, else the only radio. Its session starts at
    /// once (watch its state for Ready).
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
        let (radio, target) = match cf.uri {
            crtp::uri::Uri::Sim(k) => self.sim_slots.get(&k).cloned().ok_or_else(|| {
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
        let scheduler = self
            .schedulers
            .get(&radio)
            .ok_or_else(|| SessionError::FailedPrecondition(format!("no radio named {radio:?}")))?;
        let sim = self.world.is_some();
        let mut cf = cf;
        cf.radio = Some(radio);
        let name = cf.name.clone();
        let h = self
            .fleet
            .add(&self.config, cf, scheduler, target, |sc| {
                if sim && sc.cf.position_format == PositionFormat::ThesisUnicast {
                    sc.cf.position_format = PositionFormat::ThesisPacked;
                }
            })
            .await?;
        // Runs until the session ends.
        let _pump =
            recording::spawn_pump_for(name, &h, self.recording.clone(), self.shutdown.clone());
        Ok(h)
    }

    /// Remove a Crazyflie: emergency-stops nothing; an airborne one should be landed first
    /// (the API refuses to remove an airborne Crazyflie).
    pub async fn remove_cf(&self, name: &str) -> Result<(), SessionError> {
        self.fleet.remove(name).await
    }

    /// The radio that already carries a Crazyflie on `target`'s channel and rate, else the only
    /// radio.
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
        (self.schedulers.len() == 1)
            .then(|| self.schedulers.keys().next().cloned())
            .flatten()
    }

    /// The scheduler of each radio, by the radio's name in the config.
    pub fn schedulers(&self) -> &BTreeMap<String, SchedulerHandle> {
        &self.schedulers
    }

    pub fn recording(&self) -> &Recording {
        &self.recording
    }

    pub fn poses(&self) -> &PoseRouter {
        &self.poses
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
    cfg.scheduler = options.scheduler;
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
        let radio = crate::radio::RadioThread::open(handle, crate::radio::OpenConfig::default())
            .await
            .map_err(|source| StartError::Radio {
                name: r.name.clone(),
                source,
            })?;
        let (h, _join) = crate::scheduler::spawn(radio, options.scheduler, shutdown.child_token());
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
    let Some((index, m)) = config
        .mocap
        .iter()
        .enumerate()
        .find(|(_, m)| m.kind == MocapKind::Sim)
    else {
        return Ok(());
    };
    let _ = m;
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
                        age: f.age,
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
