//! Port 8, channel 0: the high-level commander. Uplink `[cmd u8, ...]`; f32 unless stated, all
//! floats finite; `g` = group mask u8; flags are u8.
//!
//! | cmd | kind | after cmd | bytes |
//! |---|---|---|---|
//! | 0 | `set_group_mask` | g (the vehicle's new mask) | 2 |
//! | 1 | `takeoff` (deprecated) | g, height m, duration s | 10 |
//! | 2 | `land` (deprecated) | as 1 | 10 |
//! | 3 | `stop` | g | 2 |
//! | 4 | `go_to` (protocol < 8) | g, relative, x, y, z m, yaw rad, duration s | 23 |
//! | 5 | `start_trajectory` (protocol < 10) | g, relative, reversed, traj id u8, time scale | 9 |
//! | 6 | `define_trajectory` | traj id u8, location u8, type u8, offset u32, n pieces u8 (no group) | 9 |
//! | 7 | `takeoff2` | g, height m, yaw rad, use current yaw, duration s | 15 |
//! | 8 | `land2` | as 7 | 15 |
//! | 9 | `takeoff_with_velocity` | g, height m, height is relative, yaw rad, use current yaw, velocity m/s | 16 |
//! | 10 | `land_with_velocity` | as 9 | 16 |
//! | 11 | `spiral` (protocol ≥ 8) | g, sideways, clockwise, phi rad, r0 m, rf m, dz m, duration s | 24 |
//! | 12 | `go_to2` (protocol ≥ 8) | g, relative, linear, x, y, z m, yaw rad, duration s | 24 |
//! | 13 | `start_trajectory2` (protocol ≥ 10) | g, relative position, relative yaw, reversed, traj id, time scale | 10 |
//!
//! Downlink on the same channel, `reply`: `[cmd, byte 1, byte 2, result]`, where bytes 1–2 are
//! whatever the request had there and `result` is an errno ([`Status`]: 0 ok, `EBUSY` when the
//! supervisor blocks, `ENOEXEC` for an unknown command or bad trajectory).
//!
//! The group mask ([`GroupMask`]) lets one broadcast packet address a subset of a swarm: 0 means
//! every vehicle, otherwise a vehicle acts if `mask & its hlCommander.groupmask != 0`.
//!
//! Flag bytes decode any non-zero value as `true`, as the firmware does, and encode as 1.

use crate::error::{DecodeError, EncodeError};
use crate::header::{Channel, Direction, Port};
use crate::message::Service;
use crate::thesis::Status;
use crate::wire::{Reader, Writer};

/// A high-level commander group mask (0 = all vehicles).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(transparent))]
pub struct GroupMask(pub u8);

impl GroupMask {
    /// Every vehicle, whatever its own mask.
    pub const ALL: GroupMask = GroupMask(0);

    /// The mask for group `n` (0–7) alone.
    pub const fn group(n: u8) -> Option<GroupMask> {
        if n < 8 {
            Some(GroupMask(1 << n))
        } else {
            None
        }
    }

    /// Whether a vehicle whose own mask is `own` acts on a command with this mask.
    pub const fn selects(self, own: GroupMask) -> bool {
        self.0 == 0 || self.0 & own.0 != 0
    }
}

/// Where a trajectory lives (define-trajectory `location`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(rename_all = "snake_case"))]
pub enum TrajectoryLocation {
    /// 0: not defined.
    Invalid,
    /// 1: the trajectory memory (mem type 0x12).
    Mem,
    Other(u8),
}

impl From<u8> for TrajectoryLocation {
    fn from(b: u8) -> Self {
        match b {
            0 => TrajectoryLocation::Invalid,
            1 => TrajectoryLocation::Mem,
            o => TrajectoryLocation::Other(o),
        }
    }
}

impl From<TrajectoryLocation> for u8 {
    fn from(t: TrajectoryLocation) -> u8 {
        match t {
            TrajectoryLocation::Invalid => 0,
            TrajectoryLocation::Mem => 1,
            TrajectoryLocation::Other(o) => o,
        }
    }
}

/// Trajectory encoding (define-trajectory `type`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(rename_all = "snake_case"))]
pub enum TrajectoryType {
    /// 0: 7th-order polynomial pieces, 132 bytes each.
    Poly4d,
    /// 1: the compressed format.
    Poly4dCompressed,
    Other(u8),
}

