//! The network's tokio task: the router, its inputs, its deliveries and its books.

use std::collections::{BTreeMap, BTreeSet};
use std::sync::Arc;
use std::time::Duration;

use crtp::header::{Direction, Header, Port};
use crtp::message::Service;
use crtp::safelink::Frame;
use crtp::thesis::{pack_states, Computation};
use netemu::{AgentId, DropReason, Edge, PartitionId, Router, TraceRecord};
use tokio::sync::{broadcast, mpsc};
use tokio::time::Instant;
use tokio_util::sync::CancellationToken;

use super::stats::{Books, NetworkStats};
use super::{
    AgentRoute, Command, ComputationTrace, EdgeSpec, GraphSnapshot, GraphSpec, Input, NetworkError,
    NetworkOptions, PartitionSpec, RemoteInput, RemoteSink, Topology, FRAME_BYTES,
};
use crate::config;
use crate::record::event::{ComputationPacket, Localization, WallTime};
use crate::record::RecorderHandle;

/// Trace events the router may hold between two drains. The task drains after every router
/// call; a send to `n` out-neighbours makes at most `1 + 3n` events (the send, then per copy
/// a duplicate and two drops), and agents are `u8`s, so one call stays far below this.
/// Overflow would drop the oldest and be counted ([`NetworkStats::trace_dropped`]).
const TRACE_BUFFER: usize = 8192;

/// What the router carries: the frame as the vehicle sent it (traced and recorded), the frame
/// each receiver gets (the same, except that a compact state becomes a one-item packed packet,
/// which the receiver's scheduler may merge with another: `scheduler::core`, "Computation
/// packing"), and when it was submitted (for the added latency).
#[derive(Debug, Clone)]
pub(super) struct Routed {
    frame: Frame,
    deliver: Frame,
    submitted_at: Instant,
}

#[derive(Debug)]
struct InstalledPartition {
    id: PartitionId,
    spec: PartitionSpec,
    start: Duration,
    end: Duration,
}

pub(super) struct Task {
    router: Router<Routed>,
    epoch: Instant,
    wall_epoch: WallTime,
    routes: BTreeMap<u8, AgentRoute>,
    books: Books,
    recorder: Option<RecorderHandle>,
    trace: broadcast::Sender<Arc<ComputationTrace>>,
    inputs: mpsc::Receiver<Input>,
    remote_inputs: mpsc::Receiver<RemoteInput>,
    /// Where copies for other federated hosts' agents go; `None` without federation.
    remote: Option<Arc<dyn RemoteSink>>,
    commands: mpsc::Receiver<Command>,
    max_inputs: usize,
    input_capacity: usize,
    installed_at: Duration,
    partitions: Vec<InstalledPartition>,
}

fn id(a: u8) -> AgentId {
    AgentId(a.into())
}

fn edge(src: u8, dst: u8) -> Edge {
    Edge::new(id(src), id(dst))
}

fn agent_u8(a: AgentId) -> u8 {
    // Every agent the task adds is a u8; anything else would be a netemu bug, shown as 255.
    u8::try_from(a.0).unwrap_or(u8::MAX)
}

fn router_error(e: netemu::Error) -> NetworkError {
    match e {
        netemu::Error::UnknownAgent(a) => NetworkError::UnknownAgent(agent_u8(a)),
        netemu::Error::SelfLoop(a) => NetworkError::SelfLoop(agent_u8(a)),
        netemu::Error::DuplicateEdge(e) => NetworkError::DuplicateEdge {
            src: agent_u8(e.src),
            dst: agent_u8(e.dst),
        },
        netemu::Error::UnknownEdge(e) => NetworkError::UnknownEdge {
            src: agent_u8(e.src),
            dst: agent_u8(e.dst),
        },
        other => NetworkError::Router(other),
    }
}

