//! VRPN: golden bytes, and full client↔server sessions in memory in both connection styles,
//! with the TCP stream split at arbitrary points.

use mocap::vrpn::{
    self, decode_message, encode_cookie, system, types, Channel, LobRequest, PosQuat,
    SessionConfig, TrackerUpdate, VrpnError, VrpnEvent, VrpnSession, VrpnTime,
};
use proptest::prelude::*;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Style {
    TcpOnly,
    UdpCallback,
}

fn poses() -> Vec<(&'static str, PosQuat, VrpnTime)> {
    (0..20)
        .map(|i| {
            let name = if i % 2 == 0 { "cf1" } else { "cf2" };
            let f = f64::from(i);
            (
                name,
                PosQuat {
                    sensor: 0,
                    pos: [f, -f, 0.5 * f],
                    quat: [0.0, 0.0, (f * 0.1).sin(), (f * 0.1).cos()],
                },
                VrpnTime {
                    sec: 1000 + i,
                    usec: 10 * i,
                },
            )
        })
        .collect()
}

fn expected_updates() -> Vec<TrackerUpdate> {
    poses()
        .into_iter()
        .map(|(name, p, t)| TrackerUpdate {
            sender_name: name.into(),
            sensor: p.sensor,
            pos: p.pos,
            quat: p.quat,
            time: t,
        })
        .collect()
}

/// Delivers `pipe` to `feed` in chunks whose sizes cycle through `chunks` (0 means 1).
fn deliver(pipe: &mut Vec<u8>, chunks: &[usize], cursor: &mut usize, mut feed: impl FnMut(&[u8])) {
    while !pipe.is_empty() {
        let want = chunks
            .get(*cursor % chunks.len().max(1))
            .copied()
            .unwrap_or(usize::MAX);
        *cursor += 1;
        let n = want.max(1).min(pipe.len());
        let chunk: Vec<u8> = pipe.drain(..n).collect();
        feed(&chunk);
    }
}

/// Runs a whole session; returns the client's updates and the server's view of the peer UDP.
fn run_session(style: Style, c2s_chunks: &[usize], s2c_chunks: &[usize]) -> Vec<TrackerUpdate> {
    let mut client_cfg = SessionConfig::client();
    let mut server_cfg = SessionConfig::server(["cf1", "cf2"]);
    if style == Style::UdpCallback {
        // The client listens on TCP and lobs "call me back" at the server's UDP port; the server
        // dials back and from then on the TCP stream is the same as in the TCP-only style.
        let lob = LobRequest {
            host: "127.0.0.1".into(),
            port: 45_678,
        }
        .encode()
        .unwrap();
        let got = LobRequest::decode(&lob).unwrap();
        assert_eq!(got.port, 45_678);
        // VRPN's default style also announces the client's UDP port for low-latency data.
        client_cfg.udp_inbound = Some(("127.0.0.1".into(), 45_679));
        server_cfg.prefer_udp = true;
    }
    let mut client = VrpnSession::new(client_cfg);
    let mut server = VrpnSession::new(server_cfg);
    let (mut c2s, mut s2c) = (Vec::new(), Vec::new());
    let (mut cc, mut sc) = (0, 0);
    let mut datagrams: Vec<Vec<u8>> = Vec::new();
    let mut to_send = poses().into_iter();
    let mut updates = Vec::new();
    let mut connected = 0;
    let mut udp_datagrams = 0;
    for _ in 0..200 {
        while let Some(t) = client.poll_transmit() {
            assert_eq!(
                t.channel,
                Channel::Tcp,
                "clients send everything over TCP here"
            );
            c2s.extend(t.bytes);
        }
        while let Some(t) = server.poll_transmit() {
            match t.channel {
                Channel::Tcp => s2c.extend(t.bytes),
                Channel::Udp => {
                    udp_datagrams += 1;
                    datagrams.push(t.bytes)
                }
            }
        }
        deliver(&mut c2s, c2s_chunks, &mut cc, |b| {
            server.handle_bytes(b).unwrap()
        });
        deliver(&mut s2c, s2c_chunks, &mut sc, |b| {
            client.handle_bytes(b).unwrap()
        });
        // UDP datagrams are whole; TCP carries the name tables, which must arrive first (as
        // VRPN's clients also drop data from senders not yet described).
        if client.remote_sender_names().count() == 2 {
            for d in datagrams.drain(..) {
                client.handle_datagram(&d).unwrap();
            }
        }
        while let Some(ev) = client.poll_event() {
            match ev {
                VrpnEvent::Update(u) => updates.push(u),
                VrpnEvent::Connected { .. } => connected += 1,
                VrpnEvent::RemoteSender(_) => {}
                other => panic!("client saw {other:?}"),
            }
        }
        while let Some(ev) = server.poll_event() {
            match ev {
                VrpnEvent::Connected { .. } => connected += 1,
                VrpnEvent::PeerUdp { host, port } => {
                    assert_eq!((host.as_str(), port), ("127.0.0.1", 45_679))
                }
                other => panic!("server saw {other:?}"),
            }
        }
        if server.is_established() {
            // Two poses per round, like a tracker at a fixed rate.
            for (name, p, t) in to_send.by_ref().take(2) {
                server.send_pos_quat(t, name, p).unwrap();
            }
        }
        if updates.len() == 20 {
            break;
        }
    }
    assert_eq!(connected, 2, "both cookies accepted");
    assert_eq!(
        client.stats().unknown_sender + client.stats().unknown_type,
        0
    );
    if style == Style::UdpCallback {
        assert_eq!(server.peer_udp(), Some(("127.0.0.1", 45_679)));
        // Poses sent before the client's UDP description arrived went over TCP.
        assert!(udp_datagrams >= 10, "poses went over UDP: {udp_datagrams}");
    } else {
        assert_eq!(udp_datagrams, 0);
    }
    updates
}

