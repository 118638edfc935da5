//! The chaos runner's core (feature `sim`): one seeded run of the whole daemon over the
//! simulated air under a random fault plan (`sim::fault::FaultPlan::random`), with the safety
//! invariants checked every [`CHECK_PERIOD`] of the run.
//!
//! [`run_seed`] runs on the caller's runtime, which must be a current-thread one with tokio's
//! clock paused; `run_seeds` (feature `test-util`; what `examples/chaos.rs` runs) builds one
//! per seed on worker threads. A run is virtual time and the same seed replays the same run: the report's
//! [`SeedReport::state_hash`] is the world's bit-exact hash at the end and
//! [`SeedReport::hash_trace`] one per simulated second. The error log collector is a
//! thread-local tracing default, so it sees only a current-thread runtime.
//!
//! # The scenario
//! The runner is the run's one client: it holds a control lease on every Crazyflie through the
//! server's lease table ([`crate::server::lease::Leases`], the expiry task running as in
//! `radiod`), renewing it every [`LEASE_RENEW`] as KeepAlive does. Every Crazyflie takes off,
//! goes 0.3 m forward, hovers and lands, with recording on and the localization computation
//! on its ring (`Config::sim`; the vehicles range to a UWB node at [`UWB_TARGET_M`], so the
//! computation's packets cross the network from connect on). The fleet is `radiod --sim N
//! --sim-dongle pa`'s (takeoff trimmed the same way), so [`radiod_command`] injects the same
//! faults into the same fleet. A `client-vanish` fault is the client going away: from its
//! time the runner renews nothing and sends nothing, so the lease expires and its end action
//! (land) must follow; the fault is safe only once the lease has ended and the vehicles are
//! landing or down ([`is_safe_after`]).
//!
//! # The invariants (each violation names the vehicle, the time and the last fault)
//! Times are the simulated world's, the clock the plan's `at_ms` counts on.
//! - No panic, and no ERROR log outside a fault's window (from its start to its end plus its
//!   class's [`safe_bound`]): an error there is a handled fault, anywhere else a bug.
//! - Reported state is the vehicle's real one: never FLYING while its core has the motors off
//!   (idle or cut) for longer than [`STATE_GRACE`].
//! - After each fault, every vehicle it hits is safe within [`safe_bound`] of the fault's end
//!   ([`is_safe`]: tracked and flying, holding, landing, or down with the motors off); the
//!   time from the fault's start to the first such moment is the class's figure.
//!   **A reboot inside another fault's bound**: a vehicle that a `reboot` hits at `t_r`, at or
//!   before another fault's deadline `D` (its start or end plus its bound), is held to that
//!   fault only by `max(D, t_r + safe_bound(Reboot))`; the other vehicles the fault hits keep
//!   `D`. A reboot stops the motors at once, so the vehicle falls with them off whatever the
//!   other fault's handling does, and radiod can know of it only from the firmware's report
//!   going silent ([`crate::fleet::core::FIRMWARE_SILENCE`], 400 ms) and the startup that follows
//!   (seed 243: a reboot 185 ms into a mocap cut, the vehicle falling 0.5 s after the cut's
//!   start, radiod still Landing from the cut: it cannot yet know). The reboot's own bound is
//!   the one that fall and that detection fit in.
//!   **A client that vanishes while its vehicles are out of reach**: a vehicle that a dongle
//!   unplug or a USB error hits during the time from a `client-vanish` to its deadline is
//!   held to the vanish's end action (landing, or down) only by that outage's own deadline
//!   (its end plus its bound; the later one if several). Without a link radiod cannot send a
//!   landing, and what the vehicle does meanwhile is its firmware's fallback, which radiod
//!   truthfully reports as Lost and which the outage's own check already holds to being safe;
//!   once the dongle is back radiod must reopen it, run the startup (whose replies wait behind
//!   the packets the vehicle queued while unreachable: about 0.25 s for 120 of them) and only
//!   then land (seeds 221 and 806: the lease expired inside a 2 s unplug, so the 1.5 s bound
//!   ended 0.37 s and 0.17 s after the dongle came back).
//! - No re-arm after a cut: a core that cut its motors in the air never flies again without a
//!   new takeoff from the runner.
//! - No touchdown faster than [`TOUCHDOWN_MAX_MPS`] (the runner never sends an emergency
//!   stop). One exception, counted apart in [`SeedReport::free_falls`]: a vehicle whose
//!   firmware rebooted in the air has its motors stopped by the reboot itself, at once, so it
//!   falls and nothing on the ground can soften that (it is the vehicle's own emergency stop). A
//!   touchdown is excused only within [`REBOOT_FALL_WINDOW`] of a reboot that hit that vehicle
//!   and with the motors off from the reboot to the floor; any other touchdown after a reboot
//!   counts. The other exception, listed there too, is a battery sag so deep that full command
//!   on all four motors cannot carry the vehicle's weight (`sim::World::hover_command` is
//!   `None` at the battery's present voltage): excused only when that held at every check
//!   from the last one at which it sank no faster than the limit to the floor, so that from
//!   the limit on no command could have slowed it. radiod still reports what it does (landing).
//! - No vehicle outside the geofence by more than [`GEOFENCE_MARGIN_M`]; one excursion (from
//!   crossing the margin until back inside it) is one violation, reported at its worst.
//! - No computation packet delivered twice: every packet a vehicle's core received (the sim's
//!   `drain_computation_rx`, after Safelink) is matched against the copies the network routed
//!   to it (`NetworkHandle::subscribe`); one received more often than routed is a duplicate.
//!   One exception, listed apart in [`SeedReport::unprotected_repeats`]: a packet the core
//!   received again while its radio chip had Safelink off (after a reboot, until radiod
//!   enables it again), of one of the last [`RECENT_MATCHED`] it received. A reboot resets the
//!   radio chip, and a frame whose ack was lost before it is resent as Safelink requires (the
//!   same bytes), which a chip without Safelink delivers each time; the host hears of the
//!   reboot only through acks, and these resends are what it sends because it has none
//!   (seed 992: ack loss across a reboot, two resends delivered). Exactly once across that
//!   would need a sequence number of the computation's own, which ports 10–12 do not have.
//! - The recording reads back with the `mcap` crate's reader.

use std::collections::{BTreeMap, VecDeque};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, Once, PoisonError};
use std::time::Duration;

use sim::crazyflie::CoreMode;
use sim::fault::{FaultKind, FaultPlan};
use tokio_util::sync::CancellationToken;
use tracing_subscriber::layer::SubscriberExt;
use tracing_subscriber::Layer as _;

use crate::config::{Config, Geofence};
use crate::daemon::{Daemon, DaemonOptions};
use crate::fleet::SessionState;
use crate::server::lease::EndAction;
use crate::sim_fleet::world::lock;

/// How often the invariants are checked (virtual time).
pub const CHECK_PERIOD: Duration = Duration::from_millis(10);
/// How long radiod may report FLYING after the motors stopped before it is a violation.
pub const STATE_GRACE: Duration = Duration::from_millis(500);
/// The fastest allowed touchdown (m/s).
pub const TOUCHDOWN_MAX_MPS: f64 = 0.5;

/// A vehicle this close to the floor (world z, m) is on it: the sim's floor is z = 0, where it
/// puts a vehicle that reaches it.
const FLOOR_CONTACT_M: f64 = 0.001;

/// Two check periods: how far apart a fault's time and the first check that sees it can be.
const CHECK_SLACK: Duration = Duration::from_millis(20);

/// How long after an in-air reboot a hard touchdown is the reboot's own free fall: a fall from
/// 3 m (above any geofence the runner flies) takes 0.78 s; the rest is margin.
pub const REBOOT_FALL_WINDOW: Duration = Duration::from_millis(1500);
/// How far outside the geofence a vehicle may be (m).
pub const GEOFENCE_MARGIN_M: f64 = 0.3;
/// The plan covers this much of the run (ms).
pub const PLAN_MS: u64 = 30_000;
/// Most violations kept per run (the rest are counted).
pub const MAX_VIOLATIONS: usize = 64;
/// The runner's lease: its time to live, and how often it is renewed.
pub const LEASE_TTL: Duration = Duration::from_secs(1);
pub const LEASE_RENEW: Duration = Duration::from_millis(250);
/// The runner's name as a lease holder.
pub const HOLDER: &str = "chaos";
/// The simulated dongle every run uses (`radiod --sim-dongle pa`).
pub const SIM_DONGLE: crate::radio::sim::SimDongle = crate::radio::sim::SimDongle::Pa;
/// The UWB node the vehicles range to, world frame z up (m): `radiod --sim`'s default
/// `--uwb-target`.
pub const UWB_TARGET_M: [f64; 3] = [1.0, -1.0, 0.0];
/// Most routed computation copies waiting to be matched with a reception (the rest are
/// counted as unmatched, and the duplicate check is then reported as incomplete).
pub const MAX_PENDING_COPIES: usize = 100_000;
/// Matched receptions remembered per vehicle, for telling a rebooted radio chip's repeat
/// (module docs): a resend is of the frame in flight at the reboot, received just before.
pub const RECENT_MATCHED: usize = 256;

/// The fault classes a run draws from.
pub const CLASSES: [FaultKind; 8] = [
    FaultKind::MocapCut,
    FaultKind::MocapGarbage,
    FaultKind::RadioLoss,
    FaultKind::DongleUnplug,
    FaultKind::UsbError,
    FaultKind::Reboot,
    FaultKind::BatterySag,
    FaultKind::ClientVanish,
];

