//! Motion: what moves a flying vehicle's setpoint over time, advanced on every step (tick or
//! pose) with `now` passed in.
//!
//! - A **go-to** ([`SessionCore::fly_to`]) is a straight-line [`Trajectory`] from the current
//!   setpoint to a goal over a duration; each step puts the setpoint at the point the path has
//!   reached. Its mean speed is held to [`SessionCoreConfig::max_speed_mps`] and its goal to the
//!   geofence. With the high-level commander the vehicle flies it on board (one `go_to2`); the
//!   trajectory then only tracks where the path has got to, for the status and for a stop.
//! - A **setpoint stream** ([`SessionCore::stream_setpoint`]) sets the setpoint directly and
//!   arms a deadline [`SETPOINT_TIMEOUT`] ahead; a step past the deadline holds the vehicle
//!   ([`SessionCore::hold`]) and ends the stream's motion.
//! - With the high-level commander (stock firmware), velocity, hover and full-state setpoints
//!   are streamed as the firmware's own generic setpoints (port 7: velocity world, hover, full
//!   state), which its velocity and feed-forward loops track; a velocity that would carry the
//!   vehicle out of the geofence within [`VELOCITY_LOOKAHEAD`] is replaced by zero velocity.
//!   Any high-level command (a hold, a landing) first stops the stream with the firmware's
//!   notify-setpoints-stop. The thesis commander (port 12) takes positions only: a velocity,
//!   or a hover setpoint with a horizontal velocity or a yaw rate, is refused there, and a
//!   full state is flown as its position and yaw.
//! - A **lease's end** ([`SessionCore::end_lease`]) stops whatever motion is running where it has
//!   got to, then holds or lands the vehicle as the lease asks.
//!
//! Every point a motion commands goes through the one geofence check, [`SessionCore`]'s
//! `check_target`: a trajectory's goal is checked, and the box is convex, so every point of the
//! straight line to it from an already-checked setpoint is inside too.

use super::*;

/// A streamed Crazyflie that gets no new setpoint for this long is held where it is.
pub const SETPOINT_TIMEOUT: Duration = Duration::from_millis(500);
/// A streamed velocity is checked against the geofence this far ahead of the latest pose.
pub const VELOCITY_LOOKAHEAD: Duration = Duration::from_millis(500);
/// The pace of a go-to whose request gives no duration.
pub const GOTO_DEFAULT_SPEED_MPS: f32 = 0.5;
/// The shortest and longest go-to.
pub const GOTO_DURATION_MIN: Duration = Duration::from_millis(100);
pub const GOTO_DURATION_MAX: Duration = Duration::from_secs(60);

/// A straight line from one setpoint to another (global NED), flown over `duration`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Trajectory {
    pub from_m: [f32; 3],
    pub from_yaw_rad: f32,
    pub to_m: [f32; 3],
    pub to_yaw_rad: f32,
    pub start: Duration,
    pub duration: Duration,
}

impl Trajectory {
    /// Where the path is at `now`, its heading, and whether it has arrived. The yaw turns the
    /// short way round; the last point is exactly the goal.
    pub fn at(&self, now: Duration) -> ([f32; 3], f32, bool) {
        let elapsed = now.saturating_sub(self.start);
        if elapsed >= self.duration || self.duration.is_zero() {
            return (self.to_m, self.to_yaw_rad, true);
        }
        let f = (elapsed.as_secs_f64() / self.duration.as_secs_f64()) as f32;
        let p = [0, 1, 2].map(|k| {
            let a = self.from_m.get(k).copied().unwrap_or(0.0);
            let b = self.to_m.get(k).copied().unwrap_or(0.0);
            a + (b - a) * f
        });
        let turn = wrap_angle(self.to_yaw_rad - self.from_yaw_rad);
        (p, self.from_yaw_rad + turn * f, false)
    }
}

/// Wrap an angle into (−π, π].
pub fn wrap_angle(a: f32) -> f32 {
    let t = std::f32::consts::TAU;
    let r = a.rem_euclid(t);
    if r > std::f32::consts::PI {
        r - t
    } else {
        r
    }
}

/// The motion running on a session (module docs).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum Motion {
    /// The setpoint stays where it is.
    #[default]
    Idle,
    /// A go-to in progress.
    GoTo(Trajectory),
    /// A setpoint stream; past `deadline` without a new setpoint the vehicle is held.
    Stream { deadline: Duration },
}

