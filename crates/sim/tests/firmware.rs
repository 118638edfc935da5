//! Firmware-in-the-loop: the C core (`firmware/core`) flies the simulated thesis-240mah
//! Crazyflie through [`sim::firmware::Scenario`] (mocap → port 12 ch 0 at 100 Hz, setpoints on
//! port 12 ch 1), as radiod would fly the real one.

use sim::firmware::{
    encode_position, ControllerType, Errno, Firmware, FirmwareConfig, FirmwareController,
    FirmwareError, FlightMode, Port12Setpoint, Scenario, TX_QUEUE_CAPACITY,
};
use sim::{FlightController, ImuConfig, MocapConfig, SimTime, UwbConfig, Vec3, WorldConfig};

/// A scenario with vehicle 0 hovering at `z` (NED) under `cfg`.
fn hovering(cfg: FirmwareConfig, world: WorldConfig, z: f64) -> (Scenario, u16) {
    let mut s = Scenario::new(world, |_| cfg).unwrap();
    let base = s.start_hovering(0, Vec3::new(0.0, 0.0, z)).unwrap();
    (s, base)
}

fn pos(s: &Scenario) -> Vec3 {
    s.world().truth(0).unwrap().body.position_ned_m
}

#[test]
fn pid_hover_holds_within_a_few_cm_for_10_s() {
    let (mut s, _) = hovering(FirmwareConfig::default(), WorldConfig::default(), -1.0);
    s.run_until(SimTime::from_millis(1000)).unwrap();
    let mut worst: f64 = 0.0;
    while s.now() < SimTime::from_millis(11_000) {
        s.step().unwrap();
        let p = pos(&s);
        let e = (p - Vec3::new(0.0, 0.0, -1.0)).norm();
        worst = worst.max(e);
    }
    let log = s.log(0).unwrap();
    assert_eq!(log.mode, FlightMode::Fly);
    assert_eq!(log.controller, ControllerType::Pid);
    assert!(worst < 0.03, "worst hover error {worst:.4} m");
}

fn send(s: &mut Scenario, port: u8, ch: u8, payload: &[u8]) -> Option<crtp::RawPacket> {
    s.send(
        0,
        crtp::Port::new(port).unwrap(),
        crtp::Channel::new(ch).unwrap(),
        payload,
    )
    .unwrap()
}

fn setpoint(p: [f32; 3], yaw: f32, base: u16) -> Port12Setpoint {
    Port12Setpoint {
        position_ned_m: p,
        yaw_rad: yaw,
        base_thrust: base,
        // Every flight here is one the test asks for: the first setpoint arms.
        flags: crtp::thesis::FLAG_ARM,
    }
}

fn quiet() -> WorldConfig {
    WorldConfig {
        imu: ImuConfig::ideal(),
        mocap: Some(MocapConfig {
            position_noise_std_m: 0.0,
            attitude_noise_std_rad: 0.0,
            dropout_probability: 0.0,
            ..MocapConfig::default()
        }),
        ..WorldConfig::default()
    }
}