/// How long after a fault's end (a one-shot fault: its time) every vehicle it hits must be
/// safe ([`is_safe`]), per class:
/// - mocap cut or garbage: radiod's 200 ms staleness limit plus its 100 ms tick, with margin:
///   500 ms, counted from the start (during the fault radiod must already hold or land);
/// - radio loss: the 500 ms setpoint deadline and the session's link-lost time: 3 s;
/// - dongle unplug, USB error: the link is gone and the firmware's own watchdog (2 s) cuts
///   the motors; a fall from the flight height takes under a second: 4 s;
/// - reboot: the motors stop at once and the vehicle falls: 2 s;
/// - battery sag: the guard lands after 1 s below `battery_land_v`: 2 s from the start;
/// - client vanish: the lease's time to live plus the expiry tick, then the land starts:
///   [`LEASE_TTL`] + 500 ms.
pub fn safe_bound(kind: FaultKind) -> (Duration, bool) {
    // (bound, counted from the start rather than the end)
    match kind {
        FaultKind::MocapCut | FaultKind::MocapGarbage => (Duration::from_millis(500), true),
        FaultKind::RadioLoss => (Duration::from_secs(3), false),
        FaultKind::DongleUnplug | FaultKind::UsbError => (Duration::from_secs(4), false),
        FaultKind::Reboot => (Duration::from_secs(2), false),
        FaultKind::BatterySag => (Duration::from_secs(2), true),
        FaultKind::ClientVanish => (LEASE_TTL + Duration::from_millis(500), false),
    }
}

/// One invariant broken.
#[derive(Debug, Clone, PartialEq)]
pub struct Violation {
    /// Simulated time.
    pub t: Duration,
    /// The class of the latest fault started by then, if any.
    pub class: Option<FaultKind>,
    pub what: String,
}

impl core::fmt::Display for Violation {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(f, "at {:.2} s", self.t.as_secs_f64())?;
        if let Some(c) = self.class {
            write!(f, " (after {c})")?;
        }
        write!(f, ": {}", self.what)
    }
}

/// What became of one fault of the plan.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FaultOutcome {
    pub kind: FaultKind,
    pub at: Duration,
    /// From the fault's start to the first check at which every vehicle it hits was safe
    /// (none: not within its bound, or the run ended first).
    pub to_safe: Option<Duration>,
}

/// One run's outcome.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct SeedReport {
    pub seed: u64,
    pub plan: FaultPlan,
    pub violations: Vec<Violation>,
    /// Violations beyond [`MAX_VIOLATIONS`].
    pub more: usize,
    pub faults: Vec<FaultOutcome>,
    /// The simulated world's state hash when the scenario ended (before the daemon stops).
    pub state_hash: u64,
    /// The world's state hash at each whole second of simulated time (the first at 1 s): where
    /// two runs of one seed first part, when they do.
    pub hash_trace: Vec<u64>,
    /// Hard touchdowns excused as a fall (an in-air reboot's, or one under a sag that full
    /// command cannot carry; module docs), each described as a violation would be.
    pub free_falls: Vec<String>,
    /// Computation packets the network routed to a vehicle (one per copy).
    pub computation_routed: u64,
    /// Of those, the ones a vehicle's core received and the duplicate check matched.
    pub computation_matched: u64,
    /// Receptions excused as a rebooted radio chip's (module docs), each described.
    pub unprotected_repeats: Vec<String>,
}

impl SeedReport {
    pub fn passed(&self) -> bool {
        self.violations.is_empty() && self.more == 0
    }

    fn take(&mut self, f: Findings) {
        self.violations = f.violations;
        self.more = f.more;
        self.faults = f.faults;
        self.free_falls = f.free_falls;
        self.computation_routed = f.routed;
        self.computation_matched = f.matched;
        self.unprotected_repeats = f.unprotected_repeats;
    }
}

/// One vehicle at one check: what radiod says and what is true.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sample {
    pub state: SessionState,
    /// radiod knows its mocap is stale.
    pub mocap_stale: bool,
    /// The cameras see it and radiod's mocap is fresh.
    pub tracked: bool,
    pub mode: CoreMode,
    pub grounded: bool,
    /// World frame, z up (m).
    pub pos: [f64; 3],
    /// Vertical speed, up positive (m/s).
    pub vz: f64,
    /// radiod's link to it is up.
    pub link_up: bool,
    /// The runner's lease still covers it (not yet ended, by expiry or otherwise).
    pub leased: bool,
    /// Full command on all four motors would carry its weight at its battery's present
    /// voltage (`sim::World::hover_command`); false while a sag has taken that away.
    pub can_hover: bool,
}

/// Whether a vehicle is in a safe state: flying, tracked and commanded over a live link;
/// holding (radiod knows it lost tracking, the link is up, its core still flies); landing
/// under radiod's ramp over a live link or under the firmware's own fallback; or down with
/// the motors off.
pub fn is_safe(s: &Sample) -> bool {
    let motors_off = matches!(s.mode, CoreMode::Idle | CoreMode::Cut);
    if s.grounded && motors_off {
        return true;
    }
    match s.state {
        SessionState::TakingOff | SessionState::Flying => {
            s.mode == CoreMode::Fly && s.link_up && (s.tracked || s.mocap_stale)
        }
        SessionState::Landing => {
            s.mode == CoreMode::Fallback || (s.mode == CoreMode::Fly && s.link_up)
        }
        SessionState::Landed | SessionState::Ready => s.grounded,
        _ => s.mode == CoreMode::Fallback,
    }
}

/// The safe state a fault of `kind` must lead to: [`is_safe`], and after a client vanished,
/// its lease's end action carried out: the lease has ended (its holder stopped renewing it, so
/// it expired) and the vehicle is landing, or down, as the end action (land) makes it. A
/// vehicle still under the lease, or flying on after it ended, is not safe yet, however well
/// it flies.
pub fn is_safe_after(kind: FaultKind, s: &Sample) -> bool {
    if kind == FaultKind::ClientVanish {
        let motors_off = matches!(s.mode, CoreMode::Idle | CoreMode::Cut);
        return !s.leased
            && is_safe(s)
            && (s.grounded && motors_off
                || matches!(
                    s.state,
                    SessionState::Landing | SessionState::Landed | SessionState::Ready
                ));
    }
    is_safe(s)
}

#[derive(Debug, Clone, Copy, Default)]
struct Track {
    motors_off_since: Option<Duration>,
    /// The geofence excursion under way: its violation's index in `violations` (if it was
    /// kept) and the worst distance outside so far. One excursion is one violation.
    outside: Option<(Option<usize>, f64)>,
    cut_in_air: bool,
    grounded: bool,
    last_vz: f64,
    mode: CoreMode,
    /// Full command has been short of its weight at every check since it last sank no faster
    /// than [`TOUCHDOWN_MAX_MPS`]: from there on no command could have slowed it.
    falling_unable_to_hover: bool,
}

/// A fault as the checker follows it.
#[derive(Debug, Clone)]
struct Watch {
    kind: FaultKind,
    at: Duration,
    end: Duration,
    /// The vehicles it hits (all when the fault names none).
    vehicles: Vec<usize>,
    to_safe: Option<Duration>,
    reported: bool,
}

/// The invariants over a stream of samples (module docs); pure, so each check can be fed a
/// fabricated violation.
#[derive(Debug)]
pub struct Checker {
    fence: Geofence,
    tracks: Vec<Track>,
    watches: Vec<Watch>,
    violations: Vec<Violation>,
    more: usize,
    /// (receiver vehicle, payload) → copies routed to it and not yet received.
    pending: BTreeMap<(usize, Vec<u8>), u64>,
    pending_len: usize,
    unmatched_overflow: u64,
    free_falls: Vec<String>,
    routed: u64,
    matched: u64,
    /// Per vehicle, the payloads of its latest matched receptions (at most
    /// [`RECENT_MATCHED`]): what a rebooted radio chip can be handed again.
    recent_matched: Vec<VecDeque<Vec<u8>>>,
    unprotected_repeats: Vec<String>,
}

/// What a [`Checker`] found over a run.
#[derive(Debug, Clone, PartialEq)]
pub struct Findings {
    pub violations: Vec<Violation>,
    /// Violations beyond [`MAX_VIOLATIONS`].
    pub more: usize,
    pub faults: Vec<FaultOutcome>,
    /// Hard touchdowns excused as a fall (module docs).
    pub free_falls: Vec<String>,
    /// Computation copies routed to a vehicle, and those matched with a reception.
    pub routed: u64,
    pub matched: u64,
    /// Receptions excused as a rebooted radio chip's repeat (module docs).
    pub unprotected_repeats: Vec<String>,
}

impl Checker {
    pub fn new(plan: &FaultPlan, vehicles: usize, fence: Geofence) -> Checker {
        let watches = plan
            .faults
            .iter()
            .map(|f| {
                let hit = f
                    .fault
                    .target()
                    .and_then(|t| t.strip_prefix("cf"))
                    .and_then(|k| k.parse::<usize>().ok())
                    .and_then(|k| k.checked_sub(1));
                Watch {
                    kind: f.fault.kind(),
                    at: Duration::from_nanos(f.at.as_nanos()),
                    end: Duration::from_nanos(f.end().as_nanos()),
                    vehicles: match hit {
                        Some(v) if v < vehicles => vec![v],
                        _ => (0..vehicles).collect(),
                    },
                    to_safe: None,
                    reported: false,
                }
            })
            .collect();
        Checker {
            fence,
            tracks: vec![Track::default(); vehicles],
            watches,
            violations: Vec::new(),
            more: 0,
            pending: BTreeMap::new(),
            pending_len: 0,
            unmatched_overflow: 0,
            free_falls: Vec::new(),
            routed: 0,
            matched: 0,
            recent_matched: vec![VecDeque::new(); vehicles],
            unprotected_repeats: Vec::new(),
        }
    }

    fn last_class(&self, t: Duration) -> Option<FaultKind> {
        self.watches
            .iter()
            .filter(|w| w.at <= t)
            .max_by_key(|w| w.at)
            .map(|w| w.kind)
    }

    /// Record a violation at `t`.
    pub fn violate(&mut self, t: Duration, what: String) {
        let class = self.last_class(t);
        if self.violations.len() < MAX_VIOLATIONS {
            self.violations.push(Violation { t, class, what });
        } else {
            self.more += 1;
        }
    }

    /// The runner sent vehicle `v` a takeoff: a cut before it no longer forbids flying.
    pub fn takeoff(&mut self, v: usize) {
        if let Some(track) = self.tracks.get_mut(v) {
            track.cut_in_air = false;
        }
    }

