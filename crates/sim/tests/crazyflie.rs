//! The CRTP side flying the C core: HLC and streamed setpoints in, the logged state out, all
//! through the packet interface in virtual time.

use crtp::generic::GenericSetpoint;
use crtp::hlc::{GroupMask, HighLevel};
use crtp::localization::Localization;
use crtp::Message;
use sim::crazyflie::{fleet::address_of, CoreMode, Fleet, FleetConfig};
use sim::firmware::{Firmware, FirmwareConfig};
use sim::{QuatExt, SimTime, WorldConfig};

fn fleet(n: usize, mocap_feed: bool) -> Fleet {
    Fleet::new(
        FleetConfig {
            world: WorldConfig {
                vehicle_count: n,
                seed: 3,
                ..WorldConfig::default()
            },
            mocap_feed,
            ..FleetConfig::default()
        },
        |i| {
            Box::new(
                Firmware::new(FirmwareConfig {
                    address_id: (address_of(i) & 0xFF) as u8,
                    ..FirmwareConfig::default()
                })
                .unwrap(),
            )
        },
    )
    .unwrap()
}

/// `n` vehicles with the C core as the fleet numbers them (agent, TDMA slot), seed 5, ranging
/// to a UWB target at (1, 1, -0.5) NED: the localization's setting.
fn uwb_fleet(n: usize) -> Fleet {
    Fleet::new(
        FleetConfig {
            world: WorldConfig {
                vehicle_count: n,
                seed: 5,
                uwb: Some(sim::UwbConfig {
                    target_position_ned_m: sim::Vec3::new(1.0, 1.0, -0.5),
                    ..sim::UwbConfig::default()
                }),
                ..WorldConfig::default()
            },
            ..FleetConfig::default()
        },
        |i| Box::new(Firmware::new(sim::crazyflie::fleet::firmware_config_of(i)).unwrap()),
    )
    .unwrap()
}

fn send(f: &mut Fleet, i: usize, m: Message) {
    f.handle_uplink(i, &m.to_bytes().unwrap()).unwrap();
}

/// ENU position of vehicle `i` from the world's truth.
fn enu(f: &Fleet, i: usize) -> [f64; 3] {
    let p = f.world().truth(i).unwrap().body.position_ned_m;
    [p.x, -p.y, -p.z]
}

fn run(f: &mut Fleet, until_ms: u64) {
    while f.now() < SimTime::from_millis(until_ms) {
        f.step().unwrap();
        for i in 0..f.len() {
            while f.poll_downlink(i).unwrap().is_some() {}
        }
    }
}

#[test]
fn hlc_takeoff_go_to_land_with_the_c_core() {
    let mut f = fleet(1, true);
    let start = enu(&f, 0);
    send(
        &mut f,
        0,
        Message::HighLevel(HighLevel::Takeoff2 {
            group_mask: GroupMask::ALL,
            height_m: 1.0,
            yaw_rad: 0.0,
            use_current_yaw: false,
            duration_s: 2.0,
        }),
    );
    run(&mut f, 4000);
    let p = enu(&f, 0);
    assert!((p[2] - 1.0).abs() < 0.1, "hover height {p:?}");
    send(
        &mut f,
        0,
        Message::HighLevel(HighLevel::GoTo2 {
            group_mask: GroupMask::ALL,
            relative: false,
            linear: false,
            x_m: start[0] as f32 + 0.5,
            y_m: start[1] as f32 + 0.5,
            z_m: 0.8,
            yaw_rad: 0.0,
            duration_s: 2.0,
        }),
    );
    run(&mut f, 7000);
    let p = enu(&f, 0);
    let goal = [start[0] + 0.5, start[1] + 0.5, 0.8];
    let err =
        ((p[0] - goal[0]).powi(2) + (p[1] - goal[1]).powi(2) + (p[2] - goal[2]).powi(2)).sqrt();
    assert!(err < 0.1, "go-to error {err} at {p:?}");
    send(
        &mut f,
        0,
        Message::HighLevel(HighLevel::Land2 {
            group_mask: GroupMask::ALL,
            height_m: 0.0,
            yaw_rad: 0.0,
            use_current_yaw: true,
            duration_s: 2.0,
        }),
    );
    run(&mut f, 11000);
    assert!(f.world().truth(0).unwrap().grounded, "landed");
    assert!(!f.crazyflie(0).unwrap().motors_enabled());
}

