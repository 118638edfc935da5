//! Port 6: the localization service. f32 unless stated; positions in metres.
//!
//! | ch | type | dir | layout after the type byte | kind |
//! |---|---|---|---|---|
//! | 0 | — | up | `[x, y, z]` (12 bytes, no type byte) | `ext_position` |
//! | 1 | 0 | down | 1–5 × `{anchor u8, range f32}` | `range_stream` |
//! | 1 | 1 | down | 1–5 × `{anchor u8, range fp16}` | `range_stream_fp16` |
//! | 1 | 2 | up | `[dest u8, data ≤ 28]` | `lpp_short` |
//! | 1 | 2 | down | `[dest u8, success u8]` (the request's bytes 0–1 kept) | `lpp_short_reply` |
//! | 1 | 3 | up | — (deprecated → supervisor 0x03) | `emergency_stop` |
//! | 1 | 4 | up | — (deprecated → supervisor 0x04) | `emergency_stop_watchdog` |
//! | 1 | 6 / 7 | both | raw stream bytes ≤ 29 | `gnss_nmea` / `gnss_proprietary` |
//! | 1 | 8 | up | `[x, y, z, qx, qy, qz, qw]` (28 bytes) | `ext_pose` |
//! | 1 | 9 | up | 1–2 × `{id u8, x, y, z i16 mm, quat u32}` (11 bytes each) | `ext_pose_packed` |
//! | 1 | 10 | down | `[bs u8, 2 × {sweep f32, 3 × diff fp16}]` (21 bytes) | `lh_angle_stream` |
//! | 1 | 11 | up | `[geo_mask u16, calib_mask u16]` | `lh_persist_data` |
//! | 1 | 11 | down | `[success u8]` | `lh_persist_data_reply` |
//! | 1 | 12 | down | as 10, then `group << 4 \| base_station_count` | `lh_matched_angle_stream` |
//! | 2 | — | up | 1–4 × `{id u8, x, y, z i16 mm}` (7 bytes each, no type byte) | `ext_position_packed` |
//!
//! Packed items are keyed by `id`, the low byte of the target's radio address
//! (`E7E7E7E707` → 7): the matching Crazyflie feeds its estimator and every other one stores the
//! item as a peer position, so one (broadcast) packet serves 4 vehicles, or 2 for poses.
//! [`PackedPosition::from_m`] / [`PackedPose::from_m`] convert from metres, and
//! [`Localization::ext_position_packets`] / [`Localization::ext_pose_packets`] split a swarm
//! into packets.
//!
//! Type 12's extra byte follows the sweeps (as crazyflie-lib-rs reads it). In types 10/12 the
//! fp16 `diffs_rad` are the first sensor's angle minus each other sensor's. Lists decode with 0
//! items too (the firmware handles `size / item` items), and an incomplete trailing item is
//! `Truncated`.

use crate::error::{DecodeError, EncodeError};
use crate::generic::scaled_i16;
use crate::header::{Channel, Direction, Port, MAX_PAYLOAD};
use crate::message::Service;
use crate::wire::{Reader, Writer};
use arrayvec::ArrayVec;
use half::f16;

/// Anchors in one range stream report.
pub const MAX_RANGES: usize = 5;
/// Items in one channel-2 packed position packet.
pub const MAX_PACKED_POSITIONS: usize = 4;
/// Items in one type-9 packed pose packet.
pub const MAX_PACKED_POSES: usize = 2;
/// Largest LPP short packet body after the destination byte.
pub const MAX_LPP_DATA: usize = MAX_PAYLOAD - 2;
/// Largest GNSS chunk after the type byte.
pub const MAX_GNSS_DATA: usize = MAX_PAYLOAD - 1;

/// One anchor's range in a range stream report.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct AnchorRange {
    pub anchor_id: u8,
    pub range_m: f32,
}

/// One vehicle's position in a channel-2 packed packet.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct PackedPosition {
    /// Low byte of the target's radio address.
    pub id: u8,
    pub x_mm: i16,
    pub y_mm: i16,
    pub z_mm: i16,
}

impl PackedPosition {
    /// From metres, rounded to the nearest millimetre. Refuses non-finite values and positions
    /// outside ±32.767 m.
    pub fn from_m(id: u8, pos_m: [f32; 3]) -> Result<PackedPosition, EncodeError> {
        let [x, y, z] = pos_m;
        Ok(PackedPosition {
            id,
            x_mm: scaled_i16(x, 1000.0, true, "x_mm")?,
            y_mm: scaled_i16(y, 1000.0, true, "y_mm")?,
            z_mm: scaled_i16(z, 1000.0, true, "z_mm")?,
        })
    }

    /// The position in metres.
    pub fn to_m(self) -> [f32; 3] {
        [self.x_mm, self.y_mm, self.z_mm].map(|v| f32::from(v) / 1000.0)
    }
}