/// Which motion runs, for the status.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum MotionKind {
    #[default]
    Idle,
    GoTo,
    Stream,
}

impl Motion {
    pub fn kind(&self) -> MotionKind {
        match self {
            Motion::Idle => MotionKind::Idle,
            Motion::GoTo(_) => MotionKind::GoTo,
            Motion::Stream { .. } => MotionKind::Stream,
        }
    }
}

/// A go-to request, NED, already converted from the API's frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GoTo {
    /// The goal (local coordinates while the local frame is on) or, with `relative`, an offset
    /// from the latest pose.
    pub pos_m: [f32; 3],
    /// The heading, or with `relative` a turn from the current heading.
    pub yaw_rad: f32,
    pub relative: bool,
    /// `None`: distance / [`GOTO_DEFAULT_SPEED_MPS`], within the duration range.
    pub duration: Option<Duration>,
}

/// One streamed setpoint, NED, already converted from the API's frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum StreamSetpoint {
    /// Hold a position (local coordinates while the local frame is on) and a heading.
    Position { pos_m: [f32; 3], yaw_rad: f32 },
    /// Fly at a world velocity (NED, m/s) and yaw rate (NED: positive clockwise seen from
    /// above, rad/s).
    Velocity {
        vel_mps: [f32; 3],
        yaw_rate_rps: f32,
    },
    /// Stay at a height (metres above the floor, or above the local origin while the local
    /// frame is on; positive up) drifting at a velocity in the heading frame (x forward, y
    /// right, m/s) and turning at a yaw rate (NED, rad/s).
    Hover {
        vx_mps: f32,
        vy_mps: f32,
        yaw_rate_rps: f32,
        height_m: f32,
    },
    /// A full state reference, NED: position, velocity, acceleration, the body-to-world
    /// orientation `[x, y, z, w]` (body x forward, y right, z down) and body rates.
    FullState {
        pos_m: [f32; 3],
        vel_mps: [f32; 3],
        acc_mps2: [f32; 3],
        quat: [f32; 4],
        rates_rps: [f32; 3],
    },
}

/// Yaw of a body-to-world quaternion `[x, y, z, w]` (about the world z axis).
fn quat_yaw(q: [f32; 4]) -> f32 {
    let [x, y, z, w] = q;
    (2.0 * (w * z + x * y)).atan2(1.0 - 2.0 * (y * y + z * z))
}

/// NED → the stock firmware's z-up frame, for vectors (and rates, and a quaternion's vector
/// part): a half turn about x.
fn zup(v: [f32; 3]) -> [f32; 3] {
    [v[0], -v[1], -v[2]]
}

/// What a lease's end asks of the vehicles it covered.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum LeaseEnd {
    /// Preempted: stop the motion where it is and leave the rest to the new holder.
    Stop,
    /// Stop and stay where it was sent.
    Hold,
    /// Stop and land.
    Land,
}

impl SessionCore {
    /// The running motion.
    pub fn motion(&self) -> Motion {
        self.motion
    }

