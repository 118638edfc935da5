use super::*;
use crtp::toc::{Toc, TocEntry, TocInfo, TocName};
use crtp::value::{LogType, ParamKind, ParamType};

const MS: Duration = Duration::from_millis(1);

fn addr(port: u16) -> SocketAddr {
    SocketAddr::from(([127, 0, 0, 1], port))
}

fn core() -> GatewayCore {
    GatewayCore::new(CoreConfig {
        max_clients: 2,
        idle_timeout: Duration::from_secs(2),
    })
}

fn name(s: &str) -> TocName {
    TocName::from(s).unwrap()
}

fn report() -> InitReport {
    let mut log_toc = Toc::new(TocInfo {
        count: 2,
        crc: 0xDEAD_BEEF,
    });
    for (id, g, n, ty) in [
        (0, "pm", "vbat", LogType::F32),
        (1, "stateEstimate", "z", LogType::F32),
    ] {
        log_toc.insert(TocEntry {
            id,
            group: name(g),
            name: name(n),
            ty,
        });
    }
    let mut param_toc = Toc::new(TocInfo {
        count: 3,
        crc: 0x0102_0304,
    });
    for (id, g, n, kind) in [
        (0, "commander", "enHighLevel", ParamKind::U8),
        (1, "hlCommander", "vland", ParamKind::F32),
        (2, "rfw", "ctrlType", ParamKind::U8),
    ] {
        param_toc.insert(TocEntry {
            id,
            group: name(g),
            name: name(n),
            ty: ParamType::plain(kind),
        });
    }
    InitReport {
        protocol_version: 10,
        log_toc,
        param_toc,
        log_toc_cached: true,
        param_toc_cached: true,
        blocks: Vec::new(),
        firmware: None,
        firmware_clock: None,
    }
}

/// cflib's header byte (link bits set) for port and channel.
fn h(port: u8, ch: u8) -> u8 {
    (port << 4) | 0x0C | ch
}

/// A packet of `header` and `n` zero bytes.
fn zeros(header: u8, n: usize) -> Vec<u8> {
    let mut v = vec![header];
    v.resize(n + 1, 0);
    v
}

fn up(c: &mut GatewayCore, now: Duration, from: u16, bytes: &[u8]) -> Uplink {
    c.handle_datagram(now, addr(from), bytes, Some(&report()))
        .expect("taken")
}

/// The request a create of client block `b` becomes, and the vehicle block it maps to.
fn create(c: &mut GatewayCore, from: u16, b: u8) -> (Frame, ReplyKind) {
    match up(c, MS, from, &[h(5, 1), 0x06, b, 0x07, 0x00, 0x00]) {
        Uplink::Request { packet, kind, .. } => (packet, kind),
        u => panic!("{u:?}"),
    }
}

#[test]
fn the_scan_probe_is_answered_and_makes_no_client() {
    let mut c = core();
    let u = up(&mut c, MS, 1, &[0xFF]);
    assert_eq!(u, Uplink::Reply(frame(&[0xF3])));
    assert_eq!(c.clients().count(), 0);
}

#[test]
fn both_tocs_are_answered_from_the_startup_report() {
    let mut c = core();
    // Log GET_INFO_V2: count, crc, then the firmware's block and op limits.
    let u = up(&mut c, MS, 1, &[h(5, 0), 0x03]);
    let Uplink::Reply(r) = u else { panic!("{u:?}") };
    assert_eq!(
        &r[1..],
        &[
            0x03,
            2,
            0,
            0xEF,
            0xBE,
            0xAD,
            0xDE,
            LOG_MAX_BLOCKS,
            LOG_MAX_OPS
        ]
    );
    // Log GET_ITEM_V2 1: type, group\0, name\0.
    let Uplink::Reply(r) = up(&mut c, MS, 1, &[h(5, 0), 0x02, 1, 0]) else {
        panic!()
    };
    let mut want = vec![0x02, 1, 0, 7];
    want.extend_from_slice(b"stateEstimate\0z\0");
    assert_eq!(&r[1..], &want[..]);
    // Past the end: [0x02] alone.
    let Uplink::Reply(r) = up(&mut c, MS, 1, &[h(5, 0), 0x02, 9, 0]) else {
        panic!()
    };
    assert_eq!(&r[1..], &[0x02]);
    // Param GET_INFO_V2 and an item.
    let Uplink::Reply(r) = up(&mut c, MS, 1, &[h(2, 0), 0x03]) else {
        panic!()
    };
    assert_eq!(&r[1..], &[0x03, 3, 0, 0x04, 0x03, 0x02, 0x01]);
    let Uplink::Reply(r) = up(&mut c, MS, 1, &[h(2, 0), 0x02, 0, 0]) else {
        panic!()
    };
    assert_eq!(r[0] >> 4, 2);
    let mut want = vec![0x02, 0, 0, 0x08];
    want.extend_from_slice(b"commander\0enHighLevel\0");
    assert_eq!(&r[1..], &want[..]);
    // Without a report (still connecting): refused, not guessed.
    let u = c
        .handle_datagram(MS, addr(1), &[h(5, 0), 0x03], None)
        .unwrap();
    assert_eq!(u, Uplink::Refused(Refusal::NotReady));
    // TOC v1 is not served.
    assert_eq!(
        up(&mut c, MS, 1, &[h(2, 0), 0x01]),
        Uplink::Refused(Refusal::TocV1)
    );
}