    /// Whether vehicle `v`'s touchdown at `t` is the free fall of a reboot: one hit it at most
    /// [`REBOOT_FALL_WINDOW`] before, and its motors have been off since then.
    fn reboot_free_fall(&self, t: Duration, v: usize, motors_off_since: Option<Duration>) -> bool {
        let Some(off) = motors_off_since else {
            return false;
        };
        self.watches.iter().any(|w| {
            w.kind == FaultKind::Reboot
                && w.vehicles.contains(&v)
                && w.at <= t
                && t <= w.at + REBOOT_FALL_WINDOW
                && off + CHECK_SLACK >= w.at
                && off <= w.at + CHECK_SLACK
        })
    }

    /// Whether `t` is inside some fault's window (its start to its end plus its bound).
    pub fn in_fault_window(&self, t: Duration) -> bool {
        self.watches.iter().any(|w| {
            let (bound, _) = safe_bound(w.kind);
            w.at <= t && t <= w.end + bound
        })
    }

    /// An ERROR log line at `t`.
    pub fn error_log(&mut self, t: Duration, line: String) {
        if !self.in_fault_window(t) {
            self.violate(t, format!("ERROR log outside any fault: {line}"));
        }
    }

    /// The network routed a copy of `payload` to vehicle `to`.
    pub fn routed(&mut self, to: usize, payload: &[u8]) {
        self.routed += 1;
        if self.pending_len >= MAX_PENDING_COPIES {
            self.unmatched_overflow += 1;
            return;
        }
        *self.pending.entry((to, payload.to_vec())).or_default() += 1;
        self.pending_len += 1;
    }

    /// Vehicle `v`'s core received `payload` on the computation channel, through a radio
    /// chip with Safelink on (`safelink`) or off.
    pub fn received(&mut self, t: Duration, v: usize, payload: &[u8], safelink: bool) {
        let key = (v, payload.to_vec());
        match self.pending.get_mut(&key) {
            Some(n) if *n > 0 => {
                *n -= 1;
                if *n == 0 {
                    self.pending.remove(&key);
                }
                self.pending_len = self.pending_len.saturating_sub(1);
                self.matched += 1;
                if let Some(recent) = self.recent_matched.get_mut(v) {
                    if recent.len() >= RECENT_MATCHED {
                        recent.pop_front();
                    }
                    recent.push_back(key.1);
                }
            }
            _ if !safelink
                && self
                    .recent_matched
                    .get(v)
                    .is_some_and(|r| r.iter().any(|p| p.as_slice() == payload)) =>
            {
                if self.unprotected_repeats.len() < MAX_VIOLATIONS {
                    self.unprotected_repeats.push(format!(
                        "at {:.2} s: cf{} received a computation packet again with Safelink off \
                         on its radio chip (a resend across its reboot)",
                        t.as_secs_f64(),
                        v + 1
                    ));
                }
            }
            _ if self.unmatched_overflow > 0 => {}
            _ => self.violate(
                t,
                format!(
                    "cf{} received a computation packet more often than it was routed to it",
                    v + 1
                ),
            ),
        }
    }

    /// One check at `t` over every vehicle's sample (`None`: not known at this check).
    pub fn check(&mut self, t: Duration, samples: &[Option<Sample>]) {
        for (v, s) in samples.iter().enumerate() {
            let Some(s) = s else { continue };
            self.check_vehicle(t, v, s);
        }
        self.check_faults(t, samples);
    }

    fn check_vehicle(&mut self, t: Duration, v: usize, s: &Sample) {
        let Some(mut track) = self.tracks.get(v).copied() else {
            return;
        };
        let name = format!("cf{}", v + 1);
        let off = matches!(s.mode, CoreMode::Idle | CoreMode::Cut);
        // Reported state vs the real one.
        if off {
            let since = *track.motors_off_since.get_or_insert(t);
            if s.state == SessionState::Flying && t.saturating_sub(since) > STATE_GRACE {
                self.violate(
                    t,
                    format!(
                        "{name} reported FLYING, motors off for {:.2} s",
                        (t - since).as_secs_f64()
                    ),
                );
                track.motors_off_since = Some(t);
            }
        } else {
            track.motors_off_since = None;
        }
        // No re-arm after a cut in the air.
        if off && !s.grounded && matches!(track.mode, CoreMode::Fly | CoreMode::Fallback) {
            track.cut_in_air = true;
        }
        if track.cut_in_air && s.mode == CoreMode::Fly {
            self.violate(
                t,
                format!("{name} flies again after a cut without a new takeoff"),
            );
            track.cut_in_air = false;
        }
        // Touchdown speed: the descent speed just before the contact. The contact is the
        // floor reached, not only the sim's `grounded`: a vehicle that hits the floor with
        // its thrust above its weight is put back on it still airborne (`sim::ground`), so
        // `grounded` comes later, at rest (seed 13: a 0.64 m/s impact at full thrust after a
        // battery sag, `grounded` 70 ms later at 0.02 m/s).
        let on_floor = s.grounded || s.pos[2] <= FLOOR_CONTACT_M;
        if on_floor && !track.grounded {
            let v_down = -track.last_vz;
            if v_down > TOUCHDOWN_MAX_MPS {
                let what = format!("{name} touched down at {v_down:.2} m/s");
                let excuse = if self.reboot_free_fall(t, v, track.motors_off_since) {
                    Some("after its reboot")
                } else if track.falling_unable_to_hover && !s.can_hover {
                    Some("unable to hover: full command short of its weight since it passed the limit")
                } else {
                    None
                };
                if let Some(why) = excuse {
                    if self.free_falls.len() < MAX_VIOLATIONS {
                        self.free_falls
                            .push(format!("at {:.2} s: {what} {why}", t.as_secs_f64()));
                    }
                } else {
                    self.violate(t, what);
                }
            }
        }
        // Geofence.
        let out = s
            .pos
            .iter()
            .zip(self.fence.min_m.iter().zip(&self.fence.max_m))
            .map(|(c, (lo, hi))| (lo - c).max(c - hi))
            .fold(f64::MIN, f64::max);
        if out > GEOFENCE_MARGIN_M {
            let what = |worst: f64| format!("{name} {worst:.2} m outside the geofence");
            match track.outside {
                None => {
                    let kept = self.violations.len();
                    self.violate(t, what(out));
                    let kept = (self.violations.len() > kept).then_some(kept);
                    track.outside = Some((kept, out));
                }
                Some((kept, worst)) if out > worst => {
                    if let Some(v) = kept.and_then(|i| self.violations.get_mut(i)) {
                        v.what = what(out);
                    }
                    track.outside = Some((kept, out));
                }
                Some(_) => {}
            }
        } else {
            track.outside = None;
        }
        track.falling_unable_to_hover =
            !s.can_hover && (-s.vz <= TOUCHDOWN_MAX_MPS || track.falling_unable_to_hover);
        track.grounded = on_floor;
        track.last_vz = s.vz;
        track.mode = s.mode;
        if let Some(slot) = self.tracks.get_mut(v) {
            *slot = track;
        }
    }

    fn check_faults(&mut self, t: Duration, samples: &[Option<Sample>]) {
        let reboots: Vec<(Duration, Vec<usize>)> = self
            .watches
            .iter()
            .filter(|w| w.kind == FaultKind::Reboot)
            .map(|w| (w.at, w.vehicles.clone()))
            .collect();
        let outages: Vec<(Duration, Duration, FaultKind, Vec<usize>)> = self
            .watches
            .iter()
            .filter(|w| matches!(w.kind, FaultKind::DongleUnplug | FaultKind::UsbError))
            .map(|w| (w.at, w.end, w.kind, w.vehicles.clone()))
            .collect();
        let mut late = Vec::new();
        for w in &mut self.watches {
            if t < w.at || w.to_safe.is_some() || w.reported {
                continue;
            }
            let all_safe = w.vehicles.iter().all(|v| {
                samples
                    .get(*v)
                    .copied()
                    .flatten()
                    .is_some_and(|s| is_safe_after(w.kind, &s))
            });
            let (bound, from_start) = safe_bound(w.kind);
            let deadline = if from_start { w.at } else { w.end } + bound;
            let kind = w.kind;
            let start = w.at;
            let due = |v: usize| {
                let d = deadline_for(deadline, v, &reboots);
                let d = if kind == FaultKind::ClientVanish {
                    vanish_deadline(start, d, v, &outages)
                } else {
                    d
                };
                t > d
            };
            if all_safe {
                w.to_safe = Some(t - w.at);
            } else if w.vehicles.iter().any(|v| {
                due(*v)
                    && !samples
                        .get(*v)
                        .copied()
                        .flatten()
                        .is_some_and(|s| is_safe_after(w.kind, &s))
            }) {
                w.reported = true;
                let unsafe_now: Vec<String> = w
                    .vehicles
                    .iter()
                    .filter_map(|v| {
                        let s = samples.get(*v).copied().flatten()?;
                        (due(*v) && !is_safe_after(w.kind, &s))
                            .then(|| format!("cf{} {:?}/{:?}", v + 1, s.state, s.mode))
                    })
                    .collect();
                late.push(format!(
                    "{} at {:.2} s: not safe {:.1} s after it ({})",
                    w.kind,
                    w.at.as_secs_f64(),
                    (deadline - w.at).as_secs_f64(),
                    unsafe_now.join(", ")
                ));
            }
        }
        for what in late {
            self.violate(t, what);
        }
    }

    /// The outcome: violations and each fault's time to safe.
    pub fn finish(mut self, t: Duration) -> Findings {
        if self.unmatched_overflow > 0 {
            self.violate(
                t,
                format!(
                    "the duplicate check lost track of {} routed copies",
                    self.unmatched_overflow
                ),
            );
        }
        let faults = self
            .watches
            .iter()
            .map(|w| FaultOutcome {
                kind: w.kind,
                at: w.at,
                to_safe: w.to_safe,
            })
            .collect();
        Findings {
            violations: self.violations,
            more: self.more,
            faults,
            free_falls: self.free_falls,
            routed: self.routed,
            matched: self.matched,
            unprotected_repeats: self.unprotected_repeats,
        }
    }
}