#[test]
fn steps_through_the_whole_loop_turn_the_vehicle_the_right_way() {
    // Each step goes ground station → port 12 → C controller → mixer → motor numbering → sim
    // rotors → rigid body. A wrong axis, sign or motor number anywhere shows up as a wrong
    // direction in the first few hundred milliseconds (or a divergence).
    let cases: [([f32; 3], f32); 4] = [
        ([0.3, 0.0, -1.0], 0.0), // forward (north): nose down, +x
        ([0.0, 0.3, -1.0], 0.0), // right (east): roll right, +y
        ([0.0, 0.0, -1.0], 0.3), // yaw nose right
        ([0.0, 0.0, -1.3], 0.0), // up
    ];
    for (k, (p, yaw)) in cases.into_iter().enumerate() {
        let (mut s, base) = hovering(FirmwareConfig::default(), quiet(), -1.0);
        s.run_until(SimTime::from_millis(1000)).unwrap();
        s.set_setpoint(0, setpoint(p, yaw, base)).unwrap();
        let (mut min_pitch, mut max_roll) = (0.0f64, 0.0f64);
        let mut yaw_cmd_diff = 0i64;
        while s.now() < SimTime::from_millis(1300) {
            s.step().unwrap();
            let t = s.world().truth(0).unwrap();
            min_pitch = min_pitch.min(t.state12.theta);
            max_roll = max_roll.max(t.state12.phi);
            if s.now() == SimTime::from_millis(1020) {
                let m = t.motor_commands.map(i64::from);
                // m1 and m3 spin counter-clockwise: speeding them up yaws nose right.
                yaw_cmd_diff = (m[0] + m[2]) - (m[1] + m[3]);
            }
        }
        s.run_until(SimTime::from_millis(3000)).unwrap();
        let t = s.world().truth(0).unwrap();
        let q = t.body.position_ned_m;
        match k {
            0 => {
                assert!(min_pitch < -2f64.to_radians(), "pitch {min_pitch}");
                assert!(q.x > 0.2, "x {}", q.x);
            }
            1 => {
                assert!(max_roll > 2f64.to_radians(), "roll {max_roll}");
                assert!(q.y > 0.2, "y {}", q.y);
            }
            2 => {
                assert!(yaw_cmd_diff > 0, "CCW pair not sped up: {yaw_cmd_diff}");
                assert!((t.state12.psi - 0.3).abs() < 0.05, "yaw {}", t.state12.psi);
            }
            _ => assert!(q.z < -1.2, "z {}", q.z),
        }
    }
}

#[test]
fn takes_off_from_the_floor_with_the_table_4_1_routine() {
    let mut s = Scenario::new(WorldConfig::default(), |_| FirmwareConfig::default()).unwrap();
    assert!(s.world().truth(0).unwrap().grounded);
    let target = [0.0, 0.0, -0.5];
    // The routine flies with the thrust controller off (thesis 4.1.4.2).
    let r = send(&mut s, 10, 2, &[0]).unwrap();
    assert_eq!(r.payload.as_slice(), &[0, 0]);
    assert!(!s.log(0).unwrap().thrust_controller);
    s.set_setpoint(0, setpoint(target, 0.0, 19_000)).unwrap();
    s.run_until(SimTime::from_millis(1000)).unwrap();
    // 19000 spins the rotors up but does not lift the vehicle.
    assert!(s.world().truth(0).unwrap().grounded);
    s.set_setpoint(0, setpoint(target, 0.0, 54_000)).unwrap();
    let mut t_up = None;
    while s.now() < SimTime::from_millis(4000) {
        s.step().unwrap();
        if s.world().truth(0).unwrap().body.position_ned_m.z < -0.3 {
            t_up = Some(s.now());
            break;
        }
    }
    let t_up = t_up.expect("never reached 0.3 m");
    s.set_setpoint(0, setpoint(target, 0.0, 50_000)).unwrap();
    let r = send(&mut s, 10, 2, &[1]).unwrap();
    assert_eq!(r.payload.as_slice(), &[1, 0]);
    // 50000 is well above this vehicle's hover trim (≈ 43 800 before eq 5.2's scale at the
    // loaded 3.84 V): the z loop's proportional term (-10000 per m) first holds it ≈ 0.6 m
    // high, and its integral (ki -2000, a 5 s time constant) walks the excess off.
    let mut highest: f64 = 0.0;
    let end = t_up.saturating_add_nanos(20_000_000_000);
    while s.now() < end {
        s.step().unwrap();
        highest = highest.min(s.world().truth(0).unwrap().body.position_ned_m.z);
    }
    let p = s.world().truth(0).unwrap().body.position_ned_m;
    assert!(
        (p - Vec3::new(0.0, 0.0, -0.5)).norm() < 0.05,
        "20 s after the switch: {p:?}"
    );
    assert!(highest > -1.2, "overshot to {highest}");
    assert_eq!(s.log(0).unwrap().mode, FlightMode::Fly);
}

