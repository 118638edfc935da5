//! The emulated agent-to-agent network inside radiod: one tokio task owning a
//! [`netemu::Router`], fed by the Crazyflies' computation packets and delivering into their
//! schedulers (thesis §2.4.2.1, §4.1.5; issue 6).
//!
//! ```text
//!  session / downlink ──submit(from, bytes)──▶ bounded mpsc ─┐
//!  NetworkHandle ──set_graph / set_edge / stats / …──▶ bounded mpsc + oneshot ─┤
//!                                                             ▼
//!                                            task: netemu::Router (now = tokio clock)
//!                                             │ poll_any, woken at poll_timeout
//!                                             ├──▶ SchedulerHandle::send_only(cf, packet)
//!                                             ├──▶ RecorderHandle (/computation)
//!                                             └──▶ broadcast (live subscribers)
//! ```
//!
//! # What goes in and out
//! A computation packet is the CRTP frame a Crazyflie sent on port 11 channel 1 (or channel 3:
//! a compact state in a 16-bit encoding), header byte first (as a [`crate::scheduler::DownlinkReceiver`] yields it), with the sender's agent
//! number. The task checks it (port and channel, a layout `crtp::thesis::Computation`
//! decodes, finite estimates, and a `src_agent` byte equal to the sender's agent) and refuses
//! anything else, counting it in [`AgentReport::rejected`]. An accepted packet goes through the
//! router unchanged and each copy is handed, still unchanged, to the receiver's slot on its
//! own radio's scheduler with [`SchedulerHandle::send_only`]; a compact state is handed on as a
//! one-item packed packet instead (port 11 channel 3 towards the vehicle, its range left out),
//! which the receiver's scheduler merges with another neighbour's (`scheduler::core`,
//! "Computation packing"). The trace and the recorder get the packet as it was sent. Agents on different radios are
//! no different from agents on the same one: the destination map knows each agent's
//! scheduler, so a packet from radio 0 to radio 1 simply goes to radio 1's handle.
//!
//! # Clock
//! The router's `now` is the tokio clock since the task started (one epoch for the whole
//! network: each scheduler has its own epoch, and the router needs one monotonic clock).
//! Under `start_paused` tests this is virtual time, so a link model's 50 ms delay is 50 ms of
//! simulated time. A delayed packet wakes the task at the router's `poll_timeout`.
//!
//! Added latency ([`NetworkStats::added_latency`], per edge [`EdgeReport::delay`]) is measured
//! from [`NetworkHandle::submit`] to the `send_only` call, so it includes the input queue, the
//! router and any link-model delay; `docs/BENCHMARKS.md` ("radiod network") has real-time
//! figures for ideal edges.
//!
//! # Backpressure, flow by flow
//! - **Input** ([`NetworkOptions::input_capacity`]): `submit` is a non-blocking `try_send`.
//!   When the queue is full the packet is dropped and counted
//!   ([`NetworkHandle::input_dropped`], [`NetworkStats::input_dropped`]): a session reading a
//!   Crazyflie's downlink must never wait on the network, and for a consensus algorithm the
//!   next estimate, 10 ms later, supersedes the lost one.
//! - **Control** ([`NetworkOptions::command_capacity`]): a bounded mpsc with oneshot replies;
//!   the caller waits while it is full (commands are rare and must not be lost). Before a
//!   command the task handles the inputs already queued (at most `input_capacity`), so a
//!   packet submitted before a call is routed before it: a graph change applies to what is
//!   submitted after it, and `stats` counts what was submitted before.
//! - **Router FIFOs**: netemu's per-agent FIFOs, drop-oldest and counted. The task drains them
//!   after every input, so they hold packets only between a due time and the next drain.
//! - **Delivery**: `send_only` never blocks; the scheduler's own per-CF FIFO drops the oldest
//!   and counts it (`scheduler::task`). A receiver without a slot (removed, scheduler gone)
//!   is counted as [`EdgeReport::dropped_unreachable`].
//! - **Trace**: the recorder's `record` drops and counts when its queue is full; the live
//!   broadcast ([`NetworkOptions::trace_capacity`]) is a `tokio::sync::broadcast`, so a
//!   subscriber that lags loses the oldest packets and is told how many (`RecvError::Lagged`).
//!
//! # Broadcast delivery: not used, and why
//! The scheduler could put one packet on the air for several receivers that share a radio and
//! channel, but only if each receiver could tell whether the packet is meant for it. The
//! firmware cannot: the localization packet (`docs/protocol.md`, port 11 channel 1) carries
//! only `src_agent`, no destination, and `firmware/core/src/vehicle.c` (`port11_ch1`) stores
//! every packet whose `src_agent` is not its own as a neighbour's state, with no notion of the
//! graph. A broadcast would therefore make every vehicle on the channel a neighbour of the
//! sender, which is the complete graph, not the configured one. So every copy is unicast to
//! its receiver (each through that receiver's scheduler slot and Safelink), which keeps the
//! topology exact, keeps per-edge link models meaningful, and costs one air slot per copy (or
//! half of one, for packed states). The design for broadcast delivery with an in-neighbour
//! filter on board, and why the ring does not need it, is in `docs/BENCHMARKS.md` ("12 CFs per
//! 2.0 inline and 6 per PA").
//!
//! # Graph changes
//! A change (edge, model, whole graph, named topology) applies to the packets submitted after
//! its reply; packets already in the router keep their edge and are delivered (netemu's rule),
//! so a switch loses or duplicates nothing (the ring → complete → ring test counts it).
//! netemu agents are permanent once added: removing a Crazyflie removes its slot in the
//! destination map, and copies due to it are counted as unreachable.
//!
//! # Agents of other hosts
//! With federation (`docs/federation.md`, "Computation across hosts"), the graph may name
//! agents that no local Crazyflie has (`[federation] agents`): another host's. A copy for
//! such an agent goes through its edge's link model here, as any copy, and then, instead of a
//! scheduler, to the [`RemoteSink`] the federation installs ([`NetworkHandle::set_remote`]),
//! which publishes it to the host that owns the agent: counted [`EdgeReport::forwarded`], or
//! [`EdgeReport::dropped_unreachable`] when no host owns it now (its host vanished). The
//! owning host hands it in with [`NetworkHandle::deliver_remote`] (a bounded queue, full:
//! dropped and counted in [`NetworkStats::remote_input_dropped`]) and the task gives it to the
//! vehicle's scheduler as it came: no second link model, no router.
//!
//! # Deliberately absent
//! - Changing the seed at run time: the router's streams are derived from the seed it was
//!   built with ([`NetworkOptions::router`]); a new seed would need a new router and would
//!   lose what is in flight. [`GraphSnapshot::seed`] reports the seed in use.
//! - Names: agents are the config's agent numbers (`u8`, `0..16` for localization);
//!   mapping Crazyflie names to them is the gRPC layer's business.

