//! `radiod.v1.Telemetry`: every selected Crazyflie's latest state, sampled at the client's
//! rate.
//!
//! A collector task (started with the service) follows every session's events and keeps the
//! latest on-board estimate of each Crazyflie ([`Estimate`]: the values of the log blocks
//! startup created, e.g. the `state` block's `stateEstimate.*`). Each StreamState stream has
//! one sampler task: at every tick it reads each selected session's status `watch` and the
//! estimate, builds one batch and pushes it into the stream's drop-oldest buffer. Nothing in
//! that path waits on a radio, a session or another client: a slow client loses its oldest
//! batches (counted in `dropped`) and costs one buffer of memory.
//!
//! # Frames and units
//! - Pose: the session's latest mocap pose (NED) converted to the world frame, z up
//!   ([`super::convert`]), minus the local origin while the local frame is on.
//! - Attitude: `stateEstimate.roll/pitch/yaw` are degrees with the stock firmware's
//!   convention (pitch positive nose up); the API's pitch is about world y (left), positive
//!   nose down, so pitch changes sign. Without them, only the mocap yaw is known.
//! - Velocity: `stateEstimate.vx/vy/vz` (world, m/s) when a block carries them, else the
//!   difference of consecutive `stateEstimate.x/y/z` samples over the firmware's timestamps.

use std::collections::BTreeMap;
use std::sync::{Arc, Mutex, PoisonError};
use std::time::{Duration, SystemTime};

use radiod_api::v1 as pb;
use radiod_api::v1::telemetry_server::Telemetry;
use tokio::sync::broadcast::{self, error::RecvError};
use tonic::{Request, Response, Status};

use super::console::Selection;
use super::convert::{ned_to_world, state_to_pb};
use super::fleet::{health, timestamp};
use super::stream::{self, DropOldestStream};
use super::Api;
use crate::fleet::{CfEvent, SessionHandle, SessionState, SessionStatus};

/// Batches buffered per stream: one second at the highest rate.
pub const STATE_CAPACITY: usize = 100;
/// The highest rate a client may ask for.
pub const MAX_RATE_HZ: u32 = 100;
/// The rate of a request that names none.
pub const DEFAULT_RATE_HZ: u32 = 10;

/// The latest on-board estimate of one Crazyflie.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Estimate {
    /// Latest value of every variable of every startup block, by name.
    pub values: BTreeMap<String, f64>,
    /// The last `stateEstimate.x/y/z` sample and its firmware time (ms), for velocity.
    last_position: Option<(u32, [f64; 3])>,
    /// Differenced velocity, world m/s.
    differenced: Option<[f64; 3]>,
}

impl Estimate {
    /// Take one log sample.
    pub fn update(&mut self, timestamp_ms: u32, values: &[(String, f64)]) {
        for (n, v) in values {
            if let Some(slot) = self.values.get_mut(n) {
                *slot = *v;
            } else {
                self.values.insert(n.clone(), *v);
            }
        }
        let get = |n: &str| values.iter().find(|(k, _)| k == n).map(|(_, v)| *v);
        if let (Some(x), Some(y), Some(z)) = (
            get("stateEstimate.x"),
            get("stateEstimate.y"),
            get("stateEstimate.z"),
        ) {
            if let Some((t0, p0)) = self.last_position {
                // The firmware's clock is 24 bits of ms; it wraps every 4.6 hours.
                let dt_ms = timestamp_ms.wrapping_sub(t0) & 0x00FF_FFFF;
                if dt_ms > 0 && dt_ms < 1000 {
                    let dt = f64::from(dt_ms) / 1e3;
                    self.differenced = Some([(x - p0[0]) / dt, (y - p0[1]) / dt, (z - p0[2]) / dt]);
                }
            }
            self.last_position = Some((timestamp_ms, [x, y, z]));
        }
    }

    fn value(&self, n: &str) -> Option<f64> {
        self.values.get(n).copied().filter(|v| v.is_finite())
    }