#[test]
fn watchdog_descends_after_300_ms_and_lands_on_its_own() {
    let (mut s, _) = hovering(FirmwareConfig::default(), WorldConfig::default(), -1.5);
    s.run_until(SimTime::from_millis(5000)).unwrap();
    s.set_position_feed(0, false).unwrap();
    let last = s.positions_sent(0);
    let z0 = pos(&s).z;
    s.run_until(SimTime::from_millis(5250)).unwrap();
    assert_eq!(s.log(0).unwrap().mode, FlightMode::Fly);
    s.run_until(SimTime::from_millis(5400)).unwrap();
    assert_eq!(s.log(0).unwrap().mode, FlightMode::Fallback);
    // Past the thesis's 2 s cut: still descending under control.
    s.run_until(SimTime::from_millis(7100)).unwrap();
    let l = s.log(0).unwrap();
    assert_eq!(l.mode, FlightMode::Fallback);
    assert!(l.motors.iter().all(|&m| m > 20_000), "{:?}", l.motors);
    let t = s.world().truth(0).unwrap();
    assert!(t.state12.phi.abs() < 0.1 && t.state12.theta.abs() < 0.1);
    assert!(
        t.body.position_ned_m.z > z0 + 0.1,
        "not descending: {}",
        t.body.position_ned_m.z
    );
    assert!(
        t.velocity_ned_m_s.z > 0.1 && t.velocity_ned_m_s.z < 0.5,
        "descent rate: {}",
        t.velocity_ned_m_s.z
    );
    // It ends on the floor with a touchdown, well inside its budget (1.5 m: 9.5 s).
    while s.log(0).unwrap().mode == FlightMode::Fallback {
        assert!(s.now() < SimTime::from_millis(15_000), "no touchdown");
        s.step().unwrap();
    }
    let l = s.log(0).unwrap();
    assert_eq!(l.mode, FlightMode::Idle);
    assert_eq!(l.motors, [0; 4]);
    assert!(pos(&s).z > -0.01, "touchdown in the air: {}", pos(&s).z);
    assert_eq!(l.counters.watchdog_fallbacks, 1);
    assert_eq!(
        (l.counters.watchdog_landings, l.counters.watchdog_cuts),
        (1, 0)
    );
    assert_eq!(s.positions_sent(0), last);
    // Positions coming back do not restart the motors without a new setpoint.
    s.set_position_feed(0, true).unwrap();
    let back = s.now();
    s.run_until(SimTime(back.0 + 300_000_000)).unwrap();
    assert_eq!(s.log(0).unwrap().motors, [0; 4]);
}

#[test]
fn pid_to_sgsf_switch_in_hover_is_bumpless() {
    let cfg = FirmwareConfig::default().with_sgsf_xy_halved();
    let (mut s, _) = hovering(cfg, quiet(), -1.0);
    s.run_until(SimTime::from_millis(3000)).unwrap();
    let before = s.world().truth(0).unwrap().motor_commands;
    // Natural step-to-step change for scale.
    s.step().unwrap();
    let natural = s.world().truth(0).unwrap().motor_commands;
    let r = send(&mut s, 10, 0, &[1, 2]).unwrap();
    assert_eq!(r.payload.as_slice(), &[1, 2, 0]);
    s.step().unwrap();
    let after = s.world().truth(0).unwrap().motor_commands;
    assert_eq!(s.log(0).unwrap().controller, ControllerType::Sgsf);
    let jump = |a: [u16; 4], b: [u16; 4]| {
        a.iter()
            .zip(b)
            .map(|(&x, y)| (i32::from(x) - i32::from(y)).abs())
            .max()
            .unwrap()
    };
    let natural_d = jump(before, natural);
    let switch_d = jump(natural, after);
    assert!(
        switch_d <= natural_d.max(5) * 3,
        "switch moved a motor by {switch_d} (natural {natural_d})"
    );
    s.run_until(SimTime::from_millis(5000)).unwrap();
    assert!((pos(&s) - Vec3::new(0.0, 0.0, -1.0)).norm() < 0.05);
}

