//! Port 7: generic setpoints (channel 0) and setpoint meta commands (channel 1). Uplink only.
//!
//! Channel 0 payload is `[type u8, ...]`; `f32` unless stated, every float must be finite:
//!
//! | type | kind | after the type byte | bytes |
//! |---|---|---|---|
//! | 0 | `stop` | — | 1 |
//! | 1 | `velocity_world_legacy` | vx, vy, vz m/s, yawrate deg/s (firmware inverts it) | 17 |
//! | 2 | `z_distance_legacy` | roll, pitch deg, yawrate deg/s (inverted), z m | 17 |
//! | 3 | `cppm` | hdr u8 (bits 0–3 aux count ≤ 10), roll, pitch, yaw, thrust u16, aux u16 × n | 10 + 2n |
//! | 4 | `altitude_hold` | roll, pitch deg, yawrate deg/s, vz m/s | 17 |
//! | 5 | `hover_legacy` | vx, vy m/s (body), yawrate deg/s (inverted), z m | 17 |
//! | 6 | `full_state` | x,y,z i16 mm; v i16 mm/s ×3; a i16 mm/s² ×3; quat u32; rates i16 mrad/s ×3 | 29 |
//! | 7 | `position` | x, y, z m, yaw deg (absolute) | 17 |
//! | 8 | `velocity_world` | as 1, yaw rate not inverted (protocol ≥ 9) | 17 |
//! | 9 | `z_distance` | as 2, not inverted | 17 |
//! | 10 | `hover` | as 5, not inverted | 17 |
//! | 11 | `manual` | roll, pitch, yawrate deg/s, thrust u16, rate u8 | 16 |
//!
//! Channel 1: `[0x00, remain_valid_ms u32]` (`notify_setpoints_stop`, 5 bytes): drops the
//! low-level setpoint priority so the high-level commander can take over again. The firmware
//! currently ignores the u32.
//!
//! The legacy types 1/2/5 and their successors 8/9/10 have identical layouts; they are distinct
//! variants so that bytes round-trip. Fields always hold the wire value: for the legacy types the
//! firmware negates `yawrate_dps`, which is why cflib pre-negates it there (see
//! [`GenericSetpoint::velocity_world_for`] and friends, which pick the type the way cflib does).
//!
//! Flag bytes (`manual.rate`) decode any non-zero value as `true`, as the firmware does, and
//! encode `true` as 1, so such bytes do not round-trip unchanged. The CPPM header's upper nibble
//! is unused by the firmware; it is kept in `reserved` so that those bytes do round-trip.

use crate::error::{DecodeError, EncodeError};
use crate::header::{Channel, Direction, Port};
use crate::message::Service;
use crate::wire::{Reader, Writer};
use arrayvec::ArrayVec;

/// Most auxiliary channels a CPPM emulation packet carries.
pub const MAX_CPPM_AUX: usize = 10;

/// Protocol version from which the non-inverted types 8/9/10 exist.
pub const NON_INVERTED_YAW_SINCE: i32 = 9;

