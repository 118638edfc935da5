//! NatNet: golden byte vectors built by hand from the documented layout (one field per line),
//! encoder→decoder round trips for 3.1 and 4.1, and the client/server exchange in memory.

use std::net::{Ipv4Addr, SocketAddr};
use std::time::Duration;

use mocap::natnet::{
    decode, encode, id, ClientConfig, ClientEvent, ConnectionInfo, DataDescription, Frame,
    LabeledMarker, Limits, MarkerSetData, Message, ModelDef, NatNetClient, NatNetError,
    NatNetServer, RigidBodyData, RigidBodyDescription, RigidBodyMarker, ServerConfig, ServerInfo,
    Version,
};
use proptest::prelude::*;

/// Little-endian byte builder so golden vectors read as field lists.
#[derive(Default)]
struct G(Vec<u8>);

impl G {
    fn u8(&mut self, v: u8) -> &mut Self {
        self.0.push(v);
        self
    }
    fn u16(&mut self, v: u16) -> &mut Self {
        self.0.extend(v.to_le_bytes());
        self
    }
    fn i16(&mut self, v: i16) -> &mut Self {
        self.0.extend(v.to_le_bytes());
        self
    }
    fn i32(&mut self, v: i32) -> &mut Self {
        self.0.extend(v.to_le_bytes());
        self
    }
    fn u32(&mut self, v: u32) -> &mut Self {
        self.0.extend(v.to_le_bytes());
        self
    }
    fn u64(&mut self, v: u64) -> &mut Self {
        self.0.extend(v.to_le_bytes());
        self
    }
    fn f32(&mut self, v: f32) -> &mut Self {
        self.0.extend(v.to_le_bytes());
        self
    }
    fn f64(&mut self, v: f64) -> &mut Self {
        self.0.extend(v.to_le_bytes());
        self
    }
    fn raw(&mut self, b: &[u8]) -> &mut Self {
        self.0.extend_from_slice(b);
        self
    }
    fn cstr(&mut self, s: &str) -> &mut Self {
        self.raw(s.as_bytes()).u8(0)
    }
    /// A 4.1 size prefix: reserve it, return where to patch.
    fn size_here(&mut self) -> usize {
        self.0.extend([0; 4]);
        self.0.len()
    }
    fn patch_size(&mut self, after: usize) -> &mut Self {
        let size = (self.0.len() - after) as i32;
        self.0[after - 4..after].copy_from_slice(&size.to_le_bytes());
        self
    }
    /// Wraps the payload in a `[id, len]` header.
    fn packet(&self, msg_id: u16) -> Vec<u8> {
        let mut p = Vec::new();
        p.extend(msg_id.to_le_bytes());
        p.extend((self.0.len() as u16).to_le_bytes());
        p.extend_from_slice(&self.0);
        p
    }
}

fn expected_frame(v41: bool) -> Frame {
    Frame {
        frame_number: 42,
        marker_sets: vec![MarkerSetData {
            name: "all".into(),
            markers: vec![[1.0, 2.0, 3.0]],
        }],
        unlabeled_markers: vec![],
        rigid_bodies: vec![RigidBodyData {
            id: 1,
            position: [1.0, 2.0, 0.5],
            orientation: [0.0, 0.0, 0.0, 1.0],
            mean_error: 0.001,
            params: 1,
        }],
        skeletons: vec![],
        asset_count: 0,
        labeled_markers: vec![LabeledMarker {
            id: 7,
            position: [0.1, 0.2, 0.3],
            size: 0.014,
            params: 0x0004,
            residual: 0.0002,
        }],
        force_plates: vec![],
        devices: vec![],
        timecode: 0x0102_0304,
        timecode_subframe: 5,
        timestamp: 12.5,
        camera_mid_exposure: 1000,
        camera_data_received: 1100,
        transmit: 1200,
        precision_timestamp_secs: if v41 { 7 } else { 0 },
        precision_timestamp_frac: if v41 { 8 } else { 0 },
        params: 0x0001,
    }
}

