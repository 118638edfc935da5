//! [`SimWorld`]: the one simulated fleet every simulated radio of a run shares, on tokio's clock.
//!
//! # One owner of time
//! The world's clock is tokio's, measured from the [`SimWorld`]'s creation (its `epoch`): the
//! same clock every simulated radio charges its air time on. One task owns the stepping, the
//! [`SimFleetDriver`]: every [`DRIVER_TICK`] (1 ms, the world's step) it advances the world to
//! the clock's now, so world and radios move together, as in a deterministic simulator where
//! one loop advances time and everything else only reads. Nothing else steps the world:
//! - a simulated radio's packet ([`super::FleetAir`]) meets the vehicle as the owner last left
//!   it, at most one tick (one physics step) before the radio's own time;
//! - the simulated mocap source only takes the frames the steps produced.
//!
//! Under `#[tokio::test(start_paused = true)]` this all runs in virtual time, and the run is a
//! function of the seed and the order of the calls, which tokio's paused clock makes
//! deterministic on a current-thread runtime. On a multi-threaded runtime (the daemon) the
//! owner is a thread of its own instead of a task ([`SimFleetDriver::spawn`]): stepping 1000
//! vehicles takes a large part of every millisecond, which on a runtime worker would leave the
//! schedulers, sessions and the gRPC server one worker fewer.
//!
//! # The lock
//! The owner holds the world's lock while it steps (up to `sim::MAX_STEPS_PER_CALL` steps at a
//! time), and a preempted owner holds it for as long as the OS leaves it off the CPU. A task
//! must never wait for it on a runtime worker's thread: with both workers blocked on it, the
//! whole runtime (every scheduler, session and the server) stops until the owner runs again.
//! That is what made `radiod --sim 1000` lose its links on a loaded machine. So its users on
//! the runtime (the simulated radios, the mocap source, the fault service) take it with
//! [`lock_async`], or wait with [`released`] before a short [`lock`]: every release of the
//! lock (the [`WorldGuard`]'s drop) wakes the tasks waiting for it. The blocking [`lock`] is
//! for the owner's thread, set-up, tests and one-off reads. In virtual time (current-thread tests) nobody
//! holds the lock across an `.await`, so a task never waits and the runs do not change.
//!
//! # Bounded catch-up
//! One tick steps at most [`MAX_CATCH_UP`] of simulated time, so the owner never holds the
//! world (and the radios waiting on its lock) for seconds of physics. If the clock is further
//! ahead than that (the runtime was starved, or a test jumped the clock by minutes), the world
//! steps the maximum, counts the tick in [`SimWorldStats::catch_ups`], and the next ticks step
//! the rest: simulated time never jumps (physics can't skip), and it never keeps an offset
//! from the radios' clock either; it is behind only until it has caught up.
//!
//! # Why the world is stepped here and not by `Fleet::step`
//! `Fleet::step` drains each vehicle's mocap frames from the world and hands them to the
//! vehicle. Here the ground station (radiod) is the mocap forwarder, as on the real system, so
//! the frames must reach radiod's mocap source instead: the world's own step is `Fleet::step`
//! with the frames also kept in a latest-wins slot per vehicle (the fleet is built with
//! `mocap_feed = false`, so the vehicle only takes the yaw from them, as the sim's own docs say).
//!
//! # Faults
//! The world holds the run's [`FaultInjector`] (`sim::fault`), on the world's clock: each step
//! first takes the faults that are due (a reboot power-cycles its vehicle's `Crazyflie`),
//! applies the battery sags, and keeps a cut vehicle's mocap frames out of its slot (the
//! vehicle is still flying, the cameras just do not see it). [`super::FleetAir`] asks it for
//! radio loss and USB faults, the mocap source for garbage. The same seed, plan and calls give
//! the same run.
//!
//! # Queues
//! One latest-wins mocap slot per vehicle (an unread frame is overwritten and counted in
//! [`SimWorldStats::mocap_superseded`]). The vehicles' own TX queues are the sim's, bounded at
//! `sim::crazyflie::TX_QUEUE_CAPACITY`. Nothing else here queues.
//!
//! # Who sets the core's setpoint
//! With thesis firmware the ground station drives port 12 channel 1 itself. The sim's
//! stock-input emulation yields to it (`sim::crazyflie::GROUND_SETPOINT_HOLD` after each ground
//! setpoint), so nothing here needs to filter setpoints.
//!
use std::collections::BTreeMap;
use std::ops::{Deref, DerefMut};
use std::sync::{Arc, Mutex, MutexGuard, PoisonError, TryLockError};
use std::time::Duration;

