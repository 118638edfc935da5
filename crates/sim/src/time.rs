//! Simulated time: nanoseconds since the world started, advanced only by [`World::step`](crate::World::step).

use core::fmt;

/// Nanoseconds of simulated time. `u64` lasts 584 years, so it never wraps in a run.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct SimTime(pub u64);

impl SimTime {
    pub const ZERO: SimTime = SimTime(0);

    pub const fn from_millis(ms: u64) -> Self {
        SimTime(ms.saturating_mul(1_000_000))
    }

    pub const fn from_micros(us: u64) -> Self {
        SimTime(us.saturating_mul(1_000))
    }

    pub const fn as_nanos(self) -> u64 {
        self.0
    }

    pub fn as_secs_f64(self) -> f64 {
        self.0 as f64 * 1e-9
    }

    pub const fn saturating_add_nanos(self, ns: u64) -> Self {
        SimTime(self.0.saturating_add(ns))
    }
}

impl fmt::Display for SimTime {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{}.{:09}s",
            self.0 / 1_000_000_000,
            self.0 % 1_000_000_000
        )
    }
}

/// A periodic event on the simulated clock: due at every multiple of `period_ns` (the first at
/// `period_ns`, since t = 0 is never the end of a step). If a step is
/// longer than the period, one event fires per step (sensor rates are validated to be at most
/// the step rate, so this does not happen in a valid world).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct Schedule {
    pub(crate) period_ns: u64,
    pub(crate) next_ns: u64,
}

impl Schedule {
    pub(crate) fn new(period_ns: u64) -> Self {
        Self {
            period_ns,
            next_ns: period_ns,
        }
    }

    /// Whether the event is due at `now`, consuming it if so.
    pub(crate) fn fire(&mut self, now: SimTime) -> bool {
        if now.0 < self.next_ns {
            return false;
        }
        self.next_ns = self.next_ns.saturating_add(self.period_ns);
        if self.next_ns <= now.0 {
            self.next_ns = now.0.saturating_add(self.period_ns);
        }
        true
    }
}
