//! The stock services that answer from the vehicle's own state: memory (none), link,
//! platform, supervisor (arming, emergency stop) and localization (external positions and
//! poses into the core's NED position data).

use super::*;

impl Crazyflie {
    /// The memory service with no memories: cflib asks for the count on connect, and the sim
    /// has no EEPROM, decks or trajectory memory to list.
    pub(super) fn mem(&mut self, m: crtp::mem::Mem) {
        use crtp::mem::Mem;
        let reply = match m {
            Mem::GetNbr {} => Mem::GetNbrReply { count: 0 },
            Mem::Read {
                mem_id, address, ..
            } => Mem::ReadReply {
                mem_id,
                address,
                status: Errno::Eio,
                data: ArrayVec::new(),
            },
            Mem::Write {
                mem_id, address, ..
            } => Mem::WriteReply {
                mem_id,
                address,
                status: Errno::Eio,
            },
            _ => {
                self.counters.rx_unsupported += 1;
                return;
            }
        };
        self.push(&Message::Mem(reply), false);
    }

    pub(super) fn link(&mut self, l: Link) {
        match l {
            Link::Echo { data } => self.push(&Message::Link(Link::Echo { data }), false),
            Link::SourceRequest { .. } => {
                self.push(&Message::Link(Link::firmware_source_reply()), false);
            }
            Link::Sink { .. } => {}
            _ => self.counters.rx_unsupported += 1,
        }
    }

    pub(super) fn platform(&mut self, now: SimTime, p: Platform) {
        let text = |s: &str| {
            let mut t = ArrayVec::new();
            let _ = t.try_extend_from_slice(s.as_bytes());
            t
        };
        let reply = match p {
            Platform::ProtocolVersionQuery {} => Platform::ProtocolVersion {
                protocol_version: PROTOCOL_VERSION,
                short_form: false,
            },
            Platform::FirmwareVersionQuery {} => Platform::FirmwareVersion {
                text: text("2025.02 +0 sim"),
            },
            Platform::DeviceTypeQuery {} => Platform::DeviceType { text: text("CF21") },
            Platform::Arm { arm } => {
                let (success, is_armed) = self.arm(now, arm);
                Platform::ArmReply { success, is_armed }
            }
            Platform::CrashRecovery {} => Platform::CrashRecoveryReply {
                success: !self.locked,
                recovered: !self.locked,
            },
            Platform::UserNotification { .. } => Platform::UserNotificationReply {},
            Platform::ContinuousWave { enable } => Platform::ContinuousWave { enable },
            _ => {
                self.counters.rx_unsupported += 1;
                return;
            }
        };
        self.push(&Message::Platform(reply), false);
    }

    pub(super) fn arm(&mut self, now: SimTime, arm: bool) -> (bool, bool) {
        if self.locked || self.estop {
            return (false, self.armed);
        }
        self.armed = arm;
        if !arm {
            self.cut(now);
        }
        (true, self.armed)
    }

    /// Motors off now (a setpoint with base thrust 0), and no source.
    pub(super) fn cut(&mut self, now: SimTime) {
        self.source = Source::None;
        self.hl_finished = true;
        self.send_setpoint(now, false);
    }

    pub(super) fn emergency_stop(&mut self, now: SimTime) {
        self.estop = true;
        self.locked = true;
        self.armed = false;
        self.cut(now);
    }

    /// Supervisor state bits: bit n − 1 is info command n.
    pub fn supervisor_bits(&self) -> u16 {
        let hl_active = matches!(self.source, Source::High(_));
        let flags = [
            !self.locked && !self.estop, // can be armed
            self.armed,
            self.cfg.auto_arm,
            self.armed && !self.locked, // can fly
            self.motors_on,
            false, // tumbled
            self.locked,
            false, // crashed
            hl_active,
            self.hl_finished,
            !hl_active,
        ];
        flags
            .iter()
            .enumerate()
            .fold(0u16, |acc, (i, &b)| acc | (u16::from(b) << i))
    }

