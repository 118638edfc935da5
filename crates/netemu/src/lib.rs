//! A sans-IO, deterministic router that emulates the agent-to-agent network of a Crazyflie swarm.
//!
//! The Crazyflies of the thesis cannot talk to each other, so the ground station routes each
//! computation packet an agent sends to that agent's out-neighbours in a directed graph, through
//! one FIFO per receiving agent, and logs all traffic (thesis §2.4.2.1, §4.1.5). This crate is
//! that router, made exact and fast, plus optional per-edge link models (after TigerBeetle's VOPR
//! packet simulator) so a run can behave like a real network when the researcher asks.
//!
//! ```
//! use netemu::{AgentId, Graph, Router, RouterConfig};
//! use std::time::Duration;
//!
//! let ids = AgentId::range(1, 4);
//! let mut r: Router<u32> = Router::with_graph(RouterConfig::default(), &Graph::ring(&ids)?)?;
//! r.handle_packet(Duration::ZERO, AgentId(1), 7)?;
//! let d = r.poll_delivery(Duration::ZERO, AgentId(2))?.expect("ideal edges deliver at once");
//! assert_eq!((d.from, d.payload), (AgentId(1), 7));
//! # Ok::<(), netemu::Error>(())
//! ```
//!
//! # The contract
//! - **Sans-IO.** Inputs are `handle_*` calls, outputs are `poll_*` calls, and `now` (a
//!   [`Duration`](core::time::Duration) since an epoch the caller picks) is always an argument.
//!   No clock, no OS randomness, no threads, no async. `now` is monotonic: an earlier value is
//!   taken as the latest seen.
//! - **Deterministic.** All randomness comes from one seed ([`RouterConfig::seed`]) through a
//!   portable xoshiro256** (the workspace's `seedrng`); each edge's stream is derived from the
//!   seed and its two ids only, so adding an edge never changes another edge's draws. The same
//!   seed and the same calls give the same deliveries and trace, bit for bit. Ties are broken by
//!   ids and by a send sequence number, never by memory addresses or hashes.
//! - **Order.** Fan-out visits out-neighbours in ascending id. Delayed packets wait in "the air",
//!   ordered by `(deliver_at, seq)`, and enter their destination's FIFO in that order;
//!   [`Router::poll_delivery`] returns the FIFO's oldest packet. On an ideal or fixed-delay edge
//!   packets arrive in the order sent; with jitter they do too unless the model sets `reorder`.
//! - **Graph changes** take effect for the next packet. A packet already sent is never lost or
//!   duplicated by a change: if its edge is removed while it is queued or in the air, it is still
//!   delivered (it had already left the sender).
//! - **Bounded.** Each FIFO holds [`RouterConfig::fifo_capacity`] packets; when full, the
//!   [`OverflowPolicy`] drops the oldest (default) or the newest, and counts it. The air holds at
//!   most [`RouterConfig::max_in_flight`] packets, agents, edges and partitions have caps too, and
//!   a bandwidth-shaped edge drops what would wait longer than its `max_backlog`.
//! - **Accounted.** Every copy ends as delivered, dropped (queue, model or in-flight cap, each
//!   counted per edge, per agent and in total) or still queued; see [`stats`].
//! - **No panics on input.** Unknown ids, self-loops, duplicate edges, bad matrices (with line
//!   and column), impossible models: all are [`Error`]s, and a failed call changes nothing.
//! - **Fast ideal path.** An edge without a model costs one clone and one ring-buffer push per
//!   out-neighbour: out-lists are precomputed, FIFOs are preallocated `VecDeque`s, agent ids map
//!   to slots through a flat table, and nothing is allocated or hashed per packet.
//!
//! # Tracing
//! [`Router::set_trace`] installs a hook that sees every send (with its destinations), duplicate,
//! drop and delivery, borrowing the payload: free when unset, no allocation when set. For a
//! sans-IO recorder, [`Router::set_trace_buffer`] keeps owned [`TraceRecord`]s drained with
//! [`Router::poll_trace`]; when full it drops the oldest and counts it
//! ([`RouterStats::trace_dropped`]).
//!
//! # Layout
//! [`graph`] is plain data: loaders (edge lists, adjacency matrices, ring, line, star, complete,
//! grid, k-nearest) and exports (adjacency matrix, `L = D_out − A` with out-degrees as in
//! eq. 8.9/8.11, the startup printout of figure 4.1). [`model`] holds the per-edge link models,
//! [`stats`] the counters, [`trace`] the events; the router ties them together.
//!
//! # Deliberately absent
//! - Removing an agent: agents are permanent once added (their slot indices are baked into
//!   out-lists and queued packets); take its edges away instead.
//! - Partitions reaching into the air: a partition drops what is *sent* across it during its
//!   window; packets already in the air when it opens still arrive.
//! - Any notion of radio addresses: an [`AgentId`] is the computation's name for an agent, and
//!   mapping it to a Crazyflie is the caller's business.
#![cfg_attr(
    not(test),
    deny(
        clippy::unwrap_used,
        clippy::expect_used,
        clippy::panic,
        clippy::indexing_slicing
    )
)]

pub mod error;
pub mod graph;
pub mod id;
pub mod model;
mod partition;
mod rng;
mod router;
pub mod stats;
pub mod trace;

pub use error::{Error, ParseReason};
pub use graph::Graph;
pub use id::{AgentId, Edge};
pub use model::{Bandwidth, GilbertElliott, LinkModel, Loss, RateUnit};
pub use partition::{Partition, PartitionId, PartitionSpec};
pub use router::{Delivery, OverflowPolicy, Router, RouterConfig, MAX_FIFO_CAPACITY};
pub use stats::{AgentStats, EdgeStats, Latency, LatencyHistogram, RouterStats};
pub use trace::{DropReason, TraceEvent, TraceHook, TraceRecord};
