//! `radiod.v1.Flight`: arm, takeoff, land, go-to, streamed setpoints, the local frame, the
//! emergency stop and the geofence.
//!
//! Every call validates its whole request, converts it to the firmware's NED frame
//! (`server::convert`), checks the lease, then checks every Crazyflie its Target resolves to
//! (state, and for a takeoff the session core's own checks, dry-run) and only then commands any
//! (all-or-nothing). Each command is one operation on the session; the session core
//! (`fleet::core`) moves the vehicle: it interpolates go-tos, holds a stream that went quiet,
//! checks every commanded point against the geofence and a go-to's mean speed against
//! `[geofence] max_speed_mps`. No handler here spawns a task that moves a vehicle. If a session
//! still refuses one after the checks (its state changed in between), the status names the
//! Crazyflies already commanded.
//!
//! A call whose named Crazyflies are all another federated host's is forwarded to that host
//! first thing (`federation::forward`); the owner validates and checks it.
//!
//! # Setpoints by firmware
//! Every setpoint is validated here (finite, speed at most `max_speed`, a unit quaternion) and
//! converted to NED; the session core picks the packet (`fleet::core::motion`):
//! - stock firmware: positions are high-level go-tos; velocity, hover and full-state setpoints
//!   are the firmware's generic setpoints (port 7), every term kept;
//! - thesis firmware: its commander (port 12) takes a position and a yaw, so a velocity, or a
//!   hover with a horizontal velocity or yaw rate, is FAILED_PRECONDITION; a hover without them
//!   holds x, y at height z; a full state is flown as its position and yaw.
//!
//! A go-to is interpolated by the session core along the straight line over its duration.
//!
//! The thesis firmware's takeoff is the table-driven routine; its pace is the table's, so a
//! takeoff `duration` is validated but does not change it. The high-level commander routine is
//! for stock firmware, which in turn has no table: asking either for the other's routine is
//! FAILED_PRECONDITION.
//!
//! # Bounds
//! One motion per Crazyflie at a time, in its session core (a new go-to, a streamed setpoint,
//! a landing or an emergency stop replaces the previous one). A setpoint stream is latest-wins
//! per Crazyflie: of the messages that have already arrived when the handler reads, only the
//! newest for each Crazyflie is sent to its session (the others count as `superseded`), and at
//! most [`STREAM_BATCH`] are read before the batch is sent.

use std::collections::BTreeMap;
use std::time::Duration;

use radiod_api::v1 as pb;
use radiod_api::v1::flight_server::Flight;
use tokio_stream::StreamExt;
use tonic::{Request, Response, Status, Streaming};

use super::convert::{
    self, finite, finite_vector, in_turn, named, rate, required_cf, resolve, split, within_vector,
    world_to_ned, yaw, MAX_ACCEL_MPS2, MAX_RATE_RPS,
};
use super::Api;
use crate::config::FirmwareKind;
use crate::federation::forward::forward_or_return;
use crate::fleet::{GoTo, MotionKind, SessionError, SessionHandle, SessionState, StreamSetpoint};

/// What a partial failure says happened to the Crazyflies a command reached first.
const COMMANDED: &str = "commanded";

/// A pose older than this does not count as tracked for a takeoff.
pub const POSE_FRESH: Duration = Duration::from_millis(300);
/// Takeoff height when the request leaves it unset.
pub const DEFAULT_TAKEOFF_HEIGHT_M: f64 = 1.0;
/// The most stream messages read in one batch before it is sent (module docs).
pub const STREAM_BATCH: usize = 64;

/// `radiod.v1.Flight`.
#[derive(Debug, Clone)]
pub struct FlightService {
    api: Api,
}

impl FlightService {
    pub fn new(api: Api) -> FlightService {
        FlightService { api }
    }
}

/// LOST is UNAVAILABLE; any other state not in `allowed` is FAILED_PRECONDITION.
pub fn check_state(
    name: &str,
    state: SessionState,
    allowed: &[SessionState],
    what: &str,
) -> Result<(), Status> {
    if allowed.contains(&state) {
        return Ok(());
    }
    if state == SessionState::Lost {
        return Err(Status::unavailable(format!(
            "{name}: the radio link is lost (LOST); radiod is reconnecting"
        )));
    }
    Err(Status::failed_precondition(format!(
        "{name} is {state:?}: {what}"
    )))
}