pub mod daemon;
#[cfg(feature = "sim")]
pub mod localization;
mod stats;
mod task;

#[cfg(test)]
mod tests;

use std::collections::{BTreeMap, BTreeSet};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use crtp::safelink::Frame;
use tokio::sync::{broadcast, mpsc, oneshot};
use tokio_util::sync::CancellationToken;

pub use self::stats::{AddedLatency, AgentReport, EdgeReport, NetworkStats};
use crate::config::{self, Config};
use crate::record::event::ComputationPacket;
use crate::record::event::WallTime;
use crate::record::RecorderHandle;
use crate::scheduler::{CfId, SchedulerHandle};

/// Where an agent's deliveries go: its radio's scheduler and its slot there.
#[derive(Debug, Clone)]
pub struct AgentRoute {
    pub scheduler: SchedulerHandle,
    pub cf: CfId,
}

/// Task-level settings. Every queue is bounded by one of these.
#[derive(Debug, Clone)]
pub struct NetworkOptions {
    /// The router's seed, FIFO sizes and caps.
    pub router: netemu::RouterConfig,
    /// Computation packets waiting for the task; a full queue drops and counts (module docs).
    pub input_capacity: usize,
    /// Control commands waiting for the task; a full queue makes the caller wait.
    pub command_capacity: usize,
    /// Traced packets a live subscriber may fall behind before it loses the oldest.
    pub trace_capacity: usize,
    /// Inputs handled per wake-up at most, so a flood cannot starve commands and deliveries.
    pub max_inputs_per_cycle: usize,
    /// Wall-clock time of the task's epoch, for recorder timestamps; `None`: the system clock
    /// when the task starts.
    pub wall_epoch: Option<WallTime>,
    /// Agents to know from the start besides the routed ones and the graph's endpoints (the
    /// config's agents that are not connected yet).
    pub extra_agents: BTreeSet<u8>,
}

