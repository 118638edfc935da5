//! Port 3: the legacy roll/pitch/yaw-rate/thrust commander (uplink only).
//!
//! | ch | payload | bytes |
//! |---|---|---|
//! | 0 | `[roll f32, pitch f32, yawrate f32, thrust u16]` | 14 |
//!
//! Fields hold the values **as they are on the wire**. cflib's `send_setpoint(roll, pitch,
//! yawrate, thrust)` negates `pitch` before packing, so a cflib call with pitch `p` is
//! [`Commander::Rpyt`] with `pitch_deg = -p`; [`Commander::from_cflib`] does that for you.
//! The firmware in turn negates the received yaw rate. With the default flight modes roll and
//! pitch are angles (deg) and yaw is a rate (deg/s). Thrust is raw 0–65535: the firmware keeps it
//! locked until a packet with thrust 0 arrives, treats < 1000 as 0 and clamps at 60000.

use crate::error::{DecodeError, EncodeError};
use crate::header::{Channel, Direction, Port};
use crate::message::Service;
use crate::wire::{Reader, Writer};

/// A port-3 setpoint.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(tag = "kind", rename_all = "snake_case"))]
pub enum Commander {
    /// Legacy RPYT setpoint. All floats must be finite.
    Rpyt {
        roll_deg: f32,
        /// Wire value: cflib sends the negation of its `pitch` argument.
        pitch_deg: f32,
        /// Wire value: the firmware negates it before use.
        yawrate_dps: f32,
        thrust: u16,
    },
}

impl Commander {
    /// The packet cflib's `Commander.send_setpoint(roll, pitch, yawrate, thrust)` sends
    /// (it puts `-pitch` on the wire).
    pub fn from_cflib(roll_deg: f32, pitch_deg: f32, yawrate_dps: f32, thrust: u16) -> Commander {
        Commander::Rpyt {
            roll_deg,
            pitch_deg: -pitch_deg,
            yawrate_dps,
            thrust,
        }
    }
}

impl Service for Commander {
    const PORT: Port = Port::COMMANDER;

    fn decode(_dir: Direction, channel: Channel, payload: &[u8]) -> Result<Self, DecodeError> {
        if channel != Channel::C0 {
            return Err(DecodeError::UnknownChannel {
                port: Self::PORT.get(),
                channel: channel.get(),
            });
        }
        let mut r = Reader::new(payload);
        let m = Commander::Rpyt {
            roll_deg: r.f32_finite("roll_deg")?,
            pitch_deg: r.f32_finite("pitch_deg")?,
            yawrate_dps: r.f32_finite("yawrate_dps")?,
            thrust: r.u16("thrust")?,
        };
        r.finish("rpyt setpoint")?;
        Ok(m)
    }

    fn channel(&self) -> Channel {
        Channel::C0
    }

    fn encode_payload(&self, w: &mut Writer) -> Result<(), EncodeError> {
        match *self {
            Commander::Rpyt {
                roll_deg,
                pitch_deg,
                yawrate_dps,
                thrust,
            } => {
                w.f32_finite(roll_deg, "roll_deg")?;
                w.f32_finite(pitch_deg, "pitch_deg")?;
                w.f32_finite(yawrate_dps, "yawrate_dps")?;
                w.u16(thrust)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::message::Message;
    use proptest::prelude::*;

    #[test]
    fn golden_cflib_setpoint() {
        // cflib: send_setpoint(1.0, 2.0, 3.0, 40000) → header 0x3C, then <fffH of (1, -2, 3, 40000).
        let m = Commander::from_cflib(1.0, 2.0, 3.0, 40000);
        let bytes = Message::Commander(m).to_bytes().unwrap();
        let mut want = vec![0x3C];
        want.extend_from_slice(&1.0f32.to_le_bytes());
        want.extend_from_slice(&(-2.0f32).to_le_bytes());
        want.extend_from_slice(&3.0f32.to_le_bytes());
        want.extend_from_slice(&40000u16.to_le_bytes());
        assert_eq!(bytes.as_slice(), want.as_slice());
        assert_eq!(
            bytes.as_slice(),
            &[
                0x3C, 0x00, 0x00, 0x80, 0x3F, 0x00, 0x00, 0x00, 0xC0, 0x00, 0x00, 0x40, 0x40, 0x40,
                0x9C
            ]
        );
        assert_eq!(
            Message::decode(Direction::Uplink, &bytes),
            Ok(Message::Commander(m))
        );
    }

    #[test]
    fn errors() {
        let ok = Commander::from_cflib(0.0, 0.0, 0.0, 0)
            .to_raw()
            .unwrap()
            .payload;
        assert!(matches!(
            Commander::decode(Direction::Uplink, Channel::C0, &ok[..13]),
            Err(DecodeError::Truncated { .. })
        ));
        let mut long = ok.to_vec();
        long.push(0);
        assert!(matches!(
            Commander::decode(Direction::Uplink, Channel::C0, &long),
            Err(DecodeError::TooLong { .. })
        ));
        let mut nan = ok.to_vec();
        nan[4..8].copy_from_slice(&f32::NAN.to_le_bytes());
        assert_eq!(
            Commander::decode(Direction::Uplink, Channel::C0, &nan),
            Err(DecodeError::NonFinite { field: "pitch_deg" })
        );
        assert!(matches!(
            Commander::decode(Direction::Uplink, Channel::C1, &ok),
            Err(DecodeError::UnknownChannel {
                port: 3,
                channel: 1
            })
        ));
        assert!(Commander::from_cflib(f32::INFINITY, 0.0, 0.0, 0)
            .to_raw()
            .is_err());
    }

    #[cfg(feature = "serde")]
    #[test]
    fn json() {
        let m = Message::Commander(Commander::from_cflib(1.0, 2.0, 3.0, 4));
        let j = serde_json::to_string(&m).unwrap();
        assert_eq!(
            j,
            r#"{"service":"commander","kind":"rpyt","roll_deg":1.0,"pitch_deg":-2.0,"yawrate_dps":3.0,"thrust":4}"#
        );
        assert_eq!(serde_json::from_str::<Message>(&j).unwrap(), m);
    }

    proptest! {
        #[test]
        fn round_trip(r in -1e6f32..1e6, p in -1e6f32..1e6, y in -1e6f32..1e6, t in any::<u16>()) {
            let m = Commander::Rpyt { roll_deg: r, pitch_deg: p, yawrate_dps: y, thrust: t };
            let raw = m.to_raw().unwrap();
            prop_assert_eq!(Commander::decode(Direction::Uplink, Channel::C0, &raw.payload), Ok(m));
        }

        #[test]
        fn never_panics(ch in 0u8..4, bytes in prop::collection::vec(any::<u8>(), 0..31)) {
            let _ = Commander::decode(Direction::Uplink, Channel::new(ch).unwrap(), &bytes);
        }
    }
}