fn duration_in(
    d: Option<prost_types::Duration>,
    field: &str,
    range: (f64, f64),
) -> Result<Option<f64>, Status> {
    let Some(d) = d else { return Ok(None) };
    let s = convert::duration(&d, field)?.as_secs_f64();
    if !(range.0..=range.1).contains(&s) {
        return Err(Status::invalid_argument(format!(
            "{field} {s} s is outside {}-{} s",
            range.0, range.1
        )));
    }
    Ok(Some(s))
}

fn norm(v: [f64; 3]) -> f64 {
    v.iter().map(|c| c * c).sum::<f64>().sqrt()
}

/// Wrap an angle into (−π, π].
fn wrap(a: f64) -> f64 {
    let t = std::f64::consts::TAU;
    let r = a.rem_euclid(t);
    if r > std::f64::consts::PI {
        r - t
    } else {
        r
    }
}

impl FlightService {
    fn session(&self, name: &str) -> Result<SessionHandle, Status> {
        self.api.session(name)
    }

    fn firmware(&self, name: &str) -> FirmwareKind {
        self.api
            .daemon
            .fleet()
            .crazyflie_config(name)
            .map(|c| c.firmware)
            .unwrap_or(FirmwareKind::Thesis)
    }

    fn max_speed(&self) -> f64 {
        self.api.daemon.config().geofence.max_speed_mps
    }

    /// Validate one streamed setpoint and convert it to the session's NED form.
    fn setpoint_of(&self, sp: Option<&pb::Setpoint>) -> Result<StreamSetpoint, Status> {
        use pb::setpoint::Kind;
        let kind = sp
            .and_then(|s| s.kind.as_ref())
            .ok_or_else(|| Status::invalid_argument("setpoint: set one of its kinds"))?;
        let limit = self.max_speed();
        let speed = |v: [f64; 3], field: &str| {
            let n = norm(v);
            if n > limit {
                Err(Status::invalid_argument(format!(
                    "{field}: speed {n:.3} m/s is above the geofence's max_speed {limit} m/s"
                )))
            } else {
                Ok(())
            }
        };
        match kind {
            Kind::Position(p) => {
                let pos = finite_vector(p.position.as_ref(), "setpoint.position.position")?;
                let yaw = yaw(p.yaw, "setpoint.position.yaw")?;
                Ok(StreamSetpoint::Position {
                    pos_m: world_to_ned(pos),
                    yaw_rad: -(wrap(yaw) as f32),
                })
            }
            Kind::Velocity(v) => {
                let vel = finite_vector(v.velocity.as_ref(), "setpoint.velocity.velocity")?;
                let yaw_rate = rate(v.yaw_rate, "setpoint.velocity.yaw_rate")?;
                speed(vel, "setpoint.velocity.velocity")?;
                Ok(StreamSetpoint::Velocity {
                    vel_mps: world_to_ned(vel),
                    // NED turns the other way round.
                    yaw_rate_rps: -(yaw_rate as f32),
                })
            }
            Kind::Hover(hv) => {
                for (v, f) in [
                    (hv.vx, "setpoint.hover.vx"),
                    (hv.vy, "setpoint.hover.vy"),
                    (hv.yaw_rate, "setpoint.hover.yaw_rate"),
                    (hv.z, "setpoint.hover.z"),
                ] {
                    finite(v, f)?;
                }
                rate(hv.yaw_rate, "setpoint.hover.yaw_rate")?;
                speed([hv.vx, hv.vy, 0.0], "setpoint.hover")?;
                // The heading frame: x forward, y left (z up) → y right (NED).
                Ok(StreamSetpoint::Hover {
                    vx_mps: hv.vx as f32,
                    vy_mps: -(hv.vy as f32),
                    yaw_rate_rps: -(hv.yaw_rate as f32),
                    height_m: hv.z as f32,
                })
            }
            Kind::FullState(fs) => {
                let pos = finite_vector(fs.position.as_ref(), "setpoint.full_state.position")?;
                let vel = finite_vector(fs.velocity.as_ref(), "setpoint.full_state.velocity")?;
                let acc = within_vector(
                    fs.acceleration.as_ref(),
                    "setpoint.full_state.acceleration",
                    MAX_ACCEL_MPS2,
                    "m/s^2",
                )?;
                let rates = within_vector(
                    fs.angular_velocity.as_ref(),
                    "setpoint.full_state.angular_velocity",
                    MAX_RATE_RPS,
                    "rad/s",
                )?;
                let q = fs.orientation.as_ref().ok_or_else(|| {
                    Status::invalid_argument("setpoint.full_state.orientation is required")
                })?;
                let qn = [q.x, q.y, q.z, q.w];
                if !qn.iter().all(|c| c.is_finite()) {
                    return Err(Status::invalid_argument(
                        "setpoint.full_state.orientation must be finite",
                    ));
                }
                let n = qn.iter().map(|c| c * c).sum::<f64>().sqrt();
                if (n - 1.0).abs() > 1e-3 {
                    return Err(Status::invalid_argument(format!(
                        "setpoint.full_state.orientation: norm {n} is not within 1e-3 of 1"
                    )));
                }
                speed(vel, "setpoint.full_state.velocity")?;
                // World (z up) to NED is a half turn about x, for the frame and the body alike:
                // the quaternion's y and z, and the body rates' y and z, change sign.
                Ok(StreamSetpoint::FullState {
                    pos_m: world_to_ned(pos),
                    vel_mps: world_to_ned(vel),
                    acc_mps2: world_to_ned(acc),
                    quat: [
                        (q.x / n) as f32,
                        -(q.y / n) as f32,
                        -(q.z / n) as f32,
                        (q.w / n) as f32,
                    ],
                    rates_rps: world_to_ned(rates),
                })
            }
        }
    }
}