#[test]
fn streamed_position_setpoints_with_external_positions_only() {
    let mut f = fleet(1, false);
    let start = enu(&f, 0);
    let mut t = 0;
    while t < 8000 {
        // What a lab script does at 50 Hz: extpos from its own mocap, and a setpoint.
        let p = enu(&f, 0);
        send(
            &mut f,
            0,
            Message::Localization(Localization::ExtPosition {
                x_m: p[0] as f32,
                y_m: p[1] as f32,
                z_m: p[2] as f32,
            }),
        );
        send(
            &mut f,
            0,
            Message::GenericSetpoint(GenericSetpoint::Position {
                x_m: start[0] as f32,
                y_m: start[1] as f32,
                z_m: 0.6,
                yaw_deg: 0.0,
            }),
        );
        t += 20;
        run(&mut f, t);
    }
    let p = enu(&f, 0);
    assert!((p[2] - 0.6).abs() < 0.1, "{p:?}");
    let logged = f.crazyflie(0).unwrap().telemetry().position_enu_m;
    assert!(
        (f64::from(logged[2]) - p[2]).abs() < 0.05,
        "stateEstimate follows extpos"
    );
}

#[test]
fn same_seed_same_packets_same_flight() {
    let fly = || {
        let mut f = fleet(2, true);
        send(
            &mut f,
            1,
            Message::HighLevel(HighLevel::Takeoff2 {
                group_mask: GroupMask::ALL,
                height_m: 0.5,
                yaw_rad: 0.0,
                use_current_yaw: false,
                duration_s: 1.0,
            }),
        );
        run(&mut f, 1500);
        f.world().state_hash()
    };
    assert_eq!(fly(), fly());
}

#[test]
fn one_broadcast_of_packed_positions_feeds_each_vehicle_its_own_item() {
    use crtp::localization::PackedPosition;
    let mut f = fleet(3, false);
    let items = [
        PackedPosition::from_m(0x01, [0.1, 0.2, 0.0]).unwrap(),
        PackedPosition::from_m(0x03, [0.3, -0.4, 0.0]).unwrap(),
    ];
    let m = Message::Localization(Localization::ExtPositionPacked {
        positions: items.into_iter().collect(),
    });
    f.broadcast(&m.to_bytes().unwrap());
    run(&mut f, 10);
    let est = |f: &Fleet, i| f.crazyflie(i).unwrap().telemetry().position_enu_m;
    assert_eq!(est(&f, 0), [0.1, 0.2, 0.0]);
    assert_eq!(est(&f, 2), [0.3, -0.4, 0.0]);
    assert_eq!(est(&f, 1), [0.0; 3], "cf2 has no item");
    // A broadcast is never answered.
    assert!(f
        .poll_downlink(0)
        .unwrap()
        .iter()
        .all(|p| p.header.port != crtp::Port::LOCALIZATION));
}

#[test]
fn controller_params_reach_the_c_core() {
    use crtp::param::Param;
    let mut f = fleet(1, true);
    let id = f.crazyflie(0).unwrap().params().id("rfw.ctrlType").unwrap();
    send(
        &mut f,
        0,
        Message::Param(Param::Write {
            id,
            value: [2u8].into_iter().collect(),
        }),
    );
    run(&mut f, 10);
    assert_eq!(
        f.crazyflie(0).unwrap().core().log().controller,
        2,
        "SGSF selected"
    );
    // Port 10 itself still goes straight to the core, which answers.
    f.handle_uplink(0, &[0xA0, 0x00]).unwrap();
    let mut replies = Vec::new();
    while let Some(p) = f.poll_downlink(0).unwrap() {
        replies.push(p);
    }
    let r = replies
        .iter()
        .find(|p| p.header.port == crtp::Port::CONTROLLER)
        .expect("a port 10 reply");
    assert_eq!(r.payload.as_slice(), &[0x00, 0x02]);
}

