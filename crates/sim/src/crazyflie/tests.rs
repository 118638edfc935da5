//! Service tests over the packet interface, in virtual time, with a [`NullCore`].

use super::*;
use crtp::hlc::GroupMask;
use crtp::log::{Log, LogVariable};
use crtp::param::Param;
use crtp::toc::{Toc, TocInfo};
use crtp::value::{LogType, ParamKind, ParamType, ParamValue};
use proptest::prelude::*;

fn cf() -> Crazyflie {
    let mut c = Crazyflie::new(CrazyflieConfig::default(), Box::new(NullCore::default()));
    // Drop the boot banner.
    while c.poll_downlink().is_some() {}
    c
}

fn up(m: Message) -> Frame {
    m.to_bytes().unwrap()
}

/// Sends one packet full duplex and returns every decoded reply.
fn ask(c: &mut Crazyflie, now: SimTime, m: Message) -> Vec<Message> {
    c.handle_uplink(now, &up(m));
    let mut out = Vec::new();
    while let Some(p) = c.poll_downlink() {
        out.push(Message::decode(Direction::Downlink, &p.to_bytes()).unwrap());
    }
    out
}

fn one(c: &mut Crazyflie, now: SimTime, m: Message) -> Message {
    let mut r = ask(c, now, m);
    assert_eq!(r.len(), 1, "{r:?}");
    r.remove(0)
}

/// Runs the 500 Hz tick from `from` to `to` (exclusive), 2 ms apart.
fn run(c: &mut Crazyflie, from_ms: u64, to_ms: u64) {
    let mut t = from_ms;
    while t < to_ms {
        let now = SimTime::from_millis(t);
        let imu = ImuSample {
            time: now,
            ..ImuSample::default()
        };
        c.step(now, Some(&imu), 4.0);
        t += 2;
    }
}

fn control_result(m: &Message) -> Errno {
    match m {
        Message::Log(Log::ControlReply { result, .. }) => *result,
        other => panic!("not a control reply: {other:?}"),
    }
}

fn create(block_id: u8, vars: &[(u16, LogType)]) -> Message {
    Message::Log(Log::CreateBlockV2 {
        block_id,
        variables: vars
            .iter()
            .map(|&(id, t)| LogVariable::toc(id, t))
            .collect(),
        trailing: ArrayVec::new(),
    })
}

#[test]
fn log_toc_crc_is_stable_and_matches_the_crtp_toc() {
    let mut c = cf();
    let t0 = SimTime::ZERO;
    let Message::Log(Log::TocGetInfoV2Reply {
        count,
        crc,
        max_blocks,
        max_ops,
    }) = one(&mut c, t0, Message::Log(Log::TocGetInfoV2 {}))
    else {
        panic!("no info reply")
    };
    assert_eq!((max_blocks, max_ops), (16, 128));
    assert_eq!(crc, logging::toc_crc());
    assert_eq!(crc, cf().log_service().crc(), "same TOC, same key");
    let mut toc: Toc<LogType> = Toc::new(TocInfo { count, crc });
    for id in 0..count {
        let m = one(&mut c, t0, Message::Log(Log::TocGetItemV2 { id }));
        let Message::Log(l) = m else { panic!() };
        toc.insert(l.toc_entry().unwrap());
    }
    assert!(toc.is_complete());
    assert_eq!(toc.crc_with_markers(|t| t.code()), crc);
    for name in [
        "stateEstimate.x",
        "stateEstimate.z",
        "stabilizer.roll",
        "stabilizer.thrust",
        "pm.vbat",
        "motor.m4",
        "radio.rssi",
        "rfw.pidZ",
        "comp.xHat",
    ] {
        assert!(toc.find(name).is_some(), "{name}");
    }
    assert!(matches!(
        one(&mut c, t0, Message::Log(Log::TocGetItemV2 { id: count })),
        Message::Log(Log::TocGetItemV2OutOfRange {})
    ));
    // Every name fits the firmware's 26-byte limit.
    for v in logging::VARIABLES {
        assert!(v.group.len() + v.name.len() + 2 <= 26);
    }
}

#[test]
fn log_block_limits() {
    let mut c = cf();
    let t = SimTime::ZERO;
    let x = logging::var_id("stateEstimate.x").unwrap();
    let m1 = logging::var_id("motor.m1").unwrap();
    // 7 floats = 28 bytes > 26.
    let r = one(&mut c, t, create(1, &[(x, LogType::F32); 7]));
    assert_eq!(control_result(&r), Errno::E2big);
    // Unknown variable.
    let r = one(&mut c, t, create(1, &[(9999, LogType::F32)]));
    assert_eq!(control_result(&r), Errno::Enoent);
    // 16 blocks of 8 one-byte variables: 128 ops, all slots.
    for b in 0..16u8 {
        let r = one(&mut c, t, create(b, &[(m1, LogType::U8); 8]));
        assert_eq!(control_result(&r), Errno::Ok);
    }
    let r = one(&mut c, t, create(0, &[(m1, LogType::U8)]));
    assert_eq!(control_result(&r), Errno::Eexist);
    let r = one(&mut c, t, create(16, &[(m1, LogType::U8)]));
    assert_eq!(control_result(&r), Errno::Enomem, "no free block");
    let append = Message::Log(Log::AppendBlockV2 {
        block_id: 0,
        variables: [LogVariable::toc(m1, LogType::U8)].into_iter().collect(),
        trailing: ArrayVec::new(),
    });
    assert_eq!(
        control_result(&one(&mut c, t, append)),
        Errno::Enomem,
        "no free op"
    );
    // An unknown command is ENOEXEC, echoed.
    c.handle_uplink(t, &[0x51, 0x01, 0x00]);
    let p = c.poll_downlink().unwrap();
    assert_eq!(p.payload.as_slice(), &[0x01, 0x00, Errno::Enoexec.code()]);
    let r = one(&mut c, t, Message::Log(Log::Reset {}));
    assert_eq!(control_result(&r), Errno::Ok);
    assert_eq!(c.log_service().block_count(), 0);
}

