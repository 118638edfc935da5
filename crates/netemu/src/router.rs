//! The router: agents, edges with optional link models, per-agent FIFOs and the air.

use crate::error::Error;
use crate::graph::Graph;
use crate::id::{AgentId, Edge};
use crate::model::{nanos, Departure, Fate, LinkModel, LinkState};
use crate::partition::{Partition, PartitionId};
use crate::rng::for_edge;
use crate::stats::{AgentStats, EdgeStats, RouterStats};
use crate::trace::{DropReason, TraceEvent, TraceHook, TraceRecord, Tracer};
use core::cmp::Ordering;
use core::fmt;
use core::time::Duration;
use std::collections::{BTreeMap, BTreeSet, BinaryHeap, VecDeque};

/// What a full FIFO does with one more packet.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum OverflowPolicy {
    /// Evict the oldest queued packet and count it (the default: for a consensus algorithm the
    /// newest state is worth more than a stale one).
    #[default]
    DropOldest,
    /// Reject the arriving packet and count it.
    DropNewest,
}

/// Router limits and behaviour. Every queue is bounded by one of these.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RouterConfig {
    /// Master seed; each edge's stream is derived from it and the edge's two ids.
    pub seed: u64,
    /// Packets each agent's FIFO holds, `1..=`[`MAX_FIFO_CAPACITY`]; see also
    /// [`Router::set_fifo_capacity`].
    pub fifo_capacity: usize,
    pub overflow: OverflowPolicy,
    /// Delayed packets in the air, all edges together; one more is dropped and counted.
    pub max_in_flight: usize,
    pub max_agents: usize,
    pub max_edges: usize,
    pub max_partitions: usize,
}

impl Default for RouterConfig {
    fn default() -> Self {
        RouterConfig {
            seed: 0,
            fifo_capacity: 64,
            overflow: OverflowPolicy::DropOldest,
            max_in_flight: 65_536,
            max_agents: 1024,
            max_edges: 65_536,
            max_partitions: 64,
        }
    }
}

/// A packet handed to its destination by a poll.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Delivery<P> {
    pub from: AgentId,
    pub to: AgentId,
    pub payload: P,
    /// When `from` handed it in.
    pub sent_at: Duration,
    /// The `now` of the poll that returned it.
    pub delivered_at: Duration,
}

#[derive(Debug, Clone)]
struct Queued<P> {
    payload: P,
    sent_ns: u64,
    src: AgentId,
    /// Edge slot and its generation when sent: a removed (and maybe reused) slot has a newer
    /// generation, so late packets of a removed edge never touch another edge's counters.
    edge: u32,
    gen: u32,
}

#[derive(Debug)]
struct InAir<P> {
    at_ns: u64,
    seq: u64,
    dst: u32,
    q: Queued<P>,
}

// BinaryHeap is a max-heap; reverse so the earliest (at, seq) is on top. seq is unique, so the
// order is total and does not depend on P.
impl<P> Ord for InAir<P> {
    fn cmp(&self, other: &Self) -> Ordering {
        (other.at_ns, other.seq).cmp(&(self.at_ns, self.seq))
    }
}
impl<P> PartialOrd for InAir<P> {
    fn partial_cmp(&self, other: &Self) -> Option<Ordering> {
        Some(self.cmp(other))
    }
}
impl<P> PartialEq for InAir<P> {
    fn eq(&self, other: &Self) -> bool {
        self.seq == other.seq
    }
}
impl<P> Eq for InAir<P> {}

#[derive(Debug)]
struct EdgeSlot {
    edge: Edge,
    gen: u32,
    stats: EdgeStats,
    link: Option<Box<LinkState>>,
}

/// One out-neighbour, precomputed so fan-out touches no map.
#[derive(Debug, Clone, Copy)]
struct OutLink {
    dst_id: AgentId,
    dst: u32,
    edge: u32,
    ideal: bool,
}

#[derive(Debug)]
struct AgentSlot<P> {
    id: AgentId,
    fifo: VecDeque<Queued<P>>,
    fifo_capacity: usize,
    out: Vec<OutLink>,
    out_ids: Vec<AgentId>,
    stats: AgentStats,
}