    pub(super) fn supervisor(&mut self, now: SimTime, s: Supervisor) {
        let reply = match s {
            Supervisor::Arm { arm } => {
                let (success, is_armed) = self.arm(now, arm);
                Supervisor::ArmReply { success, is_armed }
            }
            Supervisor::Recover {} => Supervisor::RecoverReply {
                success: !self.locked,
                recovered: !self.locked,
            },
            Supervisor::EmergencyStop {} => return self.emergency_stop(now),
            Supervisor::EmergencyStopWatchdog {} => {
                self.estop_wdt = Some(now);
                return;
            }
            Supervisor::InfoQuery { info } => {
                let bits = self.supervisor_bits();
                match info {
                    SupervisorInfo::StateBitfield => Supervisor::StateBitfield { bitfield: bits },
                    other => {
                        let n = info_number(other);
                        Supervisor::InfoReply {
                            info: other,
                            value: n > 0 && bits & (1 << (n - 1)) != 0,
                        }
                    }
                }
            }
            _ => {
                self.counters.rx_unsupported += 1;
                return;
            }
        };
        self.push(&Message::Supervisor(reply), false);
    }

    /// The latest motion-capture frame of this vehicle: its yaw is kept for external positions
    /// that carry none, and with `feed` the frame is also the position data (as a ground
    /// station forwarding mocap would send it).
    pub fn handle_mocap(&mut self, now: SimTime, frame: &MocapFrame, feed: bool) {
        self.mocap_yaw_ned = frame.yaw_rad;
        if feed {
            let p = frame.position_ned_m;
            self.position_ned(now, [p.x, p.y, p.z], frame.yaw_rad);
        }
    }

    /// Position data for the core, NED.
    pub(super) fn position_ned(&mut self, now: SimTime, p: [f64; 3], yaw_ned: f64) {
        self.last_position_enu = Some([p[0], -p[1], -p[2]]);
        let mut buf: ArrayVec<u8, 16> = ArrayVec::new();
        for v in [p[0], p[1], p[2], yaw_ned] {
            let _ = buf.try_extend_from_slice(&(v as f32).to_le_bytes());
        }
        self.send_core(now, 12, 0, &buf, false);
    }

    pub(super) fn position_enu(&mut self, now: SimTime, p: [f32; 3], yaw_enu: Option<f64>) {
        if !finite(&p) {
            self.counters.rx_decode_errors += 1;
            return;
        }
        let yaw_ned = yaw_enu.map_or(self.mocap_yaw_ned, |y| -y);
        self.position_ned(now, enu_to_ned(p.map(f64::from)), yaw_ned);
    }

    pub(super) fn own_id(&self) -> u8 {
        (self.cfg.address & 0xFF) as u8
    }

    pub(super) fn localization(&mut self, now: SimTime, l: Localization) {
        match l {
            Localization::ExtPosition { x_m, y_m, z_m } => {
                self.position_enu(now, [x_m, y_m, z_m], None);
            }
            Localization::ExtPose {
                x_m,
                y_m,
                z_m,
                qx,
                qy,
                qz,
                qw,
            } => {
                if finite(&[qx, qy, qz, qw]) {
                    self.position_enu(now, [x_m, y_m, z_m], Some(quat_yaw([qx, qy, qz, qw])));
                } else {
                    self.counters.rx_decode_errors += 1;
                }
            }
            Localization::ExtPositionPacked { positions } => {
                let id = self.own_id();
                if let Some(p) = positions.iter().find(|p| p.id == id) {
                    self.position_enu(now, p.to_m(), None);
                }
            }
            Localization::ExtPosePacked { poses } => {
                let id = self.own_id();
                if let Some(p) = poses.iter().find(|p| p.id == id) {
                    let pos = [p.x_mm, p.y_mm, p.z_mm].map(|v| f32::from(v) / 1000.0);
                    let q = crtp::quat::decompress(p.quat_compressed);
                    self.position_enu(now, pos, Some(quat_yaw(q)));
                }
            }
            Localization::EmergencyStop {} => self.emergency_stop(now),
            Localization::EmergencyStopWatchdog {} => self.estop_wdt = Some(now),
            _ => self.counters.rx_unsupported += 1,
        }
    }
}

pub(super) fn info_number(i: SupervisorInfo) -> u16 {
    use SupervisorInfo as S;
    match i {
        S::CanBeArmed => 1,
        S::IsArmed => 2,
        S::IsAutoArmed => 3,
        S::CanFly => 4,
        S::IsFlying => 5,
        S::IsTumbled => 6,
        S::IsLocked => 7,
        S::IsCrashed => 8,
        S::HlControlActive => 9,
        S::HlTrajFinished => 10,
        S::HlControlDisabled => 11,
        S::StateBitfield => 12,
    }
}
