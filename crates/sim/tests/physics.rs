//! Whole-world physics checks: hover, free fall, ground contact, torque signs through the mixer,
//! step-size consistency, battery sag, the controller seam and input validation.

use sim::params::{CF2X, GRAVITY_M_S2, THESIS_240MAH, THESIS_NONE};
use sim::powertrain::mix_eq_5_3;
use sim::{
    ConfigError, FlightController, ImuConfig, ImuSample, Profile, Quat, QuatExt, RigidBodyState,
    SimTime, Vec3, World, WorldConfig, WorldError,
};

fn quiet(profile: Profile) -> WorldConfig {
    WorldConfig {
        profile,
        imu: ImuConfig::ideal(),
        mocap: None,
        ..WorldConfig::default()
    }
}

fn airborne(world: &mut World, i: usize, z: f64) {
    world
        .place_vehicle(i, RigidBodyState::at_rest(Vec3::new(0.0, 0.0, z), 0.0))
        .unwrap();
}

/// Puts vehicle `i` in the air with its rotors already at the steady state of `cmd`.
fn hovering(world: &mut World, i: usize, z: f64, cmd: u16, v_b: f64, profile: &Profile) {
    airborne(world, i, z);
    let pt = sim::powertrain::Powertrain::new(profile);
    world
        .set_rotor_speeds(i, [pt.steady_state_speed_rad_s(cmd, v_b); 4])
        .unwrap();
    world.set_motor_commands(i, [cmd; 4]).unwrap();
}

#[test]
fn hover_command_holds_altitude_on_the_bench_supply() {
    // thesis-none at 3.7 V: m·g = 0.0211 · 9.81 = 0.20699 N; ω = √(0.20699 / (4 · 1.7449e-8))
    // = 1722.1 rad/s; u·V = 1722.1/1466.1 + 1.1·(0.0182 + 1466.1·1.6881e-10·1722.1²) = 2.0020 V;
    // command = 2.0020 / 3.7 · 65536 = 35 461 (rounded up).
    let mut w = World::new(quiet(THESIS_NONE)).unwrap();
    let cmd = w.hover_command(0).unwrap().unwrap();
    assert_eq!(cmd, 35_461);
    hovering(&mut w, 0, -1.0, cmd, 3.7, &THESIS_NONE);
    w.run_until(SimTime::from_millis(2000)).unwrap();
    let t = w.truth(0).unwrap();
    // Rounding the command up leaves a thrust surplus of < 1 count: drift of millimetres.
    assert!(
        (t.body.position_ned_m.z + 1.0).abs() < 0.01,
        "z = {}",
        t.body.position_ned_m.z
    );
    assert!(t.velocity_ned_m_s.norm() < 0.01);
    let hover_w = THESIS_NONE.hover_rotor_speed_rad_s();
    for om in t.rotor_speed_rad_s {
        assert!((om - hover_w).abs() < 0.1, "rotor {om} vs {hover_w}");
    }
    // A hovering vehicle's accelerometer reads the rotors carrying the weight: −g on body z.
    assert!((t.specific_force_body_m_s2.z + GRAVITY_M_S2).abs() < 1e-3);
}

#[test]
fn cf2x_hovers_on_its_own_map() {
    let mut w = World::new(quiet(CF2X)).unwrap();
    let cmd = w.hover_command(0).unwrap().unwrap();
    hovering(&mut w, 0, -1.0, cmd, 4.0, &CF2X);
    w.run_until(SimTime::from_millis(1000)).unwrap();
    let z = w.truth(0).unwrap().body.position_ned_m.z;
    assert!((z + 1.0).abs() < 0.02, "z = {z}");
}

#[test]
fn takes_off_from_the_floor_with_thrust_above_weight_and_lands_when_cut() {
    let mut w = World::new(quiet(THESIS_240MAH)).unwrap();
    assert!(w.truth(0).unwrap().grounded);
    w.set_motor_commands(0, [52_000; 4]).unwrap();
    w.run_until(SimTime::from_millis(1500)).unwrap();
    let t = w.truth(0).unwrap();
    assert!(
        !t.grounded && t.body.position_ned_m.z < -0.2,
        "z = {}",
        t.body.position_ned_m.z
    );
    w.set_motor_commands(0, [0; 4]).unwrap();
    for _ in 0..3000 {
        w.step().unwrap();
        assert!(w.truth(0).unwrap().body.position_ned_m.z <= 0.0);
    }
    let t = w.truth(0).unwrap();
    assert!(t.grounded && t.body.position_ned_m.z == 0.0);
}

