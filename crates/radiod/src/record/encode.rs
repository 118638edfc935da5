//! Pure mapping from an [`Event`] to the MCAP messages that record it: topic, schema and
//! protobuf bytes. No IO, so every mapping is unit-tested by decoding it back.
//!
//! # Frames
//! Poses are NED (`x, −y, −z` of the room's z-up frame) under [`WORLD_FRAME`]. [`MAP_FRAME`]
//! is the room's z-up frame, `world`'s parent by [`static_frames`] (a half turn about x), so a
//! 3D view that displays `map` shows the fleet above the floor.

use arrayvec::ArrayVec;
use crtp::thesis::ControllerType;
use prost::Message as _;

use super::event::{Event, LogLevel, WallTime};
use super::schema::{foxglove as fg, v1, SchemaKind};

/// The frame every pose is expressed in, and the parent of every CF's transform.
pub const WORLD_FRAME: &str = "world";
/// The z-up root frame: the room's own axes, parent of [`WORLD_FRAME`].
pub const MAP_FRAME: &str = "map";
/// The transform channel Foxglove's 3D panel reads.
pub const TF_TOPIC: &str = "/tf";
/// The channel of the one fixed transform, `map` → `world` ([`static_frames`]).
pub const TF_STATIC_TOPIC: &str = "/tf_static";
/// The geofence's channel.
pub const GEOFENCE_TOPIC: &str = "/geofence";
/// The computation network's channel.
pub const NETWORK_TOPIC: &str = "/network";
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

/// The one fixed transform, stamped `at`: `map` (z up) → `world` (NED), a half turn about x,
/// so `(x, y, z)` in `world` is `(x, −y, −z)` in `map`. The recorder writes it once per file
/// (before the file's first message), the live view once a second.
pub fn static_frames(at: WallTime) -> Encoded {
    let tf = fg::FrameTransforms {
        transforms: vec![fg::FrameTransform {
            timestamp: timestamp(at),
            parent_frame_id: MAP_FRAME.to_owned(),
            child_frame_id: WORLD_FRAME.to_owned(),
            translation: Some(fg::Vector3 {
                x: 0.0,
                y: 0.0,
                z: 0.0,
            }),
            rotation: Some(fg::Quaternion {
                x: 1.0,
                y: 0.0,
                z: 0.0,
                w: 0.0,
            }),
        }],
    };
    Encoded {
        topic: TF_STATIC_TOPIC.to_owned(),
        schema: SchemaKind::FrameTransforms,
        data: tf.encode_to_vec(),
    }
}

/// A setpoint as a pose: its position, and its yaw as a rotation about the frame's z axis.
fn setpoint_pose(at: WallTime, position_m: [f64; 3], yaw_rad: f64) -> fg::PoseInFrame {
    let [x, y, z] = position_m;
    let half = yaw_rad / 2.0;
    fg::PoseInFrame {
        timestamp: timestamp(at),
        frame_id: WORLD_FRAME.to_owned(),
        pose: Some(fg::Pose {
            position: Some(fg::Vector3 { x, y, z }),
            orientation: Some(fg::Quaternion {
                x: 0.0,
                y: 0.0,
                z: half.sin(),
                w: half.cos(),
            }),
        }),
    }
}