/// A port-7 setpoint or meta command.
#[derive(Debug, Clone, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(tag = "kind", rename_all = "snake_case"))]
pub enum GenericSetpoint {
    /// Type 0: motors off, controllers disabled.
    Stop {},
    /// Type 1. `yawrate_dps` is negated by the firmware.
    VelocityWorldLegacy {
        vx_mps: f32,
        vy_mps: f32,
        vz_mps: f32,
        yawrate_dps: f32,
    },
    /// Type 2. `yawrate_dps` is negated by the firmware.
    ZDistanceLegacy {
        roll_deg: f32,
        pitch_deg: f32,
        yawrate_dps: f32,
        z_m: f32,
    },
    /// Type 3: RC (CPPM) emulation, channel values as pulse widths (nominally 1000–2000 µs).
    Cppm {
        roll_us: u16,
        pitch_us: u16,
        yaw_us: u16,
        thrust_us: u16,
        aux_us: ArrayVec<u16, MAX_CPPM_AUX>,
        /// Upper nibble of the header byte (0–15), unused by the firmware.
        #[cfg_attr(feature = "serde", serde(default))]
        reserved: u8,
    },
    /// Type 4.
    AltitudeHold {
        roll_deg: f32,
        pitch_deg: f32,
        yawrate_dps: f32,
        vz_mps: f32,
    },
    /// Type 5: body-frame velocity at a fixed height. `yawrate_dps` is negated by the firmware.
    HoverLegacy {
        vx_mps: f32,
        vy_mps: f32,
        yawrate_dps: f32,
        z_m: f32,
    },
    /// Type 6, in the wire's fixed-point units. [`GenericSetpoint::full_state`] builds one from SI.
    FullState {
        x_mm: i16,
        y_mm: i16,
        z_mm: i16,
        vx_mmps: i16,
        vy_mmps: i16,
        vz_mmps: i16,
        ax_mmps2: i16,
        ay_mmps2: i16,
        az_mmps2: i16,
        /// Attitude as a compressed quaternion ([`crate::quat`]).
        quat_compressed: u32,
        rollrate_mradps: i16,
        pitchrate_mradps: i16,
        yawrate_mradps: i16,
    },
    /// Type 7: absolute position and yaw.
    Position {
        x_m: f32,
        y_m: f32,
        z_m: f32,
        yaw_deg: f32,
    },
    /// Type 8 (protocol ≥ 9).
    VelocityWorld {
        vx_mps: f32,
        vy_mps: f32,
        vz_mps: f32,
        yawrate_dps: f32,
    },
    /// Type 9 (protocol ≥ 9).
    ZDistance {
        roll_deg: f32,
        pitch_deg: f32,
        yawrate_dps: f32,
        z_m: f32,
    },
    /// Type 10 (protocol ≥ 9).
    Hover {
        vx_mps: f32,
        vy_mps: f32,
        yawrate_dps: f32,
        z_m: f32,
    },
    /// Type 11. With `rate`, roll and pitch are rates in deg/s instead of angles in deg.
    Manual {
        roll_deg: f32,
        pitch_deg: f32,
        yawrate_dps: f32,
        thrust: u16,
        rate: bool,
    },
    /// Channel 1, meta command 0.
    NotifySetpointsStop { remain_valid_ms: u32 },
}

/// `v · scale` as an `i16`, for the fixed-point layouts (mm, mm/s, mrad/s). `round` picks
/// rounding to nearest; otherwise truncation toward zero (what cflib's `int()` does).
pub(crate) fn scaled_i16(
    v: f32,
    scale: f32,
    round: bool,
    field: &'static str,
) -> Result<i16, EncodeError> {
    if !v.is_finite() {
        return Err(EncodeError::NonFinite { field });
    }
    let s = f64::from(v) * f64::from(scale);
    let s = if round { s.round() } else { s.trunc() };
    if s < f64::from(i16::MIN) || s > f64::from(i16::MAX) {
        return Err(EncodeError::Invalid {
            field,
            reason: "out of the i16 range of the wire format",
        });
    }
    // In range and integral, so the cast is exact.
    Ok(s as i16)
}

impl GenericSetpoint {
    /// Velocity in the world frame, picking type 1 (yaw rate pre-negated) or 8 by protocol
    /// version as cflib does, so that the vehicle turns the same way on both.
    pub fn velocity_world_for(
        protocol_version: i32,
        vx_mps: f32,
        vy_mps: f32,
        vz_mps: f32,
        yawrate_dps: f32,
    ) -> GenericSetpoint {
        if protocol_version >= NON_INVERTED_YAW_SINCE {
            GenericSetpoint::VelocityWorld {
                vx_mps,
                vy_mps,
                vz_mps,
                yawrate_dps,
            }
        } else {
            GenericSetpoint::VelocityWorldLegacy {
                vx_mps,
                vy_mps,
                vz_mps,
                yawrate_dps: -yawrate_dps,
            }
        }
    }

    /// Attitude at a height, type 2 (yaw rate pre-negated) or 9 by protocol version.
    pub fn z_distance_for(
        protocol_version: i32,
        roll_deg: f32,
        pitch_deg: f32,
        yawrate_dps: f32,
        z_m: f32,
    ) -> GenericSetpoint {
        if protocol_version >= NON_INVERTED_YAW_SINCE {
            GenericSetpoint::ZDistance {
                roll_deg,
                pitch_deg,
                yawrate_dps,
                z_m,
            }
        } else {
            GenericSetpoint::ZDistanceLegacy {
                roll_deg,
                pitch_deg,
                yawrate_dps: -yawrate_dps,
                z_m,
            }
        }
    }

    /// Hover, type 5 (yaw rate pre-negated) or 10 by protocol version.
    pub fn hover_for(
        protocol_version: i32,
        vx_mps: f32,
        vy_mps: f32,
        yawrate_dps: f32,
        z_m: f32,
    ) -> GenericSetpoint {
        if protocol_version >= NON_INVERTED_YAW_SINCE {
            GenericSetpoint::Hover {
                vx_mps,
                vy_mps,
                yawrate_dps,
                z_m,
            }
        } else {
            GenericSetpoint::HoverLegacy {
                vx_mps,
                vy_mps,
                yawrate_dps: -yawrate_dps,
                z_m,
            }
        }
    }

