//! From mocap rigid bodies to vehicle poses: naming, frame transform, yaw, rate and age.
//!
//! The frame transform is data, not code: a signed axis permutation matrix `M` and an offset
//! `t`, applied as `p' = M·p + t` to positions and as `R' = M·R·Mᵀ` to orientations (the same
//! physical attitude, with both the world and the body axes re-expressed). Presets cover the
//! common cases; a config file can spell out any other signed permutation.

use std::collections::{BTreeMap, VecDeque};
use std::time::Duration;

use crate::natnet::{Frame, ModelDef};
use crate::vrpn::TrackerUpdate;

/// Why a mapping input is refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MappingError {
    #[error("frame transform matrix must be a signed permutation (one ±1 per row and column)")]
    NotSignedPermutation,
    #[error("frame transform offset is not finite")]
    NonFiniteOffset,
    #[error("pose has a non-finite {0}")]
    NonFinite(&'static str),
    #[error("quaternion has zero length")]
    ZeroQuaternion,
    #[error("vehicle map is full ({max} bodies)")]
    TooManyBodies { max: usize },
}

/// A position and orientation. Quaternions are `[x, y, z, w]`, unit length.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    pub pos: [f64; 3],
    pub quat: [f64; 4],
}

impl Pose {
    /// Validates finiteness and normalises the quaternion (mocap streams f32 quaternions
    /// that are only approximately unit).
    pub fn new(pos: [f64; 3], quat: [f64; 4]) -> Result<Self, MappingError> {
        if !pos.iter().all(|v| v.is_finite()) {
            return Err(MappingError::NonFinite("position"));
        }
        if !quat.iter().all(|v| v.is_finite()) {
            return Err(MappingError::NonFinite("quaternion"));
        }
        let n = quat.iter().map(|v| v * v).sum::<f64>().sqrt();
        if n < 1e-9 {
            return Err(MappingError::ZeroQuaternion);
        }
        Ok(Self {
            pos,
            quat: quat.map(|v| v / n),
        })
    }

    /// Heading about the frame's z axis, radians in (-π, π] (ZYX Euler yaw).
    pub fn yaw(&self) -> f64 {
        yaw(self.quat)
    }
}

/// ZYX Euler yaw of quaternion `[x, y, z, w]`, radians.
pub fn yaw(q: [f64; 4]) -> f64 {
    let [x, y, z, w] = q;
    (2.0 * (w * z + x * y)).atan2(1.0 - 2.0 * (y * y + z * z))
}

/// A change of coordinate frame: signed axis permutation plus offset.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameTransform {
    matrix: [[f64; 3]; 3],
    offset: [f64; 3],
}

impl FrameTransform {
    /// Validates that `matrix` is a signed permutation (entries in {-1, 0, 1}, exactly one
    /// non-zero per row and per column) and that `offset` is finite.
    pub fn new(matrix: [[f64; 3]; 3], offset: [f64; 3]) -> Result<Self, MappingError> {
        let entry_ok = |v: f64| v == 0.0 || v == 1.0 || v == -1.0;
        let rows_ok = matrix.iter().all(|r| {
            r.iter().all(|&v| entry_ok(v)) && r.iter().filter(|&&v| v != 0.0).count() == 1
        });
        let cols_ok = (0..3).all(|c| {
            matrix
                .iter()
                .filter(|r| r.get(c).is_some_and(|&v| v != 0.0))
                .count()
                == 1
        });
        if !rows_ok || !cols_ok {
            return Err(MappingError::NotSignedPermutation);
        }
        if !offset.iter().all(|v| v.is_finite()) {
            return Err(MappingError::NonFiniteOffset);
        }
        Ok(Self { matrix, offset })
    }

    pub fn matrix(&self) -> [[f64; 3]; 3] {
        self.matrix
    }

    pub fn offset(&self) -> [f64; 3] {
        self.offset
    }

    /// No change.
    pub fn identity() -> Self {
        Self {
            matrix: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            offset: [0.0; 3],
        }
    }

    /// Mocap z-up (x forward/north, y left, z up) to NED (x north, y east, z down): a half
    /// turn about x, `(x, y, z) → (x, -y, -z)`.
    pub fn zup_to_ned() -> Self {
        Self {
            matrix: [[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]],
            offset: [0.0; 3],
        }
    }