/// The packet as a computation, if it is a well-formed port 11 channel 1 packet, or a channel 3
/// compact state, from agent `from`; `Err` if radiod must refuse it.
fn decode_from(frame: &[u8], from: u8) -> Result<Computation, ()> {
    let (&h, payload) = frame.split_first().ok_or(())?;
    let header = Header::from_byte(h);
    if header.port != Port::COMPUTATION || !matches!(header.channel.get(), 1 | 3) {
        return Err(());
    }
    let c = Computation::decode(Direction::Downlink, header.channel, payload).map_err(|_| ())?;
    let src = match &c {
        Computation::LocalizationData { src_agent, .. } | Computation::Data { src_agent, .. } => {
            *src_agent
        }
        Computation::LocalizationCompact { state, .. } => state.src_agent,
        _ => return Err(()),
    };
    if src == from {
        Ok(c)
    } else {
        Err(())
    }
}

/// The packet's localization fields if it is a well-formed port 11 channel 1 packet, or a
/// channel 3 compact state, from agent `from` (`Ok(None)` for another computation type);
/// `Err` if radiod must refuse it.
fn check_packet(frame: &[u8], from: u8) -> Result<Option<Localization>, ()> {
    Ok(localization_of(&decode_from(frame, from)?))
}

fn localization_of(c: &Computation) -> Option<Localization> {
    match *c {
        Computation::LocalizationData {
            src_agent,
            x_hat_m,
            y_hat_m,
            z_hat_m,
            alpha,
            beta,
            gamma,
            range_m,
        } => Some(Localization {
            src_agent,
            x_hat_m: x_hat_m.into(),
            y_hat_m: y_hat_m.into(),
            z_hat_m: z_hat_m.into(),
            alpha: alpha.into(),
            beta: beta.into(),
            gamma: gamma.into(),
            range_m: range_m.into(),
        }),
        Computation::LocalizationCompact { state, range_m, .. } => Some(Localization {
            src_agent: state.src_agent,
            x_hat_m: state.x_hat_m.into(),
            y_hat_m: state.y_hat_m.into(),
            z_hat_m: state.z_hat_m.into(),
            alpha: state.alpha.into(),
            beta: state.beta.into(),
            gamma: state.gamma.into(),
            range_m: range_m.into(),
        }),
        _ => None,
    }
}

/// What a receiver gets for `frame`, which decoded as `c` ([`decode_from`]): a compact state
/// as a one-item packed packet (port 11 channel 3 towards the vehicle: the state without the
/// range, which only the ground logs), anything else unchanged.
fn delivery_frame(frame: &Frame, c: &Computation) -> Frame {
    match c {
        Computation::LocalizationCompact {
            encoding, state, ..
        } => pack_states(*encoding, &[*state]).unwrap_or_else(|_| frame.clone()),
        _ => frame.clone(),
    }
}

impl Task {
    // The task's parts, each a queue end or a setting: one call site (`Network::spawn`).
    #[allow(clippy::too_many_arguments)]
    pub(super) fn new(
        options: &NetworkOptions,
        graph: &GraphSpec,
        routes: BTreeMap<u8, AgentRoute>,
        recorder: Option<RecorderHandle>,
        trace: broadcast::Sender<Arc<ComputationTrace>>,
        inputs: mpsc::Receiver<Input>,
        remote_inputs: mpsc::Receiver<RemoteInput>,
        commands: mpsc::Receiver<Command>,
    ) -> Result<Task, NetworkError> {
        let mut router = Router::new(options.router.clone()).map_err(router_error)?;
        router.set_packet_len(|_| FRAME_BYTES as usize);
        router.set_trace_buffer(TRACE_BUFFER);
        let mut agents: BTreeSet<u8> = routes.keys().copied().collect();
        agents.extend(options.extra_agents.iter().copied());
        agents.extend(graph.edges.iter().flat_map(|e| [e.src, e.dst]));
        for a in agents {
            router.add_agent(id(a)).map_err(router_error)?;
        }
        let wall_epoch = options.wall_epoch.unwrap_or_else(|| {
            // radiod's one wall-clock read for the network: recorder timestamps only.
            WallTime::from_system_time(std::time::SystemTime::now())
        });
        let mut task = Task {
            router,
            epoch: Instant::now(),
            wall_epoch,
            routes,
            books: Books::default(),
            recorder,
            trace,
            inputs,
            remote_inputs,
            remote: None,
            commands,
            max_inputs: options.max_inputs_per_cycle.max(1),
            input_capacity: options.input_capacity.max(1),
            installed_at: Duration::ZERO,
            partitions: Vec::new(),
        };
        task.install(graph)?;
        Ok(task)
    }

