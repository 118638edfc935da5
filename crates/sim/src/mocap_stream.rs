//! The sim's motion capture as a mocap server streams it: every vehicle a rigid body named
//! like the vehicle (`cf1`..`cfN`), in the z-up convention of Motive ("Up axis: Z") and VRPN
//! trackers, ready for the `mocap` crate's NatNet and VRPN encoders.
//!
//! Sans-IO like the rest of the crate: [`MocapStream::handle_frame`] takes the frames the
//! world's mocap model delivers (true pose plus the model's noise, latency and dropouts; see
//! [`crate::crazyflie::Fleet::step_with_mocap`]), [`MocapStream::poll_frame`] turns each
//! capture into one [`StreamFrame`], and the caller (`cfsim`) owns the sockets.
//!
//! # Convention
//! The world is NED (x forward, y right, z down; body x forward, y right, z down). Streamed
//! poses are z up: world x forward, y left, z up, and body x forward, y left, z up. That is a
//! half turn about x for both frames: `p_zup = (x, −y, −z)` and `R_zup = M·R·Mᵀ` with
//! `M = diag(1, −1, −1)`, which for a quaternion `[x, y, z, w]` is `[x, −y, −z, w]`. It is
//! the inverse of radiod's default `zup_to_ned` frame transform (the same matrix), so radiod
//! reads back the world's own NED poses. Yaw changes sign.
//!
//! # Frames
//! The world captures every vehicle at the same instants (one schedule), so one capture is one
//! stream frame. A vehicle whose frame was lost to a simulated dropout is marked untracked in
//! that NatNet frame (with its last pose) and left out of the VRPN reports; a vehicle never
//! seen yet is left out of both.

use mocap::natnet::{DataDescription, Frame, ModelDef, RigidBodyData, RigidBodyDescription};
use mocap::vrpn::PosQuat;

use crate::math::{Quat, Vec3};
use crate::sensors::MocapFrame;
use crate::time::SimTime;

/// NatNet clock ticks per second in [`StreamFrame::natnet`]: nanoseconds of simulated time.
pub const NATNET_CLOCK_HZ: u64 = 1_000_000_000;

/// NED position to z up.
pub fn ned_to_zup_position(p: Vec3) -> [f64; 3] {
    [p.x, -p.y, -p.z]
}

/// NED attitude (body FRD → world NED) to z up (body FLU → world z up), `[x, y, z, w]`.
pub fn ned_to_zup_quat(q: Quat) -> [f64; 4] {
    [q.i, -q.j, -q.k, q.w]
}

/// One body's streamed pose, z up.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ZupPose {
    pub position_m: [f64; 3],
    /// `[x, y, z, w]`.
    pub quat: [f64; 4],
    pub captured_at: SimTime,
}

/// One body in a [`StreamFrame`].
#[derive(Debug, Clone, PartialEq)]
pub struct StreamBody<'a> {
    pub name: &'a str,
    /// NatNet rigid body id: vehicle index + 1.
    pub id: i32,
    pub pose: ZupPose,
    /// Captured in this frame (false: a dropout, `pose` is the last one seen).
    pub tracked: bool,
}

/// One capture of every vehicle seen so far.
#[derive(Debug, Clone, PartialEq)]
pub struct StreamFrame<'a> {
    /// Counts from 1, one per frame.
    pub number: i32,
    pub captured_at: SimTime,
    /// When the frame was delivered (capture plus the mocap latency).
    pub delivered_at: SimTime,
    pub bodies: Vec<StreamBody<'a>>,
}