use crtp::uri::{Address, DataRate, RadioChannel};
use sim::crazyflie::Fleet;
use sim::fault::{FaultInjector, LossDirection};
use sim::{MocapFrame, WorldError};
use tokio_util::sync::CancellationToken;

/// Most simulated time one tick of the owner steps (see the module docs).
pub const MAX_CATCH_UP: Duration = Duration::from_secs(10);

/// Where one vehicle listens on the air.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct VehicleAir {
    pub address: Address,
    pub channel: RadioChannel,
    pub rate: DataRate,
}

/// Why [`SimWorld::advance_to`] did not reach its target.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum AdvanceError {
    /// More than [`MAX_CATCH_UP`] behind: stepped the maximum; the next call steps on.
    #[error("the simulated world is {behind:?} behind the clock; stepped {MAX_CATCH_UP:?}")]
    Behind { behind: Duration },
    /// The physics failed (a vehicle diverged); the world no longer steps.
    #[error("the simulated world stopped: {0}")]
    World(WorldError),
}

/// Counters of the shared world.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct SimWorldStats {
    pub steps: u64,
    /// Calls that hit the [`MAX_CATCH_UP`] bound and left the world behind the clock.
    pub catch_ups: u64,
    /// Mocap frames overwritten in their slot before the mocap source read them.
    pub mocap_superseded: u64,
    /// Uplinks nobody acked: unknown address, or wrong channel or rate.
    pub uplinks_unanswered: u64,
    /// Broadcast deliveries (packet × vehicle that heard it).
    pub broadcast_deliveries: u64,
    /// Faults that started (each once).
    pub faults_started: u64,
    /// Vehicles power-cycled by a reboot fault.
    pub reboots: u64,
    /// Mocap frames a cut kept from the mocap source.
    pub mocap_frames_cut: u64,
    /// Packets (uplinks, acks, broadcast deliveries) a radio-loss fault lost.
    pub packets_lost_to_faults: u64,
}

/// The shared simulated fleet (module docs). Use through [`SharedWorld`].
#[derive(Debug)]
pub struct SimWorld {
    fleet: Fleet,
    air: Vec<VehicleAir>,
    /// Vehicle by address (the lowest index where two share one, as a search of `air` finds).
    by_address: BTreeMap<Address, usize>,
    /// The vehicles listening on each channel and rate, in index order: who hears a
    /// broadcast. With these two, a radio's packet costs the world's lock a lookup, not a
    /// pass over every vehicle (1000 of them under `--sim 1000`, for each of the 57 radios'
    /// exchanges and broadcasts).
    by_air: BTreeMap<(RadioChannel, DataRate), Vec<usize>>,
    /// Latest-wins: one frame per vehicle; an unread frame is overwritten (counted).
    mocap: Vec<Option<MocapFrame>>,
    epoch: tokio::time::Instant,
    stats: SimWorldStats,
    failed: Option<WorldError>,
    faults: FaultInjector,
    /// Every vehicle's battery sag is 0 and no fault is held ([`SimWorld::apply_faults`]).
    sags_clear: bool,
}

/// What the radios, the driver and the mocap source hold (module docs, "The lock").
pub type SharedWorld = Arc<WorldCell>;

/// The world behind its lock, and the signal every release of that lock sends: a `std` mutex,
/// since no lock is held across an `.await` and every critical section is a bounded amount of
/// stepping; tokio's tasks wait for it with [`lock_async`], without holding their thread.
#[derive(Debug)]
pub struct WorldCell {
    world: Mutex<SimWorld>,
    released: tokio::sync::Notify,
}

/// The world, locked; the lock is let go, and then its waiters woken, when this is dropped.
#[derive(Debug)]
pub struct WorldGuard<'a> {
    // Fields drop in their order: the lock is free before `_wake` wakes anyone, so a woken
    // task's `try_lock` finds it free.
    guard: MutexGuard<'a, SimWorld>,
    _wake: WakeOnDrop<'a>,
}