#[test]
fn block_ids_are_renumbered_both_ways_and_each_client_has_its_own() {
    let mut c = core();
    let (p1, k1) = create(&mut c, 1, 0);
    let (p2, k2) = create(&mut c, 2, 0);
    // Both clients call their block 0; the vehicle sees two ids from the gateway's range.
    assert_eq!(p1[1], 0x06);
    assert!(BLOCK_IDS.contains(&p1[2]) && BLOCK_IDS.contains(&p2[2]));
    assert_ne!(p1[2], p2[2]);
    // The variables follow unchanged.
    assert_eq!(&p1[3..], &[0x07, 0x00, 0x00]);
    // The vehicle's reply comes back under the client's id.
    let back = c.handle_reply(addr(1), k1, &[h(5, 1), 0x06, p1[2], 0]);
    assert_eq!(&back[1..], &[0x06, 0, 0]);
    c.handle_reply(addr(2), k2, &[h(5, 1), 0x06, p2[2], 0]);
    // Start V2: renumbered, period kept.
    let Uplink::Request { packet, expect, .. } = up(&mut c, MS, 1, &[h(5, 1), 0x08, 0, 10, 0])
    else {
        panic!()
    };
    assert_eq!(&packet[1..], &[0x08, p1[2], 10, 0]);
    assert_eq!(&expect[..], &[0x08, p1[2]]);
    // Data: each client gets its own block's samples only, under its own id.
    let (to, f) = c.handle_log_data(p2[2], 0x0001_0203, &[9, 9]).unwrap();
    assert_eq!(to, addr(2));
    assert_eq!(&f[1..], &[0, 0x03, 0x02, 0x01, 9, 9]);
    assert_eq!(f[0] >> 4, 5);
    // radiod's own blocks (startup from 1, the API from 0x40) reach no client.
    assert!(c.handle_log_data(1, 0, &[1]).is_none());
    assert!(c.handle_log_data(0x40, 0, &[1]).is_none());
    assert_eq!(c.orphan_log_data, 0);
}

#[test]
fn a_client_touches_only_its_own_blocks() {
    let mut c = core();
    let (p1, k1) = create(&mut c, 1, 3);
    c.handle_reply(addr(1), k1, &[h(5, 1), 0x06, p1[2], 0]);
    // Client 2 has no block 3: start, stop, delete are the firmware's ENOENT, sent nowhere.
    for cmd in [
        &[0x03u8, 3, 1][..],
        &[0x04, 3],
        &[0x02, 3],
        &[0x07, 3, 7, 0, 0],
    ] {
        let mut pkt = vec![h(5, 1)];
        pkt.extend_from_slice(cmd);
        let u = up(&mut c, MS, 2, &pkt);
        assert_eq!(
            u,
            Uplink::Reply(log_control_reply(cmd[0], 3, Errno::Enoent)),
            "{cmd:?}"
        );
    }
    // Its own id again is EEXIST, as the firmware says.
    assert_eq!(
        up(&mut c, MS, 1, &[h(5, 1), 0x06, 3, 7, 0, 0]),
        Uplink::Reply(log_control_reply(0x06, 3, Errno::Eexist))
    );
    // A RESET from client 2 deletes nothing of client 1's.
    let Uplink::Reset { deletes, reply } = up(&mut c, MS, 2, &[h(5, 1), 0x05]) else {
        panic!()
    };
    assert!(deletes.is_empty());
    assert_eq!(&reply[1..], &[0x05, 0, 0]);
    assert!(c.handle_log_data(p1[2], 0, &[1]).is_some());
}