/// One vehicle's pose in a type-9 packed packet.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct PackedPose {
    /// Low byte of the target's radio address.
    pub id: u8,
    pub x_mm: i16,
    pub y_mm: i16,
    pub z_mm: i16,
    /// Compressed quaternion ([`crate::quat`]).
    pub quat_compressed: u32,
}

impl PackedPose {
    /// From metres (rounded to mm) and a quaternion `[x, y, z, w]` (normalised, compressed).
    pub fn from_m(id: u8, pos_m: [f32; 3], quat: [f32; 4]) -> Result<PackedPose, EncodeError> {
        let p = PackedPosition::from_m(id, pos_m)?;
        Ok(PackedPose {
            id,
            x_mm: p.x_mm,
            y_mm: p.y_mm,
            z_mm: p.z_mm,
            quat_compressed: crate::quat::compress(quat)?,
        })
    }
}

/// One Lighthouse sweep: the angle and the differences to the other three sensors.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct LhSweep {
    pub sweep_rad: f32,
    /// Sent as fp16: encoding rounds to half precision.
    pub diffs_rad: [f32; 3],
}

/// A port-6 packet.
#[derive(Debug, Clone, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(tag = "kind", rename_all = "snake_case"))]
pub enum Localization {
    /// Ch 0: external position → Kalman filter (std dev param `locSrv.extPosStdDev`).
    ExtPosition { x_m: f32, y_m: f32, z_m: f32 },
    /// Type 0 (enable with `locSrv.enRangeStreamFP32`).
    RangeStream {
        ranges: ArrayVec<AnchorRange, MAX_RANGES>,
    },
    /// Type 1: ranges as fp16 (encoding rounds to half precision).
    RangeStreamFp16 {
        ranges: ArrayVec<AnchorRange, MAX_RANGES>,
    },
    /// Type 2 up: an LPP short packet for the LPS anchor `dest`.
    LppShort {
        dest: u8,
        #[cfg_attr(feature = "serde", serde(with = "crate::serde_util::hex_bytes"))]
        data: ArrayVec<u8, MAX_LPP_DATA>,
    },
    /// Type 2 down: the firmware answers in the request's buffer, so `dest` is the request's.
    LppShortReply { dest: u8, success: bool },
    /// Type 3.
    EmergencyStop {},
    /// Type 4.
    EmergencyStopWatchdog {},
    /// Type 6: a chunk of NMEA text.
    GnssNmea {
        #[cfg_attr(feature = "serde", serde(with = "crate::serde_util::hex_bytes"))]
        data: ArrayVec<u8, MAX_GNSS_DATA>,
    },
    /// Type 7: a chunk of a proprietary GNSS stream.
    GnssProprietary {
        #[cfg_attr(feature = "serde", serde(with = "crate::serde_util::hex_bytes"))]
        data: ArrayVec<u8, MAX_GNSS_DATA>,
    },
    /// Type 8: position and orientation quaternion.
    ExtPose {
        x_m: f32,
        y_m: f32,
        z_m: f32,
        qx: f32,
        qy: f32,
        qz: f32,
        qw: f32,
    },
    /// Type 9.
    ExtPosePacked {
        poses: ArrayVec<PackedPose, MAX_PACKED_POSES>,
    },
    /// Type 10.
    LhAngleStream {
        base_station: u8,
        sweeps: [LhSweep; 2],
    },
    /// Type 11 up: persist the geometry/calibration of the base stations in the masks.
    LhPersistData { geo_mask: u16, calib_mask: u16 },
    /// Type 11 down.
    LhPersistDataReply { success: bool },
    /// Type 12.
    LhMatchedAngleStream {
        base_station: u8,
        sweeps: [LhSweep; 2],
        /// 0–15.
        group_id: u8,
        /// 0–15.
        base_station_count: u8,
    },
    /// Ch 2.
    ExtPositionPacked {
        positions: ArrayVec<PackedPosition, MAX_PACKED_POSITIONS>,
    },
}