#[test]
fn computation_params_start_the_cores_localization_and_its_packets_come_down() {
    use crtp::param::Param;
    let mut f = uwb_fleet(2);
    assert_eq!(f.crazyflie(1).unwrap().params().get("comp.agent"), 1.0);
    let id = f.crazyflie(0).unwrap().params().id("comp.enable").unwrap();
    send(
        &mut f,
        0,
        Message::Param(Param::Write {
            id,
            value: [1u8].into_iter().collect(),
        }),
    );
    let mut computation = 0;
    while f.now() < SimTime::from_millis(1000) {
        f.step().unwrap();
        // Keep the link alive, as cflib's pings do.
        f.handle_uplink(0, &[0xFF]).unwrap();
        while let Some(p) = f.poll_downlink(0).unwrap() {
            if p.header.port == crtp::Port::COMPUTATION && p.header.channel == crtp::Channel::C1 {
                computation += 1;
            }
        }
        while f.poll_downlink(1).unwrap().is_some() {}
    }
    assert!(
        (90..=110).contains(&computation),
        "100 Hz computation packets: {computation}"
    );
    let t = f.crazyflie(0).unwrap().telemetry();
    assert!(
        t.core.loc_range_m > 1.0,
        "the UWB range reaches the core: {}",
        t.core.loc_range_m
    );
    assert!(
        t.core.computation_steps >= 90,
        "{}",
        t.core.computation_steps
    );
}

#[test]
fn radio_mode_log_data_rides_on_acks_with_safelink() {
    use crtp::log::{Log, LogVariable};
    use crtp::value::LogType;
    use crtp::Direction;
    let mut f = fleet(1, true);
    assert_eq!(
        f.exchange(0, &[0xFF, 0x05, 0x01])
            .unwrap()
            .payload
            .as_deref(),
        Some(&[0xFF, 0x05, 0x01][..])
    );
    // A host with Safelink: bit 3 = up, bit 2 = down, toggled per acked / accepted packet.
    let (mut up, mut down) = (0u8, 0u8);
    let mut rx = Vec::new();
    let mut send_radio = |f: &mut Fleet, bytes: &[u8], rx: &mut Vec<Message>| {
        let mut b = bytes.to_vec();
        b[0] = (b[0] & 0xF3) | (up << 3) | (down << 2);
        let ack = f.exchange(0, &b).unwrap();
        up ^= 1;
        if let Some(p) = ack.payload {
            if (p[0] >> 2) & 1 == down {
                down ^= 1;
                if p[0] & 0xF3 != 0xF3 {
                    let mut q = p.to_vec();
                    q[0] &= 0xF3;
                    rx.push(Message::decode(Direction::Downlink, &q).unwrap());
                }
            }
        }
    };
    let z = sim::crazyflie::logging::var_id("stateEstimate.z").unwrap();
    let create = Message::Log(Log::CreateBlockV2 {
        block_id: 1,
        variables: [LogVariable::toc(z, LogType::F32)].into_iter().collect(),
        trailing: Default::default(),
    });
    send_radio(&mut f, &create.to_bytes().unwrap(), &mut rx);
    let start = Message::Log(Log::StartBlock {
        block_id: 1,
        period_ms: 10,
    });
    send_radio(&mut f, &start.to_bytes().unwrap(), &mut rx);
    // Poll with null packets every 2 ms for one second.
    while f.now() < SimTime::from_millis(1000) {
        f.step().unwrap();
        f.step().unwrap();
        send_radio(&mut f, &[0xFF], &mut rx);
    }
    let data = rx
        .iter()
        .filter(|m| matches!(m, Message::Log(Log::Data { .. })))
        .count();
    assert!((95..=100).contains(&data), "{data} log packets in 1 s");
    let c = f.crazyflie(0).unwrap().counters();
    assert_eq!((c.tx_log_dropped, c.rx_duplicates), (0, 0));
}

#[test]
fn a_direct_port_10_select_keeps_the_mirroring_params_true() {
    let mut f = fleet(1, true);
    // Port 10 ch 0 select SGSF, ch 2 thrust controller off.
    f.handle_uplink(0, &[0xA0, 0x01, 0x02]).unwrap();
    f.handle_uplink(0, &[0xA2, 0x00]).unwrap();
    run(&mut f, 10);
    let cf = f.crazyflie(0).unwrap();
    assert_eq!(cf.params().get("rfw.ctrlType"), 2.0);
    assert_eq!(cf.params().get("rfw.thrustCtrl"), 0.0);
    assert!(!cf.telemetry().core.thrust_ctrl_enabled);
}