/// NatNet 3.1 NAT_FRAMEOFDATA, field by field.
fn golden_frame_3_1() -> Vec<u8> {
    let mut g = G::default();
    g.i32(42); // frame number
    g.i32(1); // marker set count
    g.cstr("all"); //   marker set name
    g.i32(1); //   marker count
    g.f32(1.0).f32(2.0).f32(3.0); //   marker x, y, z
    g.i32(0); // unlabeled ("other") marker count
    g.i32(1); // rigid body count
    g.i32(1); //   id
    g.f32(1.0).f32(2.0).f32(0.5); //   x, y, z
    g.f32(0.0).f32(0.0).f32(0.0).f32(1.0); //   qx, qy, qz, qw
    g.f32(0.001); //   mean marker error
    g.i16(1); //   params: bit 0 = tracking valid (3.0+: no per-body marker list)
    g.i32(0); // skeleton count
    g.i32(1); // labeled marker count
    g.i32(7); //   id
    g.f32(0.1).f32(0.2).f32(0.3); //   x, y, z
    g.f32(0.014); //   size
    g.i16(0x0004); //   params (model solved)
    g.f32(0.0002); //   residual (3.0+)
    g.i32(0); // force plate count
    g.i32(0); // device count
    g.u32(0x0102_0304); // timecode
    g.u32(5); // timecode subframe
    g.f64(12.5); // timestamp (double since 2.7)
    g.u64(1000); // camera mid-exposure timestamp (3.0+)
    g.u64(1100); // camera data-received timestamp (3.0+)
    g.u64(1200); // transmit timestamp (3.0+)
    g.i16(0x0001); // frame params: recording
    g.i32(0); // end-of-data tag
    g.packet(id::NAT_FRAMEOFDATA)
}

/// NatNet 4.1 NAT_FRAMEOFDATA: 3.x plus a byte size after every count, the asset list and the
/// precision timestamp.
fn golden_frame_4_1() -> Vec<u8> {
    let mut g = G::default();
    g.i32(42); // frame number
    g.i32(1); // marker set count
    let s = g.size_here(); // marker sets byte size
    g.cstr("all").i32(1).f32(1.0).f32(2.0).f32(3.0);
    g.patch_size(s);
    g.i32(0); // unlabeled marker count
    let s = g.size_here(); // unlabeled markers byte size (0)
    g.patch_size(s);
    g.i32(1); // rigid body count
    let s = g.size_here(); // rigid bodies byte size (38)
    g.i32(1); //   id
    g.f32(1.0).f32(2.0).f32(0.5); //   position
    g.f32(0.0).f32(0.0).f32(0.0).f32(1.0); //   quaternion
    g.f32(0.001).i16(1); //   mean error, params
    g.patch_size(s);
    g.i32(0); // skeleton count
    let s = g.size_here();
    g.patch_size(s);
    g.i32(0); // asset count (4.1+)
    let s = g.size_here(); // asset bytes
    g.patch_size(s);
    g.i32(1); // labeled marker count
    let s = g.size_here();
    g.i32(7)
        .f32(0.1)
        .f32(0.2)
        .f32(0.3)
        .f32(0.014)
        .i16(0x0004)
        .f32(0.0002);
    g.patch_size(s);
    g.i32(0); // force plate count
    let s = g.size_here();
    g.patch_size(s);
    g.i32(0); // device count
    let s = g.size_here();
    g.patch_size(s);
    g.u32(0x0102_0304).u32(5); // timecode, subframe
    g.f64(12.5); // timestamp
    g.u64(1000).u64(1100).u64(1200); // mid-exposure, data-received, transmit
    g.u32(7).u32(8); // precision timestamp seconds, fraction (4.1+)
    g.i16(0x0001); // frame params
    g.i32(0); // end-of-data tag
    g.packet(id::NAT_FRAMEOFDATA)
}

#[test]
fn golden_frame_3_1_decodes_and_encodes() {
    let bytes = golden_frame_3_1();
    let lim = Limits::default();
    let msg = decode(&bytes, Version::V3_1, &lim).unwrap();
    assert_eq!(msg, Message::FrameOfData(expected_frame(false)));
    assert_eq!(encode(&msg, Version::V3_1).unwrap(), bytes);
    // 3.0 and 3.1 share the bitstream.
    assert_eq!(decode(&bytes, Version::V3_0, &lim).unwrap(), msg);
    assert_eq!(
        decode(&bytes, Version::V4_0, &lim).unwrap(),
        msg,
        "4.0 frames are as 3.x"
    );
}

