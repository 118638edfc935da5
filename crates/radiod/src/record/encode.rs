//! Pure mapping from an [`Event`] to the MCAP messages that record it: topic, schema and
//! protobuf bytes. No IO, so every mapping is unit-tested by decoding it back.

use arrayvec::ArrayVec;
use crtp::thesis::ControllerType;
use prost::Message as _;

use super::event::{Event, LogLevel, WallTime};
use super::schema::{foxglove as fg, v1, SchemaKind};

/// The frame every pose is expressed in, and the parent of every CF's transform.
pub const WORLD_FRAME: &str = "world";
/// The transform channel Foxglove's 3D panel reads.
pub const TF_TOPIC: &str = "/tf";
/// The computation log channel.
pub const COMPUTATION_TOPIC: &str = "/computation";
/// The marker channel.
pub const MARKS_TOPIC: &str = "/marks";

/// One MCAP message ready to write.
#[derive(Debug, Clone, PartialEq)]
pub struct Encoded {
    /// The channel's topic.
    pub topic: String,
    /// The message type on that channel.
    pub schema: SchemaKind,
    /// The protobuf encoding.
    pub data: Vec<u8>,
}

/// Most events become one message; a pose becomes two (its pose and its `/tf` transform).
pub type EncodedEvent = ArrayVec<Encoded, 2>;

fn cf_topic(cf: &str, leaf: &str) -> String {
    format!("/cf/{cf}/{leaf}")
}

pub(crate) fn timestamp(at: WallTime) -> Option<prost_types::Timestamp> {
    Some(prost_types::Timestamp {
        // Seconds since 1970 fit an i64 for any u64 nanosecond count.
        seconds: i64::try_from(at.unix_secs()).unwrap_or(i64::MAX),
        nanos: i32::try_from(at.subsec_ns()).unwrap_or(0),
    })
}

fn controller_kind(c: ControllerType) -> (v1::ControllerKind, u32) {
    match c {
        ControllerType::Bypass => (v1::ControllerKind::Bypass, 0),
        ControllerType::Pid => (v1::ControllerKind::Pid, 0),
        ControllerType::Sgsf => (v1::ControllerKind::Sgsf, 0),
        ControllerType::Other(b) => (v1::ControllerKind::Other, u32::from(b)),
    }
}

fn log_level(l: LogLevel) -> fg::log::Level {
    match l {
        LogLevel::Unknown => fg::log::Level::Unknown,
        LogLevel::Debug => fg::log::Level::Debug,
        LogLevel::Info => fg::log::Level::Info,
        LogLevel::Warning => fg::log::Level::Warning,
        LogLevel::Error => fg::log::Level::Error,
        LogLevel::Fatal => fg::log::Level::Fatal,
    }
}

fn one(topic: String, schema: SchemaKind, msg: &impl prost::Message) -> EncodedEvent {
    let mut out = EncodedEvent::new();
    out.push(Encoded {
        topic,
        schema,
        data: msg.encode_to_vec(),
    });
    out
}

