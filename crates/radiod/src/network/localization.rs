//! The thesis's distributed-localization experiment (chapter 8.5) end to end in the simulated
//! fleet: `sim_fleet` (the C core in every vehicle, UWB ranges from the sim's model) behind
//! simulated radios and schedulers, and this module's network between them.
//!
//! ```text
//!  vehicle i (C core, eq 8.9 at 100 Hz) ──port 11 ch 1 downlink──▶ scheduler ─▶ DownlinkReceiver
//!        ▲                                                                       │ submit(i, …)
//!        └── send_only ◀── scheduler ◀── Network (netemu: graph, link models) ◀──┘
//! ```
//!
//! [`run`] starts the fleet, configures the computation over the radio (port 11 ch 2: the
//! localization update with `h`, `k1..k3`, agent and TDMA slot; the rate; the encoding; the
//! bias estimation when it is on; enable), optionally
//! flies the agents to a hover first (port 12 setpoints through the schedulers), then samples
//! every agent's estimate from the network's trace every 10 ms of simulated time. Everything
//! runs on tokio's clock: under a paused runtime, the same config gives the same samples.
//!
//! Used by `tests/localization.rs` (the 2 cm / 10 s check) and `examples/localization.rs` (the
//! figures of `docs/localization.md`).

use std::collections::BTreeMap;
use std::time::Duration;

use crtp::message::Service;
use crtp::thesis::{
    BiasGate, BiasMode, Computation, ComputationType, StateEncoding, ThesisCommander,
};
use sim::crazyflie::fleet::{agent_of, hover_base_thrust, tdma_slot_of};
use sim::params::THESIS_240MAH;
use sim::{UwbConfig, Vec3};
use tokio_util::sync::CancellationToken;

use super::{
    AgentRoute, EdgeSpec, GraphSpec, Network, NetworkError, NetworkOptions, NetworkStats,
    PartitionSpec, Topology,
};
use crate::radio::sim::SimDongle;
use crate::scheduler::{ReplyMatcher, RequestOptions, SchedulerHandle};
use crate::sim_fleet::{world, SimFleet, SimFleetConfig, SimFleetError};

/// Agents fly to a hover before the computation starts; one of them climbs partway through.
#[derive(Debug, Clone, PartialEq)]
pub struct Flight {
    /// Hover height above the floor, m.
    pub height_m: f64,
    /// Time from the first setpoint to enabling the computation.
    pub settle: Duration,
    /// The agent that climbs, when (after the enable), and by how much (m, up).
    pub climber: u8,
    pub climb_at: Duration,
    pub climb_m: f64,
}

/// One run.
#[derive(Debug, Clone, PartialEq)]
pub struct ExperimentConfig {
    pub agents: usize,
    pub seed: u64,
    /// The ranging model: bias, noise and where the target is (NED).
    pub uwb: UwbConfig,
    /// Agents start on the floor on a grid with this spacing (m).
    pub grid_spacing_m: f64,
    pub topology: Topology,
    /// The model on every edge (`None`: ideal).
    pub link: Option<netemu::LinkModel>,
    /// A partition, its start counted from the enable.
    pub partition: Option<PartitionSpec>,
    pub flight: Option<Flight>,
    /// Euler step and gains sent in the localization update (thesis 8.5.1: 0.01 and 1).
    pub step_h: f32,
    pub gains: [f32; 3],
    pub rate_hz: u16,
    /// How each agent sends its state (port 11 opcode 3): f32 as the thesis, or a 16-bit
    /// form whose states the schedulers pack two to a packet.
    pub encoding: StateEncoding,
    /// Range-bias estimation on board (port 11 opcode 4, `docs/localization.md`, "Bias
    /// estimation") and its gain. With [`BiasMode::Off`] no opcode 4 is sent at all, so the
    /// runs without it configure exactly as before. In [`BiasMode::Shared`] the f32 state's
    /// last field, and so [`Sample::range_m`], is the sender's bias estimate.
    pub bias_mode: BiasMode,
    pub bias_gain: f32,
    /// The gain schedule's hold (s of the computation's own time): the bias stays at 0 for
    /// this long after the enable, then moves at `bias_gain`.
    pub bias_hold_s: f32,
    /// The gain's gate on the estimate's speed and the range residual (opcode 4,
    /// `docs/localization.md`, "A gate on the bias"); off: the gain alone.
    pub bias_gate: BiasGate,
    /// How long the computation runs.
    pub duration: Duration,
    /// The distance the convergence times are measured against, m.
    pub tolerance_m: f64,
}