fn flight_hash(seed: u64) -> (u64, sim::firmware::FirmwareLog) {
    let world = WorldConfig {
        seed,
        ..WorldConfig::default()
    };
    let (mut s, base) = hovering(FirmwareConfig::default(), world, -1.0);
    s.run_until(SimTime::from_millis(1000)).unwrap();
    s.set_setpoint(0, setpoint([0.3, -0.2, -1.2], 0.4, base))
        .unwrap();
    s.run_until(SimTime::from_millis(5000)).unwrap();
    (s.world().state_hash(), s.log(0).unwrap())
}

#[test]
fn same_seed_same_firmware_flight() {
    let (a, la) = flight_hash(42);
    let (b, lb) = flight_hash(42);
    assert_eq!(a, b);
    assert_eq!(la, lb);
    let (c, _) = flight_hash(43);
    assert_ne!(a, c);
}

#[test]
fn port_11_computation_runs_on_its_own_schedule_with_uwb_ranges() {
    let world = WorldConfig {
        uwb: Some(UwbConfig {
            target_position_ned_m: Vec3::new(1.0, 0.0, 0.0),
            ..UwbConfig::default()
        }),
        ..WorldConfig::default()
    };
    let (mut s, _) = hovering(FirmwareConfig::default(), world, -1.0);
    let r = send(&mut s, 11, 2, &[0x00, 1]).unwrap();
    assert_eq!(r.payload.as_slice(), &[0, 0]);
    s.run_until(SimTime::from_millis(1000)).unwrap();
    let c = s.controller(0).unwrap();
    // 100 Hz for about 1 s (the first step needs a position and a range).
    let n = c.counters().computation_packets;
    assert!((95..=101).contains(&n), "{n} computation packets");
    let l = c.log();
    assert_eq!(u64::from(l.computation_steps), n);
    let last = s.world_mut().poll_uwb(0).unwrap().unwrap();
    assert_eq!(l.localization.range_m, last.range_m as f32);
    assert!(
        (last.true_range_m - 2f64.sqrt()).abs() < 0.05,
        "{}",
        last.true_range_m
    );
}

#[test]
fn bad_packets_are_statuses_not_panics() {
    let mut s = Scenario::new(WorldConfig::default(), |_| FirmwareConfig::default()).unwrap();
    assert!(send(&mut s, 3, 0, &[1, 2, 3]).is_none());
    assert!(send(&mut s, 12, 0, &[0; 5]).is_none());
    let r = send(&mut s, 10, 0, &[1, 9]).unwrap();
    assert_eq!(r.payload.as_slice(), &[1, 1, 22]); // EINVAL, PID stays active
    let c = s.controller(0).unwrap();
    assert_eq!(c.counters().unhandled, 1);
    assert_eq!(c.counters().rejected, 2);
    assert_eq!(c.log().counters.rejected, 2);
    let fw = c.firmware_mut();
    let r = fw.handle_packet(SimTime::ZERO, 12, 0, &[0; 31]);
    assert_eq!(r.status, Errno::E2big);
    let r = fw.handle_packet(
        SimTime::ZERO,
        12,
        0,
        &encode_position([f32::NAN, 0.0, 0.0], 0.0),
    );
    assert_eq!(r.status, Errno::Einval);
    assert!(matches!(
        Firmware::new(FirmwareConfig {
            position_timeout_ms: 0,
            ..FirmwareConfig::default()
        }),
        Err(FirmwareError::InvalidConfig { .. })
    ));
}

#[test]
fn reply_queue_is_bounded_and_drops_the_oldest() {
    let mut c = FirmwareController::new(FirmwareConfig::default()).unwrap();
    let query = crtp::RawPacket {
        header: crtp::Header::new(crtp::Port::CONTROLLER, crtp::Channel::C0),
        payload: [0u8].into_iter().collect(),
    };
    for _ in 0..TX_QUEUE_CAPACITY + 5 {
        c.handle_packet(SimTime::ZERO, &query);
    }
    assert_eq!(c.counters().tx_dropped, 5);
    let mut n = 0;
    while c.poll_packet(SimTime::ZERO).is_some() {
        n += 1;
    }
    assert_eq!(n, TX_QUEUE_CAPACITY);
}