#[derive(Debug)]
struct WakeOnDrop<'a>(&'a tokio::sync::Notify);

impl Drop for WakeOnDrop<'_> {
    fn drop(&mut self) {
        self.0.notify_waiters();
    }
}

impl Deref for WorldGuard<'_> {
    type Target = SimWorld;

    fn deref(&self) -> &SimWorld {
        &self.guard
    }
}

impl DerefMut for WorldGuard<'_> {
    fn deref_mut(&mut self) -> &mut SimWorld {
        &mut self.guard
    }
}

/// Lock, blocking the thread until the lock is free, and ignoring poison: a panic elsewhere
/// must not take the world down with it (the state is consistent between steps, which is the
/// only place a panic could not happen anyway). For the world's owner, set-up, and code off
/// tokio's workers; a task on the runtime uses [`lock_async`].
pub fn lock(world: &SharedWorld) -> WorldGuard<'_> {
    WorldGuard {
        guard: world.world.lock().unwrap_or_else(PoisonError::into_inner),
        _wake: WakeOnDrop(&world.released),
    }
}

/// Lock without holding the thread: while the lock is held (the owner stepping, or a preempted
/// owner mid-step), the task waits for the holder's release instead of blocking a runtime
/// worker, so the other tasks on that worker (schedulers, sessions, the server) run on.
pub async fn lock_async(world: &SharedWorld) -> WorldGuard<'_> {
    loop {
        if let Some(guard) = try_lock(world) {
            return guard;
        }
        released(world).await;
    }
}

/// The lock if it is free now.
fn try_lock(world: &SharedWorld) -> Option<WorldGuard<'_>> {
    let guard = match world.world.try_lock() {
        Ok(g) => g,
        Err(TryLockError::Poisoned(p)) => p.into_inner(),
        Err(TryLockError::WouldBlock) => return None,
    };
    Some(WorldGuard {
        guard,
        _wake: WakeOnDrop(&world.released),
    })
}

/// Whether somebody holds the lock now (a probe: if it is free, it is taken for an instant).
pub(super) fn held(world: &SharedWorld) -> bool {
    matches!(world.world.try_lock(), Err(TryLockError::WouldBlock))
}

/// Resolves at once if the lock is free, else at the holder's release (or a later one). For a
/// task about to take the lock with [`lock`]: that call then blocks only if somebody took the
/// lock in between, a window of a few instructions against the owner's 1 ms tick.
pub async fn released(world: &SharedWorld) {
    // Free (the usual case): nothing to register with.
    if !held(world) {
        return;
    }
    let notified = world.released.notified();
    let mut notified = std::pin::pin!(notified);
    notified.as_mut().enable();
    // Checked again once registered, so a release between the two checks is not missed.
    if held(world) {
        notified.await;
    }
}

impl SimWorld {
    /// `fleet` must have been built with `mocap_feed = false`; `air` says where each vehicle
    /// listens. The epoch is now.
    pub fn new(fleet: Fleet, air: Vec<VehicleAir>) -> SimWorld {
        let n = fleet.len();
        let names = (0..n)
            .map(|i| fleet.world().vehicle_name(i).unwrap_or_default().to_owned())
            .collect();
        let faults = FaultInjector::new(sim::fault::injector_seed(fleet.world().seed()), names);
        let mut by_address = BTreeMap::new();
        let mut by_air: BTreeMap<_, Vec<usize>> = BTreeMap::new();
        for (i, a) in air.iter().enumerate() {
            by_address.entry(a.address).or_insert(i);
            by_air.entry((a.channel, a.rate)).or_default().push(i);
        }
        SimWorld {
            faults,
            fleet,
            air,
            by_address,
            by_air,
            mocap: vec![None; n],
            epoch: tokio::time::Instant::now(),
            stats: SimWorldStats::default(),
            failed: None,
            sags_clear: false,
        }
    }

    pub fn into_shared(self) -> SharedWorld {
        Arc::new(WorldCell {
            world: Mutex::new(self),
            released: tokio::sync::Notify::new(),
        })
    }

    pub fn fleet(&self) -> &Fleet {
        &self.fleet
    }