impl From<u8> for TrajectoryType {
    fn from(b: u8) -> Self {
        match b {
            0 => TrajectoryType::Poly4d,
            1 => TrajectoryType::Poly4dCompressed,
            o => TrajectoryType::Other(o),
        }
    }
}

impl From<TrajectoryType> for u8 {
    fn from(t: TrajectoryType) -> u8 {
        match t {
            TrajectoryType::Poly4d => 0,
            TrajectoryType::Poly4dCompressed => 1,
            TrajectoryType::Other(o) => o,
        }
    }
}

/// A port-8 packet.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(tag = "kind", rename_all = "snake_case"))]
pub enum HighLevel {
    /// 0 (deprecated: prefer the `hlCommander.groupmask` param). Sets the vehicle's own mask.
    SetGroupMask { group_mask: GroupMask },
    /// 1 (deprecated). Absolute height.
    Takeoff {
        group_mask: GroupMask,
        height_m: f32,
        duration_s: f32,
    },
    /// 2 (deprecated).
    Land {
        group_mask: GroupMask,
        height_m: f32,
        duration_s: f32,
    },
    /// 3: stop the trajectory (motors off).
    Stop { group_mask: GroupMask },
    /// 4 (deprecated, protocol < 8).
    GoTo {
        group_mask: GroupMask,
        relative: bool,
        x_m: f32,
        y_m: f32,
        z_m: f32,
        yaw_rad: f32,
        duration_s: f32,
    },
    /// 5 (protocol < 10).
    StartTrajectory {
        group_mask: GroupMask,
        relative: bool,
        reversed: bool,
        trajectory_id: u8,
        time_scale: f32,
    },
    /// 6: no group mask.
    DefineTrajectory {
        trajectory_id: u8,
        location: TrajectoryLocation,
        trajectory_type: TrajectoryType,
        offset: u32,
        n_pieces: u8,
    },
    /// 7.
    Takeoff2 {
        group_mask: GroupMask,
        height_m: f32,
        yaw_rad: f32,
        use_current_yaw: bool,
        duration_s: f32,
    },
    /// 8.
    Land2 {
        group_mask: GroupMask,
        height_m: f32,
        yaw_rad: f32,
        use_current_yaw: bool,
        duration_s: f32,
    },
    /// 9. `velocity_mps ≤ 0` means the firmware default (`hlCommander.vtoff`).
    TakeoffWithVelocity {
        group_mask: GroupMask,
        height_m: f32,
        height_is_relative: bool,
        yaw_rad: f32,
        use_current_yaw: bool,
        velocity_mps: f32,
    },
    /// 10. A relative height counts downwards; `velocity_mps ≤ 0` means `hlCommander.vland`.
    LandWithVelocity {
        group_mask: GroupMask,
        height_m: f32,
        height_is_relative: bool,
        yaw_rad: f32,
        use_current_yaw: bool,
        velocity_mps: f32,
    },
    /// 11 (protocol ≥ 8).
    Spiral {
        group_mask: GroupMask,
        sideways: bool,
        clockwise: bool,
        phi_rad: f32,
        r0_m: f32,
        rf_m: f32,
        dz_m: f32,
        duration_s: f32,
    },
    /// 12 (protocol ≥ 8).
    GoTo2 {
        group_mask: GroupMask,
        relative: bool,
        linear: bool,
        x_m: f32,
        y_m: f32,
        z_m: f32,
        yaw_rad: f32,
        duration_s: f32,
    },
    /// 13 (protocol ≥ 10).
    StartTrajectory2 {
        group_mask: GroupMask,
        relative_position: bool,
        relative_yaw: bool,
        reversed: bool,
        trajectory_id: u8,
        time_scale: f32,
    },
    /// Downlink: the result of command `command`.
    Reply {
        command: u8,
        request_byte1: u8,
        request_byte2: u8,
        result: Status,
    },
}

