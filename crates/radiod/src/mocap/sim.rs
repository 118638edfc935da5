//! The simulated mocap source (feature `sim`): the sim world's own motion-capture output,
//! delivered to a [`PoseSink`] like the NatNet and VRPN sources deliver theirs.
//!
//! Every [`SimMocapConfig::period`] (10 ms, 100 Hz, by default) the task takes each tracked
//! vehicle's latest mocap frame from the world (the world's mocap model, so its latency, noise
//! and dropouts apply: a dropped frame simply isn't there, and that body is left out of this
//! round) and hands the round's poses to the sink in one [`PoseSink::poses`] call. In the
//! daemon the sink is the `PoseRouter`, so simulated poses reach the schedulers only through
//! the sessions (which apply the local frame), as every other source's do.
//!
//! # Frames
//! The sim world is NED (x forward, y right, z down), radiod's world frame: poses are passed on
//! unchanged, with no frame transform to configure.
//!
//! # Time
//! [`BodyPose::captured`] is the frame's capture time on tokio's clock: now minus the frame's
//! age on the world's clock (the mocap latency, plus up to one period of waiting in its slot),
//! so the latency a scheduler measures includes the camera latency, as with a real system.
//!
//! # Faults
//! A mocap cut (`sim::fault`) keeps the frames out of the world's slot, so a cut body is
//! simply not in the round. Garbage is applied here, where the body names are: NaN
//! positions, stale or out-of-order capture times (`Garbage::garble`), a wrong name, or a
//! second pose with the same name a metre away.
//!
//! # Queues
//! None: one latest-wins slot per vehicle in the world; the sink must not block.

use std::sync::Arc;
use std::time::Duration;

use tokio_util::sync::CancellationToken;

use super::{BodyPose, PoseSink};
use crate::sim_fleet::world::{lock, lock_async, SharedWorld};

/// How the source runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SimMocapConfig {
    pub period: Duration,
}

impl Default for SimMocapConfig {
    fn default() -> Self {
        SimMocapConfig {
            period: Duration::from_millis(10),
        }
    }
}

/// One tracked body: the vehicle's name in the world (`cf1`..`cfN`) and the rigid-body name
/// its poses carry (what the sink matches Crazyflies by).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SimBody {
    pub vehicle: String,
    pub body: String,
}

/// Bad source configuration.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum SimMocapError {
    #[error("no vehicle named {0:?} in the simulated world")]
    UnknownBody(String),
    #[error("the mocap period must be at least 1 ms")]
    Period,
}

/// What the source did, returned when it stops.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct SimMocapStats {
    pub rounds: u64,
    pub positions: u64,
}

/// Start the source over `world`, tracking `bodies`, delivering to `sink`. Stops when
/// `shutdown` is cancelled.
pub fn spawn(
    world: SharedWorld,
    bodies: &[SimBody],
    config: SimMocapConfig,
    sink: Arc<dyn PoseSink>,
    shutdown: CancellationToken,
) -> Result<tokio::task::JoinHandle<SimMocapStats>, SimMocapError> {
    if config.period < Duration::from_millis(1) {
        return Err(SimMocapError::Period);
    }
    // Resolve names once: (vehicle index, rigid-body name).
    let tracked = {
        let w = lock(&world);
        bodies
            .iter()
            .map(|b| {
                w.fleet()
                    .world()
                    .vehicle_index(&b.vehicle)
                    .map(|v| (v, b.body.clone()))
                    .ok_or_else(|| SimMocapError::UnknownBody(b.vehicle.clone()))
            })
            .collect::<Result<Vec<_>, _>>()?
    };
    Ok(tokio::spawn(run(world, tracked, config, sink, shutdown)))
}

async fn run(
    world: SharedWorld,
    tracked: Vec<(usize, String)>,
    config: SimMocapConfig,
    sink: Arc<dyn PoseSink>,
    shutdown: CancellationToken,
) -> SimMocapStats {
    let mut stats = SimMocapStats::default();
    let mut interval = tokio::time::interval(config.period);
    interval.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut batch = Vec::with_capacity(tracked.len() * 2);
    // Per tracked body, the capture time of its last frame (for out-of-order garbage).
    let mut previous: Vec<Option<sim::SimTime>> = vec![None; tracked.len()];
    loop {
        tokio::select! {
            () = shutdown.cancelled() => break,
            _ = interval.tick() => {}
        }
        stats.rounds += 1;
        {
            // The world's owner (`sim_fleet::SimFleetDriver`) steps it; the source only
            // takes the frames the steps produced. Waited for off the worker's thread: the
            // owner holds the lock while it steps (`sim_fleet::world`, "The lock").
            let mut w = lock_async(&world).await;
            let sim_now = Duration::from_nanos(w.fleet().now().as_nanos());
            let now = tokio::time::Instant::now();
            for ((v, body), prev) in tracked.iter().zip(previous.iter_mut()) {
                let Some(mut f) = w.take_mocap(*v) else {
                    continue;
                };
                let garbage = w.faults().mocap_garbage(w.sim_now(), *v);
                let mut name = body.clone();
                let mut twin = None;
                match garbage {
                    Some(sim::fault::Garbage::WrongName) => name = sim::fault::wrong_name(body),
                    Some(sim::fault::Garbage::DuplicateName) => {
                        twin = Some(sim::fault::duplicate_of(&f));
                    }
                    Some(g) => g.garble(&mut f, *prev),
                    None => {}
                }
                *prev = Some(f.captured_at);
                for f in std::iter::once(f).chain(twin) {
                    let captured_at = Duration::from_nanos(f.captured_at.as_nanos());
                    let age = sim_now.saturating_sub(captured_at);
                    let p = f.position_ned_m;
                    let q = f.attitude;
                    batch.push(BodyPose {
                        body: name.clone(),
                        position_ned_m: [p.x as f32, p.y as f32, p.z as f32],
                        quaternion: [q.i as f32, q.j as f32, q.k as f32, q.w as f32],
                        yaw_rad: f.yaw_rad as f32,
                        captured: now.checked_sub(age).unwrap_or(now),
                    });
                }
            }
        }
        if !batch.is_empty() {
            stats.positions += batch.len() as u64;
            sink.poses(&batch);
            batch.clear();
        }
    }
    stats
}
