//! `radiod.v1.Flight`: arm, takeoff, land, go-to, streamed setpoints, the local frame, the
//! emergency stop and the geofence.
//!
//! Every call validates its whole request, then every Crazyflie its Target resolves to (lease,
//! state, geofence), and only then commands any (all-or-nothing). If a session still refuses
//! one after that (its state changed in between), the status names the Crazyflies already
//! commanded.
//!
//! # What the thesis firmware can take
//! Its commander (port 12) takes a position and a yaw; radiod's session streams it. So:
//! - position setpoints and go-to become session go-tos; a go-to is interpolated here on the
//!   ground, one go-to every [`GOTO_STEP`] along the straight line, over its duration;
//! - a hover setpoint without horizontal velocity or yaw rate is a position (the current x, y
//!   at height z); with them, and every velocity setpoint, it needs a velocity loop the thesis
//!   commander does not have: FAILED_PRECONDITION (after the usual validation);
//! - a full-state setpoint is validated whole, then flown as its position and the yaw of its
//!   orientation (the feed-forward terms have nowhere to go).
//!
//! The thesis firmware's takeoff is the table-driven routine; its pace is the table's, so a
//! takeoff `duration` is validated but does not change it. The high-level commander routine is
//! for stock firmware, which in turn has no table: asking either for the other's routine is
//! FAILED_PRECONDITION.
//!
//! # Speed limit
//! The configuration's geofence is a box; the speed limit every go-to and setpoint is held to
//! is [`MAX_SPEED_MPS`].
//!
//! # Bounds
//! One interpolation task per Crazyflie at most (a new go-to, a streamed setpoint, a landing or
//! an emergency stop ends the previous one). A setpoint stream keeps one latest-wins slot and
//! one pump task per Crazyflie it drives: a newer setpoint replaces an unsent one (counted as
//! `superseded`), never queues behind it.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, PoisonError};
use std::time::Duration;

use radiod_api::v1 as pb;
use radiod_api::v1::flight_server::Flight;
use tokio::sync::Notify;
use tokio_stream::StreamExt;
use tokio_util::sync::CancellationToken;
use tonic::{Request, Response, Status, Streaming};

use super::convert::{finite, finite_vector, ned_to_world, resolve, session_status, world_to_ned};
use super::Api;
use crate::config::{Firmware, Geofence};
use crate::fleet::{SessionError, SessionHandle, SessionState, SessionStatus};

/// The highest mean speed a go-to and the highest speed a setpoint may ask for, m/s.
pub const MAX_SPEED_MPS: f64 = 1.5;
/// Interpolated go-tos are sent this often.
pub const GOTO_STEP: Duration = Duration::from_millis(20);
/// A streamed Crazyflie that gets no new setpoint for this long is held where it is.
pub const SETPOINT_TIMEOUT: Duration = Duration::from_millis(500);
/// A pose older than this does not count as tracked for a takeoff.
pub const POSE_FRESH: Duration = Duration::from_millis(300);
/// Takeoff height when the request leaves it unset.
pub const DEFAULT_TAKEOFF_HEIGHT_M: f64 = 1.0;

/// The running go-to interpolations, one per Crazyflie at most.
#[derive(Debug, Default)]
struct Motions {
    running: Mutex<BTreeMap<String, (u64, CancellationToken)>>,
    next: AtomicU64,
}

impl Motions {
    fn lock(&self) -> std::sync::MutexGuard<'_, BTreeMap<String, (u64, CancellationToken)>> {
        self.running.lock().unwrap_or_else(PoisonError::into_inner)
    }

    /// A new motion for `name`, ending the previous one.
    fn start(&self, name: &str) -> (u64, CancellationToken) {
        let id = self.next.fetch_add(1, Ordering::Relaxed);
        let token = CancellationToken::new();
        if let Some((_, old)) = self.lock().insert(name.to_owned(), (id, token.clone())) {
            old.cancel();
        }
        (id, token)
    }

    fn cancel(&self, name: &str) {
        if let Some((_, t)) = self.lock().remove(name) {
            t.cancel();
        }
    }

    fn finished(&self, name: &str, id: u64) {
        let mut m = self.lock();
        if m.get(name).is_some_and(|(i, _)| *i == id) {
            m.remove(name);
        }
    }

    fn active(&self, name: &str) -> bool {
        self.lock()
            .get(name)
            .is_some_and(|(_, t)| !t.is_cancelled())
    }
}