/// One Crazyflie a setpoint stream drives.
#[derive(Debug)]
struct Streamed {
    lease_id: String,
    handle: SessionHandle,
}

#[tonic::async_trait]
impl Flight for FlightService {
    async fn arm(
        &self,
        request: Request<pb::ArmRequest>,
    ) -> Result<Response<pb::ArmResponse>, Status> {
        forward_or_return!(self.api, request, target, Arm);
        use SessionState as S;
        let r = request.into_inner();
        let names = resolve(&self.api, r.target.as_ref(), false)?;
        self.api.check_lease(&r.lease_id, &names)?;
        let mut plan = Vec::new();
        for n in &names {
            let h = self.session(n)?;
            let state = h.state();
            if r.armed {
                check_state(
                    n,
                    state,
                    &[S::Ready, S::Landed],
                    "arming needs READY or LANDED",
                )?;
            } else {
                check_state(
                    n,
                    state,
                    &[S::Ready, S::Landed, S::Initializing, S::Connecting],
                    "cannot disarm an airborne Crazyflie",
                )?;
                if matches!(state, S::Connecting) {
                    return Err(Status::failed_precondition(format!(
                        "{n} is Connecting: no link to disarm it over"
                    )));
                }
            }
            plan.push(h);
        }
        let armed = r.armed;
        in_turn(plan, COMMANDED, |h| async move { arm_one(&h, armed).await }).await?;
        Ok(Response::new(pb::ArmResponse { names }))
    }