    /// Fly a straight line to `g` (module docs). Replaces any running motion.
    pub fn fly_to(&mut self, now: Duration, g: GoTo) -> Result<(), SessionError> {
        if !finite3(g.pos_m) || !g.yaw_rad.is_finite() {
            return Err(SessionError::InvalidArgument(
                "position and yaw must be finite".into(),
            ));
        }
        self.require_flying()?;
        // Where the vehicle is commanded to be now: the setpoint (where a running go-to has
        // got to), else the pose.
        let (from, from_yaw) = match (self.setpoint, self.pose) {
            (Some(s), _) => (s.pos_m, s.yaw_rad),
            (None, Some(p)) => ([p.x, p.y, p.z], p.yaw),
            (None, None) => {
                return Err(SessionError::FailedPrecondition("no setpoint yet".into()));
            }
        };
        let o = self.origin_or_zero();
        let (goal_local, yaw) = if g.relative {
            let (here, here_yaw) = match self.pose {
                Some(p) => ([p.x, p.y, p.z], p.yaw),
                None => (from, from_yaw),
            };
            (
                [
                    here[0] - o[0] + g.pos_m[0],
                    here[1] - o[1] + g.pos_m[1],
                    here[2] - o[2] + g.pos_m[2],
                ],
                here_yaw + g.yaw_rad,
            )
        } else {
            (g.pos_m, g.yaw_rad)
        };
        let to = self.check_target(goal_local, yaw, "goal")?;
        let distance = from
            .iter()
            .zip(&to)
            .map(|(a, b)| (a - b) * (a - b))
            .sum::<f32>()
            .sqrt();
        let duration = match g.duration {
            Some(d) => d,
            None => Duration::from_secs_f32(distance / GOTO_DEFAULT_SPEED_MPS)
                .clamp(GOTO_DURATION_MIN, GOTO_DURATION_MAX),
        };
        if !(GOTO_DURATION_MIN..=GOTO_DURATION_MAX).contains(&duration) {
            return Err(SessionError::InvalidArgument(format!(
                "duration {duration:?} is outside {GOTO_DURATION_MIN:?}-{GOTO_DURATION_MAX:?}"
            )));
        }
        let secs = duration.as_secs_f32();
        let speed = distance / secs;
        let limit = self.config.max_speed_mps;
        if speed > limit {
            return Err(SessionError::InvalidArgument(format!(
                "{distance:.2} m in {secs} s is {speed:.2} m/s, above the geofence's max_speed \
                 {limit} m/s"
            )));
        }
        let to_yaw = wrap_angle(yaw);
        let base = self.setpoint.map(|s| s.base_thrust).unwrap_or(0);
        self.motion = Motion::GoTo(Trajectory {
            from_m: from,
            from_yaw_rad: from_yaw,
            to_m: to,
            to_yaw_rad: to_yaw,
            start: now,
            duration,
        });
        if self.hlc() {
            // The stock firmware flies the line on board; the setpoint follows it in the status.
            self.emit_hlc_go_to_over(to, to_yaw, secs);
            self.setpoint = Some(PositionSetpoint {
                pos_m: from,
                yaw_rad: from_yaw,
                base_thrust: base,
            });
        }
        Ok(())
    }

    /// One setpoint of a stream: set it now and move the stream's deadline on.
    pub fn stream_setpoint(
        &mut self,
        now: Duration,
        sp: StreamSetpoint,
    ) -> Result<(), SessionError> {
        let finite = match sp {
            StreamSetpoint::Position { pos_m, yaw_rad } => finite3(pos_m) && yaw_rad.is_finite(),
            StreamSetpoint::Velocity {
                vel_mps,
                yaw_rate_rps,
            } => finite3(vel_mps) && yaw_rate_rps.is_finite(),
            StreamSetpoint::Hover {
                vx_mps,
                vy_mps,
                yaw_rate_rps,
                height_m,
            } => [vx_mps, vy_mps, yaw_rate_rps, height_m]
                .iter()
                .all(|v| v.is_finite()),
            StreamSetpoint::FullState {
                pos_m,
                vel_mps,
                acc_mps2,
                quat,
                rates_rps,
            } => {
                finite3(pos_m)
                    && finite3(vel_mps)
                    && finite3(acc_mps2)
                    && finite3(rates_rps)
                    && quat.iter().all(|v| v.is_finite())
            }
        };
        if !finite {
            return Err(SessionError::InvalidArgument(
                "every setpoint value must be finite".into(),
            ));
        }
        if self.hlc() {
            self.stream_generic(now, sp)?;
        } else {
            self.stream_thesis(now, sp)?;
        }
        self.motion = Motion::Stream {
            deadline: now + SETPOINT_TIMEOUT,
        };
        Ok(())
    }

    /// The thesis commander: everything becomes a position setpoint, or is refused.
    fn stream_thesis(&mut self, now: Duration, sp: StreamSetpoint) -> Result<(), SessionError> {
        let no_velocity_loop = || {
            SessionError::FailedPrecondition(
                "the thesis firmware's commander (port 12) takes positions only; it has no \
                 velocity loop: send position setpoints"
                    .into(),
            )
        };
        let (pos, yaw) = match sp {
            StreamSetpoint::Position { pos_m, yaw_rad } => (pos_m, yaw_rad),
            StreamSetpoint::Velocity { .. } => return Err(no_velocity_loop()),
            StreamSetpoint::Hover {
                vx_mps,
                vy_mps,
                yaw_rate_rps,
                height_m,
            } => {
                if vx_mps != 0.0 || vy_mps != 0.0 || yaw_rate_rps != 0.0 {
                    return Err(no_velocity_loop());
                }
                let o = self.origin_or_zero();
                let (here, yaw) = match (self.setpoint, self.pose) {
                    (Some(s), _) => (s.pos_m, s.yaw_rad),
                    (None, Some(p)) => ([p.x, p.y, p.z], p.yaw),
                    (None, None) => {
                        return Err(SessionError::FailedPrecondition(
                            "no setpoint or pose to hover from".into(),
                        ))
                    }
                };
                ([here[0] - o[0], here[1] - o[1], -height_m], yaw)
            }
            // The feed-forward terms have nowhere to go on port 12 (module docs).
            StreamSetpoint::FullState { pos_m, quat, .. } => (pos_m, quat_yaw(quat)),
        };
        self.go_to(now, pos, yaw)
    }