proptest::proptest! {
    #![proptest_config(proptest::prelude::ProptestConfig::with_cases(512))]
    /// Whatever arrives on whatever port, the core answers with a status and at most a 30-byte
    /// reply, and the next stabilizer step still produces commands.
    #[test]
    fn arbitrary_packets_never_panic(
        port in 0u8..16,
        channel in 0u8..4,
        payload in proptest::collection::vec(proptest::prelude::any::<u8>(), 0..40),
        gyro in proptest::prelude::any::<[f32; 3]>(),
        vbat in proptest::prelude::any::<f32>(),
    ) {
        let mut fw = Firmware::new(FirmwareConfig::default()).unwrap();
        let r = fw.handle_packet(SimTime::from_millis(1), port, channel, &payload);
        proptest::prop_assert!(r.reply.as_ref().is_none_or(|p| p.len() <= 30));
        if payload.len() > 30 {
            proptest::prop_assert_eq!(r.status, Errno::E2big);
        }
        let imu = sim::ImuSample {
            time: SimTime::from_millis(2),
            gyro_sensor_rad_s: gyro,
            accel_sensor_m_s2: [0.0, 0.0, 9.81],
        };
        let _ = fw.step_500hz(SimTime::from_millis(2), &imu, vbat);
        fw.set_range(SimTime::from_millis(2), vbat);
        let _ = fw.computation_step(SimTime::from_millis(3));
        let _ = fw.log();
    }
}

/// How a fallback ended: the fastest descent before touchdown, when the vehicle touched the
/// floor, and what the firmware said afterwards.
struct Touchdown {
    speed: f64,
    at: SimTime,
    mode: FlightMode,
    landings: u32,
    cuts: u32,
}

/// Positions cut while hovering at `height` m (at t = 6 s, after the vertical estimator has
/// had the time it has on a vehicle that sat on the floor and took off under mocap): the fastest the vehicle moves down
/// before it touches the floor, and what the watchdog did (`docs/firmware.md`, "Port 12 and
/// the position watchdog").
fn touchdown_after_a_cut(cfg: FirmwareConfig, world: WorldConfig, height: f64) -> Touchdown {
    let (mut s, _) = hovering(cfg, world, -height);
    s.run_until(SimTime::from_millis(6000)).unwrap();
    s.set_position_feed(0, false).unwrap();
    let mut vz_max: f64 = 0.0;
    let mut touched: Option<SimTime> = None;
    while s.now() < SimTime::from_millis(24_000) {
        s.step().unwrap();
        let t = s.world().truth(0).unwrap();
        if touched.is_none() {
            vz_max = vz_max.max(t.velocity_ned_m_s.z);
            if t.body.position_ned_m.z > -0.01 {
                touched = Some(s.now());
            }
        }
        let log = s.log(0).unwrap();
        if let Some(at) = touched {
            if log.mode != FlightMode::Fallback || s.now().0 > at.0 + 3_000_000_000 {
                return Touchdown {
                    speed: vz_max,
                    at,
                    mode: log.mode,
                    landings: log.counters.watchdog_landings,
                    cuts: log.counters.watchdog_cuts,
                };
            }
        }
    }
    panic!("never touched down from {height} m");
}

/// The numbers `docs/firmware.md` ("Port 12 and the position watchdog") quotes: the fallback's
/// closed-loop descent brings a vehicle whose positions stop at 0.5, 1 or 2 m down at or under
/// 0.5 m/s, with the default (noisy, biased) IMU and mocap, over 8 seeds, and ends in a
/// touchdown (motors off, a landing counted), not a cut.
#[test]
fn a_fall_under_the_watchdog_touches_down_slowly() {
    for height in [0.5, 1.0, 2.0] {
        let mut worst: f64 = 0.0;
        let mut latest = SimTime::ZERO;
        for seed in 0..8 {
            let world = WorldConfig {
                seed,
                ..WorldConfig::default()
            };
            let t = touchdown_after_a_cut(FirmwareConfig::default(), world, height);
            assert!(
                t.speed <= 0.5,
                "{height} m, seed {seed}: {:.3} m/s at {:?}",
                t.speed,
                t.at
            );
            assert_eq!(t.mode, FlightMode::Idle, "{height} m, seed {seed}");
            assert_eq!((t.landings, t.cuts), (1, 0), "{height} m, seed {seed}");
            worst = worst.max(t.speed);
            latest = latest.max(t.at);
        }
        println!("{height} m: worst {worst:.3} m/s over 8 seeds, last touchdown at {latest:?}");
    }
}

