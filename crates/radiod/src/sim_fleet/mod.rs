//! The simulated fleet behind simulated radios: `radiod --sim N` and the virtual-time tests.
//!
//! ```text
//!  SchedulerHandle ─▶ scheduler task ─▶ SimRadio (charges air time with tokio::time::sleep)
//!                                          │ Air
//!                                          ▼
//!                                       FleetAir (one per radio; reads, never steps)
//!                                          │
//!  SimFleetDriver (every 1 ms: the one ───▶ Arc<Mutex<SimWorld>>
//!  owner of the world's time)                sim::crazyflie::Fleet (C core)
//!                                          │ mocap frames (latest wins)
//!  mocap::sim source (every 10 ms) ◀───────┘ ─▶ PoseSink: the daemon's PoseRouter, or
//!                                               SimFleet's SchedulerFeed
//! ```
//!
//! - [`world`]: the shared [`SimWorld`], its stepping (bounded catch-up, no lag), and the
//!   driver, its one owner, which advances it to the radios' clock every step.
//! - [`air`]: [`FleetAir`], the [`crate::radio::sim::Air`] that puts each radio's packets
//!   on the simulated air (addresses, channels, rates).
//! - `feed`: `SchedulerFeed`, the pose sink of [`SimFleet`]'s scheduler-level runs, which
//!   have no sessions. It is private to this module: only [`SimFleet::start`] builds one, and
//!   the daemon (which starts [`SimRadios`], not a `SimFleet`) never does;
//!   see `feed` for why it stays.
//! - [`SimRadios::start`]: the world and one scheduler per simulated radio of a config, each
//!   `sim://k` Crazyflie (vehicle `k − 1`, address `sim::crazyflie::fleet::address_of(k − 1)`)
//!   on the channel of the radio it names. [`SimFleet::start`] wires it together the way
//!   [`crate::config::Config::sim`] lays the fleet out: `cf1..cfN`, four per simulated radio.
//!
//! Everything runs on tokio's clock, so under `#[tokio::test(start_paused = true)]` a flight of
//! seconds takes the CPU time of its physics and nothing else, and the same seed gives the same
//! world, bit for bit (see the determinism test).

pub mod air;
mod feed;
pub mod world;

#[cfg(test)]
mod tests;

use std::time::Duration;

use crtp::uri::{Address, DataRate, RadioChannel, Uri};
use sim::crazyflie::fleet::{address_of, firmware_config_of};
use sim::crazyflie::{Fleet, FleetConfig, NullCore, OnboardCore};
use sim::firmware::Firmware;
use sim::{Profile, WorldConfig};
use tokio_util::sync::CancellationToken;

pub use self::air::FleetAir;
use self::feed::{FrameMap, SchedulerFeed};
pub use self::world::{
    AdvanceError, SharedWorld, SimFleetDriver, SimWorld, SimWorldStats, VehicleAir, DRIVER_TICK,
    MAX_CATCH_UP,
};
use crate::config::{Config, RadioKind};
use crate::mocap::sim::{SimBody, SimMocapConfig, SimMocapError, SimMocapStats};
use crate::radio::sim::{RadioLoss, SimDongle, SimRadio, SimRadioConfig};
use crate::radio::Target;
use crate::scheduler::{
    CfConfig, CfId, DownlinkReceiver, HandleError, PositionFormat, SchedulerConfig, SchedulerExit,
    SchedulerHandle,
};

/// Channel of simulated radio 0 ([`sim_channel`]).
pub const SIM_BASE_CHANNEL: u8 = 80;