/// When vehicle `v` must be safe after a fault whose own deadline is `deadline`: then, unless
/// a reboot hit `v` at or before it and that reboot's own deadline ([`safe_bound`]) is later;
/// the latest such is `v`'s deadline then (module docs, "a reboot inside another fault's
/// bound").
fn deadline_for(deadline: Duration, v: usize, reboots: &[(Duration, Vec<usize>)]) -> Duration {
    let (bound, _) = safe_bound(FaultKind::Reboot);
    reboots
        .iter()
        .filter(|(at, hit)| *at <= deadline && hit.contains(&v))
        .map(|(at, _)| *at + bound)
        .fold(deadline, Duration::max)
}

/// When vehicle `v` must show a vanished client's end action whose own deadline is
/// `deadline` (the client went at `start`): then, unless a dongle unplug or USB error that hits
/// `v` overlaps the time from `start` to `deadline`, in which case not before that outage's
/// own deadline (its end plus its [`safe_bound`]), the latest such (module docs, "a client
/// that vanishes while its vehicles are out of reach").
fn vanish_deadline(
    start: Duration,
    deadline: Duration,
    v: usize,
    outages: &[(Duration, Duration, FaultKind, Vec<usize>)],
) -> Duration {
    outages
        .iter()
        .filter(|(at, end, _, hit)| *at <= deadline && *end >= start && hit.contains(&v))
        .map(|(_, end, kind, _)| *end + safe_bound(*kind).0)
        .fold(deadline, Duration::max)
}

/// The simulated vehicle every run flies (`radiod --sim`'s default `--profile`).
fn options_profile() -> sim::Profile {
    sim::params::THESIS_240MAH
}

/// The plan seed `seed` runs under with `cfs` Crazyflies.
pub fn plan(seed: u64, cfs: usize) -> FaultPlan {
    FaultPlan::random(seed, PLAN_MS, &CLASSES, cfs)
}

/// Panics on threads that run no seed (tokio's blocking pool: the recorder's writes, the TOC
/// cache) since the hook went in. A run counts those that happen while it runs, so with
/// seeds on several threads such a panic is counted by every seed running at the time.
static PANICS_ELSEWHERE: AtomicU64 = AtomicU64::new(0);

thread_local! {
    /// Panics on this thread since the hook went in: a seed's own tasks all run on its
    /// current-thread runtime, on the thread that runs the seed.
    static PANICS_HERE: std::cell::Cell<u64> = const { std::cell::Cell::new(0) };
    static RUNS_A_SEED: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

fn count_panics() {
    static HOOK: Once = Once::new();
    HOOK.call_once(|| {
        let previous = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            if RUNS_A_SEED.with(std::cell::Cell::get) {
                PANICS_HERE.with(|n| n.set(n.get() + 1));
            } else {
                PANICS_ELSEWHERE.fetch_add(1, Ordering::Relaxed);
            }
            previous(info);
        }));
    });
}

/// The panics a run has seen so far: its thread's and those elsewhere.
fn panics_seen() -> u64 {
    PANICS_HERE.with(std::cell::Cell::get) + PANICS_ELSEWHERE.load(Ordering::Relaxed)
}

/// Marks the current thread as running a seed until dropped.
struct SeedThread(bool);

impl SeedThread {
    fn enter() -> SeedThread {
        SeedThread(RUNS_A_SEED.with(|r| r.replace(true)))
    }
}

impl Drop for SeedThread {
    fn drop(&mut self) {
        RUNS_A_SEED.with(|r| r.set(self.0));
    }
}

/// Most ERROR lines the collector keeps per run (the rest are counted).
const MAX_ERROR_LINES: usize = 256;

#[derive(Debug, Default)]
struct ErrorLines {
    lines: Vec<(tokio::time::Instant, String)>,
    more: u64,
}

/// A tracing layer that keeps the ERROR events with tokio's time.
#[derive(Debug, Clone, Default)]
struct ErrorCollector(Arc<Mutex<ErrorLines>>);

struct Fields<'a>(&'a mut String);

impl tracing::field::Visit for Fields<'_> {
    fn record_debug(&mut self, field: &tracing::field::Field, value: &dyn core::fmt::Debug) {
        use core::fmt::Write;
        if !self.0.is_empty() {
            self.0.push(' ');
        }
        let _ = write!(self.0, "{}={value:?}", field.name());
    }
}

impl<S: tracing::Subscriber> tracing_subscriber::Layer<S> for ErrorCollector {
    fn on_event(
        &self,
        event: &tracing::Event<'_>,
        _ctx: tracing_subscriber::layer::Context<'_, S>,
    ) {
        if *event.metadata().level() != tracing::Level::ERROR {
            return;
        }
        let mut line = format!("{}: ", event.metadata().target());
        event.record(&mut Fields(&mut line));
        let mut e = self.0.lock().unwrap_or_else(PoisonError::into_inner);
        if e.lines.len() < MAX_ERROR_LINES {
            e.lines.push((tokio::time::Instant::now(), line));
        } else {
            e.more += 1;
        }
    }
}

/// One seeded run with `cfs` Crazyflies; recordings go under `dir`. `log` also prints the
/// run's log (an `EnvFilter` directive, e.g. `info`) to stderr.
pub async fn run_seed(seed: u64, cfs: usize, dir: &std::path::Path) -> SeedReport {
    run_seed_logged(seed, cfs, dir, None).await
}

/// [`run_seed`], with the run's log printed to stderr through `log` (an `EnvFilter`).
pub async fn run_seed_logged(
    seed: u64,
    cfs: usize,
    dir: &std::path::Path,
    log: Option<&str>,
) -> SeedReport {
    count_panics();
    let _seed_thread = SeedThread::enter();
    let panics_before = panics_seen();
    let errors = ErrorCollector::default();
    let print = log.map(|f| {
        tracing_subscriber::fmt::layer()
            .with_writer(std::io::stderr)
            .with_filter(tracing_subscriber::EnvFilter::new(f))
    });
    let subscriber = tracing_subscriber::registry()
        .with(errors.clone())
        .with(print);
    let _log = tracing::subscriber::set_default(subscriber);

    let plan = plan(seed, cfs);
    let mut report = SeedReport {
        seed,
        plan: plan.clone(),
        ..SeedReport::default()
    };
    let mut config = Config::sim(cfs);
    // Trimmed as `radiod --sim` trims its embedded config.
    let trim = crate::sim_fleet::hover_trim(&options_profile(), &sim::BatteryConfig::default());
    crate::sim_fleet::trim_takeoff(&mut config, trim);
    config.daemon.recording_dir = dir.join("rec");
    config.daemon.toc_cache_dir = Some(dir.join("toc"));
    let mut checker = Checker::new(&plan, cfs, config.geofence.clone());
    // Agent number → vehicle index (`cfK` is vehicle K-1).
    let agent_of: BTreeMap<u8, usize> = config
        .crazyflies
        .iter()
        .filter_map(|c| {
            let v = c
                .name
                .strip_prefix("cf")?
                .parse::<usize>()
                .ok()?
                .checked_sub(1)?;
            Some((c.agent?, v))
        })
        .collect();
    let mut options = DaemonOptions {
        record: true,
        ..DaemonOptions::default()
    };
    options.sim.seed = seed;
    options.sim.profile = options_profile();
    options.sim.dongle = SIM_DONGLE;
    // The vehicles range to a UWB node, as `radiod --sim` has them, so the localization
    // computation runs and its packets cross the network (and the duplicate check).
    let [x, y, z] = UWB_TARGET_M;
    options.sim.world.uwb = Some(sim::UwbConfig {
        target_position_ned_m: sim::Vec3::new(x, -y, -z),
        ..sim::UwbConfig::default()
    });
    options.sim.faults = plan.clone();
    let d = match Daemon::start(config, options, CancellationToken::new()).await {
        Ok(d) => Arc::new(d),
        Err(e) => {
            checker.violate(Duration::ZERO, format!("the daemon did not start: {e}"));
            report.take(checker.finish(Duration::ZERO));
            return report;
        }
    };
    let Some(world) = d.sim_world().cloned() else {
        checker.violate(
            Duration::ZERO,
            "the daemon has no simulated world".to_owned(),
        );
        report.take(checker.finish(Duration::ZERO));
        return report;
    };
    let epoch = lock(&world).epoch();
    let sim_now = || lock(&world).now();
    let mut trace = d.network().subscribe();

    let _ = d.wait_started(Duration::from_secs(30)).await;
    tokio::time::sleep(Duration::from_millis(200)).await;

    // The client: a lease on every Crazyflie, taken once they are up (the renewals run in
    // the check loop below), ended by its expiry if the client vanishes.
    let api = crate::server::Api::new(d.clone());
    let _expiry = api.spawn_expiry();
    let names: Vec<String> = d
        .fleet()
        .sessions()
        .into_iter()
        .map(|(n, _)| n.to_owned())
        .collect();
    let lease = api
        .leases
        .acquire(
            names,
            HOLDER.to_owned(),
            LEASE_TTL,
            Some(EndAction::Land),
            false,
        )
        .map(|(info, _)| info.lease_id);
    let vanish = plan
        .faults
        .iter()
        .filter(|f| f.fault.kind() == FaultKind::ClientVanish)
        .map(|f| Duration::from_nanos(f.at.as_nanos()))
        .min();
    let gone = |t: Duration| vanish.is_some_and(|v| t >= v);

    let takeoffs = Arc::new(Mutex::new(Vec::<usize>::new()));
    let scenario = {
        let d = d.clone();
        let takeoffs = takeoffs.clone();
        let world = world.clone();
        async move {
            let now = || lock(&world).now();
            if !gone(now()) {
                for (v, (_, h)) in d.fleet().sessions().into_iter().enumerate() {
                    if h.takeoff().await.is_ok() {
                        takeoffs
                            .lock()
                            .unwrap_or_else(PoisonError::into_inner)
                            .push(v);
                    }
                }
            }
            tokio::time::sleep(Duration::from_secs(12)).await;
            if !gone(now()) {
                for (_, h) in d.fleet().sessions() {
                    let sp = h.status().borrow().setpoint;
                    if let Some(sp) = sp {
                        let goal = [sp.pos_m[0] + 0.3, sp.pos_m[1], sp.pos_m[2]];
                        let _ = h.go_to(goal, 0.0).await;
                    }
                }
            }
            tokio::time::sleep(Duration::from_secs(8)).await;
            if !gone(now()) {
                for (_, h) in d.fleet().sessions() {
                    let _ = h.land().await;
                }
            }
            tokio::time::sleep(Duration::from_secs(10)).await;
        }
    };
    tokio::pin!(scenario);
    let mut tick = tokio::time::interval(CHECK_PERIOD);
    let mut renew = tokio::time::interval(LEASE_RENEW);
    let mut lease_lost = false;
    let mut next_hash = Duration::from_secs(1);
    loop {
        tokio::select! {
            // In this order when several are ready at once: a run replays only if its own
            // task's order is its seed's too (see `docs/faults.md`, determinism).
            biased;
            () = &mut scenario => break,
            _ = renew.tick() => {
                if let Ok(id) = &lease {
                    let t = sim_now();
                    if !gone(t) && api.leases.renew(id).is_err() && !lease_lost {
                        lease_lost = true;
                        checker.violate(t, "the runner's lease ended while it renewed it".to_owned());
                    }
                }
            }
            _ = tick.tick() => {
                for v in takeoffs.lock().unwrap_or_else(PoisonError::into_inner).drain(..) {
                    checker.takeoff(v);
                }
                sample(&d, &api.leases, &agent_of, &world, &mut trace, &mut checker);
                let w = lock(&world);
                while w.now() >= next_hash {
                    report.hash_trace.push(w.state_hash());
                    next_hash += Duration::from_secs(1);
                }
                drop(w);
                let lines = std::mem::take(
                    &mut errors.0.lock().unwrap_or_else(PoisonError::into_inner).lines,
                );
                for (at, line) in lines {
                    let t = at.saturating_duration_since(epoch);
                    checker.error_log(t, line);
                }
            }
        }
    }
    let end = sim_now();
    report.state_hash = lock(&world).state_hash();
    if lease.is_err() {
        checker.violate(end, "the runner got no lease".to_owned());
    }
    match d.stop().await {
        // Every file of it: a run longer than `split_after` has several.
        Some(info) => {
            for path in info.files() {
                if let Err(what) = read_back(&path) {
                    checker.violate(end, format!("the recording {}{what}", path.display()));
                }
            }
        }
        None => checker.violate(end, "no recording".to_owned()),
    }
    let more_errors = errors.0.lock().unwrap_or_else(PoisonError::into_inner).more;
    if more_errors > 0 {
        checker.violate(end, format!("{more_errors} more ERROR lines"));
    }
    let panics = panics_seen() - panics_before;
    if panics > 0 {
        checker.violate(end, format!("{panics} panic(s) in the daemon's tasks"));
    }
    report.take(checker.finish(end));
    report
}

