//! Port 9: the supervisor (protocol ≥ 12). Requests and replies share channels but not command
//! bytes (a reply sets bit 7), so decoding does not need the direction.
//!
//! | ch | dir | payload | kind |
//! |---|---|---|---|
//! | 0 | up | `[info]`, info 0x01–0x0C | `info_query` |
//! | 0 | down | `[info \| 0x80, value u8]`, info 0x01–0x0B | `info_reply` |
//! | 0 | down | `[0x8C, bitfield u16]` (bit n−1 = info n) | `state_bitfield` |
//! | 1 | up | `[0x01, arm u8]` | `arm` |
//! | 1 | down | `[0x81, success u8, is_armed u8]` | `arm_reply` |
//! | 1 | up | `[0x02]` | `recover` |
//! | 1 | down | `[0x82, success u8, recovered u8]` | `recover_reply` |
//! | 1 | up | `[0x03]`: latches until reboot, no reply | `emergency_stop` |
//! | 1 | up | `[0x04]`: watchdog keep-alive (armed by the first one; 1000 ms), no reply | `emergency_stop_watchdog` |
//!
//! Flag bytes decode any non-zero value as `true` and encode `true` as 1.
//! For protocol < 12 use the localization generic types 3/4 for emergency stop instead.

use crate::error::{DecodeError, EncodeError};
use crate::header::{Channel, Direction, Port};
use crate::message::Service;
use crate::wire::{Reader, Writer};

/// What a channel-0 query asks about.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(rename_all = "snake_case"))]
pub enum SupervisorInfo {
    CanBeArmed,
    IsArmed,
    IsAutoArmed,
    CanFly,
    IsFlying,
    IsTumbled,
    IsLocked,
    IsCrashed,
    HlControlActive,
    HlTrajFinished,
    HlControlDisabled,
    /// 0x0C: all of the above at once, answered by [`Supervisor::StateBitfield`].
    StateBitfield,
}

impl SupervisorInfo {
    pub const ALL: [SupervisorInfo; 12] = [
        SupervisorInfo::CanBeArmed,
        SupervisorInfo::IsArmed,
        SupervisorInfo::IsAutoArmed,
        SupervisorInfo::CanFly,
        SupervisorInfo::IsFlying,
        SupervisorInfo::IsTumbled,
        SupervisorInfo::IsLocked,
        SupervisorInfo::IsCrashed,
        SupervisorInfo::HlControlActive,
        SupervisorInfo::HlTrajFinished,
        SupervisorInfo::HlControlDisabled,
        SupervisorInfo::StateBitfield,
    ];

    /// The command byte, 0x01–0x0C.
    pub const fn get(self) -> u8 {
        self as u8 + 1
    }

    pub fn new(b: u8) -> Option<SupervisorInfo> {
        SupervisorInfo::ALL
            .get(usize::from(b.checked_sub(1)?))
            .copied()
    }
}

/// A port-9 packet.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(tag = "kind", rename_all = "snake_case"))]
pub enum Supervisor {
    InfoQuery {
        info: SupervisorInfo,
    },
    /// The answer to any query but `state_bitfield`.
    InfoReply {
        info: SupervisorInfo,
        value: bool,
    },
    /// The answer to the `state_bitfield` query: bit n−1 is info n.
    StateBitfield {
        bitfield: u16,
    },
    Arm {
        arm: bool,
    },
    ArmReply {
        success: bool,
        is_armed: bool,
    },
    Recover {},
    RecoverReply {
        success: bool,
        recovered: bool,
    },
    EmergencyStop {},
    EmergencyStopWatchdog {},
}

impl Supervisor {
    /// For a `state_bitfield` reply: the bit for `info`.
    pub fn bit(&self, info: SupervisorInfo) -> Option<bool> {
        match (self, info) {
            (_, SupervisorInfo::StateBitfield) => None,
            (Supervisor::StateBitfield { bitfield }, i) => {
                Some(bitfield & (1 << (i.get() - 1)) != 0)
            }
            _ => None,
        }
    }
}

const REPLY: u8 = 0x80;

impl Service for Supervisor {
    const PORT: Port = Port::SUPERVISOR;