    async fn takeoff(
        &self,
        request: Request<pb::TakeoffRequest>,
    ) -> Result<Response<pb::TakeoffResponse>, Status> {
        forward_or_return!(self.api, request, target, Takeoff);
        use SessionState as S;
        let r = request.into_inner();
        let height = if r.height == 0.0 {
            DEFAULT_TAKEOFF_HEIGHT_M
        } else {
            finite(r.height, "height")?
        };
        if height <= 0.0 {
            return Err(Status::invalid_argument(format!(
                "height {height} m must be above 0"
            )));
        }
        duration_in(r.duration, "duration", (0.5, 30.0))?;
        let routine = pb::FlightRoutine::try_from(r.routine)
            .map_err(|_| Status::invalid_argument(format!("routine {} is unknown", r.routine)))?;
        let names = resolve(&self.api, r.target.as_ref(), false)?;
        self.api.check_lease(&r.lease_id, &names)?;
        self.api.check_unclaimed(&names)?;
        let mut plan = Vec::new();
        for n in &names {
            let h = self.session(n)?;
            let st = h.status().borrow().clone();
            check_state(
                n,
                st.state,
                &[S::Ready, S::Landed],
                "takeoff needs READY or LANDED",
            )?;
            match (self.firmware(n), routine) {
                (FirmwareKind::Thesis, pb::FlightRoutine::HighLevel) => {
                    return Err(Status::failed_precondition(format!(
                        "{n}: the thesis firmware flies the table-driven routine, not the \
                         high-level commander"
                    )))
                }
                (FirmwareKind::Stock, pb::FlightRoutine::Table) => {
                    return Err(Status::failed_precondition(format!(
                        "{n}: stock firmware has no table-driven routine; use the high-level \
                         commander"
                    )))
                }
                _ => {}
            }
            match (st.pose, st.mocap_age) {
                (Some(_), Some(age)) if age <= POSE_FRESH => {}
                _ => {
                    return Err(Status::failed_precondition(format!(
                        "{n} is not tracked by mocap (no fresh pose)"
                    )))
                }
            };
            if st.battery_v.is_some_and(|v| v < self.api.battery_low_v()) {
                return Err(Status::failed_precondition(format!(
                    "{n}: the battery is low ({:.2} V)",
                    st.battery_v.unwrap_or(0.0)
                )));
            }
            // The session core's own checks (state, fresh pose, geofence), changing nothing.
            h.check_takeoff_to(height as f32)
                .await
                .map_err(|e| named(e, n))?;
            plan.push(h);
        }
        in_turn(plan, COMMANDED, |h| async move {
            h.takeoff_to(height as f32).await
        })
        .await?;
        Ok(Response::new(pb::TakeoffResponse { names }))
    }

    async fn land(
        &self,
        request: Request<pb::LandRequest>,
    ) -> Result<Response<pb::LandResponse>, Status> {
        forward_or_return!(self.api, request, target, Land);
        use SessionState as S;
        let r = request.into_inner();
        duration_in(r.duration, "duration", (0.5, 30.0))?;
        pb::FlightRoutine::try_from(r.routine)
            .map_err(|_| Status::invalid_argument(format!("routine {} is unknown", r.routine)))?;
        let names = resolve(&self.api, r.target.as_ref(), false)?;
        self.api.check_lease(&r.lease_id, &names)?;
        let mut plan = Vec::new();
        for n in &names {
            let h = self.session(n)?;
            check_state(
                n,
                h.state(),
                &[S::TakingOff, S::Flying, S::Landing],
                "only an airborne Crazyflie can land",
            )?;
            plan.push(h);
        }
        in_turn(plan, COMMANDED, |h| async move { h.land().await }).await?;
        Ok(Response::new(pb::LandResponse { names }))
    }

    async fn go_to(
        &self,
        request: Request<pb::GoToRequest>,
    ) -> Result<Response<pb::GoToResponse>, Status> {
        forward_or_return!(self.api, request, cf, GoTo);
        let r = request.into_inner();
        let goal = finite_vector(r.position.as_ref(), "position")?;
        let yaw = yaw(r.yaw, "yaw")?;
        let secs = duration_in(r.duration, "duration", (0.1, 60.0))?;
        required_cf(&r.cf)?;
        let h = self.session(&r.cf)?;
        self.api
            .check_lease(&r.lease_id, std::slice::from_ref(&r.cf))?;
        let st = h.status().borrow().clone();
        check_state(
            &r.cf,
            st.state,
            &[SessionState::Flying],
            "a go-to needs FLYING",
        )?;
        let goal = GoTo {
            pos_m: world_to_ned(goal),
            // NED turns the other way round.
            yaw_rad: if r.relative {
                -(yaw as f32)
            } else {
                -(wrap(yaw) as f32)
            },
            relative: r.relative,
            duration: secs.map(Duration::from_secs_f64),
        };
        h.fly_to(goal).await.map_err(|e| named(e, &r.cf))?;
        Ok(Response::new(pb::GoToResponse {}))
    }

    async fn stream_setpoints(
        &self,
        request: Request<Streaming<pb::StreamSetpointsRequest>>,
    ) -> Result<Response<pb::StreamSetpointsResponse>, Status> {
        // A client stream counts against the stream caps like a server stream (docs/api.md,
        // "Limits"): held until this call returns, refused with nothing started when full.
        let _permit = self.api.streams.acquire(request.remote_addr())?;
        let mut input = request.into_inner();
        // The first message decides where the stream is flown: here, or (its Crazyflie
        // another host's) on its owner, through one stream over Zenoh (`federation::stream`).
        let first = match input.next().await {
            None => return Ok(Response::new(pb::StreamSetpointsResponse::default())),
            Some(Err(e)) => return Err(e),
            Some(Ok(m)) => m,
        };
        if let Some((f, owner)) = crate::federation::stream::owner_of(&self.api, &first.cf) {
            return f
                .forward_setpoints(&owner, first, input)
                .await
                .map(Response::new);
        }
        self.run_stream(tokio_stream::iter([Ok(first)]).chain(input))
            .await
            .map(Response::new)
    }