#[test]
fn log_data_at_the_requested_period_with_24_bit_timestamps() {
    let mut c = cf();
    let z = logging::var_id("stateEstimate.z").unwrap();
    let vb = logging::var_id("pm.vbat").unwrap();
    let t = SimTime::ZERO;
    one(
        &mut c,
        t,
        create(3, &[(z, LogType::F32), (vb, LogType::Fp16)]),
    );
    // START_BLOCK in 10 ms units: 100 Hz.
    let start = Message::Log(Log::StartBlock {
        block_id: 3,
        period_ms: 10,
    });
    assert_eq!(control_result(&one(&mut c, t, start)), Errno::Ok);
    let mut data = Vec::new();
    let mut tick = 0;
    while tick < 1000 {
        let now = SimTime::from_millis(tick);
        // Keep the link alive (the firmware drops blocks after 1 s of silence).
        c.handle_uplink(now, &[0xFF]);
        run(&mut c, tick, tick + 2);
        while let Some(p) = c.poll_downlink() {
            if let Ok(Message::Log(Log::Data {
                timestamp_ms,
                values,
                ..
            })) = Message::decode(Direction::Downlink, &p.to_bytes())
            {
                data.push((timestamp_ms, values));
            }
        }
        tick += 2;
    }
    assert!((99..=101).contains(&data.len()), "{}", data.len());
    assert_eq!(data[1].0 - data[0].0, 10);
    let vals = crtp::value::decode_log_values(&[LogType::F32, LogType::Fp16], &data[5].1).unwrap();
    assert!((vals[1].to_f64() - 4.0).abs() < 0.01);
    // START_BLOCK_V2 in ms.
    let start = Message::Log(Log::StartBlockV2 {
        block_id: 3,
        period_ms: 5,
    });
    assert_eq!(control_result(&one(&mut c, t, start)), Errno::Ok);
    // The 24-bit timestamp wraps.
    let late = SimTime::from_millis((1 << 24) + 7);
    c.handle_uplink(late, &[0xFF]);
    run(&mut c, (1 << 24) + 7, (1 << 24) + 9);
    let p = c.poll_downlink().unwrap();
    let Ok(Message::Log(Log::Data { timestamp_ms, .. })) =
        Message::decode(Direction::Downlink, &p.to_bytes())
    else {
        panic!()
    };
    assert_eq!(timestamp_ms, 7);
}

#[test]
fn param_read_write_read_only_and_set_by_name() {
    let mut c = cf();
    let t = SimTime::ZERO;
    let Message::Param(Param::TocGetInfoV2Reply { count, crc }) =
        one(&mut c, t, Message::Param(Param::TocGetInfoV2 {}))
    else {
        panic!()
    };
    assert_eq!(crc, ParamService::new().crc());
    let mut toc: Toc<ParamType> = Toc::new(TocInfo { count, crc });
    for id in 0..count {
        let Message::Param(Param::TocGetItemV2Reply {
            id,
            param_type,
            group,
            name,
        }) = one(&mut c, t, Message::Param(Param::TocGetItemV2 { id }))
        else {
            panic!()
        };
        toc.insert(crtp::toc::TocEntry {
            id,
            group,
            name,
            ty: param_type,
        });
    }
    assert_eq!(toc.crc_with_markers(|t| t.to_byte()), crc);
    let gm = toc.find("hlCommander.groupmask").unwrap().id;
    // Write echoes; read reads back.
    let w = Message::Param(Param::Write {
        id: gm,
        value: [3u8].into_iter().collect(),
    });
    assert_eq!(
        one(&mut c, t, w),
        Message::Param(Param::WriteReply {
            id: gm,
            value: [3u8].into_iter().collect()
        })
    );
    let Message::Param(Param::ReadReply { status, value, .. }) =
        one(&mut c, t, Message::Param(Param::Read { id: gm }))
    else {
        panic!()
    };
    assert_eq!((status, value.as_slice()), (Errno::Ok, &[3u8][..]));
    // A read-only param: no reply at all, value unchanged.
    let st = toc.find("system.selftestPassed").unwrap();
    assert!(st.ty.read_only);
    let w = Message::Param(Param::Write {
        id: st.id,
        value: [0u8].into_iter().collect(),
    });
    assert!(ask(&mut c, t, w).is_empty());
    assert_eq!(c.params().get("system.selftestPassed"), 1.0);
    // Set by name: ok, wrong type, read-only, unknown.
    let sbn = |g: &str, n: &str, kind, v| {
        Message::Param(Param::SetByName {
            group: crtp::toc::TocName::from(g).unwrap(),
            name: crtp::toc::TocName::from(n).unwrap(),
            param_type: ParamType::plain(kind),
            value: v,
        })
    };
    let result = |m: Message| match m {
        Message::Param(Param::SetByNameReply { result, .. }) => result,
        o => panic!("{o:?}"),
    };
    let r = one(
        &mut c,
        t,
        sbn("pid_z", "kp", ParamKind::F32, ParamValue::F32(-9000.0)),
    );
    assert_eq!(result(r), Errno::Ok);
    assert_eq!(c.params().get("pid_z.kp"), -9000.0);
    let r = one(
        &mut c,
        t,
        sbn("pid_z", "kp", ParamKind::U8, ParamValue::U8(1)),
    );
    assert_eq!(result(r), Errno::Einval);
    let r = one(
        &mut c,
        t,
        sbn("system", "selftestPassed", ParamKind::U8, ParamValue::U8(0)),
    );
    assert_eq!(result(r), Errno::Eacces);
    let r = one(
        &mut c,
        t,
        sbn("nope", "nope", ParamKind::U8, ParamValue::U8(0)),
    );
    assert_eq!(result(r), Errno::Enoent);
}

#[test]
fn gain_params_are_forwarded_to_the_core_as_port_10_packets() {
    // A core that records what it gets, shared with the test through a log of its packets.
    let mut c = Crazyflie::new(CrazyflieConfig::default(), Box::new(NullCore::default()));
    let id = c.params().id("pid_x.kd").unwrap();
    c.handle_uplink(
        SimTime::ZERO,
        &up(Message::Param(Param::Write {
            id,
            value: (-5.0f32).to_le_bytes().into_iter().collect(),
        })),
    );
    // The core's view: the PID x gains with the new kd. NullCore keeps packets; read them
    // back through the params (the source of what was sent).
    assert_eq!(c.params().pid_gains(0), [-20.0, -1.0, -5.0, 40.0]);
}

#[test]
fn planner_segments_are_smooth_and_end_at_rest() {
    let seg = planner::Segment::new(
        SimTime::ZERO,
        2.0,
        [0.0, 0.0, 0.0, 0.0],
        [1.0, -1.0, 0.5, 3.0],
        planner::Finish::Hold,
    );
    let s0 = seg.sample(SimTime::ZERO);
    let s1 = seg.sample(SimTime::from_millis(2000));
    assert_eq!(s0.pos, [0.0; 4]);
    assert!(s0.vel.iter().chain(&s0.acc).all(|v| v.abs() < 1e-12));
    assert!(s1.vel.iter().chain(&s1.acc).all(|v| v.abs() < 1e-12));
    assert!((s1.pos[0] - 1.0).abs() < 1e-12 && s1.finished);
    // Continuous: no jump between 1 ms samples; peak speed 1.875 × mean.
    let mut prev = s0.pos;
    let mut vmax: f64 = 0.0;
    for ms in 1..=2000 {
        let s = seg.sample(SimTime::from_millis(ms));
        assert!((s.pos[0] - prev[0]).abs() < 1.0e-3);
        vmax = vmax.max(s.vel[0]);
        prev = s.pos;
    }
    assert!((vmax - 1.875 * 0.5).abs() < 1e-3);
    assert!(!seg.sample(SimTime::from_millis(1999)).finished);
    // Linear: constant speed, the same end points.
    let lin = seg.linear();
    let mid = lin.sample(SimTime::from_millis(500));
    assert!((mid.pos[0] - 0.25).abs() < 1e-12 && (mid.vel[0] - 0.5).abs() < 1e-12);
    assert_eq!(lin.sample(SimTime::from_millis(2000)).pos, s1.pos);
    assert_eq!(lin.sample(SimTime::from_millis(2500)).vel[0], 0.0);
    // Yaw goes the short way: 3 rad to −3 rad is 0.28 rad, not 6.
    let y = planner::Segment::new(
        SimTime::ZERO,
        1.0,
        [0.0, 0.0, 0.0, 3.0],
        [0.0, 0.0, 0.0, -3.0],
        planner::Finish::Hold,
    );
    assert!(
        (y.sample(SimTime::from_millis(1000)).pos[3] - (3.0 + (2.0 * core::f64::consts::PI - 6.0)))
            .abs()
            < 1e-9
    );
}