impl ExperimentConfig {
    /// Thesis 8.5.1 with exact ranges: four agents on the floor on a 1 m square, the target on
    /// the floor inside it, the ring of eq. 8.11, h = 0.01, k = 1, 100 Hz.
    pub fn static_exact(duration: Duration) -> ExperimentConfig {
        ExperimentConfig {
            agents: 4,
            seed: 1,
            uwb: UwbConfig {
                bias_m: 0.0,
                noise_std_m: 0.0,
                target_position_ned_m: Vec3::new(0.3, 0.6, 0.0),
                ..UwbConfig::default()
            },
            grid_spacing_m: 1.0,
            topology: Topology::Ring,
            link: None,
            partition: None,
            flight: None,
            step_h: 0.01,
            gains: [1.0; 3],
            rate_hz: 100,
            encoding: StateEncoding::F32,
            bias_mode: BiasMode::Off,
            bias_gain: 0.0,
            bias_hold_s: 0.0,
            bias_gate: BiasGate::OFF,
            duration,
            tolerance_m: 0.02,
        }
    }
}

/// One agent's estimate at one sampling instant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sample {
    /// Since the computation was enabled.
    pub t: Duration,
    pub agent: u8,
    /// The agent's latest estimate of the target (NED, m), as it last sent it.
    pub estimate_ned_m: [f64; 3],
    /// The range it used (m); with [`BiasMode::Shared`], its bias estimate (m) instead.
    pub range_m: f64,
    /// Where the vehicle truly is (NED, m).
    pub position_ned_m: [f64; 3],
}

/// What a run measured.
#[derive(Debug, Clone, PartialEq)]
pub struct ExperimentResult {
    pub target_ned_m: [f64; 3],
    /// Every 10 ms, one per agent that has sent an estimate.
    pub samples: Vec<Sample>,
    /// From the enable until every agent is, and stays, within `tolerance_m` of the target.
    pub time_to_target: Option<Duration>,
    /// From the enable until every two agents' estimates are, and stay, within
    /// `tolerance_m` of each other.
    pub time_to_consensus: Option<Duration>,
    /// Per agent: mean distance to the target over the last second.
    pub final_error_m: BTreeMap<u8, f64>,
    pub network: NetworkStats,
}

