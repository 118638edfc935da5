//! The commanders: streamed setpoints (ports 3 and 7) with their watchdogs, the high-level
//! commander's smooth segments with group masks, and the arbitration that turns either into
//! the position target and base thrust the core gets on port 12 channel 1.

use super::*;

/// The last part of a motors-off landing (by time) in which the base thrust may ease down;
/// see `Crazyflie::base_thrust`.
const LANDING_EASE_FRACTION: f64 = 0.15;
/// The height above the landing's end (by the position the vehicle was last given) below which
/// it eases: ground effect is 2 % of the thrust there (hubs 4 cm up) and a third at the floor.
const LANDING_EASE_HEIGHT_M: f64 = 0.03;
/// The fraction of the hover trim the base thrust eases to at the end, on the floor: with the
/// 4/3 of ground effect there, 0.8 of the weight before the z loop's share.
const LANDING_END_THRUST: f64 = 0.6;

impl Crazyflie {
    pub(super) fn stream(&mut self, now: SimTime, sp: Stream) {
        self.source = Source::Stream { sp, at: now };
        self.hl_finished = true;
    }

    pub(super) fn generic(&mut self, now: SimTime, g: GenericSetpoint) {
        use GenericSetpoint as G;
        let sp = match g {
            G::Stop {} => Stream::Stop,
            G::Position {
                x_m,
                y_m,
                z_m,
                yaw_deg,
            } if finite(&[x_m, y_m, z_m, yaw_deg]) => Stream::Position {
                pos: [x_m, y_m, z_m].map(f64::from),
                yaw: f64::from(yaw_deg).to_radians(),
            },
            G::VelocityWorld {
                vx_mps,
                vy_mps,
                vz_mps,
                yawrate_dps,
            }
            | G::VelocityWorldLegacy {
                vx_mps,
                vy_mps,
                vz_mps,
                yawrate_dps,
            } if finite(&[vx_mps, vy_mps, vz_mps, yawrate_dps]) => {
                // Protocol ≤ 8 clients send the yaw rate negated; the firmware inverts it back.
                let sign = if matches!(g, G::VelocityWorldLegacy { .. }) {
                    -1.0
                } else {
                    1.0
                };
                Stream::Velocity {
                    vel: [vx_mps, vy_mps, vz_mps].map(f64::from),
                    yaw_rate: sign * f64::from(yawrate_dps).to_radians(),
                }
            }
            G::Hover {
                vx_mps,
                vy_mps,
                yawrate_dps,
                z_m,
            } if finite(&[vx_mps, vy_mps, yawrate_dps, z_m]) => Stream::Hover {
                v_body: [f64::from(vx_mps), f64::from(vy_mps)],
                yaw_rate: f64::from(yawrate_dps).to_radians(),
                z: f64::from(z_m),
            },
            G::HoverLegacy {
                vx_mps,
                vy_mps,
                yawrate_dps,
                z_m,
            } if finite(&[vx_mps, vy_mps, yawrate_dps, z_m]) => Stream::Hover {
                v_body: [f64::from(vx_mps), f64::from(vy_mps)],
                yaw_rate: -f64::from(yawrate_dps).to_radians(),
                z: f64::from(z_m),
            },
            G::FullState {
                x_mm,
                y_mm,
                z_mm,
                quat_compressed,
                ..
            } => Stream::Position {
                pos: [x_mm, y_mm, z_mm].map(|v| f64::from(v) / 1000.0),
                yaw: quat_yaw(crtp::quat::decompress(quat_compressed)),
            },
            G::NotifySetpointsStop { .. } => {
                // Back to the lowest priority: the high-level commander takes over, holding
                // where the stream left the vehicle until it is given a new command.
                match (self.source, self.target) {
                    (
                        Source::Stream {
                            sp: Stream::Stop, ..
                        },
                        _,
                    ) => self.source = Source::None,
                    (Source::Stream { .. }, Some(t)) if self.motors_on => {
                        self.source = Source::High(Segment::new(now, 0.0, t, t, Finish::Hold));
                    }
                    _ => {}
                }
                return;
            }
            _ => {
                self.counters.rx_unsupported += 1;
                return;
            }
        };
        self.stream(now, sp);
    }