    /// The high-level commander: positions are its go-tos; the rest are generic setpoints.
    fn stream_generic(&mut self, now: Duration, sp: StreamSetpoint) -> Result<(), SessionError> {
        use crtp::generic::GenericSetpoint as G;
        let legacy = self
            .protocol_version
            .is_some_and(|v| v < crtp::generic::NON_INVERTED_YAW_SINCE);
        // The stock frame turns the other way round; legacy types negate the yaw rate again.
        let yaw_rate_dps = |r_ned: f32| {
            let zup = -r_ned.to_degrees();
            if legacy {
                -zup
            } else {
                zup
            }
        };
        match sp {
            StreamSetpoint::Position { pos_m, yaw_rad } => self.go_to(now, pos_m, yaw_rad),
            StreamSetpoint::Velocity {
                vel_mps,
                yaw_rate_rps,
            } => {
                self.require_flying()?;
                let [vx, vy, vz] = zup(vel_mps);
                let g = if legacy {
                    G::VelocityWorldLegacy {
                        vx_mps: vx,
                        vy_mps: vy,
                        vz_mps: vz,
                        yawrate_dps: yaw_rate_dps(yaw_rate_rps),
                    }
                } else {
                    G::VelocityWorld {
                        vx_mps: vx,
                        vy_mps: vy,
                        vz_mps: vz,
                        yawrate_dps: yaw_rate_dps(yaw_rate_rps),
                    }
                };
                self.start_generic(now, g, vel_mps)
            }
            StreamSetpoint::Hover {
                vx_mps,
                vy_mps,
                yaw_rate_rps,
                height_m,
            } => {
                self.require_flying()?;
                let Some(p) = self.fresh_pose(now) else {
                    return Err(SessionError::FailedPrecondition(
                        "no fresh pose to check the hover against the geofence".into(),
                    ));
                };
                check_fence(
                    &self.config.geofence,
                    [p.x, p.y, -height_m],
                    "setpoint.hover.z",
                )?;
                // The heading frame's velocity in the world, for the look-ahead.
                let (s, c) = p.yaw.sin_cos();
                let world = [c * vx_mps - s * vy_mps, s * vx_mps + c * vy_mps, 0.0];
                let g = if legacy {
                    G::HoverLegacy {
                        vx_mps,
                        vy_mps: -vy_mps,
                        yawrate_dps: yaw_rate_dps(yaw_rate_rps),
                        z_m: height_m,
                    }
                } else {
                    G::Hover {
                        vx_mps,
                        vy_mps: -vy_mps,
                        yawrate_dps: yaw_rate_dps(yaw_rate_rps),
                        z_m: height_m,
                    }
                };
                self.start_generic(now, g, world)
            }
            StreamSetpoint::FullState {
                pos_m,
                vel_mps,
                acc_mps2,
                quat,
                rates_rps,
            } => {
                let g_pos = self.check_target(pos_m, quat_yaw(quat), "setpoint")?;
                self.require_flying()?;
                let [x, y, z, w] = quat;
                let g = G::full_state(
                    zup(g_pos),
                    zup(vel_mps),
                    zup(acc_mps2),
                    [x, -y, -z, w],
                    zup(rates_rps),
                )
                .map_err(|e| SessionError::InvalidArgument(format!("full state: {e}")))?;
                self.start_generic(now, g, vel_mps)
            }
        }
    }

    /// Stream `g`, or zero velocity if `vel_ned` would leave the geofence within the
    /// look-ahead.
    fn start_generic(
        &mut self,
        now: Duration,
        g: crtp::generic::GenericSetpoint,
        vel_ned: [f32; 3],
    ) -> Result<(), SessionError> {
        self.motion = Motion::Idle;
        if self.leaves_fence(now, vel_ned) {
            self.emit_zero_velocity();
        } else {
            self.emit_generic(g, vel_ned);
        }
        Ok(())
    }