#[test]
fn session_tcp_only() {
    assert_eq!(run_session(Style::TcpOnly, &[], &[]), expected_updates());
}

#[test]
fn session_udp_callback() {
    assert_eq!(
        run_session(Style::UdpCallback, &[], &[]),
        expected_updates()
    );
}

#[test]
fn session_byte_at_a_time() {
    assert_eq!(run_session(Style::TcpOnly, &[1], &[1]), expected_updates());
}

proptest! {
    #[test]
    fn session_chunked_anywhere(
        c2s in prop::collection::vec(1usize..64, 1..16),
        s2c in prop::collection::vec(1usize..200, 1..16),
        udp in any::<bool>(),
    ) {
        let style = if udp { Style::UdpCallback } else { Style::TcpOnly };
        prop_assert_eq!(run_session(style, &c2s, &s2c), expected_updates());
    }
}

#[test]
fn golden_pos_quat_message() {
    // Built by hand: header (big-endian i32s), then the 64-byte payload.
    let mut g: Vec<u8> = Vec::new();
    g.extend(88u32.to_be_bytes()); // total length: 24 header + 64 payload (no padding needed)
    g.extend(1_700_000_000i32.to_be_bytes()); // seconds
    g.extend(250_000i32.to_be_bytes()); // microseconds
    g.extend(0i32.to_be_bytes()); // sender id (cf1)
    g.extend(0i32.to_be_bytes()); // type id (vrpn_Tracker Pos_Quat)
    g.extend([0u8; 4]); // header padding to 8-byte alignment
    g.extend(0i32.to_be_bytes()); // sensor
    g.extend([0u8; 4]); // padding before the doubles
    for v in [1.0f64, 2.0, 0.5] {
        g.extend(v.to_be_bytes()); // position x, y, z
    }
    for v in [0.0f64, 0.0, 0.0, 1.0] {
        g.extend(v.to_be_bytes()); // quaternion x, y, z, w
    }
    let report = PosQuat {
        sensor: 0,
        pos: [1.0, 2.0, 0.5],
        quat: [0.0, 0.0, 0.0, 1.0],
    };
    let time = VrpnTime {
        sec: 1_700_000_000,
        usec: 250_000,
    };
    assert_eq!(vrpn::encode_message(time, 0, 0, &report.encode()), g);
    let (raw, used) = decode_message(&g, 1 << 16).unwrap().unwrap();
    assert_eq!(used, 88);
    assert_eq!(
        (raw.header.time, raw.header.sender, raw.header.type_id),
        (time, 0, 0)
    );
    assert_eq!(PosQuat::decode(raw.payload).unwrap(), report);
}

