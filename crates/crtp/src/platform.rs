//! Port 13: platform commands, version queries and the app channel. Requests and replies share
//! command bytes, so decoding uses the [`Direction`].
//!
//! | ch | up | down | kinds |
//! |---|---|---|---|
//! | 0 | `[0, enable]` | echoed | `continuous_wave` (USB only: jams the radio) |
//! | 0 | `[1, arm]` | `[1, success, is_armed]` | `arm`, `arm_reply` (deprecated → supervisor) |
//! | 0 | `[2]` | `[2, success, recovered]` | `crash_recovery`, `crash_recovery_reply` (deprecated) |
//! | 0 | `[3, success]` | empty payload | `user_notification`, `user_notification_reply` |
//! | 1 | `[0]` | `[0, version i32]` or `[0, version u8]` | `protocol_version_query`, `protocol_version` |
//! | 1 | `[1]` | `[1, text]` | `firmware_version_query`, `firmware_version` |
//! | 1 | `[2]` | `[2, text]` | `device_type_query`, `device_type` |
//! | 2 | ≤ 30 bytes | ≤ 30 bytes | `app_channel` (free-form, shown as hex) |
//!
//! The protocol version: current firmware sends the 5-byte form (`i32` LE); cflib reads only
//! byte 1, so a 2-byte reply means the same thing. Both decode; `short_form` remembers which
//! one arrived so the bytes round-trip. Current firmware reports 12.
//!
//! Flag bytes decode any non-zero value as `true` and encode `true` as 1.

use crate::error::{DecodeError, EncodeError};
use crate::header::{Channel, Direction, Port, MAX_PAYLOAD};
use crate::localization::rest_bytes;
use crate::message::Service;
use crate::wire::{Reader, Writer};
use arrayvec::ArrayVec;

/// Longest version/device-type text after the command byte.
pub const MAX_TEXT: usize = MAX_PAYLOAD - 1;

/// A port-13 packet.
#[derive(Debug, Clone, PartialEq, Eq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(tag = "kind", rename_all = "snake_case"))]
pub enum Platform {
    /// Ch 0 cmd 0, either direction (the firmware echoes it).
    ContinuousWave { enable: bool },
    /// Ch 0 cmd 1 up.
    Arm { arm: bool },
    /// Ch 0 cmd 1 down.
    ArmReply { success: bool, is_armed: bool },
    /// Ch 0 cmd 2 up.
    CrashRecovery {},
    /// Ch 0 cmd 2 down.
    CrashRecoveryReply { success: bool, recovered: bool },
    /// Ch 0 cmd 3 up: play the success or failure LED sequence.
    UserNotification { success: bool },
    /// Ch 0 down, empty payload: what the firmware sends back for a user notification.
    UserNotificationReply {},
    /// Ch 1 cmd 0 up.
    ProtocolVersionQuery {},
    /// Ch 1 cmd 0 down.
    ProtocolVersion {
        protocol_version: i32,
        /// The 2-byte `[0, version u8]` form rather than the firmware's 5-byte one.
        #[cfg_attr(feature = "serde", serde(default))]
        short_form: bool,
    },
    /// Ch 1 cmd 1 up.
    FirmwareVersionQuery {},
    /// Ch 1 cmd 1 down, e.g. "2022.01 +42". Bytes as sent (possibly not UTF-8).
    FirmwareVersion {
        #[cfg_attr(feature = "serde", serde(with = "crate::serde_util::text_bytes"))]
        text: ArrayVec<u8, MAX_TEXT>,
    },
    /// Ch 1 cmd 2 up.
    DeviceTypeQuery {},
    /// Ch 1 cmd 2 down, e.g. "CF21".
    DeviceType {
        #[cfg_attr(feature = "serde", serde(with = "crate::serde_util::text_bytes"))]
        text: ArrayVec<u8, MAX_TEXT>,
    },
    /// Ch 2, either direction: user data for an on-board app.
    AppChannel {
        #[cfg_attr(feature = "serde", serde(with = "crate::serde_util::hex_bytes"))]
        data: ArrayVec<u8, MAX_PAYLOAD>,
    },
}