impl Default for NetworkOptions {
    fn default() -> Self {
        NetworkOptions {
            router: netemu::RouterConfig::default(),
            input_capacity: 1024,
            command_capacity: 64,
            trace_capacity: 1024,
            max_inputs_per_cycle: 256,
            wall_epoch: None,
            extra_agents: BTreeSet::new(),
        }
    }
}

/// One directed edge and its link model (`None`: ideal, the thesis's network).
#[derive(Debug, Clone, PartialEq)]
pub struct EdgeSpec {
    pub src: u8,
    pub dst: u8,
    pub model: Option<netemu::LinkModel>,
}

impl EdgeSpec {
    pub fn ideal(src: u8, dst: u8) -> EdgeSpec {
        EdgeSpec {
            src,
            dst,
            model: None,
        }
    }
}

/// A partition: during `[start_after, start_after + duration)`, counted from the call that
/// installs it, nothing crosses between `agents` and the rest (netemu's rule: packets sent
/// across the cut in that window are dropped; ones already in the air still arrive). Its
/// agents are the agent numbers as netemu ids (`AgentId(n)`).
pub use netemu::PartitionSpec;

/// A whole network to install atomically.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct GraphSpec {
    /// At most one per `(src, dst)`, no self-loops, both ends known agents.
    pub edges: Vec<EdgeSpec>,
    pub partitions: Vec<PartitionSpec>,
}

impl GraphSpec {
    /// Ideal edges from `[src, dst]` pairs (the config's form).
    pub fn from_pairs(pairs: &[[u8; 2]]) -> GraphSpec {
        GraphSpec {
            edges: pairs.iter().map(|&[s, d]| EdgeSpec::ideal(s, d)).collect(),
            partitions: Vec::new(),
        }
    }
}

/// The network in force.
#[derive(Debug, Clone, PartialEq)]
pub struct GraphSnapshot {
    /// Every edge, ascending by `(src, dst)`, with its model.
    pub edges: Vec<EdgeSpec>,
    /// Partitions installed and not yet over, with `start_after` counted from `installed_at`.
    pub partitions: Vec<PartitionSpec>,
    /// The agents the router knows, ascending.
    pub agents: Vec<u8>,
    pub seed: u64,
    /// When the graph was last replaced as a whole, on the network's clock.
    pub installed_at: Duration,
}

/// A generated topology over the known agents (ascending), every edge both ways and ideal.
#[derive(Debug, Clone, PartialEq)]
pub enum Topology {
    Ring,
    Line,
    /// `None`: the lowest agent is the hub.
    Star {
        hub: Option<u8>,
    },
    Complete,
    /// Row-major over the agents; the agent count must be a multiple of `columns`.
    Grid {
        columns: usize,
    },
    /// Each agent to its `k` nearest by the given (mocap) positions, both ways; every known
    /// agent needs a position.
    Knn {
        k: usize,
        positions_m: BTreeMap<u8, [f64; 3]>,
    },
}