/// The channel of simulated radio `radio` of a layout: every radio its own, so that one radio's
/// broadcasts never reach another radio's Crazyflies, and each within what `dongle` can
/// transmit on (a Crazyradio 2.0 up to channel 100, a PA up to 125). The even channels from
/// [`SIM_BASE_CHANNEL`] up, then the even ones below it, then the odd ones in the same order:
/// 101 radios on a 2.0, 126 on a PA. `None` past that.
pub fn sim_channel(radio: usize, dongle: SimDongle) -> Option<RadioChannel> {
    let max = dongle.max_tx_channel();
    let base = SIM_BASE_CHANNEL.min(max);
    let even = (base..=max).step_by(2).chain((0..base).step_by(2));
    let odd = (base + 1..=max).step_by(2).chain((1..base).step_by(2));
    even.chain(odd).nth(radio).and_then(RadioChannel::new)
}

/// Why the simulated fleet would not start.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SimFleetError {
    #[error("building the simulated world: {0}")]
    World(#[from] sim::ConfigError),
    #[error("the firmware core would not start: {0}")]
    Firmware(String),
    #[error("Crazyflie {name}: {what}")]
    Layout { name: String, what: &'static str },
    #[error("adding a Crazyflie to its scheduler: {0}")]
    Scheduler(#[from] HandleError),
    #[error(transparent)]
    Mocap(#[from] SimMocapError),
    #[error("fault plan: {0}")]
    Fault(#[from] sim::fault::FaultError),
    #[error("the vehicles' start offset: {0}")]
    Offset(String),
}

/// How to build the simulated fleet.
#[derive(Debug, Clone, PartialEq)]
pub struct SimFleetConfig {
    pub count: usize,
    pub seed: u64,
    pub profile: Profile,
    pub dongle: SimDongle,
    /// Loss on every radio link (after the dongle's retries).
    pub link: RadioLoss,
    /// How each CF wants its positions (thesis packed broadcast by default).
    pub position_format: PositionFormat,
    /// The mocap source's rate. Its poses reach the schedulers through `SchedulerFeed` in
    /// the frame of `position_format` (NED for the thesis formats, ENU for the stock ones).
    pub mocap: SimMocapConfig,
    pub driver_tick: Duration,
    pub scheduler: SchedulerConfig,
    /// The world, but for `vehicle_count`, `seed` and `profile`, which come from above.
    pub world: WorldConfig,
    /// Faults to inject (`sim::fault`), on the world's clock; its targets must be vehicles
    /// of the world (`cf1`..`cfN`).
    pub faults: sim::fault::FaultPlan,
    /// Added to every vehicle's start position (NED, m): several simulated hosts of one
    /// federated lab stand their vehicles apart (`radiod --sim-offset`).
    pub offset_ned_m: [f64; 3],
}

impl SimFleetConfig {
    pub fn new(count: usize, seed: u64, profile: Profile, dongle: SimDongle) -> SimFleetConfig {
        SimFleetConfig {
            count,
            seed,
            profile,
            dongle,
            link: RadioLoss::default(),
            position_format: PositionFormat::ThesisPacked,
            mocap: SimMocapConfig::default(),
            driver_tick: DRIVER_TICK,
            scheduler: SchedulerConfig::default(),
            world: WorldConfig::default(),
            faults: sim::fault::FaultPlan::default(),
            offset_ned_m: [0.0; 3],
        }
    }
}

/// One simulated Crazyflie as radiod sees it.
#[derive(Debug)]
pub struct SimCf {
    /// `cf1`..`cfN`, also its mocap body and its vehicle name in the world.
    pub name: String,
    /// Index in the world (`SimWorld::fleet().crazyflie(vehicle)`).
    pub vehicle: usize,
    /// Index into [`SimFleet::handles`].
    pub scheduler: usize,
    pub id: CfId,
    pub target: Target,
    /// Its downlink (a bounded drop-oldest ring in the scheduler; see `scheduler::task`).
    pub downlink: DownlinkReceiver,
}

/// The running simulated fleet.
#[derive(Debug)]
pub struct SimFleet {
    /// One scheduler per simulated radio.
    pub handles: Vec<SchedulerHandle>,
    pub cfs: Vec<SimCf>,
    pub world: SharedWorld,
    pub schedulers: Vec<tokio::task::JoinHandle<SchedulerExit>>,
    pub driver: tokio::task::JoinHandle<()>,
    pub mocap: tokio::task::JoinHandle<SimMocapStats>,
}

impl SimFleet {
    /// `count` Crazyflies with the C core, `profile` physics and `seed`, behind simulated
    /// `dongle`s (four CFs per radio), with thesis packed positions from the simulated mocap
    /// at 100 Hz. Everything stops when `shutdown` is cancelled.
    pub async fn start(
        count: usize,
        seed: u64,
        profile: Profile,
        dongle: SimDongle,
        shutdown: CancellationToken,
    ) -> Result<SimFleet, SimFleetError> {
        Self::start_with(SimFleetConfig::new(count, seed, profile, dongle), shutdown).await
    }

    pub async fn start_with(
        cfg: SimFleetConfig,
        shutdown: CancellationToken,
    ) -> Result<SimFleet, SimFleetError> {
        let position_format = cfg.position_format;
        let mocap_cfg = cfg.mocap;
        let layout = Config::sim(cfg.count);
        let air = SimRadios::start(cfg, &layout, shutdown.clone())?;
        let SimRadios {
            handles,
            cfs,
            world,
            schedulers,
            driver,
            ..
        } = air;
        let mut out = Vec::with_capacity(cfs.len());
        let mut bodies = Vec::with_capacity(cfs.len());
        let mut targets = std::collections::BTreeMap::new();
        for (
            n,
            SimRadiosCf {
                name,
                vehicle,
                radio,
                target,
            },
        ) in cfs.into_iter().enumerate()
        {
            let id = CfId(u32::try_from(n).unwrap_or(u32::MAX));
            let Some(h) = handles.get(radio) else {
                continue;
            };
            let mut c = CfConfig::new(target);
            c.position_format = position_format;
            let downlink = h.add_cf(id, c).await?;
            bodies.push(SimBody {
                vehicle: name.clone(),
                body: name.clone(),
            });
            targets.insert(name.clone(), (radio, id));
            out.push(SimCf {
                name,
                vehicle,
                scheduler: radio,
                id,
                target,
                downlink,
            });
        }
        let feed = SchedulerFeed::new(handles.clone(), targets, frame_for(position_format));
        let mocap = crate::mocap::sim::spawn(
            world.clone(),
            &bodies,
            mocap_cfg,
            std::sync::Arc::new(feed),
            shutdown.child_token(),
        )?;
        Ok(SimFleet {
            handles,
            cfs: out,
            world,
            schedulers,
            driver,
            mocap,
        })
    }

    /// The CF named `name`.
    pub fn cf(&self, name: &str) -> Option<&SimCf> {
        self.cfs.iter().find(|c| c.name == name)
    }

    /// The scheduler that carries `cf`.
    pub fn handle_of(&self, cf: &SimCf) -> Option<&SchedulerHandle> {
        self.handles.get(cf.scheduler)
    }

    /// Cancel `shutdown` (the token given to `start`) and wait for every task; returns how
    /// each scheduler stopped.
    pub async fn stop(self, shutdown: &CancellationToken) -> Vec<Option<SchedulerExit>> {
        shutdown.cancel();
        let mut exits = Vec::with_capacity(self.schedulers.len());
        for j in self.schedulers {
            exits.push(j.await.ok());
        }
        // A task that panicked has nothing more to report; its panic was already printed.
        let _ = self.driver.await;
        let _ = self.mocap.await;
        exits
    }
}

/// Where one simulated Crazyflie is: its vehicle in the world, its radio, its target.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SimRadiosCf {
    pub name: String,
    pub vehicle: usize,
    /// Index into [`SimRadios::handles`] and [`SimRadios::radio_names`].
    pub radio: usize,
    pub target: Target,
}

/// The simulated air without any Crazyflie on a scheduler: the world and its driver, and one
/// scheduler per simulated radio ([`SimRadios::start`]).
#[derive(Debug)]
pub struct SimRadios {
    /// The layout's simulated radios (`sim0`, `sim1`, … in [`Config::sim`]).
    pub radio_names: Vec<String>,
    pub handles: Vec<SchedulerHandle>,
    pub cfs: Vec<SimRadiosCf>,
    pub world: SharedWorld,
    pub schedulers: Vec<tokio::task::JoinHandle<SchedulerExit>>,
    pub driver: tokio::task::JoinHandle<()>,
}

impl SimRadios {
    /// The world, its driver and one scheduler per simulated radio of `layout` (its
    /// `kind = "sim"` radios, in order; radio `r` on channel [`sim_channel`]`(r)`), each
    /// `sim://` Crazyflie of `layout` listening on its radio's channel, with no Crazyflie added
    /// to any scheduler yet and no mocap: what the daemon runs its sessions over. Crazyflies
    /// on other links are skipped.
    pub fn start(
        cfg: SimFleetConfig,
        layout: &Config,
        shutdown: CancellationToken,
    ) -> Result<SimRadios, SimFleetError> {
        let radio_names: Vec<&str> = layout
            .radios
            .iter()
            .filter(|r| r.kind == RadioKind::Sim)
            .map(|r| r.name.as_str())
            .collect();

        // Where each vehicle listens, from the layout: sim://k is vehicle k-1. Crazyflies on
        // other links (udp://, radio://) are not the simulated air's.
        let mut cfs = Vec::with_capacity(layout.crazyflies.len());
        for c in &layout.crazyflies {
            let layout_err = |what| SimFleetError::Layout {
                name: c.name.clone(),
                what,
            };
            let Uri::Sim(k) = c.uri else {
                continue;
            };
            let vehicle = usize::try_from(k)
                .ok()
                .and_then(|k| k.checked_sub(1))
                .ok_or_else(|| layout_err("sim:// numbers start at 1"))?;
            // A config with one simulated radio may leave `radio` out.
            let radio = match (c.radio.as_deref(), radio_names.as_slice()) {
                (Some(r), names) => names.iter().position(|n| *n == r),
                (None, [_]) => Some(0),
                (None, _) => None,
            }
            .ok_or_else(|| layout_err("no simulated radio"))?;
            if vehicle >= cfg.count {
                return Err(layout_err("sim:// number past the world's vehicles"));
            }
            let channel = sim_channel(radio, cfg.dongle)
                .ok_or_else(|| layout_err("more simulated radios than the dongle has channels"))?;
            let address =
                Address::new(address_of(vehicle)).ok_or_else(|| layout_err("no radio address"))?;
            let target = Target {
                channel,
                rate: DataRate::Rate2M,
                address,
            };
            cfs.push(SimRadiosCf {
                name: c.name.clone(),
                vehicle,
                radio,
                target,
            });
        }

        // The world, with the C core in every vehicle.
        let world_cfg = WorldConfig {
            vehicle_count: cfg.count,
            seed: cfg.seed,
            profile: cfg.profile,
            ..cfg.world
        };
        let mut build_error = None;
        let fleet = Fleet::new(
            FleetConfig {
                world: world_cfg,
                // radiod's mocap source feeds the positions, over the radio.
                mocap_feed: false,
                ..FleetConfig::default()
            },
            |i| {
                let core: Box<dyn OnboardCore> = match Firmware::new(firmware_config_of(i)) {
                    Ok(fw) => Box::new(fw),
                    Err(e) => {
                        build_error.get_or_insert(e.to_string());
                        Box::new(NullCore::default())
                    }
                };
                core
            },
        )?;
        if let Some(e) = build_error {
            return Err(SimFleetError::Firmware(e));
        }
        let mut fleet = fleet;
        if cfg.offset_ned_m != [0.0; 3] {
            let [x, y, z] = cfg.offset_ned_m;
            let offset_error = |e: sim::WorldError| SimFleetError::Offset(e.to_string());
            for i in 0..fleet.len() {
                let mut body = fleet.world().truth(i).map_err(offset_error)?.body;
                body.position_ned_m += sim::Vec3::new(x, y, z);
                fleet
                    .world_mut()
                    .place_vehicle(i, body)
                    .map_err(offset_error)?;
            }
        }
        let mut air = vec![
            VehicleAir {
                address: Address::DEFAULT,
                channel: RadioChannel::CRAZYFLIE_FACTORY,
                rate: DataRate::Rate2M,
            };
            fleet.len()
        ];
        for c in &cfs {
            let t = &c.target;
            if let Some(a) = air.get_mut(c.vehicle) {
                *a = VehicleAir {
                    address: t.address,
                    channel: t.channel,
                    rate: t.rate,
                };
            }
        }
        let mut world = SimWorld::new(fleet, air);
        for f in &cfg.faults.faults {
            world.faults_mut().inject(f.clone())?;
        }
        let world = world.into_shared();

        let driver = SimFleetDriver {
            tick: cfg.driver_tick,
        }
        .spawn(world.clone(), shutdown.child_token());
        let mut handles = Vec::with_capacity(radio_names.len());
        let mut schedulers = Vec::with_capacity(radio_names.len());
        for r in 0..radio_names.len() {
            let air = FleetAir::new(world.clone());
            let radio = SimRadio::new(
                SimRadioConfig {
                    dongle: cfg.dongle,
                    // A distinct loss stream per radio, all from the one seed.
                    seed: cfg.seed ^ (0x5EED_0000 + r as u64),
                    default_link: cfg.link,
                    ..SimRadioConfig::default()
                },
                Box::new(air),
            );
            let (h, j) = crate::scheduler::spawn(radio, cfg.scheduler, shutdown.child_token());
            handles.push(h);
            schedulers.push(j);
        }

        Ok(SimRadios {
            radio_names: radio_names.iter().map(|n| (*n).to_owned()).collect(),
            handles,
            cfs,
            world,
            schedulers,
            driver,
        })
    }
}

/// The base thrust that hovers the simulated vehicle of `profile` at the start of a run (its
/// battery at `battery`'s initial charge), as a lab trims its vehicles' takeoff tables.
pub fn hover_trim(profile: &Profile, battery: &sim::BatteryConfig) -> u16 {
    let ocv = match profile.power {
        sim::params::PowerSource::Bench { voltage_v } => voltage_v,
        sim::params::PowerSource::Lipo(_) => {
            sim::battery::open_circuit_voltage_v(battery.initial_soc.clamp(0.0, 1.0))
        }
    };
    sim::crazyflie::fleet::hover_base_thrust(profile, ocv)
}

/// Trim the final (closed-loop) step of every takeoff routine to `base_thrust`. Table 4.1's
/// 50000 was the thesis vehicle's (with its deck, mount and battery); the base thrust is what
/// the z loop adds to, so on a vehicle that hovers at a lower command it is a constant upward
/// bias the integrator takes seconds to cancel (an overshoot of a quarter metre on
/// `thesis-240mah`). `radiod --sim` trims its embedded config with [`hover_trim`].
pub fn trim_takeoff(config: &mut Config, base_thrust: u16) {
    for routine in config.takeoff.values_mut() {
        if let Some(last) = routine.steps.last_mut().filter(|s| s.until.is_none()) {
            last.base_thrust = base_thrust;
        }
    }
}

/// The frame the firmware behind `format` wants its positions in (the sim world is NED).
fn frame_for(format: PositionFormat) -> FrameMap {
    match format {
        PositionFormat::ThesisUnicast | PositionFormat::ThesisPacked => FrameMap::Identity,
        PositionFormat::StockPacked | PositionFormat::StockPosePacked => FrameMap::NedToEnu,
    }
}