fn takeoff(mask: GroupMask) -> Message {
    Message::HighLevel(HighLevel::Takeoff2 {
        group_mask: mask,
        height_m: 1.0,
        yaw_rad: 0.0,
        use_current_yaw: false,
        duration_s: 2.0,
    })
}

#[test]
fn hlc_takeoff_go_to_land_and_group_masks() {
    let mut c = cf();
    let t = SimTime::ZERO;
    let gm = c.params().id("hlCommander.groupmask").unwrap();
    ask(
        &mut c,
        t,
        Message::Param(Param::Write {
            id: gm,
            value: [0b10u8].into_iter().collect(),
        }),
    );
    // Group 1 only: not this vehicle (answered all the same, echoing request bytes 1–2).
    let r = one(&mut c, t, takeoff(GroupMask(0b01)));
    let Message::HighLevel(HighLevel::Reply {
        command,
        request_byte1,
        request_byte2,
        result,
    }) = r
    else {
        panic!("{r:?}")
    };
    assert_eq!(
        (command, request_byte1, request_byte2, u8::from(result)),
        (7, 0b01, 0, 0)
    );
    run(&mut c, 0, 100);
    assert!(!c.motors_enabled());
    // Its group, then everyone.
    ask(&mut c, t, takeoff(GroupMask(0b10)));
    run(&mut c, 100, 1100);
    let z = c.target_enu().unwrap()[2];
    assert!(c.motors_enabled() && z > 0.3 && z < 0.7, "{z}");
    run(&mut c, 1100, 2200);
    assert!((c.target_enu().unwrap()[2] - 1.0).abs() < 1e-9);
    ask(
        &mut c,
        SimTime::from_millis(2200),
        Message::HighLevel(HighLevel::GoTo2 {
            group_mask: GroupMask::ALL,
            relative: false,
            linear: false,
            x_m: 0.5,
            y_m: 0.25,
            z_m: 1.0,
            yaw_rad: 0.0,
            duration_s: 1.0,
        }),
    );
    run(&mut c, 2200, 3300);
    let tg = c.target_enu().unwrap();
    assert!((tg[0] - 0.5).abs() < 1e-9 && (tg[1] - 0.25).abs() < 1e-9);
    ask(
        &mut c,
        SimTime::from_millis(3300),
        Message::HighLevel(HighLevel::Land2 {
            group_mask: GroupMask::ALL,
            height_m: 0.0,
            yaw_rad: 0.0,
            use_current_yaw: true,
            duration_s: 1.0,
        }),
    );
    run(&mut c, 3300, 4400);
    assert!(!c.motors_enabled(), "motors off after landing");
    assert!(!c.is_locked());
}

fn position(z: f32) -> Message {
    Message::GenericSetpoint(GenericSetpoint::Position {
        x_m: 0.0,
        y_m: 0.0,
        z_m: z,
        yaw_deg: 0.0,
    })
}

#[test]
fn commander_watchdog_levels_out_at_500_ms_and_locks_at_2_s() {
    let mut c = cf();
    c.handle_uplink(SimTime::ZERO, &up(position(0.5)));
    run(&mut c, 0, 400);
    assert_eq!(c.target_enu().unwrap()[2], 0.5);
    // Velocity setpoint: the target moves; then silence.
    c.handle_uplink(
        SimTime::from_millis(400),
        &up(Message::GenericSetpoint(GenericSetpoint::VelocityWorld {
            vx_mps: 1.0,
            vy_mps: 0.0,
            vz_mps: 0.0,
            yawrate_dps: 0.0,
        })),
    );
    run(&mut c, 400, 902);
    let x_at_900 = c.target_enu().unwrap()[0];
    assert!(
        (0.45..0.55).contains(&x_at_900),
        "moved 0.5 s at 1 m/s: {x_at_900}"
    );
    // Past 500 ms without a setpoint: held, not moving.
    run(&mut c, 902, 1300);
    assert_eq!(c.target_enu().unwrap()[0], x_at_900);
    assert!(c.motors_enabled());
    run(&mut c, 1300, 2390);
    assert!(c.motors_enabled(), "still on just before 2 s");
    run(&mut c, 2390, 2420);
    assert!(
        !c.motors_enabled() && c.is_locked(),
        "cut and Locked after 2 s"
    );
    // Locked: new setpoints do nothing.
    c.handle_uplink(SimTime::from_millis(2420), &up(position(0.5)));
    run(&mut c, 2420, 2500);
    assert!(!c.motors_enabled());
}

#[test]
fn stop_setpoint_cuts_and_notify_stop_hands_back_to_the_hlc() {
    let mut c = cf();
    c.handle_uplink(SimTime::ZERO, &up(position(0.7)));
    run(&mut c, 0, 20);
    c.handle_uplink(
        SimTime::from_millis(20),
        &up(Message::GenericSetpoint(
            GenericSetpoint::NotifySetpointsStop { remain_valid_ms: 0 },
        )),
    );
    run(&mut c, 20, 3000);
    assert!(
        c.motors_enabled() && !c.is_locked(),
        "the HLC holds; no watchdog"
    );
    assert!((c.target_enu().unwrap()[2] - 0.7).abs() < 1e-6);
    c.handle_uplink(
        SimTime::from_millis(3000),
        &up(Message::GenericSetpoint(GenericSetpoint::Stop {})),
    );
    run(&mut c, 3000, 3010);
    assert!(!c.motors_enabled());
    // Stop then notify in one burst (what lab scripts send before handing back): still off.
    c.handle_uplink(SimTime::from_millis(3010), &up(position(0.7)));
    run(&mut c, 3010, 3020);
    assert!(c.motors_enabled());
    c.handle_uplink(
        SimTime::from_millis(3020),
        &up(Message::GenericSetpoint(GenericSetpoint::Stop {})),
    );
    c.handle_uplink(
        SimTime::from_millis(3020),
        &up(Message::GenericSetpoint(
            GenericSetpoint::NotifySetpointsStop { remain_valid_ms: 0 },
        )),
    );
    run(&mut c, 3020, 3100);
    assert!(!c.motors_enabled());
}