    async fn set_local_frame(
        &self,
        request: Request<pb::SetLocalFrameRequest>,
    ) -> Result<Response<pb::SetLocalFrameResponse>, Status> {
        forward_or_return!(self.api, request, target, SetLocalFrame);
        use SessionState as S;
        let r = request.into_inner();
        let origin = match &r.origin {
            Some(o) => Some(finite_vector(Some(o), "origin")?),
            None => None,
        };
        let names = resolve(&self.api, r.target.as_ref(), false)?;
        self.api.check_lease(&r.lease_id, &names)?;
        let mut plan = Vec::new();
        for n in &names {
            let h = self.session(n)?;
            let st = h.status().borrow().clone();
            check_state(
                n,
                st.state,
                &[S::Ready, S::Landed, S::TakingOff, S::Flying, S::Landing],
                "the local frame needs a started session",
            )?;
            if st.motion == MotionKind::GoTo {
                return Err(Status::failed_precondition(format!(
                    "{n}: a go-to is in progress; wait for it to finish"
                )));
            }
            if self.firmware(n) != FirmwareKind::Thesis {
                return Err(Status::failed_precondition(format!(
                    "{n}: the local frame needs the thesis commander"
                )));
            }
            let o = if !r.enabled {
                None
            } else if let Some(o) = origin {
                Some(world_to_ned(o))
            } else {
                let p = st.pose.ok_or_else(|| {
                    Status::failed_precondition(format!(
                        "{n}: no pose to put the local origin under"
                    ))
                })?;
                Some([p.x, p.y, 0.0])
            };
            plan.push((h, o));
        }
        in_turn(plan, COMMANDED, |(h, o)| async move {
            h.set_local_origin(o).await
        })
        .await?;
        Ok(Response::new(pb::SetLocalFrameResponse { names }))
    }

    async fn emergency_stop(
        &self,
        request: Request<pb::EmergencyStopRequest>,
    ) -> Result<Response<pb::EmergencyStopResponse>, Status> {
        let r = request.into_inner();
        let federation = self.api.federation.get().cloned();
        // This host's own part first; the other hosts' after, so a slow network never delays
        // a local stop.
        let Some(federation) = federation else {
            let targeted = resolve(&self.api, r.target.as_ref(), false)?;
            return Ok(Response::new(stop_here(
                &self.api, &targeted, &r.reason, None,
            )));
        };
        let part = split(&self.api, r.target.as_ref())?;
        if let Some(unknown) = part
            .elsewhere
            .iter()
            .find(|n| federation.view().owner(n).is_none())
        {
            return Err(Status::not_found(format!(
                "no Crazyflie named {unknown:?} on this host or any federated one"
            )));
        }
        let mut out = stop_here(&self.api, &part.here, &r.reason, None);
        #[cfg(feature = "federation")]
        federation.emergency_stop_others(&r, &mut out).await;
        if let Some(pb::target::Selector::Group(g)) =
            r.target.as_ref().and_then(|t| t.selector.as_ref())
        {
            if out.names.is_empty() && out.unreachable.is_empty() {
                return Err(Status::not_found(format!(
                    "no Crazyflie in group {g:?} on this host or any federated host that answered"
                )));
            }
        }
        out.names.sort();
        out.unreachable.sort();
        Ok(Response::new(out))
    }

    async fn get_geofence(
        &self,
        _request: Request<pb::GetGeofenceRequest>,
    ) -> Result<Response<pb::GetGeofenceResponse>, Status> {
        let f = &self.api.daemon.config().geofence;
        let v = |a: [f64; 3]| pb::Vector3 {
            x: a[0],
            y: a[1],
            z: a[2],
        };
        Ok(Response::new(pb::GetGeofenceResponse {
            geofence: Some(pb::Geofence {
                min: Some(v(f.min_m)),
                max: Some(v(f.max_m)),
                max_speed: self.max_speed(),
            }),
        }))
    }
}