#[test]
fn golden_frame_4_1_decodes_and_encodes() {
    let bytes = golden_frame_4_1();
    let msg = decode(&bytes, Version::V4_1, &Limits::default()).unwrap();
    assert_eq!(msg, Message::FrameOfData(expected_frame(true)));
    assert_eq!(encode(&msg, Version::V4_1).unwrap(), bytes);
    // Read with the wrong version the same bytes must fail cleanly, not panic or mis-parse
    // silently into a valid-looking frame with the same bodies.
    if let Ok(Message::FrameOfData(f)) = decode(&bytes, Version::V3_1, &Limits::default()) {
        assert_ne!(f, expected_frame(true));
    }
}

#[test]
fn frame_4_1_skips_assets_by_size() {
    let mut g = G::default();
    g.i32(9); // frame number
    for _ in 0..4 {
        // marker sets, unlabeled, rigid bodies, skeletons: all empty
        g.i32(0).i32(0);
    }
    g.i32(2); // asset count
    let s = g.size_here();
    g.raw(&[0xAB; 20]); // opaque asset data
    g.patch_size(s);
    for _ in 0..3 {
        // labeled markers, force plates, devices: empty
        g.i32(0).i32(0);
    }
    g.u32(0)
        .u32(0)
        .f64(1.0)
        .u64(0)
        .u64(0)
        .u64(0)
        .u32(0)
        .u32(0)
        .i16(0)
        .i32(0);
    let Message::FrameOfData(f) = decode(
        &g.packet(id::NAT_FRAMEOFDATA),
        Version::V4_1,
        &Limits::default(),
    )
    .unwrap() else {
        panic!("not a frame")
    };
    assert_eq!((f.frame_number, f.asset_count, f.timestamp), (9, 2, 1.0));
}

#[test]
fn frame_skips_force_plates_and_devices() {
    // 3.1: a force plate with 2 channels of 3 and 1 samples, a device with 1 empty channel.
    let mut g = G::default();
    g.i32(1).i32(0).i32(0).i32(0).i32(0); // frame, marker sets, unlabeled, bodies, skeletons
    g.i32(0); // labeled markers
    g.i32(1); // force plates
    g.i32(5).i32(2); //   id, channels
    g.i32(3).f32(1.0).f32(2.0).f32(3.0); //   channel 0: 3 samples
    g.i32(1).f32(4.0); //   channel 1: 1 sample
    g.i32(1); // devices
    g.i32(6).i32(1).i32(0); //   id, 1 channel, 0 samples
    g.u32(0).u32(0).f64(0.0).u64(0).u64(0).u64(0).i16(0).i32(0);
    let Message::FrameOfData(f) = decode(
        &g.packet(id::NAT_FRAMEOFDATA),
        Version::V3_1,
        &Limits::default(),
    )
    .unwrap() else {
        panic!("not a frame")
    };
    assert_eq!(
        f.force_plates[0].channels,
        vec![vec![1.0, 2.0, 3.0], vec![4.0]]
    );
    assert_eq!(f.devices[0].id, 6);
}

fn rb_desc(marker_names: bool) -> RigidBodyDescription {
    RigidBodyDescription {
        name: "cf1".into(),
        id: 1,
        parent_id: -1,
        offset: [0.0, 0.0, 0.0],
        markers: vec![
            RigidBodyMarker {
                offset: [0.01, 0.0, 0.0],
                active_label: 0,
                name: if marker_names {
                    "m0".into()
                } else {
                    String::new()
                },
            },
            RigidBodyMarker {
                offset: [0.0, 0.02, 0.0],
                active_label: 3,
                name: if marker_names {
                    "m1".into()
                } else {
                    String::new()
                },
            },
        ],
    }
}

/// The rigid body description fields shared by 3.x and 4.x.
fn golden_rb_desc(g: &mut G, marker_names: bool) {
    g.cstr("cf1"); // name
    g.i32(1); // id
    g.i32(-1); // parent id
    g.f32(0.0).f32(0.0).f32(0.0); // offset x, y, z
    g.i32(2); // marker count (3.0+)
    g.f32(0.01).f32(0.0).f32(0.0); // marker 0 position
    g.f32(0.0).f32(0.02).f32(0.0); // marker 1 position
    g.i32(0).i32(3); // required active labels
    if marker_names {
        g.cstr("m0").cstr("m1"); // marker names (4.0+)
    }
}

