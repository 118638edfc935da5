//! Counters kept per edge, per agent and for the whole router.
//!
//! Accounting invariant (checked by the property tests): in total, and for every edge that has
//! not been removed and re-added,
//! `sent + duplicated = delivered + dropped_queue + dropped_model + dropped_in_flight + queued`,
//! where `queued` is what is still in the air or in a FIFO. A packet fanned out to `n`
//! out-neighbours counts as `n` sends. Per agent, the same holds with `addressed` (copies sent
//! to the agent) in place of `sent` (which counts what the agent itself handed in).

use core::time::Duration;

/// Buckets of [`LatencyHistogram`].
pub const LATENCY_BUCKETS: usize = 24;

/// Time spent inside the router, from `handle_packet` to the poll that returned it, in
/// power-of-two buckets: bucket 0 is under 1 µs (every ideal-edge packet polled at the time it
/// was sent), bucket `i` in `1..23` is `[2^(i-1), 2^i)` µs, and the last bucket is everything
/// from about 4.2 s up. Coarse on purpose: it is a fixed 192 bytes, cheap to update on every
/// delivery, and p50/p99 to within a factor of two is what a run report needs.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LatencyHistogram {
    pub counts: [u64; LATENCY_BUCKETS],
}

impl Default for LatencyHistogram {
    fn default() -> Self {
        LatencyHistogram {
            counts: [0; LATENCY_BUCKETS],
        }
    }
}

impl LatencyHistogram {
    #[inline]
    fn bucket(ns: u64) -> usize {
        let us = ns / 1000;
        if us == 0 {
            0
        } else {
            // us >= 1: bit length of us is 1..=54; bucket = bit length, capped.
            ((64 - us.leading_zeros()) as usize).min(LATENCY_BUCKETS - 1)
        }
    }

    /// Upper edge of a bucket.
    pub fn bucket_upper(i: usize) -> Duration {
        if i + 1 >= LATENCY_BUCKETS {
            Duration::MAX
        } else {
            Duration::from_micros(1u64 << i)
        }
    }

    #[inline]
    pub(crate) fn record(&mut self, ns: u64) {
        if let Some(c) = self.counts.get_mut(Self::bucket(ns)) {
            *c += 1;
        }
    }

    pub fn total(&self) -> u64 {
        self.counts.iter().sum()
    }

    /// Upper bound of the bucket holding quantile `q` (0..=1), or `None` if empty.
    pub fn quantile_upper(&self, q: f64) -> Option<Duration> {
        let total = self.total();
        if total == 0 {
            return None;
        }
        let q = if q.is_finite() {
            q.clamp(0.0, 1.0)
        } else {
            1.0
        };
        let rank = ((q * total as f64).ceil() as u64).clamp(1, total);
        let mut seen = 0;
        for (i, c) in self.counts.iter().enumerate() {
            seen += c;
            if seen >= rank {
                return Some(Self::bucket_upper(i));
            }
        }
        None
    }
}

/// Latency summary: exact min, mean and max, plus the histogram for quantiles.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Latency {
    pub count: u64,
    min_ns: u64,
    max_ns: u64,
    sum_ns: u128,
    pub histogram: LatencyHistogram,
}

impl Default for Latency {
    fn default() -> Self {
        Latency {
            count: 0,
            min_ns: u64::MAX,
            max_ns: 0,
            sum_ns: 0,
            histogram: LatencyHistogram::default(),
        }
    }
}

impl Latency {
    #[inline]
    pub(crate) fn record(&mut self, ns: u64) {
        self.count += 1;
        self.min_ns = self.min_ns.min(ns);
        self.max_ns = self.max_ns.max(ns);
        self.sum_ns += u128::from(ns);
        self.histogram.record(ns);
    }

    pub fn min(&self) -> Option<Duration> {
        (self.count > 0).then(|| Duration::from_nanos(self.min_ns))
    }

    pub fn max(&self) -> Option<Duration> {
        (self.count > 0).then(|| Duration::from_nanos(self.max_ns))
    }

    pub fn mean(&self) -> Option<Duration> {
        let n = u128::from(self.count);
        (n > 0).then(|| Duration::from_nanos(u64::try_from(self.sum_ns / n).unwrap_or(u64::MAX)))
    }

    /// Upper bound (bucket edge, but never above the observed max) of the median.
    pub fn p50(&self) -> Option<Duration> {
        self.quantile(0.5)
    }

