//! The network's counters: per edge, per agent, and radiod's added latency.
//!
//! These are radiod's own books, not netemu's: they cover what happens after the router too
//! (the hand-over to a scheduler, a receiver that is gone), and they can be reset, which the
//! router's lifetime counters cannot.

use std::collections::BTreeMap;
use std::time::Duration;

/// Sub-buckets per power of two in [`AddedLatency`]: each bucket spans 1/8 of an octave, so a
/// quantile is known to within about 9 %.
const SUB_BUCKETS: u64 = 8;
/// Octaves covered: 1 ns up to 2^40 ns (about 18 minutes); longer lands in the last bucket.
const OCTAVES: u64 = 40;
const BUCKETS: usize = (SUB_BUCKETS * OCTAVES) as usize + 1;

/// A log-linear histogram of durations with nanosecond resolution, a fixed size, and exact
/// count, mean and max. Meant for the submit → `send_only` latency, which is microseconds in
/// real time and exactly the link model's delay in virtual time.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct AddedLatency {
    counts: Vec<u64>,
    count: u64,
    sum_ns: u128,
    max_ns: u64,
}

impl Default for AddedLatency {
    fn default() -> Self {
        AddedLatency {
            counts: vec![0; BUCKETS],
            count: 0,
            sum_ns: 0,
            max_ns: 0,
        }
    }
}

impl AddedLatency {
    fn bucket(ns: u64) -> usize {
        if ns < SUB_BUCKETS {
            return ns as usize;
        }
        // ns >= 8: octave o = floor(log2 ns) >= 3; the 3 bits below the top one pick the
        // sub-bucket.
        let o = 63 - u64::from(ns.leading_zeros());
        let sub = (ns >> (o - 3)) & (SUB_BUCKETS - 1);
        let i = (o - 2) * SUB_BUCKETS + sub;
        usize::try_from(i).unwrap_or(usize::MAX).min(BUCKETS - 1)
    }

    /// The largest value that falls in bucket `i`.
    fn bucket_upper_ns(i: usize) -> u64 {
        let i = i as u64;
        if i < SUB_BUCKETS {
            return i;
        }
        let o = i / SUB_BUCKETS + 2;
        let sub = i % SUB_BUCKETS;
        let low = (SUB_BUCKETS + sub) << (o - 3);
        low + (1u64 << (o - 3)) - 1
    }

    pub fn record(&mut self, d: Duration) {
        let ns = u64::try_from(d.as_nanos()).unwrap_or(u64::MAX);
        if let Some(c) = self.counts.get_mut(Self::bucket(ns)) {
            *c += 1;
        }
        self.count += 1;
        self.sum_ns += u128::from(ns);
        self.max_ns = self.max_ns.max(ns);
    }

    pub fn count(&self) -> u64 {
        self.count
    }

    pub fn mean(&self) -> Option<Duration> {
        let n = u128::from(self.count);
        (n > 0).then(|| Duration::from_nanos(u64::try_from(self.sum_ns / n).unwrap_or(u64::MAX)))
    }

    pub fn max(&self) -> Option<Duration> {
        (self.count > 0).then_some(Duration::from_nanos(self.max_ns))
    }

    /// An upper bound on quantile `q` (0–1): the top of its bucket, never above the max.
    pub fn quantile(&self, q: f64) -> Option<Duration> {
        if self.count == 0 {
            return None;
        }
        let q = if q.is_finite() {
            q.clamp(0.0, 1.0)
        } else {
            1.0
        };
        let rank = ((q * self.count as f64).ceil() as u64).clamp(1, self.count);
        let mut seen = 0;
        for (i, c) in self.counts.iter().enumerate() {
            seen += c;
            if seen >= rank {
                return Some(Duration::from_nanos(
                    Self::bucket_upper_ns(i).min(self.max_ns),
                ));
            }
        }
        self.max()
    }

    pub fn p50(&self) -> Option<Duration> {
        self.quantile(0.5)
    }

    pub fn p99(&self) -> Option<Duration> {
        self.quantile(0.99)
    }
}

/// Counters of one directed edge since the last reset. What the router did (offered, drops
/// by the model, duplicates) comes from its trace; `delivered` and `dropped_unreachable` are
/// counted where radiod hands the packet to the receiver's scheduler.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct EdgeReport {
    pub src: u8,
    pub dst: u8,
    /// Copies the sender's packets put on this edge (one per packet, before the model).
    pub offered: u64,
    /// Copies handed to the receiver's scheduler, duplicates included.
    pub delivered: u64,
    /// Extra copies made by the model's duplication.
    pub duplicated: u64,
    /// Dropped by the model's loss, independent or burst (netemu counts them together).
    pub dropped_loss: u64,
    /// Dropped by a partition.
    pub dropped_partition: u64,
    /// Dropped by the bandwidth cap's backlog limit.
    pub dropped_bandwidth: u64,
    /// Dropped because the receiver's router FIFO was full.
    pub dropped_queue: u64,
    /// Dropped because the router's in-flight cap was reached.
    pub dropped_in_flight: u64,
    /// Dropped because the receiver had no scheduler slot when the packet was due (removed,
    /// or its scheduler stopped).
    pub dropped_unreachable: u64,
    /// Copies handed to another federated host, whose Crazyflie the receiver is, after this
    /// edge's model (counted on the sending host; that host counts them `delivered`).
    pub forwarded: u64,
    /// Submit → `send_only`, for the delivered copies. For a copy from another federated
    /// host: from the sending host's submit (its wall clock) to this host's `send_only`.
    pub delay: AddedLatency,
    /// Copies of this edge in the router now (in the air or in a FIFO); 0 for an edge that
    /// no longer exists.
    pub in_flight: usize,
}