impl Localization {
    /// Channel-2 packets for any number of positions, 4 per packet (⌈N/4⌉ packets), in order.
    pub fn ext_position_packets(
        positions: &[PackedPosition],
    ) -> impl Iterator<Item = Localization> + '_ {
        positions
            .chunks(MAX_PACKED_POSITIONS)
            .map(|c| Localization::ExtPositionPacked {
                positions: c.iter().copied().collect(),
            })
    }

    /// Type-9 packets for any number of poses, 2 per packet (⌈N/2⌉ packets), in order.
    pub fn ext_pose_packets(poses: &[PackedPose]) -> impl Iterator<Item = Localization> + '_ {
        poses
            .chunks(MAX_PACKED_POSES)
            .map(|c| Localization::ExtPosePacked {
                poses: c.iter().copied().collect(),
            })
    }

    /// The generic type byte of a channel-1 packet.
    pub fn type_byte(&self) -> Option<u8> {
        use Localization::*;
        Some(match self {
            ExtPosition { .. } | ExtPositionPacked { .. } => return None,
            RangeStream { .. } => 0,
            RangeStreamFp16 { .. } => 1,
            LppShort { .. } | LppShortReply { .. } => 2,
            EmergencyStop {} => 3,
            EmergencyStopWatchdog {} => 4,
            GnssNmea { .. } => 6,
            GnssProprietary { .. } => 7,
            ExtPose { .. } => 8,
            ExtPosePacked { .. } => 9,
            LhAngleStream { .. } => 10,
            LhPersistData { .. } | LhPersistDataReply { .. } => 11,
            LhMatchedAngleStream { .. } => 12,
        })
    }
}

/// The rest of the payload as a list of `size`-byte items, at most `N`.
fn items<T, const N: usize>(
    r: &mut Reader,
    size: usize,
    what: &'static str,
    item: impl Fn(&mut Reader) -> Result<T, DecodeError>,
) -> Result<ArrayVec<T, N>, DecodeError> {
    let start = r.position();
    let rem = r.remaining();
    if !rem.is_multiple_of(size) {
        return Err(DecodeError::Truncated {
            what,
            needed: start + (rem / size + 1) * size,
            got: start + rem,
        });
    }
    if rem / size > N {
        return Err(DecodeError::TooLong {
            what,
            len: start + rem,
            max: start + N * size,
        });
    }
    let mut out = ArrayVec::new();
    while r.remaining() > 0 {
        // Cannot overflow: the count was checked against N above.
        let _ = out.try_push(item(r)?);
    }
    Ok(out)
}

/// The rest of the payload as an inline buffer of at most `N` bytes (shared by the services
/// that carry opaque bytes: GNSS, LPP, computation data, platform text).
pub(crate) fn rest_bytes<const N: usize>(
    r: &mut Reader,
    what: &'static str,
) -> Result<ArrayVec<u8, N>, DecodeError> {
    let start = r.position();
    let rest = r.rest();
    let mut out = ArrayVec::new();
    out.try_extend_from_slice(rest)
        .map_err(|_| DecodeError::TooLong {
            what,
            len: start + rest.len(),
            max: start + N,
        })?;
    Ok(out)
}

fn f16_at(r: &mut Reader, what: &'static str) -> Result<f32, DecodeError> {
    Ok(f16::from_bits(r.u16(what)?).to_f32())
}

fn sweeps(r: &mut Reader) -> Result<[LhSweep; 2], DecodeError> {
    let mut one = || -> Result<LhSweep, DecodeError> {
        Ok(LhSweep {
            sweep_rad: r.f32("sweep_rad")?,
            diffs_rad: [
                f16_at(r, "diffs_rad")?,
                f16_at(r, "diffs_rad")?,
                f16_at(r, "diffs_rad")?,
            ],
        })
    };
    Ok([one()?, one()?])
}

fn write_sweeps(w: &mut Writer, s: &[LhSweep; 2]) -> Result<(), EncodeError> {
    for sweep in s {
        w.f32(sweep.sweep_rad)?;
        for d in sweep.diffs_rad {
            w.u16(f16::from_f32(d).to_bits())?;
        }
    }
    Ok(())
}

