//! Whether the simulation keeps the asked speed. A fleet too big for the machine steps slower
//! than `--speed` asks; the vehicles' clocks, their log timestamps and the mocap stream then
//! follow simulated time, not the wall clock, and a user must be told so instead of reading
//! a slow world as a slow vehicle. [`Pace`] is pure (times passed in); `main` prints what it
//! returns.

/// Behind the asked speed by more than this much simulated time: say so.
pub(crate) const BEHIND_NS: u64 = 200_000_000;
/// Back within this much simulated time of the asked speed: caught up (half of
/// [`BEHIND_NS`], so a lag hovering at the line does not print a line a turn).
pub(crate) const CAUGHT_UP_NS: u64 = BEHIND_NS / 2;
/// While behind, the achieved speed is said at most this often (wall time).
pub(crate) const REPORT_EVERY_NS: u64 = 10_000_000_000;

/// What a turn of the loop has to say about the pace.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum PaceEvent {
    /// Just fell more than [`BEHIND_NS`] behind; `lag_ns` of simulated time.
    FellBehind { lag_ns: u64 },
    /// Still behind: the simulated seconds per wall second since the last report, and the lag.
    StillBehind { speed: f64, lag_ns: u64 },
    /// Back within [`CAUGHT_UP_NS`].
    CaughtUp,
}

/// Follows simulated time against the time the asked speed wants.
#[derive(Debug, Default)]
pub(crate) struct Pace {
    /// While behind: (wall ns, simulated ns) at the last report.
    behind: Option<(u64, u64)>,
}

impl Pace {
    /// One turn: `wall_ns` since the start, `due_ns` the simulated time the asked speed wants
    /// by now, `sim_ns` the simulated time reached.
    pub(crate) fn observe(&mut self, wall_ns: u64, due_ns: u64, sim_ns: u64) -> Option<PaceEvent> {
        let lag_ns = due_ns.saturating_sub(sim_ns);
        match self.behind {
            None if lag_ns > BEHIND_NS => {
                self.behind = Some((wall_ns, sim_ns));
                Some(PaceEvent::FellBehind { lag_ns })
            }
            None => None,
            Some(_) if lag_ns <= CAUGHT_UP_NS => {
                self.behind = None;
                Some(PaceEvent::CaughtUp)
            }
            Some((wall0, sim0)) if wall_ns.saturating_sub(wall0) >= REPORT_EVERY_NS => {
                self.behind = Some((wall_ns, sim_ns));
                let speed = sim_ns.saturating_sub(sim0) as f64 / (wall_ns - wall0) as f64;
                Some(PaceEvent::StillBehind { speed, lag_ns })
            }
            Some(_) => None,
        }
    }

    /// The line `main` prints for an event, for `n` vehicles at the asked `speed`.
    pub(crate) fn message(event: PaceEvent, n: usize, speed: f64) -> String {
        let s = |ns: u64| ns as f64 / 1e9;
        match event {
            PaceEvent::FellBehind { lag_ns } => format!(
                "cfsim: warning: {:.2} s behind {speed}x real time: this machine does not step \
                 {n} vehicles that fast, so the simulation runs slower than asked (the \
                 vehicles' clocks, logs and mocap follow simulated time)",
                s(lag_ns)
            ),
            PaceEvent::StillBehind { speed: got, lag_ns } => format!(
                "cfsim: warning: still behind: {got:.2}x real time over the last {:.0} s \
                 (asked {speed}x), {:.1} s behind",
                s(REPORT_EVERY_NS),
                s(lag_ns)
            ),
            PaceEvent::CaughtUp => format!("cfsim: caught up with {speed}x real time"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const S: u64 = 1_000_000_000;

    #[test]
    fn on_pace_says_nothing_and_a_lag_past_the_line_is_said_once() {
        let mut p = Pace::default();
        assert_eq!(
            p.observe(S, S, S - BEHIND_NS),
            None,
            "at the line is on pace"
        );
        let lag = BEHIND_NS + 1;
        assert_eq!(
            p.observe(2 * S, 2 * S, 2 * S - lag),
            Some(PaceEvent::FellBehind { lag_ns: lag })
        );
        // Further behind, but within the report interval: nothing more.
        assert_eq!(p.observe(3 * S, 3 * S, 2 * S), None);
    }

    #[test]
    fn while_behind_the_achieved_speed_is_said_every_interval() {
        let mut p = Pace::default();
        assert!(matches!(
            p.observe(S, S, 0),
            Some(PaceEvent::FellBehind { .. })
        ));
        // 10 s of wall time later the world has stepped 3 s: 0.3x, 8 s behind.
        let wall = S + REPORT_EVERY_NS;
        match p.observe(wall, wall, 3 * S) {
            Some(PaceEvent::StillBehind { speed, lag_ns }) => {
                assert!((speed - 0.3).abs() < 1e-12, "{speed}");
                assert_eq!(lag_ns, 8 * S);
            }
            other => panic!("{other:?}"),
        }
        // The next report measures from this one.
        let wall2 = wall + REPORT_EVERY_NS;
        match p.observe(wall2, wall2, 8 * S) {
            Some(PaceEvent::StillBehind { speed, .. }) => assert!((speed - 0.5).abs() < 1e-12),
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn caught_up_needs_the_lag_back_under_half_the_line() {
        let mut p = Pace::default();
        assert!(p.observe(S, S, 0).is_some());
        assert_eq!(p.observe(2 * S, 2 * S, 2 * S - CAUGHT_UP_NS - 1), None);
        assert_eq!(
            p.observe(3 * S, 3 * S, 3 * S - CAUGHT_UP_NS),
            Some(PaceEvent::CaughtUp)
        );
        assert_eq!(p.observe(4 * S, 4 * S, 4 * S), None);
    }

    #[test]
    fn the_warning_names_the_fleet_and_the_speeds() {
        let m = Pace::message(PaceEvent::FellBehind { lag_ns: S / 4 }, 1000, 1.0);
        assert!(
            m.contains("0.25 s behind 1x") && m.contains("1000 vehicles"),
            "{m}"
        );
        let m = Pace::message(
            PaceEvent::StillBehind {
                speed: 0.29,
                lag_ns: 10 * S,
            },
            1000,
            1.0,
        );
        assert!(m.contains("0.29x") && m.contains("10.0 s behind"), "{m}");
    }
}