/// One packet as the router saw it: what the recorder gets, with times.
#[derive(Debug, Clone, PartialEq)]
pub struct ComputationTrace {
    /// When it was routed, on the network's clock.
    pub at: Duration,
    pub wall: WallTime,
    /// Source, destinations (the out-neighbours when it was sent), payload (CRTP payload
    /// after the header byte) and the decoded localization fields.
    pub packet: ComputationPacket,
}

/// Why `submit` refused a packet.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum SubmitError {
    /// The input queue is full; the packet was dropped and counted.
    #[error("the network's input queue is full (packet dropped)")]
    Full,
    /// The network task has stopped.
    #[error("the network has stopped")]
    Closed,
    /// Empty, or longer than a CRTP packet.
    #[error("a computation packet is 1 to 32 bytes, got {0}")]
    Length(usize),
}

/// Why a control call was refused. A refused call changes nothing.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum NetworkError {
    #[error("agent {0} is not in the network")]
    UnknownAgent(u8),
    #[error("self-loop on agent {0}: an agent does not send to itself")]
    SelfLoop(u8),
    #[error("edge {src}->{dst} is given twice")]
    DuplicateEdge { src: u8, dst: u8 },
    #[error("no edge {src}->{dst}")]
    UnknownEdge { src: u8, dst: u8 },
    #[error("invalid link model on {src}->{dst}: {reason}")]
    InvalidModel {
        src: u8,
        dst: u8,
        reason: &'static str,
    },
    #[error("invalid partition: {0}")]
    InvalidPartition(&'static str),
    #[error("invalid topology: {0}")]
    InvalidTopology(String),
    #[error("invalid [network] configuration: {0}")]
    Config(String),
    #[error("the router refused: {0}")]
    Router(netemu::Error),
    #[error("the network has stopped")]
    Closed,
}

/// Why a [`RemoteSink`] did not take a copy.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum RemoteDrop {
    /// No host owns the agent now (none ever did, or its host vanished).
    #[error("no federated host owns the agent")]
    NoOwner,
    /// The transport refused it (its session closing, say).
    #[error("the federation's transport refused the packet")]
    Refused,
}

/// Where the network hands the copies for agents of other federated hosts
/// (`federation::net` implements it over Zenoh). Called from the network task: never waits.
pub trait RemoteSink: Send + Sync + std::fmt::Debug + 'static {
    /// Hands `frame` (what the receiver's radio gets) from `src` to `dst`'s host; `sent_at`
    /// is when this host received the source's packet.
    fn send(&self, src: u8, dst: u8, frame: &[u8], sent_at: WallTime) -> Result<(), RemoteDrop>;
    /// Whether some other host owns `agent` now.
    fn reachable(&self, agent: u8) -> bool;
}

/// A copy from another federated host, for a local agent.
#[derive(Debug)]
pub(crate) struct RemoteInput {
    src: u8,
    dst: u8,
    frame: Frame,
    sent_at: WallTime,
}

pub(crate) enum Command {
    SetRemote(Arc<dyn RemoteSink>, oneshot::Sender<()>),
    GetGraph(oneshot::Sender<GraphSnapshot>),
    SetGraph(
        GraphSpec,
        oneshot::Sender<Result<GraphSnapshot, NetworkError>>,
    ),
    SetEdge(EdgeSpec, oneshot::Sender<Result<bool, NetworkError>>),
    DeleteEdge(u8, u8, oneshot::Sender<Result<(), NetworkError>>),
    SetLink(
        u8,
        u8,
        Option<netemu::LinkModel>,
        oneshot::Sender<Result<(), NetworkError>>,
    ),
    LoadTopology(
        Topology,
        oneshot::Sender<Result<GraphSnapshot, NetworkError>>,
    ),
    AddPartition(PartitionSpec, oneshot::Sender<Result<(), NetworkError>>),
    Stats(oneshot::Sender<NetworkStats>),
    ResetStats(oneshot::Sender<()>),
    SetAgent(u8, AgentRoute, oneshot::Sender<Result<(), NetworkError>>),
    RemoveAgent(u8, oneshot::Sender<Result<(), NetworkError>>),
    Print(oneshot::Sender<String>),
}