fn decode_generic(dir: Direction, payload: &[u8]) -> Result<Localization, DecodeError> {
    use Localization::*;
    let mut r = Reader::new(payload);
    let r = &mut r;
    let up = dir == Direction::Uplink;
    let m = match r.u8("localization type")? {
        0 => RangeStream {
            ranges: items(r, 5, "range stream", |r| {
                Ok(AnchorRange {
                    anchor_id: r.u8("anchor_id")?,
                    range_m: r.f32("range_m")?,
                })
            })?,
        },
        1 => RangeStreamFp16 {
            ranges: items(r, 3, "range stream", |r| {
                Ok(AnchorRange {
                    anchor_id: r.u8("anchor_id")?,
                    range_m: f16_at(r, "range_m")?,
                })
            })?,
        },
        2 if up => LppShort {
            dest: r.u8("dest")?,
            data: rest_bytes(r, "lpp short data")?,
        },
        2 => LppShortReply {
            dest: r.u8("dest")?,
            success: r.u8("success")? != 0,
        },
        3 => EmergencyStop {},
        4 => EmergencyStopWatchdog {},
        6 => GnssNmea {
            data: rest_bytes(r, "gnss data")?,
        },
        7 => GnssProprietary {
            data: rest_bytes(r, "gnss data")?,
        },
        8 => ExtPose {
            x_m: r.f32_finite("x_m")?,
            y_m: r.f32_finite("y_m")?,
            z_m: r.f32_finite("z_m")?,
            qx: r.f32_finite("qx")?,
            qy: r.f32_finite("qy")?,
            qz: r.f32_finite("qz")?,
            qw: r.f32_finite("qw")?,
        },
        9 => ExtPosePacked {
            poses: items(r, 11, "ext pose packed", |r| {
                Ok(PackedPose {
                    id: r.u8("id")?,
                    x_mm: r.i16("x_mm")?,
                    y_mm: r.i16("y_mm")?,
                    z_mm: r.i16("z_mm")?,
                    quat_compressed: r.u32("quat_compressed")?,
                })
            })?,
        },
        10 => LhAngleStream {
            base_station: r.u8("base_station")?,
            sweeps: sweeps(r)?,
        },
        11 if up => LhPersistData {
            geo_mask: r.u16("geo_mask")?,
            calib_mask: r.u16("calib_mask")?,
        },
        11 => LhPersistDataReply {
            success: r.u8("success")? != 0,
        },
        12 => {
            let base_station = r.u8("base_station")?;
            let sweeps = sweeps(r)?;
            let b = r.u8("group and count")?;
            LhMatchedAngleStream {
                base_station,
                sweeps,
                group_id: b >> 4,
                base_station_count: b & 0x0F,
            }
        }
        value => {
            return Err(DecodeError::UnknownType {
                port: Localization::PORT.get(),
                what: "localization type",
                value,
            })
        }
    };
    r.finish("localization packet")?;
    Ok(m)
}

impl Service for Localization {
    const PORT: Port = Port::LOCALIZATION;

    fn decode(dir: Direction, channel: Channel, payload: &[u8]) -> Result<Self, DecodeError> {
        match channel.get() {
            0 => {
                let mut r = Reader::new(payload);
                let m = Localization::ExtPosition {
                    x_m: r.f32_finite("x_m")?,
                    y_m: r.f32_finite("y_m")?,
                    z_m: r.f32_finite("z_m")?,
                };
                r.finish("ext position")?;
                Ok(m)
            }
            1 => decode_generic(dir, payload),
            2 => {
                let mut r = Reader::new(payload);
                let positions = items(&mut r, 7, "ext position packed", |r| {
                    Ok(PackedPosition {
                        id: r.u8("id")?,
                        x_mm: r.i16("x_mm")?,
                        y_mm: r.i16("y_mm")?,
                        z_mm: r.i16("z_mm")?,
                    })
                })?;
                Ok(Localization::ExtPositionPacked { positions })
            }
            ch => Err(DecodeError::UnknownChannel {
                port: Self::PORT.get(),
                channel: ch,
            }),
        }
    }

    fn channel(&self) -> Channel {
        match self {
            Localization::ExtPosition { .. } => Channel::C0,
            Localization::ExtPositionPacked { .. } => Channel::C2,
            _ => Channel::C1,
        }
    }