/// A scene as its one message; none if the SDK's encoder failed (it cannot on a `Vec`).
fn scene(topic: &str, update: &foxglove::messages::SceneUpdate) -> EncodedEvent {
    let mut out = EncodedEvent::new();
    if let Some(data) = super::scene::encode_scene(update) {
        out.push(Encoded {
            topic: topic.to_owned(),
            schema: SchemaKind::SceneUpdate,
            data,
        });
    }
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
            let mut out = one(cf_topic(&s.cf, "setpoint"), SchemaKind::Setpoint, &msg);
            // The same setpoint where the 3D panel can draw it, beside the pose.
            let pose = setpoint_pose(at, [s.x_m, s.y_m, s.z_m], s.yaw_rad);
            out.push(Encoded {
                topic: cf_topic(&s.cf, "setpoint_pose"),
                schema: SchemaKind::PoseInFrame,
                data: pose.encode_to_vec(),
            });
            out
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
        Event::Geofence(g) => scene(
            GEOFENCE_TOPIC,
            &super::scene::geofence(at, g.min_m, g.max_m),
        ),
        Event::Network(n) => scene(
            NETWORK_TOPIC,
            &super::scene::network(at, &n.edges, &n.positions),
        ),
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

    #[test]
    fn a_setpoint_is_also_a_pose_turned_by_its_yaw_about_z() {
        let out = encode(
            WallTime::from_unix_ns(1_500_000_000),
            &Event::Setpoint(SetpointSent {
                cf: "cf2".into(),
                x_m: 1.0,
                y_m: 2.0,
                z_m: -0.5,
                yaw_rad: std::f64::consts::PI,
                base_thrust: 0,
                flags: 0,
                controller: ControllerType::Pid,
                raw_packet: Vec::new(),
            }),
        );
        assert_eq!(out.len(), 2);
        assert_eq!(out[0].topic, "/cf/cf2/setpoint");
        assert_eq!(
            (out[1].topic.as_str(), out[1].schema),
            ("/cf/cf2/setpoint_pose", SchemaKind::PoseInFrame)
        );
        let p = fg::PoseInFrame::decode(out[1].data.as_slice()).unwrap();
        assert_eq!(p.frame_id, "world");
        let ts = p.timestamp.unwrap();
        assert_eq!((ts.seconds, ts.nanos), (1, 500_000_000));
        let pose = p.pose.unwrap();
        let pos = pose.position.unwrap();
        assert_eq!((pos.x, pos.y, pos.z), (1.0, 2.0, -0.5));
        let q = pose.orientation.unwrap();
        assert!((q.z - 1.0).abs() < 1e-12 && q.w.abs() < 1e-12);
    }

    /// Rotates `v` by the unit quaternion `q` (x, y, z, w): v + 2w(u × v) + 2u × (u × v).
    fn rotate(q: fg::Quaternion, v: [f64; 3]) -> [f64; 3] {
        let u = [q.x, q.y, q.z];
        let cross = |a: [f64; 3], b: [f64; 3]| {
            [
                a[1] * b[2] - a[2] * b[1],
                a[2] * b[0] - a[0] * b[2],
                a[0] * b[1] - a[1] * b[0],
            ]
        };
        let t = cross(u, v);
        let tt = cross(u, t);
        [0, 1, 2].map(|i| v[i] + 2.0 * q.w * t[i] + 2.0 * tt[i])
    }

    #[test]
    fn the_static_frame_puts_world_ned_under_a_z_up_map() {
        let m = static_frames(AT);
        assert_eq!(
            (m.topic.as_str(), m.schema),
            ("/tf_static", SchemaKind::FrameTransforms)
        );
        let tf = fg::FrameTransforms::decode(m.data.as_slice()).unwrap();
        let [t] = tf.transforms.as_slice() else {
            panic!("one transform: {tf:?}")
        };
        assert_eq!(
            (t.parent_frame_id.as_str(), t.child_frame_id.as_str()),
            ("map", "world")
        );
        let tr = t.translation.unwrap();
        assert_eq!((tr.x, tr.y, tr.z), (0.0, 0.0, 0.0));
        // A vehicle 1.5 m up and 2 m along the room's y is at (1, -2, -1.5) NED in `world`;
        // in `map` it is back at (1, 2, 1.5).
        let q = t.rotation.unwrap();
        assert_eq!(rotate(q, [1.0, -2.0, -1.5]), [1.0, 2.0, 1.5]);
        assert_eq!(t.timestamp.unwrap().seconds, 1_700_000_000);
    }

    #[test]
    fn geofence_and_network_are_the_sdks_scene_updates() {
        use foxglove::messages::SceneUpdate;
        use foxglove::Decode as _;
        let out = encode(
            AT,
            &Event::Geofence(Geofence {
                min_m: [-2.0, -2.0, 0.0],
                max_m: [2.0, 2.0, 2.5],
            }),
        );
        assert_eq!(
            (out[0].topic.as_str(), out[0].schema),
            ("/geofence", SchemaKind::SceneUpdate)
        );
        let fence = SceneUpdate::decode(out[0].data.as_slice()).unwrap();
        let cube = &fence.entities[0].cubes[0];
        assert_eq!(
            cube.pose.as_ref().unwrap().position.as_ref().unwrap().z,
            -1.25
        );

        let out = encode(
            AT,
            &Event::Network(NetworkScene {
                edges: vec![EdgeRate {
                    src: 0,
                    dst: 1,
                    offered: 10,
                    delivered: 5,
                }],
                positions: [(0, [0.0, 0.0, -1.0]), (1, [1.0, 0.0, -1.0])].into(),
            }),
        );
        assert_eq!(out[0].topic, "/network");
        let net = SceneUpdate::decode(out[0].data.as_slice()).unwrap();
        assert_eq!(net.entities.len(), 1);
        assert_eq!(net.entities[0].id, "edge/0-1");
    }
}