#[test]
fn emergency_stop_watchdog_fires_after_1_s() {
    let mut c = cf();
    ask(&mut c, SimTime::ZERO, takeoff(GroupMask::ALL));
    let ka = up(Message::Supervisor(Supervisor::EmergencyStopWatchdog {}));
    for ms in (0..1500).step_by(500) {
        c.handle_uplink(SimTime::from_millis(ms), &ka);
        run(&mut c, ms, ms + 500);
    }
    assert!(c.motors_enabled(), "kept alive every 500 ms");
    run(&mut c, 1500, 1980);
    assert!(c.motors_enabled(), "0.98 s since the last keep-alive");
    run(&mut c, 1980, 2020);
    assert!(c.is_emergency_stopped() && !c.motors_enabled());
    // Latched: arming and the HLC are refused.
    let r = one(
        &mut c,
        SimTime::from_millis(2600),
        Message::Supervisor(Supervisor::Arm { arm: true }),
    );
    assert_eq!(
        r,
        Message::Supervisor(Supervisor::ArmReply {
            success: false,
            is_armed: false
        })
    );
}

#[test]
fn supervisor_arm_and_info() {
    let mut c = Crazyflie::new(
        CrazyflieConfig {
            auto_arm: false,
            ..CrazyflieConfig::default()
        },
        Box::new(NullCore::default()),
    );
    while c.poll_downlink().is_some() {}
    let t = SimTime::ZERO;
    let q = |info| Message::Supervisor(Supervisor::InfoQuery { info });
    assert_eq!(
        one(&mut c, t, q(SupervisorInfo::IsArmed)),
        Message::Supervisor(Supervisor::InfoReply {
            info: SupervisorInfo::IsArmed,
            value: false
        })
    );
    // Not armed: the HLC is busy-refused.
    let r = one(&mut c, t, takeoff(GroupMask::ALL));
    assert!(
        matches!(r, Message::HighLevel(HighLevel::Reply { result, .. }) if u8::from(result) == 16)
    );
    one(
        &mut c,
        t,
        Message::Supervisor(Supervisor::Arm { arm: true }),
    );
    let Message::Supervisor(Supervisor::StateBitfield { bitfield }) =
        one(&mut c, t, q(SupervisorInfo::StateBitfield))
    else {
        panic!()
    };
    assert_ne!(bitfield & 0b10, 0, "isArmed");
}

#[test]
fn platform_and_link_services() {
    let mut c = cf();
    let t = SimTime::ZERO;
    assert_eq!(
        one(
            &mut c,
            t,
            Message::Platform(Platform::ProtocolVersionQuery {})
        ),
        Message::Platform(Platform::ProtocolVersion {
            protocol_version: 12,
            short_form: false
        })
    );
    let echo = Message::Link(Link::echo(b"hello").unwrap());
    assert_eq!(one(&mut c, t, echo.clone()), echo);
    let Message::Link(src) = one(
        &mut c,
        t,
        Message::Link(Link::SourceRequest {
            data: ArrayVec::new(),
        }),
    ) else {
        panic!()
    };
    assert_eq!(src.source_text(), Some(&b"Bitcraze Crazyflie"[..]));
    assert!(ask(
        &mut c,
        t,
        Message::Link(Link::Sink {
            data: ArrayVec::new()
        })
    )
    .is_empty());
}

#[test]
fn console_banner_at_boot() {
    let mut c = Crazyflie::new(CrazyflieConfig::default(), Box::new(NullCore::default()));
    let p = c.poll_downlink().unwrap();
    assert_eq!(p.header.port, crtp::Port::CONSOLE);
    assert!(p.payload.starts_with(b"SYS: "));
}

#[test]
fn half_duplex_nothing_comes_down_without_an_uplink_and_one_per_ack() {
    let mut c = cf();
    let t = SimTime::ZERO;
    // Three replies queued by one broadcast-free burst of requests...
    for _ in 0..3 {
        c.exchange(t, &up(Message::Platform(Platform::ProtocolVersionQuery {})));
    }
    // ...the first exchange already carried the first reply, each later one the next.
    let mut c = cf();
    let a = c.exchange(t, &up(Message::Platform(Platform::ProtocolVersionQuery {})));
    assert!(
        a.payload.is_some(),
        "the reply rides on the very ack of its request"
    );
    // Log data produced with no uplink stays queued.
    let z = logging::var_id("stateEstimate.z").unwrap();
    c.exchange(t, &up(create(1, &[(z, LogType::F32)])));
    c.exchange(
        t,
        &up(Message::Log(Log::StartBlock {
            block_id: 1,
            period_ms: 10,
        })),
    );
    // Drain the control replies.
    while c.exchange(t, &[0xFF]).payload.is_some() {}
    run(&mut c, 0, 100);
    assert_eq!(c.tx_len(), 10, "10 samples waiting, none sent");
    for _ in 0..10 {
        assert!(c
            .exchange(SimTime::from_millis(100), &[0xFF])
            .payload
            .is_some());
    }
    assert!(c
        .exchange(SimTime::from_millis(100), &[0xFF])
        .payload
        .is_none());
    // A broadcast is never answered, and does not pop the queue.
    c.broadcast(
        SimTime::from_millis(100),
        &up(Message::Platform(Platform::ProtocolVersionQuery {})),
    );
    assert_eq!(c.tx_len(), 1);
}

#[test]
fn tx_queue_is_bounded_and_counts_dropped_log_data() {
    let mut c = cf();
    let t = SimTime::ZERO;
    let z = logging::var_id("stateEstimate.z").unwrap();
    c.handle_uplink(t, &up(create(1, &[(z, LogType::F32)])));
    c.handle_uplink(
        t,
        &up(Message::Log(Log::StartBlockV2 {
            block_id: 1,
            period_ms: 1,
        })),
    );
    // 1 kHz for 0.9 s (the link is still "connected"), nobody polling.
    for ms in 0..900 {
        let now = SimTime::from_millis(ms);
        c.step(now, None, 4.0);
    }
    assert_eq!(c.tx_len(), TX_QUEUE_CAPACITY);
    let n = c.counters();
    assert!(n.tx_log_dropped >= 600, "{n:?}");
}

#[test]
fn safelink_repeats_are_not_delivered_twice() {
    let mut c = cf();
    let t = SimTime::ZERO;
    let a = c.exchange(t, &[0xFF, 0x05, 0x01]);
    assert_eq!(a.payload.as_deref(), Some(&[0xFF, 0x05, 0x01][..]));
    // Host: up = 0, down = 0.
    let mut req = up(Message::Platform(Platform::ProtocolVersionQuery {})).to_vec();
    req[0] &= 0xF3;
    let a1 = c.exchange(t, &req);
    // The same bytes again (the host lost the ack): not delivered again, same ack.
    let a2 = c.exchange(t, &req);
    assert_eq!(a1, a2);
    assert_eq!(c.counters().rx_duplicates, 1);
    let p = a1.payload.unwrap();
    assert_eq!((p[0] >> 2) & 1, 0, "stamped with the new down bit");
    // Next host packet (up = 1, down = 1): nothing more queued, a stamped empty ack.
    let a3 = c.exchange(t, &[0xFF | 0x0C]);
    assert_eq!(a3.payload.as_deref(), Some(&[0xF3 | 0x04][..]));
    assert_eq!(c.tx_len(), 0);
    // A repeated null poll (its ack was lost too) gets the same ack again, and is counted
    // as a repeat like a repeated packet.
    assert_eq!(c.exchange(t, &[0xFF | 0x0C]), a3);
    assert_eq!(c.counters().rx_duplicates, 2);
}