    fn now(&self) -> Duration {
        Instant::now().saturating_duration_since(self.epoch)
    }

    pub(super) async fn run(mut self, shutdown: CancellationToken) {
        let mut inputs_open = true;
        let mut remote_open = true;
        let mut commands_open = true;
        while inputs_open || commands_open {
            let wake = self.router.poll_timeout().map(|d| self.epoch + d);
            tokio::select! {
                biased;
                () = shutdown.cancelled() => break,
                cmd = self.commands.recv(), if commands_open => match cmd {
                    Some(c) => {
                        // Inputs submitted before the command was sent are handled before
                        // it, so a graph change applies exactly to what comes after, and
                        // stats include everything submitted so far.
                        self.drain_inputs(self.input_capacity);
                        self.command(c);
                    }
                    None => commands_open = false,
                },
                input = self.inputs.recv(), if inputs_open => match input {
                    Some(i) => {
                        self.input(i);
                        self.drain_inputs(self.max_inputs - 1);
                    }
                    None => inputs_open = false,
                },
                remote = self.remote_inputs.recv(), if remote_open => match remote {
                    Some(r) => {
                        self.remote_input(r);
                        for _ in 1..self.max_inputs {
                            match self.remote_inputs.try_recv() {
                                Ok(r) => self.remote_input(r),
                                Err(_) => break,
                            }
                        }
                    }
                    None => remote_open = false,
                },
                () = sleep_until(wake), if wake.is_some() => {}
            }
            self.deliver();
        }
    }

    /// Handles up to `max` inputs already queued.
    fn drain_inputs(&mut self, max: usize) {
        for _ in 0..max {
            match self.inputs.try_recv() {
                Ok(i) => self.input(i),
                Err(_) => break,
            }
        }
    }

    fn input(&mut self, i: Input) {
        let now = self.now();
        let decoded = decode_from(&i.frame, i.from);
        let (Ok(c), true) = (&decoded, self.router.has_agent(id(i.from))) else {
            self.books.agent(i.from).rejected += 1;
            return;
        };
        let routed = Routed {
            deliver: delivery_frame(&i.frame, c),
            frame: i.frame,
            submitted_at: i.submitted_at,
        };
        if self.router.handle_packet(now, id(i.from), routed).is_err() {
            self.books.agent(i.from).rejected += 1;
        }
        self.drain_trace();
        // Deliver at once, so the router's FIFOs never fill within one burst of inputs.
        self.deliver();
    }

    /// A copy another federated host routed to a local agent: straight to its scheduler (the
    /// sending host applied the edge's model).
    fn remote_input(&mut self, r: RemoteInput) {
        let ok = self
            .routes
            .get(&r.dst)
            .is_some_and(|route| route.scheduler.send_only(route.cf, &r.frame).is_ok());
        let edge = self.books.edge(r.src, r.dst);
        if ok {
            // The cross-host latency needs the sending host's clock: the wall clock (one
            // machine, or hosts whose clocks agree).
            let now = WallTime::from_system_time(std::time::SystemTime::now());
            let latency = Duration::from_nanos(now.unix_ns.saturating_sub(r.sent_at.unix_ns));
            edge.delivered += 1;
            edge.delay.record(latency);
            self.books.agent(r.dst).received += 1;
            self.books.cross_host_latency.record(latency);
        } else {
            edge.dropped_unreachable += 1;
        }
    }

    /// The wall-clock time of a tokio instant, from the task's epochs.
    fn wall_of(&self, at: Instant) -> WallTime {
        let since = at.saturating_duration_since(self.epoch);
        WallTime::from_unix_ns(
            self.wall_epoch
                .unix_ns
                .saturating_add(u64::try_from(since.as_nanos()).unwrap_or(u64::MAX)),
        )
    }