#[test]
fn reset_deletes_the_clients_blocks_and_ids_return_only_when_confirmed() {
    let mut c = core();
    let (p, k) = create(&mut c, 1, 0);
    c.handle_reply(addr(1), k, &[h(5, 1), 0x06, p[2], 0]);
    let Uplink::Reset { deletes, .. } = up(&mut c, MS, 1, &[h(5, 1), 0x05]) else {
        panic!()
    };
    let [Uplink::Request { packet, kind, .. }] = &deletes[..] else {
        panic!("{deletes:?}")
    };
    assert_eq!(&packet[1..], &[0x02, p[2]]);
    // Until the vehicle confirms, the id is not handed out again.
    let (p2, _) = create(&mut c, 1, 0);
    assert_ne!(p2[2], p[2]);
    // Data still on its way for the old block goes nowhere (counted).
    assert!(c.handle_log_data(p[2], 0, &[]).is_none());
    assert_eq!(c.orphan_log_data, 1);
    c.handle_reply(addr(1), *kind, &[h(5, 1), 0x02, p[2], 0]);
    let (p3, _) = create(&mut c, 1, 1);
    assert_eq!(p3[2], p[2]);
}

#[test]
fn a_refused_create_frees_its_id() {
    let mut c = core();
    let (p, k) = create(&mut c, 1, 0);
    let back = c.handle_reply(addr(1), k, &[h(5, 1), 0x06, p[2], 12]);
    assert_eq!(&back[1..], &[0x06, 0, 12]);
    // The client may try block 0 again; it is a new create, not EEXIST.
    let (again, k) = create(&mut c, 1, 0);
    assert_eq!(again[2], p[2]);
    c.handle_request_failed(addr(1), k);
    assert!(matches!(
        up(&mut c, MS, 1, &[h(5, 1), 0x03, 0, 1]),
        Uplink::Reply(_)
    ));
}

#[test]
fn moving_packets_need_the_lease_and_one_driver_at_a_time() {
    let mut c = core();
    // An HLC takeoff from client 1: the lease is to be taken.
    let takeoff = [h(8, 0), 0x07, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0];
    let u = up(&mut c, MS, 1, &takeoff);
    assert!(matches!(
        u,
        Uplink::Control {
            lease: LeaseNeed::Acquire,
            ..
        }
    ));
    c.lease_taken(addr(1));
    let mut commander = zeros(h(3, 0), 14);
    commander[13] = 0x30; // thrust 0x3000
    let mut generic = zeros(h(7, 0), 2);
    generic[1] = 1; // a velocity setpoint, not the stop (type 0)
    let ext_pos = zeros(h(6, 0), 12);
    for pkt in [&takeoff[..], &commander, &generic, &ext_pos] {
        assert!(
            matches!(
                up(&mut c, MS, 1, pkt),
                Uplink::Control {
                    lease: LeaseNeed::Held,
                    ..
                }
            ),
            "{pkt:02x?}"
        );
        assert_eq!(
            up(&mut c, MS, 2, pkt),
            Uplink::Refused(Refusal::OtherDriver)
        );
    }
    // The emergency stop works for anyone, both forms.
    assert_eq!(up(&mut c, MS, 2, &[h(6, 1), 0x03]), Uplink::EmergencyStop);
    assert_eq!(up(&mut c, MS, 2, &[h(9, 1), 0x03]), Uplink::EmergencyStop);
    // Log, param and console need no lease, from anyone.
    assert!(matches!(
        up(&mut c, MS, 2, &[h(2, 1), 0, 0]),
        Uplink::Request { .. }
    ));
    assert!(matches!(
        up(&mut c, MS, 2, &[h(2, 2), 1, 0, 0, 0, 0x80, 0x3E]),
        Uplink::Request { .. }
    ));
    // radiod's ports are never the client's.
    assert_eq!(
        up(&mut c, MS, 1, &zeros(h(12, 1), 9)),
        Uplink::Refused(Refusal::RadiodPort(12))
    );
    c.lease_lost();
    assert!(matches!(
        up(&mut c, MS, 2, &takeoff),
        Uplink::Control {
            lease: LeaseNeed::Acquire,
            ..
        }
    ));
}