    /// The thesis's appendix A, inconsistency 7: in the thesis's lab the vehicles' fronts
    /// faced the camera system's −y axis (z up), so the ground station's x PID ended up
    /// driving roll and its y PID pitch. Expressing camera coordinates in the vehicles' NED
    /// frame — x along the front (camera −y), y to the right (camera −x), z down (camera −z) —
    /// swaps x and y back, so x error drives pitch and y error drives roll again:
    /// `(x, y, z) → (-y, -x, -z)`.
    pub fn thesis_appendix_a() -> Self {
        Self {
            matrix: [[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]],
            offset: [0.0; 3],
        }
    }

    /// Looks a preset up by its config name.
    pub fn preset(name: &str) -> Option<Self> {
        match name {
            "identity" => Some(Self::identity()),
            "zup_to_ned" => Some(Self::zup_to_ned()),
            "thesis_appendix_a" => Some(Self::thesis_appendix_a()),
            _ => None,
        }
    }

    fn mul_vec(&self, v: [f64; 3]) -> [f64; 3] {
        self.matrix
            .map(|r| r.iter().zip(v.iter()).map(|(a, b)| a * b).sum())
    }

    /// Transforms a position.
    pub fn apply_position(&self, p: [f64; 3]) -> [f64; 3] {
        let m = self.mul_vec(p);
        [
            m[0] + self.offset[0],
            m[1] + self.offset[1],
            m[2] + self.offset[2],
        ]
    }

    /// Transforms an orientation: `R' = M R Mᵀ`. `M R Mᵀ` is a rotation even when `M` is a
    /// reflection, so any signed permutation is allowed.
    pub fn apply_quat(&self, q: [f64; 4]) -> [f64; 4] {
        let r = quat_to_matrix(q);
        let m = self.matrix;
        // (M R) Mᵀ: row i of M·R dotted with row j of M.
        let mr = m.map(|mrow| {
            let col = |c: usize| {
                r.iter()
                    .map(move |rrow| rrow.get(c).copied().unwrap_or(0.0))
            };
            [0, 1, 2].map(|c| mrow.iter().zip(col(c)).map(|(a, b)| a * b).sum::<f64>())
        });
        let out = mr.map(|mr_row| {
            m.map(|m_row| {
                mr_row
                    .iter()
                    .zip(m_row.iter())
                    .map(|(a, b)| a * b)
                    .sum::<f64>()
            })
        });
        matrix_to_quat(out)
    }

    pub fn apply(&self, pose: Pose) -> Pose {
        Pose {
            pos: self.apply_position(pose.pos),
            quat: self.apply_quat(pose.quat),
        }
    }
}

fn quat_to_matrix([x, y, z, w]: [f64; 4]) -> [[f64; 3]; 3] {
    [
        [
            1.0 - 2.0 * (y * y + z * z),
            2.0 * (x * y - w * z),
            2.0 * (x * z + w * y),
        ],
        [
            2.0 * (x * y + w * z),
            1.0 - 2.0 * (x * x + z * z),
            2.0 * (y * z - w * x),
        ],
        [
            2.0 * (x * z - w * y),
            2.0 * (y * z + w * x),
            1.0 - 2.0 * (x * x + y * y),
        ],
    ]
}

