//! The in-process simulated air (feature `sim`): one world with the C firmware core in every
//! vehicle ([`crate::sim_fleet`]) behind simulated radios, and the simulated mocap source over
//! it, feeding the `PoseRouter` like any other source.

use std::collections::BTreeMap;
use std::sync::Arc;

use tokio::task::JoinHandle;
use tokio_util::sync::CancellationToken;

use super::Started;
use crate::config::{Config, MocapKind};
use crate::daemon::{scheduler_config, DaemonOptions, PoseRouter, StartError};

/// How the simulated parts behave (ignored without simulated radios).
#[derive(Debug, Clone, PartialEq)]
pub struct SimOptions {
    pub seed: u64,
    pub profile: sim::Profile,
    pub dongle: crate::radio::sim::SimDongle,
    pub link: crate::radio::sim::RadioLoss,
    /// Overrides of the world (sensors, UWB target, start positions); `vehicle_count`, `seed`
    /// and `profile` always come from the fields above and the config.
    pub world: sim::WorldConfig,
    /// Faults to inject from the start (`--fault-plan`, `--fault`); more can be injected at
    /// run time through `FaultService`.
    pub faults: sim::fault::FaultPlan,
    /// Added to every vehicle's start position (NED, m; `radiod --sim-offset`).
    pub offset_ned_m: [f64; 3],
}

impl Default for SimOptions {
    fn default() -> Self {
        SimOptions {
            seed: 1,
            profile: sim::params::THESIS_240MAH,
            dongle: crate::radio::sim::SimDongle::Pa,
            link: crate::radio::sim::RadioLoss::default(),
            world: sim::WorldConfig::default(),
            faults: sim::fault::FaultPlan::default(),
            offset_ned_m: [0.0; 3],
        }
    }
}

/// The simulated air ([`crate::sim_fleet::SimRadios`]) laid out as the config says (each
/// `sim://` Crazyflie on its `radio`), and the targets and `sim://` slots of the config's
/// simulated Crazyflies.
pub fn start(
    config: &Config,
    options: &DaemonOptions,
    shutdown: &CancellationToken,
    tasks: &mut Vec<JoinHandle<()>>,
) -> Result<Started, StartError> {
    use crate::sim_fleet::{SimFleetConfig, SimRadios};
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
    cfg.faults = options.sim.faults.clone();
    cfg.offset_ned_m = options.sim.offset_ned_m;
    cfg.scheduler = scheduler_config(config, options.scheduler);
    let air = SimRadios::start(cfg, config, shutdown.child_token())?;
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
    Ok(Started {
        schedulers,
        targets,
        sim_slots: slots,
        world: Some(world),
    })
}

/// The `kind = "sim"` mocap source over the simulated world, into the `PoseRouter`.
pub fn start_mocap(
    config: &Config,
    world: &crate::sim_fleet::SharedWorld,
    poses: &PoseRouter,
    links: &crate::federation::mocap::MocapLinks,
    shutdown: &CancellationToken,
    tasks: &mut Vec<JoinHandle<()>>,
) -> Result<(), StartError> {
    let Some((index, source)) = config
        .mocap
        .iter()
        .enumerate()
        .find(|(_, m)| m.kind == MocapKind::Sim)
    else {
        return Ok(());
    };
    // The world's vehicles are named cf1..cfN after their sim:// number; the config's
    // Crazyflies track the vehicle of their URI, whatever their own name.
    let bodies: Vec<crate::mocap::sim::SimBody> = config
        .crazyflies
        .iter()
        .filter_map(|c| match c.uri {
            crtp::uri::Uri::Sim(k) => Some(crate::mocap::sim::SimBody {
                vehicle: format!("cf{k}"),
                body: c.rigid_body.clone().unwrap_or_else(|| c.name.clone()),
            }),
            _ => None,
        })
        .collect();
    let sink = links.tap(&source.room, Arc::new(poses.clone()));
    let task = crate::mocap::sim::spawn(
        world.clone(),
        &bodies,
        crate::mocap::sim::SimMocapConfig::default(),
        sink,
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
