//! [`SchedulerFeed`]: the sink [`SimFleet`](super::SimFleet) puts behind the simulated mocap
//! source, for scheduler-level runs that have no sessions (the localization experiment, this
//! module's flight tests).
//!
//! # Why it stays (and is not behind `test-util`)
//! Its users fly without sessions on purpose: the thesis's localization experiment
//! (`network::localization::run`, its example and test, under feature `sim` as a library
//! function, not a test double) measures the schedulers and the computation network, with no
//! client, lease or flight API in the loop; the doctor's and this module's tests do the same.
//! Routing them through sessions would put the whole fleet layer under a scheduler-level
//! experiment to apply a local frame these runs do not have. The scheduler bench does not use
//! it (it drives `radio::fake_air`). It is private to `sim_fleet`: nothing outside
//! `SimFleet::start` can build one, so no daemon path can reach the schedulers around the
//! sessions.
//!
//! The daemon never uses it: there every source, the simulated one included, feeds the
//! `PoseRouter`, and poses reach the schedulers only through the sessions, which apply the
//! local frame. A `SimFleet` has no sessions and no local frame (world and firmware frame are
//! the same NED, or ENU for stock firmware by [`FrameMap`]), so its feed goes to the
//! schedulers' latest-wins position slots directly, one `set_positions` call per scheduler per
//! mocap round.

use std::collections::BTreeMap;
use std::sync::Mutex;

use crate::mocap::{BodyPose, PoseSink};
use crate::scheduler::{CfId, Position, SchedulerHandle};

/// How a pose (NED) is mapped into the firmware's frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub(super) enum FrameMap {
    /// NED stays NED (thesis firmware).
    #[default]
    Identity,
    /// NED to ENU (stock firmware): `(x, −y, −z)`, yaw negated.
    NedToEnu,
}

/// Rigid body → (scheduler, CF); see the module docs.
#[derive(Debug)]
pub(super) struct SchedulerFeed {
    handles: Vec<SchedulerHandle>,
    /// Body name → (index into `handles`, CF).
    targets: BTreeMap<String, (usize, CfId)>,
    frame: FrameMap,
    /// One batch per scheduler, reused per round (the lock is never contended: one source).
    batches: Mutex<Vec<Vec<(CfId, Position)>>>,
}

impl SchedulerFeed {
    pub(super) fn new(
        handles: Vec<SchedulerHandle>,
        targets: BTreeMap<String, (usize, CfId)>,
        frame: FrameMap,
    ) -> SchedulerFeed {
        let batches = Mutex::new(vec![Vec::new(); handles.len()]);
        SchedulerFeed {
            handles,
            targets,
            frame,
            batches,
        }
    }
}

impl PoseSink for SchedulerFeed {
    fn poses(&self, frame: &[BodyPose]) {
        let mut batches = self
            .batches
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        let now = tokio::time::Instant::now();
        for p in frame {
            let Some(&(s, cf)) = self.targets.get(&p.body) else {
                continue;
            };
            let (Some(handle), Some(batch)) = (self.handles.get(s), batches.get_mut(s)) else {
                continue;
            };
            let [x, y, z] = p.position_ned_m;
            let (x, y, z, yaw) = match self.frame {
                FrameMap::Identity => (x, y, z, p.yaw_rad),
                FrameMap::NedToEnu => (x, -y, -z, -p.yaw_rad),
            };
            let age = now.saturating_duration_since(p.captured);
            batch.push((
                cf,
                Position {
                    x,
                    y,
                    z,
                    yaw,
                    t_mocap: handle.now().saturating_sub(age),
                },
            ));
        }
        for (h, b) in self.handles.iter().zip(batches.iter_mut()) {
            if !b.is_empty() {
                h.set_positions(b);
                b.clear();
            }
        }
    }
}