impl Platform {
    /// A `firmware_version` or `device_type` text, with trailing NULs removed, if it is UTF-8.
    pub fn text(&self) -> Option<&str> {
        match self {
            Platform::FirmwareVersion { text } | Platform::DeviceType { text } => {
                let end = text.iter().rposition(|&b| b != 0).map_or(0, |i| i + 1);
                std::str::from_utf8(text.get(..end)?).ok()
            }
            _ => None,
        }
    }
}

fn flag(r: &mut Reader, what: &'static str) -> Result<bool, DecodeError> {
    Ok(r.u8(what)? != 0)
}

impl Service for Platform {
    const PORT: Port = Port::PLATFORM;

    fn decode(dir: Direction, channel: Channel, payload: &[u8]) -> Result<Self, DecodeError> {
        use Platform::*;
        let up = dir == Direction::Uplink;
        let mut r = Reader::new(payload);
        let unknown = |what, value| DecodeError::UnknownType {
            port: Self::PORT.get(),
            what,
            value,
        };
        let m = match channel.get() {
            0 if !up && payload.is_empty() => UserNotificationReply {},
            0 => match (r.u8("platform command")?, up) {
                (0, _) => ContinuousWave {
                    enable: flag(&mut r, "enable")?,
                },
                (1, true) => Arm {
                    arm: flag(&mut r, "arm")?,
                },
                (1, false) => ArmReply {
                    success: flag(&mut r, "success")?,
                    is_armed: flag(&mut r, "is_armed")?,
                },
                (2, true) => CrashRecovery {},
                (2, false) => CrashRecoveryReply {
                    success: flag(&mut r, "success")?,
                    recovered: flag(&mut r, "recovered")?,
                },
                (3, true) => UserNotification {
                    success: flag(&mut r, "success")?,
                },
                (v, _) => return Err(unknown("platform command", v)),
            },
            1 => match (r.u8("version command")?, up) {
                (0, true) => ProtocolVersionQuery {},
                (0, false) if r.remaining() == 1 => ProtocolVersion {
                    protocol_version: i32::from(r.u8("protocol_version")?),
                    short_form: true,
                },
                (0, false) => ProtocolVersion {
                    protocol_version: r.i32("protocol_version")?,
                    short_form: false,
                },
                (1, true) => FirmwareVersionQuery {},
                (1, false) => FirmwareVersion {
                    text: rest_bytes(&mut r, "version text")?,
                },
                (2, true) => DeviceTypeQuery {},
                (2, false) => DeviceType {
                    text: rest_bytes(&mut r, "version text")?,
                },
                (v, _) => return Err(unknown("version command", v)),
            },
            2 => AppChannel {
                data: rest_bytes(&mut r, "app channel data")?,
            },
            ch => {
                return Err(DecodeError::UnknownChannel {
                    port: Self::PORT.get(),
                    channel: ch,
                })
            }
        };
        r.finish("platform packet")?;
        Ok(m)
    }

    fn channel(&self) -> Channel {
        use Platform::*;
        match self {
            ContinuousWave { .. }
            | Arm { .. }
            | ArmReply { .. }
            | CrashRecovery {}
            | CrashRecoveryReply { .. }
            | UserNotification { .. }
            | UserNotificationReply {} => Channel::C0,
            ProtocolVersionQuery {}
            | ProtocolVersion { .. }
            | FirmwareVersionQuery {}
            | FirmwareVersion { .. }
            | DeviceTypeQuery {}
            | DeviceType { .. } => Channel::C1,
            AppChannel { .. } => Channel::C2,
        }
    }