#[test]
fn free_fall_accelerates_at_g_and_the_accelerometer_reads_zero() {
    let mut w = World::new(quiet(THESIS_240MAH)).unwrap();
    airborne(&mut w, 0, -5.0);
    w.run_until(SimTime::from_millis(500)).unwrap();
    let t = w.truth(0).unwrap();
    let expected = -5.0 + 0.5 * GRAVITY_M_S2 * 0.25;
    assert!(
        (t.body.position_ned_m.z - expected).abs() < 1e-9,
        "{}",
        t.body.position_ned_m.z
    );
    assert!((t.velocity_ned_m_s.z - GRAVITY_M_S2 * 0.5).abs() < 1e-9);
    let imu = w.poll_imu(0).unwrap().unwrap();
    assert!(
        imu.accel_body_m_s2().norm() < 1e-6,
        "{:?}",
        imu.accel_sensor_m_s2
    );
}

#[test]
fn resting_vehicle_stays_exactly_on_the_floor() {
    let mut w = World::new(quiet(THESIS_240MAH)).unwrap();
    let start = w.truth(0).unwrap().body;
    // Spinning, but below the weight: 20 000 counts ≈ 20 % of the weight.
    w.set_motor_commands(0, [20_000, 21_000, 20_000, 19_000])
        .unwrap();
    for _ in 0..10_000 {
        w.step().unwrap();
        let t = w.truth(0).unwrap();
        assert_eq!(t.body.position_ned_m, start.position_ned_m);
        assert!(t.grounded);
    }
    let t = w.truth(0).unwrap();
    assert_eq!(t.body.attitude, start.attitude);
    // On the floor the accelerometer reads +1 g on the sensor's (upward) z axis.
    let imu = w.poll_imu(0).unwrap().unwrap();
    assert!((imu.accel_sensor_m_s2[2] - 9.81).abs() < 1e-5);
    assert!(imu.accel_sensor_m_s2[0].abs() < 1e-6 && imu.accel_sensor_m_s2[1].abs() < 1e-6);
}

#[test]
fn dropped_vehicle_stops_at_the_floor() {
    let mut w = World::new(quiet(THESIS_240MAH)).unwrap();
    let mut s = RigidBodyState::at_rest(Vec3::new(0.3, -0.2, -1.0), 0.4);
    s.attitude = Quat::from_euler(0.2, -0.1, 0.4);
    s.velocity_body_m_s = s.attitude.rotate_inv(Vec3::new(0.5, 0.0, 0.0));
    w.place_vehicle(0, s).unwrap();
    let mut landed_at = None;
    for k in 0..1500 {
        w.step().unwrap();
        let t = w.truth(0).unwrap();
        assert!(
            t.body.position_ned_m.z <= 0.0,
            "through the floor at step {k}"
        );
        if t.grounded && landed_at.is_none() {
            landed_at = Some(k);
        }
    }
    // √(2·1/9.81) = 0.4515 s.
    let k = landed_at.expect("never landed");
    assert!((450..=453).contains(&k), "landed at step {k}");
    let t = w.truth(0).unwrap();
    assert_eq!(t.velocity_ned_m_s, Vec3::zeros());
    assert!(t.state12.phi.abs() < 1e-12 && t.state12.theta.abs() < 1e-12);
    assert!(
        (t.state12.psi - 0.4).abs() < 1e-9,
        "heading kept: {}",
        t.state12.psi
    );
}

/// Angular acceleration after 30 ms of a mixer input on top of hover, from rest.
fn response_to(u_a: f64, u_e: f64, u_r: f64) -> Vec3 {
    let mut w = World::new(quiet(THESIS_NONE)).unwrap();
    let hover = w.hover_command(0).unwrap().unwrap();
    hovering(&mut w, 0, -1.0, hover, 3.7, &THESIS_NONE);
    w.set_motor_commands(0, mix_eq_5_3(f64::from(hover), u_a, u_e, u_r))
        .unwrap();
    w.run_until(SimTime::from_millis(30)).unwrap();
    w.truth(0).unwrap().body.rate_body_rad_s
}