#[test]
fn golden_modeldef_3_1_with_force_plate() {
    let mut g = G::default();
    g.i32(2); // dataset count
    g.i32(1); // type: rigid body (no size prefix before 4.1)
    golden_rb_desc(&mut g, false);
    g.i32(3); // type: force plate, skipped by parsing its layout
    g.i32(4); //   id
    g.cstr("FP-1"); //   serial
    for _ in 0..(2 + 3 + 144 + 12) {
        g.f32(0.0); //   width, length, origin, 12x12 calibration, 4x3 corners
    }
    g.i32(1).i32(0); //   plate type, channel data type
    g.i32(2).cstr("Fx").cstr("Fy"); //   channels
    let msg = decode(
        &g.packet(id::NAT_MODELDEF),
        Version::V3_1,
        &Limits::default(),
    )
    .unwrap();
    assert_eq!(
        msg,
        Message::ModelDef(ModelDef {
            datasets: vec![
                DataDescription::RigidBody(rb_desc(false)),
                DataDescription::Skipped { kind: 3 }
            ]
        })
    );
}

#[test]
fn golden_modeldef_4_0_and_4_1() {
    // 4.0: marker names, no dataset size.
    let mut g = G::default();
    g.i32(1); // dataset count
    g.i32(1); // type: rigid body
    golden_rb_desc(&mut g, true);
    let bytes = g.packet(id::NAT_MODELDEF);
    let expected = Message::ModelDef(ModelDef {
        datasets: vec![DataDescription::RigidBody(rb_desc(true))],
    });
    assert_eq!(
        decode(&bytes, Version::V4_0, &Limits::default()).unwrap(),
        expected
    );
    assert_eq!(encode(&expected, Version::V4_0).unwrap(), bytes);

    // 4.1: the same, with a byte size after the type; an asset (type 6) is skipped by size.
    let mut g = G::default();
    g.i32(2); // dataset count
    g.i32(1); // type: rigid body
    let s = g.size_here(); // dataset byte size (4.1+)
    golden_rb_desc(&mut g, true);
    g.patch_size(s);
    g.i32(6); // type: asset
    let s = g.size_here();
    g.raw(b"asset\0").i32(77);
    g.patch_size(s);
    let msg = decode(
        &g.packet(id::NAT_MODELDEF),
        Version::V4_1,
        &Limits::default(),
    )
    .unwrap();
    let Message::ModelDef(m) = msg else { panic!() };
    assert_eq!(m.datasets[0], DataDescription::RigidBody(rb_desc(true)));
    assert_eq!(m.datasets[1], DataDescription::Skipped { kind: 6 });
    assert_eq!(m.rigid_body_name(1), Some("cf1"));
}

fn server_info() -> ServerInfo {
    ServerInfo {
        app_name: "Motive".into(),
        app_version: [3, 1, 0, 0],
        natnet_version: Version::V4_1,
        connection: Some(ConnectionInfo {
            clock_frequency: 10_000_000,
            data_port: 1511,
            multicast: true,
            multicast_group: Ipv4Addr::new(239, 255, 42, 99),
        }),
    }
}

#[test]
fn golden_server_info() {
    let mut name = [0u8; 256];
    name[..6].copy_from_slice(b"Motive");
    let mut g = G::default();
    g.raw(&name); // app name, NUL-padded to 256
    g.raw(&[3, 1, 0, 0]); // app version
    g.raw(&[4, 1, 0, 0]); // NatNet version
    g.u64(10_000_000); // high-resolution clock frequency (3.0+)
    g.u16(1511); // data port
    g.u8(1); // is multicast
    g.raw(&[239, 255, 42, 99]); // multicast group
    let bytes = g.packet(id::NAT_SERVERINFO);
    assert_eq!(bytes.len(), 4 + 279);
    let msg = Message::ServerInfo(server_info());
    assert_eq!(
        decode(&bytes, Version::default(), &Limits::default()).unwrap(),
        msg
    );
    assert_eq!(encode(&msg, Version::V4_1).unwrap(), bytes);
    // A pre-3.0 server sends only the 264-byte sender block.
    let short = G(g.0[..264].to_vec()).packet(id::NAT_SERVERINFO);
    let Message::ServerInfo(s) = decode(&short, Version::default(), &Limits::default()).unwrap()
    else {
        panic!()
    };
    assert_eq!(s.connection, None);
}