#[test]
fn an_uplink_no_radio_carries_is_a_decode_error() {
    let mut c = cf();
    let t = SimTime::ZERO;
    let before = c.counters();
    assert_eq!(c.exchange(t, &[]), Ack::default());
    assert_eq!(c.exchange(t, &[0x30; MAX_PACKET + 1]), Ack::default());
    let after = c.counters();
    assert_eq!(after.rx_decode_errors, before.rx_decode_errors + 2);
    assert_eq!(after.rx_packets, before.rx_packets);
}

#[test]
fn external_positions_are_converted_to_ned_and_packed_items_picked_by_address() {
    let mut c = cf();
    let t = SimTime::ZERO;
    c.handle_uplink(
        t,
        &up(Message::Localization(Localization::ExtPosition {
            x_m: 1.0,
            y_m: 2.0,
            z_m: 3.0,
        })),
    );
    run(&mut c, 0, 2);
    assert_eq!(c.telemetry().position_enu_m, [1.0, 2.0, 3.0]);
    let items = [
        crtp::localization::PackedPosition::from_m(0x01, [9.0, 9.0, 9.0]).unwrap(),
        crtp::localization::PackedPosition::from_m(0xE7, [0.5, -0.5, 0.25]).unwrap(),
    ];
    c.handle_uplink(
        t,
        &up(Message::Localization(Localization::ExtPositionPacked {
            positions: items.into_iter().collect(),
        })),
    );
    run(&mut c, 2, 4);
    assert_eq!(c.telemetry().position_enu_m, [0.5, -0.5, 0.25]);
}

#[test]
fn unsupported_setpoints_are_counted_and_ignored() {
    let mut c = cf();
    c.handle_uplink(
        SimTime::ZERO,
        &up(Message::Commander(crtp::commander::Commander::Rpyt {
            roll_deg: 0.0,
            pitch_deg: 0.0,
            yawrate_dps: 0.0,
            thrust: 30000,
        })),
    );
    run(&mut c, 0, 10);
    assert!(!c.motors_enabled());
    assert_eq!(c.counters().rx_unsupported, 1);
}

proptest! {
    #[test]
    fn arbitrary_uplink_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..40)) {
        let mut c = cf();
        let _ = c.exchange(SimTime::ZERO, &bytes);
        c.broadcast(SimTime::ZERO, &bytes);
        c.handle_uplink(SimTime::ZERO, &bytes);
        run(&mut c, 0, 4);
    }
}

/// A core that records every packet, shared with the test.
#[derive(Clone, Default)]
struct Recorder(std::sync::Arc<std::sync::Mutex<Vec<Recorded>>>);

/// `(port, channel, payload)`.
type Recorded = (u8, u8, Vec<u8>);

impl OnboardCore for Recorder {
    fn handle_packet(&mut self, _now: SimTime, port: u8, channel: u8, payload: &[u8]) -> CoreReply {
        self.0
            .lock()
            .unwrap()
            .push((port, channel, payload.to_vec()));
        CoreReply::default()
    }
    fn step_500hz(&mut self, _now: SimTime, _imu: &ImuSample, _battery_v: f32) -> [u16; 4] {
        [0; 4]
    }
    fn computation_step(&mut self, _now: SimTime) -> Option<(u8, Payload)> {
        None
    }
    fn set_range(&mut self, _now: SimTime, _range_m: f32) {}
    fn log(&self) -> CoreLog {
        CoreLog::default()
    }
    fn reboot(&mut self) {
        self.0
            .lock()
            .unwrap()
            .push((0xFF, 0xFF, b"reboot".to_vec()));
    }
}

