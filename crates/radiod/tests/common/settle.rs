//! The chapter 8 localization's convergence criterion, shared by the one-host test
//! (`tests/localization.rs`) and the three-host one (`tests/federation_network.rs`): every
//! agent's latest estimate within [`TOLERANCE_M`] of the target, and staying there for
//! [`HOLD`]. Included by `#[path]` from each test file that uses it.
#![allow(dead_code, unreachable_pub)]

use std::collections::BTreeMap;
use std::time::Duration;

/// How close every estimate must be.
pub const TOLERANCE_M: f64 = 0.02;
/// How long they must stay that close to count as converged.
pub const HOLD: Duration = Duration::from_secs(2);

pub fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y) * (x - y))
        .sum::<f64>()
        .sqrt()
}

/// Follows the agents' latest estimates on some clock (`now` passed in: virtual or real).
#[derive(Debug)]
pub struct Settle {
    agents: usize,
    target: [f64; 3],
    /// When every agent had been heard from.
    pub t0: Option<Duration>,
    within_since: Option<Duration>,
}

impl Settle {
    pub fn new(agents: usize, target: [f64; 3]) -> Settle {
        Settle {
            agents,
            target,
            t0: None,
            within_since: None,
        }
    }

    /// Looks at `latest` (by agent) at `now`: `Some(took)` once all have been within
    /// [`TOLERANCE_M`] for [`HOLD`], `took` being how long after all were first heard that
    /// began.
    pub fn observe(&mut self, now: Duration, latest: &BTreeMap<u8, [f64; 3]>) -> Option<Duration> {
        if latest.len() < self.agents {
            return None;
        }
        let t0 = *self.t0.get_or_insert(now);
        let near = latest
            .values()
            .all(|e| dist(*e, self.target) <= TOLERANCE_M);
        match (near, self.within_since) {
            (true, None) => self.within_since = Some(now),
            (false, _) => self.within_since = None,
            _ => {}
        }
        let w = self.within_since?;
        (now - w >= HOLD).then(|| w - t0)
    }

    /// How long since all were first heard (zero before).
    pub fn since_heard(&self, now: Duration) -> Duration {
        self.t0.map_or(Duration::ZERO, |t0| now.saturating_sub(t0))
    }
}