#[test]
fn connect_requests() {
    // libmotioncapture's empty NAT_CONNECT.
    let m = decode(&[0, 0, 0, 0], Version::default(), &Limits::default()).unwrap();
    assert!(matches!(m, Message::Connect(c) if c.requested_version.is_none()));
    let client = NatNetClient::new(ClientConfig {
        requested_version: Some(Version::V3_1),
        ..ClientConfig::default()
    });
    let m = decode(
        &client.connect_packet(),
        Version::default(),
        &Limits::default(),
    )
    .unwrap();
    let Message::Connect(c) = m else { panic!() };
    assert_eq!(
        (c.app_name.as_str(), c.requested_version),
        ("radiod", Some(Version::V3_1))
    );
}

#[test]
fn bad_input_is_typed() {
    let lim = Limits::default();
    let v = Version::V4_1;
    assert!(matches!(
        decode(&[7], v, &lim),
        Err(NatNetError::Truncated { .. })
    ));
    assert!(matches!(
        decode(&[7, 0, 10, 0, 1, 2], v, &lim),
        Err(NatNetError::Truncated { .. })
    ));
    assert_eq!(
        decode(&[55, 0, 0, 0], v, &lim),
        Err(NatNetError::UnknownMessage { id: 55 })
    );
    assert!(matches!(
        decode(&golden_frame_3_1(), Version::new(2, 9), &lim),
        Err(NatNetError::UnsupportedVersion { .. })
    ));
    // Absurd rigid body count.
    let mut g = G::default();
    g.i32(1).i32(0).i32(0).i32(1_000_000);
    assert!(matches!(
        decode(&g.packet(id::NAT_FRAMEOFDATA), Version::V3_1, &lim),
        Err(NatNetError::TooMany { .. })
    ));
    // Negative count.
    let mut g = G::default();
    g.i32(1).i32(-3);
    assert!(matches!(
        decode(&g.packet(id::NAT_FRAMEOFDATA), Version::V3_1, &lim),
        Err(NatNetError::NegativeCount { .. })
    ));
    // A tracked body at NaN.
    let mut f = expected_frame(false);
    f.rigid_bodies[0].position[1] = f32::NAN;
    let bytes = encode(&Message::FrameOfData(f.clone()), Version::V3_1).unwrap();
    assert_eq!(
        decode(&bytes, Version::V3_1, &lim),
        Err(NatNetError::NonFinite {
            id: 1,
            field: "position"
        })
    );
    // ... is kept when untracked (consumers skip untracked bodies).
    f.rigid_bodies[0].params = 0;
    let bytes = encode(&Message::FrameOfData(f), Version::V3_1).unwrap();
    assert!(decode(&bytes, Version::V3_1, &lim).is_ok());
    // A 4.1 size prefix that disagrees with the contents.
    let mut bytes = golden_frame_4_1();
    bytes[4 + 8] = 99; // marker set byte size
    assert!(decode(&bytes, Version::V4_1, &lim).is_err());
    // Bytes left over: after the declared payload, and inside it after the last field.
    let mut long = golden_frame_3_1();
    long.push(0);
    assert_eq!(
        decode(&long, Version::V3_1, &lim),
        Err(NatNetError::TrailingBytes {
            what: "datagram",
            count: 1
        })
    );
    let mut g = G(golden_frame_3_1()[4..].to_vec());
    g.u32(0xDEAD_BEEF);
    let padded = g.packet(id::NAT_FRAMEOFDATA);
    assert!(matches!(
        decode(&padded, Version::V3_1, &lim),
        Err(NatNetError::TrailingBytes { what: "frame", .. })
    ));
    // ... tolerated past 4.1, whose additions this crate does not know.
    let mut g = G(golden_frame_4_1()[4..].to_vec());
    g.u32(0xDEAD_BEEF);
    assert!(decode(&g.packet(id::NAT_FRAMEOFDATA), Version::new(4, 2), &lim).is_ok());
    // Oversize datagram.
    assert!(matches!(
        decode(&vec![0u8; 70_000], v, &lim),
        Err(NatNetError::PacketTooLarge { .. })
    ));
}