#[test]
fn acc_and_gyro_logs_in_the_stock_axes() {
    let mut f = fleet(1, true);
    run(&mut f, 200);
    let t = *f.crazyflie(0).unwrap().telemetry();
    assert!(
        (t.acc_g[2] - 1.0).abs() < 0.05,
        "+1 g up at rest: {:?}",
        t.acc_g
    );
    assert!(t.acc_g[0].abs() < 0.05 && t.acc_g[1].abs() < 0.05);
    assert!(t.gyro_dps.iter().all(|w| w.abs() < 2.0), "{:?}", t.gyro_dps);
}

#[test]
fn state_estimate_quaternion_matches_the_logged_yaw() {
    let mut f = fleet(1, true);
    // Turn in place to +0.6 rad (counter-clockwise seen from above) with the HLC.
    send(
        &mut f,
        0,
        Message::HighLevel(HighLevel::Takeoff2 {
            group_mask: GroupMask::ALL,
            height_m: 0.5,
            yaw_rad: 0.6,
            use_current_yaw: false,
            duration_s: 1.5,
        }),
    );
    run(&mut f, 4000);
    let t = *f.crazyflie(0).unwrap().telemetry();
    let [x, y, z, w] = t.attitude_enu_quat.map(f64::from);
    let yaw = (2.0 * (w * z + x * y)).atan2(1.0 - 2.0 * (y * y + z * z));
    assert!((yaw - 0.6).abs() < 0.05, "quaternion yaw {yaw}");
    assert!((f64::from(t.attitude_enu_deg[2]).to_radians() - 0.6).abs() < 0.05);
    // And the truth agrees: NED yaw −0.6.
    let truth_yaw = f.world().truth(0).unwrap().body.attitude.yaw();
    assert!((truth_yaw + 0.6).abs() < 0.05, "{truth_yaw}");
}

/// Issue 14's hard touchdowns after a dongle fault: a ground station flies the C core on
/// port 12 (positions on channel 0, setpoints on channel 1, as radiod does) and then goes
/// quiet, as when its dongle is unplugged. What follows is the core's own watchdog: the
/// fallback's closed-loop descent to a touchdown, never motors off in the air. (The stock-input
/// emulation used to take the core's setpoint back 500 ms after the ground's last one and
/// switch the motors off: a free fall from the fallback's height, about 3 m/s at the floor.)
#[test]
fn a_ground_station_gone_quiet_leaves_the_core_to_descend_on_its_own() {
    use crtp::thesis::ThesisCommander;
    use sim::powertrain::Powertrain;
    let mut f = fleet(1, false);
    let z = -1.0;
    let profile = WorldConfig::default().profile;
    f.world_mut()
        .place_vehicle(
            0,
            sim::RigidBodyState::at_rest(sim::Vec3::new(0.0, 0.0, z), 0.0),
        )
        .unwrap();
    let pt = Powertrain::new(&profile);
    let v = f.world().truth(0).unwrap().battery_voltage_v;
    let cmd = pt.hover_command(profile.mass_kg, v).unwrap();
    f.world_mut()
        .set_rotor_speeds(0, [pt.steady_state_speed_rad_s(cmd, v); 4])
        .unwrap();
    let base_thrust = f.crazyflie(0).unwrap().config().hover_thrust;
    let quiet_at = SimTime::from_millis(5000);
    let mut next_setpoint = SimTime::ZERO;
    let mut vz_max: f64 = 0.0;
    while f.now() < SimTime::from_millis(15_000) {
        let mut frames = Vec::new();
        f.step_with_mocap(|_, m| frames.push(*m)).unwrap();
        while f.poll_downlink(0).unwrap().is_some() {}
        let now = f.now();
        if now < quiet_at {
            for m in frames {
                let p = m.position_ned_m;
                let position = ThesisCommander::PositionData {
                    x_m: p.x as f32,
                    y_m: p.y as f32,
                    z_m: p.z as f32,
                    yaw_rad: m.yaw_rad as f32,
                };
                send(&mut f, 0, Message::ThesisCommander(position));
            }
            if now >= next_setpoint {
                let sp = ThesisCommander::Setpoint {
                    x_m: 0.0,
                    y_m: 0.0,
                    z_m: z as f32,
                    yaw_rad: 0.0,
                    base_thrust,
                    reset_controllers: false,
                    // Placed in the air: this stream stands for the takeoff that armed it.
                    arm: true,
                    reserved_flags: 0,
                };
                send(&mut f, 0, Message::ThesisCommander(sp));
                next_setpoint = SimTime(now.0 + 10_000_000);
            }
            continue;
        }
        let t = f.world().truth(0).unwrap();
        let height = -t.body.position_ned_m.z;
        let log = f.crazyflie(0).unwrap().core().log();
        if height > 0.05 {
            vz_max = vz_max.max(t.velocity_ned_m_s.z);
            assert!(
                log.motors.iter().any(|&m| m > 0),
                "motors off at {height:.2} m, {:?} after the ground went quiet ({:?})",
                SimTime(now.0 - quiet_at.0),
                log.mode
            );
        }
        if log.mode == CoreMode::Idle && height < 0.01 {
            println!(
                "down {:?} after the ground went quiet, at up to {vz_max:.3} m/s",
                SimTime(now.0 - quiet_at.0)
            );
            assert!(vz_max <= 0.5, "descended at up to {vz_max:.2} m/s");
            assert_eq!((log.watchdog_fallbacks, log.watchdog_cuts), (1, 0));
            assert_eq!(f.crazyflie(0).unwrap().counters().ground_setpoint_lapses, 0);
            return;
        }
    }
    panic!("no touchdown by 15 s");
}