/// `radiod.v1.Flight`.
#[derive(Debug, Clone)]
pub struct FlightService {
    api: Api,
    motions: Arc<Motions>,
}

impl FlightService {
    pub fn new(api: Api) -> FlightService {
        FlightService {
            api,
            motions: Arc::default(),
        }
    }
}

const AXES: [&str; 3] = ["x", "y", "z"];

/// INVALID_ARGUMENT naming the bound a world-frame point breaks, if it does.
pub fn check_geofence(fence: &Geofence, p_world: [f64; 3], what: &str) -> Result<(), Status> {
    for (i, axis) in AXES.iter().enumerate() {
        let (Some(v), Some(lo), Some(hi)) =
            (p_world.get(i), fence.min_m.get(i), fence.max_m.get(i))
        else {
            continue;
        };
        if v < lo {
            return Err(Status::invalid_argument(format!(
                "{what}: {axis} = {v:.3} m is below the geofence's min {axis} = {lo} m"
            )));
        }
        if v > hi {
            return Err(Status::invalid_argument(format!(
                "{what}: {axis} = {v:.3} m is above the geofence's max {axis} = {hi} m"
            )));
        }
    }
    Ok(())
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

/// A session's refusal after others were already commanded: the status says which.
fn partial(e: SessionError, name: &str, done: &[String]) -> Status {
    let s = session_status(e);
    let already = if done.is_empty() {
        String::new()
    } else {
        format!(" (already commanded: {})", done.join(", "))
    };
    Status::new(s.code(), format!("{name}: {}{already}", s.message()))
}

fn duration_in(
    d: Option<prost_types::Duration>,
    field: &str,
    range: (f64, f64),
) -> Result<Option<f64>, Status> {
    let Some(d) = d else { return Ok(None) };
    let s = d.seconds as f64 + f64::from(d.nanos) * 1e-9;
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

/// Yaw about z of a body-to-world quaternion (scalar last).
fn yaw_of(q: &pb::Quaternion) -> f64 {
    (2.0 * (q.w * q.z + q.x * q.y)).atan2(1.0 - 2.0 * (q.y * q.y + q.z * q.z))
}

fn add(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}

fn sub(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn world(v: [f32; 3]) -> [f64; 3] {
    let w = ned_to_world(v);
    [w.x, w.y, w.z]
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

/// Where a Crazyflie is commanded to be now, in its current frame (NED, local when the local
/// frame is on), and its heading: the setpoint, else the pose.
fn current_local(st: &SessionStatus) -> Option<([f32; 3], f32)> {
    let o = st.local_origin.unwrap_or([0.0; 3]);
    let (p, yaw) = match (st.setpoint, st.pose) {
        (Some(s), _) => (s.pos_m, s.yaw_rad),
        (None, Some(p)) => ([p.x, p.y, p.z], p.yaw),
        (None, None) => return None,
    };
    Some((sub(p, o), yaw))
}

impl FlightService {
    fn session(&self, name: &str) -> Result<SessionHandle, Status> {
        self.api.daemon.session(name).map_err(session_status)
    }

    fn firmware(&self, name: &str) -> Firmware {
        self.api
            .daemon
            .fleet()
            .crazyflie_config(name)
            .map(|c| c.firmware)
            .unwrap_or(Firmware::Thesis)
    }

    fn fence(&self) -> &Geofence {
        &self.api.daemon.config().geofence
    }

    /// Check a go-to or setpoint goal (NED, in `st`'s current frame) against the geofence,
    /// in the world frame.
    fn check_goal(
        &self,
        st: &SessionStatus,
        local_ned: [f32; 3],
        what: &str,
    ) -> Result<(), Status> {
        let global = add(local_ned, st.local_origin.unwrap_or([0.0; 3]));
        if !global.iter().all(|v| v.is_finite()) {
            return Err(Status::invalid_argument(format!(
                "{what}: overflows the frame"
            )));
        }
        check_geofence(self.fence(), world(global), what)
    }

    /// Fly `h` from `from` to `to` (NED, current frame) over `secs`, one go-to a step, while
    /// `lease_id` holds it: when the lease ends the motion stops where its path had got to
    /// (the end action then holds or lands the vehicle).
    fn spawn_motion(
        &self,
        h: SessionHandle,
        from: ([f32; 3], f32),
        to: ([f32; 3], f32),
        secs: f64,
        lease_id: String,
    ) {
        let name = h.name().to_owned();
        let (id, token) = self.motions.start(&name);
        let motions = Arc::clone(&self.motions);
        let shutdown = self.api.daemon.shutdown_token().clone();
        let api = self.api.clone();
        tokio::spawn(async move {
            let steps = (secs / GOTO_STEP.as_secs_f64()).ceil().max(1.0) as u32;
            let dyaw = wrap(f64::from(to.1 - from.1)) as f32;
            let mut tick = tokio::time::interval(GOTO_STEP);
            tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
            tick.tick().await;
            for i in 1..=steps {
                tokio::select! {
                    () = token.cancelled() => return,
                    () = shutdown.cancelled() => return,
                    _ = tick.tick() => {}
                }
                let f = i as f32 / steps as f32;
                let p = [0, 1, 2].map(|k| {
                    let a = from.0.get(k).copied().unwrap_or(0.0);
                    let b = to.0.get(k).copied().unwrap_or(0.0);
                    a + (b - a) * f
                });
                let yaw = if i == steps { to.1 } else { from.1 + dyaw * f };
                if api
                    .check_lease(&lease_id, std::slice::from_ref(&name))
                    .is_err()
                {
                    tracing::info!(cf = %name, "go-to stopped: its lease ended");
                    break;
                }
                if let Err(e) = h.go_to(p, yaw).await {
                    tracing::info!(cf = %name, %e, "go-to interrupted");
                    break;
                }
            }
            motions.finished(&name, id);
        });
    }
}

/// One Crazyflie's latest-wins slot on a setpoint stream.
#[derive(Debug, Default)]
struct Slot {
    state: Mutex<SlotState>,
    notify: Notify,
}

#[derive(Debug, Default)]
struct SlotState {
    next: Option<([f32; 3], f32)>,
    /// The client half-closed: hold after the timeout, then stop.
    closed: bool,
    /// The stream failed: hold now and stop.
    abort: bool,
}

impl Slot {
    fn lock(&self) -> std::sync::MutexGuard<'_, SlotState> {
        self.state.lock().unwrap_or_else(PoisonError::into_inner)
    }

    /// Returns whether an unsent setpoint was replaced.
    fn put(&self, sp: ([f32; 3], f32)) -> bool {
        let replaced = self.lock().next.replace(sp).is_some();
        self.notify.notify_one();
        replaced
    }

    fn end(&self, abort: bool) {
        {
            let mut s = self.lock();
            s.closed = true;
            s.abort |= abort;
        }
        self.notify.notify_one();
    }
}

/// Hold `h` at its last setpoint, if it is flying.
async fn hold(h: &SessionHandle) {
    if h.state() == SessionState::Flying {
        if let Err(e) = h.hold().await {
            tracing::warn!(cf = %h.name(), %e, "hold after the setpoint stream failed");
        }
    }
}

/// Deliver a stream's setpoints for one Crazyflie, latest first; hold it after
/// [`SETPOINT_TIMEOUT`] without one.
async fn pump(h: SessionHandle, slot: Arc<Slot>) {
    let mut held = false;
    loop {
        let woke = if held {
            slot.notify.notified().await;
            true
        } else {
            tokio::time::timeout(SETPOINT_TIMEOUT, slot.notify.notified())
                .await
                .is_ok()
        };
        if woke {
            let (next, closed, abort) = {
                let mut s = slot.lock();
                (s.next.take(), s.closed, s.abort)
            };
            if abort {
                hold(&h).await;
                return;
            }
            if let Some((p, yaw)) = next {
                held = false;
                if let Err(e) = h.go_to(p, yaw).await {
                    tracing::info!(cf = %h.name(), %e, "streamed setpoint refused");
                }
            } else if closed && held {
                return;
            }
        } else {
            hold(&h).await;
            held = true;
            if slot.lock().closed {
                return;
            }
        }
    }
}

/// Per-stream bookkeeping for one Crazyflie.
#[derive(Debug)]
struct Streamed {
    lease_id: String,
    slot: Arc<Slot>,
}

impl FlightService {
    /// Validate one streamed setpoint and turn it into a goal (NED, current frame) and yaw.
    fn setpoint_goal(
        &self,
        st: &SessionStatus,
        sp: Option<&pb::Setpoint>,
    ) -> Result<([f32; 3], f32), Status> {
        use pb::setpoint::Kind;
        let kind = sp
            .and_then(|s| s.kind.as_ref())
            .ok_or_else(|| Status::invalid_argument("setpoint: set one of its kinds"))?;
        let speed = |v: [f64; 3], field: &str| {
            let n = norm(v);
            if n > MAX_SPEED_MPS {
                Err(Status::invalid_argument(format!(
                    "{field}: speed {n:.3} m/s is above the geofence's max_speed \
                     {MAX_SPEED_MPS} m/s"
                )))
            } else {
                Ok(())
            }
        };
        let no_velocity_loop = || {
            Status::failed_precondition(
                "the thesis firmware's commander (port 12) takes positions only; it has no \
                 velocity loop: send position setpoints",
            )
        };
        match kind {
            Kind::Position(p) => {
                let pos = finite_vector(p.position.as_ref(), "setpoint.position.position")?;
                let yaw = finite(p.yaw, "setpoint.position.yaw")?;
                Ok((world_to_ned(pos), -(wrap(yaw) as f32)))
            }
            Kind::Velocity(v) => {
                let vel = finite_vector(v.velocity.as_ref(), "setpoint.velocity.velocity")?;
                finite(v.yaw_rate, "setpoint.velocity.yaw_rate")?;
                speed(vel, "setpoint.velocity.velocity")?;
                Err(no_velocity_loop())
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
                speed([hv.vx, hv.vy, 0.0], "setpoint.hover")?;
                let (lo, hi) = (
                    self.fence().min_m.get(2).copied().unwrap_or(0.0),
                    self.fence().max_m.get(2).copied().unwrap_or(0.0),
                );
                if !(lo..=hi).contains(&hv.z) {
                    return Err(Status::invalid_argument(format!(
                        "setpoint.hover.z = {} m is outside the geofence's z range [{lo}, {hi}] m",
                        hv.z
                    )));
                }
                if hv.vx != 0.0 || hv.vy != 0.0 || hv.yaw_rate != 0.0 {
                    return Err(no_velocity_loop());
                }
                let (cur, yaw) = current_local(st).ok_or_else(|| {
                    Status::failed_precondition("no setpoint or pose to hover from")
                })?;
                Ok(([cur[0], cur[1], -(hv.z as f32)], yaw))
            }
            Kind::FullState(fs) => {
                let pos = finite_vector(fs.position.as_ref(), "setpoint.full_state.position")?;
                let vel = finite_vector(fs.velocity.as_ref(), "setpoint.full_state.velocity")?;
                finite_vector(fs.acceleration.as_ref(), "setpoint.full_state.acceleration")?;
                finite_vector(
                    fs.angular_velocity.as_ref(),
                    "setpoint.full_state.angular_velocity",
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
                let yaw = yaw_of(&pb::Quaternion {
                    x: q.x / n,
                    y: q.y / n,
                    z: q.z / n,
                    w: q.w / n,
                });
                Ok((world_to_ned(pos), -(yaw as f32)))
            }
        }
    }
}

#[tonic::async_trait]
impl Flight for FlightService {
    async fn arm(
        &self,
        request: Request<pb::ArmRequest>,
    ) -> Result<Response<pb::ArmResponse>, Status> {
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
        let mut done = Vec::new();
        for h in plan {
            arm_one(&h, r.armed)
                .await
                .map_err(|e| partial(e, h.name(), &done))?;
            done.push(h.name().to_owned());
        }
        Ok(Response::new(pb::ArmResponse { names }))
    }

    async fn takeoff(
        &self,
        request: Request<pb::TakeoffRequest>,
    ) -> Result<Response<pb::TakeoffResponse>, Status> {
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
                (Firmware::Thesis, pb::FlightRoutine::HighLevel) => {
                    return Err(Status::failed_precondition(format!(
                        "{n}: the thesis firmware flies the table-driven routine, not the \
                         high-level commander"
                    )))
                }
                (Firmware::Stock, pb::FlightRoutine::Table) => {
                    return Err(Status::failed_precondition(format!(
                        "{n}: stock firmware has no table-driven routine; use the high-level \
                         commander"
                    )))
                }
                _ => {}
            }
            let pose = match (st.pose, st.mocap_age) {
                (Some(p), Some(age)) if age <= POSE_FRESH => p,
                _ => {
                    return Err(Status::failed_precondition(format!(
                        "{n} is not tracked by mocap (no fresh pose)"
                    )))
                }
            };
            if st
                .battery_v
                .is_some_and(|v| v < super::fleet::BATTERY_LOW_V)
            {
                return Err(Status::failed_precondition(format!(
                    "{n}: the battery is low ({:.2} V)",
                    st.battery_v.unwrap_or(0.0)
                )));
            }
            let at = world([pose.x, pose.y, pose.z]);
            check_geofence(
                self.fence(),
                [at[0], at[1], height],
                &format!("{n}: takeoff to height {height} m"),
            )?;
            plan.push(h);
        }
        let mut done = Vec::new();
        for h in plan {
            h.takeoff_to(height as f32)
                .await
                .map_err(|e| partial(e, h.name(), &done))?;
            done.push(h.name().to_owned());
        }
        Ok(Response::new(pb::TakeoffResponse { names }))
    }

    async fn land(
        &self,
        request: Request<pb::LandRequest>,
    ) -> Result<Response<pb::LandResponse>, Status> {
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
        let mut done = Vec::new();
        for h in plan {
            self.motions.cancel(h.name());
            h.land().await.map_err(|e| partial(e, h.name(), &done))?;
            done.push(h.name().to_owned());
        }
        Ok(Response::new(pb::LandResponse { names }))
    }

    async fn go_to(
        &self,
        request: Request<pb::GoToRequest>,
    ) -> Result<Response<pb::GoToResponse>, Status> {
        let r = request.into_inner();
        let goal = finite_vector(r.position.as_ref(), "position")?;
        let yaw = finite(r.yaw, "yaw")?;
        let secs = duration_in(r.duration, "duration", (0.1, 60.0))?;
        if r.cf.is_empty() {
            return Err(Status::invalid_argument("cf: a Crazyflie name is required"));
        }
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
        let from = current_local(&st)
            .ok_or_else(|| Status::failed_precondition(format!("{}: no setpoint yet", r.cf)))?;
        let (to_p, to_yaw) = if r.relative {
            let here = st
                .pose
                .map(|p| {
                    (
                        sub([p.x, p.y, p.z], st.local_origin.unwrap_or([0.0; 3])),
                        p.yaw,
                    )
                })
                .unwrap_or(from);
            (add(here.0, world_to_ned(goal)), here.1 - yaw as f32)
        } else {
            (world_to_ned(goal), -(wrap(yaw) as f32))
        };
        self.check_goal(&st, to_p, &format!("{}: goal", r.cf))?;
        let distance = f64::from(sub(to_p, from.0).iter().map(|c| c * c).sum::<f32>().sqrt());
        let secs = secs.unwrap_or_else(|| (distance / 0.5).clamp(0.1, 60.0));
        let speed = distance / secs;
        if speed > MAX_SPEED_MPS {
            return Err(Status::invalid_argument(format!(
                "{}: {distance:.2} m in {secs} s is {speed:.2} m/s, above the geofence's \
                 max_speed {MAX_SPEED_MPS} m/s",
                r.cf
            )));
        }
        self.spawn_motion(h, from, (to_p, to_yaw), secs, r.lease_id.clone());
        Ok(Response::new(pb::GoToResponse {}))
    }

    async fn stream_setpoints(
        &self,
        request: Request<Streaming<pb::StreamSetpointsRequest>>,
    ) -> Result<Response<pb::StreamSetpointsResponse>, Status> {
        let mut input = request.into_inner();
        let mut driven: BTreeMap<String, Streamed> = BTreeMap::new();
        let mut received = 0u64;
        let mut superseded = 0u64;
        let result = loop {
            let m = match input.next().await {
                None => break Ok(()),
                Some(Err(e)) => break Err(e),
                Some(Ok(m)) => m,
            };
            received += 1;
            match self.stream_one(&m, &mut driven) {
                Ok(true) => superseded += 1,
                Ok(false) => {}
                Err(e) => break Err(e),
            }
        };
        let failed = result.is_err();
        for s in driven.values() {
            s.slot.end(failed);
        }
        result.map(|()| {
            Response::new(pb::StreamSetpointsResponse {
                received,
                superseded,
            })
        })
    }

    async fn set_local_frame(
        &self,
        request: Request<pb::SetLocalFrameRequest>,
    ) -> Result<Response<pb::SetLocalFrameResponse>, Status> {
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
            if self.motions.active(n) {
                return Err(Status::failed_precondition(format!(
                    "{n}: a go-to is in progress; wait for it to finish"
                )));
            }
            if self.firmware(n) != Firmware::Thesis {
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
        let mut done = Vec::new();
        for (h, o) in plan {
            h.set_local_origin(o)
                .await
                .map_err(|e| partial(e, h.name(), &done))?;
            done.push(h.name().to_owned());
        }
        Ok(Response::new(pb::SetLocalFrameResponse { names }))
    }

    async fn emergency_stop(
        &self,
        request: Request<pb::EmergencyStopRequest>,
    ) -> Result<Response<pb::EmergencyStopResponse>, Status> {
        let r = request.into_inner();
        let targeted = resolve(&self.api, r.target.as_ref(), false)?;
        let mut names = Vec::new();
        let mut unreachable = Vec::new();
        for n in targeted {
            let Ok(h) = self.api.daemon.session(&n) else {
                continue;
            };
            self.motions.cancel(&n);
            h.emergency_stop();
            let link_up = h.status().borrow().health.link_up;
            if link_up {
                names.push(n);
            } else {
                unreachable.push(n);
            }
        }
        tracing::warn!(?names, ?unreachable, reason = %r.reason, "emergency stop");
        // Not recording is fine: the log line above is the record then.
        let _ = self.api.daemon.recording().mark(format!(
            "emergency stop {}: {}",
            names
                .iter()
                .chain(&unreachable)
                .cloned()
                .collect::<Vec<_>>()
                .join(","),
            r.reason
        ));
        Ok(Response::new(pb::EmergencyStopResponse {
            names,
            unreachable,
        }))
    }

    async fn get_geofence(
        &self,
        _request: Request<pb::GetGeofenceRequest>,
    ) -> Result<Response<pb::GetGeofenceResponse>, Status> {
        let f = self.fence();
        let v = |a: [f64; 3]| pb::Vector3 {
            x: a[0],
            y: a[1],
            z: a[2],
        };
        Ok(Response::new(pb::GetGeofenceResponse {
            geofence: Some(pb::Geofence {
                min: Some(v(f.min_m)),
                max: Some(v(f.max_m)),
                max_speed: MAX_SPEED_MPS,
            }),
        }))
    }
}

impl FlightService {
    /// One message of a setpoint stream. Returns whether it replaced an unsent setpoint.
    fn stream_one(
        &self,
        m: &pb::StreamSetpointsRequest,
        driven: &mut BTreeMap<String, Streamed>,
    ) -> Result<bool, Status> {
        if m.cf.is_empty() {
            return Err(Status::invalid_argument("cf: a Crazyflie name is required"));
        }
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
        let st = h.status().borrow().clone();
        let goal = self.setpoint_goal(&st, m.setpoint.as_ref())?;
        check_state(
            &m.cf,
            st.state,
            &[SessionState::Flying],
            "setpoints need FLYING",
        )?;
        self.check_goal(&st, goal.0, &format!("{}: setpoint", m.cf))?;
        self.motions.cancel(&m.cf);
        let s = driven.entry(m.cf.clone()).or_insert_with(|| {
            let slot = Arc::new(Slot::default());
            tokio::spawn(pump(h.clone(), Arc::clone(&slot)));
            Streamed {
                lease_id: lease_id.clone(),
                slot,
            }
        });
        s.lease_id = lease_id;
        Ok(s.slot.put(goal))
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
        .map_err(|e| SessionError::Unavailable(format!("{}: {e}", h.name())))?;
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn geofence_errors_name_the_bound() {
        let f = Geofence::default();
        assert!(check_geofence(&f, [0.0, 0.0, 1.0], "goal").is_ok());
        let e = check_geofence(&f, [0.0, 0.0, 3.0], "goal").unwrap_err();
        assert_eq!(e.code(), tonic::Code::InvalidArgument);
        assert!(e.message().contains("max z = 2.5"), "{}", e.message());
        let e = check_geofence(&f, [-2.5, 0.0, 1.0], "goal").unwrap_err();
        assert!(e.message().contains("min x = -2"), "{}", e.message());
    }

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
    fn angles_wrap_and_quaternions_give_their_yaw() {
        assert!((wrap(3.0 * std::f64::consts::PI) - std::f64::consts::PI).abs() < 1e-12);
        assert!((wrap(-0.5) + 0.5).abs() < 1e-12);
        let h = 0.3_f64;
        let q = pb::Quaternion {
            x: 0.0,
            y: 0.0,
            z: (h / 2.0).sin(),
            w: (h / 2.0).cos(),
        };
        assert!((yaw_of(&q) - h).abs() < 1e-12);
    }
}