    /// World velocity, m/s.
    pub fn velocity(&self) -> Option<[f64; 3]> {
        match (
            self.value("stateEstimate.vx"),
            self.value("stateEstimate.vy"),
            self.value("stateEstimate.vz"),
        ) {
            (Some(x), Some(y), Some(z)) => Some([x, y, z]),
            _ => self.differenced,
        }
    }

    /// API attitude (roll, pitch, yaw), radians; see the module docs.
    pub fn attitude(&self) -> Option<[f64; 3]> {
        let r = self.value("stateEstimate.roll")?;
        let p = self.value("stateEstimate.pitch")?;
        let y = self.value("stateEstimate.yaw")?;
        Some([r.to_radians(), -p.to_radians(), y.to_radians()])
    }
}

/// Each Crazyflie's latest [`Estimate`], by name.
pub type Estimates = Arc<Mutex<BTreeMap<String, Estimate>>>;

#[derive(Debug, Clone)]
pub struct TelemetryService {
    api: Api,
    estimates: Estimates,
}

impl TelemetryService {
    /// The service and its collector task (needs a tokio runtime; it ends with the daemon).
    pub fn new(api: Api) -> TelemetryService {
        let s = TelemetryService {
            estimates: Arc::clone(&api.estimates),
            api,
        };
        tokio::spawn(collect(s.clone()));
        s
    }
}

async fn collect(s: TelemetryService) {
    let fleet = Arc::clone(s.api.daemon.fleet());
    let mut generation = fleet.generation();
    let shutdown = s.api.daemon.shutdown_token().clone();
    let mut followed = std::collections::BTreeSet::new();
    loop {
        let live: std::collections::BTreeSet<String> = fleet.names().into_iter().collect();
        followed.retain(|n| live.contains(n));
        s.estimates
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .retain(|n, _| live.contains(n));
        for (name, h) in fleet.sessions() {
            if followed.insert(name.clone()) {
                tokio::spawn(follow(Arc::clone(&s.estimates), name, h.subscribe()));
            }
        }
        tokio::select! {
            () = shutdown.cancelled() => return,
            r = generation.changed() => if r.is_err() { return },
        }
    }
}

async fn follow(estimates: Estimates, name: String, mut events: broadcast::Receiver<CfEvent>) {
    loop {
        match events.recv().await {
            Ok(CfEvent::Log {
                timestamp_ms,
                values,
                ..
            }) => {
                estimates
                    .lock()
                    .unwrap_or_else(PoisonError::into_inner)
                    .entry(name.clone())
                    .or_default()
                    .update(timestamp_ms, &values);
            }
            Ok(_) => {}
            // Only the latest values matter; what was skipped is superseded anyway.
            Err(RecvError::Lagged(_)) => {}
            Err(RecvError::Closed) => return,
        }
    }
}

fn stamp(m: &mut pb::StreamStateResponse, d: u64) {
    m.dropped = d;
}

fn vector(v: [f64; 3]) -> pb::Vector3 {
    pb::Vector3 {
        x: v[0],
        y: v[1],
        z: v[2],
    }
}

/// Body-to-world quaternion of Z-Y-X Euler angles (roll, pitch, yaw), scalar last.
pub fn quaternion(roll: f64, pitch: f64, yaw: f64) -> pb::Quaternion {
    let (sr, cr) = (roll / 2.0).sin_cos();
    let (sp, cp) = (pitch / 2.0).sin_cos();
    let (sy, cy) = (yaw / 2.0).sin_cos();
    pb::Quaternion {
        x: sr * cp * cy - cr * sp * sy,
        y: cr * sp * cy + sr * cp * sy,
        z: cr * cp * sy - sr * sp * cy,
        w: cr * cp * cy + sr * sp * sy,
    }
}