#[derive(Debug)]
struct PartitionState {
    agents: BTreeSet<AgentId>,
    start_ns: u64,
    end_ns: u64,
}

const NO_SLOT: u32 = u32::MAX;

/// Largest FIFO the router will allocate for one agent (FIFOs are allocated up front, so an
/// absurd capacity in a config file must be refused rather than attempted).
pub const MAX_FIFO_CAPACITY: usize = 1 << 20;

/// The sans-IO router. See the crate docs for the rules it keeps.
pub struct Router<P> {
    cfg: RouterConfig,
    now_ns: u64,
    seq: u64,
    /// Stable id → dense slot. Slots are never freed (agents are permanent), so a slot index
    /// held in an out-list or a queued packet stays valid.
    agent_index: BTreeMap<AgentId, u32>,
    /// Direct id → slot table so the hot path does no tree walk or hashing.
    slot_of_id: Vec<u32>,
    agents: Vec<AgentSlot<P>>,
    /// Slots in ascending id order, for `poll_any`.
    order: Vec<u32>,
    poll_cursor: usize,
    edge_index: BTreeMap<Edge, u32>,
    edges: Vec<EdgeSlot>,
    free_edges: Vec<u32>,
    air: BinaryHeap<InAir<P>>,
    partitions: BTreeMap<PartitionId, PartitionState>,
    next_partition: u64,
    packet_len: fn(&P) -> usize,
    tracer: Tracer<P>,
    totals: RouterStats,
}

impl<P> fmt::Debug for Router<P> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Router")
            .field("cfg", &self.cfg)
            .field("now_ns", &self.now_ns)
            .field("agents", &self.agents.len())
            .field("edges", &self.edge_index.len())
            .field("in_flight", &self.air.len())
            .field("partitions", &self.partitions.len())
            .field("trace_hook", &self.tracer.has_hook())
            .finish_non_exhaustive()
    }
}

fn dur(ns: u64) -> Duration {
    Duration::from_nanos(ns)
}

impl<P: Clone> Router<P> {
    pub fn new(cfg: RouterConfig) -> Result<Self, Error> {
        if cfg.fifo_capacity == 0 || cfg.fifo_capacity > MAX_FIFO_CAPACITY {
            return Err(Error::InvalidConfig(
                "fifo_capacity must be in 1..=MAX_FIFO_CAPACITY",
            ));
        }
        Ok(Router {
            cfg,
            now_ns: 0,
            seq: 0,
            agent_index: BTreeMap::new(),
            slot_of_id: Vec::new(),
            agents: Vec::new(),
            order: Vec::new(),
            poll_cursor: 0,
            edge_index: BTreeMap::new(),
            edges: Vec::new(),
            free_edges: Vec::new(),
            air: BinaryHeap::new(),
            partitions: BTreeMap::new(),
            next_partition: 0,
            packet_len: |_| core::mem::size_of::<P>(),
            tracer: Tracer::default(),
            totals: RouterStats::default(),
        })
    }

    /// A router loaded with a graph, every edge ideal.
    pub fn with_graph(cfg: RouterConfig, graph: &Graph) -> Result<Self, Error> {
        let mut r = Router::new(cfg)?;
        r.set_graph(graph)?;
        Ok(r)
    }

    pub fn config(&self) -> &RouterConfig {
        &self.cfg
    }

    /// How a byte-rate cap measures a packet. The default is `size_of::<P>()`; radiod passes
    /// its payload's length.
    pub fn set_packet_len(&mut self, f: fn(&P) -> usize) {
        self.packet_len = f;
    }

    /// Installs (or, with `None`, removes) the hook that sees every send, duplicate, drop and
    /// delivery, in the order they happen.
    pub fn set_trace(&mut self, hook: Option<TraceHook<P>>) {
        self.tracer.set_hook(hook);
    }