    /// Where the vehicle was last told it is: positions that came as external positions or the
    /// sim's own mocap feed; else what a ground station sent the core itself on port 12
    /// (radiod does), which the core keeps as its position.
    fn measured_position_enu(&self) -> Option<[f64; 3]> {
        self.last_position_enu.or_else(|| {
            let c = self.core.log();
            c.have_position.then(|| {
                let q = c.position_ned_m.map(f64::from);
                [q[0], -q[1], -q[2]]
            })
        })
    }

    pub(super) fn current_pose(&self) -> [f64; 4] {
        if let Some(t) = self.target {
            return t;
        }
        // A stock command starts where the vehicle is, not at 0.
        let p = self.measured_position_enu().unwrap_or([0.0; 3]);
        [p[0], p[1], p[2], -self.mocap_yaw_ned]
    }

    pub(super) fn high_level(&mut self, now: SimTime, h: HighLevel, (b1, b2): (u8, u8)) {
        use HighLevel as H;
        let command = h.command();
        let own =
            crtp::hlc::GroupMask(self.params.get_known(self.params.known().hl_group_mask) as u8);
        let result = self.high_level_inner(now, h, own);
        self.push(
            &Message::HighLevel(H::Reply {
                command,
                request_byte1: b1,
                request_byte2: b2,
                result: result.into(),
            }),
            false,
        );
    }

    pub(super) fn high_level_inner(
        &mut self,
        now: SimTime,
        h: HighLevel,
        own: crtp::hlc::GroupMask,
    ) -> u8 {
        use HighLevel as H;
        let group = match &h {
            H::Takeoff { group_mask, .. }
            | H::Land { group_mask, .. }
            | H::Stop { group_mask }
            | H::GoTo { group_mask, .. }
            | H::Takeoff2 { group_mask, .. }
            | H::Land2 { group_mask, .. }
            | H::TakeoffWithVelocity { group_mask, .. }
            | H::LandWithVelocity { group_mask, .. }
            | H::GoTo2 { group_mask, .. }
            | H::Spiral { group_mask, .. }
            | H::StartTrajectory { group_mask, .. }
            | H::StartTrajectory2 { group_mask, .. } => Some(*group_mask),
            _ => None,
        };
        if let Some(g) = group {
            if !g.selects(own) {
                return 0;
            }
        }
        if self
            .params
            .get_known(self.params.known().commander_en_high_level)
            == 0.0
        {
            return Errno::Enoexec.code();
        }
        let blocked = self.locked || self.estop || !self.armed;
        let cur = self.current_pose();
        let yaw_or = |yaw: f32, use_current: bool| {
            if use_current {
                cur[3]
            } else {
                f64::from(yaw)
            }
        };
        let seg = match h {
            H::Stop { .. } => {
                self.cut(now);
                return 0;
            }
            H::SetGroupMask { .. } => return 0,
            _ if blocked => return Errno::Ebusy.code(),
            H::Takeoff {
                height_m,
                duration_s,
                ..
            }
            | H::Land {
                height_m,
                duration_s,
                ..
            } => self.vertical(
                now,
                cur,
                f64::from(height_m),
                cur[3],
                f64::from(duration_s),
                matches!(h, H::Land { .. }),
            ),
            H::Takeoff2 {
                height_m,
                yaw_rad,
                use_current_yaw,
                duration_s,
                ..
            }
            | H::Land2 {
                height_m,
                yaw_rad,
                use_current_yaw,
                duration_s,
                ..
            } => self.vertical(
                now,
                cur,
                f64::from(height_m),
                yaw_or(yaw_rad, use_current_yaw),
                f64::from(duration_s),
                matches!(h, H::Land2 { .. }),
            ),
            H::TakeoffWithVelocity {
                height_m,
                height_is_relative,
                yaw_rad,
                use_current_yaw,
                velocity_mps,
                ..
            }
            | H::LandWithVelocity {
                height_m,
                height_is_relative,
                yaw_rad,
                use_current_yaw,
                velocity_mps,
                ..
            } => {
                let landing = matches!(h, H::LandWithVelocity { .. });
                let dz = f64::from(height_m);
                let z = match (height_is_relative, landing) {
                    (false, _) => dz,
                    (true, false) => cur[2] + dz,
                    (true, true) => cur[2] - dz,
                };
                let v = if velocity_mps > 0.0 {
                    f64::from(velocity_mps)
                } else if landing {
                    self.params.get_known(self.params.known().hl_vland)
                } else {
                    self.params.get_known(self.params.known().hl_vtoff)
                };
                let d = (z - cur[2]).abs() / v.max(0.01);
                self.vertical(now, cur, z, yaw_or(yaw_rad, use_current_yaw), d, landing)
            }
            H::GoTo {
                relative,
                x_m,
                y_m,
                z_m,
                yaw_rad,
                duration_s,
                ..
            }
            | H::GoTo2 {
                relative,
                x_m,
                y_m,
                z_m,
                yaw_rad,
                duration_s,
                ..
            } => {
                let linear = matches!(h, H::GoTo2 { linear: true, .. });
                if !self.motors_on {
                    // Not flying: a go-to would start from the floor; the firmware refuses too.
                    return Errno::Ebusy.code();
                }
                let mut end = [x_m, y_m, z_m, yaw_rad].map(f64::from);
                if relative {
                    for (e, c) in end.iter_mut().zip(cur) {
                        *e += c;
                    }
                }
                if !end.iter().all(|v| v.is_finite()) {
                    return Errno::Einval.code();
                }
                let seg = Segment::new(now, f64::from(duration_s), cur, end, Finish::Hold);
                if linear {
                    seg.linear()
                } else {
                    seg
                }
            }
            _ => {
                self.counters.rx_unsupported += 1;
                return Errno::Enoexec.code();
            }
        };
        self.hl_finished = false;
        self.source = Source::High(seg);
        0
    }

