//! The chaos runner's core (feature `sim`): one seeded run of the whole daemon over the
//! simulated air under a random fault plan (`sim::fault::FaultPlan::random`), with the safety
//! invariants checked every [`CHECK_PERIOD`] of the run.
//!
//! The caller owns the runtime: `examples/chaos.rs` (`cargo run --release -p radiod --example
//! chaos -- --seeds N`) and the seed-set test run it on a current-thread runtime with tokio's
//! clock paused, so a run is virtual time and the same seed replays the same run.
//!
//! The scenario: every Crazyflie takes off, goes 0.3 m forward, hovers, lands; recording on.
//! The invariants (each violation is reported with the vehicle and the time):
//! - reported state is the vehicle's real one: never FLYING while its core has the motors off
//!   (idle or cut) for longer than [`STATE_GRACE`];
//! - no re-arm after a cut: a core that cut its motors in the air never flies again without a
//!   new takeoff from the runner;
//! - no touchdown faster than [`TOUCHDOWN_MAX_MPS`] (the runner never sends an emergency stop);
//! - no vehicle outside the geofence by more than [`GEOFENCE_MARGIN_M`];
//! - the recording reads back with the `mcap` crate's reader.
//!
//! Not checked yet: computation packets delivered twice (the scenario runs no computation),
//! and a gRPC client vanishing with a lease (the runner drives sessions in process, with no
//! gRPC client); `client-vanish` is not among the drawn classes.

use std::time::Duration;

use sim::crazyflie::CoreMode;
use sim::fault::{FaultKind, FaultPlan};
use tokio_util::sync::CancellationToken;

use crate::config::Config;
use crate::daemon::{Daemon, DaemonOptions};
use crate::fleet::SessionState;
use crate::sim_fleet::world::lock;

/// How often the invariants are checked (virtual time).
pub const CHECK_PERIOD: Duration = Duration::from_millis(10);
/// How long radiod may report FLYING after the motors stopped before it is a violation.
pub const STATE_GRACE: Duration = Duration::from_millis(500);
/// The fastest allowed touchdown (m/s).
pub const TOUCHDOWN_MAX_MPS: f64 = 0.5;
/// How far outside the geofence a vehicle may be (m).
pub const GEOFENCE_MARGIN_M: f64 = 0.3;
/// The plan covers this much of the run (ms).
pub const PLAN_MS: u64 = 30_000;
/// Most violations kept per run (the rest are counted).
pub const MAX_VIOLATIONS: usize = 64;

/// The fault classes a run draws from (all but the client-side one).
pub const CLASSES: [FaultKind; 7] = [
    FaultKind::MocapCut,
    FaultKind::MocapGarbage,
    FaultKind::RadioLoss,
    FaultKind::DongleUnplug,
    FaultKind::UsbError,
    FaultKind::Reboot,
    FaultKind::BatterySag,
];

/// One run's outcome.
#[derive(Debug, Clone)]
pub struct SeedReport {
    pub seed: u64,
    pub plan: FaultPlan,
    pub violations: Vec<String>,
    /// Violations beyond [`MAX_VIOLATIONS`].
    pub more: usize,
}

impl SeedReport {
    pub fn passed(&self) -> bool {
        self.violations.is_empty()
    }

    fn violate(&mut self, what: String) {
        if self.violations.len() < MAX_VIOLATIONS {
            self.violations.push(what);
        } else {
            self.more += 1;
        }
    }
}

#[derive(Debug, Clone, Copy, Default)]
struct Track {
    motors_off_since: Option<Duration>,
    cut_in_air: bool,
    last_z_up: Option<f64>,
    grounded: bool,
    mode: CoreMode,
}

/// The plan seed `seed` runs under with `cfs` Crazyflies.
pub fn plan(seed: u64, cfs: usize) -> FaultPlan {
    FaultPlan::random(seed, PLAN_MS, &CLASSES, cfs)
}