/// The same with an ideal IMU and mocap, for the docs' noise-free figure, and the old ramp's
/// failure mode kept out: a vehicle never touches down faster than the target plus 0.15 m/s.
#[test]
fn a_1_m_fall_without_noise_touches_down_near_the_target_rate() {
    let t = touchdown_after_a_cut(FirmwareConfig::default(), quiet(), 1.0);
    println!("1 m, quiet: {:.3} m/s at {:?}", t.speed, t.at);
    assert!(t.speed <= 0.45, "{:.3} m/s at {:?}", t.speed, t.at);
    assert!(t.speed >= 0.2, "{:.3} m/s at {:?}", t.speed, t.at);
    assert_eq!((t.mode, t.landings), (FlightMode::Idle, 1));
}

/// Issue 14, chaos seed 8: positions lost in the middle of a manoeuvre. A 0.3 m step forward
/// pitches the vehicle about 13° and it is still accelerating (0.5 m/s) when the positions stop,
/// 50 ms in; the fallback starts 300 ms later. The old fallback commanded level on an estimate
/// that Mahony's accelerometer correction pulled level while the vehicle was still over (drag-free,
/// the accelerometer reads only thrust along body z), and it touched down 3.3-3.5 m away over
/// these seeds. Now the gyro alone carries the attitude once positions are stale, and the
/// fallback brakes back to its entry point on the dead-reckoned position and velocity
/// (`docs/firmware.md`, "The fallback's attitude and position hold").
///
/// The bound, 0.6 m from where the positions stopped, over 8 seeds of the default noisy IMU and
/// mocap: the core flies the manoeuvre blind for 300 ms before the fallback (about 0.1 m), the
/// hold brakes about 0.6 m/s at up to 20° after the attitude loop turns round (about 0.15 m),
/// and what is left is the attitude error the estimate brings in from FLY (0.7° in the worst
/// seed: 0.1 m/s² over the 2 s down, a quarter of a metre). Measured: 0.28-0.54 m. The
/// vehicle must also be level once it has braked: at most 3° from 1.5 s into the fallback until
/// it touches down (measured: up to 1.7°); the old one was still 7° over at the floor.
#[test]
fn a_fallback_entered_mid_manoeuvre_levels_and_stays_near() {
    for seed in 0..8 {
        let world = WorldConfig {
            seed,
            ..WorldConfig::default()
        };
        let (mut s, base) = hovering(FirmwareConfig::default(), world, -0.5);
        s.run_until(SimTime::from_millis(3000)).unwrap();
        s.set_setpoint(0, setpoint([0.3, 0.0, -0.5], 0.0, base))
            .unwrap();
        s.run_until(SimTime::from_millis(3050)).unwrap();
        s.set_position_feed(0, false).unwrap();
        let p0 = pos(&s);
        let mut fallback_at = None;
        let mut tilt_late: f64 = 0.0;
        while s.now() < SimTime::from_millis(8000) {
            s.step().unwrap();
            let t = s.world().truth(0).unwrap();
            if fallback_at.is_none() && s.log(0).unwrap().mode == FlightMode::Fallback {
                fallback_at = Some(s.now());
            }
            let braked = fallback_at.is_some_and(|at| s.now().0 > at.0 + 1_500_000_000);
            if braked && !t.grounded {
                tilt_late = tilt_late.max(t.state12.theta.abs().max(t.state12.phi.abs()));
            }
        }
        let log = s.log(0).unwrap();
        let d = pos(&s) - p0;
        let drift = (d.x * d.x + d.y * d.y).sqrt();
        println!(
            "seed {seed}: {drift:.2} m from where positions stopped, up to {:.1}° once braked",
            tilt_late.to_degrees()
        );
        assert!(fallback_at.is_some(), "seed {seed}: no fallback");
        assert_eq!(
            (log.mode, log.counters.watchdog_landings),
            (FlightMode::Idle, 1),
            "seed {seed}: the fallback did not end in a touchdown"
        );
        assert!(
            drift < 0.6 && tilt_late < 3f64.to_radians(),
            "seed {seed}: drifted {drift:.2} m, tilted up to {:.1}° from 1.5 s into the fallback",
            tilt_late.to_degrees()
        );
    }
}