    pub(super) fn vertical(
        &self,
        now: SimTime,
        cur: [f64; 4],
        z: f64,
        yaw: f64,
        duration_s: f64,
        landing: bool,
    ) -> Segment {
        let finish = if landing && z < 0.1 {
            Finish::MotorsOff
        } else {
            Finish::Hold
        };
        Segment::new(now, duration_s, cur, [cur[0], cur[1], z, yaw], finish)
    }

    /// The base thrust of the setpoint at `now`: the hover trim, except at the end of a landing
    /// that ends with the motors off, where it eases down to [`LANDING_END_THRUST`] of the
    /// trim by the product of two ramps, one over the last [`LANDING_EASE_FRACTION`] of the
    /// landing's time and one over the last [`LANDING_EASE_HEIGHT_M`] above its end. Near the
    /// floor ground effect adds up to a third to the thrust (cf2-realistic); with the full trim
    /// the z loop's slow integrator left the vehicle floating a centimetre or more up, or
    /// bouncing off the floor, until the cut, and it then fell (`docs/sim.md`, "Takeoff and
    /// landing"). Both ramps, so that neither a vehicle that has already touched down before
    /// the last part (one without ground effect, slow enough) nor one still high at the end (a
    /// landing too fast to follow) is pushed down harder.
    fn base_thrust(&self, now: SimTime) -> u16 {
        let hover = self.cfg.hover_thrust;
        let Source::High(seg) = self.source else {
            return hover;
        };
        if seg.finish != Finish::MotorsOff || seg.duration_ns == 0 {
            return hover;
        }
        let Some(height) = self.measured_position_enu().map(|p| p[2] - seg.end[2]) else {
            return hover;
        };
        let elapsed = now.as_nanos().saturating_sub(seg.t0.as_nanos()) as f64;
        let f = elapsed / seg.duration_ns as f64;
        let by_time = ((f - (1.0 - LANDING_EASE_FRACTION)) / LANDING_EASE_FRACTION).clamp(0.0, 1.0);
        let by_height = 1.0 - (height / LANDING_EASE_HEIGHT_M).clamp(0.0, 1.0);
        let cut = (1.0 - LANDING_END_THRUST) * by_time * by_height;
        (f64::from(hover) * (1.0 - cut)).round() as u16
    }