    fn deliver(&mut self) {
        let now = self.now();
        while let Some(d) = self.router.poll_any(now) {
            let (src, dst) = (agent_u8(d.from), agent_u8(d.to));
            if let (None, Some(remote)) = (self.routes.get(&dst), &self.remote) {
                let sent_at = self.wall_of(d.payload.submitted_at);
                let ok = remote.send(src, dst, &d.payload.deliver, sent_at).is_ok();
                let edge = self.books.edge(src, dst);
                if ok {
                    edge.forwarded += 1;
                } else {
                    edge.dropped_unreachable += 1;
                }
                continue;
            }
            let ok = self
                .routes
                .get(&dst)
                .is_some_and(|r| r.scheduler.send_only(r.cf, &d.payload.deliver).is_ok());
            let edge = self.books.edge(src, dst);
            if ok {
                let latency = Instant::now().saturating_duration_since(d.payload.submitted_at);
                edge.delivered += 1;
                edge.delay.record(latency);
                self.books.agent(dst).received += 1;
                self.books.added_latency.record(latency);
            } else {
                edge.dropped_unreachable += 1;
            }
        }
        self.drain_trace();
    }

    /// Books every router event and traces every send.
    fn drain_trace(&mut self) {
        while let Some(ev) = self.router.poll_trace() {
            match ev {
                TraceRecord::Sent {
                    at,
                    from,
                    to,
                    payload,
                } => {
                    let src = agent_u8(from);
                    self.books.agent(src).sent += 1;
                    let dsts: Vec<u8> = to.iter().map(|&a| agent_u8(a)).collect();
                    for &d in &dsts {
                        self.books.edge(src, d).offered += 1;
                    }
                    self.emit(at, src, dsts, &payload.frame);
                }
                TraceRecord::Duplicated { edge, .. } => {
                    self.books
                        .edge(agent_u8(edge.src), agent_u8(edge.dst))
                        .duplicated += 1;
                }
                TraceRecord::Dropped { edge, reason, .. } => {
                    let e = self.books.edge(agent_u8(edge.src), agent_u8(edge.dst));
                    match reason {
                        DropReason::QueueFull => e.dropped_queue += 1,
                        DropReason::Loss => e.dropped_loss += 1,
                        DropReason::Partition => e.dropped_partition += 1,
                        DropReason::Backlog => e.dropped_bandwidth += 1,
                        DropReason::InFlightLimit => e.dropped_in_flight += 1,
                    }
                }
                TraceRecord::Delivered { .. } => {}
            }
        }
    }

    fn emit(&mut self, at: Duration, src: u8, dsts: Vec<u8>, frame: &[u8]) {
        let want_live = self.trace.receiver_count() > 0;
        if self.recorder.is_none() && !want_live {
            return;
        }
        let localization = check_packet(frame, src).ok().flatten();
        let wall = WallTime::from_unix_ns(
            self.wall_epoch
                .unix_ns
                .saturating_add(u64::try_from(at.as_nanos()).unwrap_or(u64::MAX)),
        );
        let packet = ComputationPacket {
            source_agent: src,
            destination_agents: dsts,
            payload: frame.get(1..).unwrap_or(&[]).to_vec(),
            localization,
        };
        if let Some(r) = &self.recorder {
            // Drop-and-count is the recorder's policy when its queue is full.
            let _ = r.record(wall, packet.clone());
        }
        if want_live {
            // Fails only when the last receiver left meanwhile: nobody to tell.
            let _ = self
                .trace
                .send(Arc::new(ComputationTrace { at, wall, packet }));
        }
    }

    // ----- control -----