    /// For tests and scenarios (placing vehicles, reading counters); stepping only through
    /// [`SimWorld::advance_to`], which only the owner ([`SimFleetDriver`]) calls in a run.
    pub fn fleet_mut(&mut self) -> &mut Fleet {
        &mut self.fleet
    }

    /// The run's faults (module docs).
    pub fn faults(&self) -> &FaultInjector {
        &self.faults
    }

    /// To inject, list and clear faults while the run goes on (`FaultService`, the flags).
    pub fn faults_mut(&mut self) -> &mut FaultInjector {
        &mut self.faults
    }

    /// The world's simulated time as `sim` counts it.
    pub fn sim_now(&self) -> sim::SimTime {
        self.fleet.now()
    }

    pub fn air(&self) -> &[VehicleAir] {
        &self.air
    }

    pub fn stats(&self) -> SimWorldStats {
        self.stats
    }

    /// The tokio instant simulated time 0 corresponds to.
    pub fn epoch(&self) -> tokio::time::Instant {
        self.epoch
    }

    /// Tokio's clock since the epoch.
    pub fn elapsed(&self) -> Duration {
        tokio::time::Instant::now().saturating_duration_since(self.epoch)
    }

    /// The world's simulated time since the epoch.
    pub fn now(&self) -> Duration {
        Duration::from_nanos(self.fleet.now().as_nanos())
    }

    /// The vehicle at `address`, if any.
    pub fn vehicle_at(&self, address: Address) -> Option<usize> {
        self.by_address.get(&address).copied()
    }

    /// A no-ack packet on `channel`/`rate`: delivered to every vehicle listening there that
    /// `reaches` lets it reach (asked in index order) and no radio-loss fault loses.
    pub(super) fn deliver_broadcast(
        &mut self,
        channel: RadioChannel,
        rate: DataRate,
        bytes: &[u8],
        reaches: &mut dyn FnMut(Address) -> bool,
    ) {
        let Some(listeners) = self.by_air.get(&(channel, rate)) else {
            return;
        };
        let t = self.fleet.now();
        for &i in listeners {
            let Some(a) = self.air.get(i) else {
                continue;
            };
            if !reaches(a.address) {
                continue;
            }
            if self.faults.drop_packet(t, i, LossDirection::Uplink) {
                self.stats.packets_lost_to_faults += 1;
                continue;
            }
            if let Ok(cf) = self.fleet.crazyflie_mut(i) {
                cf.broadcast(t, bytes);
            }
            self.stats.broadcast_deliveries += 1;
        }
    }

    /// The world's bit-exact state hash (`sim::World::state_hash`).
    pub fn state_hash(&self) -> u64 {
        self.fleet.world().state_hash()
    }

    /// The latest mocap frame of `index` not yet taken.
    pub fn take_mocap(&mut self, index: usize) -> Option<MocapFrame> {
        self.mocap.get_mut(index).and_then(Option::take)
    }

    /// Step until the world's time reaches `t` (tokio's clock since the epoch), at most
    /// [`MAX_CATCH_UP`] per call. Returns the number of steps. In a run only the owner calls
    /// this ([`SimFleetDriver`]); tests call it to step a world they hold.
    ///
    /// Several steps due at once (the owner's tick came late, or the world is catching up)
    /// are handed to the world's threads together, up to `sim::MAX_STEPS_PER_CALL` per
    /// hand-over, while no fault is held: nothing reaches a vehicle between them anyway (the
    /// radios wait for the lock), and the faults are what a step reads from outside. With a
    /// fault held, one step per hand-over, each applying the faults due.
    pub fn advance_to(&mut self, t: Duration) -> Result<u64, AdvanceError> {
        if let Some(e) = &self.failed {
            return Err(AdvanceError::World(e.clone()));
        }
        let dt = self.fleet.world().dt_ns().max(1);
        let target = u64::try_from(t.as_nanos()).unwrap_or(u64::MAX);
        let budget = u64::try_from(MAX_CATCH_UP.as_nanos()).unwrap_or(u64::MAX) / dt;
        let mut steps = 0;
        while self.fleet.now().as_nanos().saturating_add(dt) <= target {
            if steps >= budget {
                let behind = Duration::from_nanos(target - self.fleet.now().as_nanos());
                self.stats.catch_ups += 1;
                tracing::warn!(?behind, "simulated world is behind the clock; catching up");
                return Err(AdvanceError::Behind { behind });
            }
            let due = (target - self.fleet.now().as_nanos()) / dt;
            let n = if self.faults.is_empty() {
                due.min(budget - steps)
                    .clamp(1, u64::from(sim::MAX_STEPS_PER_CALL))
            } else {
                1
            };
            if let Err(e) = self.step_n(u32::try_from(n).unwrap_or(1)) {
                tracing::error!(error = %e, "simulated world stopped");
                self.failed = Some(e.clone());
                return Err(AdvanceError::World(e));
            }
            steps += n;
        }
        Ok(steps)
    }