#[test]
fn client_server_exchange_in_memory() {
    let models = ModelDef {
        datasets: vec![DataDescription::RigidBody(rb_desc(true))],
    };
    let mut info = server_info();
    info.connection = info.connection.map(|c| ConnectionInfo {
        multicast: false,
        ..c
    });
    let mut server = NatNetServer::new(
        ServerConfig {
            info: info.clone(),
            client_timeout: Duration::from_secs(10),
            max_clients: 4,
        },
        models.clone(),
    );
    let mut client = NatNetClient::new(ClientConfig::default());
    let addr: SocketAddr = "127.0.0.1:5000".parse().unwrap();
    let mut now = Duration::ZERO;
    client.start(now);
    let mut frames = 0;
    for step in 0..30 {
        now += Duration::from_millis(100);
        while let Some(p) = client.poll_transmit(now) {
            server.handle_command(now, addr, &p).unwrap();
        }
        while let Some((to, p)) = server.poll_transmit() {
            assert_eq!(to, addr);
            client.handle_datagram(now, &p).unwrap();
        }
        if step > 2 {
            let bytes = server.encode_frame(&expected_frame(true)).unwrap();
            for sub in server.unicast_subscribers(now) {
                assert_eq!(sub, addr);
                client.handle_datagram(now, &bytes).unwrap();
            }
        }
        while let Some(ev) = client.poll_event() {
            match ev {
                ClientEvent::ServerInfo(s) => assert_eq!(s, info),
                ClientEvent::ModelDef(m) => assert_eq!(m, models),
                ClientEvent::Frame(f) => {
                    assert_eq!(f, expected_frame(true));
                    frames += 1;
                }
                other => panic!("unexpected {other:?}"),
            }
        }
    }
    assert!(client.is_unicast());
    assert_eq!(client.version(), Some(Version::V4_1));
    assert_eq!(client.model_def(), Some(&models));
    assert_eq!(frames, 27);
    // Keep-alives kept the subscription alive; silence expires it.
    assert_eq!(
        server.unicast_subscribers(now + Duration::from_secs(11)),
        vec![]
    );
}

#[test]
fn client_refuses_frames_before_server_info() {
    let mut client = NatNetClient::new(ClientConfig::default());
    assert!(matches!(
        client.handle_datagram(Duration::ZERO, &golden_frame_4_1()),
        Err(NatNetError::VersionUnknown { .. })
    ));
}

// --- round trips --------------------------------------------------------------------------

fn finite() -> impl Strategy<Value = f32> {
    -1.0e6f32..1.0e6
}

fn v3() -> impl Strategy<Value = [f32; 3]> {
    [finite(), finite(), finite()]
}

fn name() -> impl Strategy<Value = String> {
    "[a-zA-Z0-9_ ]{0,24}"
}

fn rigid_body() -> impl Strategy<Value = RigidBodyData> {
    (
        any::<i32>(),
        v3(),
        [finite(), finite(), finite(), finite()],
        finite(),
        any::<i16>(),
    )
        .prop_map(
            |(id, position, orientation, mean_error, params)| RigidBodyData {
                id,
                position,
                orientation,
                mean_error,
                params,
            },
        )
}

fn analog() -> impl Strategy<Value = mocap::natnet::AnalogData> {
    (
        any::<i32>(),
        prop::collection::vec(prop::collection::vec(finite(), 0..4), 0..3),
    )
        .prop_map(|(id, channels)| mocap::natnet::AnalogData { id, channels })
}