#[test]
fn golden_sender_description() {
    let mut g: Vec<u8> = Vec::new();
    g.extend(32u32.to_be_bytes()); // length: 24 + 8 (u32 name length + "cf1\0")
    g.extend(0i32.to_be_bytes()); // seconds
    g.extend(0i32.to_be_bytes()); // microseconds
    g.extend(1i32.to_be_bytes()); // "sender" field: the id being described
    g.extend((-1i32).to_be_bytes()); // type: sender description
    g.extend([0u8; 4]); // header padding
    g.extend(4u32.to_be_bytes()); // name length including NUL
    g.extend(b"cf1\0"); // name
    assert_eq!(
        vrpn::encode_message(
            VrpnTime::default(),
            1,
            system::SENDER_DESCRIPTION,
            &vrpn::encode_description("cf1")
        ),
        g
    );
    // A session fed our cookie then this message learns sender 1 = cf1.
    let mut s = VrpnSession::new(SessionConfig::client());
    s.handle_bytes(&encode_cookie(0)).unwrap();
    s.handle_bytes(&g).unwrap();
    assert_eq!(s.remote_sender_names().collect::<Vec<_>>(), vec!["cf1"]);
}

#[test]
fn accepts_newer_minor_version_cookie() {
    // libmotioncapture's bundled VRPN is 07.38.
    let mut cookie = encode_cookie(0);
    cookie[14..16].copy_from_slice(b"38");
    let mut s = VrpnSession::new(SessionConfig::client());
    s.handle_bytes(&cookie).unwrap();
    assert_eq!(
        s.poll_event(),
        Some(VrpnEvent::Connected {
            peer_log_mode: 0,
            minor_mismatch: true
        })
    );
}

fn established_client() -> VrpnSession {
    let mut s = VrpnSession::new(SessionConfig::client());
    s.handle_bytes(&encode_cookie(0)).unwrap();
    while s.poll_event().is_some() {}
    s
}

#[test]
fn garbage_poisons_the_session() {
    let mut s = VrpnSession::new(SessionConfig::client());
    let err = s
        .handle_bytes(b"GET / HTTP/1.1\r\nHost: x\r\n\r\n")
        .unwrap_err();
    assert!(matches!(err, VrpnError::BadCookie { .. }), "{err}");
    assert!(matches!(
        s.handle_bytes(&encode_cookie(0)),
        Err(VrpnError::Failed(_))
    ));

    // Absurd length after a good cookie.
    let mut s = established_client();
    let mut bad = vec![0xFFu8; 4];
    bad.extend([0u8; 20]);
    assert!(matches!(
        s.handle_bytes(&bad),
        Err(VrpnError::MessageTooLong { .. })
    ));

    // Length below the header.
    let mut s = established_client();
    assert!(matches!(
        s.handle_bytes(&[0, 0, 0, 8, 0, 0, 0, 0]),
        Err(VrpnError::MessageTooShort { .. })
    ));
}

#[test]
fn reassembly_is_capped() {
    let mut cfg = SessionConfig::client();
    cfg.limits.max_message_len = 1024;
    cfg.limits.reassembly_cap = 2048;
    let mut s = VrpnSession::new(cfg);
    s.handle_bytes(&encode_cookie(0)).unwrap();
    // A message declaring 1000 bytes, delivered slowly: fine up to the cap.
    let msg = vrpn::encode_message(VrpnTime::default(), 0, 0, &[0u8; 976]);
    s.handle_bytes(&msg[..500]).unwrap();
    assert!(matches!(
        s.handle_bytes(&[0u8; 3000]),
        Err(VrpnError::BufferOverflow { .. })
    ));
}