impl FlightService {
    /// A setpoint stream flown here: each message validated and checked (`stream_one`), the
    /// newest per Crazyflie sent to its session, and at its end (`None`: the client's
    /// half-close; an error: a broken stream or a refused message) each driven vehicle's
    /// stream ended, held at once when it failed. A stream another host forwards here
    /// (`federation::stream`) runs through this too, so it is flown exactly as a local one.
    pub async fn run_stream(
        &self,
        input: impl tokio_stream::Stream<Item = Result<pb::StreamSetpointsRequest, Status>>,
    ) -> Result<pb::StreamSetpointsResponse, Status> {
        let mut input = std::pin::pin!(input);
        let mut driven: BTreeMap<String, Streamed> = BTreeMap::new();
        let mut received = 0u64;
        let mut superseded = 0u64;
        let result = 'stream: loop {
            let mut next = match input.next().await {
                None => break Ok(()),
                Some(m) => Some(m),
            };
            // Latest-wins: of what has already arrived, only the newest per Crazyflie goes on.
            let mut batch: BTreeMap<String, StreamSetpoint> = BTreeMap::new();
            let mut end = None;
            let mut read = 0;
            while let Some(m) = next.take() {
                let m = match m {
                    Err(e) => {
                        end = Some(Err(e));
                        break;
                    }
                    Ok(m) => m,
                };
                received += 1;
                read += 1;
                match self.stream_one(&m, &mut driven) {
                    Ok(sp) => {
                        if batch.insert(m.cf, sp).is_some() {
                            superseded += 1;
                        }
                    }
                    Err(e) => {
                        end = Some(Err(e));
                        break;
                    }
                }
                if read >= STREAM_BATCH {
                    break;
                }
                // A zero timeout polls the stream once: a message that is already here.
                match tokio::time::timeout(Duration::ZERO, input.next()).await {
                    Ok(None) => end = Some(Ok(())),
                    Ok(Some(m)) => next = Some(m),
                    Err(_) => {}
                }
            }
            for (cf, sp) in batch {
                let Some(s) = driven.get(&cf) else { continue };
                if let Err(e) = s.handle.stream_setpoint(sp).await {
                    break 'stream Err(named(e, &cf));
                }
            }
            if let Some(r) = end {
                break r;
            }
        };
        let failed = result.is_err();
        for s in driven.values() {
            // A vehicle that has gone (removed, shut down) has nothing left to hold.
            let _ = s.handle.end_stream(failed).await;
        }
        result.map(|()| pb::StreamSetpointsResponse {
            received,
            superseded,
        })
    }

    /// The checks a stream's first message meets (validation, lease, state), without
    /// sending it: what an owner answers a forwarded stream's opening with
    /// (`federation::stream`), so that its refusal reaches the client as a local one does.
    pub fn check_stream_message(&self, m: &pb::StreamSetpointsRequest) -> Result<(), Status> {
        self.stream_one(m, &mut BTreeMap::new()).map(|_| ())
    }

    /// Validate one message of a setpoint stream and check its lease and state; the setpoint
    /// goes to the session with the batch.
    fn stream_one(
        &self,
        m: &pb::StreamSetpointsRequest,
        driven: &mut BTreeMap<String, Streamed>,
    ) -> Result<StreamSetpoint, Status> {
        required_cf(&m.cf)?;
        let h = self.session(&m.cf)?;
        let lease_id = if m.lease_id.is_empty() {
            driven
                .get(&m.cf)
                .map(|s| s.lease_id.clone())
                .unwrap_or_default()
        } else {
            m.lease_id.clone()
        };
        self.api
            .check_lease(&lease_id, std::slice::from_ref(&m.cf))?;
        let sp = self.setpoint_of(m.setpoint.as_ref())?;
        check_state(
            &m.cf,
            h.state(),
            &[SessionState::Flying],
            "setpoints need FLYING",
        )?;
        driven.insert(
            m.cf.clone(),
            Streamed {
                lease_id,
                handle: h,
            },
        );
        Ok(sp)
    }
}