    fn decode(_dir: Direction, channel: Channel, payload: &[u8]) -> Result<Self, DecodeError> {
        let mut r = Reader::new(payload);
        let unknown = |what, value| DecodeError::UnknownType {
            port: Self::PORT.get(),
            what,
            value,
        };
        let m = match channel.get() {
            0 => {
                let cmd = r.u8("info command")?;
                let info = SupervisorInfo::new(cmd & !REPLY).ok_or(unknown("info command", cmd))?;
                match (cmd & REPLY != 0, info) {
                    (false, info) => Supervisor::InfoQuery { info },
                    (true, SupervisorInfo::StateBitfield) => Supervisor::StateBitfield {
                        bitfield: r.u16("bitfield")?,
                    },
                    (true, info) => Supervisor::InfoReply {
                        info,
                        value: r.u8("value")? != 0,
                    },
                }
            }
            1 => match r.u8("supervisor command")? {
                0x01 => Supervisor::Arm {
                    arm: r.u8("arm")? != 0,
                },
                0x81 => Supervisor::ArmReply {
                    success: r.u8("success")? != 0,
                    is_armed: r.u8("is_armed")? != 0,
                },
                0x02 => Supervisor::Recover {},
                0x82 => Supervisor::RecoverReply {
                    success: r.u8("success")? != 0,
                    recovered: r.u8("recovered")? != 0,
                },
                0x03 => Supervisor::EmergencyStop {},
                0x04 => Supervisor::EmergencyStopWatchdog {},
                v => return Err(unknown("supervisor command", v)),
            },
            ch => {
                return Err(DecodeError::UnknownChannel {
                    port: Self::PORT.get(),
                    channel: ch,
                })
            }
        };
        r.finish("supervisor packet")?;
        Ok(m)
    }

    fn channel(&self) -> Channel {
        match self {
            Supervisor::InfoQuery { .. }
            | Supervisor::InfoReply { .. }
            | Supervisor::StateBitfield { .. } => Channel::C0,
            _ => Channel::C1,
        }
    }