impl ExperimentResult {
    /// The worst agent's final error.
    pub fn worst_final_error_m(&self) -> f64 {
        self.final_error_m.values().copied().fold(0.0, f64::max)
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ExperimentError {
    #[error(transparent)]
    Fleet(#[from] SimFleetError),
    #[error(transparent)]
    Network(#[from] NetworkError),
    #[error("configuring agent {agent}: {what}")]
    Configure { agent: u8, what: String },
    #[error("the simulated world: {0}")]
    World(String),
}

fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y) * (x - y))
        .sum::<f64>()
        .sqrt()
}

async fn configure(
    sched: &SchedulerHandle,
    cf: crate::scheduler::CfId,
    agent: u8,
    m: &Computation,
) -> Result<(), ExperimentError> {
    let err = |what: String| ExperimentError::Configure { agent, what };
    let raw = m.to_raw().map_err(|e| err(e.to_string()))?;
    let bytes = raw.to_bytes();
    let matcher = ReplyMatcher::echo_prefix(&bytes, 1).ok_or_else(|| err("empty".into()))?;
    let reply = sched
        .request(cf, &bytes, matcher, RequestOptions::default())
        .await
        .map_err(|e| err(e.to_string()))?;
    match reply.get(2) {
        Some(0) => Ok(()),
        s => Err(err(format!("status {s:?} for {m:?}"))),
    }
}

/// `takeoff`: the flight's first setpoint, which resets the controllers and arms.
fn setpoint(p: [f64; 3], base_thrust: u16, takeoff: bool) -> Option<Vec<u8>> {
    let msg = ThesisCommander::Setpoint {
        x_m: p[0] as f32,
        y_m: p[1] as f32,
        z_m: p[2] as f32,
        yaw_rad: 0.0,
        base_thrust,
        reset_controllers: takeoff,
        arm: takeoff,
        reserved_flags: 0,
    };
    msg.to_raw().ok().map(|r| r.to_bytes().to_vec())
}

/// Runs one experiment (see the module docs). Call it on a paused tokio runtime for virtual
/// time.
pub async fn run(cfg: &ExperimentConfig) -> Result<ExperimentResult, ExperimentError> {
    let shutdown = CancellationToken::new();
    let mut fleet_cfg = SimFleetConfig::new(cfg.agents, cfg.seed, THESIS_240MAH, SimDongle::Pa);
    fleet_cfg.world.uwb = Some(cfg.uwb);
    fleet_cfg.world.grid_spacing_m = cfg.grid_spacing_m;
    let mut fleet = SimFleet::start_with(fleet_cfg, shutdown.clone()).await?;
    let result = run_on(cfg, &mut fleet, &shutdown).await;
    let _ = std::mem::take(&mut fleet.cfs);
    fleet.stop(&shutdown).await;
    result
}

async fn run_on(
    cfg: &ExperimentConfig,
    fleet: &mut SimFleet,
    shutdown: &CancellationToken,
) -> Result<ExperimentResult, ExperimentError> {
    let t = cfg.uwb.target_position_ned_m;
    let target = [t.x, t.y, t.z];
    let cfs = std::mem::take(&mut fleet.cfs);
    let mut routes = BTreeMap::new();
    let mut who = Vec::new(); // (agent, vehicle, scheduler, cf)
    let mut downlinks = Vec::new();
    for c in cfs {
        let agent = agent_of(c.vehicle);
        let sched = fleet
            .handles
            .get(c.scheduler)
            .cloned()
            .ok_or_else(|| ExperimentError::World("a CF without a scheduler".into()))?;
        routes.insert(
            agent,
            AgentRoute {
                scheduler: sched.clone(),
                cf: c.id,
            },
        );
        who.push((agent, c.vehicle, sched, c.id));
        downlinks.push((agent, c.downlink));
    }
    // The graph: the named topology, then the link model on every edge.
    let (net, _join) = Network::spawn(
        NetworkOptions {
            trace_capacity: 4096,
            ..NetworkOptions::default()
        },
        GraphSpec::default(),
        routes,
        None,
        shutdown.child_token(),
    )?;
    let g = net.load_topology(cfg.topology.clone()).await?;
    if cfg.link.is_some() {
        let spec = GraphSpec {
            edges: g
                .edges
                .iter()
                .map(|e| EdgeSpec {
                    src: e.src,
                    dst: e.dst,
                    model: cfg.link.clone(),
                })
                .collect(),
            partitions: Vec::new(),
        };
        net.set_graph(spec).await?;
    }
    let mut trace = net.subscribe();
    for (agent, mut rx) in downlinks {
        let net = net.clone();
        let stop = shutdown.child_token();
        tokio::spawn(async move {
            loop {
                tokio::select! {
                    () = stop.cancelled() => break,
                    f = rx.recv() => match f {
                        // What a session does with port 11 channels 1 and 3 (a compact
                        // state); the rest is not ours.
                        Some(f) if matches!(f.first(), Some(0xB1 | 0xB3)) => {
                            let _ = net.submit(agent, &f);
                        }
                        Some(_) => {}
                        None => break,
                    },
                }
            }
        });
    }

    // Let mocap positions reach the vehicles.
    tokio::time::sleep(Duration::from_millis(500)).await;
    let truth = |vehicle: usize| -> Result<[f64; 3], ExperimentError> {
        let w = world::lock(&fleet.world);
        let t = w
            .fleet()
            .world()
            .truth(vehicle)
            .map_err(|e| ExperimentError::World(e.to_string()))?;
        let p = t.body.position_ned_m;
        Ok([p.x, p.y, p.z])
    };
    let mut hover: BTreeMap<u8, ([f64; 3], u16)> = BTreeMap::new();
    if let Some(f) = &cfg.flight {
        for (agent, vehicle, sched, cf) in &who {
            let ocv = {
                let w = world::lock(&fleet.world);
                w.fleet()
                    .world()
                    .truth(*vehicle)
                    .map_err(|e| ExperimentError::World(e.to_string()))?
                    .battery_open_circuit_v
            };
            let base = hover_base_thrust(&THESIS_240MAH, ocv);
            let p = truth(*vehicle)?;
            let sp = [p[0], p[1], -f.height_m];
            let frame = setpoint(sp, base, true)
                .ok_or_else(|| ExperimentError::World("setpoint did not encode".into()))?;
            sched
                .set_setpoint(*cf, &frame)
                .map_err(|e| ExperimentError::Configure {
                    agent: *agent,
                    what: e.to_string(),
                })?;
            hover.insert(*agent, (sp, base));
        }
        tokio::time::sleep(f.settle).await;
    }

    for (agent, vehicle, sched, cf) in &who {
        let update = Computation::UpdateLocalization {
            step_h: cfg.step_h,
            k1: cfg.gains[0],
            k2: cfg.gains[1],
            k3: cfg.gains[2],
            agent: *agent,
            tdma_slot: tdma_slot_of(*vehicle),
        };
        configure(sched, *cf, *agent, &update).await?;
        let rate = Computation::SetRate {
            rate_hz: cfg.rate_hz,
        };
        configure(sched, *cf, *agent, &rate).await?;
        let encoding = Computation::SetEncoding {
            computation: ComputationType::Localization,
            encoding: cfg.encoding,
        };
        configure(sched, *cf, *agent, &encoding).await?;
        if cfg.bias_mode != BiasMode::Off {
            let bias = Computation::SetBiasEstimation {
                computation: ComputationType::Localization,
                mode: cfg.bias_mode,
                gain: cfg.bias_gain,
                hold_s: cfg.bias_hold_s,
                gate: cfg.bias_gate,
            };
            configure(sched, *cf, *agent, &bias).await?;
        }
    }
    // Enable all at once (each restarts at its own position), then start the clock.
    let mut enables = Vec::new();
    for (agent, _, sched, cf) in &who {
        let (agent, sched, cf) = (*agent, sched.clone(), *cf);
        enables.push(tokio::spawn(async move {
            configure(&sched, cf, agent, &Computation::Enable { enable: true }).await
        }));
    }
    for j in enables {
        j.await
            .map_err(|e| ExperimentError::World(e.to_string()))??;
    }
    let t0 = tokio::time::Instant::now();
    net.reset_stats().await?;
    if let Some(p) = &cfg.partition {
        net.add_partition(p.clone()).await?;
    }

    let mut latest: BTreeMap<u8, ([f64; 3], f64)> = BTreeMap::new();
    let mut samples = Vec::new();
    let mut tick = tokio::time::interval(Duration::from_millis(10));
    let mut climbed = false;
    loop {
        tick.tick().await;
        let t = t0.elapsed();
        if t > cfg.duration {
            break;
        }
        loop {
            match trace.try_recv() {
                Ok(p) => {
                    if let Some(l) = p.packet.localization {
                        latest.insert(l.src_agent, ([l.x_hat_m, l.y_hat_m, l.z_hat_m], l.range_m));
                    }
                }
                Err(tokio::sync::broadcast::error::TryRecvError::Lagged(_)) => continue,
                Err(_) => break,
            }
        }
        if let Some(f) = &cfg.flight {
            if !climbed && t >= f.climb_at {
                climbed = true;
                if let (Some((sp, base)), Some((_, _, sched, cf))) =
                    (hover.get(&f.climber), who.iter().find(|w| w.0 == f.climber))
                {
                    let up = [sp[0], sp[1], sp[2] - f.climb_m];
                    if let Some(frame) = setpoint(up, *base, false) {
                        let _ = sched.set_setpoint(*cf, &frame);
                    }
                }
            }
        }
        for (agent, vehicle, _, _) in &who {
            if let Some((est, range)) = latest.get(agent) {
                samples.push(Sample {
                    t,
                    agent: *agent,
                    estimate_ned_m: *est,
                    range_m: *range,
                    position_ned_m: truth(*vehicle)?,
                });
            }
        }
    }
    let network = net.stats().await?;
    shutdown.cancel();
    Ok(summarize(cfg, target, samples, network))
}

/// From the first instant after which `ok` holds at every later sampling instant (with all
/// agents reporting), or `None` if it does not hold at the end.
fn settled(samples: &[Sample], agents: usize, ok: impl Fn(&[&Sample]) -> bool) -> Option<Duration> {
    let mut by_t: BTreeMap<Duration, Vec<&Sample>> = BTreeMap::new();
    for s in samples {
        by_t.entry(s.t).or_default().push(s);
    }
    let mut since = None;
    for (t, ss) in &by_t {
        if ss.len() == agents && ok(ss) {
            since.get_or_insert(*t);
        } else {
            since = None;
        }
    }
    since
}

impl ExperimentResult {
    /// When every agent is, and stays, within `tol_m` of the target.
    pub fn time_to_target_within(&self, agents: usize, tol_m: f64) -> Option<Duration> {
        let target = self.target_ned_m;
        settled(&self.samples, agents, |ss| {
            ss.iter().all(|s| dist(s.estimate_ned_m, target) <= tol_m)
        })
    }