    pub fn p99(&self) -> Option<Duration> {
        self.quantile(0.99)
    }

    pub fn quantile(&self, q: f64) -> Option<Duration> {
        let max = self.max()?;
        self.histogram.quantile_upper(q).map(|d| d.min(max))
    }
}

/// Counters for one directed edge. Kept while the edge exists; removing an edge discards them
/// (packets of a removed edge still in the air are then counted only per agent and in total).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct EdgeStats {
    /// Packets the source sent while this edge existed (one per fan-out, before the model).
    pub sent: u64,
    pub delivered: u64,
    /// Dropped because the destination FIFO was full (either policy).
    pub dropped_queue: u64,
    /// Dropped by the link model: loss, a partition, or a bandwidth backlog.
    pub dropped_model: u64,
    /// Dropped because the router's in-flight cap was reached.
    pub dropped_in_flight: u64,
    /// Extra copies the model made.
    pub duplicated: u64,
    /// Copies of this edge waiting now, in the air or in the destination FIFO.
    pub queued: usize,
    /// The most that were ever waiting at once.
    pub queued_max: usize,
    pub latency: Latency,
}

impl EdgeStats {
    #[inline]
    pub(crate) fn enter(&mut self) {
        self.queued += 1;
        self.queued_max = self.queued_max.max(self.queued);
    }
}

/// Counters for one agent. `sent` counts packets the agent handed in (before fan-out); the rest
/// count copies addressed *to* the agent, and balance:
/// `addressed + duplicated = delivered + dropped_* + queue_depth + in_flight`.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct AgentStats {
    pub sent: u64,
    /// Copies fanned out to this agent by its in-neighbours (before the link model).
    pub addressed: u64,
    pub delivered: u64,
    pub dropped_queue: u64,
    pub dropped_model: u64,
    pub dropped_in_flight: u64,
    pub duplicated: u64,
    /// Packets in this agent's FIFO now, ready to poll.
    pub queue_depth: usize,
    /// The most the FIFO ever held.
    pub queue_depth_max: usize,
    /// Copies addressed to this agent still delayed in the air.
    pub in_flight: usize,
    pub latency: Latency,
}

/// Totals over the router's whole life.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct RouterStats {
    /// Packets handed to `handle_packet` by a known agent.
    pub packets: u64,
    /// Copies made by fan-out (one per out-neighbour).
    pub sent: u64,
    pub delivered: u64,
    pub dropped_queue: u64,
    pub dropped_model: u64,
    pub dropped_in_flight: u64,
    pub duplicated: u64,
    /// Copies waiting in the air (delayed) now.
    pub in_flight: usize,
    /// Copies waiting in FIFOs now.
    pub queued: usize,
    /// Trace events dropped because the trace buffer was full.
    pub trace_dropped: u64,
}

impl RouterStats {
    /// `sent + duplicated - (delivered + all drops + in_flight + queued)`: zero unless a packet
    /// was lost or made up by the router itself.
    pub fn unaccounted(&self) -> i128 {
        i128::from(self.sent) + i128::from(self.duplicated)
            - i128::from(self.delivered)
            - i128::from(self.dropped_queue)
            - i128::from(self.dropped_model)
            - i128::from(self.dropped_in_flight)
            - self.in_flight as i128
            - self.queued as i128
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn histogram_buckets_and_quantiles() {
        let mut l = Latency::default();
        assert_eq!(l.p50(), None);
        for _ in 0..98 {
            l.record(0);
        }
        l.record(3_000); // 3 us: bucket [2, 4) us
        l.record(1_500_000); // 1.5 ms
        assert_eq!(l.min(), Some(Duration::ZERO));
        assert_eq!(l.max(), Some(Duration::from_micros(1500)));
        assert_eq!(l.mean(), Some(Duration::from_nanos(1_503_000 / 100)));
        assert_eq!(l.p50(), Some(Duration::from_micros(1)));
        assert_eq!(l.quantile(0.99), Some(Duration::from_micros(4)));
        // The top bucket's edge (2048 us) is clamped to the observed max.
        assert_eq!(l.quantile(1.0), Some(Duration::from_micros(1500)));
        assert_eq!(LatencyHistogram::bucket(u64::MAX), LATENCY_BUCKETS - 1);
        assert_eq!(LatencyHistogram::bucket(999), 0);
        assert_eq!(LatencyHistogram::bucket(1000), 1);
    }
}