    fn encode_payload(&self, w: &mut Writer) -> Result<(), EncodeError> {
        let b = u8::from;
        match *self {
            Supervisor::InfoQuery { info } => w.u8(info.get()),
            Supervisor::InfoReply { info, value } => {
                if info == SupervisorInfo::StateBitfield {
                    return Err(EncodeError::Invalid {
                        field: "info",
                        reason: "the state_bitfield query is answered by a state_bitfield reply",
                    });
                }
                w.u8(info.get() | REPLY)?;
                w.u8(b(value))
            }
            Supervisor::StateBitfield { bitfield } => {
                w.u8(SupervisorInfo::StateBitfield.get() | REPLY)?;
                w.u16(bitfield)
            }
            Supervisor::Arm { arm } => w.bytes(&[0x01, b(arm)]),
            Supervisor::ArmReply { success, is_armed } => w.bytes(&[0x81, b(success), b(is_armed)]),
            Supervisor::Recover {} => w.u8(0x02),
            Supervisor::RecoverReply { success, recovered } => {
                w.bytes(&[0x82, b(success), b(recovered)])
            }
            Supervisor::EmergencyStop {} => w.u8(0x03),
            Supervisor::EmergencyStopWatchdog {} => w.u8(0x04),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::message::Message;
    use proptest::prelude::*;

    fn dec(dir: Direction, b: &[u8]) -> Result<Message, DecodeError> {
        Message::decode(dir, b)
    }

    #[test]
    fn golden() {
        use Supervisor::*;
        let cases: Vec<(Direction, Supervisor, Vec<u8>)> = vec![
            (
                Direction::Uplink,
                InfoQuery {
                    info: SupervisorInfo::IsArmed,
                },
                vec![0x9C, 0x02],
            ),
            (
                Direction::Downlink,
                InfoReply {
                    info: SupervisorInfo::IsArmed,
                    value: true,
                },
                vec![0x9C, 0x82, 1],
            ),
            (
                Direction::Uplink,
                InfoQuery {
                    info: SupervisorInfo::StateBitfield,
                },
                vec![0x9C, 0x0C],
            ),
            (
                Direction::Downlink,
                StateBitfield { bitfield: 0x0413 },
                vec![0x9C, 0x8C, 0x13, 0x04],
            ),
            (Direction::Uplink, Arm { arm: true }, vec![0x9D, 0x01, 1]),
            (
                Direction::Downlink,
                ArmReply {
                    success: true,
                    is_armed: false,
                },
                vec![0x9D, 0x81, 1, 0],
            ),
            (Direction::Uplink, Recover {}, vec![0x9D, 0x02]),
            (
                Direction::Downlink,
                RecoverReply {
                    success: false,
                    recovered: false,
                },
                vec![0x9D, 0x82, 0, 0],
            ),
            (Direction::Uplink, EmergencyStop {}, vec![0x9D, 0x03]),
            (
                Direction::Uplink,
                EmergencyStopWatchdog {},
                vec![0x9D, 0x04],
            ),
        ];
        for (dir, m, want) in cases {
            assert_eq!(Message::Supervisor(m).to_bytes().unwrap().as_slice(), want);
            assert_eq!(dec(dir, &want), Ok(Message::Supervisor(m)));
        }
        let bf = StateBitfield { bitfield: 0x0413 };
        assert_eq!(bf.bit(SupervisorInfo::CanBeArmed), Some(true));
        assert_eq!(bf.bit(SupervisorInfo::IsAutoArmed), Some(false));
        assert_eq!(bf.bit(SupervisorInfo::IsFlying), Some(true));
        assert_eq!(bf.bit(SupervisorInfo::HlControlDisabled), Some(true));
    }

    #[test]
    fn errors() {
        let up = Direction::Uplink;
        assert!(matches!(
            dec(up, &[0x9C, 0x00]),
            Err(DecodeError::UnknownType { value: 0, .. })
        ));
        assert!(matches!(
            dec(up, &[0x9C, 0x0D]),
            Err(DecodeError::UnknownType { .. })
        ));
        assert!(matches!(
            dec(up, &[0x9C, 0x8D, 0]),
            Err(DecodeError::UnknownType { value: 0x8D, .. })
        ));
        assert!(matches!(
            dec(up, &[0x9D, 0x05]),
            Err(DecodeError::UnknownType { .. })
        ));
        assert!(matches!(
            dec(up, &[0x9C, 0x8C, 1]),
            Err(DecodeError::Truncated { .. })
        ));
        assert!(matches!(
            dec(up, &[0x9D, 0x03, 0]),
            Err(DecodeError::TooLong { .. })
        ));
        assert!(matches!(
            dec(up, &[0x9D]),
            Err(DecodeError::Truncated { .. })
        ));
        assert!(matches!(dec(up, &[0x9E, 0x00]), Ok(Message::Raw(_))));
        assert!(Supervisor::InfoReply {
            info: SupervisorInfo::StateBitfield,
            value: true
        }
        .to_raw()
        .is_err());
    }

    #[cfg(feature = "serde")]
    #[test]
    fn json() {
        let m = Message::Supervisor(Supervisor::InfoQuery {
            info: SupervisorInfo::HlTrajFinished,
        });
        let j = serde_json::to_string(&m).unwrap();
        assert_eq!(
            j,
            r#"{"service":"supervisor","kind":"info_query","info":"hl_traj_finished"}"#
        );
        assert_eq!(serde_json::from_str::<Message>(&j).unwrap(), m);
        let e: Message =
            serde_json::from_str(r#"{"service":"supervisor","kind":"emergency_stop"}"#).unwrap();
        assert_eq!(e.to_bytes().unwrap().as_slice(), &[0x9D, 0x03]);
    }

    fn arb() -> impl Strategy<Value = Supervisor> {
        use Supervisor::*;
        let info = prop::sample::select(SupervisorInfo::ALL.to_vec());
        let b = any::<bool>;
        prop_oneof![
            info.clone().prop_map(|info| InfoQuery { info }),
            (
                info.prop_filter("not bitfield", |i| *i != SupervisorInfo::StateBitfield),
                b()
            )
                .prop_map(|(info, value)| InfoReply { info, value }),
            any::<u16>().prop_map(|bitfield| StateBitfield { bitfield }),
            b().prop_map(|arm| Arm { arm }),
            (b(), b()).prop_map(|(success, is_armed)| ArmReply { success, is_armed }),
            Just(Recover {}),
            (b(), b()).prop_map(|(success, recovered)| RecoverReply { success, recovered }),
            Just(EmergencyStop {}),
            Just(EmergencyStopWatchdog {}),
        ]
    }

    proptest! {
        #[test]
        fn round_trip(m in arb()) {
            let raw = m.to_raw().unwrap();
            prop_assert_eq!(Supervisor::decode(Direction::Downlink, raw.header.channel, &raw.payload), Ok(m));
            #[cfg(feature = "serde")]
            prop_assert_eq!(serde_json::from_str::<Supervisor>(&serde_json::to_string(&m).unwrap()).unwrap(), m);
        }

        #[test]
        fn never_panics(ch in 0u8..4, bytes in prop::collection::vec(any::<u8>(), 0..31)) {
            let _ = Supervisor::decode(Direction::Uplink, Channel::new(ch).unwrap(), &bytes);
        }
    }
}