/// Positions cut during a take-off's climb (`docs/firmware.md`, "The fallback's descent"):
/// table 4.1's routine (19000 for 1 s, 54000 to 0.3 m, then the z loop to 0.5 m on the final
/// base thrust), positions gone 0, 100 or 300 ms after the vehicle came within 5 cm of the
/// hover height, still climbing at up to 1.2 m/s. With the final base thrust trimmed (43805,
/// `radiod`'s `Config::sim`) and untrimmed (50000, the thesis's), every one touches down at
/// or under 0.5 m/s and ends in a landing. Before the descent loop started at the hover
/// command, the trimmed take-off cut off at arrival came down at 0.51 m/s and the untrimmed
/// ones at 0.56–0.64 m/s, each in a budget cut (the budget was for the height at the entry,
/// and the vehicle climbed on the last command for up to 0.8 m more).
#[test]
fn a_mocap_cut_in_the_take_off_climb_touches_down_slowly() {
    for base in [43_805u16, 50_000] {
        for cut_after_ms in [0u64, 100, 300] {
            let mut s =
                Scenario::new(WorldConfig::default(), |_| FirmwareConfig::default()).unwrap();
            let target = [0.0, 0.0, -0.5];
            send(&mut s, 10, 2, &[0]).unwrap();
            s.set_setpoint(0, setpoint(target, 0.0, 19_000)).unwrap();
            s.run_until(SimTime::from_millis(1000)).unwrap();
            s.set_setpoint(0, setpoint(target, 0.0, 54_000)).unwrap();
            while pos(&s).z > -0.3 {
                s.step().unwrap();
            }
            s.set_setpoint(0, setpoint(target, 0.0, base)).unwrap();
            send(&mut s, 10, 2, &[1]).unwrap();
            while (pos(&s).z + 0.5).abs() > 0.05 {
                s.step().unwrap();
            }
            let climb = -s.world().truth(0).unwrap().velocity_ned_m_s.z;
            let at = s.now().saturating_add_nanos(cut_after_ms * 1_000_000);
            s.run_until(at).unwrap();
            s.set_position_feed(0, false).unwrap();
            let mut fastest: f64 = 0.0;
            let mut touched = None;
            while s.now() < at.saturating_add_nanos(15_000_000_000) {
                s.step().unwrap();
                let t = s.world().truth(0).unwrap();
                if touched.is_none() {
                    fastest = fastest.max(t.velocity_ned_m_s.z);
                    if t.grounded {
                        touched = Some(s.now());
                    }
                }
                if touched.is_some() && s.log(0).unwrap().mode != FlightMode::Fallback {
                    break;
                }
            }
            let log = s.log(0).unwrap();
            let case =
                format!("base {base}, cut {cut_after_ms} ms after arrival ({climb:.2} m/s up)");
            println!("{case}: down at up to {fastest:.3} m/s, touched at {touched:?}");
            assert!(touched.is_some(), "{case}: never touched down");
            assert!(fastest <= 0.5, "{case}: {fastest:.3} m/s");
            assert_eq!(log.mode, FlightMode::Idle, "{case}");
            let c = log.counters;
            assert_eq!((c.watchdog_landings, c.watchdog_cuts), (1, 0), "{case}");
        }
    }
}

