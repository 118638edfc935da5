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

/// The hook type for [`Router::set_trace`](crate::Router::set_trace). `Send`, so a router can
/// live in a tokio task.
pub type TraceHook<P> = Box<dyn FnMut(&TraceEvent<'_, P>) + Send>;

/// An owned copy of a [`TraceEvent`], as kept by the router's trace buffer.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum TraceRecord<P> {
    Sent {
        at: Duration,
        from: AgentId,
        to: Vec<AgentId>,
        payload: P,
    },
    Duplicated {
        at: Duration,
        edge: Edge,
    },
    Dropped {
        at: Duration,
        edge: Edge,
        reason: DropReason,
        payload: P,
    },
    Delivered {
        at: Duration,
        edge: Edge,
        sent_at: Duration,
        payload: P,
    },
}

impl<P: Clone> TraceEvent<'_, P> {
    /// Copies the event out of the router (allocates for `Sent`'s destination list).
    pub fn to_record(&self) -> TraceRecord<P> {
        match *self {
            TraceEvent::Sent {
                at,
                from,
                to,
                payload,
            } => TraceRecord::Sent {
                at,
                from,
                to: to.to_vec(),
                payload: payload.clone(),
            },
            TraceEvent::Duplicated { at, edge } => TraceRecord::Duplicated { at, edge },
            TraceEvent::Dropped {
                at,
                edge,
                reason,
                payload,
            } => TraceRecord::Dropped {
                at,
                edge,
                reason,
                payload: payload.clone(),
            },
            TraceEvent::Delivered {
                at,
                edge,
                sent_at,
                payload,
            } => TraceRecord::Delivered {
                at,
                edge,
                sent_at,
                payload: payload.clone(),
            },
        }
    }
}

/// Where trace events go: an optional hook and an optional bounded buffer, both fed in event
/// order. Kept apart from the rest of the router so an event can borrow router state while
/// being emitted.
pub(crate) struct Tracer<P> {
    hook: Option<TraceHook<P>>,
    buf: Option<(std::collections::VecDeque<TraceRecord<P>>, usize)>,
    pub(crate) dropped: u64,
}

impl<P> Default for Tracer<P> {
    fn default() -> Self {
        Tracer {
            hook: None,
            buf: None,
            dropped: 0,
        }
    }
}

impl<P> Tracer<P> {
    pub(crate) fn has_hook(&self) -> bool {
        self.hook.is_some()
    }
}

impl<P: Clone> Tracer<P> {
    pub(crate) fn set_hook(&mut self, hook: Option<TraceHook<P>>) {
        self.hook = hook;
    }

    /// `0` turns the buffer off (and discards what it held).
    pub(crate) fn set_buffer(&mut self, capacity: usize) {
        // Grow on demand up to `capacity`: preallocating a huge capacity could abort.
        self.buf = (capacity > 0).then(|| {
            (
                std::collections::VecDeque::with_capacity(capacity.min(1024)),
                capacity,
            )
        });
    }

    #[inline]
    pub(crate) fn active(&self) -> bool {
        self.hook.is_some() || self.buf.is_some()
    }

    pub(crate) fn emit(&mut self, ev: &TraceEvent<'_, P>) {
        if let Some(h) = self.hook.as_mut() {
            h(ev);
        }
        if let Some((buf, cap)) = self.buf.as_mut() {
            // Drop-oldest with a counter, like every other full queue here: a recorder that
            // falls behind loses the start of the gap, and knows how much it lost.
            if buf.len() >= *cap {
                buf.pop_front();
                self.dropped += 1;
            }
            buf.push_back(ev.to_record());
        }
    }

    pub(crate) fn poll(&mut self) -> Option<TraceRecord<P>> {
        self.buf.as_mut().and_then(|(b, _)| b.pop_front())
    }
}