#[test]
fn positive_mixer_inputs_give_positive_body_accelerations() {
    let roll = response_to(1000.0, 0.0, 0.0);
    assert!(
        roll.x > 0.01 && roll.y.abs() < 1e-3 * roll.x && roll.z.abs() < 1e-3 * roll.x,
        "{roll:?}"
    );
    let pitch = response_to(0.0, 1000.0, 0.0);
    assert!(
        pitch.y > 0.01 && pitch.x.abs() < 1e-3 * pitch.y,
        "{pitch:?}"
    );
    // Errata 2: a positive u_R must produce a positive yaw torque.
    let yaw = response_to(0.0, 0.0, 1000.0);
    assert!(
        yaw.z > 0.0 && yaw.x.abs() < 1e-6 && yaw.y.abs() < 1e-6,
        "{yaw:?}"
    );
    let neg = response_to(0.0, 0.0, -1000.0);
    assert!(neg.z < 0.0);
}

#[test]
fn half_millisecond_steps_agree_with_one_millisecond_steps() {
    let run = |dt_ns: u64| {
        let mut cfg = quiet(THESIS_NONE);
        cfg.dt_ns = dt_ns;
        let mut w = World::new(cfg).unwrap();
        let hover = w.hover_command(0).unwrap().unwrap();
        hovering(&mut w, 0, -1.0, hover, 3.7, &THESIS_NONE);
        w.set_motor_commands(
            0,
            mix_eq_5_3(f64::from(hover) + 300.0, 200.0, -150.0, 400.0),
        )
        .unwrap();
        w.run_until(SimTime::from_millis(1000)).unwrap();
        w.truth(0).unwrap()
    };
    let (a, b) = (run(1_000_000), run(500_000));
    let dp = (a.body.position_ned_m - b.body.position_ned_m).norm();
    assert!(dp < 1e-5, "position differs by {dp} m");
    assert!((a.state12.psi - b.state12.psi).abs() < 1e-6);
}

#[test]
fn battery_sags_under_load_and_discharges() {
    let mut cfg = quiet(THESIS_240MAH);
    cfg.battery.discharge_speedup = 30.0;
    let mut w = World::new(cfg).unwrap();
    let rest = w.truth(0).unwrap().battery_voltage_v;
    assert!((rest - 4.10).abs() < 1e-9);
    w.set_motor_commands(0, [30_000; 4]).unwrap();
    w.run_until(SimTime::from_millis(500)).unwrap();
    let loaded = w.truth(0).unwrap();
    assert!(loaded.grounded);
    assert!(
        loaded.battery_current_a > 0.5,
        "current {}",
        loaded.battery_current_a
    );
    // The sag is resistive: open-circuit minus terminal is I·R_int (0.1 Ω).
    let sag = loaded.battery_open_circuit_v - loaded.battery_voltage_v;
    assert!(
        (sag - loaded.battery_current_a * 0.1).abs() < 1e-3,
        "sag {sag}"
    );
    assert!(loaded.battery_voltage_v < rest - sag * 0.99);
    w.run_until(SimTime::from_millis(10_500)).unwrap();
    let later = w.truth(0).unwrap();
    assert!(
        later.battery_soc < loaded.battery_soc - 0.1,
        "soc {}",
        later.battery_soc
    );
    assert!(later.battery_voltage_v < loaded.battery_voltage_v - 0.05);
    // Lower voltage, same command: slower rotors (the reason for thrust compensation, §5.3.1).
    assert!(later.rotor_speed_rad_s[0] < loaded.rotor_speed_rad_s[0]);
}

/// A toy rate damper, to show the seam end to end: IMU in sensor axes → body rates (appendix A's
/// conversion) → eq 5.3 → motors.
struct RateDamper {
    hover: f64,
    calls: u32,
}

impl FlightController for RateDamper {
    fn handle_imu(&mut self, _now: SimTime, imu: &ImuSample, battery_voltage_v: f32) -> [u16; 4] {
        assert!(battery_voltage_v > 3.0);
        self.calls += 1;
        let w = imu.gyro_body_rad_s();
        let k = 1000.0;
        mix_eq_5_3(self.hover, -k * w.x, -k * w.y, -k * w.z)
    }
}