/// A packet on its way through the task.
#[derive(Debug)]
pub(crate) struct Input {
    from: u8,
    frame: Frame,
    submitted_at: tokio::time::Instant,
}

/// The rest of radiod's way into the network. Cheap to clone.
#[derive(Debug, Clone)]
pub struct NetworkHandle {
    inputs: mpsc::Sender<Input>,
    remote_inputs: mpsc::Sender<RemoteInput>,
    commands: mpsc::Sender<Command>,
    trace: broadcast::Sender<Arc<ComputationTrace>>,
    input_dropped: Arc<AtomicU64>,
    remote_dropped: Arc<AtomicU64>,
}

impl NetworkHandle {
    /// Hands the network a computation packet `from` an agent (header byte first). Never
    /// waits: a full input queue drops the packet, counts it and says [`SubmitError::Full`].
    pub fn submit(&self, from: u8, bytes: &[u8]) -> Result<(), SubmitError> {
        if bytes.is_empty() || bytes.len() > crtp::MAX_PACKET {
            return Err(SubmitError::Length(bytes.len()));
        }
        let frame: Frame = bytes.iter().copied().collect();
        let input = Input {
            from,
            frame,
            submitted_at: tokio::time::Instant::now(),
        };
        match self.inputs.try_send(input) {
            Ok(()) => Ok(()),
            Err(mpsc::error::TrySendError::Full(_)) => {
                self.input_dropped.fetch_add(1, Ordering::Relaxed);
                Err(SubmitError::Full)
            }
            Err(mpsc::error::TrySendError::Closed(_)) => Err(SubmitError::Closed),
        }
    }

    /// A copy another federated host routed to local agent `dst` (`frame`: header byte first,
    /// what the radio gets). Never waits: a full queue (as big as the input queue) drops it,
    /// counts it ([`NetworkStats::remote_input_dropped`]) and says [`SubmitError::Full`].
    pub fn deliver_remote(
        &self,
        src: u8,
        dst: u8,
        frame: &[u8],
        sent_at: WallTime,
    ) -> Result<(), SubmitError> {
        if frame.is_empty() || frame.len() > crtp::MAX_PACKET {
            return Err(SubmitError::Length(frame.len()));
        }
        let input = RemoteInput {
            src,
            dst,
            frame: frame.iter().copied().collect(),
            sent_at,
        };
        match self.remote_inputs.try_send(input) {
            Ok(()) => Ok(()),
            Err(mpsc::error::TrySendError::Full(_)) => {
                self.remote_dropped.fetch_add(1, Ordering::Relaxed);
                Err(SubmitError::Full)
            }
            Err(mpsc::error::TrySendError::Closed(_)) => Err(SubmitError::Closed),
        }
    }

    /// Installs where copies for other hosts' agents go (federation; module docs).
    pub async fn set_remote(&self, sink: Arc<dyn RemoteSink>) -> Result<(), NetworkError> {
        self.call(|r| Command::SetRemote(sink, r))
            .await
            .ok_or(NetworkError::Closed)
    }

    /// Packets `submit` dropped because the input queue was full, since spawn.
    pub fn input_dropped(&self) -> u64 {
        self.input_dropped.load(Ordering::Relaxed)
    }

    /// Every routed packet from now on. Bounded: a receiver that falls more than
    /// [`NetworkOptions::trace_capacity`] behind loses the oldest (`RecvError::Lagged(n)`).
    pub fn subscribe(&self) -> broadcast::Receiver<Arc<ComputationTrace>> {
        self.trace.subscribe()
    }