fn frame(v41: bool) -> impl Strategy<Value = Frame> {
    (
        (
            any::<i32>(),
            prop::collection::vec(
                (name(), prop::collection::vec(v3(), 0..4))
                    .prop_map(|(name, markers)| MarkerSetData { name, markers }),
                0..3,
            ),
            prop::collection::vec(v3(), 0..4),
            prop::collection::vec(rigid_body(), 0..6),
            prop::collection::vec(
                (any::<i32>(), prop::collection::vec(rigid_body(), 0..3))
                    .prop_map(|(id, bones)| mocap::natnet::SkeletonData { id, bones }),
                0..2,
            ),
        ),
        (
            prop::collection::vec(
                (any::<i32>(), v3(), finite(), any::<i16>(), finite()).prop_map(
                    |(id, position, size, params, residual)| LabeledMarker {
                        id,
                        position,
                        size,
                        params,
                        residual,
                    },
                ),
                0..4,
            ),
            prop::collection::vec(analog(), 0..2),
            prop::collection::vec(analog(), 0..2),
            (any::<u32>(), any::<u32>(), -1.0e9f64..1.0e9),
            (any::<u64>(), any::<u64>(), any::<u64>()),
            (any::<u32>(), any::<u32>(), any::<i16>()),
        ),
    )
        .prop_map(move |(a, b)| Frame {
            frame_number: a.0,
            marker_sets: a.1,
            unlabeled_markers: a.2,
            rigid_bodies: a.3,
            skeletons: a.4,
            asset_count: 0,
            labeled_markers: b.0,
            force_plates: b.1,
            devices: b.2,
            timecode: b.3 .0,
            timecode_subframe: b.3 .1,
            timestamp: b.3 .2,
            camera_mid_exposure: b.4 .0,
            camera_data_received: b.4 .1,
            transmit: b.4 .2,
            precision_timestamp_secs: if v41 { b.5 .0 } else { 0 },
            precision_timestamp_frac: if v41 { b.5 .1 } else { 0 },
            params: b.5 .2,
        })
}

fn rb_description(names: bool) -> impl Strategy<Value = RigidBodyDescription> {
    (
        name().prop_filter("non-empty", |n| !n.is_empty()),
        any::<i32>(),
        any::<i32>(),
        v3(),
        prop::collection::vec((v3(), any::<i32>(), name()), 0..4),
    )
        .prop_map(
            move |(name, id, parent_id, offset, markers)| RigidBodyDescription {
                name,
                id,
                parent_id,
                offset,
                markers: markers
                    .into_iter()
                    .map(|(offset, active_label, n)| RigidBodyMarker {
                        offset,
                        active_label,
                        name: if names { n } else { String::new() },
                    })
                    .collect(),
            },
        )
}

fn model_def(names: bool) -> impl Strategy<Value = ModelDef> {
    prop::collection::vec(
        prop_oneof![
            (name(), prop::collection::vec(name(), 0..3))
                .prop_map(|(name, markers)| DataDescription::MarkerSet { name, markers }),
            rb_description(names).prop_map(DataDescription::RigidBody),
            (
                name(),
                any::<i32>(),
                prop::collection::vec(rb_description(names), 0..3)
            )
                .prop_map(|(name, id, bones)| DataDescription::Skeleton {
                    name,
                    id,
                    bones
                }),
            (name(), v3(), [finite(), finite(), finite(), finite()]).prop_map(
                |(name, position, orientation)| DataDescription::Camera {
                    name,
                    position,
                    orientation
                }
            ),
        ],
        0..5,
    )
    .prop_map(|datasets| ModelDef { datasets })
}

fn round_trip(msg: &Message, v: Version) {
    let bytes = encode(msg, v).unwrap();
    assert_eq!(&decode(&bytes, v, &Limits::default()).unwrap(), msg);
}

proptest! {
    #[test]
    fn frame_round_trip_3_1(f in frame(false)) {
        // Tracked bodies are always finite here, so no NonFinite refusals.
        round_trip(&Message::FrameOfData(f), Version::V3_1);
    }

    #[test]
    fn frame_round_trip_4_1(f in frame(true)) {
        round_trip(&Message::FrameOfData(f), Version::V4_1);
    }

    #[test]
    fn modeldef_round_trip_3_1(m in model_def(false)) {
        round_trip(&Message::ModelDef(m), Version::V3_1);
    }

    #[test]
    fn modeldef_round_trip_4_0(m in model_def(true)) {
        round_trip(&Message::ModelDef(m), Version::V4_0);
    }

    #[test]
    fn modeldef_round_trip_4_1(m in model_def(true)) {
        round_trip(&Message::ModelDef(m), Version::V4_1);
    }

    #[test]
    fn server_info_round_trip(
        app_name in name(),
        app_version in any::<[u8; 4]>(),
        natnet in (3u8..5, 0u8..2),
        conn in proptest::option::of((any::<u64>(), any::<u16>(), any::<bool>(), any::<[u8; 4]>())),
    ) {
        let msg = Message::ServerInfo(ServerInfo {
            app_name,
            app_version,
            natnet_version: Version::new(natnet.0, natnet.1),
            connection: conn.map(|(clock_frequency, data_port, multicast, g)| ConnectionInfo {
                clock_frequency,
                data_port,
                multicast,
                multicast_group: Ipv4Addr::from(g),
            }),
        });
        round_trip(&msg, Version::V4_1);
    }
}