    /// Keeps the last `capacity` trace events (owned copies) for [`Router::poll_trace`], as an
    /// alternative or complement to the hook; `0` turns it off. When full, the oldest event is
    /// dropped and counted in [`RouterStats::trace_dropped`]. Costs a payload clone per event
    /// (and an allocation per send), so it is off by default.
    pub fn set_trace_buffer(&mut self, capacity: usize) {
        self.tracer.set_buffer(capacity);
    }

    /// The oldest buffered trace event, if any.
    pub fn poll_trace(&mut self) -> Option<TraceRecord<P>> {
        self.tracer.poll()
    }

    // ----- agents and edges -----

    pub fn add_agent(&mut self, id: AgentId) -> Result<(), Error> {
        if self.agent_index.contains_key(&id) {
            return Err(Error::DuplicateAgent(id));
        }
        if self.agents.len() >= self.cfg.max_agents {
            return Err(Error::TooManyAgents {
                max: self.cfg.max_agents,
            });
        }
        let slot = self.agents.len() as u32;
        let i = usize::from(id.0);
        if self.slot_of_id.len() <= i {
            self.slot_of_id.resize(i + 1, NO_SLOT);
        }
        if let Some(s) = self.slot_of_id.get_mut(i) {
            *s = slot;
        }
        self.agent_index.insert(id, slot);
        self.agents.push(AgentSlot {
            id,
            fifo: VecDeque::with_capacity(self.cfg.fifo_capacity),
            fifo_capacity: self.cfg.fifo_capacity,
            out: Vec::new(),
            out_ids: Vec::new(),
            stats: AgentStats::default(),
        });
        self.order = self.agent_index.values().copied().collect();
        self.poll_cursor = 0;
        Ok(())
    }

    /// Changes one agent's FIFO capacity (at least 1). Shrinking below what is queued evicts
    /// the excess as the overflow policy would (oldest first, or newest first), counted as queue
    /// drops.
    pub fn set_fifo_capacity(&mut self, agent: AgentId, capacity: usize) -> Result<(), Error> {
        if capacity == 0 || capacity > MAX_FIFO_CAPACITY {
            return Err(Error::InvalidConfig(
                "fifo capacity must be in 1..=MAX_FIFO_CAPACITY",
            ));
        }
        let slot = self.slot(agent)?;
        let at_ns = self.now_ns;
        while let Some(a) = self.agents.get_mut(slot as usize) {
            a.fifo_capacity = capacity;
            if a.fifo.len() <= capacity {
                a.fifo.reserve(capacity - a.fifo.len());
                break;
            }
            let evicted = match self.cfg.overflow {
                OverflowPolicy::DropOldest => a.fifo.pop_front(),
                OverflowPolicy::DropNewest => a.fifo.pop_back(),
            };
            match evicted {
                Some(q) => self.count_drop(slot, &q, DropReason::QueueFull, at_ns),
                None => break,
            }
        }
        Ok(())
    }