    /// `Fleet::step_n_with_mocap` (the vehicles on the world's threads), with the mocap frames
    /// also kept for radiod's mocap source (module docs), in (step, vehicle) order after the
    /// steps. More than one step only while no fault is held ([`SimWorld::advance_to`]).
    fn step_n(&mut self, steps: u32) -> Result<(), WorldError> {
        self.apply_faults()?;
        let (faults, stats, mocap) = (&self.faults, &mut self.stats, &mut self.mocap);
        // `at` is the end of the step that delivered the frame (what `fleet.now()` read after
        // it when the world took one step per call).
        let stepped = self.fleet.step_n_with_mocap(steps, |at, i, frame| {
            if faults.mocap_cut(at, i) {
                stats.mocap_frames_cut += 1;
                return;
            }
            if let Some(slot) = mocap.get_mut(i) {
                if slot.replace(*frame).is_some() {
                    stats.mocap_superseded += 1;
                }
            }
        });
        self.stats.steps += u64::from(steps);
        stepped.map(|_| ())
    }

    /// The faults due at the start of a step: reboots, then every vehicle's battery sag.
    /// Without a fault held, once: the sags go to 0 (a fault just cleared or ended), and later
    /// steps skip the pass over every vehicle.
    fn apply_faults(&mut self) -> Result<(), WorldError> {
        if self.faults.is_empty() {
            if !self.sags_clear {
                for i in 0..self.fleet.len() {
                    self.fleet.world_mut().set_battery_fault_drop_v(i, 0.0)?;
                }
                self.sags_clear = true;
            }
            return Ok(());
        }
        self.sags_clear = false;
        let now = self.fleet.now();
        while let Some((id, f)) = self.faults.poll_due(now) {
            self.stats.faults_started += 1;
            tracing::info!(id, fault = %f.to_spec(), "simulated fault starts");
            if let sim::fault::Fault::Reboot { target } = &f.fault {
                if let Some(v) = self.faults.vehicle_of(target) {
                    self.fleet.crazyflie_mut(v)?.reboot(now);
                    self.stats.reboots += 1;
                }
            }
        }
        for i in 0..self.fleet.len() {
            let sag = self.faults.battery_sag_v(now, i);
            self.fleet.world_mut().set_battery_fault_drop_v(i, sag)?;
        }
        Ok(())
    }

    pub(super) fn note_fault_loss(&mut self) {
        self.stats.packets_lost_to_faults += 1;
    }

    pub(super) fn note_unanswered(&mut self) {
        self.stats.uplinks_unanswered += 1;
    }
}

/// The default owner tick: 1 ms of (virtual) time, the world's step, so a radio's packet meets
/// its vehicle at most one step before the radio's own time.
pub const DRIVER_TICK: Duration = Duration::from_millis(1);

/// The one owner of the world's time (module docs): steps it to the clock every tick.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SimFleetDriver {
    /// How often the world is advanced to tokio's now (at least 1 ms, the world's step).
    pub tick: Duration,
}

impl Default for SimFleetDriver {
    fn default() -> Self {
        SimFleetDriver { tick: DRIVER_TICK }
    }
}