    fn encode_payload(&self, w: &mut Writer) -> Result<(), EncodeError> {
        use Platform::*;
        let b = u8::from;
        match self {
            ContinuousWave { enable } => w.bytes(&[0, b(*enable)]),
            Arm { arm } => w.bytes(&[1, b(*arm)]),
            ArmReply { success, is_armed } => w.bytes(&[1, b(*success), b(*is_armed)]),
            CrashRecovery {} => w.u8(2),
            CrashRecoveryReply { success, recovered } => w.bytes(&[2, b(*success), b(*recovered)]),
            UserNotification { success } => w.bytes(&[3, b(*success)]),
            UserNotificationReply {} => Ok(()),
            ProtocolVersionQuery {} => w.u8(0),
            ProtocolVersion {
                protocol_version,
                short_form,
            } => {
                w.u8(0)?;
                if *short_form {
                    let v = u8::try_from(*protocol_version).map_err(|_| EncodeError::Invalid {
                        field: "protocol_version",
                        reason: "the short form carries 0-255",
                    })?;
                    w.u8(v)
                } else {
                    w.i32(*protocol_version)
                }
            }
            FirmwareVersionQuery {} => w.u8(1),
            FirmwareVersion { text } => {
                w.u8(1)?;
                w.bytes(text)
            }
            DeviceTypeQuery {} => w.u8(2),
            DeviceType { text } => {
                w.u8(2)?;
                w.bytes(text)
            }
            AppChannel { data } => w.bytes(data),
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

    fn text(s: &str) -> ArrayVec<u8, MAX_TEXT> {
        s.bytes().collect()
    }

    #[test]
    fn golden() {
        use Platform::*;
        let cases: Vec<(Direction, Platform, Vec<u8>)> = vec![
            (UP, ContinuousWave { enable: true }, vec![0xDC, 0, 1]),
            (DOWN, ContinuousWave { enable: false }, vec![0xDC, 0, 0]),
            (UP, Arm { arm: true }, vec![0xDC, 1, 1]),
            (
                DOWN,
                ArmReply {
                    success: true,
                    is_armed: true,
                },
                vec![0xDC, 1, 1, 1],
            ),
            (UP, CrashRecovery {}, vec![0xDC, 2]),
            (
                DOWN,
                CrashRecoveryReply {
                    success: true,
                    recovered: false,
                },
                vec![0xDC, 2, 1, 0],
            ),
            (UP, UserNotification { success: true }, vec![0xDC, 3, 1]),
            (DOWN, UserNotificationReply {}, vec![0xDC]),
            (UP, ProtocolVersionQuery {}, vec![0xDD, 0]),
            (
                DOWN,
                ProtocolVersion {
                    protocol_version: 12,
                    short_form: false,
                },
                vec![0xDD, 0, 12, 0, 0, 0],
            ),
            (
                DOWN,
                ProtocolVersion {
                    protocol_version: 12,
                    short_form: true,
                },
                vec![0xDD, 0, 12],
            ),
            (UP, FirmwareVersionQuery {}, vec![0xDD, 1]),
            (
                DOWN,
                FirmwareVersion {
                    text: text("2022.01 +42"),
                },
                [&[0xDD, 1][..], b"2022.01 +42"].concat(),
            ),
            (UP, DeviceTypeQuery {}, vec![0xDD, 2]),
            (
                DOWN,
                DeviceType { text: text("CF21") },
                [&[0xDD, 2][..], b"CF21"].concat(),
            ),
            (
                UP,
                AppChannel {
                    data: [1u8, 2, 3].into_iter().collect(),
                },
                vec![0xDE, 1, 2, 3],
            ),
        ];
        for (dir, m, want) in cases {
            assert_eq!(
                Message::Platform(m.clone()).to_bytes().unwrap().as_slice(),
                want
            );
            assert_eq!(Message::decode(dir, &want), Ok(Message::Platform(m)));
        }
        let dt = DeviceType {
            text: [b'C', b'F', b'2', b'1', 0].into_iter().collect(),
        };
        assert_eq!(dt.text(), Some("CF21"));
    }

    #[test]
    fn errors() {
        let d = |dir, b: &[u8]| Message::decode(dir, b);
        assert!(matches!(
            d(UP, &[0xDC, 4]),
            Err(DecodeError::UnknownType {
                port: 13,
                value: 4,
                ..
            })
        ));
        assert!(matches!(
            d(DOWN, &[0xDC, 3, 1]),
            Err(DecodeError::UnknownType { .. })
        ));
        assert!(matches!(d(UP, &[0xDC]), Err(DecodeError::Truncated { .. })));
        assert!(matches!(
            d(UP, &[0xDC, 1]),
            Err(DecodeError::Truncated { .. })
        ));
        assert!(matches!(
            d(UP, &[0xDC, 2, 0]),
            Err(DecodeError::TooLong { .. })
        ));
        assert!(matches!(
            d(DOWN, &[0xDD, 0, 12, 0]),
            Err(DecodeError::Truncated { .. })
        ));
        assert!(matches!(
            d(DOWN, &[0xDD, 0, 12, 0, 0, 0, 0]),
            Err(DecodeError::TooLong { .. })
        ));
        assert!(matches!(
            d(DOWN, &[0xDD, 0]),
            Err(DecodeError::Truncated { .. })
        ));
        assert!(matches!(
            d(UP, &[0xDD, 3]),
            Err(DecodeError::UnknownType { .. })
        ));
        assert!(matches!(d(UP, &[0xDF, 1]), Ok(Message::Raw(_))));
        assert!(Platform::ProtocolVersion {
            protocol_version: 300,
            short_form: true
        }
        .to_raw()
        .is_err());
    }

    #[cfg(feature = "serde")]
    #[test]
    fn json() {
        let m = Message::Platform(Platform::FirmwareVersion {
            text: text("2024.2"),
        });
        let j = serde_json::to_string(&m).unwrap();
        assert_eq!(
            j,
            r#"{"service":"platform","kind":"firmware_version","text":"2024.2"}"#
        );
        assert_eq!(serde_json::from_str::<Message>(&j).unwrap(), m);
        let a: Message =
            serde_json::from_str(r#"{"service":"platform","kind":"app_channel","data":"dead"}"#)
                .unwrap();
        assert_eq!(a.to_bytes().unwrap().as_slice(), &[0xDE, 0xDE, 0xAD]);
        let v: Message = serde_json::from_str(
            r#"{"service":"platform","kind":"protocol_version","protocol_version":12}"#,
        )
        .unwrap();
        assert_eq!(v.to_bytes().unwrap().len(), 6);
    }

    fn arb() -> impl Strategy<Value = (Direction, Platform)> {
        use Platform::*;
        let b = any::<bool>;
        let txt = prop::collection::vec(any::<u8>(), 0..=MAX_TEXT)
            .prop_map(|v| v.into_iter().collect::<ArrayVec<u8, MAX_TEXT>>());
        let dir = prop_oneof![Just(UP), Just(DOWN)];
        prop_oneof![
            (dir.clone(), b()).prop_map(|(d, enable)| (d, ContinuousWave { enable })),
            b().prop_map(|arm| (UP, Arm { arm })),
            (b(), b()).prop_map(|(success, is_armed)| (DOWN, ArmReply { success, is_armed })),
            Just((UP, CrashRecovery {})),
            (b(), b())
                .prop_map(|(success, recovered)| (DOWN, CrashRecoveryReply { success, recovered })),
            b().prop_map(|success| (UP, UserNotification { success })),
            Just((DOWN, UserNotificationReply {})),
            Just((UP, ProtocolVersionQuery {})),
            any::<i32>().prop_map(|protocol_version| (
                DOWN,
                ProtocolVersion {
                    protocol_version,
                    short_form: false
                }
            )),
            any::<u8>().prop_map(|v| (
                DOWN,
                ProtocolVersion {
                    protocol_version: i32::from(v),
                    short_form: true
                }
            )),
            Just((UP, FirmwareVersionQuery {})),
            txt.clone()
                .prop_map(|text| (DOWN, FirmwareVersion { text })),
            Just((UP, DeviceTypeQuery {})),
            txt.prop_map(|text| (DOWN, DeviceType { text })),
            (dir, prop::collection::vec(any::<u8>(), 0..=30)).prop_map(|(d, v)| (
                d,
                AppChannel {
                    data: v.into_iter().collect()
                }
            )),
        ]
    }

    proptest! {
        #[test]
        fn round_trip((dir, m) in arb()) {
            let raw = m.to_raw().unwrap();
            prop_assert_eq!(Platform::decode(dir, raw.header.channel, &raw.payload), Ok(m.clone()));
        }

        #[test]
        fn never_panics(up in any::<bool>(), ch in 0u8..4, bytes in prop::collection::vec(any::<u8>(), 0..40)) {
            let dir = if up { UP } else { DOWN };
            let _ = Platform::decode(dir, Channel::new(ch).unwrap(), &bytes);
        }
    }
}
