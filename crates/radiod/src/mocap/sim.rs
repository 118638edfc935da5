//! The simulated mocap source: the sim world's own motion-capture output, forwarded to the
//! schedulers as a real mocap task would forward NatNet frames.
//!
//! Every [`SimMocapConfig::period`] (10 ms, 100 Hz, by default) the task advances the shared
//! world to now, takes each tracked vehicle's latest mocap frame (the world's mocap model, so
//! its latency, noise and dropouts apply: a dropped frame simply isn't there, and nothing is
//! sent for that vehicle this round), converts it to the firmware frame and hands each radio
//! its CFs' positions in one `set_positions` call.
//!
//! # Frames
//! The sim world is NED (x forward, y right, z down), which is the thesis firmware's frame:
//! [`FrameMap::Identity`]. Stock firmware takes ENU (x forward, y left, z up):
//! [`FrameMap::NedToEnu`] is `(x, −y, −z)`, yaw negated.
//!
//! # Time
//! `t_mocap` is the frame's capture time on the scheduler's clock: the scheduler's `now`
//! minus the frame's age on the world's clock (the mocap latency, plus up to one period of
//! waiting in its slot), so the scheduler's mocap-to-air latency includes the camera latency
//! as it would with a real system.
//!
//! # Queues
//! None: one latest-wins slot per vehicle in the world, one in each scheduler's inbox.

use std::time::Duration;

use tokio_util::sync::CancellationToken;

use crate::scheduler::{CfId, Position, SchedulerHandle};
use crate::sim_fleet::world::{lock, SharedWorld};

/// How the frame's pose is mapped into the firmware's frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum FrameMap {
    /// NED stays NED (thesis firmware).
    #[default]
    Identity,
    /// NED to ENU (stock firmware).
    NedToEnu,
}

/// How the source runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SimMocapConfig {
    pub period: Duration,
    pub frame: FrameMap,
}

impl Default for SimMocapConfig {
    fn default() -> Self {
        SimMocapConfig {
            period: Duration::from_millis(10),
            frame: FrameMap::Identity,
        }
    }
}

/// One tracked body: the mocap name (the vehicle's name in the world: `cf1`..`cfN`), and the
/// scheduler (index into the handles) and CF it feeds.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct MocapTarget {
    pub body: String,
    pub scheduler: usize,
    pub cf: CfId,
}

/// Bad source configuration.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum SimMocapError {
    #[error("no vehicle named {0:?} in the simulated world")]
    UnknownBody(String),
    #[error("mocap target {body:?} names scheduler {scheduler}, but there are {count}")]
    UnknownScheduler {
        body: String,
        scheduler: usize,
        count: usize,
    },
    #[error("the mocap period must be at least 1 ms")]
    Period,
}

/// What the source did, returned when it stops.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct SimMocapStats {
    pub rounds: u64,
    pub positions: u64,
}

/// Start the source. Stops when `shutdown` is cancelled.
pub fn spawn(
    world: SharedWorld,
    handles: Vec<SchedulerHandle>,
    targets: Vec<MocapTarget>,
    config: SimMocapConfig,
    shutdown: CancellationToken,
) -> Result<tokio::task::JoinHandle<SimMocapStats>, SimMocapError> {
    if config.period < Duration::from_millis(1) {
        return Err(SimMocapError::Period);
    }
    // Resolve names once: (vehicle index, scheduler, cf).
    let mut map = Vec::with_capacity(targets.len());
    {
        let w = lock(&world);
        for t in targets {
            let v = w
                .fleet()
                .world()
                .vehicle_index(&t.body)
                .ok_or_else(|| SimMocapError::UnknownBody(t.body.clone()))?;
            if t.scheduler >= handles.len() {
                return Err(SimMocapError::UnknownScheduler {
                    body: t.body,
                    scheduler: t.scheduler,
                    count: handles.len(),
                });
            }
            map.push((v, t.scheduler, t.cf));
        }
    }
    Ok(tokio::spawn(run(world, handles, map, config, shutdown)))
}