/// Arm or disarm one Crazyflie through its supervisor (port 9; protocol ≥ 12) or, on older
/// firmware, the deprecated platform command (port 13).
async fn arm_one(h: &SessionHandle, arm: bool) -> Result<(), SessionError> {
    use crtp::message::{Message, Service};
    let supervisor = h.status().borrow().protocol_version.is_none_or(|v| v >= 12);
    let (packet, reply_prefix) = if supervisor {
        let raw = crtp::supervisor::Supervisor::Arm { arm }
            .to_raw()
            .map_err(|e| SessionError::InvalidArgument(e.to_string()))?;
        (raw.to_bytes().iter().copied().collect::<Vec<u8>>(), 0x81u8)
    } else {
        let raw = crtp::platform::Platform::Arm { arm }
            .to_raw()
            .map_err(|e| SessionError::InvalidArgument(e.to_string()))?;
        (raw.to_bytes().iter().copied().collect::<Vec<u8>>(), 0x01u8)
    };
    let header = packet
        .first()
        .map(|b| crtp::Header::from_byte(*b))
        .ok_or_else(|| SessionError::InvalidArgument("empty packet".into()))?;
    let matcher = crate::scheduler::ReplyMatcher::Prefix {
        port: header.port,
        channel: header.channel,
        prefix: std::iter::once(reply_prefix).collect(),
    };
    let reply = h
        .scheduler()
        .request(
            h.id(),
            &packet,
            matcher,
            crate::scheduler::RequestOptions::default(),
        )
        .await
        .map_err(|e| SessionError::Unavailable(e.to_string()))?;
    let (success, is_armed) = match Message::decode(crtp::Direction::Downlink, &reply) {
        Ok(Message::Supervisor(crtp::supervisor::Supervisor::ArmReply { success, is_armed })) => {
            (success, is_armed)
        }
        Ok(Message::Platform(crtp::platform::Platform::ArmReply { success, is_armed })) => {
            (success, is_armed)
        }
        other => {
            return Err(SessionError::FailedPrecondition(format!(
                "unexpected reply to arm: {other:?}"
            )))
        }
    };
    if success && is_armed == arm {
        Ok(())
    } else {
        Err(SessionError::FailedPrecondition(format!(
            "the supervisor refused to {} (armed: {is_armed})",
            if arm { "arm" } else { "disarm" }
        )))
    }
}

/// Stops `names` (this host's Crazyflies) at once, logs it and marks it in the recording; for
/// Flight.EmergencyStop and for another federated host's stop (`from`).
pub(crate) fn stop_here(
    api: &Api,
    names: &[String],
    reason: &str,
    from: Option<&str>,
) -> pb::EmergencyStopResponse {
    let mut stopped = Vec::new();
    let mut unreachable = Vec::new();
    for n in names {
        let Ok(h) = api.daemon.session(n) else {
            continue;
        };
        h.emergency_stop();
        let link_up = h.status().borrow().health.link_up;
        if link_up {
            stopped.push(n.clone());
        } else {
            unreachable.push(n.clone());
        }
    }
    let from_text = from
        .map(|h| format!(" (from federated host {h})"))
        .unwrap_or_default();
    tracing::warn!(names = ?stopped, ?unreachable, %reason, from = %from.unwrap_or("this host"),
        "emergency stop");
    // Not recording is fine: the log line above is the record then.
    let _ = api.daemon.recording().mark(format!(
        "emergency stop{from_text} {}: {reason}",
        stopped
            .iter()
            .chain(&unreachable)
            .cloned()
            .collect::<Vec<_>>()
            .join(","),
    ));
    pb::EmergencyStopResponse {
        names: stopped,
        unreachable,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lost_is_unavailable_and_other_states_are_preconditions() {
        let allowed = [SessionState::Flying];
        assert!(check_state("cf1", SessionState::Flying, &allowed, "x").is_ok());
        assert_eq!(
            check_state("cf1", SessionState::Lost, &allowed, "x")
                .unwrap_err()
                .code(),
            tonic::Code::Unavailable
        );
        assert_eq!(
            check_state("cf1", SessionState::Landed, &allowed, "x")
                .unwrap_err()
                .code(),
            tonic::Code::FailedPrecondition
        );
    }

    #[test]
    fn angles_wrap() {
        assert!((wrap(3.0 * std::f64::consts::PI) - std::f64::consts::PI).abs() < 1e-12);
        assert!((wrap(-0.5) + 0.5).abs() < 1e-12);
    }
}
