//! Scheduler counters and the mocap-to-air latency histogram. Plain data: the core updates them,
//! the task publishes snapshots through a `watch`.

use std::collections::BTreeMap;
use std::time::Duration;

use crtp::safelink::{LinkState, LinkStats};

use super::id::CfId;

/// Width of one latency bucket.
const BUCKET_US: u64 = 100;
/// Buckets of 100 µs up to 100 ms; the last one also holds everything slower.
const BUCKETS: usize = 1000;

/// A fixed-size histogram of latencies (100 µs buckets up to 100 ms, then one overflow bucket):
/// no allocation after creation, so recording never grows memory.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LatencyHistogram {
    counts: Vec<u64>,
    total: u64,
    sum_us: u64,
    max_us: u64,
}

impl Default for LatencyHistogram {
    fn default() -> Self {
        LatencyHistogram {
            counts: vec![0; BUCKETS],
            total: 0,
            sum_us: 0,
            max_us: 0,
        }
    }
}

impl LatencyHistogram {
    pub fn record(&mut self, d: Duration) {
        let us = u64::try_from(d.as_micros()).unwrap_or(u64::MAX);
        let i = usize::try_from(us / BUCKET_US)
            .unwrap_or(usize::MAX)
            .min(BUCKETS - 1);
        if let Some(c) = self.counts.get_mut(i) {
            *c += 1;
        }
        self.total += 1;
        self.sum_us = self.sum_us.saturating_add(us);
        self.max_us = self.max_us.max(us);
    }

    pub fn count(&self) -> u64 {
        self.total
    }

    /// The upper edge of the bucket holding quantile `q` (0–1); `None` when empty.
    pub fn quantile(&self, q: f64) -> Option<Duration> {
        if self.total == 0 {
            return None;
        }
        let rank = ((q.clamp(0.0, 1.0) * self.total as f64).ceil() as u64).max(1);
        let mut seen = 0;
        for (i, &c) in self.counts.iter().enumerate() {
            seen += c;
            if seen >= rank {
                return Some(Duration::from_micros((i as u64 + 1) * BUCKET_US));
            }
        }
        Some(Duration::from_micros(self.max_us))
    }

    pub fn mean(&self) -> Option<Duration> {
        (self.total > 0).then(|| Duration::from_micros(self.sum_us / self.total))
    }

    pub fn max(&self) -> Duration {
        Duration::from_micros(self.max_us)
    }
}

/// Counters for one Crazyflie.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct CfStats {
    /// Positions put on the air (broadcast or unicast, acked for unicast).
    pub positions_sent: u64,
    pub positions_broadcast: u64,
    pub positions_unicast: u64,
    /// Overwritten in the slot by a newer one before they were sent (latest wins).
    pub positions_superseded: u64,
    /// Refused because older (by mocap time) than one already accepted.
    pub positions_stale: u64,
    /// Could not be encoded (non-finite, or outside ±32.767 m for the packed formats) or lost
    /// with a failed broadcast.
    pub positions_dropped: u64,
    pub setpoints_sent: u64,
    /// Of those, re-sends of an unchanged setpoint to keep the commander watchdog quiet.
    pub setpoint_keepalives: u64,
    pub setpoints_superseded: u64,
    pub watchdog_keepalives: u64,
    /// Unicast emergency-stop packets acked (broadcast ones are per radio).
    pub estops_sent: u64,
    pub exchanges: u64,
    pub acks: u64,
    pub not_acked: u64,
    /// Null polls (including the Safelink handshake).
    pub polls: u64,
    /// Acked exchanges (any kind) whose ack carried no downlink packet: the uplink half of the
    /// exchange brought nothing.
    pub acks_empty: u64,
    /// Of those, null polls: an exchange that carried nothing either way.
    pub polls_empty: u64,
    pub send_only_sent: u64,
    /// Dropped from the send-only FIFO (drop-oldest when full).
    pub send_only_dropped: u64,
    /// Send-only packets of packed computation states that took a later one's states along
    /// (`core`, "Computation packing"): each saved one exchange.
    pub send_only_merged: u64,
    /// Send-only packets of packed computation states that went with room for another state
    /// and none merged: a lone state, one exchange for one state (`core`, "Computation
    /// packing").
    pub send_only_lone: u64,
    /// Lone packed states whose hold for a partner ([`super::CoreConfig::pack_hold`]) ran out,
    /// so they went alone (included in `send_only_lone`).
    pub send_only_hold_expired: u64,
    pub send_only_depth: usize,
    pub request_depth: usize,
    pub requests_completed: u64,
    /// Requests sent again after a reply timeout (Safelink resends are not counted here).
    pub request_retries: u64,
    pub request_timeouts: u64,
    /// Requests that failed for another reason (link lost, removed).
    pub requests_failed: u64,
    /// Requests refused because the CF's request queue was full.
    pub requests_busy: u64,
    pub downlink_packets: u64,
    /// Downlink packets the crtp codec refused (forwarded anyway, as raw bytes).
    pub downlink_decode_errors: u64,
    /// Downlink packets a slow subscriber lost (filled in by the task).
    pub downlink_dropped: u64,
    /// The adaptive poll interval now in force.
    pub poll_interval: Duration,
    /// Links started afresh at the session's request ([`super::Core::restart_link`]).
    pub link_restarts: u64,
    pub link_state: Option<LinkState>,
    pub link: LinkStats,
    /// |dBm| of the latest acked exchange as the dongle measured it (a Crazyradio 2.0 in
    /// inline mode with RSSI); `None` from a PA, the simulated radio and UDP, which give none.
    /// `link.rssi_dbm` is the other way round: the uplink as the Crazyflie's nRF measured it.
    pub ack_rssi_dbm: Option<u8>,
}