    fn command(&mut self, c: Command) {
        // A dropped reply receiver means the caller gave up: nothing to do.
        match c {
            Command::SetRemote(sink, r) => {
                self.remote = Some(sink);
                let _ = r.send(());
            }
            Command::GetGraph(r) => {
                let _ = r.send(self.snapshot());
            }
            Command::SetGraph(spec, r) => {
                let res = self.install(&spec).map(|()| self.snapshot());
                let _ = r.send(res);
            }
            Command::SetEdge(e, r) => {
                let _ = r.send(self.set_edge(e));
            }
            Command::DeleteEdge(src, dst, r) => {
                let res = self
                    .router
                    .remove_edge(edge(src, dst))
                    .map_err(router_error);
                let _ = r.send(res);
            }
            Command::SetLink(src, dst, model, r) => {
                let res = self.set_link(src, dst, model);
                let _ = r.send(res);
            }
            Command::LoadTopology(t, r) => {
                let res = self
                    .topology(&t)
                    .and_then(|spec| self.install(&spec))
                    .map(|()| self.snapshot());
                let _ = r.send(res);
            }
            Command::AddPartition(p, r) => {
                let res = self.check_partition(&p).and_then(|()| {
                    if self.live_partitions() >= self.router.config().max_partitions {
                        return Err(router_error(netemu::Error::TooManyPartitions {
                            max: self.router.config().max_partitions,
                        }));
                    }
                    self.schedule(&p, self.now())
                });
                let _ = r.send(res);
            }
            Command::Stats(r) => {
                let _ = r.send(self.stats());
            }
            Command::ResetStats(r) => {
                self.books.reset(self.now());
                let _ = r.send(());
            }
            Command::SetAgent(a, route, r) => {
                let res = if self.router.has_agent(id(a)) {
                    Ok(())
                } else {
                    self.router.add_agent(id(a)).map_err(router_error)
                };
                if res.is_ok() {
                    self.routes.insert(a, route);
                }
                let _ = r.send(res);
            }
            Command::RemoveAgent(a, r) => {
                let res = if self.routes.remove(&a).is_some() || self.router.has_agent(id(a)) {
                    Ok(())
                } else {
                    Err(NetworkError::UnknownAgent(a))
                };
                let _ = r.send(res);
            }
            Command::Print(r) => {
                let _ = r.send(self.router.graph().startup_log());
            }
        }
    }

    fn known(&self, a: u8) -> Result<(), NetworkError> {
        if self.router.has_agent(id(a)) {
            Ok(())
        } else {
            Err(NetworkError::UnknownAgent(a))
        }
    }

    fn check_edge(&self, e: &EdgeSpec) -> Result<(), NetworkError> {
        if e.src == e.dst {
            return Err(NetworkError::SelfLoop(e.src));
        }
        self.known(e.src)?;
        self.known(e.dst)?;
        if let Some(m) = &e.model {
            check_model(e.src, e.dst, m)?;
        }
        Ok(())
    }

    fn check_partition(&self, p: &PartitionSpec) -> Result<(), NetworkError> {
        if p.agents.is_empty() {
            return Err(NetworkError::InvalidPartition("it names no agent"));
        }
        if p.duration.is_zero() {
            return Err(NetworkError::InvalidPartition("its duration must be > 0"));
        }
        p.agents.iter().try_for_each(|&a| {
            if self.router.has_agent(a) {
                Ok(())
            } else {
                Err(NetworkError::UnknownAgent(agent_u8(a)))
            }
        })
    }

    fn live_partitions(&self) -> usize {
        let now = self.now();
        self.partitions.iter().filter(|p| p.end > now).count()
    }

    fn schedule(&mut self, p: &PartitionSpec, base: Duration) -> Result<(), NetworkError> {
        let window = p.at(base);
        let (start, end) = (window.start, window.end);
        let id = self
            .router
            .schedule_partition(window)
            .map_err(router_error)?;
        let now = self.now();
        self.partitions.retain(|q| q.end > now);
        self.partitions.push(InstalledPartition {
            id,
            spec: p.clone(),
            start,
            end,
        });
        Ok(())
    }

    /// Replaces the graph and the partitions, all checked first; statistics restart.
    fn install(&mut self, spec: &GraphSpec) -> Result<(), NetworkError> {
        let mut seen = BTreeSet::new();
        for e in &spec.edges {
            self.check_edge(e)?;
            if !seen.insert((e.src, e.dst)) {
                return Err(NetworkError::DuplicateEdge {
                    src: e.src,
                    dst: e.dst,
                });
            }
        }
        for p in &spec.partitions {
            self.check_partition(p)?;
        }
        let max = self.router.config().max_partitions;
        if spec.partitions.len() > max {
            return Err(router_error(netemu::Error::TooManyPartitions { max }));
        }
        let mut graph = netemu::Graph::with_agents(self.router.agents());
        for e in &spec.edges {
            graph.add_edge(edge(e.src, e.dst)).map_err(router_error)?;
        }
        // Everything is checked: from here on nothing can fail but a netemu bug.
        for p in std::mem::take(&mut self.partitions) {
            // One that has ended may already be forgotten by the router: fine.
            let _ = self.router.cancel_partition(p.id);
        }
        self.router.set_graph(&graph).map_err(router_error)?;
        for e in &spec.edges {
            self.router
                .set_link(edge(e.src, e.dst), e.model.clone())
                .map_err(router_error)?;
        }
        let now = self.now();
        for p in &spec.partitions {
            self.schedule(p, now)?;
        }
        self.installed_at = now;
        self.books.reset(now);
        Ok(())
    }