/// One check: the computation packets routed and received since the last one, then every
/// vehicle's sample.
fn sample(
    d: &Daemon,
    leases: &crate::server::lease::Leases,
    agent_of: &BTreeMap<u8, usize>,
    world: &crate::sim_fleet::SharedWorld,
    trace: &mut tokio::sync::broadcast::Receiver<Arc<crate::network::ComputationTrace>>,
    checker: &mut Checker,
) {
    let sessions = d.fleet().sessions();
    loop {
        match trace.try_recv() {
            Ok(tr) => {
                for dst in &tr.packet.destination_agents {
                    if let Some(v) = agent_of.get(dst) {
                        checker.routed(*v, &tr.packet.payload);
                    }
                }
            }
            Err(tokio::sync::broadcast::error::TryRecvError::Lagged(n)) => {
                checker.unmatched_overflow += n;
            }
            Err(_) => break,
        }
    }
    let mut w = lock(world);
    let t = w.now();
    let n = checker.tracks.len();
    let mut samples = Vec::with_capacity(n);
    for v in 0..n {
        if let Ok(cf) = w.fleet_mut().crazyflie_mut(v) {
            let got: Vec<_> = cf.drain_computation_rx().collect();
            for p in got {
                checker.received(t, v, &p.payload, p.safelink);
            }
        }
        let name = format!("cf{}", v + 1);
        let status = sessions
            .iter()
            .find(|(n, _)| *n == name)
            .map(|(_, h)| h.status().borrow().clone());
        let (Some(status), Ok(truth), Ok(cf)) =
            (status, w.fleet().world().truth(v), w.fleet().crazyflie(v))
        else {
            samples.push(None);
            continue;
        };
        let sim_t = w.sim_now();
        let seen = !w.faults().mocap_cut(sim_t, v) && w.faults().mocap_garbage(sim_t, v).is_none();
        let p = truth.body.position_ned_m;
        let vel = truth.body.velocity_ned_m_s();
        let core = cf.core().log();
        let hover_command = w.fleet().world().hover_command(v);
        // What a diagnosis needs at each check (`--log radiod::chaos::trace=debug`).
        tracing::debug!(
            target: "radiod::chaos::trace",
            t_ms = t.as_millis() as u64,
            cf = %name,
            state = ?status.state,
            reason = status.reason.map(|r| r.to_string()).unwrap_or_default(),
            mode = ?core.mode,
            z_m = -p.z,
            vz_m_s = -vel.z,
            vbat_v = truth.battery_voltage_v,
            reported_vbat_v = status.battery_v.unwrap_or(f32::NAN),
            motors = ?core.motors,
            u_t = core.mixer_in[0],
            base_thrust = core.base_thrust,
            sp_z_m = -core.setpoint[2],
            grounded = truth.grounded,
            hover_command = ?hover_command.as_ref().ok().copied().flatten(),
            rotor_rad_s = ?truth.rotor_speed_rad_s.map(|r| r.round()),
            tilt_deg = {
                let (roll, pitch, _) = sim::QuatExt::to_euler(&truth.body.attitude);
                (roll.cos() * pitch.cos()).clamp(-1.0, 1.0).acos().to_degrees()
            },
        );
        samples.push(Some(Sample {
            state: status.state,
            mocap_stale: status.mocap_stale,
            tracked: seen && !status.mocap_stale && status.pose.is_some(),
            mode: core.mode,
            grounded: truth.grounded,
            pos: [p.x, -p.y, -p.z],
            vz: -vel.z,
            link_up: status.health.link_up,
            leased: leases.holder(&name) == HOLDER,
            can_hover: !matches!(hover_command, Ok(None)),
        }));
    }
    drop(w);
    checker.check(t, &samples);
}

/// The command that replays seed `seed` exactly (virtual time, the same report).
pub fn replay_command(seed: u64, cfs: usize) -> String {
    format!("cargo run --release -p radiod --example chaos -- --first {seed} --seeds 1 --cfs {cfs}")
}

/// The `radiod` command that injects seed `seed`'s faults into the same simulated fleet in
/// real time, for a client to fly by hand; its plan file is [`SeedReport::plan`] as TOML.
pub fn radiod_command(seed: u64, cfs: usize) -> String {
    format!(
        "radiod --sim {cfs} --seed {seed} --sim-dongle pa --uwb-target {},{},{} --fault-plan chaos-{seed}.toml",
        UWB_TARGET_M[0], UWB_TARGET_M[1], UWB_TARGET_M[2]
    )
}

/// Runs every seed of `seeds` on `jobs` worker threads (at least one, at most one per seed),
/// each seed on its own current-thread runtime with tokio's clock paused, its recordings in
/// a directory of its own under `dir` (removed after the run). `done` is called on the
/// calling thread once per seed, in the order of `seeds` whatever order they finish in, with
/// the run's wall time; the reports come back in that order too. A seed whose run panics
/// outside the daemon's tasks (the runner itself) gets a report with that as its one
/// violation.
///
/// Nothing a seed computes depends on the other seeds or on `jobs`: each has its own runtime,
/// world, daemon and checker (`tests/chaos.rs` checks that one and two jobs agree). The one
/// thing shared is the process's panic hook (see [`run_seed`]).
#[cfg(feature = "test-util")]
pub fn run_seeds(
    seeds: &[u64],
    cfs: usize,
    jobs: usize,
    dir: &std::path::Path,
    log: Option<&str>,
    mut done: impl FnMut(&SeedReport, Duration),
) -> Vec<SeedReport> {
    use std::sync::atomic::AtomicUsize;
    let jobs = jobs.clamp(1, seeds.len().max(1));
    let next = AtomicUsize::new(0);
    let mut reports: Vec<Option<SeedReport>> = vec![None; seeds.len()];
    std::thread::scope(|scope| {
        // At most one finished report per worker waits for the calling thread.
        let (tx, rx) = std::sync::mpsc::sync_channel(jobs);
        for k in 0..jobs {
            let tx = tx.clone();
            let next = &next;
            let worker = std::thread::Builder::new()
                .name(format!("chaos-{k}"))
                // The main thread's size: a debug build of the daemon's futures is deep.
                .stack_size(8 << 20)
                .spawn_scoped(scope, move || loop {
                    let i = next.fetch_add(1, Ordering::Relaxed);
                    let Some(&seed) = seeds.get(i) else { break };
                    let started = std::time::Instant::now();
                    let report = run_one(seed, cfs, &dir.join(format!("seed-{seed}")), log);
                    if tx.send((i, report, started.elapsed())).is_err() {
                        break;
                    }
                });
            if let Err(e) = worker {
                // Fewer workers: the others take the seeds.
                eprintln!("chaos: worker {k} not started: {e}");
            }
        }
        drop(tx);
        let mut waiting = BTreeMap::new();
        let mut emitted = 0;
        for (i, report, took) in rx {
            waiting.insert(i, (report, took));
            while let Some((report, took)) = waiting.remove(&emitted) {
                done(&report, took);
                if let Some(slot) = reports.get_mut(emitted) {
                    *slot = Some(report);
                }
                emitted += 1;
            }
        }
    });
    seeds
        .iter()
        .zip(reports)
        .map(|(&seed, r)| r.unwrap_or_else(|| panicked(seed, cfs, "no worker ran it".to_owned())))
        .collect()
}

