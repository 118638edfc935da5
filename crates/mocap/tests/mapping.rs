//! Mapping: NatNet and VRPN bodies to vehicles, through a frame transform.

use std::time::Duration;

use mocap::mapping::{natnet_poses, vrpn_pose, FrameTransform, RateMonitor, VehicleMap};
use mocap::natnet::{DataDescription, Frame, ModelDef, RigidBodyData, RigidBodyDescription};
use mocap::vrpn::{TrackerUpdate, VrpnTime};

fn rb(id: i32, pos: [f32; 3], quat: [f32; 4], tracked: bool) -> RigidBodyData {
    RigidBodyData {
        id,
        position: pos,
        orientation: quat,
        mean_error: 0.0,
        params: i16::from(tracked),
    }
}

fn desc(name: &str, id: i32) -> DataDescription {
    DataDescription::RigidBody(RigidBodyDescription {
        name: name.into(),
        id,
        parent_id: -1,
        offset: [0.0; 3],
        markers: vec![],
    })
}

#[test]
fn natnet_bodies_to_vehicles_in_ned() {
    let models = ModelDef {
        datasets: vec![desc("cf1", 1), desc("cf2", 2), desc("wand", 3)],
    };
    let s = std::f32::consts::FRAC_1_SQRT_2;
    let frame = Frame {
        rigid_bodies: vec![
            rb(1, [1.0, 2.0, 0.5], [0.0, 0.0, 0.0, 1.0], true),
            rb(2, [0.0, 1.0, 1.0], [0.0, 0.0, s, s], true), // yaw +90° (z-up)
            rb(3, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0], true), // no vehicle
            rb(9, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0], true), // not described
            rb(1, [f32::NAN, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0], false), // untracked
        ],
        ..Frame::default()
    };
    let named = natnet_poses(&frame, &models);
    assert_eq!(
        named.iter().map(|n| n.name.as_str()).collect::<Vec<_>>(),
        vec!["cf1", "cf2", "wand"]
    );
    let mut map = VehicleMap::new(FrameTransform::zup_to_ned(), 16);
    map.insert("cf1", 0u8).unwrap();
    map.insert("cf2", 1u8).unwrap();
    let mapped: Vec<_> = named.iter().filter_map(|n| map.map(n)).collect();
    assert_eq!(mapped.len(), 2);
    let (v, p) = mapped[0];
    assert_eq!(v, 0);
    assert!((p.pos[0] - 1.0).abs() < 1e-6 && (p.pos[1] + 2.0).abs() < 1e-6);
    assert!((p.pos[2] + 0.5).abs() < 1e-6, "z up 0.5 m is NED z -0.5");
    let (v, p) = mapped[1];
    assert_eq!(v, 1);
    assert!(
        (p.yaw() + std::f64::consts::FRAC_PI_2).abs() < 1e-6,
        "yaw {}",
        p.yaw()
    );
}

#[test]
fn vrpn_update_to_vehicle() {
    let u = TrackerUpdate {
        sender_name: "cf1".into(),
        sensor: 0,
        pos: [1.0, 2.0, 3.0],
        quat: [0.0, 0.0, 0.0, 2.0], // not unit: normalised
        time: VrpnTime::default(),
    };
    let n = vrpn_pose(&u).unwrap();
    assert_eq!(n.pose.quat, [0.0, 0.0, 0.0, 1.0]);
    let mut map = VehicleMap::new(FrameTransform::thesis_appendix_a(), 1);
    map.insert("cf1", "radio0/cf1").unwrap();
    assert!(map.insert("cf2", "x").is_err(), "bounded");
    let (v, p) = map.map(&n).unwrap();
    assert_eq!(v, "radio0/cf1");
    assert_eq!(p.pos, [-2.0, -1.0, -3.0]);
    let bad = TrackerUpdate {
        quat: [0.0; 4],
        ..u
    };
    assert!(vrpn_pose(&bad).is_err());
}

#[test]
fn presets_by_name_and_custom_matrix() {
    for name in ["identity", "zup_to_ned", "thesis_appendix_a"] {
        assert!(FrameTransform::preset(name).is_some());
    }
    assert!(FrameTransform::preset("yup").is_none());
    // A custom y-up (Motive default) to z-up: (x, y, z) -> (x, -z, y).
    let t = FrameTransform::new(
        [[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]],
        [0.0, 0.0, 0.0],
    )
    .unwrap();
    assert_eq!(t.apply_position([1.0, 2.0, 3.0]), [1.0, -3.0, 2.0]);
}

#[test]
fn rate_monitor_over_a_dropout() {
    let mut m = RateMonitor::new(Duration::from_millis(500), 512);
    let mut t = Duration::ZERO;
    for i in 0..100 {
        t = Duration::from_millis(i * 10);
        // Lost for frames 50..80.
        m.handle_frame(t, i as i64, !(50..80).contains(&i));
    }
    assert!(m.rate_hz(t) < 100.0 && m.rate_hz(t) > 30.0);
    assert_eq!(m.age(t), Some(Duration::ZERO));
    assert_eq!(
        m.age(t + Duration::from_secs(1)),
        Some(Duration::from_secs(1))
    );
}