    async fn call<T>(&self, cmd: impl FnOnce(oneshot::Sender<T>) -> Command) -> Option<T> {
        let (tx, rx) = oneshot::channel();
        self.commands.send(cmd(tx)).await.ok()?;
        rx.await.ok()
    }

    pub async fn graph(&self) -> Result<GraphSnapshot, NetworkError> {
        self.call(Command::GetGraph)
            .await
            .ok_or(NetworkError::Closed)
    }

    /// Replaces every edge (and the pending partitions) at once; statistics restart.
    pub async fn set_graph(&self, spec: GraphSpec) -> Result<GraphSnapshot, NetworkError> {
        self.call(|r| Command::SetGraph(spec, r))
            .await
            .unwrap_or(Err(NetworkError::Closed))
    }

    /// Creates an edge, or replaces its model; `Ok(true)` if it was new.
    pub async fn set_edge(&self, edge: EdgeSpec) -> Result<bool, NetworkError> {
        self.call(|r| Command::SetEdge(edge, r))
            .await
            .unwrap_or(Err(NetworkError::Closed))
    }

    /// Deletes an edge; its counters stay until the next reset or `set_graph`.
    pub async fn delete_edge(&self, src: u8, dst: u8) -> Result<(), NetworkError> {
        self.call(|r| Command::DeleteEdge(src, dst, r))
            .await
            .unwrap_or(Err(NetworkError::Closed))
    }

    /// Sets (or with `None` clears) the link model of an existing edge.
    pub async fn set_link(
        &self,
        src: u8,
        dst: u8,
        model: Option<netemu::LinkModel>,
    ) -> Result<(), NetworkError> {
        self.call(|r| Command::SetLink(src, dst, model, r))
            .await
            .unwrap_or(Err(NetworkError::Closed))
    }

    /// Replaces the graph with a generated topology over the known agents (as `set_graph`).
    pub async fn load_topology(&self, t: Topology) -> Result<GraphSnapshot, NetworkError> {
        self.call(|r| Command::LoadTopology(t, r))
            .await
            .unwrap_or(Err(NetworkError::Closed))
    }

    /// Schedules a partition, its start counted from now.
    pub async fn add_partition(&self, p: PartitionSpec) -> Result<(), NetworkError> {
        self.call(|r| Command::AddPartition(p, r))
            .await
            .unwrap_or(Err(NetworkError::Closed))
    }

    pub async fn stats(&self) -> Result<NetworkStats, NetworkError> {
        let mut s = self
            .call(Command::Stats)
            .await
            .ok_or(NetworkError::Closed)?;
        s.input_dropped = self.input_dropped();
        s.remote_input_dropped = self.remote_dropped.load(Ordering::Relaxed);
        Ok(s)
    }

    /// Zeroes the per-edge and per-agent counters and the latency histogram.
    pub async fn reset_stats(&self) -> Result<(), NetworkError> {
        self.call(Command::ResetStats)
            .await
            .ok_or(NetworkError::Closed)
    }

    /// Adds an agent, or moves it to another scheduler slot (a Crazyflie added or re-added).
    pub async fn set_agent(&self, agent: u8, route: AgentRoute) -> Result<(), NetworkError> {
        self.call(|r| Command::SetAgent(agent, route, r))
            .await
            .unwrap_or(Err(NetworkError::Closed))
    }

    /// Forgets an agent's slot: copies due to it are dropped as unreachable until it is set
    /// again. Its edges stay (netemu agents are permanent).
    pub async fn remove_agent(&self, agent: u8) -> Result<(), NetworkError> {
        self.call(|r| Command::RemoveAgent(agent, r))
            .await
            .unwrap_or(Err(NetworkError::Closed))
    }

    /// The thesis's startup printout (figure 4.1): every edge, then the adjacency matrix.
    pub async fn startup_log(&self) -> Result<String, NetworkError> {
        self.call(Command::Print).await.ok_or(NetworkError::Closed)
    }
}

/// Starting the network task.
#[derive(Debug)]
pub struct Network;