/// The messages that record `event`, stamped `at`.
pub fn encode(at: WallTime, event: &Event) -> EncodedEvent {
    let ts = timestamp(at);
    match event {
        Event::Pose(p) => {
            let [x, y, z] = p.position_m;
            let [qx, qy, qz, qw] = p.orientation;
            let position = Some(fg::Vector3 { x, y, z });
            let orientation = Some(fg::Quaternion {
                x: qx,
                y: qy,
                z: qz,
                w: qw,
            });
            let pose = fg::PoseInFrame {
                timestamp: ts,
                frame_id: WORLD_FRAME.to_owned(),
                pose: Some(fg::Pose {
                    position,
                    orientation,
                }),
            };
            // One transform per message keeps `/tf` in step with the poses; Foxglove keeps
            // the latest transform per child frame, so the 3D panel shows every CF.
            let tf = fg::FrameTransforms {
                transforms: vec![fg::FrameTransform {
                    timestamp: ts,
                    parent_frame_id: WORLD_FRAME.to_owned(),
                    child_frame_id: p.cf.clone(),
                    translation: position,
                    rotation: orientation,
                }],
            };
            let mut out = one(cf_topic(&p.cf, "pose"), SchemaKind::PoseInFrame, &pose);
            out.push(Encoded {
                topic: TF_TOPIC.to_owned(),
                schema: SchemaKind::FrameTransforms,
                data: tf.encode_to_vec(),
            });
            out
        }
        Event::Setpoint(s) => {
            let (kind, other) = controller_kind(s.controller);
            let msg = v1::Setpoint {
                timestamp: ts,
                x_m: s.x_m,
                y_m: s.y_m,
                z_m: s.z_m,
                yaw_rad: s.yaw_rad,
                base_thrust: u32::from(s.base_thrust),
                flags: u32::from(s.flags),
                controller: kind.into(),
                other_controller: other,
                raw_packet: s.raw_packet.clone(),
            };
            one(cf_topic(&s.cf, "setpoint"), SchemaKind::Setpoint, &msg)
        }
        Event::Log(l) => {
            let msg = v1::LogSample {
                timestamp: ts,
                block: l.block.clone(),
                firmware_timestamp_ms: l.firmware_timestamp_ms,
                names: l.variables.iter().map(|(n, _)| n.clone()).collect(),
                values: l.variables.iter().map(|(_, v)| *v).collect(),
            };
            one(cf_topic(&l.cf, "log"), SchemaKind::LogSample, &msg)
        }
        Event::Console(c) => {
            let msg = fg::Log {
                timestamp: ts,
                level: log_level(c.level).into(),
                message: c.text.clone(),
                name: c.cf.clone(),
                file: String::new(),
                line: 0,
            };
            one(cf_topic(&c.cf, "console"), SchemaKind::Log, &msg)
        }
        Event::Controller(c) => {
            let (kind, other) = controller_kind(c.controller);
            let msg = v1::ControllerChange {
                timestamp: ts,
                controller: kind.into(),
                other_controller: other,
                pid_gains: c
                    .pid_gains
                    .iter()
                    .map(|g| v1::PidGain {
                        index: u32::from(g.index),
                        kp: g.kp,
                        ki: g.ki,
                        kd: g.kd,
                        i_limit: g.i_limit,
                    })
                    .collect(),
                sgsf_rows: c
                    .sgsf_rows
                    .iter()
                    .map(|r| v1::SgsfRow {
                        row: u32::from(r.row),
                        col: u32::from(r.col),
                        values: r.values.clone(),
                    })
                    .collect(),
                thrust_controller_enabled: c.thrust_controller_enabled,
            };
            one(
                cf_topic(&c.cf, "controller"),
                SchemaKind::ControllerChange,
                &msg,
            )
        }
        Event::State(s) => {
            let msg = v1::StateTransition {
                timestamp: ts,
                from: s.from.clone(),
                to: s.to.clone(),
                reason: s.reason.clone(),
            };
            one(cf_topic(&s.cf, "state"), SchemaKind::StateTransition, &msg)
        }
        Event::Radio(r) => {
            let msg = v1::RadioHealth {
                timestamp: ts,
                ack_rate: r.ack_rate,
                retries: r.retries,
                rssi_dbm: r.rssi_dbm,
                downlink_rate_hz: r.downlink_rate_hz,
                latency_ms: r.latency_ms,
                mocap_age_ms: r.mocap_age_ms,
            };
            one(cf_topic(&r.cf, "radio"), SchemaKind::RadioHealth, &msg)
        }
        Event::Battery(b) => {
            let msg = v1::Battery {
                timestamp: ts,
                voltage_v: b.voltage_v,
                pm_state: b.pm_state.map(i32::from),
            };
            one(cf_topic(&b.cf, "battery"), SchemaKind::Battery, &msg)
        }
        Event::Computation(c) => {
            let msg = v1::ComputationPacket {
                timestamp: ts,
                source_agent: u32::from(c.source_agent),
                destination_agents: c.destination_agents.iter().map(|&a| a.into()).collect(),
                payload: c.payload.clone(),
                localization: c.localization.map(|l| v1::Localization {
                    src_agent: u32::from(l.src_agent),
                    x_hat_m: l.x_hat_m,
                    y_hat_m: l.y_hat_m,
                    z_hat_m: l.z_hat_m,
                    alpha: l.alpha,
                    beta: l.beta,
                    gamma: l.gamma,
                    range_m: l.range_m,
                }),
            };
            one(
                COMPUTATION_TOPIC.to_owned(),
                SchemaKind::ComputationPacket,
                &msg,
            )
        }
        Event::Mark(label) => {
            let msg = v1::Mark {
                timestamp: ts,
                label: label.clone(),
            };
            one(MARKS_TOPIC.to_owned(), SchemaKind::Mark, &msg)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::event::*;
    use super::*;

    const AT: WallTime = WallTime::from_unix_ns(1_700_000_000_123_456_789);

    #[test]
    fn pose_becomes_pose_and_transform() {
        let out = encode(
            AT,
            &Event::Pose(Pose {
                cf: "cf3".into(),
                position_m: [1.0, -2.0, 0.5],
                orientation: [0.0, 0.0, 0.0, 1.0],
            }),
        );
        assert_eq!(out.len(), 2);
        assert_eq!(out[0].topic, "/cf/cf3/pose");
        let pose = fg::PoseInFrame::decode(out[0].data.as_slice()).unwrap();
        assert_eq!(pose.frame_id, "world");
        let ts = pose.timestamp.unwrap();
        assert_eq!((ts.seconds, ts.nanos), (1_700_000_000, 123_456_789));
        let p = pose.pose.unwrap();
        assert_eq!(p.position.unwrap().y, -2.0);
        assert_eq!(p.orientation.unwrap().w, 1.0);

        assert_eq!(out[1].topic, TF_TOPIC);
        let tf = fg::FrameTransforms::decode(out[1].data.as_slice()).unwrap();
        assert_eq!(tf.transforms.len(), 1);
        assert_eq!(tf.transforms[0].parent_frame_id, "world");
        assert_eq!(tf.transforms[0].child_frame_id, "cf3");
        assert_eq!(tf.transforms[0].translation.unwrap().z, 0.5);
    }

    #[test]
    fn nan_is_recorded_as_is() {
        let out = encode(
            AT,
            &Event::Setpoint(SetpointSent {
                cf: "a".into(),
                x_m: f64::NAN,
                y_m: 0.0,
                z_m: f64::INFINITY,
                yaw_rad: 0.0,
                base_thrust: 40_000,
                flags: 1,
                controller: ControllerType::Other(9),
                raw_packet: vec![0xc4, 1, 2],
            }),
        );
        let sp = v1::Setpoint::decode(out[0].data.as_slice()).unwrap();
        assert!(sp.x_m.is_nan());
        assert_eq!(sp.z_m, f64::INFINITY);
        assert_eq!(sp.controller(), v1::ControllerKind::Other);
        assert_eq!(sp.other_controller, 9);
        assert_eq!(sp.raw_packet, [0xc4, 1, 2]);
    }

    #[test]
    fn console_is_a_foxglove_log_named_after_the_cf() {
        let out = encode(
            AT,
            &Event::Console(ConsoleLine {
                cf: "cf1".into(),
                level: LogLevel::Warning,
                text: "battery low".into(),
            }),
        );
        let log = fg::Log::decode(out[0].data.as_slice()).unwrap();
        assert_eq!(log.level(), fg::log::Level::Warning);
        assert_eq!(
            (log.name.as_str(), log.message.as_str()),
            ("cf1", "battery low")
        );
    }

    #[test]
    fn battery_is_volts_and_the_power_state_when_known() {
        let out = encode(
            AT,
            &Event::Battery(Battery {
                cf: "cf2".into(),
                voltage_v: 3.71,
                pm_state: None,
            }),
        );
        assert_eq!(out.len(), 1);
        assert_eq!(out[0].topic, "/cf/cf2/battery");
        assert_eq!(out[0].schema, SchemaKind::Battery);
        let b = v1::Battery::decode(out[0].data.as_slice()).unwrap();
        assert_eq!((b.voltage_v, b.pm_state), (3.71, None));
        let out = encode(
            AT,
            &Event::Battery(Battery {
                cf: "cf2".into(),
                voltage_v: 3.0,
                pm_state: Some(3),
            }),
        );
        let b = v1::Battery::decode(out[0].data.as_slice()).unwrap();
        assert_eq!(b.pm_state, Some(3));
    }

    #[test]
    fn computation_keeps_routing_and_decoded_fields() {
        let out = encode(
            AT,
            &Event::Computation(ComputationPacket {
                source_agent: 2,
                destination_agents: vec![1, 3],
                payload: vec![9, 8, 7],
                localization: Some(Localization {
                    src_agent: 2,
                    x_hat_m: 1.5,
                    y_hat_m: 0.0,
                    z_hat_m: -1.0,
                    alpha: 0.1,
                    beta: 0.2,
                    gamma: 0.3,
                    range_m: 2.5,
                }),
            }),
        );
        assert_eq!(out[0].topic, COMPUTATION_TOPIC);
        let c = v1::ComputationPacket::decode(out[0].data.as_slice()).unwrap();
        assert_eq!(c.destination_agents, [1, 3]);
        assert_eq!(c.localization.unwrap().range_m, 2.5);
    }
}