/// A ring of four vehicles on the C core, each set to a 16-bit state encoding over port 11
/// opcode 3: what comes down is the 18-byte compact state on channel 3, and one packed
/// channel-3 packet per cycle carrying both neighbours' states (as radiod's scheduler packs
/// them) fills each core's neighbour table, so the estimates agree with an f32 run.
#[test]
fn a_compact_ring_gets_both_neighbours_in_one_packet() {
    use crtp::thesis::StateEncoding;
    use crtp::thesis::{compact_state, pack_states, Computation, ComputationType, LocState};
    let run_ring = |encoding: StateEncoding| {
        let n = 4;
        let mut f = uwb_fleet(n);
        for i in 0..n {
            send(
                &mut f,
                i,
                Message::Computation(Computation::SetEncoding {
                    computation: ComputationType::Localization,
                    encoding,
                }),
            );
            send(
                &mut f,
                i,
                Message::Computation(Computation::Enable { enable: true }),
            );
        }
        let (mut compact, mut wide, mut packed_sent) = (0u32, 0u32, 0u32);
        let mut latest: Vec<Option<LocState>> = vec![None; n];
        let mut wide_latest: Vec<Option<Vec<u8>>> = vec![None; n];
        while f.now() < SimTime::from_millis(3000) {
            f.step().unwrap();
            for i in 0..n {
                f.handle_uplink(i, &[0xFF]).unwrap();
                while let Some(p) = f.poll_downlink(i).unwrap() {
                    if p.header.port != crtp::Port::COMPUTATION {
                        continue;
                    }
                    let bytes = p.to_bytes();
                    if let Some((e, s)) = compact_state(&bytes) {
                        assert_eq!(e, encoding);
                        assert_eq!(bytes.len(), 19, "header + 18");
                        compact += 1;
                        latest[i] = Some(s);
                    } else if p.header.channel == crtp::Channel::C1 {
                        wide += 1;
                        wide_latest[i] = Some(bytes.to_vec());
                    }
                }
            }
            // Every 10 ms, each vehicle gets its two ring neighbours' latest states.
            if f.now().as_nanos().is_multiple_of(10_000_000) {
                for i in 0..n {
                    let nb = [(i + n - 1) % n, (i + 1) % n];
                    if encoding.is_compact() {
                        let items: Vec<LocState> = nb.iter().filter_map(|&j| latest[j]).collect();
                        if !items.is_empty() {
                            let frame = pack_states(encoding, &items).unwrap();
                            f.handle_uplink(i, &frame).unwrap();
                            packed_sent += 1;
                        }
                    } else {
                        for &j in &nb {
                            if let Some(b) = wide_latest[j].clone() {
                                f.handle_uplink(i, &b).unwrap();
                            }
                        }
                    }
                }
            }
        }
        let t: Vec<_> = (0..n)
            .map(|i| f.crazyflie(i).unwrap().telemetry().core)
            .collect();
        (compact, wide, packed_sent, t)
    };
    let (c32, w32, _, t32) = run_ring(StateEncoding::F32);
    assert_eq!(c32, 0);
    assert!(w32 > 4 * 250, "{w32}");
    let (c16, w16, sent, t16) = run_ring(StateEncoding::F16);
    assert_eq!(w16, 0, "every state fits binary16");
    assert!(c16 > 4 * 250 && sent > 4 * 250, "{c16} {sent}");
    for (a, b) in t32.iter().zip(&t16) {
        assert_eq!(
            b.loc_neighbours, 2,
            "both neighbours from one packet each cycle"
        );
        assert_eq!(a.loc_neighbours, 2);
        for k in 0..3 {
            let d = (a.loc_estimate_ned_m[k] - b.loc_estimate_ned_m[k]).abs();
            assert!(d < 0.02, "f16 vs f32 estimate {k}: {d}");
        }
    }
}