#[test]
fn an_attached_controller_runs_at_the_imu_rate_and_damps_rates() {
    let mut w = World::new(quiet(THESIS_NONE)).unwrap();
    let hover = w.hover_command(0).unwrap().unwrap();
    hovering(&mut w, 0, -2.0, hover, 3.7, &THESIS_NONE);
    let mut s = w.truth(0).unwrap().body;
    s.rate_body_rad_s = Vec3::new(1.0, -0.8, 0.5);
    w.place_vehicle(0, s).unwrap();
    w.attach_controller(
        0,
        Box::new(RateDamper {
            hover: f64::from(hover),
            calls: 0,
        }),
    )
    .unwrap();
    assert!(w.controller_mut(0).is_some());
    w.run_until(SimTime::from_millis(1000)).unwrap();
    let rates = w.truth(0).unwrap().body.rate_body_rad_s;
    assert!(rates.norm() < 0.05, "rates not damped: {rates:?}");
    let _ = w.detach_controller(0).unwrap().unwrap();
    assert!(w.controller_mut(0).is_none());
}

/// Echoes each packet back with the time it arrived in its payload.
#[derive(Default)]
struct Echo {
    pending: Option<crtp::RawPacket>,
}

impl FlightController for Echo {
    fn handle_imu(&mut self, _now: SimTime, _imu: &ImuSample, _v: f32) -> [u16; 4] {
        [0; 4]
    }
    fn handle_packet(&mut self, now: SimTime, packet: &crtp::RawPacket) {
        let mut p = packet.clone();
        p.payload.clear();
        p.payload.extend(now.as_nanos().to_le_bytes());
        self.pending = Some(p);
    }
    fn poll_packet(&mut self, _now: SimTime) -> Option<crtp::RawPacket> {
        self.pending.take()
    }
}

#[test]
fn crtp_packets_reach_the_controller_and_come_back() {
    let mut w = World::new(WorldConfig {
        vehicle_count: 2,
        ..WorldConfig::default()
    })
    .unwrap();
    let pkt = crtp::RawPacket::parse(&[0x7c, 0x07, 1, 2, 3]).unwrap();
    assert_eq!(
        w.handle_packet(0, &pkt),
        Err(WorldError::NoController { index: 0 })
    );
    assert!(matches!(
        w.poll_packet(5),
        Err(WorldError::NoSuchVehicle { .. })
    ));
    w.attach_controller(1, Box::new(Echo::default())).unwrap();
    w.run_until(SimTime::from_millis(3)).unwrap();
    w.handle_packet(1, &pkt).unwrap();
    let back = w.poll_packet(1).unwrap().unwrap();
    assert_eq!(back.header, pkt.header);
    assert_eq!(back.payload.as_slice(), 3_000_000u64.to_le_bytes());
    assert_eq!(w.poll_packet(1).unwrap(), None);
}

#[test]
fn bad_inputs_are_errors_not_panics() {
    let mut w = World::new(WorldConfig::default()).unwrap();
    assert_eq!(
        w.set_motor_commands(3, [0; 4]),
        Err(WorldError::NoSuchVehicle { index: 3, count: 1 })
    );
    assert!(w.poll_imu(9).is_err() && w.truth(1).is_err());
    let mut s = RigidBodyState::at_rest(Vec3::zeros(), 0.0);
    s.position_ned_m.x = f64::NAN;
    assert!(matches!(
        w.place_vehicle(0, s),
        Err(WorldError::InvalidState { .. })
    ));
    let below = RigidBodyState::at_rest(Vec3::new(0.0, 0.0, 0.1), 0.0);
    assert!(w.place_vehicle(0, below).is_err());
    assert!(w.set_rotor_speeds(0, [f64::INFINITY; 4]).is_err());

    let bad = |f: fn(&mut WorldConfig)| {
        let mut c = WorldConfig::default();
        f(&mut c);
        World::new(c).unwrap_err()
    };
    assert!(matches!(
        bad(|c| c.dt_ns = 2_000_000),
        ConfigError::StepSize { .. }
    ));
    assert!(matches!(
        bad(|c| c.vehicle_count = 0),
        ConfigError::VehicleCount { .. }
    ));
    assert!(matches!(
        bad(|c| c.vehicle_count = sim::world::MAX_VEHICLES + 1),
        ConfigError::VehicleCount { .. }
    ));
    assert!(matches!(
        bad(|c| c.threads = 0),
        ConfigError::Threads { .. }
    ));
    assert!(matches!(
        bad(|c| c.threads = sim::world::MAX_THREADS + 1),
        ConfigError::Threads { .. }
    ));
    assert!(matches!(
        bad(|c| c.imu.rate_hz = 2000.0),
        ConfigError::SensorRate { .. }
    ));
    assert!(matches!(
        bad(|c| c.imu.rate_hz = f64::NAN),
        ConfigError::SensorRate { .. }
    ));
    assert!(matches!(
        bad(|c| c.profile.mass_kg = -1.0),
        ConfigError::Profile(_)
    ));
    assert!(matches!(
        bad(|c| c.grid_spacing_m = f64::NAN),
        ConfigError::Invalid { .. }
    ));
    assert!(matches!(
        bad(|c| c.mocap.as_mut().unwrap().latency_ns = 10_000_000_000),
        ConfigError::MocapLatency { .. }
    ));
}