/// Rotation matrix to unit quaternion `[x, y, z, w]` with `w ≥ 0`, choosing the numerically
/// largest component first (Shepperd) so no branch divides by a near-zero value.
fn matrix_to_quat(m: [[f64; 3]; 3]) -> [f64; 4] {
    let [[m00, m01, m02], [m10, m11, m12], [m20, m21, m22]] = m;
    let trace = m00 + m11 + m22;
    let q = if trace > 0.0 {
        let s = (trace + 1.0).sqrt() * 2.0;
        [(m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s, 0.25 * s]
    } else if m00 > m11 && m00 > m22 {
        let s = (1.0 + m00 - m11 - m22).sqrt() * 2.0;
        [0.25 * s, (m01 + m10) / s, (m02 + m20) / s, (m21 - m12) / s]
    } else if m11 > m22 {
        let s = (1.0 + m11 - m00 - m22).sqrt() * 2.0;
        [(m01 + m10) / s, 0.25 * s, (m12 + m21) / s, (m02 - m20) / s]
    } else {
        let s = (1.0 + m22 - m00 - m11).sqrt() * 2.0;
        [(m02 + m20) / s, (m12 + m21) / s, 0.25 * s, (m10 - m01) / s]
    };
    if q[3] < 0.0 {
        q.map(|v| -v)
    } else {
        q
    }
}

/// A rigid body's pose under its mocap name.
#[derive(Debug, Clone, PartialEq)]
pub struct NamedPose {
    pub name: String,
    pub pose: Pose,
}

/// Tracked rigid bodies of a NatNet frame, named through the model definitions. Untracked
/// bodies, bodies without a description and bodies whose pose is invalid are left out.
pub fn natnet_poses(frame: &Frame, models: &ModelDef) -> Vec<NamedPose> {
    frame
        .rigid_bodies
        .iter()
        .filter(|rb| rb.tracking_valid())
        .filter_map(|rb| {
            let name = models.rigid_body_name(rb.id)?;
            let pose = Pose::new(rb.position.map(f64::from), rb.orientation.map(f64::from)).ok()?;
            Some(NamedPose {
                name: name.to_owned(),
                pose,
            })
        })
        .collect()
}

/// A VRPN tracker update as a named pose (sensor 0 is the rigid body itself).
pub fn vrpn_pose(update: &TrackerUpdate) -> Result<NamedPose, MappingError> {
    Ok(NamedPose {
        name: update.sender_name.clone(),
        pose: Pose::new(update.pos, update.quat)?,
    })
}

/// Rigid body name → vehicle, with the frame transform to apply. Bounded so a config (or a
/// server announcing thousands of bodies) cannot grow it without limit.
#[derive(Debug, Clone)]
pub struct VehicleMap<V> {
    by_name: BTreeMap<String, V>,
    transform: FrameTransform,
    max: usize,
}

impl<V: Clone> VehicleMap<V> {
    pub fn new(transform: FrameTransform, max: usize) -> Self {
        Self {
            by_name: BTreeMap::new(),
            transform,
            max,
        }
    }

    pub fn insert(&mut self, body: impl Into<String>, vehicle: V) -> Result<(), MappingError> {
        let body = body.into();
        if !self.by_name.contains_key(&body) && self.by_name.len() >= self.max {
            return Err(MappingError::TooManyBodies { max: self.max });
        }
        self.by_name.insert(body, vehicle);
        Ok(())
    }

    pub fn vehicle(&self, body: &str) -> Option<&V> {
        self.by_name.get(body)
    }

    /// The vehicle this pose belongs to and the pose in the vehicle frame; `None` for bodies
    /// no vehicle is mapped to.
    pub fn map(&self, named: &NamedPose) -> Option<(V, Pose)> {
        let v = self.by_name.get(&named.name)?.clone();
        Some((v, self.transform.apply(named.pose)))
    }
}

/// Per-body rate and age: fed `(now, frame)` for each frame the body appears in.
#[derive(Debug, Clone)]
pub struct RateMonitor {
    window: Duration,
    valid_at: VecDeque<Duration>,
    last_valid: Option<Duration>,
    last_frame: Option<i64>,
    max_samples: usize,
}

impl RateMonitor {
    /// Rate is measured over `window`; at most `max_samples` timestamps are kept (older ones
    /// are dropped, which caps the measurable rate at `max_samples / window`).
    pub fn new(window: Duration, max_samples: usize) -> Self {
        Self {
            window,
            valid_at: VecDeque::new(),
            last_valid: None,
            last_frame: None,
            max_samples: max_samples.max(1),
        }
    }

    /// Records that frame `frame_number` arrived at `now`, with the body tracked or not.
    /// A frame number seen already (duplicate or reordered datagram) is ignored.
    pub fn handle_frame(&mut self, now: Duration, frame_number: i64, tracking_valid: bool) {
        if self.last_frame.is_some_and(|f| frame_number <= f) {
            return;
        }
        self.last_frame = Some(frame_number);
        if !tracking_valid {
            return;
        }
        self.last_valid = Some(now);
        if self.valid_at.len() >= self.max_samples {
            self.valid_at.pop_front();
        }
        self.valid_at.push_back(now);
        self.expire(now);
    }

    fn expire(&mut self, now: Duration) {
        while self
            .valid_at
            .front()
            .is_some_and(|&t| now.saturating_sub(t) > self.window)
        {
            self.valid_at.pop_front();
        }
    }

    /// Valid samples per second over the window ending at `now`.
    pub fn rate_hz(&mut self, now: Duration) -> f64 {
        self.expire(now);
        let secs = self.window.as_secs_f64();
        if secs <= 0.0 {
            return 0.0;
        }
        self.valid_at.len() as f64 / secs
    }

    /// Time since the last valid sample; `None` before the first.
    pub fn age(&self, now: Duration) -> Option<Duration> {
        self.last_valid.map(|t| now.saturating_sub(t))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: [f64; 3], b: [f64; 3]) -> bool {
        a.iter().zip(b.iter()).all(|(x, y)| (x - y).abs() < 1e-9)
    }

    fn yaw_quat(yaw: f64) -> [f64; 4] {
        [0.0, 0.0, (yaw / 2.0).sin(), (yaw / 2.0).cos()]
    }

    #[test]
    fn presets_move_points() {
        let p = [1.0, 2.0, 3.0];
        assert!(close(FrameTransform::identity().apply_position(p), p));
        assert!(close(
            FrameTransform::zup_to_ned().apply_position(p),
            [1.0, -2.0, -3.0]
        ));
        assert!(close(
            FrameTransform::thesis_appendix_a().apply_position(p),
            [-2.0, -1.0, -3.0]
        ));
        let t = FrameTransform::new(FrameTransform::identity().matrix(), [0.5, 0.0, -1.0]).unwrap();
        assert!(close(t.apply_position(p), [1.5, 2.0, 2.0]));
    }

    #[test]
    fn rejects_non_permutations() {
        let m = [[1.0, 1.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
        assert_eq!(
            FrameTransform::new(m, [0.0; 3]),
            Err(MappingError::NotSignedPermutation)
        );
        let m = [[0.5, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
        assert!(FrameTransform::new(m, [0.0; 3]).is_err());
        assert!(
            FrameTransform::new(FrameTransform::identity().matrix(), [f64::NAN, 0.0, 0.0]).is_err()
        );
    }

    #[test]
    fn yaw_through_ned() {
        // Facing +y (left) in a z-up frame is yaw +90°; in NED that is facing west: -90°.
        let q = yaw_quat(std::f64::consts::FRAC_PI_2);
        let p = Pose::new([0.0; 3], q).unwrap();
        assert!((p.yaw() - std::f64::consts::FRAC_PI_2).abs() < 1e-9);
        let ned = FrameTransform::zup_to_ned().apply(p);
        assert!((ned.yaw() + std::f64::consts::FRAC_PI_2).abs() < 1e-9);
    }

    #[test]
    fn thesis_frame_zero_yaw_is_vehicle_front() {
        // A body defined while the vehicle sat with its front along camera -y has identity
        // orientation; in the thesis frame its yaw is 0 and its front is +x.
        let p = Pose::new([0.0; 3], [0.0, 0.0, 0.0, 1.0]).unwrap();
        let t = FrameTransform::thesis_appendix_a();
        assert!(t.apply(p).yaw().abs() < 1e-9);
        assert!(close(t.apply_position([0.0, -1.0, 0.0]), [1.0, 0.0, 0.0]));
    }

    #[test]
    fn rate_and_age() {
        let mut m = RateMonitor::new(Duration::from_secs(1), 1000);
        for i in 0..200 {
            m.handle_frame(Duration::from_millis(i * 10), i as i64, true);
        }
        let now = Duration::from_millis(1990);
        let r = m.rate_hz(now);
        assert!((r - 100.0).abs() <= 1.0, "rate {r}");
        assert_eq!(m.age(now), Some(Duration::from_millis(0)));
        m.handle_frame(Duration::from_millis(2000), 5, true); // stale frame number: ignored
        assert_eq!(
            m.age(Duration::from_millis(2500)),
            Some(Duration::from_millis(510))
        );
        m.handle_frame(Duration::from_millis(2600), 300, false);
        assert_eq!(
            m.age(Duration::from_millis(2600)),
            Some(Duration::from_millis(610))
        );
        assert_eq!(m.rate_hz(Duration::from_secs(10)), 0.0);
    }
}
