//! Sensors as seen through the world: rates, latency, dropouts, bias, seeded statistics.

use sim::params::THESIS_240MAH;
use sim::{
    ImuConfig, MocapConfig, Quat, QuatExt, RigidBodyState, SimTime, UwbConfig, Vec3, World,
    WorldConfig,
};

#[test]
fn imu_arrives_at_500_hz_in_sensor_axes() {
    let mut w = World::new(WorldConfig {
        imu: ImuConfig::ideal(),
        ..WorldConfig::default()
    })
    .unwrap();
    // Spinning about body x (roll) while falling: the gyro's sensor y axis sees −p.
    let mut s = RigidBodyState::at_rest(Vec3::new(0.0, 0.0, -10.0), 0.0);
    s.rate_body_rad_s = Vec3::new(0.5, 0.0, 0.0);
    w.place_vehicle(0, s).unwrap();
    let mut n = 0;
    for _ in 0..1000 {
        w.step().unwrap();
        if let Some(imu) = w.poll_imu(0).unwrap() {
            assert_eq!(imu.time, w.now());
            assert!(
                (imu.gyro_sensor_rad_s[1] + 0.5).abs() < 1e-6,
                "{:?}",
                imu.gyro_sensor_rad_s
            );
            assert!(imu.gyro_sensor_rad_s[0].abs() < 1e-6 && imu.gyro_sensor_rad_s[2].abs() < 1e-6);
            n += 1;
        }
    }
    assert_eq!(n, 500);
    assert_eq!(w.sensor_counters(0).unwrap().imu_overwritten, 0);
    // Not polling for two ticks overwrites one sample (latest wins) and counts it.
    for _ in 0..4 {
        w.step().unwrap();
    }
    assert_eq!(w.sensor_counters(0).unwrap().imu_overwritten, 1);
}

#[test]
fn imu_noise_matches_its_configuration_with_a_fixed_seed() {
    let imu = ImuConfig {
        gyro_bias_walk_rad_s_per_sqrt_s: 0.0,
        accel_bias_walk_m_s2_per_sqrt_s: 0.0,
        ..ImuConfig::default()
    };
    let mut w = World::new(WorldConfig {
        imu,
        seed: 1234,
        mocap: None,
        ..WorldConfig::default()
    })
    .unwrap();
    let truth = w.truth(0).unwrap();
    let mut acc = Vec::new();
    for _ in 0..20_000 {
        w.step().unwrap();
        if let Some(s) = w.poll_imu(0).unwrap() {
            acc.push(
                s.accel_body_m_s2() - truth.specific_force_body_m_s2 - truth.accel_bias_body_m_s2,
            );
        }
    }
    let n = acc.len() as f64;
    let sigma = imu.accel_noise_density_m_s2_per_sqrt_hz * (imu.rate_hz / 2.0).sqrt();
    for axis in 0..3 {
        let v: Vec<f64> = acc.iter().map(|a| a[axis]).collect();
        let mean = v.iter().sum::<f64>() / n;
        let sd = (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n).sqrt();
        // f32 rounding of the output adds ~1e-6 m/s²; the noise is ~0.046 m/s².
        assert!(
            mean.abs() < 4.0 * sigma / n.sqrt(),
            "axis {axis} mean {mean}"
        );
        assert!(
            (sd / sigma - 1.0).abs() < 0.05,
            "axis {axis} σ {sd} vs {sigma}"
        );
    }
    // The bias is drawn from the seed: non-zero and within a few σ₀.
    let b = truth.accel_bias_body_m_s2;
    assert!(b.norm() > 0.0 && b.norm() < 5.0 * imu.accel_bias_initial_std_m_s2);
}