/// One Crazyflie's state now, as the API shows it.
pub fn cf_state(
    name: &str,
    s: &SessionStatus,
    estimate: Option<&Estimate>,
    sched_now: Duration,
    wall_now: SystemTime,
    battery_low_v: f32,
) -> pb::CfState {
    let origin = s.local_origin.unwrap_or([0.0; 3]);
    let local = |p: [f32; 3]| [p[0] - origin[0], p[1] - origin[1], p[2] - origin[2]];
    let attitude = estimate.and_then(Estimate::attitude);
    let pose = s.pose.map(|p| {
        let yaw = -f64::from(p.yaw);
        let (roll, pitch) = attitude.map_or((0.0, 0.0), |a| (a[0], a[1]));
        pb::Pose {
            position: Some(ned_to_world(local([p.x, p.y, p.z]))),
            orientation: Some(quaternion(roll, pitch, yaw)),
        }
    });
    let pose_time = s.pose.map(|p| {
        let age = sched_now.saturating_sub(p.t_mocap);
        timestamp(wall_now.checked_sub(age).unwrap_or(wall_now))
    });
    let airborne = matches!(
        s.state,
        SessionState::TakingOff | SessionState::Flying | SessionState::Landing
    );
    let setpoint = s.setpoint.filter(|_| airborne).map(|sp| pb::Setpoint {
        kind: Some(pb::setpoint::Kind::Position(pb::PositionSetpoint {
            position: Some(ned_to_world(local(sp.pos_m))),
            yaw: -f64::from(sp.yaw_rad),
        })),
    });
    let h = health(s, battery_low_v);
    pb::CfState {
        cf: name.to_owned(),
        state: state_to_pb(s.state) as i32,
        pose,
        pose_time,
        velocity: estimate.and_then(Estimate::velocity).map(vector),
        attitude: attitude.map(|a| pb::Attitude {
            roll: a[0],
            pitch: a[1],
            yaw: a[2],
        }),
        battery: h.battery,
        setpoint,
        link: h.link,
        // The caller's: the fleet's config knows it, not the session's status.
        agent: None,
    }
}

/// One stream's sampler: the handles of its selection, refreshed when the fleet changes.
struct Sampler {
    api: Api,
    selection: Selection,
    /// Each selected Crazyflie's session and agent number.
    handles: Vec<(String, SessionHandle, Option<u8>)>,
    estimates: Estimates,
}

impl Sampler {
    fn refresh(&mut self) {
        let names = self.selection.current(&self.api).to_vec();
        let fleet = self.api.daemon.fleet();
        self.handles = names
            .into_iter()
            .filter_map(|n| {
                let h = fleet.session(&n).ok()?;
                let agent = fleet.crazyflie_config(&n).ok().and_then(|c| c.agent);
                Some((n, h, agent))
            })
            .collect();
    }

    fn batch(&self) -> pb::StreamStateResponse {
        let wall_now = SystemTime::now();
        let battery_low_v = self.api.battery_low_v();
        let estimates = self
            .estimates
            .lock()
            .unwrap_or_else(PoisonError::into_inner);
        let states = self
            .handles
            .iter()
            .map(|(n, h, agent)| {
                let status = h.status();
                let s = status.borrow();
                pb::CfState {
                    agent: agent.map(u32::from),
                    ..cf_state(
                        n,
                        &s,
                        estimates.get(n),
                        h.scheduler().now(),
                        wall_now,
                        battery_low_v,
                    )
                }
            })
            .collect();
        pb::StreamStateResponse {
            time: Some(timestamp(wall_now)),
            states,
            dropped: 0,
        }
    }
}

#[tonic::async_trait]
impl Telemetry for TelemetryService {
    type StreamStateStream = DropOldestStream<pb::StreamStateResponse>;