    fn encode_payload(&self, w: &mut Writer) -> Result<(), EncodeError> {
        use Localization::*;
        if let Some(t) = self.type_byte() {
            w.u8(t)?;
        }
        match self {
            ExtPosition { x_m, y_m, z_m } => {
                w.f32_finite(*x_m, "x_m")?;
                w.f32_finite(*y_m, "y_m")?;
                w.f32_finite(*z_m, "z_m")
            }
            RangeStream { ranges } => {
                for a in ranges {
                    w.u8(a.anchor_id)?;
                    w.f32(a.range_m)?;
                }
                Ok(())
            }
            RangeStreamFp16 { ranges } => {
                for a in ranges {
                    w.u8(a.anchor_id)?;
                    w.u16(f16::from_f32(a.range_m).to_bits())?;
                }
                Ok(())
            }
            LppShort { dest, data } => {
                w.u8(*dest)?;
                w.bytes(data)
            }
            LppShortReply { dest, success } => {
                w.u8(*dest)?;
                w.u8(u8::from(*success))
            }
            EmergencyStop {} | EmergencyStopWatchdog {} => Ok(()),
            GnssNmea { data } | GnssProprietary { data } => w.bytes(data),
            ExtPose {
                x_m,
                y_m,
                z_m,
                qx,
                qy,
                qz,
                qw,
            } => {
                for (v, name) in [
                    (x_m, "x_m"),
                    (y_m, "y_m"),
                    (z_m, "z_m"),
                    (qx, "qx"),
                    (qy, "qy"),
                    (qz, "qz"),
                    (qw, "qw"),
                ] {
                    w.f32_finite(*v, name)?;
                }
                Ok(())
            }
            ExtPosePacked { poses } => {
                for p in poses {
                    w.u8(p.id)?;
                    w.i16(p.x_mm)?;
                    w.i16(p.y_mm)?;
                    w.i16(p.z_mm)?;
                    w.u32(p.quat_compressed)?;
                }
                Ok(())
            }
            LhAngleStream {
                base_station,
                sweeps,
            } => {
                w.u8(*base_station)?;
                write_sweeps(w, sweeps)
            }
            LhPersistData {
                geo_mask,
                calib_mask,
            } => {
                w.u16(*geo_mask)?;
                w.u16(*calib_mask)
            }
            LhPersistDataReply { success } => w.u8(u8::from(*success)),
            LhMatchedAngleStream {
                base_station,
                sweeps,
                group_id,
                base_station_count,
            } => {
                if *group_id > 0x0F || *base_station_count > 0x0F {
                    return Err(EncodeError::Invalid {
                        field: "group_id",
                        reason: "group id and base station count are 4 bits each (0-15)",
                    });
                }
                w.u8(*base_station)?;
                write_sweeps(w, sweeps)?;
                w.u8((group_id << 4) | base_station_count)
            }
            ExtPositionPacked { positions } => {
                for p in positions {
                    w.u8(p.id)?;
                    w.i16(p.x_mm)?;
                    w.i16(p.y_mm)?;
                    w.i16(p.z_mm)?;
                }
                Ok(())
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::message::Message;
    use proptest::prelude::*;

    const UP: Direction = Direction::Uplink;
    const DOWN: Direction = Direction::Downlink;

    fn f(v: &[f32]) -> Vec<u8> {
        v.iter().flat_map(|x| x.to_le_bytes()).collect()
    }

    fn bytes(m: &Localization) -> Vec<u8> {
        Message::Localization(m.clone())
            .to_bytes()
            .unwrap()
            .to_vec()
    }

    fn check(dir: Direction, m: Localization, want: &[u8]) {
        assert_eq!(bytes(&m), want, "{m:?}");
        assert_eq!(Message::decode(dir, want), Ok(Message::Localization(m)));
    }

    #[test]
    fn golden_cflib() {
        use Localization::*;
        // cflib send_extpos([1, 2, 3]): header 0x6C, <fff.
        check(
            UP,
            ExtPosition {
                x_m: 1.0,
                y_m: 2.0,
                z_m: 3.0,
            },
            &[&[0x6C][..], &f(&[1.0, 2.0, 3.0])].concat(),
        );
        // cflib send_extpose(pos, quat): header 0x6D, <Bfffffff with type 8.
        check(
            UP,
            ExtPose {
                x_m: 1.0,
                y_m: 2.0,
                z_m: 3.0,
                qx: 0.0,
                qy: 0.0,
                qz: 0.0,
                qw: 1.0,
            },
            &[&[0x6D, 8][..], &f(&[1.0, 2.0, 3.0, 0.0, 0.0, 0.0, 1.0])].concat(),
        );
        check(UP, EmergencyStop {}, &[0x6D, 3]);
        check(UP, EmergencyStopWatchdog {}, &[0x6D, 4]);
        // cflib send_short_lpp_packet(dest, data): <BB + data.
        check(
            UP,
            LppShort {
                dest: 5,
                data: [0xF0, 0x01, 0x02].into_iter().collect(),
            },
            &[0x6D, 2, 5, 0xF0, 0x01, 0x02],
        );
        // cflib send_lh_persist_data_packet: <BHH.
        check(
            UP,
            LhPersistData {
                geo_mask: 0x0003,
                calib_mask: 0x0102,
            },
            &[0x6D, 11, 3, 0, 2, 1],
        );
    }

    #[test]
    fn golden_downlink() {
        use Localization::*;
        check(
            DOWN,
            LppShortReply {
                dest: 1,
                success: true,
            },
            &[0x6D, 2, 1, 1],
        );
        check(DOWN, LhPersistDataReply { success: false }, &[0x6D, 11, 0]);
        let ranges: ArrayVec<AnchorRange, 5> = (0..5)
            .map(|i| AnchorRange {
                anchor_id: i,
                range_m: f32::from(i) + 0.5,
            })
            .collect();
        let mut want = vec![0x6D, 0];
        for a in &ranges {
            want.push(a.anchor_id);
            want.extend_from_slice(&a.range_m.to_le_bytes());
        }
        assert_eq!(want.len(), 27);
        check(
            DOWN,
            RangeStream {
                ranges: ranges.clone(),
            },
            &want,
        );
        // fp16 1.5 = 0x3E00.
        check(
            DOWN,
            RangeStreamFp16 {
                ranges: [AnchorRange {
                    anchor_id: 7,
                    range_m: 1.5,
                }]
                .into_iter()
                .collect(),
            },
            &[0x6D, 1, 7, 0x00, 0x3E],
        );
        let sweeps = [
            LhSweep {
                sweep_rad: 0.25,
                diffs_rad: [0.5, -0.5, 0.0],
            },
            LhSweep {
                sweep_rad: -1.0,
                diffs_rad: [1.0, 2.0, 0.125],
            },
        ];
        let mut want = vec![0x6D, 10, 1];
        want.extend_from_slice(&f(&[0.25]));
        want.extend_from_slice(&[0x00, 0x38, 0x00, 0xB8, 0x00, 0x00]);
        want.extend_from_slice(&f(&[-1.0]));
        want.extend_from_slice(&[0x00, 0x3C, 0x00, 0x40, 0x00, 0x30]);
        assert_eq!(want.len(), 2 + 21);
        check(
            DOWN,
            LhAngleStream {
                base_station: 1,
                sweeps,
            },
            &want,
        );
        want[1] = 12;
        want.push(0x32);
        check(
            DOWN,
            LhMatchedAngleStream {
                base_station: 1,
                sweeps,
                group_id: 3,
                base_station_count: 2,
            },
            &want,
        );
        check(
            DOWN,
            GnssNmea {
                data: b"$GPGGA".iter().copied().collect(),
            },
            &[&[0x6D, 6][..], b"$GPGGA"].concat(),
        );
        check(
            DOWN,
            GnssProprietary {
                data: [1u8, 2].into_iter().collect(),
            },
            &[0x6D, 7, 1, 2],
        );
    }

    #[test]
    fn packed_positions() {
        // Crazyswarm-style broadcast: header 0x6E, 4 × {id, x, y, z mm}.
        let p: Vec<PackedPosition> = (1..=6u8)
            .map(|i| PackedPosition::from_m(i, [f32::from(i), -0.0015, 1.2344]).unwrap())
            .collect();
        assert_eq!(
            p[0],
            PackedPosition {
                id: 1,
                x_mm: 1000,
                y_mm: -2,
                z_mm: 1234
            }
        );
        let pkts: Vec<Localization> = Localization::ext_position_packets(&p).collect();
        assert_eq!(pkts.len(), 2);
        let b0 = bytes(&pkts[0]);
        assert_eq!(b0.len(), 1 + 28);
        assert_eq!(&b0[..8], &[0x6E, 1, 0xE8, 0x03, 0xFE, 0xFF, 0xD2, 0x04]);
        assert_eq!(bytes(&pkts[1]).len(), 1 + 14);
        for pk in &pkts {
            assert_eq!(
                Message::decode(UP, &bytes(pk)),
                Ok(Message::Localization(pk.clone()))
            );
        }
        assert_eq!(Localization::ext_position_packets(&[]).count(), 0);
        assert_eq!(Localization::ext_position_packets(&p[..4]).count(), 1);
        // Out of range and non-finite.
        assert!(matches!(
            PackedPosition::from_m(1, [32.768, 0.0, 0.0]),
            Err(EncodeError::Invalid { field: "x_mm", .. })
        ));
        assert!(PackedPosition::from_m(1, [-32.768, 0.0, 0.0]).is_ok());
        assert!(matches!(
            PackedPosition::from_m(1, [0.0, f32::NAN, 0.0]),
            Err(EncodeError::NonFinite { field: "y_mm" })
        ));
        assert_eq!(p[0].to_m(), [1.0, -0.002, 1.234]);
    }

    #[test]
    fn packed_poses() {
        let poses: Vec<PackedPose> = (0..3u8)
            .map(|i| PackedPose::from_m(i, [0.5, 0.0, -0.25], [0.0, 0.0, 0.0, 1.0]).unwrap())
            .collect();
        let pkts: Vec<Localization> = Localization::ext_pose_packets(&poses).collect();
        assert_eq!(pkts.len(), 2);
        let b = bytes(&pkts[0]);
        assert_eq!(b.len(), 2 + 22);
        assert_eq!(
            &b[..13],
            &[0x6D, 9, 0, 0xF4, 0x01, 0, 0, 0x06, 0xFF, 0, 0, 0, 0xC0]
        );
        assert_eq!(
            Message::decode(UP, &b),
            Ok(Message::Localization(pkts[0].clone()))
        );
        assert!(PackedPose::from_m(0, [0.0; 3], [0.0; 4]).is_err());
    }

    #[test]
    fn errors() {
        let d = |dir, b: &[u8]| Message::decode(dir, b);
        assert!(matches!(
            d(UP, &[0x6D, 5]),
            Err(DecodeError::UnknownType {
                port: 6,
                value: 5,
                ..
            })
        ));
        assert!(matches!(
            d(UP, &[0x6D, 13]),
            Err(DecodeError::UnknownType { .. })
        ));
        assert!(matches!(d(UP, &[0x6D]), Err(DecodeError::Truncated { .. })));
        assert!(matches!(
            d(UP, &[0x6D, 3, 0]),
            Err(DecodeError::TooLong { .. })
        ));
        assert!(matches!(
            d(UP, &[0x6C, 0, 0, 0]),
            Err(DecodeError::Truncated { .. })
        ));
        let nan = [&[0x6C][..], &f(&[0.0, f32::NAN, 0.0])].concat();
        assert_eq!(d(UP, &nan), Err(DecodeError::NonFinite { field: "y_m" }));
        // Packed: partial item, too many items.
        assert!(matches!(
            d(UP, &[0x6E, 1, 0, 0, 0, 0, 0]),
            Err(DecodeError::Truncated { .. })
        ));
        assert!(matches!(
            d(UP, &[0x6E; 30]),
            Err(DecodeError::Truncated { .. })
        ));
        let five = [&[0x6E][..], &[0u8; 35]].concat();
        assert!(Message::decode(UP, &five).is_err());
        assert!(matches!(
            Localization::decode(UP, Channel::C2, &[0u8; 35]),
            Err(DecodeError::TooLong { .. })
        ));
        assert!(matches!(
            Localization::decode(UP, Channel::C1, &[&[9u8][..], &[0u8; 33]].concat()),
            Err(DecodeError::TooLong { .. })
        ));
        assert!(matches!(
            d(UP, &[0x6D, 9, 0, 0]),
            Err(DecodeError::Truncated { .. })
        ));
        assert!(matches!(
            d(DOWN, &[0x6D, 0, 1, 0, 0]),
            Err(DecodeError::Truncated { .. })
        ));
        assert!(matches!(d(UP, &[0x6F]), Ok(Message::Raw(_))));
        assert!(Localization::ExtPose {
            x_m: 0.0,
            y_m: 0.0,
            z_m: 0.0,
            qx: 0.0,
            qy: 0.0,
            qz: 0.0,
            qw: f32::INFINITY
        }
        .to_raw()
        .is_err());
        let bad = Localization::LhMatchedAngleStream {
            base_station: 0,
            sweeps: [LhSweep {
                sweep_rad: 0.0,
                diffs_rad: [0.0; 3],
            }; 2],
            group_id: 16,
            base_station_count: 0,
        };
        assert!(bad.to_raw().is_err());
    }

    #[cfg(feature = "serde")]
    #[test]
    fn json() {
        let m = Message::Localization(Localization::ExtPositionPacked {
            positions: [PackedPosition {
                id: 7,
                x_mm: 1,
                y_mm: 2,
                z_mm: 3,
            }]
            .into_iter()
            .collect(),
        });
        let j = serde_json::to_string(&m).unwrap();
        assert_eq!(
            j,
            r#"{"service":"localization","kind":"ext_position_packed","positions":[{"id":7,"x_mm":1,"y_mm":2,"z_mm":3}]}"#
        );
        assert_eq!(serde_json::from_str::<Message>(&j).unwrap(), m);
        let e: Message = serde_json::from_str(
            r#"{"service":"localization","kind":"lpp_short","dest":3,"data":"f001"}"#,
        )
        .unwrap();
        assert_eq!(e.to_bytes().unwrap().as_slice(), &[0x6D, 2, 3, 0xF0, 0x01]);
    }

    fn fin() -> impl Strategy<Value = f32> + Clone {
        -1e6f32..1e6
    }

    /// Values exactly representable in fp16, so fp16 fields round-trip.
    fn half() -> impl Strategy<Value = f32> + Clone {
        any::<u16>()
            .prop_map(|b| f16::from_bits(b).to_f32())
            .prop_filter("finite", |v| v.is_finite())
    }

    fn sweep() -> impl Strategy<Value = LhSweep> + Clone {
        (fin(), prop::array::uniform3(half())).prop_map(|(sweep_rad, diffs_rad)| LhSweep {
            sweep_rad,
            diffs_rad,
        })
    }

    fn arb() -> impl Strategy<Value = (Direction, Localization)> {
        use Localization::*;
        let dir = prop_oneof![Just(UP), Just(DOWN)];
        let bytes = |n| prop::collection::vec(any::<u8>(), 0..=n);
        prop_oneof![
            prop::array::uniform3(fin()).prop_map(|v| (
                UP,
                ExtPosition {
                    x_m: v[0],
                    y_m: v[1],
                    z_m: v[2]
                }
            )),
            prop::collection::vec((any::<u8>(), fin()), 0..=5).prop_map(|v| (
                DOWN,
                RangeStream {
                    ranges: v
                        .into_iter()
                        .map(|(anchor_id, range_m)| AnchorRange { anchor_id, range_m })
                        .collect()
                }
            )),
            prop::collection::vec((any::<u8>(), half()), 0..=5).prop_map(|v| (
                DOWN,
                RangeStreamFp16 {
                    ranges: v
                        .into_iter()
                        .map(|(anchor_id, range_m)| AnchorRange { anchor_id, range_m })
                        .collect()
                }
            )),
            (any::<u8>(), bytes(MAX_LPP_DATA)).prop_map(|(dest, d)| (
                UP,
                LppShort {
                    dest,
                    data: d.into_iter().collect()
                }
            )),
            (any::<u8>(), any::<bool>())
                .prop_map(|(dest, success)| (DOWN, LppShortReply { dest, success })),
            Just((UP, EmergencyStop {})),
            Just((UP, EmergencyStopWatchdog {})),
            (dir.clone(), bytes(MAX_GNSS_DATA)).prop_map(|(d, v)| (
                d,
                GnssNmea {
                    data: v.into_iter().collect()
                }
            )),
            (dir, bytes(MAX_GNSS_DATA)).prop_map(|(d, v)| (
                d,
                GnssProprietary {
                    data: v.into_iter().collect()
                }
            )),
            prop::array::uniform7(fin()).prop_map(|v| (
                UP,
                ExtPose {
                    x_m: v[0],
                    y_m: v[1],
                    z_m: v[2],
                    qx: v[3],
                    qy: v[4],
                    qz: v[5],
                    qw: v[6]
                }
            )),
            prop::collection::vec((any::<u8>(), any::<[i16; 3]>(), any::<u32>()), 0..=2).prop_map(
                |v| (
                    UP,
                    ExtPosePacked {
                        poses: v
                            .into_iter()
                            .map(|(id, p, q)| PackedPose {
                                id,
                                x_mm: p[0],
                                y_mm: p[1],
                                z_mm: p[2],
                                quat_compressed: q
                            })
                            .collect()
                    }
                )
            ),
            (any::<u8>(), sweep(), sweep()).prop_map(|(base_station, a, b)| (
                DOWN,
                LhAngleStream {
                    base_station,
                    sweeps: [a, b]
                }
            )),
            (any::<u16>(), any::<u16>()).prop_map(|(geo_mask, calib_mask)| (
                UP,
                LhPersistData {
                    geo_mask,
                    calib_mask
                }
            )),
            any::<bool>().prop_map(|success| (DOWN, LhPersistDataReply { success })),
            (any::<u8>(), sweep(), sweep(), 0u8..16, 0u8..16).prop_map(
                |(base_station, a, b, group_id, base_station_count)| (
                    DOWN,
                    LhMatchedAngleStream {
                        base_station,
                        sweeps: [a, b],
                        group_id,
                        base_station_count
                    }
                )
            ),
            prop::collection::vec((any::<u8>(), any::<[i16; 3]>()), 0..=4).prop_map(|v| (
                UP,
                ExtPositionPacked {
                    positions: v
                        .into_iter()
                        .map(|(id, p)| PackedPosition {
                            id,
                            x_mm: p[0],
                            y_mm: p[1],
                            z_mm: p[2]
                        })
                        .collect()
                }
            )),
        ]
    }

    proptest! {
        #[test]
        fn round_trip((dir, m) in arb()) {
            let raw = m.to_raw().unwrap();
            prop_assert_eq!(Localization::decode(dir, raw.header.channel, &raw.payload), Ok(m.clone()));
            #[cfg(feature = "serde")]
            prop_assert_eq!(serde_json::from_str::<Localization>(&serde_json::to_string(&m).unwrap()).unwrap(), m);
        }

        #[test]
        fn packed_builder(pos in prop::collection::vec((any::<u8>(), prop::array::uniform3(-32.0f32..32.0)), 0..20)) {
            let items: Vec<PackedPosition> = pos.iter().map(|&(id, p)| PackedPosition::from_m(id, p).unwrap()).collect();
            let pkts: Vec<Localization> = Localization::ext_position_packets(&items).collect();
            prop_assert_eq!(pkts.len(), items.len().div_ceil(4));
            let mut back = Vec::new();
            for pk in &pkts {
                let raw = pk.to_raw().unwrap();
                match Localization::decode(UP, raw.header.channel, &raw.payload).unwrap() {
                    Localization::ExtPositionPacked { positions } => back.extend(positions),
                    other => prop_assert!(false, "{other:?}"),
                }
            }
            prop_assert_eq!(back, items.clone());
            for (&(_, p), it) in pos.iter().zip(&items) {
                for (a, b) in p.iter().zip(it.to_m()) {
                    prop_assert!((a - b).abs() <= 0.0005 + 1e-6);
                }
            }
        }

        #[test]
        fn never_panics(up in any::<bool>(), ch in 0u8..4, bytes in prop::collection::vec(any::<u8>(), 0..40)) {
            let dir = if up { UP } else { DOWN };
            let _ = Localization::decode(dir, Channel::new(ch).unwrap(), &bytes);
        }
    }
}