    /// Whether flying at `vel_ned` from the latest fresh pose leaves the geofence within
    /// [`VELOCITY_LOOKAHEAD`]. Without a fresh pose nothing can be known: it counts as
    /// leaving (the stale-mocap policy takes over from there).
    fn leaves_fence(&self, now: Duration, vel_ned: [f32; 3]) -> bool {
        if vel_ned == [0.0; 3] {
            return false;
        }
        let Some(p) = self.fresh_pose(now) else {
            return true;
        };
        let t = VELOCITY_LOOKAHEAD.as_secs_f32();
        let ahead = [
            p.x + vel_ned[0] * t,
            p.y + vel_ned[1] * t,
            p.z + vel_ned[2] * t,
        ];
        !self.config.geofence.contains_ned(ahead.map(f64::from))
    }

    /// Stream zero velocity (and no turn): the stock firmware holds still.
    pub(super) fn emit_zero_velocity(&mut self) {
        use crtp::generic::GenericSetpoint as G;
        let legacy = self
            .protocol_version
            .is_some_and(|v| v < crtp::generic::NON_INVERTED_YAW_SINCE);
        let g = if legacy {
            G::VelocityWorldLegacy {
                vx_mps: 0.0,
                vy_mps: 0.0,
                vz_mps: 0.0,
                yawrate_dps: 0.0,
            }
        } else {
            G::VelocityWorld {
                vx_mps: 0.0,
                vy_mps: 0.0,
                vz_mps: 0.0,
                yawrate_dps: 0.0,
            }
        };
        tracing::info!("velocity setpoint stopped at the geofence (zero velocity)");
        self.emit_generic(g, [0.0; 3]);
    }

    /// The stream that drove this vehicle ended. A failed stream holds it now; a closed one is
    /// held at its deadline, as if the next setpoint never came.
    pub fn end_stream(&mut self, now: Duration, failed: bool) {
        if let Motion::Stream { deadline } = self.motion {
            if failed {
                self.motion = Motion::Stream {
                    deadline: deadline.min(now),
                };
                self.advance_motion(now);
            }
        }
    }

    /// A lease covering this vehicle ended: stop the motion where it has got to, then apply
    /// what the lease asks. On the ground nothing happens; a takeoff goes on to its height
    /// when held.
    pub fn end_lease(&mut self, now: Duration, end: LeaseEnd) -> Result<(), SessionError> {
        if self.piloted() {
            return self.pilot_end(now, end);
        }
        // Bring the setpoint up to now before stopping, so it stops where the path is.
        self.advance_motion(now);
        let was = std::mem::take(&mut self.motion);
        if !matches!(self.state, SessionState::TakingOff | SessionState::Flying) {
            return Ok(());
        }
        match end {
            LeaseEnd::Stop | LeaseEnd::Hold => {
                if end == LeaseEnd::Stop && was == Motion::Idle {
                    return Ok(());
                }
                self.hold(now)
            }
            LeaseEnd::Land => self.land(now),
        }
    }

    /// Advance the running motion to `now` (module docs).
    pub(super) fn advance_motion(&mut self, now: Duration) {
        if self.state != SessionState::Flying {
            self.motion = Motion::Idle;
            return;
        }
        match self.motion {
            Motion::Idle => {}
            Motion::GoTo(t) => {
                let (p, yaw, done) = t.at(now);
                let base = self.setpoint.map(|s| s.base_thrust).unwrap_or(0);
                self.setpoint = Some(PositionSetpoint {
                    pos_m: p,
                    yaw_rad: yaw,
                    base_thrust: base,
                });
                if !self.hlc() {
                    self.emit_setpoint(false);
                }
                if done {
                    self.motion = Motion::Idle;
                }
            }
            Motion::Stream { deadline } => {
                if let Some(v) = self.generic {
                    if self.leaves_fence(now, v) {
                        self.emit_zero_velocity();
                    }
                }
                if now >= deadline {
                    tracing::info!("no setpoint for {SETPOINT_TIMEOUT:?}: holding");
                    self.motion = Motion::Idle;
                    if let Err(e) = self.hold(now) {
                        tracing::warn!(%e, "hold after the setpoint stream failed");
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests;