#[test]
fn clients_are_bounded_and_forgotten_when_silent() {
    let mut c = core();
    let (p, k) = create(&mut c, 1, 0);
    c.handle_reply(addr(1), k, &[h(5, 1), 0x06, p[2], 0]);
    up(&mut c, MS, 2, &[h(15, 0), 1, 2, 3]);
    c.lease_taken(addr(1));
    // A third client is refused while two are served.
    assert_eq!(
        c.handle_datagram(MS, addr(3), &[h(15, 0)], None),
        Err(Rejected::TooManyClients(2))
    );
    assert_eq!(c.rejected, 1);
    assert_eq!(c.poll_timeout(), Some(MS + Duration::from_secs(2)));
    // Client 2 keeps pinging; client 1 goes quiet.
    up(&mut c, Duration::from_millis(1500), 2, &[h(15, 0), 1]);
    assert!(c.poll_idle(Duration::from_millis(1999)).is_empty());
    let gone = c.poll_idle(Duration::from_millis(2001));
    let [g] = &gone[..] else { panic!("{gone:?}") };
    assert_eq!(g.addr, addr(1));
    assert!(g.was_driver);
    assert_eq!(g.deletes.len(), 1);
    assert_eq!(c.driver(), None);
    assert_eq!(c.clients().collect::<Vec<_>>(), [addr(2)]);
    // Now there is room.
    assert!(c.handle_datagram(MS, addr(3), &[h(15, 0)], None).is_ok());
}

#[test]
fn notices_are_rate_limited_per_client() {
    let mut c = core();
    up(&mut c, MS, 1, &[h(15, 0)]);
    assert!(c.take_notice(MS, addr(1)));
    assert!(!c.take_notice(Duration::from_millis(500), addr(1)));
    assert!(c.take_notice(Duration::from_millis(1001), addr(1)));
    assert!(!c.take_notice(MS, addr(9)));
}

#[test]
fn console_lines_split_into_30_byte_packets() {
    let line = "x".repeat(40);
    let p = console_packets(&line);
    assert_eq!(p.len(), 2);
    assert_eq!(p[0].len(), 31);
    assert_eq!(p[0][0] >> 4, 0);
    assert_eq!(&p[1][1..], b"xxxxxxxxxx\n");
}

#[test]
fn junk_never_panics() {
    let mut c = core();
    let r = report();
    // Every one- and two-byte packet, and a long one.
    for a in 0..=255u8 {
        for b in [None, Some(0u8), Some(3), Some(0xFF)] {
            let mut v = vec![a];
            v.extend(b);
            let _ = c.handle_datagram(MS, addr(1), &v, Some(&r));
        }
        let _ = c.handle_datagram(MS, addr(1), &[a; 40], Some(&r));
    }
    assert!(c.handle_datagram(MS, addr(1), &[], None).is_ok());
}

/// What the session is told of a driver's packets: cflib's own high-level commander packets
/// (the bytes `cflib.crazyflie.high_level_commander` 0.1.34 packs: takeoff2 `<BBff?f`,
/// land2 `<BBff?f`, go_to2 `<BBBBfffff`).
#[test]
fn a_drivers_packets_tell_the_session_what_they_ask_for() {
    let hl = h(8, 0);
    let f = |v: f32| v.to_le_bytes();
    let mut takeoff = vec![hl, 7, 0];
    takeoff.extend(f(0.5));
    takeoff.extend(f(0.0));
    takeoff.push(1);
    takeoff.extend(f(2.0));
    assert_eq!(
        pilot_intent(&takeoff, 0.0),
        Some(PilotIntent::Takeoff { height_m: 0.5 })
    );
    let mut land = takeoff.clone();
    land[1] = 8;
    land[3..7].copy_from_slice(&f(0.0));
    assert_eq!(pilot_intent(&land, 0.5), Some(PilotIntent::Land));
    let mut go_to = vec![hl, 12, 0, 1, 0];
    for v in [0.3, 0.0, 0.0, 0.0, 2.0] {
        go_to.extend(f(v));
    }
    assert_eq!(pilot_intent(&go_to, 0.5), Some(PilotIntent::Move));
    // The high-level STOP, cflib's link-closing zero setpoint and arming move nothing here.
    assert_eq!(pilot_intent(&[hl, 3, 0], 0.5), None);
    assert_eq!(pilot_intent(&zeros(h(3, 0), 14), 0.5), None);
    assert_eq!(pilot_intent(&[h(9, 1), 0x01, 1], 0.5), None);
    assert_eq!(pilot_intent(&[], 0.5), None);
}

