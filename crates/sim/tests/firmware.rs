//! Firmware-in-the-loop: the C core (`firmware/core`) flies the simulated thesis-240mah
//! Crazyflie through [`sim::firmware::Scenario`] (mocap → port 12 ch 0 at 100 Hz, setpoints on
//! port 12 ch 1), as radiod would fly the real one.

use sim::firmware::{ControllerType, FirmwareConfig, FlightMode, Scenario};
use sim::{SimTime, Vec3, WorldConfig};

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