    /// When every two agents' estimates are, and stay, within `tol_m` of each other.
    pub fn time_to_consensus_within(&self, agents: usize, tol_m: f64) -> Option<Duration> {
        settled(&self.samples, agents, |ss| {
            ss.iter().all(|a| {
                ss.iter()
                    .all(|b| dist(a.estimate_ned_m, b.estimate_ned_m) <= tol_m)
            })
        })
    }
}

fn summarize(
    cfg: &ExperimentConfig,
    target: [f64; 3],
    samples: Vec<Sample>,
    network: NetworkStats,
) -> ExperimentResult {
    let end = samples.last().map_or(Duration::ZERO, |s| s.t);
    let from = end.saturating_sub(Duration::from_secs(1));
    let mut sums: BTreeMap<u8, (f64, u32)> = BTreeMap::new();
    for s in samples.iter().filter(|s| s.t >= from) {
        let e = sums.entry(s.agent).or_default();
        e.0 += dist(s.estimate_ned_m, target);
        e.1 += 1;
    }
    let final_error_m = sums
        .into_iter()
        .map(|(a, (sum, k))| (a, sum / f64::from(k.max(1))))
        .collect();
    let mut r = ExperimentResult {
        target_ned_m: target,
        samples,
        time_to_target: None,
        time_to_consensus: None,
        final_error_m,
        network,
    };
    r.time_to_target = r.time_to_target_within(cfg.agents, cfg.tolerance_m);
    r.time_to_consensus = r.time_to_consensus_within(cfg.agents, cfg.tolerance_m);
    r
}