impl HighLevel {
    /// The command byte.
    pub fn command(&self) -> u8 {
        use HighLevel::*;
        match self {
            SetGroupMask { .. } => 0,
            Takeoff { .. } => 1,
            Land { .. } => 2,
            Stop { .. } => 3,
            GoTo { .. } => 4,
            StartTrajectory { .. } => 5,
            DefineTrajectory { .. } => 6,
            Takeoff2 { .. } => 7,
            Land2 { .. } => 8,
            TakeoffWithVelocity { .. } => 9,
            LandWithVelocity { .. } => 10,
            Spiral { .. } => 11,
            GoTo2 { .. } => 12,
            StartTrajectory2 { .. } => 13,
            Reply { command, .. } => *command,
        }
    }
}

fn flag(r: &mut Reader, what: &'static str) -> Result<bool, DecodeError> {
    Ok(r.u8(what)? != 0)
}

fn group(r: &mut Reader) -> Result<GroupMask, DecodeError> {
    Ok(GroupMask(r.u8("group_mask")?))
}

fn decode_command(payload: &[u8]) -> Result<HighLevel, DecodeError> {
    use HighLevel::*;
    let mut r = Reader::new(payload);
    let r = &mut r;
    let cmd = r.u8("high-level command")?;
    let m = match cmd {
        0 => SetGroupMask {
            group_mask: group(r)?,
        },
        1 | 2 => {
            let group_mask = group(r)?;
            let height_m = r.f32_finite("height_m")?;
            let duration_s = r.f32_finite("duration_s")?;
            if cmd == 1 {
                Takeoff {
                    group_mask,
                    height_m,
                    duration_s,
                }
            } else {
                Land {
                    group_mask,
                    height_m,
                    duration_s,
                }
            }
        }
        3 => Stop {
            group_mask: group(r)?,
        },
        4 => GoTo {
            group_mask: group(r)?,
            relative: flag(r, "relative")?,
            x_m: r.f32_finite("x_m")?,
            y_m: r.f32_finite("y_m")?,
            z_m: r.f32_finite("z_m")?,
            yaw_rad: r.f32_finite("yaw_rad")?,
            duration_s: r.f32_finite("duration_s")?,
        },
        5 => StartTrajectory {
            group_mask: group(r)?,
            relative: flag(r, "relative")?,
            reversed: flag(r, "reversed")?,
            trajectory_id: r.u8("trajectory_id")?,
            time_scale: r.f32_finite("time_scale")?,
        },
        6 => DefineTrajectory {
            trajectory_id: r.u8("trajectory_id")?,
            location: r.u8("location")?.into(),
            trajectory_type: r.u8("trajectory_type")?.into(),
            offset: r.u32("offset")?,
            n_pieces: r.u8("n_pieces")?,
        },
        7 | 8 => {
            let group_mask = group(r)?;
            let height_m = r.f32_finite("height_m")?;
            let yaw_rad = r.f32_finite("yaw_rad")?;
            let use_current_yaw = flag(r, "use_current_yaw")?;
            let duration_s = r.f32_finite("duration_s")?;
            if cmd == 7 {
                Takeoff2 {
                    group_mask,
                    height_m,
                    yaw_rad,
                    use_current_yaw,
                    duration_s,
                }
            } else {
                Land2 {
                    group_mask,
                    height_m,
                    yaw_rad,
                    use_current_yaw,
                    duration_s,
                }
            }
        }
        9 | 10 => {
            let group_mask = group(r)?;
            let height_m = r.f32_finite("height_m")?;
            let height_is_relative = flag(r, "height_is_relative")?;
            let yaw_rad = r.f32_finite("yaw_rad")?;
            let use_current_yaw = flag(r, "use_current_yaw")?;
            let velocity_mps = r.f32_finite("velocity_mps")?;
            if cmd == 9 {
                TakeoffWithVelocity {
                    group_mask,
                    height_m,
                    height_is_relative,
                    yaw_rad,
                    use_current_yaw,
                    velocity_mps,
                }
            } else {
                LandWithVelocity {
                    group_mask,
                    height_m,
                    height_is_relative,
                    yaw_rad,
                    use_current_yaw,
                    velocity_mps,
                }
            }
        }
        11 => Spiral {
            group_mask: group(r)?,
            sideways: flag(r, "sideways")?,
            clockwise: flag(r, "clockwise")?,
            phi_rad: r.f32_finite("phi_rad")?,
            r0_m: r.f32_finite("r0_m")?,
            rf_m: r.f32_finite("rf_m")?,
            dz_m: r.f32_finite("dz_m")?,
            duration_s: r.f32_finite("duration_s")?,
        },
        12 => GoTo2 {
            group_mask: group(r)?,
            relative: flag(r, "relative")?,
            linear: flag(r, "linear")?,
            x_m: r.f32_finite("x_m")?,
            y_m: r.f32_finite("y_m")?,
            z_m: r.f32_finite("z_m")?,
            yaw_rad: r.f32_finite("yaw_rad")?,
            duration_s: r.f32_finite("duration_s")?,
        },
        13 => StartTrajectory2 {
            group_mask: group(r)?,
            relative_position: flag(r, "relative_position")?,
            relative_yaw: flag(r, "relative_yaw")?,
            reversed: flag(r, "reversed")?,
            trajectory_id: r.u8("trajectory_id")?,
            time_scale: r.f32_finite("time_scale")?,
        },
        value => {
            return Err(DecodeError::UnknownType {
                port: HighLevel::PORT.get(),
                what: "high-level command",
                value,
            })
        }
    };
    r.finish("high-level command")?;
    Ok(m)
}