    async fn stream_state(
        &self,
        request: Request<pb::StreamStateRequest>,
    ) -> Result<Response<Self::StreamStateStream>, Status> {
        // Counted first: a full server starts nothing (docs/api.md, "Limits").
        let permit = self.api.streams.acquire(request.remote_addr())?;
        let r = request.into_inner();
        let rate_hz = match r.rate_hz {
            0 => DEFAULT_RATE_HZ,
            n if n > MAX_RATE_HZ => {
                return Err(Status::invalid_argument(format!(
                    "rate_hz: 1 to {MAX_RATE_HZ}, got {n}"
                )))
            }
            n => n,
        };
        let selection = Selection::new(&self.api, r.target)?;
        let (tx, rx) = stream::channel(STATE_CAPACITY, stamp);
        let mut sampler = Sampler {
            api: self.api.clone(),
            selection,
            handles: Vec::new(),
            estimates: Arc::clone(&self.estimates),
        };
        sampler.refresh();
        tokio::spawn(async move {
            let shutdown = sampler.api.daemon.shutdown_token().clone();
            let mut generation = sampler.api.daemon.fleet().generation();
            let mut tick =
                tokio::time::interval(Duration::from_secs(1) / rate_hz.clamp(1, MAX_RATE_HZ));
            // A late tick is taken late, never twice: batches are never replayed.
            tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
            loop {
                tokio::select! {
                    () = shutdown.cancelled() => {
                        tx.fail(Status::unavailable("radiod is shutting down"));
                        return;
                    }
                    r = generation.changed() => {
                        if r.is_ok() {
                            sampler.refresh();
                        }
                    }
                    _ = tick.tick() => {
                        if !tx.send(sampler.batch()) {
                            return;
                        }
                    }
                }
            }
        });
        Ok(Response::new(rx.holding(permit)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scheduler::Position;

    #[test]
    fn velocity_is_differenced_without_on_board_velocity() {
        let mut e = Estimate::default();
        let p = |x: f64| {
            vec![
                ("stateEstimate.x".to_owned(), x),
                ("stateEstimate.y".to_owned(), 0.0),
                ("stateEstimate.z".to_owned(), 1.0),
            ]
        };
        e.update(1000, &p(0.0));
        assert_eq!(e.velocity(), None);
        e.update(1020, &p(0.02));
        let v = e.velocity().unwrap();
        assert!((v[0] - 1.0).abs() < 1e-9 && v[1] == 0.0 && v[2] == 0.0);
        e.update(1040, &[("stateEstimate.vx".to_owned(), 3.0)]);
        // Partial on-board velocity does not replace the differenced one.
        assert!((e.velocity().unwrap()[0] - 1.0).abs() < 1e-9);
    }

    #[test]
    fn state_is_in_the_world_frame() {
        let mut e = Estimate::default();
        e.update(
            0,
            &[
                ("stateEstimate.roll".to_owned(), 10.0),
                ("stateEstimate.pitch".to_owned(), 20.0),
                ("stateEstimate.yaw".to_owned(), 30.0),
            ],
        );
        let s = SessionStatus {
            state: SessionState::Ready,
            pose: Some(Position {
                x: 1.0,
                y: 2.0,
                z: -0.5,
                yaw: 0.25,
                t_mocap: Duration::from_millis(900),
            }),
            setpoint: Some(crate::fleet::PositionSetpoint {
                pos_m: [0.0, 0.0, -1.0],
                yaw_rad: 0.0,
                base_thrust: 0,
            }),
            ..SessionStatus::default()
        };
        let wall = SystemTime::UNIX_EPOCH + Duration::from_secs(100);
        let c = cf_state(
            "cf1",
            &s,
            Some(&e),
            Duration::from_secs(1),
            wall,
            crate::fleet::core::DEFAULT_BATTERY_WARN_V,
        );
        let pos = c.pose.unwrap().position.unwrap();
        assert_eq!((pos.x, pos.y, pos.z), (1.0, -2.0, 0.5));
        let a = c.attitude.unwrap();
        assert!((a.pitch + 20f64.to_radians()).abs() < 1e-9);
        assert!((a.roll - 10f64.to_radians()).abs() < 1e-9);
        // Captured 100 ms before now.
        let t = c.pose_time.unwrap();
        assert_eq!((t.seconds, t.nanos), (99, 900_000_000));
        // On the ground: no setpoint in force.
        assert!(c.setpoint.is_none());
        let q = quaternion(0.0, 0.0, std::f64::consts::FRAC_PI_2);
        assert!((q.z - std::f64::consts::FRAC_1_SQRT_2).abs() < 1e-12);
    }
}
