//! Arbitrary configurations and inputs: `World::new` and `World::step` return errors, never panic.

use proptest::prelude::*;
use sim::{MocapConfig, RigidBodyState, UwbConfig, Vec3, World, WorldConfig};

fn any_f64() -> impl Strategy<Value = f64> {
    prop_oneof![
        any::<f64>(),
        -10.0f64..1000.0,
        Just(f64::NAN),
        Just(f64::INFINITY),
        Just(0.0),
        Just(1e-300),
    ]
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 64, ..ProptestConfig::default() })]

    #[test]
    fn arbitrary_configs_never_panic(
        dt_ns in prop_oneof![any::<u64>(), 40_000u64..1_100_000],
        n in 0usize..4,
        f in proptest::collection::vec(any_f64(), 14),
        latency_ns in any::<u64>(),
        slot_ns in any::<u64>(),
        seed in any::<u64>(),
    ) {
        let mut c = WorldConfig {
            dt_ns,
            vehicle_count: n,
            seed,
            grid_spacing_m: f[0],
            mocap: Some(MocapConfig {
                rate_hz: f[1],
                latency_ns,
                position_noise_std_m: f[2],
                attitude_noise_std_rad: f[3],
                dropout_probability: f[4],
            }),
            uwb: Some(UwbConfig {
                rate_hz: f[5],
                tdma_slot_ns: slot_ns,
                bias_m: f[6],
                noise_std_m: f[7],
                target_position_ned_m: Vec3::new(f[8], 0.0, 0.0),
            }),
            ..WorldConfig::default()
        };
        c.battery.initial_soc = f[9];
        c.battery.discharge_speedup = f[10];
        c.imu.rate_hz = f[11];
        c.imu.gyro_noise_density_rad_s_per_sqrt_hz = f[12];
        c.profile.mass_kg = f[13];
        if let Ok(mut w) = World::new(c) {
            for _ in 0..20 {
                // A diverging configuration must surface as an error, not a panic.
                if w.step().is_err() {
                    break;
                }
            }
        }
    }

    #[test]
    fn arbitrary_placements_never_panic(
        p in proptest::collection::vec(any_f64(), 13),
        rotors in proptest::collection::vec(any_f64(), 4),
    ) {
        let mut w = World::new(WorldConfig::default()).unwrap();
        let s = RigidBodyState {
            position_ned_m: Vec3::new(p[0], p[1], p[2]),
            velocity_body_m_s: Vec3::new(p[3], p[4], p[5]),
            attitude: sim::Quat::new(p[6], p[7], p[8], p[9]),
            rate_body_rad_s: Vec3::new(p[10], p[11], p[12]),
        };
        let _ = w.place_vehicle(0, s);
        let _ = w.set_rotor_speeds(0, [rotors[0], rotors[1], rotors[2], rotors[3]]);
        w.set_motor_commands(0, [u16::MAX; 4]).unwrap();
        for _ in 0..50 {
            if w.step().is_err() {
                break;
            }
        }
    }
}
