//! Partitions: sets of agents cut off from the rest for a while.
//!
//! The router takes a [`Partition`] in absolute router time. A [`PartitionSpec`] is the form
//! people write and a network keeps: its window is counted from when it is installed, which
//! only the installer knows ([`PartitionSpec::at`]).

use core::time::Duration;
use std::collections::BTreeSet;

use crate::id::AgentId;

/// Handle for a scheduled partition.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct PartitionId(pub u64);

/// A set of agents cut off from all the others during `[start, end)`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Partition {
    pub agents: BTreeSet<AgentId>,
    pub start: Duration,
    pub end: Duration,
}

/// A partition timed from when it is installed: during `[start_after, start_after +
/// duration)` after that moment, nothing crosses between `agents` and the rest.
///
/// With the `serde` feature it (de)serializes as radiod's config writes it: `agents` (a
/// non-empty list of agent numbers), `start_s` and `end_s` (seconds after the install,
/// `0 ≤ start_s < end_s`), unknown fields refused. Each rule is refused as it parses, with the
/// key it is about.
#[derive(Debug, Clone, PartialEq, Eq)]
#[cfg_attr(
    feature = "serde",
    derive(serde::Serialize, serde::Deserialize),
    serde(try_from = "keys::PartitionKeys", into = "keys::PartitionKeys")
)]
pub struct PartitionSpec {
    pub agents: BTreeSet<AgentId>,
    pub start_after: Duration,
    pub duration: Duration,
}

impl PartitionSpec {
    /// The window as the router takes it, for a spec installed at `base` (router time).
    /// Saturates at `Duration::MAX` rather than overflowing.
    pub fn at(&self, base: Duration) -> Partition {
        let start = base.saturating_add(self.start_after);
        Partition {
            agents: self.agents.clone(),
            start,
            end: start.saturating_add(self.duration),
        }
    }
}

/// The serde form: the keys a person writes.
#[cfg(feature = "serde")]
mod keys {
    use core::fmt;
    use core::time::Duration;

    use serde::{de, Deserialize, Deserializer, Serialize, Serializer};

    use super::PartitionSpec;
    use crate::id::AgentId;

    #[derive(Clone, Serialize, Deserialize)]
    #[serde(deny_unknown_fields)]
    pub(super) struct PartitionKeys {
        #[serde(deserialize_with = "agents")]
        agents: Vec<u16>,
        start_s: Seconds,
        end_s: Seconds,
    }

    /// Seconds ≥ 0, finite, within `Duration`'s range; refused as they parse.
    #[derive(Clone, Copy)]
    struct Seconds(Duration);

    impl Serialize for Seconds {
        fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
            s.serialize_f64(self.0.as_secs_f64())
        }
    }

    impl<'de> Deserialize<'de> for Seconds {
        fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
            let s = f64::deserialize(d)?;
            if !s.is_finite() {
                return Err(de::Error::custom(format!("must be finite, got {s}")));
            }
            if s < 0.0 {
                return Err(de::Error::custom(format!("{s} is out of range: ≥ 0 s")));
            }
            Duration::try_from_secs_f64(s).map(Seconds).map_err(|_| {
                de::Error::custom(format!("{s} is out of range: ≥ 0 s and at most 1.8e19 s"))
            })
        }
    }

    fn agents<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<u16>, D::Error> {
        let a = Vec::<u16>::deserialize(d)?;
        if a.is_empty() {
            return Err(de::Error::custom("a partition needs at least one agent"));
        }
        Ok(a)
    }

    /// Why a table's keys make no partition.
    pub(super) struct EmptyWindow {
        start_s: f64,
        end_s: f64,
    }

    impl fmt::Display for EmptyWindow {
        fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
            write!(
                f,
                "end_s = {} is out of range: > start_s ({})",
                self.end_s, self.start_s
            )
        }
    }

    impl TryFrom<PartitionKeys> for PartitionSpec {
        type Error = EmptyWindow;

        fn try_from(k: PartitionKeys) -> Result<Self, EmptyWindow> {
            let (start, end) = (k.start_s.0, k.end_s.0);
            // Compared after the conversion: two times a nanosecond apart are one instant.
            match end.checked_sub(start) {
                Some(duration) if !duration.is_zero() => Ok(PartitionSpec {
                    agents: k.agents.into_iter().map(AgentId).collect(),
                    start_after: start,
                    duration,
                }),
                _ => Err(EmptyWindow {
                    start_s: start.as_secs_f64(),
                    end_s: end.as_secs_f64(),
                }),
            }
        }
    }

    impl From<PartitionSpec> for PartitionKeys {
        fn from(p: PartitionSpec) -> Self {
            PartitionKeys {
                agents: p.agents.into_iter().map(|a| a.0).collect(),
                start_s: Seconds(p.start_after),
                end_s: Seconds(p.start_after.saturating_add(p.duration)),
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(start_ms: u64, len_ms: u64) -> PartitionSpec {
        PartitionSpec {
            agents: [AgentId(2), AgentId(1)].into(),
            start_after: Duration::from_millis(start_ms),
            duration: Duration::from_millis(len_ms),
        }
    }

    #[test]
    fn a_spec_is_timed_from_its_install() {
        let p = spec(100, 50).at(Duration::from_secs(3));
        assert_eq!(p.start, Duration::from_millis(3100));
        assert_eq!(p.end, Duration::from_millis(3150));
        assert_eq!(p.agents, [AgentId(1), AgentId(2)].into());
        let late = spec(100, 50).at(Duration::MAX);
        assert_eq!((late.start, late.end), (Duration::MAX, Duration::MAX));
    }

    #[cfg(feature = "serde")]
    #[test]
    fn the_serde_form_is_seconds_from_the_install() {
        let p: PartitionSpec =
            serde_json::from_str(r#"{"agents": [2, 1, 2], "start_s": 0.1, "end_s": 0.35}"#)
                .unwrap();
        assert_eq!(p, spec(100, 250));
        let back = serde_json::to_string(&p).unwrap();
        assert_eq!(back, r#"{"agents":[1,2],"start_s":0.1,"end_s":0.35}"#);
        for (bad, why) in [
            (
                r#"{"agents": [], "start_s": 0, "end_s": 1}"#,
                "at least one agent",
            ),
            (r#"{"agents": [1], "start_s": -1, "end_s": 1}"#, "≥ 0 s"),
            (
                r#"{"agents": [1], "start_s": 2, "end_s": 1}"#,
                "> start_s (2)",
            ),
            (
                r#"{"agents": [1], "start_s": 0, "end_s": 1, "x": 0}"#,
                "unknown field",
            ),
        ] {
            let e = serde_json::from_str::<PartitionSpec>(bad).unwrap_err();
            assert!(e.to_string().contains(why), "{bad}: {e}");
        }
    }
}