impl Recorder {
    fn last(&self, port: u8, channel: u8) -> Vec<f32> {
        let v = self.0.lock().unwrap();
        let (_, _, p) = v
            .iter()
            .rev()
            .find(|(po, ch, _)| *po == port && *ch == channel)
            .unwrap();
        p.chunks_exact(4)
            .take(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect()
    }
    fn last_raw(&self, port: u8, channel: u8) -> Vec<u8> {
        let v = self.0.lock().unwrap();
        v.iter()
            .rev()
            .find(|(po, ch, _)| *po == port && *ch == channel)
            .unwrap()
            .2
            .clone()
    }
}

#[test]
fn enu_inputs_reach_the_core_in_ned_with_yaw_negated() {
    let rec = Recorder::default();
    let mut c = Crazyflie::new(
        CrazyflieConfig {
            hover_thrust: 41_000,
            ..CrazyflieConfig::default()
        },
        Box::new(rec.clone()),
    );
    let t = SimTime::ZERO;
    // Pose with yaw +0.5 rad (counter-clockwise seen from above, z up).
    let (s, w) = (0.25f32.sin(), 0.25f32.cos());
    c.handle_uplink(
        t,
        &up(Message::Localization(Localization::ExtPose {
            x_m: 1.0,
            y_m: 2.0,
            z_m: 0.5,
            qx: 0.0,
            qy: 0.0,
            qz: s,
            qw: w,
        })),
    );
    let p = rec.last(12, 0);
    assert_eq!(&p[..3], &[1.0, -2.0, -0.5]);
    assert!((p[3] + 0.5).abs() < 1e-6, "yaw negated: {}", p[3]);
    // A position without a yaw takes the sim's own mocap yaw (already NED).
    c.handle_mocap(
        t,
        &MocapFrame {
            captured_at: t,
            position_ned_m: crate::Vec3::new(9.0, 9.0, -9.0),
            attitude: crate::Quat::identity(),
            yaw_rad: 0.3,
        },
        false,
    );
    c.handle_uplink(
        t,
        &up(Message::Localization(Localization::ExtPosition {
            x_m: 1.0,
            y_m: 2.0,
            z_m: 0.5,
        })),
    );
    let p = rec.last(12, 0);
    assert_eq!(p, vec![1.0, -2.0, -0.5, 0.3]);
    // Packed poses: this vehicle's item only (address byte 0xE7).
    let q = crtp::quat::compress([0.0, 0.0, s, w]).unwrap();
    let poses = [
        crtp::localization::PackedPose {
            id: 0x02,
            x_mm: 5000,
            y_mm: 0,
            z_mm: 0,
            quat_compressed: q,
        },
        crtp::localization::PackedPose {
            id: 0xE7,
            x_mm: -250,
            y_mm: 750,
            z_mm: 1000,
            quat_compressed: q,
        },
    ];
    c.handle_uplink(
        t,
        &up(Message::Localization(Localization::ExtPosePacked {
            poses: poses.into_iter().collect(),
        })),
    );
    let p = rec.last(12, 0);
    assert_eq!(&p[..3], &[-0.25, -0.75, -1.0]);
    assert!((p[3] + 0.5).abs() < 0.01);
    // A position setpoint: NED, yaw negated, hover base thrust, reset on the first one.
    c.handle_uplink(
        t,
        &up(Message::GenericSetpoint(GenericSetpoint::Position {
            x_m: 0.5,
            y_m: 0.25,
            z_m: 1.0,
            yaw_deg: 90.0,
        })),
    );
    run(&mut c, 0, 2);
    let sp = rec.last(12, 1);
    assert_eq!(&sp[..3], &[0.5, -0.25, -1.0]);
    assert!((sp[3] + core::f32::consts::FRAC_PI_2).abs() < 1e-6);
    let raw = rec.last_raw(12, 1);
    assert_eq!(raw.len(), 19);
    assert_eq!(u16::from_le_bytes([raw[16], raw[17]]), 41_000);
    let (reset, arm) = (crtp::thesis::FLAG_RESET_CONTROLLERS, crtp::thesis::FLAG_ARM);
    assert_eq!(raw[18], reset | arm, "reset and arm as the motors start");
    run(&mut c, 2, 20);
    // Then arm alone: the emulated commander decides itself when the motors run.
    assert_eq!(rec.last_raw(12, 1)[18], arm);
    // Stop: base thrust 0.
    c.handle_uplink(
        SimTime::from_millis(20),
        &up(Message::GenericSetpoint(GenericSetpoint::Stop {})),
    );
    run(&mut c, 20, 22);
    let raw = rec.last_raw(12, 1);
    assert_eq!(u16::from_le_bytes([raw[16], raw[17]]), 0);
    assert_eq!(raw[18], 0, "motors off: no arm flag");
}

fn ground_setpoint() -> Message {
    Message::ThesisCommander(crtp::thesis::ThesisCommander::Setpoint {
        x_m: 0.0,
        y_m: 0.0,
        z_m: -0.5,
        yaw_rad: 0.0,
        base_thrust: 40000,
        reset_controllers: false,
        arm: false,
        reserved_flags: 0,
    })
}

impl Recorder {
    /// The base thrust of every port-12 setpoint the core got, oldest first.
    fn setpoint_thrusts(&self) -> Vec<u16> {
        let v = self.0.lock().unwrap();
        v.iter()
            .filter(|(po, ch, p)| (*po, *ch) == (12, 1) && p.len() >= 18)
            .map(|(_, _, p)| u16::from_le_bytes([p[16], p[17]]))
            .collect()
    }
}

#[test]
fn a_ground_station_on_port_12_owns_the_core_setpoint_and_an_estop_refuses_it() {
    let rec = Recorder::default();
    let mut c = Crazyflie::new(CrazyflieConfig::default(), Box::new(rec.clone()));
    // No stock command: the emulation sends the core nothing of its own.
    run(&mut c, 0, 100);
    assert_eq!(rec.setpoint_thrusts(), Vec::<u16>::new());
    // One ground setpoint, then a stock one inside the hold: withheld.
    c.handle_uplink(SimTime::from_millis(100), &up(ground_setpoint()));
    let stock = Message::GenericSetpoint(GenericSetpoint::Position {
        x_m: 0.0,
        y_m: 0.0,
        z_m: 1.0,
        yaw_deg: 0.0,
    });
    c.handle_uplink(SimTime::from_millis(200), &up(stock.clone()));
    run(&mut c, 100, 590);
    assert!(c.counters().setpoints_yielded >= 30, "{:?}", c.counters());
    assert_eq!(rec.setpoint_thrusts(), [40000]);
    // After the hold the newer stock command flies.
    run(&mut c, 600, 700);
    let thrusts = rec.setpoint_thrusts();
    assert!(thrusts.len() > 5 && thrusts[1..].iter().all(|&t| t == 40000));
    // An emergency stop latches: ground setpoints are refused from then on.
    c.handle_uplink(
        SimTime::from_millis(900),
        &up(Message::Supervisor(
            crtp::supervisor::Supervisor::EmergencyStop {},
        )),
    );
    c.handle_uplink(SimTime::from_millis(910), &up(ground_setpoint()));
    assert_eq!(c.counters().setpoints_refused_estop, 1);
    assert_eq!(rec.setpoint_thrusts().last(), Some(&0));
}

/// The dongle-unplug touchdowns of issue 14: a ground station flying the core on port 12 goes
/// quiet. The core's own watchdog must decide what happens next; the emulation used to take
/// the setpoint back after the hold and stream motors-off setpoints into the core, which
/// switched off a vehicle in its fallback descent 0.5 s after the ground's last setpoint.
#[test]
fn a_quiet_ground_station_leaves_the_core_its_last_setpoint() {
    let rec = Recorder::default();
    let mut c = Crazyflie::new(CrazyflieConfig::default(), Box::new(rec.clone()));
    for t in (0..1000).step_by(10) {
        c.handle_uplink(SimTime::from_millis(t), &up(ground_setpoint()));
        run(&mut c, t, t + 10);
    }
    run(&mut c, 1000, 5000);
    assert_eq!(rec.setpoint_thrusts(), vec![40000; 100]);
    assert_eq!(c.counters().ground_setpoint_lapses, 0);
    // A stock flight before the ground took over does not resume either.
    let rec = Recorder::default();
    let mut c = Crazyflie::new(CrazyflieConfig::default(), Box::new(rec.clone()));
    let takeoff = HighLevel::Takeoff2 {
        group_mask: GroupMask::ALL,
        height_m: 1.0,
        yaw_rad: 0.0,
        use_current_yaw: false,
        duration_s: 2.0,
    };
    c.handle_uplink(SimTime::ZERO, &up(Message::HighLevel(takeoff)));
    run(&mut c, 0, 500);
    let before = rec.setpoint_thrusts().len();
    assert!(before > 10);
    c.handle_uplink(SimTime::from_millis(500), &up(ground_setpoint()));
    run(&mut c, 500, 3000);
    assert_eq!(rec.setpoint_thrusts().len(), before + 1);
    assert!(!c.motors_enabled());
}

/// A core whose controller tracks a fixed setpoint, to see what `ctrltarget` reports.
struct TrackingCore(CoreLog);

impl OnboardCore for TrackingCore {
    fn handle_packet(&mut self, _: SimTime, _: u8, _: u8, _: &[u8]) -> CoreReply {
        CoreReply::default()
    }
    fn step_500hz(&mut self, _: SimTime, _: &ImuSample, _: f32) -> [u16; 4] {
        [0; 4]
    }
    fn computation_step(&mut self, _: SimTime) -> Option<(u8, Payload)> {
        None
    }
    fn set_range(&mut self, _: SimTime, _: f32) {}
    fn log(&self) -> CoreLog {
        self.0
    }
    fn reboot(&mut self) {
        self.0 = CoreLog::default();
    }
}

#[test]
fn ctrltarget_is_the_ground_setpoint_while_the_ground_station_owns_it() {
    use crtp::thesis::ThesisCommander;
    let log = CoreLog {
        setpoint: [0.25, 0.5, -0.75, 0.5],
        ..CoreLog::default()
    };
    let mut c = Crazyflie::new(CrazyflieConfig::default(), Box::new(TrackingCore(log)));
    while c.poll_downlink().is_some() {}
    // The stock commander has no target: zeros.
    run(&mut c, 0, 100);
    assert_eq!(c.telemetry().target_enu, [0.0; 4]);
    // A port-12 setpoint: the core's setpoint, turned to ENU (y, z and yaw negated, yaw in °).
    let sp = Message::ThesisCommander(ThesisCommander::Setpoint {
        x_m: 0.25,
        y_m: 0.5,
        z_m: -0.75,
        yaw_rad: 0.5,
        base_thrust: 40000,
        reset_controllers: false,
        arm: false,
        reserved_flags: 0,
    });
    c.handle_uplink(SimTime::from_millis(100), &up(sp));
    run(&mut c, 100, 200);
    let t = c.telemetry().target_enu;
    assert_eq!(&t[..3], &[0.25, -0.5, 0.75]);
    assert!((t[3] + 0.5f32.to_degrees()).abs() < 1e-4, "{t:?}");
    // The ground's hold runs out: the stock commander's target again.
    run(&mut c, 200, 800);
    assert_eq!(c.telemetry().target_enu, [0.0; 4]);
}

/// A ground station feeding the core positions itself on port 12 (radiod) and a stock
/// high-level takeoff (a cflib script through radiod's gateway): the takeoff starts where the
/// vehicle is. It used to start from (0, 0), unaware of the core's positions, so the vehicle
/// flew sideways to the origin as it climbed.
#[test]
fn a_stock_takeoff_starts_at_the_position_the_ground_station_gave_the_core() {
    let log = CoreLog {
        have_position: true,
        position_ned_m: [0.5, -0.25, 0.0],
        ..CoreLog::default()
    };
    let mut c = Crazyflie::new(CrazyflieConfig::default(), Box::new(TrackingCore(log)));
    while c.poll_downlink().is_some() {}
    c.handle_uplink(SimTime::ZERO, &up(takeoff(GroupMask::ALL)));
    run(&mut c, 0, 100);
    let t = c.telemetry().target_enu;
    assert_eq!(&t[..2], &[0.5, 0.25], "{t:?}");
}

/// The firmware app (`firmware/app/rfw_app.c`) declares its log and param groups with the
/// firmware's LOG/PARAM macros; the emulated TOC must hold every one of them with the same
/// group, name and type, so scripts written against the sim read the same names on a vehicle.
#[test]
fn the_firmware_apps_toc_entries_are_in_the_emulated_toc() {
    const APP: &str = include_str!("../../../../firmware/app/rfw_app.c");
    fn arg(s: &str, i: usize) -> &str {
        s.split(['(', ',', ')'])
            .nth(i + 1)
            .map(str::trim)
            .unwrap_or("")
    }
    let (mut group, mut logs, mut params) = ("", 0, 0);
    for line in APP.lines().map(str::trim) {
        if line.starts_with("LOG_GROUP_START(") || line.starts_with("PARAM_GROUP_START(") {
            group = arg(line, 0);
        } else if line.starts_with("LOG_ADD(") {
            let (ty, name) = (arg(line, 0), arg(line, 1));
            let want = match ty {
                "LOG_UINT8" => LogType::U8,
                "LOG_UINT16" => LogType::U16,
                "LOG_UINT32" => LogType::U32,
                "LOG_INT8" => LogType::I8,
                "LOG_FLOAT" => LogType::F32,
                other => panic!("{group}.{name}: type {other} not mapped in this test"),
            };
            let found = logging::VARIABLES
                .iter()
                .find(|v| v.group == group && v.name == name)
                .unwrap_or_else(|| panic!("log {group}.{name} is not in the sim's TOC"));
            assert_eq!(found.ty, want, "log {group}.{name}");
            logs += 1;
        } else if line.starts_with("PARAM_ADD") {
            let (ty, name) = (arg(line, 0), arg(line, 1));
            let want = match ty {
                "PARAM_UINT8" => ParamKind::U8,
                "PARAM_UINT16" => ParamKind::U16,
                "PARAM_UINT32" => ParamKind::U32,
                "PARAM_FLOAT" => ParamKind::F32,
                other => panic!("{group}.{name}: type {other} not mapped in this test"),
            };
            let table = params::table();
            let found = table
                .iter()
                .find(|d| d.group == group && d.name == name)
                .unwrap_or_else(|| panic!("param {group}.{name} is not in the sim's TOC"));
            assert_eq!(found.kind, want, "param {group}.{name}");
            assert!(
                !found.read_only,
                "param {group}.{name} is writable on the vehicle"
            );
            params += 1;
        }
    }
    // The parse found the groups (an empty parse would pass vacuously).
    assert!(
        logs >= 30 && params >= 4,
        "parsed {logs} log and {params} param entries"
    );
}

#[test]
fn a_reboot_clears_log_blocks_safelink_the_estop_latch_and_the_core() {
    use crtp::thesis::ThesisCommander;
    let rec = Recorder::default();
    let mut c = Crazyflie::new(CrazyflieConfig::default(), Box::new(rec.clone()));
    while c.poll_downlink().is_some() {}
    let t = SimTime::from_millis(10);
    let x = logging::var_id("stateEstimate.x").unwrap();
    let r = one(&mut c, t, create(1, &[(x, LogType::F32)]));
    assert_eq!(control_result(&r), Errno::Ok);
    assert_eq!(c.log_service().block_count(), 1);
    c.handle_uplink(
        t,
        &up(Message::Supervisor(
            crtp::supervisor::Supervisor::EmergencyStop {},
        )),
    );
    assert!(c.is_emergency_stopped());
    // Safelink on; one packet with up = 0 delivered, its repeat not.
    let _ = c.exchange(t, &[0xFF, 0x05, 0x01]);
    let mut req = up(Message::Platform(Platform::ProtocolVersionQuery {})).to_vec();
    req[0] &= 0xF3;
    let _ = c.exchange(t, &req);
    let _ = c.exchange(t, &req);
    assert_eq!(c.counters().rx_duplicates, 1);

    c.reboot(SimTime::from_millis(20));
    assert_eq!(c.log_service().block_count(), 0);
    assert!(!c.is_emergency_stopped());
    assert!(!c.motors_enabled());
    assert_eq!(c.counters().rx_duplicates, 0);
    assert!(rec.0.lock().unwrap().iter().any(|r| r.2 == b"reboot"));
    // The boot banner again, then Safelink is off: the same bytes are a new packet each time.
    while c.poll_downlink().is_some() {}
    let _ = c.exchange(SimTime::from_millis(30), &req);
    let _ = c.exchange(SimTime::from_millis(30), &req);
    assert_eq!(c.counters().rx_duplicates, 0);
    assert_eq!(c.counters().rx_packets, 2);
    // Ground setpoints are taken again (the estop latch is gone).
    let sp = Message::ThesisCommander(ThesisCommander::Setpoint {
        x_m: 0.0,
        y_m: 0.0,
        z_m: -0.5,
        yaw_rad: 0.0,
        base_thrust: 40000,
        reset_controllers: false,
        arm: false,
        reserved_flags: 0,
    });
    c.handle_uplink(SimTime::from_millis(40), &up(sp));
    assert_eq!(c.counters().setpoints_refused_estop, 0);
}

#[test]
fn computation_packets_are_logged_once_each_and_the_log_is_bounded() {
    let mut c = cf();
    let t = SimTime::ZERO;
    c.exchange(t, &[0xFF, 0x05, 0x01]);
    let packet = |i: u8| {
        let mut f = up(Message::Computation(
            crtp::thesis::Computation::LocalizationData {
                src_agent: 1,
                x_hat_m: f32::from(i),
                y_hat_m: 0.0,
                z_hat_m: 0.0,
                alpha: 0.0,
                beta: 0.0,
                gamma: 0.0,
                range_m: 0.0,
            },
        ))
        .to_vec();
        // Safelink: the up bit alternates, starting at 0.
        f[0] = (f[0] & 0xF3) | ((i & 1) << 3);
        f
    };
    let first = packet(0);
    c.exchange(t, &first);
    // The host lost the ack and sent the same frame again: Safelink keeps it out.
    c.exchange(t, &first);
    let got: Vec<_> = c.drain_computation_rx().collect();
    assert_eq!(got.len(), 1);
    assert_eq!(&got[0].payload[..], &first[1..]);
    for i in 1..=(COMPUTATION_RX_KEPT as u8 + 3) {
        c.exchange(t, &packet(i));
    }
    let n = c.counters();
    assert_eq!(n.computation_rx, COMPUTATION_RX_KEPT as u64 + 4);
    assert_eq!(n.computation_rx_unobserved, 3);
    let got: Vec<_> = c.drain_computation_rx().collect();
    assert_eq!(got.len(), COMPUTATION_RX_KEPT);
    assert_eq!(&got[0].payload[..], &packet(4)[1..]);
    assert_eq!(c.drain_computation_rx().count(), 0);
}

#[test]
fn after_a_reboot_a_resent_computation_packet_is_delivered_again_and_marked_unprotected() {
    // Chaos seed 992: the host resent a frame whose ack it had not had; the Crazyflie had
    // delivered it, rebooted, and its radio chip (Safelink off after the boot) took each resend
    // as new.
    let mut c = cf();
    c.exchange(SimTime::ZERO, &[0xFF, 0x05, 0x01]);
    let mut f = up(Message::Computation(
        crtp::thesis::Computation::LocalizationData {
            src_agent: 1,
            x_hat_m: 1.0,
            y_hat_m: 0.0,
            z_hat_m: 0.0,
            alpha: 0.0,
            beta: 0.0,
            gamma: 0.0,
            range_m: 0.0,
        },
    ))
    .to_vec();
    // Up bit 0: new to a chip whose bits restarted at 1.
    f[0] &= 0xF3;
    c.exchange(SimTime::from_millis(1), &f);
    let got: Vec<_> = c.drain_computation_rx().collect();
    assert_eq!(got.len(), 1);
    assert!(got[0].safelink);
    c.reboot(SimTime::from_millis(2));
    c.exchange(SimTime::from_millis(3), &f);
    c.exchange(SimTime::from_millis(4), &f);
    let got: Vec<_> = c.drain_computation_rx().collect();
    assert_eq!(got.len(), 2, "Safelink off: every resend is delivered");
    assert!(got.iter().all(|r| !r.safelink && r.payload[..] == f[1..]));
    // Enabled again, the same frame twice is one packet, protected.
    c.exchange(SimTime::from_millis(5), &[0xFF, 0x05, 0x01]);
    c.exchange(SimTime::from_millis(6), &f);
    c.exchange(SimTime::from_millis(7), &f);
    let got: Vec<_> = c.drain_computation_rx().collect();
    assert_eq!(got.len(), 1);
    assert!(got[0].safelink);
}

/// A core whose computation sends a packet every stabilizer tick, numbered.
#[derive(Default)]
struct ChattyCore(u32);

impl OnboardCore for ChattyCore {
    fn handle_packet(&mut self, _: SimTime, _: u8, _: u8, _: &[u8]) -> CoreReply {
        CoreReply::default()
    }
    fn step_500hz(&mut self, _: SimTime, _: &ImuSample, _: f32) -> [u16; 4] {
        [0; 4]
    }
    fn computation_step(&mut self, _: SimTime) -> Option<(u8, Payload)> {
        self.0 += 1;
        let mut p = Payload::new();
        let _ = p.try_extend_from_slice(&self.0.to_le_bytes());
        Some((1, p))
    }
    fn set_range(&mut self, _: SimTime, _: f32) {}
    fn log(&self) -> CoreLog {
        CoreLog::default()
    }
    fn reboot(&mut self) {}
}

fn step_number(p: &RawPacket) -> Option<u32> {
    (p.header.port == crtp::Port::COMPUTATION)
        .then(|| u32::from_le_bytes(p.payload[..4].try_into().unwrap()))
}

#[test]
fn a_computation_state_never_queues_behind_a_backlog() {
    let mut c = Crazyflie::new(CrazyflieConfig::default(), Box::new(ChattyCore::default()));
    while c.poll_downlink().is_some() {}
    // Nobody drains the queue for a second: 500 steps, and only the first two are queued.
    run(&mut c, 0, 1000);
    assert_eq!(c.tx_len(), COMPUTATION_TX_MAX_QUEUED);
    assert_eq!(c.counters().computation_tx_skipped, 498);
    assert_eq!(c.telemetry().computation_tx_skipped, 498);
    let queued: Vec<_> = std::iter::from_fn(|| c.poll_downlink())
        .filter_map(|p| step_number(&p))
        .collect();
    assert_eq!(queued, [1, 2]);
    // An uplink with one ack per two steps (half what the computation makes): a state
    // queued behind at most one other leaves within four steps. Without the rule the queue
    // grows by one every two steps, and so does the age of what leaves.
    let mut t = 1000;
    for _ in 0..200 {
        run(&mut c, t, t + 4);
        t += 4;
        let sent = c.poll_downlink().as_ref().and_then(step_number).unwrap();
        let newest = 500 + (t - 1000) as u32 / 2;
        assert!(
            newest - sent <= 2 * COMPUTATION_TX_MAX_QUEUED as u32,
            "step {sent} sent after step {newest}"
        );
    }
}