    /// A full-state setpoint from SI units: position m, velocity m/s, acceleration m/s²,
    /// attitude quaternion `[x, y, z, w]`, body rates **rad/s** (the firmware decodes mrad/s;
    /// cflib's helper scales deg/s instead, which is a cflib bug we do not copy). Values are
    /// truncated toward zero like cflib's `int()`, and refused if they overflow an `i16`.
    pub fn full_state(
        pos_m: [f32; 3],
        vel_mps: [f32; 3],
        acc_mps2: [f32; 3],
        quat: [f32; 4],
        rates_radps: [f32; 3],
    ) -> Result<GenericSetpoint, EncodeError> {
        let [x, y, z] = pos_m;
        let [vx, vy, vz] = vel_mps;
        let [ax, ay, az] = acc_mps2;
        let [rr, pr, yr] = rates_radps;
        let k = |v, f| scaled_i16(v, 1000.0, false, f);
        Ok(GenericSetpoint::FullState {
            x_mm: k(x, "x_mm")?,
            y_mm: k(y, "y_mm")?,
            z_mm: k(z, "z_mm")?,
            vx_mmps: k(vx, "vx_mmps")?,
            vy_mmps: k(vy, "vy_mmps")?,
            vz_mmps: k(vz, "vz_mmps")?,
            ax_mmps2: k(ax, "ax_mmps2")?,
            ay_mmps2: k(ay, "ay_mmps2")?,
            az_mmps2: k(az, "az_mmps2")?,
            quat_compressed: crate::quat::compress(quat)?,
            rollrate_mradps: k(rr, "rollrate_mradps")?,
            pitchrate_mradps: k(pr, "pitchrate_mradps")?,
            yawrate_mradps: k(yr, "yawrate_mradps")?,
        })
    }

    /// The setpoint type byte (channel 0) or meta command byte (channel 1).
    pub fn type_byte(&self) -> u8 {
        use GenericSetpoint::*;
        match self {
            Stop {} => 0,
            VelocityWorldLegacy { .. } => 1,
            ZDistanceLegacy { .. } => 2,
            Cppm { .. } => 3,
            AltitudeHold { .. } => 4,
            HoverLegacy { .. } => 5,
            FullState { .. } => 6,
            Position { .. } => 7,
            VelocityWorld { .. } => 8,
            ZDistance { .. } => 9,
            Hover { .. } => 10,
            Manual { .. } => 11,
            NotifySetpointsStop { .. } => 0,
        }
    }
}