/// Counters of one agent since the last reset.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct AgentReport {
    pub agent: u8,
    /// Packets it sent that were routed.
    pub sent: u64,
    /// Copies delivered to it (handed to its scheduler).
    pub received: u64,
    /// Packets it sent that radiod refused before routing: not port 11 channel 1, malformed,
    /// a non-finite estimate, or a `src_agent` byte other than the sender's agent number.
    pub rejected: u64,
    /// Whether it has a scheduler slot now.
    pub reachable: bool,
}

/// Everything [`super::NetworkHandle::stats`] reports.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct NetworkStats {
    /// When the counters started (spawn, the last `set_graph` or `reset_stats`), on the
    /// network's clock.
    pub since: Duration,
    /// The time of the snapshot, on the same clock.
    pub at: Duration,
    /// Per edge, ascending by `(src, dst)`, including deleted edges that still have counts.
    pub edges: Vec<EdgeReport>,
    /// Per agent, ascending.
    pub agents: Vec<AgentReport>,
    /// Submit → `send_only` over every delivered copy: the latency radiod adds, link-model
    /// delay included (zero-delay edges show the router's own cost).
    pub added_latency: AddedLatency,
    /// Packets refused by [`super::NetworkHandle::submit`] because the input queue was full.
    /// Never reset (it lives in the handle, outside the task).
    pub input_dropped: u64,
    /// Over every copy delivered here that came from another federated host: from the
    /// sending host's submit to this host's `send_only` (wall clocks: one machine, or hosts
    /// whose clocks agree).
    pub cross_host_latency: AddedLatency,
    /// Copies from other federated hosts dropped because the queue into this network was
    /// full ([`super::NetworkHandle::deliver_remote`]). Never reset, like `input_dropped`.
    pub remote_input_dropped: u64,
    /// Trace events lost because the router's trace buffer overflowed between two drains;
    /// non-zero means the counters above undercount (it should stay 0).
    pub trace_dropped: u64,
    /// The router's lifetime totals (not reset).
    pub router: netemu::RouterStats,
}

/// The task's mutable books.
#[derive(Debug, Default)]
pub(super) struct Books {
    pub(super) since: Duration,
    pub(super) edges: BTreeMap<(u8, u8), EdgeReport>,
    pub(super) agents: BTreeMap<u8, AgentReport>,
    pub(super) added_latency: AddedLatency,
    pub(super) cross_host_latency: AddedLatency,
}

impl Books {
    pub(super) fn reset(&mut self, now: Duration) {
        *self = Books {
            since: now,
            ..Books::default()
        };
    }

    pub(super) fn edge(&mut self, src: u8, dst: u8) -> &mut EdgeReport {
        self.edges.entry((src, dst)).or_insert_with(|| EdgeReport {
            src,
            dst,
            ..EdgeReport::default()
        })
    }

    pub(super) fn agent(&mut self, agent: u8) -> &mut AgentReport {
        self.agents.entry(agent).or_insert_with(|| AgentReport {
            agent,
            ..AgentReport::default()
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn buckets_are_contiguous_and_increasing() {
        let mut prev_upper = None;
        for i in 0..BUCKETS - 1 {
            let up = AddedLatency::bucket_upper_ns(i);
            assert_eq!(AddedLatency::bucket(up), i, "upper edge of bucket {i}");
            assert_eq!(AddedLatency::bucket(up + 1), i + 1, "just past bucket {i}");
            if let Some(p) = prev_upper {
                assert!(up > p);
            }
            prev_upper = Some(up);
        }
        assert_eq!(AddedLatency::bucket(u64::MAX), BUCKETS - 1);
    }

    #[test]
    fn quantiles_bound_the_values_within_an_eighth_octave() {
        let mut h = AddedLatency::default();
        assert_eq!(h.p99(), None);
        for _ in 0..99 {
            h.record(Duration::from_micros(3));
        }
        h.record(Duration::from_micros(40));
        let p50 = h.p50().unwrap();
        assert!(p50 >= Duration::from_micros(3) && p50 < Duration::from_nanos(3_300));
        let p99 = h.p99().unwrap();
        assert!(p99 >= Duration::from_micros(3) && p99 < Duration::from_nanos(3_300));
        assert_eq!(h.quantile(1.0), Some(Duration::from_micros(40)));
        assert_eq!(h.max(), Some(Duration::from_micros(40)));
        assert_eq!(h.count(), 100);
        assert_eq!(
            h.mean(),
            Some(Duration::from_nanos((99 * 3_000 + 40_000) / 100))
        );
    }
}