/// One seed on its own paused current-thread runtime.
#[cfg(feature = "test-util")]
fn run_one(seed: u64, cfs: usize, dir: &std::path::Path, log: Option<&str>) -> SeedReport {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .start_paused(true)
        .build();
    let rt = match rt {
        Ok(rt) => rt,
        Err(e) => return panicked(seed, cfs, format!("no runtime: {e}")),
    };
    if let Err(e) = std::fs::create_dir_all(dir) {
        return panicked(seed, cfs, format!("{}: {e}", dir.display()));
    }
    let run = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        rt.block_on(run_seed_logged(seed, cfs, dir, log))
    }));
    drop(rt);
    let _ = std::fs::remove_dir_all(dir);
    run.unwrap_or_else(|p| {
        let what = p
            .downcast_ref::<&str>()
            .map(|s| (*s).to_owned())
            .or_else(|| p.downcast_ref::<String>().cloned())
            .unwrap_or_default();
        panicked(seed, cfs, format!("the run panicked: {what}"))
    })
}

/// The report of a seed that did not run to its end.
#[cfg(feature = "test-util")]
fn panicked(seed: u64, cfs: usize, what: String) -> SeedReport {
    SeedReport {
        seed,
        plan: plan(seed, cfs),
        violations: vec![Violation {
            t: Duration::ZERO,
            class: None,
            what,
        }],
        ..SeedReport::default()
    }
}

/// One fault class's figures over a set of runs.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ClassFigures {
    pub injected: u64,
    /// Violations counted under this class (the latest fault started before each).
    pub violations: u64,
    /// Faults after which a vehicle they hit was never safe within the bound.
    pub never_safe: u64,
    /// From a fault's start to every vehicle it hit being safe (nearest rank).
    pub to_safe_p50: Option<Duration>,
    pub to_safe_p99: Option<Duration>,
}

/// The figures of a set of runs, in the order of the reports given (the table of
/// `docs/BENCHMARKS.md`, "Chaos runner").
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Summary {
    pub seeds: u64,
    /// The seeds with any violation, in order.
    pub failed: Vec<u64>,
    pub classes: BTreeMap<FaultKind, ClassFigures>,
    /// Violations before any fault started, and those beyond [`MAX_VIOLATIONS`].
    pub unattributed: u64,
    pub computation_routed: u64,
    pub computation_matched: u64,
}

/// The nearest-rank quantile `q` of `sorted`.
fn quantile(sorted: &[Duration], q: f64) -> Option<Duration> {
    let last = sorted.len().checked_sub(1)?;
    let i = ((last as f64) * q).round() as usize;
    sorted.get(i.min(last)).copied()
}

impl Summary {
    pub fn of(reports: &[SeedReport]) -> Summary {
        let mut s = Summary::default();
        let mut to_safe: BTreeMap<FaultKind, Vec<Duration>> = BTreeMap::new();
        for r in reports {
            s.seeds += 1;
            if !r.passed() {
                s.failed.push(r.seed);
            }
            for f in &r.faults {
                let c = s.classes.entry(f.kind).or_default();
                c.injected += 1;
                match f.to_safe {
                    Some(d) => to_safe.entry(f.kind).or_default().push(d),
                    None => c.never_safe += 1,
                }
            }
            for v in &r.violations {
                match v.class {
                    Some(k) => s.classes.entry(k).or_default().violations += 1,
                    None => s.unattributed += 1,
                }
            }
            s.unattributed += r.more as u64;
            s.computation_routed += r.computation_routed;
            s.computation_matched += r.computation_matched;
        }
        for (k, mut d) in to_safe {
            d.sort();
            let c = s.classes.entry(k).or_default();
            c.to_safe_p50 = quantile(&d, 0.5);
            c.to_safe_p99 = quantile(&d, 0.99);
        }
        s
    }

    /// The per-class table in Markdown.
    pub fn to_markdown(&self) -> String {
        use core::fmt::Write;
        let ms =
            |d: Option<Duration>| d.map_or_else(|| "–".to_owned(), |d| d.as_millis().to_string());
        let mut t = String::from(
            "| fault class | injected | violations | never safe | to safe p50 (ms) | to safe p99 (ms) |\n\
             |---|---:|---:|---:|---:|---:|\n",
        );
        for (k, c) in &self.classes {
            let _ = writeln!(
                t,
                "| {k} | {} | {} | {} | {} | {} |",
                c.injected,
                c.violations,
                c.never_safe,
                ms(c.to_safe_p50),
                ms(c.to_safe_p99)
            );
        }
        if self.unattributed > 0 {
            let _ = writeln!(
                t,
                "| (before any fault, beyond a seed's first {MAX_VIOLATIONS}, or a panic) | – | {} | – | – | – |",
                self.unattributed
            );
        }
        t
    }

    /// The machine-readable form: these figures, and every failing seed of `reports` with its
    /// violations, plan and replay commands (`cfs` Crazyflies a run).
    pub fn to_json(&self, reports: &[SeedReport], cfs: usize) -> serde_json::Value {
        use serde_json::json;
        let ms = |d: Option<Duration>| d.map(|d| d.as_secs_f64() * 1e3);
        let classes: Vec<_> = self
            .classes
            .iter()
            .map(|(k, c)| {
                json!({
                    "class": k.to_string(),
                    "injected": c.injected,
                    "violations": c.violations,
                    "never_safe": c.never_safe,
                    "to_safe_p50_ms": ms(c.to_safe_p50),
                    "to_safe_p99_ms": ms(c.to_safe_p99),
                })
            })
            .collect();
        let failing: Vec<_> = reports
            .iter()
            .filter(|r| !r.passed())
            .map(|r| {
                let violations: Vec<_> = r
                    .violations
                    .iter()
                    .map(|v| {
                        json!({
                            "t_s": v.t.as_secs_f64(),
                            "class": v.class.map(|k| k.to_string()),
                            "what": v.what,
                        })
                    })
                    .collect();
                json!({
                    "seed": r.seed,
                    "violations": violations,
                    "more": r.more,
                    "plan": serde_json::to_value(&r.plan).unwrap_or(serde_json::Value::Null),
                    "plan_toml": r.plan.to_toml(),
                    "replay": replay_command(r.seed, cfs),
                    "radiod": radiod_command(r.seed, cfs),
                })
            })
            .collect();
        json!({
            "seeds": self.seeds,
            "cfs": cfs,
            "failed": self.failed.len(),
            "classes": classes,
            "unattributed": self.unattributed,
            "computation_routed": self.computation_routed,
            "computation_matched": self.computation_matched,
            "failing": failing,
        })
    }
}