#[test]
fn mocap_frames_arrive_after_their_latency_at_their_rate() {
    let mocap = MocapConfig {
        rate_hz: 100.0,
        latency_ns: 15_000_000,
        dropout_probability: 0.1,
        ..MocapConfig::default()
    };
    let mut w = World::new(WorldConfig {
        mocap: Some(mocap),
        seed: 5,
        ..WorldConfig::default()
    })
    .unwrap();
    // Falling from 10 m: each frame must show where the vehicle was at capture, not delivery.
    let mut s = RigidBodyState::at_rest(Vec3::new(0.2, 0.1, -10.0), 0.0);
    s.attitude = Quat::from_euler(0.0, 0.0, 0.8);
    w.place_vehicle(0, s).unwrap();
    let mut frames = 0;
    for _ in 0..1000 {
        w.step().unwrap();
        while let Some(f) = w.poll_mocap(0).unwrap() {
            let age = w.now().as_nanos() - f.captured_at.as_nanos();
            assert_eq!(age, mocap.latency_ns, "polled as soon as due");
            let t = f.captured_at.as_secs_f64();
            let z_then = -10.0 + 0.5 * 9.81 * t * t;
            assert!(
                (f.position_ned_m.z - z_then).abs() < 0.003,
                "z {} vs {}",
                f.position_ned_m.z,
                z_then
            );
            assert!((f.yaw_rad - 0.8).abs() < 0.02, "yaw {}", f.yaw_rad);
            frames += 1;
        }
    }
    let c = w.sensor_counters(0).unwrap();
    // Captures at 10, 20, …, 1000 ms; those after 985 ms are still in flight; ~10 % dropped.
    let captured = frames as u64 + c.mocap_dropouts;
    assert!((98..=99).contains(&captured), "captured {captured}");
    assert!(
        (3..=20).contains(&c.mocap_dropouts),
        "dropouts {}",
        c.mocap_dropouts
    );
    assert_eq!(c.mocap_overflows, 0);
}

#[test]
fn uwb_ranges_carry_the_configured_bias() {
    let target = Vec3::new(2.0, -1.0, -0.5);
    let uwb = UwbConfig {
        target_position_ned_m: target,
        ..UwbConfig::default()
    };
    let mut w = World::new(WorldConfig {
        uwb: Some(uwb),
        vehicle_count: 4,
        seed: 99,
        ..WorldConfig::default()
    })
    .unwrap();
    assert_eq!(w.uwb_target_position_ned_m(), Some(target));
    let mut errors = Vec::new();
    let mut first = [None; 4];
    for _ in 0..20_000 {
        w.step().unwrap();
        for (i, f) in first.iter_mut().enumerate() {
            if let Some(r) = w.poll_uwb(i).unwrap() {
                let p = w.truth(i).unwrap().body.position_ned_m;
                assert!((r.true_range_m - (p - target).norm()).abs() < 1e-12);
                errors.push(r.range_m - r.true_range_m);
                f.get_or_insert(r.time);
            }
        }
    }
    // TDMA: vehicle i ranges in the 4 ms slot i of each 16 ms frame.
    assert_eq!(
        first.map(|t| t.unwrap().as_nanos() / 1_000_000),
        [16, 20, 24, 28]
    );
    // 62.5 Hz × 20 s × 4 vehicles, less the last frame's slots 1–3 that fall after 20 s.
    assert_eq!(errors.len(), 5000 - 3);
    let n = errors.len() as f64;
    let mean = errors.iter().sum::<f64>() / n;
    let sd = (errors.iter().map(|e| (e - mean).powi(2)).sum::<f64>() / n).sqrt();
    assert!((mean - 0.3).abs() < 0.01, "bias {mean}");
    assert!((sd - 0.1).abs() < 0.005, "σ {sd}");
}

#[test]
fn profiles_change_the_vehicle_but_not_the_noise_streams() {
    let run = |profile| {
        let mut w = World::new(WorldConfig {
            profile,
            seed: 3,
            ..WorldConfig::default()
        })
        .unwrap();
        w.run_until(SimTime::from_millis(10)).unwrap();
        w.poll_imu(0).unwrap().unwrap()
    };
    let a = run(THESIS_240MAH);
    let b = run(sim::params::THESIS_380MAH);
    // Both at rest on the floor, same seed: the same readings.
    assert_eq!(a, b);
}