/// Takeoff to 1 m and landing through the HLC on `cf2-realistic` (ground effect at lift-off and
/// touchdown, the seeded motor spread) over three seeds, beside the thesis profile: no bounce at
/// lift-off, the takeoff's overshoot and time to ±5 cm near the thesis profile's, and a landing
/// that reaches the floor before the cut without bouncing off it. Measured (docs/sim.md,
/// "Takeoff and landing"): overshoot 9.3–10.7 cm (thesis 11.2), within ±5 cm after 4.1–4.6 s
/// (3.8), touchdown at 0.25–0.27 m/s (thesis 0.52), rebound 0.2–0.3 cm, at most 0.1 cm up
/// at the cut; with the full hover trim to the end of the landing (before the commander eased
/// the base thrust near the floor) the rebound was 2.1–2.5 cm and the cut came 1.4–2.0 cm up.
#[test]
fn takeoff_and_landing_on_ground_effect_do_not_bounce_or_float() {
    use sim::crazyflie::takeoff::{takeoff_hover_land, TakeoffExperiment};
    use sim::params::{CF2_REALISTIC, THESIS_240MAH};
    let fly = |profile, seed| {
        let mut e = TakeoffExperiment::new(WorldConfig {
            profile,
            seed,
            ..WorldConfig::default()
        });
        e.height_m = 1.0;
        takeoff_hover_land(&e).unwrap()
    };
    let thesis = fly(THESIS_240MAH, 1);
    for seed in 1..=3 {
        let r = fly(CF2_REALISTIC, seed);
        let msg = format!("seed {seed}: {r:?}");
        assert_eq!(r.contacts_in_flight, 0, "{msg}");
        assert!(r.overshoot_m < 0.15, "{msg}");
        assert!(r.within_5cm_s.is_some_and(|t| t < 5.5), "{msg}");
        assert!(r.touchdown_s.is_some_and(|t| t < 2.0), "{msg}");
        assert!(r.touchdown_speed_m_s < 0.4, "{msg}");
        assert!(
            r.touchdown_speed_m_s < thesis.touchdown_speed_m_s,
            "{msg} vs {thesis:?}"
        );
        assert!(r.rebound_height_m < 0.01, "{msg}");
        assert!(r.height_at_motors_off_m < 0.005, "{msg}");
        assert!(r.grounded_at_end, "{msg}");
        // Ground effect lifts it off sooner than the thesis profile's vehicle.
        assert!(r.lift_off_s < thesis.lift_off_s, "{msg} vs {thesis:?}");
    }
    assert!(thesis.touchdown_speed_m_s < 0.6, "{thesis:?}");
    assert!(
        thesis.rebound_height_m < 0.005 && thesis.grounded_at_end,
        "{thesis:?}"
    );
}