impl SimFleetDriver {
    /// Runs the driver where it keeps up best: on a multi-threaded runtime (the daemon), on a
    /// thread of its own ([`SimFleetDriver::run_blocking`] on tokio's blocking pool), so that
    /// stepping a large world every millisecond never occupies a runtime worker that the
    /// schedulers, sessions and the gRPC server need; on a current-thread runtime (tests,
    /// whose paused clock only that flavour allows), as a task ([`SimFleetDriver::run`]), so
    /// that virtual time drives it.
    pub fn spawn(
        self,
        world: SharedWorld,
        shutdown: CancellationToken,
    ) -> tokio::task::JoinHandle<()> {
        match tokio::runtime::Handle::current().runtime_flavor() {
            tokio::runtime::RuntimeFlavor::CurrentThread => tokio::spawn(self.run(world, shutdown)),
            _ => tokio::task::spawn_blocking(move || self.run_blocking(&world, &shutdown)),
        }
    }

    /// Every `tick` of tokio's clock, advance the world to now, until `shutdown` is
    /// cancelled. A tick missed because the runtime was busy is not replayed (`Delay`): the
    /// next one catches the world up anyway (at most [`MAX_CATCH_UP`] per tick).
    pub async fn run(self, world: SharedWorld, shutdown: CancellationToken) {
        let mut interval = tokio::time::interval(self.tick.max(Duration::from_millis(1)));
        interval.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        loop {
            tokio::select! {
                () = shutdown.cancelled() => break,
                _ = interval.tick() => {
                    let mut w = lock(&world);
                    let t = w.elapsed();
                    // Errors are logged and counted where they happen; a world behind the clock
                    // steps on at the next tick; a stopped world stays stopped, and the driver
                    // keeps running so shutdown stays orderly.
                    let _ = w.advance_to(t);
                }
            }
        }
    }

    /// [`SimFleetDriver::run`] on the calling thread, blocking it, on the real clock (tokio's
    /// clock outside a paused runtime): every `tick`, advance the world to now, taking the
    /// lock for at most `sim::MAX_STEPS_PER_CALL` steps at a time so that the radios'
    /// exchanges get in between while the world catches up. A late tick is not replayed (the
    /// next one steps what is due). Until `shutdown` is cancelled (seen within a tick).
    ///
    /// How far the world lags the clock after a tick is logged (a warning at most every
    /// [`LAG_REPORT_EVERY`], while it is over [`LAG_REPORT_OVER`]): a world too large for the
    /// machine shows up as a growing lag. It also stops when nothing else holds the world
    /// any more (a runtime shut down without cancelling `shutdown` dropped everything else),
    /// since a blocking task would otherwise hold that runtime's shutdown up for ever.
    pub fn run_blocking(self, world: &SharedWorld, shutdown: &CancellationToken) {
        let tick = self.tick.max(Duration::from_millis(1));
        let mut next = std::time::Instant::now();
        let mut reported: Option<std::time::Instant> = None;
        while !shutdown.is_cancelled() && Arc::strong_count(world) > 1 {
            let lag = loop {
                let mut w = lock(world);
                let t = w.elapsed();
                let dt = Duration::from_nanos(w.fleet().world().dt_ns().max(1));
                let piece = w
                    .now()
                    .saturating_add(dt.saturating_mul(sim::MAX_STEPS_PER_CALL));
                // Errors are logged and counted where they happen (as in `run`); a stopped
                // world has no lag to report.
                let (stepped, lag) = match w.advance_to(t.min(piece)) {
                    Ok(n) => (n, t.saturating_sub(w.now())),
                    Err(AdvanceError::Behind { .. }) => (0, t.saturating_sub(w.now())),
                    Err(AdvanceError::World(_)) => (0, Duration::ZERO),
                };
                if stepped == 0 || lag < dt || shutdown.is_cancelled() {
                    break lag;
                }
                drop(w);
                // Let a radio waiting for the lock in before the next piece.
                std::thread::yield_now();
            };
            let now = std::time::Instant::now();
            if lag > LAG_REPORT_OVER && reported.is_none_or(|r| now - r >= LAG_REPORT_EVERY) {
                tracing::warn!(?lag, "simulated world lags the clock");
                reported = Some(now);
            }
            next += tick;
            match next.checked_duration_since(now) {
                Some(wait) if !wait.is_zero() => std::thread::sleep(wait),
                _ => next = now,
            }
        }
    }
}

/// [`SimFleetDriver::run_blocking`] warns of a lag over this...
pub const LAG_REPORT_OVER: Duration = Duration::from_millis(100);
/// ...at most this often.
pub const LAG_REPORT_EVERY: Duration = Duration::from_secs(5);