/// Four finite floats, the shape of most setpoint types.
fn read4(r: &mut Reader, names: [&'static str; 4]) -> Result<[f32; 4], DecodeError> {
    let [a, b, c, d] = names;
    Ok([
        r.f32_finite(a)?,
        r.f32_finite(b)?,
        r.f32_finite(c)?,
        r.f32_finite(d)?,
    ])
}

fn write4(w: &mut Writer, v: [(f32, &'static str); 4]) -> Result<(), EncodeError> {
    for (x, name) in v {
        w.f32_finite(x, name)?;
    }
    Ok(())
}

fn decode_setpoint(payload: &[u8]) -> Result<GenericSetpoint, DecodeError> {
    use GenericSetpoint::*;
    let mut r = Reader::new(payload);
    let ty = r.u8("setpoint type")?;
    let m = match ty {
        0 => Stop {},
        1 | 8 => {
            let [vx_mps, vy_mps, vz_mps, yawrate_dps] =
                read4(&mut r, ["vx_mps", "vy_mps", "vz_mps", "yawrate_dps"])?;
            if ty == 1 {
                VelocityWorldLegacy {
                    vx_mps,
                    vy_mps,
                    vz_mps,
                    yawrate_dps,
                }
            } else {
                VelocityWorld {
                    vx_mps,
                    vy_mps,
                    vz_mps,
                    yawrate_dps,
                }
            }
        }
        2 | 9 => {
            let [roll_deg, pitch_deg, yawrate_dps, z_m] =
                read4(&mut r, ["roll_deg", "pitch_deg", "yawrate_dps", "z_m"])?;
            if ty == 2 {
                ZDistanceLegacy {
                    roll_deg,
                    pitch_deg,
                    yawrate_dps,
                    z_m,
                }
            } else {
                ZDistance {
                    roll_deg,
                    pitch_deg,
                    yawrate_dps,
                    z_m,
                }
            }
        }
        3 => {
            let hdr = r.u8("cppm header")?;
            let n = usize::from(hdr & 0x0F);
            if n > MAX_CPPM_AUX {
                return Err(DecodeError::Invalid {
                    field: "cppm aux count",
                    reason: "at most 10 aux channels",
                });
            }
            let roll_us = r.u16("roll_us")?;
            let pitch_us = r.u16("pitch_us")?;
            let yaw_us = r.u16("yaw_us")?;
            let thrust_us = r.u16("thrust_us")?;
            let mut aux_us = ArrayVec::new();
            for _ in 0..n {
                // Cannot overflow: n ≤ MAX_CPPM_AUX was checked above.
                let _ = aux_us.try_push(r.u16("aux_us")?);
            }
            Cppm {
                roll_us,
                pitch_us,
                yaw_us,
                thrust_us,
                aux_us,
                reserved: hdr >> 4,
            }
        }
        4 => {
            let [roll_deg, pitch_deg, yawrate_dps, vz_mps] =
                read4(&mut r, ["roll_deg", "pitch_deg", "yawrate_dps", "vz_mps"])?;
            AltitudeHold {
                roll_deg,
                pitch_deg,
                yawrate_dps,
                vz_mps,
            }
        }
        5 | 10 => {
            let [vx_mps, vy_mps, yawrate_dps, z_m] =
                read4(&mut r, ["vx_mps", "vy_mps", "yawrate_dps", "z_m"])?;
            if ty == 5 {
                HoverLegacy {
                    vx_mps,
                    vy_mps,
                    yawrate_dps,
                    z_m,
                }
            } else {
                Hover {
                    vx_mps,
                    vy_mps,
                    yawrate_dps,
                    z_m,
                }
            }
        }
        6 => FullState {
            x_mm: r.i16("x_mm")?,
            y_mm: r.i16("y_mm")?,
            z_mm: r.i16("z_mm")?,
            vx_mmps: r.i16("vx_mmps")?,
            vy_mmps: r.i16("vy_mmps")?,
            vz_mmps: r.i16("vz_mmps")?,
            ax_mmps2: r.i16("ax_mmps2")?,
            ay_mmps2: r.i16("ay_mmps2")?,
            az_mmps2: r.i16("az_mmps2")?,
            quat_compressed: r.u32("quat_compressed")?,
            rollrate_mradps: r.i16("rollrate_mradps")?,
            pitchrate_mradps: r.i16("pitchrate_mradps")?,
            yawrate_mradps: r.i16("yawrate_mradps")?,
        },
        7 => {
            let [x_m, y_m, z_m, yaw_deg] = read4(&mut r, ["x_m", "y_m", "z_m", "yaw_deg"])?;
            Position {
                x_m,
                y_m,
                z_m,
                yaw_deg,
            }
        }
        11 => Manual {
            roll_deg: r.f32_finite("roll_deg")?,
            pitch_deg: r.f32_finite("pitch_deg")?,
            yawrate_dps: r.f32_finite("yawrate_dps")?,
            thrust: r.u16("thrust")?,
            rate: r.u8("rate")? != 0,
        },
        value => {
            return Err(DecodeError::UnknownType {
                port: GenericSetpoint::PORT.get(),
                what: "setpoint type",
                value,
            })
        }
    };
    r.finish("generic setpoint")?;
    Ok(m)
}

fn decode_meta(payload: &[u8]) -> Result<GenericSetpoint, DecodeError> {
    let mut r = Reader::new(payload);
    let m = match r.u8("meta command")? {
        0 => GenericSetpoint::NotifySetpointsStop {
            remain_valid_ms: r.u32("remain_valid_ms")?,
        },
        value => {
            return Err(DecodeError::UnknownType {
                port: GenericSetpoint::PORT.get(),
                what: "meta command",
                value,
            })
        }
    };
    r.finish("setpoint meta command")?;
    Ok(m)
}

impl Service for GenericSetpoint {
    const PORT: Port = Port::GENERIC_SETPOINT;

    fn decode(_dir: Direction, channel: Channel, payload: &[u8]) -> Result<Self, DecodeError> {
        match channel.get() {
            0 => decode_setpoint(payload),
            1 => decode_meta(payload),
            ch => Err(DecodeError::UnknownChannel {
                port: Self::PORT.get(),
                channel: ch,
            }),
        }
    }

    fn channel(&self) -> Channel {
        match self {
            GenericSetpoint::NotifySetpointsStop { .. } => Channel::C1,
            _ => Channel::C0,
        }
    }

    fn encode_payload(&self, w: &mut Writer) -> Result<(), EncodeError> {
        use GenericSetpoint::*;
        w.u8(self.type_byte())?;
        match self {
            Stop {} => Ok(()),
            VelocityWorldLegacy {
                vx_mps,
                vy_mps,
                vz_mps,
                yawrate_dps,
            }
            | VelocityWorld {
                vx_mps,
                vy_mps,
                vz_mps,
                yawrate_dps,
            } => write4(
                w,
                [
                    (*vx_mps, "vx_mps"),
                    (*vy_mps, "vy_mps"),
                    (*vz_mps, "vz_mps"),
                    (*yawrate_dps, "yawrate_dps"),
                ],
            ),
            ZDistanceLegacy {
                roll_deg,
                pitch_deg,
                yawrate_dps,
                z_m,
            }
            | ZDistance {
                roll_deg,
                pitch_deg,
                yawrate_dps,
                z_m,
            } => write4(
                w,
                [
                    (*roll_deg, "roll_deg"),
                    (*pitch_deg, "pitch_deg"),
                    (*yawrate_dps, "yawrate_dps"),
                    (*z_m, "z_m"),
                ],
            ),
            Cppm {
                roll_us,
                pitch_us,
                yaw_us,
                thrust_us,
                aux_us,
                reserved,
            } => {
                if *reserved > 0x0F {
                    return Err(EncodeError::Invalid {
                        field: "reserved",
                        reason: "the CPPM header's upper nibble is 4 bits (0-15)",
                    });
                }
                // aux_us.len() ≤ MAX_CPPM_AUX = 10, so it fits the low nibble.
                w.u8((reserved << 4) | aux_us.len() as u8)?;
                for v in [*roll_us, *pitch_us, *yaw_us, *thrust_us] {
                    w.u16(v)?;
                }
                for &v in aux_us {
                    w.u16(v)?;
                }
                Ok(())
            }
            AltitudeHold {
                roll_deg,
                pitch_deg,
                yawrate_dps,
                vz_mps,
            } => write4(
                w,
                [
                    (*roll_deg, "roll_deg"),
                    (*pitch_deg, "pitch_deg"),
                    (*yawrate_dps, "yawrate_dps"),
                    (*vz_mps, "vz_mps"),
                ],
            ),
            HoverLegacy {
                vx_mps,
                vy_mps,
                yawrate_dps,
                z_m,
            }
            | Hover {
                vx_mps,
                vy_mps,
                yawrate_dps,
                z_m,
            } => write4(
                w,
                [
                    (*vx_mps, "vx_mps"),
                    (*vy_mps, "vy_mps"),
                    (*yawrate_dps, "yawrate_dps"),
                    (*z_m, "z_m"),
                ],
            ),
            FullState {
                x_mm,
                y_mm,
                z_mm,
                vx_mmps,
                vy_mmps,
                vz_mmps,
                ax_mmps2,
                ay_mmps2,
                az_mmps2,
                quat_compressed,
                rollrate_mradps,
                pitchrate_mradps,
                yawrate_mradps,
            } => {
                for v in [
                    *x_mm, *y_mm, *z_mm, *vx_mmps, *vy_mmps, *vz_mmps, *ax_mmps2, *ay_mmps2,
                    *az_mmps2,
                ] {
                    w.i16(v)?;
                }
                w.u32(*quat_compressed)?;
                for v in [*rollrate_mradps, *pitchrate_mradps, *yawrate_mradps] {
                    w.i16(v)?;
                }
                Ok(())
            }
            Position {
                x_m,
                y_m,
                z_m,
                yaw_deg,
            } => write4(
                w,
                [
                    (*x_m, "x_m"),
                    (*y_m, "y_m"),
                    (*z_m, "z_m"),
                    (*yaw_deg, "yaw_deg"),
                ],
            ),
            Manual {
                roll_deg,
                pitch_deg,
                yawrate_dps,
                thrust,
                rate,
            } => {
                w.f32_finite(*roll_deg, "roll_deg")?;
                w.f32_finite(*pitch_deg, "pitch_deg")?;
                w.f32_finite(*yawrate_dps, "yawrate_dps")?;
                w.u16(*thrust)?;
                w.u8(u8::from(*rate))
            }
            NotifySetpointsStop { remain_valid_ms } => w.u32(*remain_valid_ms),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::message::Message;
    use proptest::prelude::*;

    fn bytes(m: &GenericSetpoint) -> Vec<u8> {
        Message::GenericSetpoint(m.clone())
            .to_bytes()
            .unwrap()
            .to_vec()
    }

    fn le(header: u8, ty: u8, floats: &[f32]) -> Vec<u8> {
        let mut v = vec![header, ty];
        for f in floats {
            v.extend_from_slice(&f.to_le_bytes());
        }
        v
    }

    fn decode(b: &[u8]) -> Result<Message, DecodeError> {
        Message::decode(Direction::Uplink, b)
    }

    #[test]
    fn golden_float_types() {
        use GenericSetpoint::*;
        let f = [1.0f32, -2.0, 3.5, 0.25];
        let cases: Vec<(u8, GenericSetpoint)> = vec![
            (
                1,
                VelocityWorldLegacy {
                    vx_mps: f[0],
                    vy_mps: f[1],
                    vz_mps: f[2],
                    yawrate_dps: f[3],
                },
            ),
            (
                2,
                ZDistanceLegacy {
                    roll_deg: f[0],
                    pitch_deg: f[1],
                    yawrate_dps: f[2],
                    z_m: f[3],
                },
            ),
            (
                4,
                AltitudeHold {
                    roll_deg: f[0],
                    pitch_deg: f[1],
                    yawrate_dps: f[2],
                    vz_mps: f[3],
                },
            ),
            (
                5,
                HoverLegacy {
                    vx_mps: f[0],
                    vy_mps: f[1],
                    yawrate_dps: f[2],
                    z_m: f[3],
                },
            ),
            (
                7,
                Position {
                    x_m: f[0],
                    y_m: f[1],
                    z_m: f[2],
                    yaw_deg: f[3],
                },
            ),
            (
                8,
                VelocityWorld {
                    vx_mps: f[0],
                    vy_mps: f[1],
                    vz_mps: f[2],
                    yawrate_dps: f[3],
                },
            ),
            (
                9,
                ZDistance {
                    roll_deg: f[0],
                    pitch_deg: f[1],
                    yawrate_dps: f[2],
                    z_m: f[3],
                },
            ),
            (
                10,
                Hover {
                    vx_mps: f[0],
                    vy_mps: f[1],
                    yawrate_dps: f[2],
                    z_m: f[3],
                },
            ),
        ];
        for (ty, m) in cases {
            // cflib: struct.pack('<Bffff', TYPE, ...) on header 0x7C.
            let want = le(0x7C, ty, &f);
            assert_eq!(bytes(&m), want, "type {ty}");
            assert_eq!(decode(&want), Ok(Message::GenericSetpoint(m)));
        }
    }

    #[test]
    fn golden_position_literal() {
        // cflib send_position_setpoint(0, 0, 1, 90).
        let m = GenericSetpoint::Position {
            x_m: 0.0,
            y_m: 0.0,
            z_m: 1.0,
            yaw_deg: 90.0,
        };
        assert_eq!(
            bytes(&m),
            [0x7C, 0x07, 0, 0, 0, 0, 0, 0, 0, 0, 0x00, 0x00, 0x80, 0x3F, 0x00, 0x00, 0xB4, 0x42]
        );
    }

    #[test]
    fn golden_stop_meta_manual() {
        assert_eq!(bytes(&GenericSetpoint::Stop {}), [0x7C, 0x00]);
        let meta = GenericSetpoint::NotifySetpointsStop {
            remain_valid_ms: 100,
        };
        assert_eq!(bytes(&meta), [0x7D, 0x00, 100, 0, 0, 0]);
        assert_eq!(
            decode(&[0x7D, 0, 100, 0, 0, 0]),
            Ok(Message::GenericSetpoint(meta))
        );
        let manual = GenericSetpoint::Manual {
            roll_deg: 1.0,
            pitch_deg: 2.0,
            yawrate_dps: 3.0,
            thrust: 0x1234,
            rate: true,
        };
        let mut want = le(0x7C, 11, &[1.0, 2.0, 3.0]);
        want.extend_from_slice(&[0x34, 0x12, 1]);
        assert_eq!(bytes(&manual), want);
        // Any non-zero rate byte means "rate", as in the firmware.
        let mut two = want.clone();
        two[16] = 2;
        assert_eq!(decode(&two), Ok(Message::GenericSetpoint(manual)));
    }

    #[test]
    fn golden_cppm() {
        let m = GenericSetpoint::Cppm {
            roll_us: 1500,
            pitch_us: 1500,
            yaw_us: 1500,
            thrust_us: 1000,
            aux_us: [2000u16, 1000].into_iter().collect(),
            reserved: 0,
        };
        let want = [
            0x7C, 3, 0x02, 0xDC, 0x05, 0xDC, 0x05, 0xDC, 0x05, 0xE8, 0x03, 0xD0, 0x07, 0xE8, 0x03,
        ];
        assert_eq!(bytes(&m), want);
        assert_eq!(decode(&want), Ok(Message::GenericSetpoint(m)));
        // 11 aux channels is one too many.
        let mut bad = vec![0x7C, 3, 0x0B];
        bad.extend_from_slice(&[0; 30 - 2]);
        assert!(matches!(decode(&bad), Err(DecodeError::Invalid { .. })));
        // Count says 2 but only 1 aux value present.
        assert!(matches!(
            decode(&want[..13]),
            Err(DecodeError::Truncated { .. })
        ));
    }

    #[test]
    fn golden_full_state() {
        let m = GenericSetpoint::full_state(
            [1.0, -0.5, 0.2509],
            [0.1, 0.0, 0.0],
            [0.0, 0.0, -9.81],
            [0.0, 0.0, 0.0, 1.0],
            [0.001, 0.0, -1.0],
        )
        .unwrap();
        let mut want = vec![0x7C, 6];
        for v in [1000i16, -500, 250, 100, 0, 0, 0, 0, -9810] {
            want.extend_from_slice(&v.to_le_bytes());
        }
        want.extend_from_slice(&(3u32 << 30).to_le_bytes());
        for v in [1i16, 0, -1000] {
            want.extend_from_slice(&v.to_le_bytes());
        }
        assert_eq!(want.len(), 1 + 29);
        assert_eq!(bytes(&m), want);
        assert_eq!(decode(&want), Ok(Message::GenericSetpoint(m)));
        assert!(GenericSetpoint::full_state(
            [40.0, 0.0, 0.0],
            [0.0; 3],
            [0.0; 3],
            [0.0, 0.0, 0.0, 1.0],
            [0.0; 3]
        )
        .is_err());
    }

    #[test]
    fn protocol_helpers() {
        assert_eq!(
            GenericSetpoint::hover_for(8, 1.0, 0.0, 10.0, 0.5),
            GenericSetpoint::HoverLegacy {
                vx_mps: 1.0,
                vy_mps: 0.0,
                yawrate_dps: -10.0,
                z_m: 0.5
            }
        );
        assert_eq!(
            GenericSetpoint::velocity_world_for(9, 1.0, 0.0, 0.0, 10.0).type_byte(),
            8
        );
        assert_eq!(
            GenericSetpoint::z_distance_for(8, 1.0, 0.0, 10.0, 1.0).type_byte(),
            2
        );
    }

    #[test]
    fn errors() {
        assert!(matches!(
            decode(&[0x7C, 12]),
            Err(DecodeError::UnknownType {
                port: 7,
                value: 12,
                ..
            })
        ));
        assert!(matches!(
            decode(&[0x7D, 1, 0, 0, 0, 0]),
            Err(DecodeError::UnknownType { value: 1, .. })
        ));
        assert!(matches!(
            decode(&[0x7C]),
            Err(DecodeError::Truncated { .. })
        ));
        assert!(matches!(
            decode(&[0x7C, 0, 0]),
            Err(DecodeError::TooLong { .. })
        ));
        let nan = le(0x7C, 7, &[0.0, 0.0, f32::NAN, 0.0]);
        assert_eq!(decode(&nan), Err(DecodeError::NonFinite { field: "z_m" }));
        let mut short = le(0x7C, 7, &[0.0; 4]);
        short.pop();
        assert!(matches!(decode(&short), Err(DecodeError::Truncated { .. })));
        // Channels 2 and 3 are not used: kept raw.
        assert!(matches!(decode(&[0x7E, 0]), Ok(Message::Raw(_))));
        let inf = GenericSetpoint::Position {
            x_m: f32::INFINITY,
            y_m: 0.0,
            z_m: 0.0,
            yaw_deg: 0.0,
        };
        assert_eq!(inf.to_raw(), Err(EncodeError::NonFinite { field: "x_m" }));
    }

    #[cfg(feature = "serde")]
    #[test]
    fn json() {
        let m = Message::GenericSetpoint(GenericSetpoint::Position {
            x_m: 1.0,
            y_m: 2.0,
            z_m: 0.5,
            yaw_deg: 0.0,
        });
        let j = serde_json::to_string(&m).unwrap();
        assert_eq!(
            j,
            r#"{"service":"generic_setpoint","kind":"position","x_m":1.0,"y_m":2.0,"z_m":0.5,"yaw_deg":0.0}"#
        );
        assert_eq!(serde_json::from_str::<Message>(&j).unwrap(), m);
        let c: Message = serde_json::from_str(
            r#"{"service":"generic_setpoint","kind":"cppm","roll_us":1500,"pitch_us":1500,"yaw_us":1500,"thrust_us":1000,"aux_us":[1000]}"#,
        )
        .unwrap();
        assert_eq!(
            bytes(match &c {
                Message::GenericSetpoint(g) => g,
                _ => unreachable!(),
            })[2],
            0x01
        );
    }

    fn fin() -> impl Strategy<Value = f32> + Clone {
        -1e6f32..1e6
    }

    fn arb() -> impl Strategy<Value = GenericSetpoint> {
        use GenericSetpoint::*;
        let four = (fin(), fin(), fin(), fin());
        let i = any::<i16>;
        prop_oneof![
            Just(Stop {}),
            four.clone().prop_map(|(a, b, c, d)| VelocityWorldLegacy {
                vx_mps: a,
                vy_mps: b,
                vz_mps: c,
                yawrate_dps: d
            }),
            four.clone().prop_map(|(a, b, c, d)| ZDistanceLegacy {
                roll_deg: a,
                pitch_deg: b,
                yawrate_dps: c,
                z_m: d
            }),
            (
                any::<[u16; 4]>(),
                prop::collection::vec(any::<u16>(), 0..=10),
                0u8..16
            )
                .prop_map(|(c, aux, reserved)| Cppm {
                    roll_us: c[0],
                    pitch_us: c[1],
                    yaw_us: c[2],
                    thrust_us: c[3],
                    aux_us: aux.into_iter().collect(),
                    reserved
                }),
            four.clone().prop_map(|(a, b, c, d)| AltitudeHold {
                roll_deg: a,
                pitch_deg: b,
                yawrate_dps: c,
                vz_mps: d
            }),
            four.clone().prop_map(|(a, b, c, d)| HoverLegacy {
                vx_mps: a,
                vy_mps: b,
                yawrate_dps: c,
                z_m: d
            }),
            (any::<[i16; 9]>(), any::<u32>(), i(), i(), i()).prop_map(|(v, q, r, p, y)| {
                FullState {
                    x_mm: v[0],
                    y_mm: v[1],
                    z_mm: v[2],
                    vx_mmps: v[3],
                    vy_mmps: v[4],
                    vz_mmps: v[5],
                    ax_mmps2: v[6],
                    ay_mmps2: v[7],
                    az_mmps2: v[8],
                    quat_compressed: q,
                    rollrate_mradps: r,
                    pitchrate_mradps: p,
                    yawrate_mradps: y,
                }
            }),
            four.clone().prop_map(|(a, b, c, d)| Position {
                x_m: a,
                y_m: b,
                z_m: c,
                yaw_deg: d
            }),
            four.clone().prop_map(|(a, b, c, d)| VelocityWorld {
                vx_mps: a,
                vy_mps: b,
                vz_mps: c,
                yawrate_dps: d
            }),
            four.clone().prop_map(|(a, b, c, d)| ZDistance {
                roll_deg: a,
                pitch_deg: b,
                yawrate_dps: c,
                z_m: d
            }),
            four.prop_map(|(a, b, c, d)| Hover {
                vx_mps: a,
                vy_mps: b,
                yawrate_dps: c,
                z_m: d
            }),
            (fin(), fin(), fin(), any::<u16>(), any::<bool>()).prop_map(|(a, b, c, t, rate)| {
                Manual {
                    roll_deg: a,
                    pitch_deg: b,
                    yawrate_dps: c,
                    thrust: t,
                    rate,
                }
            }),
            any::<u32>().prop_map(|remain_valid_ms| NotifySetpointsStop { remain_valid_ms }),
        ]
    }

    proptest! {
        #[test]
        fn round_trip(m in arb()) {
            let raw = m.to_raw().unwrap();
            prop_assert_eq!(
                GenericSetpoint::decode(Direction::Uplink, raw.header.channel, &raw.payload),
                Ok(m.clone())
            );
            #[cfg(feature = "serde")]
            {
                let j = serde_json::to_string(&m).unwrap();
                prop_assert_eq!(serde_json::from_str::<GenericSetpoint>(&j).unwrap(), m);
            }
        }

        #[test]
        fn never_panics(ch in 0u8..4, bytes in prop::collection::vec(any::<u8>(), 0..31)) {
            let _ = GenericSetpoint::decode(Direction::Uplink, Channel::new(ch).unwrap(), &bytes);
        }
    }
}