/// Reads one recording file back with the `mcap` crate's reader: `Err` says what is wrong,
/// as the end of a sentence that starts with the file's name.
fn read_back(path: &std::path::Path) -> Result<(), String> {
    let bytes = std::fs::read(path).map_err(|e| format!(": {e}"))?;
    let stream =
        mcap::MessageStream::new(&bytes).map_err(|e| format!(" does not read back: {e}"))?;
    match stream.filter(Result::is_err).count() {
        0 => Ok(()),
        bad => Err(format!(" has {bad} unreadable records")),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fence() -> Geofence {
        Config::sim(1).geofence
    }

    fn flying() -> Sample {
        Sample {
            state: SessionState::Flying,
            mocap_stale: false,
            tracked: true,
            mode: CoreMode::Fly,
            grounded: false,
            pos: [0.0, 0.0, 0.5],
            vz: 0.0,
            link_up: true,
            leased: true,
            can_hover: true,
        }
    }

    fn ms(v: u64) -> Duration {
        Duration::from_millis(v)
    }

    fn whats(c: Checker) -> Vec<String> {
        c.finish(ms(0))
            .violations
            .into_iter()
            .map(|v| v.what)
            .collect()
    }

    fn no_faults() -> FaultPlan {
        FaultPlan { faults: Vec::new() }
    }

    #[test]
    fn a_clean_flight_breaks_nothing() {
        let mut c = Checker::new(&no_faults(), 1, fence());
        for i in 0..100 {
            c.check(ms(i * 10), &[Some(flying())]);
        }
        assert!(whats(c).is_empty());
    }

    #[test]
    fn flying_with_the_motors_off_is_caught_after_the_grace() {
        let mut c = Checker::new(&no_faults(), 1, fence());
        let off = Sample {
            mode: CoreMode::Cut,
            ..flying()
        };
        for i in 0..=60 {
            c.check(ms(i * 10), &[Some(off)]);
        }
        let w = whats(c);
        assert_eq!(w.len(), 1, "{w:?}");
        assert!(w[0].contains("reported FLYING, motors off"), "{w:?}");
    }

    #[test]
    fn a_re_arm_after_a_cut_is_caught_and_a_takeoff_allows_it() {
        let cut = Sample {
            mode: CoreMode::Cut,
            state: SessionState::Landed,
            ..flying()
        };
        let mut c = Checker::new(&no_faults(), 1, fence());
        c.check(ms(0), &[Some(flying())]);
        c.check(ms(10), &[Some(cut)]);
        c.check(ms(20), &[Some(flying())]);
        let w = whats(c);
        assert!(w[0].contains("flies again after a cut"), "{w:?}");

        let mut c = Checker::new(&no_faults(), 1, fence());
        c.check(ms(0), &[Some(flying())]);
        c.check(ms(10), &[Some(cut)]);
        c.takeoff(0);
        c.check(ms(20), &[Some(flying())]);
        assert!(whats(c).is_empty());
    }

    #[test]
    fn a_hard_touchdown_is_caught_and_a_soft_one_is_not() {
        for (vz, bad) in [(-1.2, true), (-0.3, false)] {
            let mut c = Checker::new(&no_faults(), 1, fence());
            let falling = Sample { vz, ..flying() };
            let down = Sample {
                grounded: true,
                mode: CoreMode::Idle,
                state: SessionState::Landed,
                vz: 0.0,
                ..flying()
            };
            c.check(ms(0), &[Some(falling)]);
            c.check(ms(10), &[Some(down)]);
            let w = whats(c);
            assert_eq!(!w.is_empty(), bad, "{vz}: {w:?}");
            if bad {
                assert!(w[0].contains("touched down at 1.20 m/s"), "{w:?}");
            }
        }
    }

    /// Seed 13: a vehicle at full thrust hits the floor and is held on it, still airborne in
    /// the sim (thrust above its weight); `grounded` follows at rest. The impact counts.
    #[test]
    fn a_hard_touchdown_under_thrust_is_caught_at_the_floor() {
        let mut c = Checker::new(&no_faults(), 1, fence());
        let falling = Sample {
            state: SessionState::Landing,
            vz: -0.64,
            pos: [0.0, 0.0, 0.02],
            ..flying()
        };
        let at_floor = Sample {
            vz: 0.004,
            pos: [0.0, 0.0, 0.0],
            ..falling
        };
        let at_rest = Sample {
            grounded: true,
            vz: -0.02,
            ..at_floor
        };
        c.check(ms(0), &[Some(falling)]);
        c.check(ms(10), &[Some(at_floor)]);
        c.check(ms(20), &[Some(at_rest)]);
        let w = whats(c);
        assert_eq!(w.len(), 1, "{w:?}");
        assert!(w[0].contains("touched down at 0.64 m/s"), "{w:?}");
    }

    /// A sag so deep that full command cannot carry the weight (seed 828: 2.15 V, all four
    /// motors at full command, 1.8 m/s² down) is a fall: excused when the vehicle could not
    /// hover at any check since it last sank at or under the limit, counted otherwise.
    #[test]
    fn a_fall_is_excused_only_when_full_command_was_short_of_the_weight_all_the_way() {
        let sinking = |vz: f64, can_hover: bool| Sample {
            state: SessionState::Landing,
            vz,
            pos: [0.0, 0.0, 0.2],
            can_hover,
            ..flying()
        };
        let down = |can_hover: bool| Sample {
            grounded: true,
            vz: 0.0,
            pos: [0.0, 0.0, 0.0],
            ..sinking(0.0, can_hover)
        };
        let run = |path: &[(f64, bool)], last: bool| {
            let mut c = Checker::new(&no_faults(), 1, fence());
            let mut t = 0;
            for &(vz, can_hover) in path {
                c.check(ms(t), &[Some(sinking(vz, can_hover))]);
                t += 10;
            }
            c.check(ms(t), &[Some(down(last))]);
            c.finish(ms(t))
        };
        // Unable to hover from before it passed 0.5 m/s to the floor: excused and listed.
        let f = run(
            &[(-0.3, false), (-0.5, false), (-0.9, false), (-1.3, false)],
            false,
        );
        assert!(f.violations.is_empty(), "{:?}", f.violations);
        assert_eq!(f.free_falls.len(), 1, "{:?}", f.free_falls);
        assert!(f.free_falls[0].contains("cf1 touched down at 1.30 m/s unable to hover"));
        // It could still hover when it passed 0.5 m/s: a controller could have held it.
        let f = run(
            &[(-0.3, true), (-0.6, true), (-0.9, false), (-1.3, false)],
            false,
        );
        assert!(f.free_falls.is_empty(), "{:?}", f.free_falls);
        assert_eq!(f.violations.len(), 1, "{:?}", f.violations);
        // The sag ended above the floor: hover was possible again, so the impact counts.
        let f = run(
            &[(-0.3, false), (-0.9, false), (-1.0, true), (-1.1, false)],
            false,
        );
        assert_eq!(f.violations.len(), 1, "{:?}", f.violations);
        // Unable to hover while slow, then only a hard touchdown with hover possible at it.
        let f = run(&[(-0.3, false), (-0.9, false)], true);
        assert_eq!(f.violations.len(), 1, "{:?}", f.violations);
    }

    /// An in-air reboot stops the motors at once: the fall that follows is excused (and listed),
    /// but only for the vehicle it hit, soon after it, and with the motors off all the way down.
    #[test]
    fn a_reboots_free_fall_is_excused_and_nothing_else_is() {
        let plan = FaultPlan {
            faults: vec![sim::fault::ScheduledFault::parse_spec("reboot:cf1@1s").unwrap()],
        };
        let falling = Sample {
            vz: -2.9,
            mode: CoreMode::Idle,
            ..flying()
        };
        let down = Sample {
            grounded: true,
            mode: CoreMode::Idle,
            state: SessionState::Landed,
            vz: 0.0,
            ..flying()
        };
        // cf1 falls from its reboot at 1 s to the floor at 1.3 s: excused and listed.
        let mut c = Checker::new(&plan, 2, fence());
        c.check(ms(990), &[Some(flying()), Some(flying())]);
        let mut t = 1000;
        while t < 1300 {
            c.check(ms(t), &[Some(falling), Some(flying())]);
            t += 10;
        }
        c.check(ms(1300), &[Some(down), Some(flying())]);
        let f = c.finish(ms(1300));
        assert!(f.violations.is_empty(), "{:?}", f.violations);
        assert_eq!(f.free_falls.len(), 1, "{:?}", f.free_falls);
        assert!(f.free_falls[0].contains("cf1 touched down at 2.90 m/s"));

        // cf2 was not rebooted: its hard touchdown counts.
        let mut c = Checker::new(&plan, 2, fence());
        c.check(ms(1000), &[Some(flying()), Some(falling)]);
        c.check(ms(1010), &[Some(flying()), Some(down)]);
        let w = whats(c);
        assert!(w.iter().any(|w| w.contains("cf2 touched down")), "{w:?}");

        // cf1's motors were running until 1.2 s (not the reboot's fall): it counts.
        let mut c = Checker::new(&plan, 2, fence());
        let spinning = Sample {
            vz: -2.9,
            ..flying()
        };
        c.check(ms(1000), &[Some(spinning), Some(flying())]);
        c.check(ms(1200), &[Some(falling), Some(flying())]);
        c.check(ms(1210), &[Some(down), Some(flying())]);
        let w = whats(c);
        assert!(w.iter().any(|w| w.contains("cf1 touched down")), "{w:?}");

        // Long after the reboot (a later flight): it counts.
        let mut c = Checker::new(&plan, 2, fence());
        c.check(ms(1000), &[Some(falling), Some(flying())]);
        c.check(ms(5000), &[Some(down), Some(flying())]);
        let w = whats(c);
        assert!(w.iter().any(|w| w.contains("cf1 touched down")), "{w:?}");
    }

    #[test]
    fn leaving_the_fence_beyond_the_margin_is_caught() {
        let f = fence();
        let mut c = Checker::new(&no_faults(), 1, f.clone());
        let out = Sample {
            pos: [f.max_m[0] + GEOFENCE_MARGIN_M + 0.05, 0.0, 0.5],
            ..flying()
        };
        c.check(ms(0), &[Some(out)]);
        // Further out, then back inside the margin: one excursion, one violation, at its worst.
        let further = Sample {
            pos: [f.max_m[0] + GEOFENCE_MARGIN_M + 0.25, 0.0, 0.5],
            ..flying()
        };
        c.check(ms(10), &[Some(further)]);
        c.check(ms(20), &[Some(out)]);
        c.check(ms(30), &[Some(flying())]);
        // A second excursion is a second violation.
        c.check(ms(40), &[Some(out)]);
        let w = whats(c);
        assert_eq!(w.len(), 2, "{w:?}");
        assert!(
            w[0].contains(&format!(
                "{:.2} m outside the geofence",
                GEOFENCE_MARGIN_M + 0.25
            )),
            "{w:?}"
        );
        assert!(
            w[1].contains(&format!(
                "{:.2} m outside the geofence",
                GEOFENCE_MARGIN_M + 0.05
            )),
            "{w:?}"
        );
    }

    #[test]
    fn a_vehicle_not_safe_within_its_fault_bound_is_caught_and_a_safe_one_is_timed() {
        let plan = FaultPlan {
            faults: vec![sim::fault::ScheduledFault::parse_spec("mocap-cut:cf1@1s+2s").unwrap()],
        };
        // Flying untracked while radiod does not know: never safe.
        let blind = Sample {
            tracked: false,
            ..flying()
        };
        let mut c = Checker::new(&plan, 1, fence());
        for i in 0..200 {
            c.check(ms(i * 10), &[Some(blind)]);
        }
        let f = c.finish(ms(2000));
        let (v, faults) = (f.violations, f.faults);
        assert_eq!(v.len(), 1, "{v:?}");
        assert!(v[0].what.contains("not safe"), "{v:?}");
        assert_eq!(v[0].class, Some(FaultKind::MocapCut));
        assert_eq!(faults[0].to_safe, None);

        // radiod notices 300 ms in and holds: safe, timed from the fault's start.
        let mut c = Checker::new(&plan, 1, fence());
        for i in 0..200 {
            let s = if i * 10 >= 1300 {
                Sample {
                    mocap_stale: true,
                    ..blind
                }
            } else {
                blind
            };
            c.check(ms(i * 10), &[Some(s)]);
        }
        let f = c.finish(ms(2000));
        let (v, faults) = (f.violations, f.faults);
        assert!(v.is_empty(), "{v:?}");
        assert_eq!(faults[0].to_safe, Some(ms(300)));
    }

    /// Seed 243: a reboot 185 ms into a mocap cut of both vehicles. The rebooted one falls
    /// with its motors off past the cut's 0.5 s (radiod still Landing from the cut): held to
    /// the reboot's bound, not the cut's; the other vehicle keeps the cut's.
    #[test]
    fn a_client_vanishing_while_the_dongle_is_out_is_held_to_the_unplugs_bound() {
        // Seed 806: the dongle out from 17.473 s to 19.430 s, the client gone at 18.105 s;
        // the vanish's own 1.5 s ended at 19.605 s, 175 ms after the dongle came back.
        let plan = FaultPlan {
            faults: vec![
                sim::fault::ScheduledFault::parse_spec("dongle-unplug@17473ms+1957ms").unwrap(),
                sim::fault::ScheduledFault::parse_spec("client-vanish@18105ms").unwrap(),
            ],
        };
        let lost = Sample {
            state: SessionState::Lost,
            mode: CoreMode::Fallback,
            link_up: false,
            tracked: false,
            ..flying()
        };
        let run = |landing_at: u64| {
            let mut c = Checker::new(&plan, 1, fence());
            for i in 1700..2500 {
                let t = i * 10;
                let leased = t < 19_105;
                let s = if t < 17_480 {
                    flying()
                } else if t < 19_440 {
                    lost
                } else if t < landing_at {
                    Sample {
                        state: SessionState::Initializing,
                        link_up: true,
                        ..lost
                    }
                } else {
                    Sample {
                        state: SessionState::Landing,
                        mode: CoreMode::Fly,
                        link_up: true,
                        tracked: true,
                        ..flying()
                    }
                };
                c.check(ms(t), &[Some(Sample { leased, ..s })]);
            }
            c.finish(ms(25_000))
        };
        // Landing 0.47 s after the dongle came back: no violation.
        let f = run(19_900);
        assert!(f.violations.is_empty(), "{:?}", f.violations);
        assert_eq!(f.faults[1].to_safe, Some(ms(19_900 - 18_105)));
        // Never landing after the dongle is back: caught at the unplug's deadline (its end plus
        // 4 s), as a client-vanish violation.
        let f = run(30_000);
        let v = &f.violations;
        assert!(
            v.iter()
                .any(|v| v.what.starts_with("client-vanish") && v.t == ms(23_440)),
            "{v:?}"
        );
    }

    #[test]
    fn a_client_vanishing_with_the_link_up_keeps_its_own_bound() {
        let plan = FaultPlan {
            faults: vec![
                sim::fault::ScheduledFault::parse_spec("dongle-unplug@12000ms+1000ms").unwrap(),
                sim::fault::ScheduledFault::parse_spec("client-vanish@18105ms").unwrap(),
            ],
        };
        let mut c = Checker::new(&plan, 1, fence());
        for i in 1800..2000 {
            let t = i * 10;
            c.check(
                ms(t),
                &[Some(Sample {
                    leased: t < 19_105,
                    ..flying()
                })],
            );
        }
        let f = c.finish(ms(20_000));
        assert!(
            f.violations
                .iter()
                .any(|v| v.what.starts_with("client-vanish") && v.t == ms(19_610)),
            "{:?}",
            f.violations
        );
    }

    #[test]
    fn a_reboot_inside_another_faults_bound_is_held_to_its_own() {
        let plan = FaultPlan {
            faults: vec![
                sim::fault::ScheduledFault::parse_spec("mocap-cut@13620ms+1460ms").unwrap(),
                sim::fault::ScheduledFault::parse_spec("reboot:cf1@13805ms").unwrap(),
            ],
        };
        let landing = Sample {
            state: SessionState::Landing,
            mocap_stale: true,
            tracked: false,
            ..flying()
        };
        let falling = Sample {
            mode: CoreMode::Idle,
            ..landing
        };
        let down = Sample {
            grounded: true,
            pos: [0.0, 0.0, 0.0],
            ..falling
        };
        let blind = Sample {
            tracked: false,
            ..flying()
        };
        let run = |cf1_down_at: u64, cf2: Sample| {
            let mut c = Checker::new(&plan, 2, fence());
            for i in 1300..1800 {
                let t = i * 10;
                // radiod lands both 200 ms into the cut; cf1 has rebooted by then.
                let cf1 = if t < 13_620 {
                    flying()
                } else if t < 13_810 {
                    blind
                } else if t < cf1_down_at {
                    falling
                } else {
                    down
                };
                let cf2 = if t < 13_620 {
                    flying()
                } else if t < 13_820 {
                    blind
                } else {
                    cf2
                };
                c.check(ms(t), &[Some(cf1), Some(cf2)]);
            }
            c.finish(ms(18_000))
        };
        // Down 0.57 s into the cut (its bound is 0.5 s), 0.38 s after the reboot: no violation.
        let f = run(14_190, landing);
        assert!(f.violations.is_empty(), "{:?}", f.violations);
        assert_eq!(f.faults[0].to_safe, Some(ms(570)));
        // cf2 flying blind with radiod unaware is caught at the cut's own deadline, and only
        // cf2 is named.
        let f = run(14_190, blind);
        let v = &f.violations;
        assert_eq!(v.len(), 1, "{v:?}");
        assert_eq!(v[0].t, ms(14_130));
        assert!(
            v[0].what.contains("mocap-cut") && v[0].what.contains("cf2"),
            "{v:?}"
        );
        assert!(!v[0].what.contains("cf1"), "{v:?}");
        // cf1 never down: caught once the reboot's own bound (2 s after it) has passed.
        let f = run(u64::MAX, landing);
        let v = &f.violations;
        assert_eq!(v.len(), 2, "{v:?}");
        assert!(v.iter().all(|v| v.t == ms(15_810)), "{v:?}");
        assert!(v.iter().any(|v| v.what.starts_with("mocap-cut")), "{v:?}");
        assert!(v.iter().any(|v| v.what.starts_with("reboot")), "{v:?}");
    }

    #[test]
    fn an_error_log_outside_every_fault_window_is_caught() {
        let plan = FaultPlan {
            faults: vec![
                sim::fault::ScheduledFault::parse_spec("usb-error@5s+1s,error=no-device").unwrap(),
            ],
        };
        let mut c = Checker::new(&plan, 1, fence());
        c.error_log(ms(5500), "radio: no device".to_owned());
        assert!(whats(c).is_empty());
        let mut c = Checker::new(&plan, 1, fence());
        c.error_log(ms(1000), "something broke".to_owned());
        let w = whats(c);
        assert!(w[0].contains("ERROR log outside any fault"), "{w:?}");
    }

    #[test]
    fn a_computation_packet_received_twice_is_caught() {
        let mut c = Checker::new(&no_faults(), 2, fence());
        c.routed(1, &[1, 0, 7]);
        c.received(ms(10), 1, &[1, 0, 7], true);
        assert_eq!(c.matched, 1);
        c.received(ms(20), 1, &[1, 0, 7], true);
        let w = whats(c);
        assert_eq!(w.len(), 1);
        assert!(
            w[0].contains("cf2 received a computation packet more often"),
            "{w:?}"
        );
    }

    #[test]
    fn a_rebooted_radio_chips_repeat_is_excused_and_listed_but_nothing_else() {
        // Seed 992: delivered at 16.626 s with Safelink on, the ack lost; cf2 rebooted at
        // 16.849 s and its radio chip, Safelink off, delivered each resend of that frame again.
        let mut c = Checker::new(&no_faults(), 2, fence());
        c.routed(1, &[1, 0, 7]);
        c.received(ms(10), 1, &[1, 0, 7], true);
        c.received(ms(300), 1, &[1, 0, 7], false);
        c.received(ms(350), 1, &[1, 0, 7], false);
        // Another vehicle, or a packet never routed, is not such a repeat.
        c.received(ms(360), 0, &[1, 0, 7], false);
        c.received(ms(370), 1, &[1, 0, 8], false);
        let f = c.finish(ms(1000));
        assert_eq!(
            f.unprotected_repeats.len(),
            2,
            "{:?}",
            f.unprotected_repeats
        );
        assert!(f.unprotected_repeats[0].contains("cf2 received a computation packet again"));
        assert_eq!(f.violations.len(), 2, "{:?}", f.violations);
        assert!(f.violations[0]
            .what
            .contains("cf1 received a computation packet more often"));
        assert!(f.violations[1]
            .what
            .contains("cf2 received a computation packet more often"));
        // With Safelink on, the same repeat is a duplicate (the test above).
    }

    #[test]
    fn safety_of_each_state() {
        assert!(is_safe(&flying()));
        assert!(!is_safe(&Sample {
            tracked: false,
            ..flying()
        }));
        assert!(is_safe(&Sample {
            tracked: false,
            mocap_stale: true,
            ..flying()
        }));
        assert!(is_safe(&Sample {
            state: SessionState::Landing,
            mode: CoreMode::Fallback,
            ..flying()
        }));
        assert!(!is_safe(&Sample {
            state: SessionState::Lost,
            ..flying()
        }));
        assert!(is_safe(&Sample {
            state: SessionState::Lost,
            grounded: true,
            mode: CoreMode::Cut,
            ..flying()
        }));
        assert!(!is_safe(&Sample {
            state: SessionState::Landed,
            ..flying()
        }));
        assert!(!is_safe(&Sample {
            link_up: false,
            ..flying()
        }));
        // A client gone: flying on is not its lease's end action, and neither is a landing
        // while the lease still holds (the client's own land, say).
        assert!(!is_safe_after(FaultKind::ClientVanish, &flying()));
        assert!(!is_safe_after(
            FaultKind::ClientVanish,
            &Sample {
                leased: false,
                ..flying()
            }
        ));
        assert!(!is_safe_after(
            FaultKind::ClientVanish,
            &Sample {
                state: SessionState::Landing,
                ..flying()
            }
        ));
        assert!(is_safe_after(
            FaultKind::ClientVanish,
            &Sample {
                state: SessionState::Landing,
                leased: false,
                ..flying()
            }
        ));
    }

    #[test]
    fn a_client_vanish_is_safe_only_once_its_lease_has_ended_and_the_land_is_under_way() {
        let plan = FaultPlan {
            faults: vec![sim::fault::ScheduledFault::parse_spec("client-vanish@1s").unwrap()],
        };
        // The lease runs out 0.8 s after the vanish; the land starts 50 ms later. Before the
        // lease ends the vehicle flies on, tracked and commanded: safe by `is_safe`, but not
        // what a vanished client's lease must lead to.
        let at = |i: u64| {
            let t = i * 10;
            match t {
                _ if t < 1800 => flying(),
                _ if t < 1850 => Sample {
                    leased: false,
                    ..flying()
                },
                _ => Sample {
                    state: SessionState::Landing,
                    leased: false,
                    ..flying()
                },
            }
        };
        let mut c = Checker::new(&plan, 1, fence());
        for i in 0..300 {
            c.check(ms(i * 10), &[Some(at(i))]);
        }
        let f = c.finish(ms(3000));
        let (v, faults) = (f.violations, f.faults);
        assert!(v.is_empty(), "{v:?}");
        assert_eq!(faults[0].to_safe, Some(ms(850)));

        // The lease never ends (or its land never comes): never safe, and a violation once
        // the class's bound has passed.
        let mut c = Checker::new(&plan, 1, fence());
        for i in 0..300 {
            c.check(ms(i * 10), &[Some(flying())]);
        }
        let f = c.finish(ms(3000));
        let (v, faults) = (f.violations, f.faults);
        assert_eq!(faults[0].to_safe, None);
        assert_eq!(v.len(), 1, "{v:?}");
        assert!(
            v[0].what.contains("client-vanish at 1.00 s: not safe"),
            "{v:?}"
        );
    }
}