impl Service for HighLevel {
    const PORT: Port = Port::HIGH_LEVEL;

    fn decode(dir: Direction, channel: Channel, payload: &[u8]) -> Result<Self, DecodeError> {
        if channel != Channel::C0 {
            return Err(DecodeError::UnknownChannel {
                port: Self::PORT.get(),
                channel: channel.get(),
            });
        }
        match dir {
            Direction::Uplink => decode_command(payload),
            Direction::Downlink => {
                let mut r = Reader::new(payload);
                let m = HighLevel::Reply {
                    command: r.u8("command")?,
                    request_byte1: r.u8("request_byte1")?,
                    request_byte2: r.u8("request_byte2")?,
                    result: r.u8("result")?.into(),
                };
                r.finish("high-level reply")?;
                Ok(m)
            }
        }
    }

    fn channel(&self) -> Channel {
        Channel::C0
    }

    fn encode_payload(&self, w: &mut Writer) -> Result<(), EncodeError> {
        use HighLevel::*;
        w.u8(self.command())?;
        let fl = |w: &mut Writer, b: bool| w.u8(u8::from(b));
        match *self {
            SetGroupMask { group_mask } | Stop { group_mask } => w.u8(group_mask.0),
            Takeoff {
                group_mask,
                height_m,
                duration_s,
            }
            | Land {
                group_mask,
                height_m,
                duration_s,
            } => {
                w.u8(group_mask.0)?;
                w.f32_finite(height_m, "height_m")?;
                w.f32_finite(duration_s, "duration_s")
            }
            GoTo {
                group_mask,
                relative,
                x_m,
                y_m,
                z_m,
                yaw_rad,
                duration_s,
            } => {
                w.u8(group_mask.0)?;
                fl(w, relative)?;
                w.f32_finite(x_m, "x_m")?;
                w.f32_finite(y_m, "y_m")?;
                w.f32_finite(z_m, "z_m")?;
                w.f32_finite(yaw_rad, "yaw_rad")?;
                w.f32_finite(duration_s, "duration_s")
            }
            StartTrajectory {
                group_mask,
                relative,
                reversed,
                trajectory_id,
                time_scale,
            } => {
                w.u8(group_mask.0)?;
                fl(w, relative)?;
                fl(w, reversed)?;
                w.u8(trajectory_id)?;
                w.f32_finite(time_scale, "time_scale")
            }
            DefineTrajectory {
                trajectory_id,
                location,
                trajectory_type,
                offset,
                n_pieces,
            } => {
                w.u8(trajectory_id)?;
                w.u8(location.into())?;
                w.u8(trajectory_type.into())?;
                w.u32(offset)?;
                w.u8(n_pieces)
            }
            Takeoff2 {
                group_mask,
                height_m,
                yaw_rad,
                use_current_yaw,
                duration_s,
            }
            | Land2 {
                group_mask,
                height_m,
                yaw_rad,
                use_current_yaw,
                duration_s,
            } => {
                w.u8(group_mask.0)?;
                w.f32_finite(height_m, "height_m")?;
                w.f32_finite(yaw_rad, "yaw_rad")?;
                fl(w, use_current_yaw)?;
                w.f32_finite(duration_s, "duration_s")
            }
            TakeoffWithVelocity {
                group_mask,
                height_m,
                height_is_relative,
                yaw_rad,
                use_current_yaw,
                velocity_mps,
            }
            | LandWithVelocity {
                group_mask,
                height_m,
                height_is_relative,
                yaw_rad,
                use_current_yaw,
                velocity_mps,
            } => {
                w.u8(group_mask.0)?;
                w.f32_finite(height_m, "height_m")?;
                fl(w, height_is_relative)?;
                w.f32_finite(yaw_rad, "yaw_rad")?;
                fl(w, use_current_yaw)?;
                w.f32_finite(velocity_mps, "velocity_mps")
            }
            Spiral {
                group_mask,
                sideways,
                clockwise,
                phi_rad,
                r0_m,
                rf_m,
                dz_m,
                duration_s,
            } => {
                w.u8(group_mask.0)?;
                fl(w, sideways)?;
                fl(w, clockwise)?;
                w.f32_finite(phi_rad, "phi_rad")?;
                w.f32_finite(r0_m, "r0_m")?;
                w.f32_finite(rf_m, "rf_m")?;
                w.f32_finite(dz_m, "dz_m")?;
                w.f32_finite(duration_s, "duration_s")
            }
            GoTo2 {
                group_mask,
                relative,
                linear,
                x_m,
                y_m,
                z_m,
                yaw_rad,
                duration_s,
            } => {
                w.u8(group_mask.0)?;
                fl(w, relative)?;
                fl(w, linear)?;
                w.f32_finite(x_m, "x_m")?;
                w.f32_finite(y_m, "y_m")?;
                w.f32_finite(z_m, "z_m")?;
                w.f32_finite(yaw_rad, "yaw_rad")?;
                w.f32_finite(duration_s, "duration_s")
            }
            StartTrajectory2 {
                group_mask,
                relative_position,
                relative_yaw,
                reversed,
                trajectory_id,
                time_scale,
            } => {
                w.u8(group_mask.0)?;
                fl(w, relative_position)?;
                fl(w, relative_yaw)?;
                fl(w, reversed)?;
                w.u8(trajectory_id)?;
                w.f32_finite(time_scale, "time_scale")
            }
            Reply {
                request_byte1,
                request_byte2,
                result,
                ..
            } => {
                w.u8(request_byte1)?;
                w.u8(request_byte2)?;
                w.u8(result.into())
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::message::Message;
    use proptest::prelude::*;

    fn up(b: &[u8]) -> Result<Message, DecodeError> {
        Message::decode(Direction::Uplink, b)
    }

    fn bytes(m: HighLevel) -> Vec<u8> {
        Message::HighLevel(m).to_bytes().unwrap().to_vec()
    }

    /// Build an expected packet: header 0x8C, then the given pieces.
    fn pkt(parts: &[&[u8]]) -> Vec<u8> {
        let mut v = vec![0x8C];
        for p in parts {
            v.extend_from_slice(p);
        }
        v
    }

    fn f(x: f32) -> [u8; 4] {
        x.to_le_bytes()
    }

    #[test]
    fn golden() {
        use HighLevel::*;
        let g = GroupMask(0x05);
        let cases: Vec<(HighLevel, Vec<u8>)> = vec![
            (SetGroupMask { group_mask: g }, pkt(&[&[0, 5]])),
            (
                Takeoff {
                    group_mask: g,
                    height_m: 1.0,
                    duration_s: 2.0,
                },
                pkt(&[&[1, 5], &f(1.0), &f(2.0)]),
            ),
            (
                Land {
                    group_mask: g,
                    height_m: 0.0,
                    duration_s: 2.0,
                },
                pkt(&[&[2, 5], &f(0.0), &f(2.0)]),
            ),
            (
                Stop {
                    group_mask: GroupMask::ALL,
                },
                pkt(&[&[3, 0]]),
            ),
            (
                GoTo {
                    group_mask: g,
                    relative: true,
                    x_m: 1.0,
                    y_m: 2.0,
                    z_m: 3.0,
                    yaw_rad: 0.5,
                    duration_s: 4.0,
                },
                pkt(&[&[4, 5, 1], &f(1.0), &f(2.0), &f(3.0), &f(0.5), &f(4.0)]),
            ),
            (
                StartTrajectory {
                    group_mask: g,
                    relative: false,
                    reversed: true,
                    trajectory_id: 3,
                    time_scale: 1.0,
                },
                pkt(&[&[5, 5, 0, 1, 3], &f(1.0)]),
            ),
            (
                // cflib define_trajectory(id=1, offset=0x100, n_pieces=4): <BBBBIB
                DefineTrajectory {
                    trajectory_id: 1,
                    location: TrajectoryLocation::Mem,
                    trajectory_type: TrajectoryType::Poly4d,
                    offset: 0x100,
                    n_pieces: 4,
                },
                pkt(&[&[6, 1, 1, 0, 0x00, 0x01, 0, 0, 4]]),
            ),
            (
                Takeoff2 {
                    group_mask: g,
                    height_m: 0.5,
                    yaw_rad: 0.0,
                    use_current_yaw: true,
                    duration_s: 2.0,
                },
                pkt(&[&[7, 5], &f(0.5), &f(0.0), &[1], &f(2.0)]),
            ),
            (
                Land2 {
                    group_mask: g,
                    height_m: 0.0,
                    yaw_rad: 1.0,
                    use_current_yaw: false,
                    duration_s: 3.0,
                },
                pkt(&[&[8, 5], &f(0.0), &f(1.0), &[0], &f(3.0)]),
            ),
            (
                TakeoffWithVelocity {
                    group_mask: g,
                    height_m: 1.0,
                    height_is_relative: true,
                    yaw_rad: 0.0,
                    use_current_yaw: true,
                    velocity_mps: 0.5,
                },
                pkt(&[&[9, 5], &f(1.0), &[1], &f(0.0), &[1], &f(0.5)]),
            ),
            (
                LandWithVelocity {
                    group_mask: g,
                    height_m: 0.0,
                    height_is_relative: false,
                    yaw_rad: 0.0,
                    use_current_yaw: true,
                    velocity_mps: 0.0,
                },
                pkt(&[&[10, 5], &f(0.0), &[0], &f(0.0), &[1], &f(0.0)]),
            ),
            (
                Spiral {
                    group_mask: g,
                    sideways: false,
                    clockwise: true,
                    phi_rad: 3.0,
                    r0_m: 1.0,
                    rf_m: 0.5,
                    dz_m: 0.2,
                    duration_s: 5.0,
                },
                pkt(&[&[11, 5, 0, 1], &f(3.0), &f(1.0), &f(0.5), &f(0.2), &f(5.0)]),
            ),
            (
                GoTo2 {
                    group_mask: g,
                    relative: false,
                    linear: true,
                    x_m: 1.0,
                    y_m: -1.0,
                    z_m: 1.5,
                    yaw_rad: 0.1,
                    duration_s: 2.5,
                },
                pkt(&[&[12, 5, 0, 1], &f(1.0), &f(-1.0), &f(1.5), &f(0.1), &f(2.5)]),
            ),
            (
                StartTrajectory2 {
                    group_mask: g,
                    relative_position: true,
                    relative_yaw: false,
                    reversed: true,
                    trajectory_id: 2,
                    time_scale: 0.5,
                },
                pkt(&[&[13, 5, 1, 0, 1, 2], &f(0.5)]),
            ),
        ];
        for (m, want) in cases {
            assert_eq!(bytes(m), want, "{m:?}");
            assert_eq!(up(&want), Ok(Message::HighLevel(m)));
        }
    }

    #[test]
    fn golden_go_to2_literal() {
        // cflib go_to(0, 0, 1, 0, 2.0) with group 0: <BBBBfffff.
        assert_eq!(
            bytes(HighLevel::GoTo2 {
                group_mask: GroupMask::ALL,
                relative: false,
                linear: false,
                x_m: 0.0,
                y_m: 0.0,
                z_m: 1.0,
                yaw_rad: 0.0,
                duration_s: 2.0,
            }),
            [
                0x8C, 12, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0x80, 0x3F, 0, 0, 0, 0, 0, 0, 0,
                0x40
            ]
        );
    }

    #[test]
    fn reply() {
        let m = HighLevel::Reply {
            command: 7,
            request_byte1: 5,
            request_byte2: 0,
            result: Status::Ebusy,
        };
        let b = [0x80, 7, 5, 0, 16];
        assert_eq!(
            Message::decode(Direction::Downlink, &b),
            Ok(Message::HighLevel(m))
        );
        assert_eq!(m.to_raw().unwrap().payload.as_slice(), &b[1..]);
        assert!(matches!(
            Message::decode(Direction::Downlink, &b[..4]),
            Err(DecodeError::Truncated { .. })
        ));
    }

    #[test]
    fn errors() {
        assert!(matches!(
            up(&[0x8C, 14]),
            Err(DecodeError::UnknownType {
                port: 8,
                value: 14,
                ..
            })
        ));
        assert!(matches!(up(&[0x8C]), Err(DecodeError::Truncated { .. })));
        assert!(matches!(
            up(&[0x8C, 3, 0, 0]),
            Err(DecodeError::TooLong { .. })
        ));
        let mut nan = pkt(&[&[1, 0], &f(1.0), &f(f32::NAN)]);
        assert_eq!(
            up(&nan),
            Err(DecodeError::NonFinite {
                field: "duration_s"
            })
        );
        nan.truncate(9);
        assert!(matches!(up(&nan), Err(DecodeError::Truncated { .. })));
        assert!(matches!(up(&[0x8D, 3, 0]), Ok(Message::Raw(_))));
        // Flags: any non-zero byte is true.
        assert!(matches!(
            up(&pkt(&[&[5, 0, 2, 7, 3], &f(1.0)])),
            Ok(Message::HighLevel(HighLevel::StartTrajectory {
                relative: true,
                reversed: true,
                ..
            }))
        ));
        assert!(HighLevel::Takeoff {
            group_mask: GroupMask::ALL,
            height_m: f32::INFINITY,
            duration_s: 1.0
        }
        .to_raw()
        .is_err());
    }

    #[test]
    fn group_mask() {
        assert!(GroupMask::ALL.selects(GroupMask(0x04)));
        assert!(GroupMask(0x06).selects(GroupMask(0x04)));
        assert!(!GroupMask(0x02).selects(GroupMask(0x04)));
        assert_eq!(GroupMask::group(2), Some(GroupMask(4)));
        assert_eq!(GroupMask::group(8), None);
    }

    #[cfg(feature = "serde")]
    #[test]
    fn json() {
        let m = Message::HighLevel(HighLevel::DefineTrajectory {
            trajectory_id: 1,
            location: TrajectoryLocation::Mem,
            trajectory_type: TrajectoryType::Poly4dCompressed,
            offset: 0,
            n_pieces: 3,
        });
        let j = serde_json::to_string(&m).unwrap();
        assert_eq!(
            j,
            r#"{"service":"high_level","kind":"define_trajectory","trajectory_id":1,"location":"mem","trajectory_type":"poly4d_compressed","offset":0,"n_pieces":3}"#
        );
        assert_eq!(serde_json::from_str::<Message>(&j).unwrap(), m);
        let t: Message = serde_json::from_str(
            r#"{"service":"high_level","kind":"takeoff2","group_mask":0,"height_m":0.5,"yaw_rad":0,"use_current_yaw":true,"duration_s":2}"#,
        )
        .unwrap();
        assert_eq!(t.to_bytes().unwrap()[1], 7);
    }

    fn fin() -> impl Strategy<Value = f32> + Clone {
        -1e6f32..1e6
    }

    fn arb() -> impl Strategy<Value = HighLevel> {
        use HighLevel::*;
        let g = any::<u8>().prop_map(GroupMask);
        let b = any::<bool>;
        prop_oneof![
            g.clone().prop_map(|group_mask| SetGroupMask { group_mask }),
            (g.clone(), fin(), fin(), b()).prop_map(|(group_mask, height_m, duration_s, land)| {
                if land {
                    Land {
                        group_mask,
                        height_m,
                        duration_s,
                    }
                } else {
                    Takeoff {
                        group_mask,
                        height_m,
                        duration_s,
                    }
                }
            }),
            g.clone().prop_map(|group_mask| Stop { group_mask }),
            (g.clone(), b(), prop::array::uniform5(fin())).prop_map(|(group_mask, relative, v)| {
                GoTo {
                    group_mask,
                    relative,
                    x_m: v[0],
                    y_m: v[1],
                    z_m: v[2],
                    yaw_rad: v[3],
                    duration_s: v[4],
                }
            }),
            (g.clone(), b(), b(), any::<u8>(), fin()).prop_map(
                |(group_mask, relative, reversed, trajectory_id, time_scale)| StartTrajectory {
                    group_mask,
                    relative,
                    reversed,
                    trajectory_id,
                    time_scale
                }
            ),
            (
                any::<u8>(),
                any::<u8>(),
                any::<u8>(),
                any::<u32>(),
                any::<u8>()
            )
                .prop_map(|(trajectory_id, l, t, offset, n_pieces)| DefineTrajectory {
                    trajectory_id,
                    location: l.into(),
                    trajectory_type: t.into(),
                    offset,
                    n_pieces
                }),
            (g.clone(), fin(), fin(), b(), fin(), b()).prop_map(
                |(group_mask, height_m, yaw_rad, use_current_yaw, duration_s, land)| if land {
                    Land2 {
                        group_mask,
                        height_m,
                        yaw_rad,
                        use_current_yaw,
                        duration_s,
                    }
                } else {
                    Takeoff2 {
                        group_mask,
                        height_m,
                        yaw_rad,
                        use_current_yaw,
                        duration_s,
                    }
                }
            ),
            (g.clone(), fin(), b(), fin(), b(), fin(), b()).prop_map(
                |(
                    group_mask,
                    height_m,
                    height_is_relative,
                    yaw_rad,
                    use_current_yaw,
                    velocity_mps,
                    land,
                )| if land {
                    LandWithVelocity {
                        group_mask,
                        height_m,
                        height_is_relative,
                        yaw_rad,
                        use_current_yaw,
                        velocity_mps,
                    }
                } else {
                    TakeoffWithVelocity {
                        group_mask,
                        height_m,
                        height_is_relative,
                        yaw_rad,
                        use_current_yaw,
                        velocity_mps,
                    }
                }
            ),
            (g.clone(), b(), b(), prop::array::uniform5(fin())).prop_map(
                |(group_mask, sideways, clockwise, v)| Spiral {
                    group_mask,
                    sideways,
                    clockwise,
                    phi_rad: v[0],
                    r0_m: v[1],
                    rf_m: v[2],
                    dz_m: v[3],
                    duration_s: v[4]
                }
            ),
            (g.clone(), b(), b(), prop::array::uniform5(fin())).prop_map(
                |(group_mask, relative, linear, v)| GoTo2 {
                    group_mask,
                    relative,
                    linear,
                    x_m: v[0],
                    y_m: v[1],
                    z_m: v[2],
                    yaw_rad: v[3],
                    duration_s: v[4]
                }
            ),
            (g, b(), b(), b(), any::<u8>(), fin()).prop_map(
                |(
                    group_mask,
                    relative_position,
                    relative_yaw,
                    reversed,
                    trajectory_id,
                    time_scale,
                )| StartTrajectory2 {
                    group_mask,
                    relative_position,
                    relative_yaw,
                    reversed,
                    trajectory_id,
                    time_scale
                }
            ),
        ]
    }

    proptest! {
        #[test]
        fn round_trip(m in arb()) {
            let raw = m.to_raw().unwrap();
            prop_assert_eq!(HighLevel::decode(Direction::Uplink, Channel::C0, &raw.payload), Ok(m));
            #[cfg(feature = "serde")]
            prop_assert_eq!(serde_json::from_str::<HighLevel>(&serde_json::to_string(&m).unwrap()).unwrap(), m);
        }

        #[test]
        fn reply_round_trip(c in any::<u8>(), b1 in any::<u8>(), b2 in any::<u8>(), s in any::<u8>()) {
            let m = HighLevel::Reply { command: c, request_byte1: b1, request_byte2: b2, result: s.into() };
            let raw = m.to_raw().unwrap();
            prop_assert_eq!(raw.payload.as_slice(), &[c, b1, b2, s]);
            prop_assert_eq!(HighLevel::decode(Direction::Downlink, Channel::C0, &raw.payload), Ok(m));
        }

        #[test]
        fn never_panics(up in any::<bool>(), ch in 0u8..4, bytes in prop::collection::vec(any::<u8>(), 0..31)) {
            let dir = if up { Direction::Uplink } else { Direction::Downlink };
            let _ = HighLevel::decode(dir, Channel::new(ch).unwrap(), &bytes);
        }
    }
}