/// One seeded run with `cfs` Crazyflies; recordings go under `dir`.
pub async fn run_seed(seed: u64, cfs: usize, dir: &std::path::Path) -> SeedReport {
    let plan = plan(seed, cfs);
    let mut report = SeedReport {
        seed,
        plan: plan.clone(),
        violations: Vec::new(),
        more: 0,
    };
    let mut config = Config::sim(cfs);
    config.daemon.recording_dir = dir.join("rec");
    config.daemon.toc_cache_dir = Some(dir.join("toc"));
    let fence = config.geofence.clone();
    let mut options = DaemonOptions {
        record: true,
        ..DaemonOptions::default()
    };
    options.sim.seed = seed;
    options.sim.faults = plan;
    let d = match Daemon::start(config, options, CancellationToken::new()).await {
        Ok(d) => d,
        Err(e) => {
            report.violate(format!("the daemon did not start: {e}"));
            return report;
        }
    };
    let _ = d.wait_started(Duration::from_secs(30)).await;
    tokio::time::sleep(Duration::from_millis(200)).await;

    let start = tokio::time::Instant::now();
    let mut tracks = vec![Track::default(); cfs];
    let scenario = async {
        for (_, h) in d.fleet().sessions() {
            let _ = h.takeoff().await;
        }
        tokio::time::sleep(Duration::from_secs(12)).await;
        for (_, h) in d.fleet().sessions() {
            if let Some(sp) = h.status().borrow().setpoint {
                let goal = [sp.pos_m[0] + 0.3, sp.pos_m[1], sp.pos_m[2]];
                let _ = h.go_to(goal, 0.0).await;
            }
        }
        tokio::time::sleep(Duration::from_secs(8)).await;
        for (_, h) in d.fleet().sessions() {
            let _ = h.land().await;
        }
        tokio::time::sleep(Duration::from_secs(10)).await;
    };
    tokio::pin!(scenario);
    let mut tick = tokio::time::interval(CHECK_PERIOD);
    loop {
        tokio::select! {
            () = &mut scenario => break,
            _ = tick.tick() => check(&d, start.elapsed(), &fence, &mut tracks, &mut report),
        }
    }
    match d.stop().await {
        Some(info) => match std::fs::read(&info.path) {
            Ok(bytes) => match mcap::MessageStream::new(&bytes) {
                Ok(stream) => {
                    let bad = stream.filter(Result::is_err).count();
                    if bad > 0 {
                        report.violate(format!("the recording has {bad} unreadable records"));
                    }
                }
                Err(e) => report.violate(format!("the recording does not read back: {e}")),
            },
            Err(e) => report.violate(format!("the recording {}: {e}", info.path.display())),
        },
        None => report.violate("no recording".to_owned()),
    }
    report
}

fn check(
    d: &Daemon,
    t: Duration,
    fence: &crate::config::Geofence,
    tracks: &mut [Track],
    report: &mut SeedReport,
) {
    let Some(world) = d.sim_world() else { return };
    let sessions = d.fleet().sessions();
    let w = lock(world);
    for (v, track) in tracks.iter_mut().enumerate() {
        let name = format!("cf{}", v + 1);
        let Some(state) = sessions
            .iter()
            .find(|(n, _)| *n == name)
            .map(|(_, h)| h.state())
        else {
            continue;
        };
        let (Ok(truth), Ok(cf)) = (w.fleet().world().truth(v), w.fleet().crazyflie(v)) else {
            continue;
        };
        let mode = cf.core().log().mode;
        let p = truth.body.position_ned_m;
        let (x, y, z_up) = (p.x, -p.y, -p.z);
        let off = matches!(mode, CoreMode::Idle | CoreMode::Cut);
        // Reported state vs the real one.
        if off {
            let since = *track.motors_off_since.get_or_insert(t);
            if state == SessionState::Flying && t.saturating_sub(since) > STATE_GRACE {
                report.violate(format!(
                    "{name} at {:.2} s: reported FLYING, motors off for {:.2} s",
                    t.as_secs_f64(),
                    (t - since).as_secs_f64()
                ));
                track.motors_off_since = Some(t);
            }
        } else {
            track.motors_off_since = None;
        }
        // No re-arm after a cut in the air.
        if off && !truth.grounded && matches!(track.mode, CoreMode::Fly | CoreMode::Fallback) {
            track.cut_in_air = true;
        }
        if track.cut_in_air && mode == CoreMode::Fly {
            report.violate(format!(
                "{name} at {:.2} s: flies again after a cut without a new takeoff",
                t.as_secs_f64()
            ));
            track.cut_in_air = false;
        }
        // Touchdown speed.
        if truth.grounded && !track.grounded {
            if let Some(z0) = track.last_z_up {
                let v_mps = (z0 - z_up) / CHECK_PERIOD.as_secs_f64();
                if v_mps > TOUCHDOWN_MAX_MPS {
                    report.violate(format!(
                        "{name} at {:.2} s: touched down at {v_mps:.2} m/s",
                        t.as_secs_f64()
                    ));
                }
            }
        }
        // Geofence.
        let out = [x, y, z_up]
            .iter()
            .zip(fence.min_m.iter().zip(&fence.max_m))
            .map(|(c, (lo, hi))| (lo - c).max(c - hi))
            .fold(f64::MIN, f64::max);
        if out > GEOFENCE_MARGIN_M {
            report.violate(format!(
                "{name} at {:.2} s: {out:.2} m outside the geofence",
                t.as_secs_f64()
            ));
        }
        track.grounded = truth.grounded;
        track.last_z_up = Some(z_up);
        track.mode = mode;
    }
}