impl StreamFrame<'_> {
    /// As a NatNet frame: bodies by id, untracked ones with params bit 0 clear, timestamps in
    /// [`NATNET_CLOCK_HZ`] ticks (mid-exposure at capture, transmit at delivery, so a client
    /// can tell the latency).
    pub fn natnet(&self) -> Frame {
        let capture = self.captured_at.as_nanos();
        let delivered = self.delivered_at.as_nanos();
        Frame {
            frame_number: self.number,
            rigid_bodies: self
                .bodies
                .iter()
                .map(|b| RigidBodyData {
                    id: b.id,
                    position: b.pose.position_m.map(|v| v as f32),
                    orientation: b.pose.quat.map(|v| v as f32),
                    mean_error: 0.0,
                    params: i16::from(b.tracked),
                })
                .collect(),
            timestamp: self.captured_at.as_secs_f64(),
            camera_mid_exposure: capture,
            camera_data_received: delivered,
            transmit: delivered,
            ..Frame::default()
        }
    }

    /// VRPN tracker reports (sensor 0) of the tracked bodies.
    pub fn vrpn_reports(&self) -> impl Iterator<Item = (&str, PosQuat)> + '_ {
        self.bodies.iter().filter(|b| b.tracked).map(|b| {
            (
                b.name,
                PosQuat {
                    sensor: 0,
                    pos: b.pose.position_m,
                    quat: b.pose.quat,
                },
            )
        })
    }
}

/// The vehicles' latest mocap poses, gathered into stream frames.
#[derive(Debug, Clone)]
pub struct MocapStream {
    names: Vec<String>,
    latest: Vec<Option<ZupPose>>,
    /// The capture time of the frames received since the last [`MocapStream::poll_frame`].
    pending: Option<SimTime>,
    fresh: Vec<bool>,
    number: i32,
}

impl MocapStream {
    /// Bodies `names[i]` for vehicle `i` (the world's vehicle names).
    pub fn new(names: Vec<String>) -> Self {
        let n = names.len();
        Self {
            names,
            latest: vec![None; n],
            pending: None,
            fresh: vec![false; n],
            number: 0,
        }
    }

    pub fn names(&self) -> &[String] {
        &self.names
    }

    /// The model definitions a NatNet server announces: one rigid body per vehicle, id
    /// `index + 1`, no parent, zero offset (clients add the offset to streamed positions),
    /// no markers.
    pub fn model_def(&self) -> ModelDef {
        ModelDef {
            datasets: self
                .names
                .iter()
                .zip(1..)
                .map(|(name, id)| {
                    DataDescription::RigidBody(RigidBodyDescription {
                        name: name.clone(),
                        id,
                        parent_id: -1,
                        offset: [0.0; 3],
                        markers: Vec::new(),
                    })
                })
                .collect(),
        }
    }

    /// A frame the world's mocap model delivered for vehicle `index` (others are ignored).
    pub fn handle_frame(&mut self, index: usize, frame: &MocapFrame) {
        let (Some(slot), Some(fresh)) = (self.latest.get_mut(index), self.fresh.get_mut(index))
        else {
            return;
        };
        *slot = Some(ZupPose {
            position_m: ned_to_zup_position(frame.position_ned_m),
            quat: ned_to_zup_quat(frame.attitude),
            captured_at: frame.captured_at,
        });
        *fresh = true;
        self.pending = Some(
            self.pending
                .map_or(frame.captured_at, |t| t.max(frame.captured_at)),
        );
    }