#[test]
fn client_retries_and_keeps_alive_only_in_unicast() {
    let kinds = |c: &mut NatNetClient, now: Duration| -> Vec<u16> {
        std::iter::from_fn(|| c.poll_transmit(now))
            .map(|p| u16::from_le_bytes([p[0], p[1]]))
            .collect()
    };
    let mut c = NatNetClient::new(ClientConfig::default());
    c.start(Duration::ZERO);
    assert_eq!(kinds(&mut c, Duration::ZERO), vec![id::NAT_CONNECT]);
    assert_eq!(kinds(&mut c, Duration::from_millis(500)), vec![]);
    assert_eq!(c.poll_timeout(), Some(Duration::from_secs(1)));
    // Unanswered: NAT_CONNECT again after the retry interval.
    assert_eq!(kinds(&mut c, Duration::from_secs(1)), vec![id::NAT_CONNECT]);

    // Multicast server: model definitions are requested, no keep-alives follow.
    let info = server_info();
    let bytes = encode(&Message::ServerInfo(info), Version::V4_1).unwrap();
    c.handle_datagram(Duration::from_secs(2), &bytes).unwrap();
    assert_eq!(
        kinds(&mut c, Duration::from_secs(2)),
        vec![id::NAT_REQUEST_MODELDEF]
    );
    let models = ModelDef::default();
    let bytes = encode(&Message::ModelDef(models), Version::V4_1).unwrap();
    c.handle_datagram(Duration::from_secs(2), &bytes).unwrap();
    assert!(!c.is_unicast());
    assert_eq!(kinds(&mut c, Duration::from_secs(20)), vec![]);
    assert_eq!(c.poll_timeout(), None);

    // A frame flagging a model change triggers one new MODELDEF request.
    let mut f = expected_frame(true);
    f.params = 0x02;
    let bytes = encode(&Message::FrameOfData(f), Version::V4_1).unwrap();
    c.handle_datagram(Duration::from_secs(21), &bytes).unwrap();
    c.handle_datagram(Duration::from_secs(21), &bytes).unwrap();
    assert_eq!(
        kinds(&mut c, Duration::from_secs(21)),
        vec![id::NAT_REQUEST_MODELDEF]
    );

    // Unicast: keep-alives at the configured period.
    let mut c = NatNetClient::new(ClientConfig::default());
    c.start(Duration::ZERO);
    let _ = kinds(&mut c, Duration::ZERO);
    let mut info = server_info();
    info.connection.as_mut().unwrap().multicast = false;
    let bytes = encode(&Message::ServerInfo(info), Version::V4_1).unwrap();
    c.handle_datagram(Duration::ZERO, &bytes).unwrap();
    let bytes = encode(&Message::ModelDef(ModelDef::default()), Version::V4_1).unwrap();
    c.handle_datagram(Duration::ZERO, &bytes).unwrap();
    assert_eq!(
        kinds(&mut c, Duration::ZERO),
        vec![id::NAT_REQUEST_MODELDEF]
    );
    assert_eq!(kinds(&mut c, Duration::from_millis(999)), vec![]);
    assert_eq!(
        kinds(&mut c, Duration::from_secs(1)),
        vec![id::NAT_KEEPALIVE]
    );
    assert_eq!(
        kinds(&mut c, Duration::from_secs(2)),
        vec![id::NAT_KEEPALIVE]
    );
}

#[test]
fn client_event_queue_is_bounded() {
    let mut c = NatNetClient::new(ClientConfig::default());
    c.start(Duration::ZERO);
    let bytes = encode(&Message::ServerInfo(server_info()), Version::V4_1).unwrap();
    c.handle_datagram(Duration::ZERO, &bytes).unwrap();
    let frame = encode(&Message::FrameOfData(expected_frame(true)), Version::V4_1).unwrap();
    for _ in 0..1000 {
        c.handle_datagram(Duration::ZERO, &frame).unwrap();
    }
    let n = std::iter::from_fn(|| c.poll_event()).count();
    assert_eq!(n, 64);
    assert_eq!(c.dropped_events(), 1001 - 64);
}