/// The PID→SGSF switch in a hover with the default world's mocap noise (0.5 mm) and IMU
/// noise and bias. With noisy positions PID's attitude commands swing by hundreds of units
/// from one 500 Hz step to the next. A transfer that matched the last step's command kept
/// that one sample in SGSF's integrators as a steady offset: seeds 0 and 1 tilted 8.2° and
/// 11.6° within 0.5 s (PID alone: 0.4° at most). The transfer matches the attitude commands
/// smoothed over about 0.1 s (`RFW_TRANSFER_LP_TAU_S`): 5.7° at most. What is left is SGSF's own
/// response to the noisy velocity (`docs/firmware.md`, "SGSF").
#[test]
fn a_switch_to_sgsf_with_mocap_noise_does_not_keep_one_noisy_command() {
    let mut worst: f64 = 0.0;
    for seed in 0..6 {
        let world = WorldConfig {
            seed,
            ..WorldConfig::default()
        };
        let cfg = FirmwareConfig::default().with_sgsf_xy_halved();
        let (mut s, _) = hovering(cfg, world, -0.6);
        s.run_until(SimTime::from_millis(3000)).unwrap();
        let r = send(&mut s, 10, 0, &[1, 2]).unwrap();
        assert_eq!(r.payload.as_slice(), &[1, 2, 0]);
        let mut tilt: f64 = 0.0;
        while s.now() < SimTime::from_millis(3500) {
            s.step().unwrap();
            let t = s.world().truth(0).unwrap();
            tilt = tilt.max(t.state12.theta.abs().max(t.state12.phi.abs()));
        }
        assert_eq!(s.log(0).unwrap().controller, ControllerType::Sgsf);
        println!(
            "seed {seed}: up to {:.1}° in the 0.5 s after the switch",
            tilt.to_degrees()
        );
        worst = worst.max(tilt);
    }
    assert!(
        worst < 7f64.to_radians(),
        "tilted up to {:.1}° in the 0.5 s after a switch",
        worst.to_degrees()
    );
}

/// The worst sink speed (m/s, down positive), the height lost (m) and the lowest hover
/// command over the `ms` after a sag of `drop_v` hits a vehicle hovering at 0.5 m.
fn sink_under_a_sag(drop_v: f64, ms: u64) -> (f64, f64, Option<u16>) {
    let (mut s, _) = hovering(FirmwareConfig::default(), WorldConfig::default(), -0.5);
    s.run_until(SimTime::from_millis(2000)).unwrap();
    let z0 = pos(&s).z;
    s.world_mut().set_battery_fault_drop_v(0, drop_v).unwrap();
    let (mut sink, mut lost, mut hover) = (0.0f64, 0.0f64, Some(u16::MAX));
    while s.now() < SimTime::from_millis(2000 + ms) {
        s.step().unwrap();
        let t = s.world().truth(0).unwrap();
        sink = sink.max(t.velocity_ned_m_s.z);
        lost = lost.max(t.body.position_ned_m.z - z0);
        hover = hover.min(s.world().hover_command(0).unwrap());
    }
    (sink, lost, hover)
}

/// A sag that leaves full command just able to carry the weight (chaos seeds 60 and 898: 1.18 V
/// off a 4.0 V pack, 2.5-2.6 V loaded, hover at 95 % of full command): eq. 5.2's line, below its
/// 3.2 V range, gave 1.30 where the motors needed 1.40 to keep their thrust, the z loop had to
/// make up 8 % of the hover thrust on its own, and the vehicle sank at 0.4 m/s before the
/// motors saturated (in a landing at 0.3 m/s it was then past 0.5 m/s with no thrust left to
/// brake). The scale goes on as 1/V below 3.2 V: a 1.1 V sag at 0.5 m then cost 0.32 m at up
/// to 0.28 m/s, now 0.11 m at 0.10 m/s.
#[test]
fn a_deep_sag_that_full_command_can_carry_costs_only_a_few_cm() {
    let (sink, lost, hover) = sink_under_a_sag(1.1, 1500);
    assert!(
        hover.is_some_and(|h| h < u16::MAX),
        "hover possible: {hover:?}"
    );
    assert!(sink < 0.15, "sank at {sink:.3} m/s, lost {lost:.3} m");
    assert!(lost < 0.15, "lost {lost:.3} m (sank at {sink:.3} m/s)");
}