    /// The frame of the captures received since the last call, if any; `now` is the
    /// delivery time.
    pub fn poll_frame(&mut self, now: SimTime) -> Option<StreamFrame<'_>> {
        let captured_at = self.pending.take()?;
        self.number = self.number.wrapping_add(1).max(1);
        let bodies = self
            .names
            .iter()
            .zip(self.latest.iter())
            .zip(self.fresh.iter_mut())
            .zip(1..)
            .filter_map(|(((name, pose), fresh), id)| {
                let tracked = std::mem::take(fresh);
                pose.map(|pose| StreamBody {
                    name,
                    id,
                    pose,
                    tracked,
                })
            })
            .collect();
        Some(StreamFrame {
            number: self.number,
            captured_at,
            delivered_at: now,
            bodies,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::crazyflie::{Fleet, FleetConfig, NullCore};
    use crate::{MocapConfig, WorldConfig};

    #[test]
    fn ned_to_zup_is_a_half_turn_about_x() {
        assert_eq!(
            ned_to_zup_position(Vec3::new(1.0, 2.0, -3.0)),
            [1.0, -2.0, 3.0]
        );
        // Yaw +90° in NED (facing east, right) is facing −y in z up: yaw −90°.
        let h = std::f64::consts::FRAC_1_SQRT_2;
        let q = Quat::new(h, 0.0, 0.0, h);
        let z = ned_to_zup_quat(q);
        let yaw =
            (2.0 * (z[3] * z[2] + z[0] * z[1])).atan2(1.0 - 2.0 * (z[1] * z[1] + z[2] * z[2]));
        assert!((yaw + std::f64::consts::FRAC_PI_2).abs() < 1e-12);
    }

    fn fleet(n: usize, dropout: f64) -> Fleet {
        Fleet::new(
            FleetConfig {
                world: WorldConfig {
                    vehicle_count: n,
                    seed: 3,
                    mocap: Some(MocapConfig {
                        dropout_probability: dropout,
                        ..MocapConfig::default()
                    }),
                    ..WorldConfig::default()
                },
                ..FleetConfig::default()
            },
            |_| Box::new(NullCore::default()),
        )
        .unwrap()
    }

    #[test]
    fn one_frame_per_capture_with_every_vehicle_named_and_placed() {
        let mut f = fleet(3, 0.0);
        let names = (0..3)
            .map(|i| f.world().vehicle_name(i).unwrap().to_owned())
            .collect();
        let mut s = MocapStream::new(names);
        assert_eq!(
            s.model_def()
                .rigid_bodies()
                .map(|b| (b.name.clone(), b.id))
                .collect::<Vec<_>>(),
            [("cf1".into(), 1), ("cf2".into(), 2), ("cf3".into(), 3)]
        );
        let mut frames = 0;
        let mut last_number = 0;
        while f.now() < SimTime::from_millis(200) {
            f.step_with_mocap(|i, fr| s.handle_frame(i, fr)).unwrap();
            let now = f.now();
            if let Some(fr) = s.poll_frame(now) {
                frames += 1;
                assert_eq!(fr.number, last_number + 1);
                last_number = fr.number;
                assert_eq!(fr.bodies.len(), 3);
                assert!(fr.bodies.iter().all(|b| b.tracked));
                // The world's default latency: 10 ms from capture to delivery.
                assert_eq!(
                    fr.delivered_at.as_nanos() - fr.captured_at.as_nanos(),
                    10_000_000
                );
                let nn = fr.natnet();
                assert_eq!(nn.transmit - nn.camera_mid_exposure, 10_000_000);
                for (i, b) in fr.bodies.iter().enumerate() {
                    let truth = f.world().truth(i).unwrap().body.position_ned_m;
                    let want = ned_to_zup_position(truth);
                    // Noise is 0.5 mm σ; the vehicles sit still on the floor.
                    for k in 0..3 {
                        assert!(
                            (b.pose.position_m[k] - want[k]).abs() < 0.01,
                            "{b:?} {want:?}"
                        );
                    }
                }
                assert_eq!(fr.vrpn_reports().count(), 3);
            }
        }
        // 100 Hz over 200 ms, less the first 10 ms of latency.
        assert!((18..=20).contains(&frames), "{frames}");
    }

    #[test]
    fn dropouts_are_untracked_in_natnet_and_absent_in_vrpn() {
        let mut f = fleet(2, 0.5);
        let mut s = MocapStream::new(vec!["cf1".into(), "cf2".into()]);
        let (mut untracked, mut frames) = (0, 0);
        while f.now() < SimTime::from_millis(1000) {
            f.step_with_mocap(|i, fr| s.handle_frame(i, fr)).unwrap();
            let now = f.now();
            if let Some(fr) = s.poll_frame(now) {
                frames += 1;
                let nn = fr.natnet();
                let lost = nn
                    .rigid_bodies
                    .iter()
                    .filter(|b| !b.tracking_valid())
                    .count();
                untracked += lost;
                assert_eq!(fr.vrpn_reports().count(), fr.bodies.len() - lost);
            }
        }
        assert!(frames > 10 && untracked > 0, "{frames} {untracked}");
    }
}
