//! From mocap rigid bodies to sessions: the one place every pose source hands its frames to.
//!
//! A source (the simulated one, NatNet, VRPN) calls [`PoseRouter::route`] once per frame with
//! every body it saw, already in radiod's NED world frame. Each body is matched to a Crazyflie
//! by its `rigid_body` name (default: the Crazyflie's name); unknown bodies are counted and
//! ignored, and so is a body whose name comes twice (finite poses) in one frame: which of
//! them is the vehicle is not known, so that vehicle gets none from this frame (its
//! positions go stale, and its session handles them as such) and every other body's pose
//! is routed as usual. The pose goes to the session (latest wins: [`crate::fleet::SessionHandle::set_pose`])
//! and to the recording.
//!
//! # Queues
//! None of its own: the session's pose slot is a `watch`, the recorder's queue drops (and
//! counts) when full. `route` never waits.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

use super::recording::Recording;
use crate::fleet::Sessions;
use crate::mocap::{BodyPose, PoseSink};
use crate::record::event::Pose;
use crate::scheduler::Position;

/// Counters of [`PoseRouter`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct PoseStats {
    pub routed: u64,
    pub unknown_body: u64,
    pub not_finite: u64,
    /// Poses refused because their body's name came more than once in the frame.
    pub duplicate_body: u64,
}

#[derive(Debug, Default)]
struct Counters {
    routed: AtomicU64,
    unknown_body: AtomicU64,
    not_finite: AtomicU64,
    duplicate_body: AtomicU64,
}

/// Frames of at most this many bodies find a body's twins by a scan of the frame; larger
/// ones count the names first.
const SCAN_BODIES_MAX: usize = 16;

fn finite(b: &BodyPose) -> bool {
    b.position_ned_m.iter().all(|v| v.is_finite()) && b.yaw_rad.is_finite()
}

/// Cheap to clone; see the module docs.
#[derive(Debug, Clone)]
pub struct PoseRouter {
    fleet: Arc<Sessions>,
    recording: Recording,
    counters: Arc<Counters>,
}

impl PoseRouter {
    pub fn new(fleet: Arc<Sessions>, recording: Recording) -> PoseRouter {
        PoseRouter {
            fleet,
            recording,
            counters: Arc::default(),
        }
    }

    /// Hand one frame's bodies to their sessions and to the recording. Never waits.
    pub fn route(&self, frame: &[BodyPose]) {
        // A body's finite poses in this frame. A lab's frame holds a few bodies, where a
        // scan of the frame per body is cheapest; a simulated swarm's holds 1000, where that
        // scan was a million name comparisons per frame (docs/BENCHMARKS.md).
        let counts: Option<BTreeMap<&str, u32>> = (frame.len() > SCAN_BODIES_MAX).then(|| {
            let mut counts = BTreeMap::new();
            for o in frame.iter().filter(|o| finite(o)) {
                *counts.entry(o.body.as_str()).or_insert(0) += 1;
            }
            counts
        });
        for (i, b) in frame.iter().enumerate() {
            let Some(h) = self.fleet.by_body(&b.body) else {
                self.counters.unknown_body.fetch_add(1, Ordering::Relaxed);
                continue;
            };
            if !finite(b) {
                // A tracking glitch: flying on it would be worse than a stale pose.
                self.counters.not_finite.fetch_add(1, Ordering::Relaxed);
                continue;
            }
            let twin = match &counts {
                Some(c) => c.get(b.body.as_str()).is_some_and(|&n| n > 1),
                None => frame
                    .iter()
                    .enumerate()
                    .any(|(j, o)| j != i && o.body == b.body && finite(o)),
            };
            if twin {
                self.counters.duplicate_body.fetch_add(1, Ordering::Relaxed);
                continue;
            }
            let [x, y, z] = b.position_ned_m;
            let age = tokio::time::Instant::now().saturating_duration_since(b.captured);
            h.set_pose(Position {
                x,
                y,
                z,
                yaw: b.yaw_rad,
                t_mocap: h.scheduler().now().saturating_sub(age),
            });
            self.counters.routed.fetch_add(1, Ordering::Relaxed);
            let [qx, qy, qz, qw] = b.quaternion;
            self.recording.record(Pose {
                cf: h.name().to_owned(),
                position_m: [f64::from(x), f64::from(y), f64::from(z)],
                orientation: [f64::from(qx), f64::from(qy), f64::from(qz), f64::from(qw)],
            });
        }
    }

    pub fn stats(&self) -> PoseStats {
        PoseStats {
            routed: self.counters.routed.load(Ordering::Relaxed),
            unknown_body: self.counters.unknown_body.load(Ordering::Relaxed),
            not_finite: self.counters.not_finite.load(Ordering::Relaxed),
            duplicate_body: self.counters.duplicate_body.load(Ordering::Relaxed),
        }
    }
}

impl PoseSink for PoseRouter {
    fn poses(&self, frame: &[BodyPose]) {
        self.route(frame);
    }
}