    pub(super) fn send_setpoint(&mut self, now: SimTime, on: bool) {
        let reset = on && !self.motors_on;
        self.motors_on = on;
        if !on {
            self.target = None;
        }
        let t = self.target.unwrap_or_else(|| self.current_pose());
        let ned = enu_to_ned([t[0], t[1], t[2]]);
        let sp = crtp::thesis::ThesisCommander::Setpoint {
            x_m: ned[0] as f32,
            y_m: ned[1] as f32,
            z_m: ned[2] as f32,
            yaw_rad: -t[3] as f32,
            base_thrust: if on { self.base_thrust(now) } else { 0 },
            reset_controllers: reset,
            // The emulated stock commander decides itself when to fly (arming, locks,
            // estop): every setpoint that spins the motors may arm the core.
            arm: on,
            reserved_flags: 0,
        };
        // Only a non-finite pose fails to encode; the core is better without it.
        if let Ok(raw) = crtp::message::Service::to_raw(&sp) {
            self.send_core(now, 12, 1, &raw.payload, false);
        }
    }

    /// The commander's decision for this tick: the position target, or `None` for motors off.
    pub(super) fn command(&mut self, now: SimTime, dt_s: f64) -> Option<[f64; 4]> {
        if let Some(t) = self.estop_wdt {
            if now.as_nanos().saturating_sub(t.as_nanos()) > ESTOP_WDT {
                self.estop_wdt = None;
                self.emergency_stop(now);
            }
        }
        // `stabilizer.stop` is the stock firmware's "motors off while set".
        let stop = self.params.known().stabilizer_stop;
        if self.locked || self.estop || !self.armed || self.params.get_known(stop) != 0.0 {
            return None;
        }
        match self.source {
            Source::None => None,
            Source::High(seg) => {
                let s = seg.sample(now);
                if s.finished {
                    self.hl_finished = true;
                    if seg.finish == Finish::MotorsOff {
                        self.source = Source::None;
                        return None;
                    }
                }
                Some(s.pos)
            }
            Source::Stream { sp, at } => {
                let age = now.as_nanos().saturating_sub(at.as_nanos());
                if age > WDT_SHUTDOWN {
                    if self.motors_on {
                        self.locked = true;
                        self.console("SYS: commander watchdog: Locked\n");
                    }
                    self.source = Source::None;
                    return None;
                }
                // The pose now, only where a target is taken from it (it reads the core's
                // log when no external position has come).
                let cur = self.current_pose();
                if age > WDT_LEVEL_OUT {
                    return self.motors_on.then_some(cur);
                }
                match sp {
                    Stream::Stop => None,
                    Stream::Position { pos, yaw } => Some([pos[0], pos[1], pos[2], yaw]),
                    Stream::Velocity { vel, yaw_rate } => Some([
                        cur[0] + vel[0] * dt_s,
                        cur[1] + vel[1] * dt_s,
                        cur[2] + vel[2] * dt_s,
                        cur[3] + yaw_rate * dt_s,
                    ]),
                    Stream::Hover {
                        v_body,
                        yaw_rate,
                        z,
                    } => {
                        let (s, c) = cur[3].sin_cos();
                        Some([
                            cur[0] + (c * v_body[0] - s * v_body[1]) * dt_s,
                            cur[1] + (s * v_body[0] + c * v_body[1]) * dt_s,
                            z,
                            cur[3] + yaw_rate * dt_s,
                        ])
                    }
                }
            }
        }
    }
}