    fn set_edge(&mut self, e: EdgeSpec) -> Result<bool, NetworkError> {
        self.check_edge(&e)?;
        let edge = edge(e.src, e.dst);
        let created = !self.router.has_edge(edge);
        self.router
            .upsert_edge(edge, e.model)
            .map_err(router_error)?;
        Ok(created)
    }

    fn set_link(
        &mut self,
        src: u8,
        dst: u8,
        model: Option<netemu::LinkModel>,
    ) -> Result<(), NetworkError> {
        let edge = edge(src, dst);
        if !self.router.has_edge(edge) {
            return Err(NetworkError::UnknownEdge { src, dst });
        }
        if let Some(m) = &model {
            check_model(src, dst, m)?;
        }
        self.router.set_link(edge, model).map_err(router_error)
    }

    fn topology(&self, t: &Topology) -> Result<GraphSpec, NetworkError> {
        let agents: Vec<u8> = self.router.agents().map(agent_u8).collect();
        let mut net = config::NetworkConfig::default();
        let pairs = match t {
            Topology::Ring => {
                net.topology = Some(config::Topology::Ring);
                net.edges_for(&agents)
            }
            Topology::Line => {
                net.topology = Some(config::Topology::Line);
                net.edges_for(&agents)
            }
            Topology::Complete => {
                net.topology = Some(config::Topology::Complete);
                net.edges_for(&agents)
            }
            Topology::Star { hub } => {
                if let Some(h) = hub {
                    self.known(*h)?;
                }
                net.topology = Some(config::Topology::Star);
                net.hub = *hub;
                net.edges_for(&agents)
            }
            Topology::Grid { columns } => {
                if *columns == 0 || !agents.len().is_multiple_of(*columns) {
                    return Err(NetworkError::InvalidTopology(format!(
                        "a grid of {columns} columns needs a multiple of {columns} agents, \
                         there are {}",
                        agents.len()
                    )));
                }
                net.topology = Some(config::Topology::Grid);
                net.columns = Some(*columns);
                net.edges_for(&agents)
            }
            Topology::Knn { k, positions_m } => {
                if let Some(a) = agents.iter().find(|a| !positions_m.contains_key(a)) {
                    return Err(NetworkError::InvalidTopology(format!(
                        "knn: no position for agent {a}"
                    )));
                }
                if let Some(a) = positions_m.keys().find(|a| !agents.contains(a)) {
                    return Err(NetworkError::UnknownAgent(*a));
                }
                if positions_m.values().flatten().any(|v| !v.is_finite()) {
                    return Err(NetworkError::InvalidTopology(
                        "knn: positions must be finite".to_owned(),
                    ));
                }
                if *k == 0 || *k >= agents.len() {
                    return Err(NetworkError::InvalidTopology(format!(
                        "knn: k = {k} must be in 1..{}",
                        agents.len()
                    )));
                }
                Some(config::NetworkConfig::knn_edges(*k, positions_m))
            }
        };
        let pairs = pairs.ok_or_else(|| NetworkError::InvalidTopology("no edges".to_owned()))?;
        Ok(GraphSpec::from_pairs(&pairs))
    }

    fn snapshot(&self) -> GraphSnapshot {
        let graph = self.router.graph();
        let edges = graph
            .edges()
            .map(|e| EdgeSpec {
                src: agent_u8(e.src),
                dst: agent_u8(e.dst),
                model: self.router.link_model(e).cloned(),
            })
            .collect();
        let now = self.now();
        let partitions = self
            .partitions
            .iter()
            .filter(|p| p.end > now)
            .map(|p| PartitionSpec {
                agents: p.spec.agents.clone(),
                start_after: p.start.saturating_sub(self.installed_at),
                duration: p.end.saturating_sub(p.start),
            })
            .collect();
        GraphSnapshot {
            edges,
            partitions,
            agents: graph.agents().map(agent_u8).collect(),
            seed: self.router.config().seed,
            installed_at: self.installed_at,
        }
    }

