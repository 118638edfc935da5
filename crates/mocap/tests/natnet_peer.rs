//! The `natnet` crate (an independent NatNet implementation) as a second peer: its synthetic
//! server's datagrams decode here, and this crate's encodings decode there, per version.

use mocap::natnet::{
    decode, encode, ConnectionInfo, DataDescription, Frame, LabeledMarker, Limits, MarkerSetData,
    Message, ModelDef, RigidBodyData, RigidBodyDescription, RigidBodyMarker, ServerInfo, Version,
};

const VERSIONS: [(u8, u8); 4] = [(3, 0), (3, 1), (4, 0), (4, 1)];

fn peer_version((major, minor): (u8, u8)) -> natnet::Version {
    natnet::Version::new(major, minor, 0, 0)
}

#[test]
fn peer_frames_decode_here() {
    for v in VERSIONS {
        let server = natnet::SyntheticServer::new(peer_version(v), 1_000_000);
        let bodies = [
            natnet::PlannedBody::tracked(7, [1.0, 2.0, 3.0], [0.0, 0.0, 0.0, 1.0]),
            natnet::PlannedBody {
                tracking_valid: false,
                ..natnet::PlannedBody::tracked(8, [4.0, 5.0, 6.0], [0.5, 0.5, 0.5, 0.5])
            },
        ];
        let wire = server.datagram(42, 0.5, &bodies).unwrap();
        let msg = decode(&wire, Version::new(v.0, v.1), &Limits::default())
            .unwrap_or_else(|e| panic!("{v:?}: {e}"));
        let Message::FrameOfData(f) = msg else {
            panic!("{v:?}: not a frame")
        };
        assert_eq!(f.frame_number, 42, "{v:?}");
        assert_eq!(f.rigid_bodies.len(), 2, "{v:?}");
        let (a, b) = (f.rigid_bodies[0], f.rigid_bodies[1]);
        assert_eq!(
            (a.id, a.position, a.orientation),
            (7, [1.0, 2.0, 3.0], [0.0, 0.0, 0.0, 1.0])
        );
        assert!(a.tracking_valid() && !b.tracking_valid(), "{v:?}");
        assert_eq!(b.position, [4.0, 5.0, 6.0]);
        assert_eq!(f.camera_mid_exposure, 500_000, "{v:?}: 0.5 s at 1 MHz");
    }
}

fn our_frame() -> Frame {
    Frame {
        frame_number: 1234,
        marker_sets: vec![MarkerSetData {
            name: "cf1".into(),
            markers: vec![[0.1, 0.2, 0.3], [0.4, 0.5, 0.6]],
        }],
        unlabeled_markers: vec![[9.0, 9.0, 9.0]],
        rigid_bodies: vec![
            RigidBodyData {
                id: 1,
                position: [1.0, 2.0, 0.5],
                orientation: [0.0, 0.0, 0.0, 1.0],
                mean_error: 0.001,
                params: 1,
            },
            RigidBodyData {
                id: 2,
                position: [-0.5, 0.25, 1.5],
                orientation: [0.0, 0.0, 0.707_106_77, 0.707_106_77],
                mean_error: 0.002,
                params: 1,
            },
        ],
        labeled_markers: vec![LabeledMarker {
            id: 3,
            position: [1.0, 1.0, 1.0],
            size: 0.01,
            params: 2,
            residual: 0.0001,
        }],
        timestamp: 3.25,
        camera_mid_exposure: 10,
        camera_data_received: 20,
        transmit: 30,
        params: 0,
        ..Frame::default()
    }
}

#[test]
fn our_frames_decode_there() {
    for v in VERSIONS {
        let ours = our_frame();
        let bytes = encode(&Message::FrameOfData(ours.clone()), Version::new(v.0, v.1)).unwrap();
        let decoded = natnet::Decoder::new(peer_version(v))
            .unwrap()
            .parse(&bytes)
            .unwrap_or_else(|e| panic!("{v:?}: {e}"));
        let natnet::Message::FrameOfData(f) = decoded.into_message() else {
            panic!("{v:?}: not a frame")
        };
        assert_eq!(f.frame_number, 1234);
        assert_eq!(f.marker_sets.len(), 1);
        assert_eq!(f.other_markers, vec![[9.0, 9.0, 9.0]]);
        assert_eq!(f.rigid_bodies.len(), 2);
        for (theirs, mine) in f.rigid_bodies.iter().zip(&ours.rigid_bodies) {
            assert_eq!(theirs.id, mine.id);
            assert_eq!(theirs.position, mine.position);
            assert_eq!(theirs.orientation, mine.orientation);
            assert_eq!(theirs.params & 1, 1);
        }
        assert_eq!(f.labeled_markers.len(), 1);
        assert_eq!(f.labeled_markers[0].residual, 0.0001);
        assert_eq!(f.timing.timestamp, 3.25);
        assert_eq!(
            (
                f.timing.camera_mid_exposure,
                f.timing.camera_data_received,
                f.timing.transmit
            ),
            (10, 20, 30)
        );
    }
}

#[test]
fn our_server_info_and_modeldef_decode_there() {
    let info = ServerInfo {
        app_name: "mocap emit".into(),
        app_version: [3, 1, 0, 0],
        natnet_version: Version::V4_1,
        connection: Some(ConnectionInfo {
            clock_frequency: 10_000_000,
            data_port: 1511,
            multicast: false,
            multicast_group: mocap::natnet::DEFAULT_MULTICAST_GROUP,
        }),
    };
    let bytes = encode(&Message::ServerInfo(info), Version::V4_1).unwrap();
    let theirs = natnet::ServerInfo::parse(&bytes).unwrap();
    assert_eq!(theirs.application_name, "mocap emit");
    assert_eq!(theirs.protocol_version, natnet::Version::V4_1);
    assert_eq!(theirs.high_res_clock_frequency, 10_000_000);
    assert_eq!(theirs.connection.data_port, 1511);
    assert!(!theirs.connection.multicast);
    assert_eq!(theirs.connection.multicast_group, [239, 255, 42, 99]);

    for v in VERSIONS {
        let names = v.0 >= 4;
        let models = ModelDef {
            datasets: vec![
                DataDescription::MarkerSet {
                    name: "cf1".into(),
                    markers: vec!["a".into(), "b".into()],
                },
                DataDescription::RigidBody(RigidBodyDescription {
                    name: "cf1".into(),
                    id: 1,
                    parent_id: -1,
                    offset: [0.0, 0.0, 0.0],
                    markers: vec![RigidBodyMarker {
                        offset: [0.01, 0.0, 0.0],
                        active_label: 0,
                        name: if names { "m0".into() } else { String::new() },
                    }],
                }),
            ],
        };
        let bytes = encode(&Message::ModelDef(models), Version::new(v.0, v.1)).unwrap();
        let theirs = natnet::ModelDef::parse(&bytes, peer_version(v))
            .unwrap_or_else(|e| panic!("{v:?}: {e}"));
        assert_eq!(theirs.datasets.len(), 2, "{v:?}");
        let natnet::DataSet::RigidBody(rb) = &theirs.datasets[1] else {
            panic!("{v:?}: not a rigid body")
        };
        assert_eq!((rb.name.as_str(), rb.id, rb.parent_id), ("cf1", 1, -1));
    }
}