async fn run(
    world: SharedWorld,
    handles: Vec<SchedulerHandle>,
    map: Vec<(usize, usize, CfId)>,
    config: SimMocapConfig,
    shutdown: CancellationToken,
) -> SimMocapStats {
    let mut stats = SimMocapStats::default();
    let mut interval = tokio::time::interval(config.period);
    interval.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    // Reused per round: one batch per scheduler.
    let mut batches: Vec<Vec<(CfId, Position)>> = vec![Vec::new(); handles.len()];
    loop {
        tokio::select! {
            () = shutdown.cancelled() => break,
            _ = interval.tick() => {}
        }
        stats.rounds += 1;
        {
            let mut w = lock(&world);
            let t = w.elapsed();
            let _ = w.advance_to(t);
            // Ages on the simulated clock itself (the resync lag is not part of any age).
            let sim_now = Duration::from_nanos(w.fleet().now().as_nanos());
            for &(v, s, cf) in &map {
                let Some(f) = w.take_mocap(v) else { continue };
                let Some(handle) = handles.get(s) else {
                    continue;
                };
                let captured = Duration::from_nanos(f.captured_at.as_nanos());
                let age = sim_now.saturating_sub(captured);
                let p = f.position_ned_m;
                let (x, y, z, yaw) = match config.frame {
                    FrameMap::Identity => (p.x, p.y, p.z, f.yaw_rad),
                    FrameMap::NedToEnu => (p.x, -p.y, -p.z, -f.yaw_rad),
                };
                if let Some(b) = batches.get_mut(s) {
                    b.push((
                        cf,
                        Position {
                            x: x as f32,
                            y: y as f32,
                            z: z as f32,
                            yaw: yaw as f32,
                            t_mocap: handle.now().saturating_sub(age),
                        },
                    ));
                }
            }
        }
        for (h, b) in handles.iter().zip(batches.iter_mut()) {
            if !b.is_empty() {
                stats.positions += b.len() as u64;
                h.set_positions(b);
                b.clear();
            }
        }
    }
    stats
}

/// One vehicle's frame for a [`spawn_frames`] consumer.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SimBodyFrame {
    /// Index into the `bodies` given to [`spawn_frames`].
    pub body: usize,
    pub frame: sim::MocapFrame,
    /// The frame's age on the simulated clock when it was taken (camera latency plus up to
    /// one period of waiting).
    pub age: Duration,
}

/// The source without a scheduler behind it: every `period`, the latest frame of each of
/// `bodies` (world vehicle names) goes to `sink`, in one call per round (bodies with no new
/// frame are left out). The daemon routes these through its sessions, which translate for
/// the local frame before the scheduler sees them.
pub fn spawn_frames(
    world: SharedWorld,
    bodies: &[String],
    period: Duration,
    mut sink: impl FnMut(&[SimBodyFrame]) + Send + 'static,
    shutdown: CancellationToken,
) -> Result<tokio::task::JoinHandle<SimMocapStats>, SimMocapError> {
    if period < Duration::from_millis(1) {
        return Err(SimMocapError::Period);
    }
    let vehicles = {
        let w = lock(&world);
        bodies
            .iter()
            .map(|b| {
                w.fleet()
                    .world()
                    .vehicle_index(b)
                    .ok_or_else(|| SimMocapError::UnknownBody(b.clone()))
            })
            .collect::<Result<Vec<_>, _>>()?
    };
    Ok(tokio::spawn(async move {
        let mut stats = SimMocapStats::default();
        let mut interval = tokio::time::interval(period);
        interval.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        let mut batch = Vec::with_capacity(vehicles.len());
        loop {
            tokio::select! {
                () = shutdown.cancelled() => break,
                _ = interval.tick() => {}
            }
            stats.rounds += 1;
            {
                let mut w = lock(&world);
                let t = w.elapsed();
                let _ = w.advance_to(t);
                let sim_now = Duration::from_nanos(w.fleet().now().as_nanos());
                for (body, &v) in vehicles.iter().enumerate() {
                    if let Some(frame) = w.take_mocap(v) {
                        let captured = Duration::from_nanos(frame.captured_at.as_nanos());
                        batch.push(SimBodyFrame {
                            body,
                            frame,
                            age: sim_now.saturating_sub(captured),
                        });
                    }
                }
            }
            if !batch.is_empty() {
                stats.positions += batch.len() as u64;
                sink(&batch);
                batch.clear();
            }
        }
        stats
    }))
}