    pub fn agents(&self) -> impl ExactSizeIterator<Item = AgentId> + '_ {
        self.agent_index.keys().copied()
    }

    pub fn has_agent(&self, id: AgentId) -> bool {
        self.agent_index.contains_key(&id)
    }

    #[inline]
    fn slot(&self, id: AgentId) -> Result<u32, Error> {
        match self.slot_of_id.get(usize::from(id.0)) {
            Some(&s) if s != NO_SLOT => Ok(s),
            _ => Err(Error::UnknownAgent(id)),
        }
    }

    fn check_new_edge(&self, e: Edge) -> Result<(u32, u32), Error> {
        if e.src == e.dst {
            return Err(Error::SelfLoop(e.src));
        }
        let s = self.slot(e.src)?;
        let d = self.slot(e.dst)?;
        if self.edge_index.contains_key(&e) {
            return Err(Error::DuplicateEdge(e));
        }
        if self.edge_index.len() >= self.cfg.max_edges {
            return Err(Error::TooManyEdges {
                max: self.cfg.max_edges,
            });
        }
        Ok((s, d))
    }

    fn compile(&self, e: Edge, model: Option<LinkModel>) -> Result<Option<Box<LinkState>>, Error> {
        model
            .map(|m| LinkState::new(m, for_edge(self.cfg.seed, e.src.0, e.dst.0)).map(Box::new))
            .transpose()
    }

    /// Adds an ideal edge. Takes effect for the next packet `src` sends.
    pub fn add_edge(&mut self, e: Edge) -> Result<(), Error> {
        self.add_edge_with(e, None)
    }

    /// Adds an edge with a link model (`None`: ideal).
    pub fn add_edge_with(&mut self, e: Edge, model: Option<LinkModel>) -> Result<(), Error> {
        let (s, d) = self.check_new_edge(e)?;
        let link = self.compile(e, model)?;
        let ideal = link.is_none();
        let slot = match self.free_edges.pop() {
            Some(i) => {
                if let Some(es) = self.edges.get_mut(i as usize) {
                    es.edge = e;
                    es.stats = EdgeStats::default();
                    es.link = link;
                }
                i
            }
            None => {
                self.edges.push(EdgeSlot {
                    edge: e,
                    gen: 0,
                    stats: EdgeStats::default(),
                    link,
                });
                (self.edges.len() - 1) as u32
            }
        };
        self.edge_index.insert(e, slot);
        if let Some(a) = self.agents.get_mut(s as usize) {
            let pos = a.out.partition_point(|l| l.dst_id < e.dst);
            a.out.insert(
                pos,
                OutLink {
                    dst_id: e.dst,
                    dst: d,
                    edge: slot,
                    ideal,
                },
            );
            a.out_ids.insert(pos, e.dst);
        }
        Ok(())
    }

    /// Sets or clears (`None`: ideal) the link model of an existing edge, keeping its counters
    /// and its PRNG stream. Packets sent afterwards get the new model; ones already in the air
    /// keep their arrival time, so a shorter new delay can let newer packets overtake them.
    pub fn set_link(&mut self, e: Edge, model: Option<LinkModel>) -> Result<(), Error> {
        let slot = *self.edge_index.get(&e).ok_or(Error::UnknownEdge(e))?;
        let es = self
            .edges
            .get_mut(slot as usize)
            .ok_or(Error::UnknownEdge(e))?;
        match (model, es.link.as_mut()) {
            (None, _) => es.link = None,
            (Some(m), Some(ls)) => ls.replace(m)?,
            (Some(m), None) => {
                let ls = LinkState::new(m, for_edge(self.cfg.seed, e.src.0, e.dst.0))?;
                es.link = Some(Box::new(ls));
            }
        }
        let ideal = es.link.is_none();
        if let Some(l) = self
            .slot(e.src)
            .ok()
            .and_then(|s| self.agents.get_mut(s as usize))
            .and_then(|a| a.out.iter_mut().find(|l| l.dst_id == e.dst))
        {
            l.ideal = ideal;
        }
        Ok(())
    }

    /// Adds the edge, or replaces its model if it exists.
    pub fn upsert_edge(&mut self, e: Edge, model: Option<LinkModel>) -> Result<(), Error> {
        if self.edge_index.contains_key(&e) {
            self.set_link(e, model)
        } else {
            self.add_edge_with(e, model)
        }
    }

    /// Removes an edge. Packets already sent over it stay queued or in the air and are still
    /// delivered: they had left the sender.
    pub fn remove_edge(&mut self, e: Edge) -> Result<(), Error> {
        let slot = self.edge_index.remove(&e).ok_or(Error::UnknownEdge(e))?;
        if let Some(es) = self.edges.get_mut(slot as usize) {
            es.gen = es.gen.wrapping_add(1);
            es.link = None;
        }
        self.free_edges.push(slot);
        if let Some(a) = self
            .slot(e.src)
            .ok()
            .and_then(|s| self.agents.get_mut(s as usize))
        {
            if let Some(pos) = a.out.iter().position(|l| l.dst_id == e.dst) {
                a.out.remove(pos);
                a.out_ids.remove(pos);
            }
        }
        Ok(())
    }

    pub fn has_edge(&self, e: Edge) -> bool {
        self.edge_index.contains_key(&e)
    }

    /// Makes the router's edges exactly `graph`'s, adding any of its agents that are missing.
    /// Edges in both keep their model, counters and stream; new edges are ideal; the rest are
    /// removed (with [`Router::remove_edge`]'s rule for their packets). Checked before anything
    /// changes: on error the router is as it was.
    pub fn set_graph(&mut self, graph: &Graph) -> Result<(), Error> {
        let new_agents = graph.agents().filter(|a| !self.has_agent(*a)).count();
        if self.agents.len() + new_agents > self.cfg.max_agents {
            return Err(Error::TooManyAgents {
                max: self.cfg.max_agents,
            });
        }
        if graph.edge_count() > self.cfg.max_edges {
            return Err(Error::TooManyEdges {
                max: self.cfg.max_edges,
            });
        }
        for a in graph.agents() {
            if !self.has_agent(a) {
                self.add_agent(a)?;
            }
        }
        let stale: Vec<Edge> = self
            .edge_index
            .keys()
            .filter(|e| !graph.contains_edge(**e))
            .copied()
            .collect();
        for e in stale {
            self.remove_edge(e)?;
        }
        for e in graph.edges() {
            if !self.has_edge(e) {
                self.add_edge(e)?;
            }
        }
        Ok(())
    }

    /// The current topology (agents and edges, models left out) for the exports.
    pub fn graph(&self) -> Graph {
        let mut g = Graph::with_agents(self.agents());
        for e in self.edge_index.keys() {
            // Every edge's ends are agents, so this cannot fail.
            let _ = g.add_edge(*e);
        }
        g
    }

    pub fn link_model(&self, e: Edge) -> Option<&LinkModel> {
        let slot = *self.edge_index.get(&e)?;
        self.edges
            .get(slot as usize)
            .and_then(|es| es.link.as_ref())
            .map(|l| &l.model)
    }

    // ----- partitions -----

    /// Cuts `agents` off from everyone else during `[start, end)`: a packet sent in that
    /// window between the set and the rest is dropped by the model. Packets already in the air
    /// when the window opens still arrive.
    pub fn schedule_partition(&mut self, p: Partition) -> Result<PartitionId, Error> {
        if self.partitions.len() >= self.cfg.max_partitions {
            return Err(Error::TooManyPartitions {
                max: self.cfg.max_partitions,
            });
        }
        if let Some(a) = p.agents.iter().find(|a| !self.has_agent(**a)) {
            return Err(Error::UnknownAgent(*a));
        }
        if p.end <= p.start {
            return Err(Error::InvalidConfig("a partition must end after it starts"));
        }
        let id = PartitionId(self.next_partition);
        self.next_partition += 1;
        self.partitions.insert(
            id,
            PartitionState {
                agents: p.agents,
                start_ns: nanos(p.start),
                end_ns: nanos(p.end),
            },
        );
        Ok(id)
    }

    /// Cancels a partition. One whose window has closed may already have been forgotten, in
    /// which case this says [`Error::UnknownPartition`].
    pub fn cancel_partition(&mut self, id: PartitionId) -> Result<(), Error> {
        self.partitions
            .remove(&id)
            .map(|_| ())
            .ok_or(Error::UnknownPartition(id.0))
    }

    /// Whether any partition is open at `now`; also forgets the ones that have closed, so the
    /// partition table stays small.
    fn partition_open(&mut self, now_ns: u64) -> bool {
        if self.partitions.is_empty() {
            return false;
        }
        self.partitions.retain(|_, p| p.end_ns > now_ns);
        self.partitions.values().any(|p| p.start_ns <= now_ns)
    }

    fn is_cut(&self, now_ns: u64, a: AgentId, b: AgentId) -> bool {
        self.partitions.values().any(|p| {
            p.start_ns <= now_ns
                && now_ns < p.end_ns
                && p.agents.contains(&a) != p.agents.contains(&b)
        })
    }

    // ----- the data path -----

    /// `now` never goes backwards: an earlier value is taken as the latest one seen.
    #[inline]
    fn clock(&mut self, now: Duration) -> u64 {
        let n = nanos(now);
        if n > self.now_ns {
            self.now_ns = n;
        }
        self.now_ns
    }

    /// `from` sent `packet`: a copy goes to each out-neighbour, ascending by id. An agent with
    /// no out-neighbours is fine (the packet is counted and traced, then dropped silently, as
    /// in the thesis's router).
    pub fn handle_packet(&mut self, now: Duration, from: AgentId, packet: P) -> Result<(), Error> {
        let src = self.slot(from)? as usize;
        let now_ns = self.clock(now);
        self.advance(now_ns);
        let cut_possible = self.partition_open(now_ns);
        self.totals.packets += 1;
        let Some(agent) = self.agents.get_mut(src) else {
            return Err(Error::UnknownAgent(from));
        };
        agent.stats.sent += 1;
        if self.tracer.active() {
            self.tracer.emit(&TraceEvent::Sent {
                at: dur(now_ns),
                from,
                to: &agent.out_ids,
                payload: &packet,
            });
        }
        // Borrow the out-list out of the agent for the loop (a move, not a copy): the loop
        // mutates other agents and edges but never the sender's list (no self-loops).
        let out = core::mem::take(&mut agent.out);
        let n = out.len();
        let mut packet = Some(packet);
        for (i, link) in out.iter().enumerate() {
            // The last neighbour takes the original: one clone fewer per packet.
            let payload = if i + 1 == n {
                packet.take()
            } else {
                packet.clone()
            };
            let Some(payload) = payload else { break };
            let Some(es) = self.edges.get_mut(link.edge as usize) else {
                continue;
            };
            es.stats.sent += 1;
            self.totals.sent += 1;
            let gen = es.gen;
            let fast = link.ideal && !cut_possible;
            if fast {
                // Counted into the edge's custody here; the modelled path counts in `place`.
                es.stats.enter();
            }
            if let Some(d) = self.agents.get_mut(link.dst as usize) {
                d.stats.addressed += 1;
            }
            let q = Queued {
                payload,
                sent_ns: now_ns,
                src: from,
                edge: link.edge,
                gen,
            };
            if fast {
                self.push_fifo(link.dst, q, now_ns);
            } else {
                self.send_modelled(now_ns, *link, q);
            }
        }
        if let Some(agent) = self.agents.get_mut(src) {
            agent.out = out;
        }
        Ok(())
    }

    fn send_modelled(&mut self, now_ns: u64, link: OutLink, q: Queued<P>) {
        if self.is_cut(now_ns, q.src, link.dst_id) {
            self.count_drop(link.dst, &q, DropReason::Partition, now_ns);
            return;
        }
        let len = (self.packet_len)(&q.payload);
        let fate = match self
            .edges
            .get_mut(link.edge as usize)
            .and_then(|es| es.link.as_mut())
        {
            Some(ls) => ls.decide(now_ns, len),
            None => Fate::Deliver(Departure::At(now_ns), None),
        };
        match fate {
            Fate::Lost => self.count_drop(link.dst, &q, DropReason::Loss, now_ns),
            Fate::Deliver(first, second) => {
                let copy = second.map(|at| (at, q.clone()));
                self.place(now_ns, link.dst, q, first);
                if let Some((at, c)) = copy {
                    self.count_duplicate(link.dst, &c, now_ns);
                    self.place(now_ns, link.dst, c, at);
                }
            }
        }
    }

    fn place(&mut self, now_ns: u64, dst: u32, q: Queued<P>, at: Departure) {
        match at {
            Departure::Backlogged => self.count_drop(dst, &q, DropReason::Backlog, now_ns),
            Departure::At(at_ns) if at_ns <= now_ns => {
                if let Some(es) = self.edge_of(&q) {
                    es.stats.enter();
                }
                self.push_fifo(dst, q, now_ns)
            }
            Departure::At(at_ns) => {
                if self.air.len() >= self.cfg.max_in_flight {
                    self.count_drop(dst, &q, DropReason::InFlightLimit, now_ns);
                    return;
                }
                if let Some(es) = self.edge_of(&q) {
                    es.stats.enter();
                }
                if let Some(a) = self.agents.get_mut(dst as usize) {
                    a.stats.in_flight += 1;
                }
                let seq = self.seq;
                self.seq += 1;
                self.air.push(InAir { at_ns, seq, dst, q });
            }
        }
    }

    /// Moves every packet whose time has come from the air into its FIFO, in `(at, seq)`
    /// order, so FIFOs hold packets in arrival order.
    #[inline]
    fn advance(&mut self, now_ns: u64) {
        while self.air.peek().is_some_and(|p| p.at_ns <= now_ns) {
            let Some(p) = self.air.pop() else { break };
            if let Some(a) = self.agents.get_mut(p.dst as usize) {
                a.stats.in_flight = a.stats.in_flight.saturating_sub(1);
            }
            self.push_fifo(p.dst, p.q, p.at_ns);
        }
    }

    #[inline]
    fn push_fifo(&mut self, dst: u32, q: Queued<P>, at_ns: u64) {
        if let Some(a) = self.agents.get_mut(dst as usize) {
            if a.fifo.len() < a.fifo_capacity {
                a.fifo.push_back(q);
                a.stats.queue_depth_max = a.stats.queue_depth_max.max(a.fifo.len());
                return;
            }
        }
        self.push_full_fifo(dst, q, at_ns);
    }

    /// The overflow half of `push_fifo`, kept out of line so the common case inlines small.
    #[cold]
    #[inline(never)]
    fn push_full_fifo(&mut self, dst: u32, q: Queued<P>, at_ns: u64) {
        let Some(a) = self.agents.get_mut(dst as usize) else {
            return;
        };
        match self.cfg.overflow {
            OverflowPolicy::DropOldest => {
                let old = a.fifo.pop_front();
                a.fifo.push_back(q);
                if let Some(old) = old {
                    self.count_drop(dst, &old, DropReason::QueueFull, at_ns);
                }
            }
            OverflowPolicy::DropNewest => self.count_drop(dst, &q, DropReason::QueueFull, at_ns),
        }
    }

    fn count_drop(&mut self, dst: u32, q: &Queued<P>, reason: DropReason, at_ns: u64) {
        // Each reason lands in the same one of three counters at every level.
        macro_rules! bump {
            ($s:expr) => {
                match reason {
                    DropReason::QueueFull => $s.dropped_queue += 1,
                    DropReason::InFlightLimit => $s.dropped_in_flight += 1,
                    DropReason::Loss | DropReason::Partition | DropReason::Backlog => {
                        $s.dropped_model += 1
                    }
                }
            };
        }
        let Some(agent) = self.agents.get_mut(dst as usize) else {
            return;
        };
        bump!(agent.stats);
        let to = agent.id;
        bump!(self.totals);
        if let Some(es) = self.edge_of(q) {
            bump!(es.stats);
            if reason == DropReason::QueueFull {
                // Only a FIFO overflow drops a copy the edge already had in custody.
                es.stats.queued = es.stats.queued.saturating_sub(1);
            }
        }
        if self.tracer.active() {
            self.tracer.emit(&TraceEvent::Dropped {
                at: dur(at_ns),
                edge: Edge {
                    src: q.src,
                    dst: to,
                },
                reason,
                payload: &q.payload,
            });
        }
    }

    fn count_duplicate(&mut self, dst: u32, q: &Queued<P>, now_ns: u64) {
        let Some(agent) = self.agents.get_mut(dst as usize) else {
            return;
        };
        agent.stats.duplicated += 1;
        let to = agent.id;
        self.totals.duplicated += 1;
        if let Some(es) = self.edge_of(q) {
            es.stats.duplicated += 1;
        }
        if self.tracer.active() {
            self.tracer.emit(&TraceEvent::Duplicated {
                at: dur(now_ns),
                edge: Edge {
                    src: q.src,
                    dst: to,
                },
            });
        }
    }

    /// The live edge a queued packet was sent on, if it still exists.
    #[inline]
    fn edge_of(&mut self, q: &Queued<P>) -> Option<&mut EdgeSlot> {
        self.edges
            .get_mut(q.edge as usize)
            .filter(|es| es.gen == q.gen)
    }

    /// The oldest packet waiting for `agent` whose delivery time has come.
    #[inline]
    pub fn poll_delivery(
        &mut self,
        now: Duration,
        agent: AgentId,
    ) -> Result<Option<Delivery<P>>, Error> {
        let slot = self.slot(agent)?;
        let now_ns = self.clock(now);
        self.advance(now_ns);
        Ok(self.pop(slot, now_ns))
    }

    /// The next ready packet for any agent: agents are served round-robin in ascending id
    /// order, one packet per turn, starting after the agent served last. Deterministic.
    pub fn poll_any(&mut self, now: Duration) -> Option<Delivery<P>> {
        let now_ns = self.clock(now);
        self.advance(now_ns);
        let n = self.order.len();
        for k in 0..n {
            let idx = (self.poll_cursor + k) % n;
            let Some(&slot) = self.order.get(idx) else {
                break;
            };
            if self
                .agents
                .get(slot as usize)
                .is_some_and(|a| !a.fifo.is_empty())
            {
                self.poll_cursor = (idx + 1) % n;
                return self.pop(slot, now_ns);
            }
        }
        None
    }

    #[inline]
    fn pop(&mut self, slot: u32, now_ns: u64) -> Option<Delivery<P>> {
        let a = self.agents.get_mut(slot as usize)?;
        let q = a.fifo.pop_front()?;
        let latency = now_ns.saturating_sub(q.sent_ns);
        a.stats.delivered += 1;
        a.stats.latency.record(latency);
        let to = a.id;
        self.totals.delivered += 1;
        if let Some(es) = self.edge_of(&q) {
            es.stats.delivered += 1;
            es.stats.queued = es.stats.queued.saturating_sub(1);
            es.stats.latency.record(latency);
        }
        if self.tracer.active() {
            self.tracer.emit(&TraceEvent::Delivered {
                at: dur(now_ns),
                edge: Edge {
                    src: q.src,
                    dst: to,
                },
                sent_at: dur(q.sent_ns),
                payload: &q.payload,
            });
        }
        Some(Delivery {
            from: q.src,
            to,
            payload: q.payload,
            sent_at: dur(q.sent_ns),
            delivered_at: dur(now_ns),
        })
    }

    /// When the next delayed packet reaches its FIFO; `None` if nothing is in the air.
    /// Packets already in a FIFO are ready now (see [`Router::queued`]).
    pub fn poll_timeout(&self) -> Option<Duration> {
        self.air.peek().map(|p| dur(p.at_ns))
    }

    // ----- inspection -----

    /// Packets ready in `agent`'s FIFO (not counting ones still in the air).
    pub fn queued(&self, agent: AgentId) -> Result<usize, Error> {
        let s = self.slot(agent)?;
        Ok(self.agents.get(s as usize).map_or(0, |a| a.fifo.len()))
    }

    /// Delayed packets in the air, all edges.
    pub fn in_flight(&self) -> usize {
        self.air.len()
    }

    pub fn edge_stats(&self, e: Edge) -> Option<&EdgeStats> {
        let slot = *self.edge_index.get(&e)?;
        self.edges.get(slot as usize).map(|es| &es.stats)
    }

    /// Every live edge's counters, ascending by edge.
    pub fn all_edge_stats(&self) -> impl Iterator<Item = (Edge, &EdgeStats)> + '_ {
        self.edge_index
            .iter()
            .filter_map(|(e, s)| self.edges.get(*s as usize).map(|es| (*e, &es.stats)))
    }

    pub fn agent_stats(&self, agent: AgentId) -> Option<AgentStats> {
        let s = self.slot(agent).ok()?;
        let a = self.agents.get(s as usize)?;
        let mut st = a.stats.clone();
        st.queue_depth = a.fifo.len();
        Some(st)
    }

    pub fn stats(&self) -> RouterStats {
        let mut t = self.totals.clone();
        t.trace_dropped = self.tracer.dropped;
        t.in_flight = self.air.len();
        t.queued = self.agents.iter().map(|a| a.fifo.len()).sum();
        t
    }
}

#[cfg(test)]
#[path = "router_tests.rs"]
mod tests;