impl Network {
    /// Starts the task on the current runtime with `graph` over `agents` (their routes; more
    /// can be set later). The task stops when `shutdown` is cancelled or every handle is
    /// dropped.
    pub fn spawn(
        options: NetworkOptions,
        graph: GraphSpec,
        agents: BTreeMap<u8, AgentRoute>,
        recorder: Option<RecorderHandle>,
        shutdown: CancellationToken,
    ) -> Result<(NetworkHandle, tokio::task::JoinHandle<()>), NetworkError> {
        let (in_tx, in_rx) = mpsc::channel(options.input_capacity.max(1));
        let (remote_tx, remote_rx) = mpsc::channel(options.input_capacity.max(1));
        let (cmd_tx, cmd_rx) = mpsc::channel(options.command_capacity.max(1));
        let (trace_tx, _) = broadcast::channel(options.trace_capacity.max(1));
        let task = task::Task::new(
            &options,
            &graph,
            agents,
            recorder,
            trace_tx.clone(),
            in_rx,
            remote_rx,
            cmd_rx,
        )?;
        let join = tokio::spawn(task.run(shutdown));
        Ok((
            NetworkHandle {
                inputs: in_tx,
                remote_inputs: remote_tx,
                commands: cmd_tx,
                trace: trace_tx,
                input_dropped: Arc::new(AtomicU64::new(0)),
                remote_dropped: Arc::new(AtomicU64::new(0)),
            },
            join,
        ))
    }

    /// Starts the task with `config`'s `[network]`: the topology (or edge list, or matrix)
    /// over the config's agents, `default_link` on every edge, `[[network.edge_link]]`
    /// overrides, and `[[network.partitions]]` timed from now. `knn` needs the agents'
    /// positions (mocap, metres): without them it is an error.
    pub fn spawn_from_config(
        config: &Config,
        options: NetworkOptions,
        agents: BTreeMap<u8, AgentRoute>,
        positions_m: Option<&BTreeMap<u8, [f64; 3]>>,
        recorder: Option<RecorderHandle>,
        shutdown: CancellationToken,
    ) -> Result<(NetworkHandle, tokio::task::JoinHandle<()>), NetworkError> {
        let spec = graph_from_config(config, positions_m)?;
        let mut options = options;
        // Agents the config names but that have no route (yet) are still in the graph.
        options.extra_agents.extend(config.network_agents());
        Network::spawn(options, spec, agents, recorder, shutdown)
    }
}

/// `config`'s `[network]` as a [`GraphSpec`].
pub fn graph_from_config(
    config: &Config,
    positions_m: Option<&BTreeMap<u8, [f64; 3]>>,
) -> Result<GraphSpec, NetworkError> {
    let net = &config.network;
    let pairs = match net.edges_for(&config.network_agents()) {
        Some(p) => p,
        None => {
            let pos = positions_m.ok_or_else(|| {
                NetworkError::Config("topology = \"knn\" needs the agents' positions".to_owned())
            })?;
            let k = net.k.unwrap_or(2);
            config::NetworkConfig::knn_edges(k, pos)
        }
    };
    let default = net.default_link.clone();
    let mut overrides: BTreeMap<(u8, u8), Option<netemu::LinkModel>> = BTreeMap::new();
    for el in &net.edge_link {
        let m = el.link.clone();
        overrides.insert((el.from, el.to), m.clone());
        if el.both_ways {
            overrides.insert((el.to, el.from), m);
        }
    }
    let edges = pairs
        .iter()
        .map(|&[src, dst]| EdgeSpec {
            src,
            dst,
            model: overrides
                .get(&(src, dst))
                .cloned()
                .unwrap_or_else(|| default.clone()),
        })
        .collect();
    Ok(GraphSpec {
        edges,
        partitions: net.partitions.clone(),
    })
}

/// What a bandwidth cap charges per packet: a whole CRTP frame, as `network.proto` says.
pub(crate) use config::link_keys::FRAME_BYTES;
