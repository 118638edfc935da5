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
        flags: 0,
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
fn watchdog_descends_after_300_ms_and_cuts_after_2_s() {
    let (mut s, _) = hovering(FirmwareConfig::default(), WorldConfig::default(), -1.5);
    s.run_until(SimTime::from_millis(2000)).unwrap();
    s.set_position_feed(0, false).unwrap();
    let last = s.positions_sent(0);
    let z0 = pos(&s).z;
    s.run_until(SimTime::from_millis(2250)).unwrap();
    assert_eq!(s.log(0).unwrap().mode, FlightMode::Fly);
    s.run_until(SimTime::from_millis(2400)).unwrap();
    assert_eq!(s.log(0).unwrap().mode, FlightMode::Fallback);
    s.run_until(SimTime::from_millis(3900)).unwrap();
    let l = s.log(0).unwrap();
    assert_eq!(l.mode, FlightMode::Fallback);
    assert!(l.motors.iter().all(|&m| m > 20_000), "{:?}", l.motors);
    let t = s.world().truth(0).unwrap();
    // Level, and sinking slowly: the ramp loses 2 % of thrust command per second.
    assert!(t.state12.phi.abs() < 0.1 && t.state12.theta.abs() < 0.1);
    assert!(
        t.body.position_ned_m.z > z0 + 0.05,
        "not descending: {}",
        t.body.position_ned_m.z
    );
    assert!(
        t.velocity_ned_m_s.z < 1.5,
        "falling fast: {}",
        t.velocity_ned_m_s.z
    );
    s.run_until(SimTime::from_millis(4100)).unwrap();
    let l = s.log(0).unwrap();
    assert_eq!(l.mode, FlightMode::Cut);
    assert_eq!(l.motors, [0; 4]);
    assert_eq!(l.counters.watchdog_fallbacks, 1);
    assert_eq!(l.counters.watchdog_cuts, 1);
    assert_eq!(s.positions_sent(0), last);
    // Positions coming back do not restart the motors without a new setpoint.
    s.set_position_feed(0, true).unwrap();
    s.run_until(SimTime::from_millis(4300)).unwrap();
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

/// Positions cut while hovering at 1 m: the fastest the vehicle hits the floor, and when, under
/// the watchdog's fallback ramp and cut (`docs/firmware.md`, "Watchdog").
fn touchdown_after_a_cut_at_1_m(cfg: FirmwareConfig) -> (f64, SimTime) {
    let (mut s, _) = hovering(cfg, quiet(), -1.0);
    s.run_until(SimTime::from_millis(2000)).unwrap();
    s.set_position_feed(0, false).unwrap();
    let mut vz_max: f64 = 0.0;
    while s.now() < SimTime::from_millis(12_000) {
        s.step().unwrap();
        let t = s.world().truth(0).unwrap();
        vz_max = vz_max.max(t.velocity_ned_m_s.z);
        if t.body.position_ned_m.z > -0.01 {
            return (vz_max, s.now());
        }
    }
    panic!("never touched down");
}

/// The numbers `docs/firmware.md` ("Watchdog") quotes. With the defaults (2 %/s down to 90 %,
/// cut at 2 s) a vehicle cut off at 1 m has sunk only a little when the motors stop, and falls
/// the rest: about 4 m/s. No ramp of this shape lands 1 m at 0.5 m/s before a 2 s cut (the
/// average speed alone would be 0.59 m/s); a 99 % floor with the cut at 8 s does (0.43 m/s).
#[test]
fn a_1_m_fall_under_the_watchdog_is_measured() {
    let (v, at) = touchdown_after_a_cut_at_1_m(FirmwareConfig::default());
    assert!(v > 3.5 && v < 4.5, "defaults: {v:.2} m/s at {at:?}");
    let (v, at) = touchdown_after_a_cut_at_1_m(FirmwareConfig {
        fallback_decay_per_s: 0.05,
        fallback_min_frac: 0.90,
        ..FirmwareConfig::default()
    });
    assert!(
        v > 2.5,
        "a steeper ramp before a 2 s cut: {v:.2} m/s at {at:?}"
    );
    let (v, at) = touchdown_after_a_cut_at_1_m(FirmwareConfig {
        fallback_decay_per_s: 0.02,
        fallback_min_frac: 0.99,
        position_cutoff_ms: 8000,
        ..FirmwareConfig::default()
    });
    assert!(v <= 0.5, "99 % floor, cut at 8 s: {v:.2} m/s at {at:?}");
    assert!(
        at < SimTime::from_millis(2000 + 8000),
        "cut before touchdown: {at:?}"
    );
}