/// Issue 16: a client cannot change the params radiod configures and flies by. A write is
/// answered with the value the vehicle still has (a read stands in for it), so cflib's
/// `set_value` returns and its copy is the vehicle's; set-by-name and persistence get
/// `EACCES`. Other params are written as before.
#[test]
fn params_radiod_owns_are_not_written() {
    assert!(is_radiod_param("rfw", "ctrlType"));
    assert!(is_radiod_param("comp", "rate"));
    assert!(is_radiod_param("pid_z", "kp"));
    assert!(is_radiod_param("stabilizer", "controller"));
    assert!(is_radiod_param("commander", "enHighLevel"));
    assert!(!is_radiod_param("hlCommander", "vland"));
    assert!(!is_radiod_param("rfw", "hoverThrustX"));
    assert!(!is_radiod_param("stabilizer", "controllerX"));
    let mut c = core();
    for (id, full) in [(0u8, "commander.enHighLevel"), (2, "rfw.ctrlType")] {
        let u = up(&mut c, MS, 1, &[h(2, 2), id, 0, 0]);
        let Uplink::ParamRefused { then, name } = u else {
            panic!("{u:?}")
        };
        assert_eq!(name, full);
        let Uplink::Request {
            packet,
            expect,
            kind,
        } = *then
        else {
            panic!()
        };
        assert_eq!(packet[0], Header::new(Port::PARAM, Channel::C1).to_byte());
        assert_eq!(&packet[1..], &[id, 0], "a read of the same id");
        assert_eq!(&expect[..], &[id, 0]);
        assert_eq!(kind, ReplyKind::ReadAsWrite);
        // The read's reply [id, status 0, value] answers the write as [id, value].
        let reply = c.handle_reply(addr(1), kind, &[h(2, 1), id, 0, 0, 1]);
        assert_eq!(reply[0] >> 4, 2);
        assert_eq!(
            reply[0] & 0x03,
            2,
            "on the write channel, where cflib waits"
        );
        assert_eq!(&reply[1..], &[id, 0, 1]);
    }
    // Set by name: EACCES, names echoed.
    let mut by_name = vec![h(2, 3), 0x00];
    by_name.extend_from_slice(b"rfw\0thrustCtrl\0");
    by_name.extend_from_slice(&[0x08, 0]);
    let Uplink::ParamRefused { then, name } = up(&mut c, MS, 1, &by_name) else {
        panic!()
    };
    assert_eq!(name, "rfw.thrustCtrl");
    let Uplink::Reply(r) = *then else { panic!() };
    let mut want = vec![0x00];
    want.extend_from_slice(b"rfw\0thrustCtrl\0");
    want.push(Errno::Eacces.code());
    assert_eq!(&r[1..], &want[..]);
    // Persistent store of one: EACCES.
    let Uplink::ParamRefused { then, .. } = up(&mut c, MS, 1, &[h(2, 3), 0x03, 2, 0]) else {
        panic!()
    };
    assert_eq!(*then, Uplink::Reply(frame(&[h(2, 3), 0x03, 2, 0, 13])));
    // Others go to the vehicle.
    let mut other = vec![h(2, 3), 0x00];
    other.extend_from_slice(b"hlCommander\0vland\0");
    other.extend_from_slice(&[0x06, 0, 0, 0x80, 0x3E]);
    assert!(matches!(up(&mut c, MS, 1, &other), Uplink::Request { .. }));
    assert!(matches!(
        up(&mut c, MS, 1, &[h(2, 2), 1, 0, 0, 0, 0x80, 0x3E]),
        Uplink::Request {
            kind: ReplyKind::AsIs,
            ..
        }
    ));
    // Before the TOC is known, nothing is written.
    assert_eq!(
        c.handle_datagram(MS, addr(1), &[h(2, 2), 1, 0, 0, 0, 0x80, 0x3E], None)
            .unwrap(),
        Uplink::Refused(Refusal::NotReady)
    );
}