    fn stats(&self) -> NetworkStats {
        let mut edges = self.books.edges.clone();
        for (e, s) in self.router.all_edge_stats() {
            let (src, dst) = (agent_u8(e.src), agent_u8(e.dst));
            let r = edges.entry((src, dst)).or_default();
            r.src = src;
            r.dst = dst;
            r.in_flight = s.queued;
        }
        let mut agents = self.books.agents.clone();
        for a in self.router.agents().map(agent_u8) {
            let r = agents.entry(a).or_default();
            r.agent = a;
        }
        for (a, r) in agents.iter_mut() {
            r.reachable = self.routes.contains_key(a)
                || self.remote.as_ref().is_some_and(|s| s.reachable(*a));
        }
        let router = self.router.stats();
        NetworkStats {
            since: self.books.since,
            at: self.now(),
            edges: edges.into_values().collect(),
            agents: agents.into_values().collect(),
            added_latency: self.books.added_latency.clone(),
            cross_host_latency: self.books.cross_host_latency.clone(),
            input_dropped: 0,
            remote_input_dropped: 0,
            trace_dropped: router.trace_dropped,
            router,
        }
    }
}

/// A model is checked by compiling it on a scratch router (netemu validates when a model is
/// set), so that a refused model never leaves the real router half changed.
fn check_model(src: u8, dst: u8, m: &netemu::LinkModel) -> Result<(), NetworkError> {
    let mut scratch: Router<()> =
        Router::new(netemu::RouterConfig::default()).map_err(router_error)?;
    for a in [0u16, 1] {
        scratch.add_agent(AgentId(a)).map_err(router_error)?;
    }
    match scratch.add_edge_with(Edge::new(0u16, 1u16), Some(m.clone())) {
        Ok(()) => Ok(()),
        Err(netemu::Error::InvalidModel(reason)) => {
            Err(NetworkError::InvalidModel { src, dst, reason })
        }
        Err(e) => Err(router_error(e)),
    }
}

async fn sleep_until(at: Option<Instant>) {
    match at {
        Some(at) => tokio::time::sleep_until(at).await,
        None => std::future::pending().await,
    }
}

#[cfg(test)]
mod compact_tests {
    use super::*;
    use crtp::thesis::{LocState, StateEncoding};

    fn state(src_agent: u8) -> LocState {
        LocState {
            src_agent,
            x_hat_m: 1.5,
            y_hat_m: -0.25,
            z_hat_m: 0.0,
            alpha: 0.125,
            beta: 0.0,
            gamma: 0.0,
        }
    }

    fn compact(src: u8) -> Frame {
        let m = Computation::LocalizationCompact {
            encoding: StateEncoding::F16,
            state: state(src),
            range_m: 2.0,
        };
        m.to_raw().unwrap().to_bytes()
    }

    #[test]
    fn a_compact_state_is_checked_logged_and_delivered_as_one_packed_item() {
        let f = compact(3);
        let l = check_packet(&f, 3).unwrap().unwrap();
        assert_eq!((l.src_agent, l.x_hat_m, l.range_m), (3, 1.5, 2.0));
        // Another agent's state under this agent's name is refused, as on channel 1.
        assert!(check_packet(&f, 4).is_err());
        let d = delivery_frame(&f, &decode_from(&f, 3).unwrap());
        assert_eq!(d, pack_states(StateEncoding::F16, &[state(3)]).unwrap());
        assert_eq!(d.len(), 1 + 3 + 13, "the range stays on the ground");
        // Channel 1 goes unchanged.
        let wide = Computation::LocalizationData {
            src_agent: 3,
            x_hat_m: 1.0,
            y_hat_m: 0.0,
            z_hat_m: 0.0,
            alpha: 0.0,
            beta: 0.0,
            gamma: 0.0,
            range_m: 1.0,
        }
        .to_raw()
        .unwrap()
        .to_bytes();
        assert!(check_packet(&wide, 3).unwrap().is_some());
        assert_eq!(delivery_frame(&wide, &decode_from(&wide, 3).unwrap()), wide);
        // A packed packet (what goes to a vehicle) is not something a vehicle sends.
        assert!(check_packet(&d, 3).is_err());
    }
}