#[test]
fn nan_pose_is_rejected_not_emitted() {
    let mut s = established_client();
    let mut bytes = vrpn::encode_message(
        VrpnTime::default(),
        0,
        system::SENDER_DESCRIPTION,
        &vrpn::encode_description("cf1"),
    );
    bytes.extend(vrpn::encode_message(
        VrpnTime::default(),
        0,
        system::TYPE_DESCRIPTION,
        &vrpn::encode_description(types::POS_QUAT),
    ));
    let bad = PosQuat {
        sensor: 0,
        pos: [f64::NAN, 0.0, 0.0],
        quat: [0.0, 0.0, 0.0, 1.0],
    };
    bytes.extend(vrpn::encode_message(
        VrpnTime::default(),
        0,
        0,
        &bad.encode(),
    ));
    // An undescribed type id is dropped and counted, as VRPN does.
    bytes.extend(vrpn::encode_message(VrpnTime::default(), 0, 9, &[1, 2, 3]));
    s.handle_bytes(&bytes).unwrap();
    let events: Vec<_> = std::iter::from_fn(|| s.poll_event()).collect();
    assert!(matches!(
        events.as_slice(),
        [
            VrpnEvent::RemoteSender(_),
            VrpnEvent::Rejected(VrpnError::NonFinite { .. })
        ]
    ));
    assert_eq!(s.stats().unknown_type, 1);
    // The server side refuses to send one too.
    let mut server = VrpnSession::new(SessionConfig::server(["cf1"]));
    server.handle_bytes(&encode_cookie(0)).unwrap();
    assert!(matches!(
        server.send_pos_quat(VrpnTime::default(), "cf1", bad),
        Err(VrpnError::NonFinite { .. })
    ));
}

#[test]
fn velocity_and_acceleration_are_skipped() {
    let mut s = established_client();
    let mut bytes = Vec::new();
    for (id, name) in [(0, types::VELOCITY), (1, types::ACCELERATION)] {
        bytes.extend(vrpn::encode_message(
            VrpnTime::default(),
            id,
            system::TYPE_DESCRIPTION,
            &vrpn::encode_description(name),
        ));
    }
    bytes.extend(vrpn::encode_message(
        VrpnTime::default(),
        0,
        system::SENDER_DESCRIPTION,
        &vrpn::encode_description("cf1"),
    ));
    bytes.extend(vrpn::encode_message(VrpnTime::default(), 0, 0, &[0u8; 80]));
    bytes.extend(vrpn::encode_message(VrpnTime::default(), 0, 1, &[0u8; 80]));
    s.handle_bytes(&bytes).unwrap();
    assert_eq!(s.stats().skipped, 2);
    assert_eq!(s.stats().updates, 0);
}

#[test]
fn server_answers_ping_with_pong() {
    let mut server = VrpnSession::new(SessionConfig::server(["cf1"]));
    server.handle_bytes(&encode_cookie(0)).unwrap();
    while server.poll_transmit().is_some() {}
    let mut bytes = vrpn::encode_message(
        VrpnTime::default(),
        0,
        system::SENDER_DESCRIPTION,
        &vrpn::encode_description("cf1"),
    );
    bytes.extend(vrpn::encode_message(
        VrpnTime::default(),
        5,
        system::TYPE_DESCRIPTION,
        &vrpn::encode_description(types::PING),
    ));
    bytes.extend(vrpn::encode_message(
        VrpnTime { sec: 3, usec: 4 },
        0,
        5,
        &[],
    ));
    server.handle_bytes(&bytes).unwrap();
    let out: Vec<u8> = std::iter::from_fn(|| server.poll_transmit())
        .flat_map(|t| t.bytes)
        .collect();
    // Expect: the pong type's description, then the pong from sender 0 (cf1).
    let (first, n) = decode_message(&out, 1 << 16).unwrap().unwrap();
    assert_eq!(first.header.type_id, system::TYPE_DESCRIPTION);
    assert_eq!(
        vrpn::decode_description(first.payload, "type", 99).unwrap(),
        types::PONG
    );
    let (pong, _) = decode_message(&out[n..], 1 << 16).unwrap().unwrap();
    assert_eq!(pong.header.sender, 0);
    assert_eq!(pong.header.type_id, first.header.sender);
    assert_eq!(pong.header.time, VrpnTime { sec: 3, usec: 4 });
}