#[test]
fn world_is_send_and_starts_valid() {
    // radiod runs the world inside a tokio task.
    fn assert_send<T: Send>() {}
    assert_send::<World>();
    let w = World::new(WorldConfig {
        vehicle_count: 50,
        ..WorldConfig::default()
    })
    .unwrap();
    w.check_invariants().unwrap();
}

#[test]
fn fleet_starts_on_a_named_grid() {
    let w = World::new(WorldConfig {
        vehicle_count: 5,
        grid_spacing_m: 0.5,
        ..WorldConfig::default()
    })
    .unwrap();
    let names: Vec<_> = (0..5)
        .map(|i| w.vehicle_name(i).unwrap().to_owned())
        .collect();
    assert_eq!(names, ["cf1", "cf2", "cf3", "cf4", "cf5"]);
    assert_eq!(w.vehicle_index("cf4"), Some(3));
    // 3 columns for 5 vehicles.
    let p = |i| w.truth(i).unwrap().body.position_ned_m;
    assert_eq!(p(0), Vec3::new(0.0, 0.0, 0.0));
    assert_eq!(p(2), Vec3::new(0.0, 1.0, 0.0));
    assert_eq!(p(4), Vec3::new(0.5, 0.5, 0.0));
    assert!((0..5).all(|i| w.truth(i).unwrap().grounded));
}

#[test]
fn a_compensated_hover_drains_the_battery_from_4v1_to_3v2() {
    // Thesis §5.3.1: "at the beginning of a flight the battery may be charged up to 4.1V, and
    // then at the end the battery may be down to 3.2V". Hover the 240 mAh vehicle with ideal
    // thrust compensation (the hover command for the present voltage), 60× discharge speed-up.
    let mut cfg = quiet(THESIS_240MAH);
    cfg.battery.discharge_speedup = 60.0;
    let mut w = World::new(cfg).unwrap();
    assert!((w.truth(0).unwrap().battery_voltage_v - 4.10).abs() < 1e-9);
    let cmd = w.hover_command(0).unwrap().unwrap();
    hovering(&mut w, 0, -1.0, cmd, 4.1, &THESIS_240MAH);
    let mut first_loaded = None;
    while w.truth(0).unwrap().battery_voltage_v > 3.2 && w.now() < SimTime::from_millis(20_000) {
        let cmd = w.hover_command(0).unwrap().unwrap();
        w.set_motor_commands(0, [cmd; 4]).unwrap();
        w.step().unwrap();
        first_loaded.get_or_insert(w.truth(0).unwrap().battery_voltage_v);
        let t = w.truth(0).unwrap();
        assert!(
            !t.grounded && (t.body.position_ned_m.z + 1.0).abs() < 0.1,
            "lost altitude at {}",
            w.now()
        );
    }
    let t = w.truth(0).unwrap();
    assert!(t.battery_voltage_v <= 3.2);
    let first = first_loaded.unwrap();
    assert!(
        first > 3.8 && first < 3.9,
        "loaded voltage at take-off {first}"
    );
    // Flight time at real speed: 60 × simulated time; a 240 mAh Crazyflie flies minutes.
    let minutes = w.now().as_secs_f64() * 60.0 / 60.0;
    eprintln!(
        "flight: {minutes:.2} min, take-off {first:.3} V, end soc {:.3}",
        t.battery_soc
    );
    assert!((3.0..7.0).contains(&minutes), "flight of {minutes} min");
    assert!(t.battery_soc < 0.1, "soc at 3.2 V: {}", t.battery_soc);
}
