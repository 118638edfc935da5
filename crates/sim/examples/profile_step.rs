//! Steps N hovering vehicles (argument, default 50) for 1000/N million vehicle-steps: a target
//! for `perf record` and `time`.
//!
//!     cargo run --release -p sim --example profile_step -- 50
use sim::powertrain::Powertrain;
use sim::{RigidBodyState, UwbConfig, Vec3, World, WorldConfig};

fn main() {
    let n: usize = std::env::args()
        .nth(1)
        .and_then(|a| a.parse().ok())
        .unwrap_or(50)
        .clamp(1, 1024);
    let steps = 1_000_000 / n;
    let cfg = WorldConfig {
        vehicle_count: n,
        seed: 1,
        uwb: Some(UwbConfig::default()),
        ..WorldConfig::default()
    };
    let Ok(mut w) = World::new(cfg) else { return };
    let pt = Powertrain::new(&cfg.profile);
    for i in 0..n {
        let Ok(t) = w.truth(i) else { return };
        let p = t.body.position_ned_m;
        let _ = w.place_vehicle(i, RigidBodyState::at_rest(Vec3::new(p.x, p.y, -1.0), 0.0));
        let cmd = pt.hover_command(cfg.profile.mass_kg, 3.8).unwrap_or(40_000);
        let _ = w.set_rotor_speeds(i, [pt.steady_state_speed_rad_s(cmd, 3.85); 4]);
        let _ = w.set_motor_commands(i, [cmd; 4]);
    }
    for _ in 0..steps {
        if w.step().is_err() {
            return;
        }
        for i in 0..n {
            let _ = w.poll_imu(i);
            while let Ok(Some(_)) = w.poll_mocap(i) {}
            let _ = w.poll_uwb(i);
        }
    }
    println!("{:x}", w.state_hash());
    if std::env::var("PROFILE_STEP_DEBUG").is_ok() {
        for i in [0, n - 1] {
            if let Ok(t) = w.truth(i) {
                println!("{i}: {:?}", t.body);
            }
        }
    }
}