/// Counters for the radio as a whole.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct RadioSchedStats {
    pub exchanges: u64,
    /// Broadcast USB transfers (a pair counts once here, twice in `broadcast_packets`).
    pub broadcasts: u64,
    pub broadcast_pairs: u64,
    pub broadcast_packets: u64,
    pub estop_broadcasts: u64,
    /// Settings control transfers the schedule needed (as `RadioSettings::diff` counts them;
    /// 0 in inline mode).
    pub control_transfers: u64,
    /// What the thesis's loop (channel and rate set before every Crazyflie, no inline mode)
    /// would have spent for the same actions.
    pub control_transfers_naive: u64,
    pub control_transfers_saved: u64,
    /// Times the core waited for the next position broadcast rather than change address for
    /// class-5 work (`CoreConfig::defer_switch_max`); one wait can be counted more than once
    /// if the core is asked again before the broadcast.
    pub switches_deferred: u64,
    /// Radio operations that returned an error.
    pub radio_errors: u64,
    /// Transient USB errors (timeout, pipe, overflow, I/O: `RadioError::is_transient`) the
    /// task saw, each counted once, retried or not.
    pub usb_transient_errors: u64,
    /// Exchanges the task sent again after a transient error.
    pub usb_retries: u64,
    /// Times the dongle was lost (unplugged, or a persistent run of transient errors).
    pub unplugs: u64,
    /// Times it was opened again after a loss.
    pub replugs: u64,
    /// Reopen attempts made while it was gone, successful or not.
    pub reopen_attempts: u64,
    /// The dongle is gone right now; every link reads `Lost` meanwhile.
    pub unplugged: bool,
    /// Core events lost because nobody drained them (a task bug; should stay 0).
    pub events_dropped: u64,
    /// Time from `Position::t_mocap` to the end of the transfer that carried it.
    pub mocap_to_air: LatencyHistogram,
}

/// A snapshot of everything.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct SchedulerStats {
    /// Time of the snapshot, since the scheduler's epoch.
    pub at: Duration,
    pub radio: RadioSchedStats,
    pub cfs: BTreeMap<CfId, CfStats>,
    /// The dongle's own counters (`Radio::stats`), as of the last publication.
    pub dongle: Option<crate::radio::RadioStats>,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles() {
        let mut h = LatencyHistogram::default();
        assert_eq!(h.quantile(0.5), None);
        for ms in 1..=100 {
            h.record(Duration::from_micros(ms * 1000 - 50));
        }
        assert_eq!(h.quantile(0.5), Some(Duration::from_millis(50)));
        assert_eq!(h.quantile(0.99), Some(Duration::from_millis(99)));
        h.record(Duration::from_secs(10));
        assert_eq!(h.max(), Duration::from_secs(10));
        assert_eq!(h.count(), 101);
    }
}
