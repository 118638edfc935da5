//! What the trace hook sees. Events borrow from the router, so tracing costs nothing when no
//! hook is set and no allocation when one is: a recorder copies what it wants to keep.

use crate::id::{AgentId, Edge};
use core::time::Duration;

/// Why a copy of a packet did not reach its destination.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum DropReason {
    /// The destination FIFO was full: under drop-oldest this is the evicted oldest packet,
    /// under drop-newest the arriving one.
    QueueFull,
    /// The link model's loss (Bernoulli or Gilbert–Elliott).
    Loss,
    /// A scheduled partition separated source and destination when it was sent.
    Partition,
    /// The bandwidth cap would have held it longer than the model's `max_backlog`.
    Backlog,
    /// The router's cap on delayed packets in the air was reached.
    InFlightLimit,
}

/// One thing the router did with a packet. Times are the router's `now` (or, for a delayed
/// packet reaching a full FIFO, the time it arrived), since the caller's epoch.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum TraceEvent<'a, P> {
    /// An agent handed in a packet; `to` is its out-neighbours at that moment, ascending.
    Sent {
        at: Duration,
        from: AgentId,
        to: &'a [AgentId],
        payload: &'a P,
    },
    /// The link model made an extra copy on this edge.
    Duplicated { at: Duration, edge: Edge },
    /// A copy was dropped on this edge.
    Dropped {
        at: Duration,
        edge: Edge,
        reason: DropReason,
        payload: &'a P,
    },
    /// A poll returned a copy to its destination.
    Delivered {
        at: Duration,
        edge: Edge,
        sent_at: Duration,
        payload: &'a P,
    },
}

/// The hook type for [`Router::set_trace`](crate::Router::set_trace).
pub type TraceHook<P> = Box<dyn FnMut(&TraceEvent<'_, P>)>;
