//! Sans-IO tests of the guard: battery warning and landing, the geofence on measured poses.

use super::super::tests::{drain, fly, last_setpoint, ms, pose, ready};
use super::*;
use crate::fleet::core::{Command, Event, LeaseEnd, SessionCoreConfig, SessionError};

fn flying_with(config: SessionCoreConfig) -> (SessionCore, Duration) {
    let mut c = SessionCore::new(config);
    c.handle_event(ms(0), Event::Connected);
    c.handle_event(ms(0), Event::Initialized);
    let t = fly(&mut c);
    assert_eq!(c.state(), SessionState::Flying);
    (c, t)
}

fn flying() -> (SessionCore, Duration) {
    let mut c = ready();
    let t = fly(&mut c);
    (c, t)
}

/// Feed a hover pose and a battery reading every 100 ms from `from` to `to`.
fn hover_on(c: &mut SessionCore, from: Duration, to: Duration, volts: f32) -> Vec<Command> {
    let mut out = Vec::new();
    let mut t = from;
    while t <= to {
        c.handle_event(t, Event::Pose(pose(t, -0.5)));
        c.handle_event(t, Event::Battery { volts });
        out.extend(drain(c));
        t += ms(100);
    }
    out
}

#[test]
fn a_low_battery_warns_after_it_persists_then_lands_whatever_is_asked() {
    let (mut c, t0) = flying();
    // A short sag (a manoeuvre) below both thresholds changes nothing.
    hover_on(&mut c, t0, t0 + ms(500), 3.1);
    hover_on(&mut c, t0 + ms(600), t0 + ms(700), 3.9);
    assert_eq!(c.state(), SessionState::Flying);
    assert_eq!(c.status().reason, None);
    // Below the warning voltage for a second: a warning, still flying.
    hover_on(&mut c, t0 + ms(800), t0 + ms(2000), 3.25);
    assert_eq!(c.state(), SessionState::Flying);
    assert!(matches!(
        c.status().reason,
        Some(GuardReason::BatteryLow { volts }) if (volts - 3.25).abs() < 1e-6
    ));
    // Below the landing voltage for a second: landing, and the reason says why.
    hover_on(&mut c, t0 + ms(2100), t0 + ms(3200), 3.15);
    assert_eq!(c.state(), SessionState::Landing);
    let reason = c.status().reason.unwrap();
    assert!(
        matches!(reason, GuardReason::BatteryLand { .. }),
        "{reason:?}"
    );
    assert!(reason.to_string().contains("3.15 V"), "{reason}");
    // Nothing an operator or a lease asks brings it back up.
    assert!(c.hold(t0 + ms(3300)).is_err());
    let _ = c.end_lease(t0 + ms(3300), LeaseEnd::Hold);
    assert_eq!(c.state(), SessionState::Landing);
    assert!(matches!(
        c.go_to(t0 + ms(3300), [0.0, 0.0, -1.0], 0.0),
        Err(SessionError::FailedPrecondition(_))
    ));
    assert_eq!(c.state(), SessionState::Landing);
}

#[test]
fn a_takeoff_on_an_empty_battery_is_refused() {
    let mut c = ready();
    c.handle_event(ms(0), Event::Pose(pose(ms(0), 0.0)));
    c.handle_event(ms(0), Event::Battery { volts: 3.1 });
    let e = c.takeoff(ms(0)).unwrap_err();
    assert!(
        matches!(&e, SessionError::FailedPrecondition(m) if m.contains("3.10 V")),
        "{e:?}"
    );
    assert_eq!(c.state(), SessionState::Ready);
    c.handle_event(ms(10), Event::Battery { volts: 4.0 });
    c.takeoff(ms(10)).unwrap();
}

#[test]
fn the_thresholds_are_configurable() {
    let (mut c, t0) = flying_with(SessionCoreConfig {
        guard: GuardConfig {
            battery_warn_v: 3.8,
            battery_land_v: 3.6,
        },
        ..SessionCoreConfig::default()
    });
    hover_on(&mut c, t0, t0 + ms(1100), 3.5);
    assert_eq!(c.state(), SessionState::Landing);
}

fn fence_pose(t: Duration, y_ned: f32) -> crate::scheduler::Position {
    crate::scheduler::Position {
        y: y_ned,
        ..pose(t, -0.5)
    }
}

#[test]
fn outside_the_fence_by_more_than_the_margin_lands_at_the_nearest_point_inside() {
    let (mut c, t0) = flying();
    // World y = −2.05 (NED y = +2.05): outside by 5 cm, within the 10 cm margin.
    c.handle_event(t0, Event::Pose(fence_pose(t0, 2.05)));
    assert_eq!(c.state(), SessionState::Flying);
    assert_eq!(c.status().reason, None);
    // World y = −2.11, as in the report: 11 cm out.
    let t = t0 + ms(10);
    c.handle_event(t, Event::Pose(fence_pose(t, 2.11)));
    assert_eq!(c.state(), SessionState::Landing);
    let sp = last_setpoint(&drain(&mut c)).unwrap().0;
    assert!((sp[1] - 2.0).abs() < 1e-6, "the ramp starts inside: {sp:?}");
    assert!(matches!(
        c.status().reason,
        Some(GuardReason::OutsideFence { by_m, action: OnBreach::Land }) if (by_m - 0.11).abs() < 1e-3
    ));
    // Every later setpoint of the landing stays inside.
    for k in 1..50 {
        let t = t + ms(20 * k);
        c.handle_event(t, Event::Pose(fence_pose(t, 2.11)));
        if let Some((p, _, _)) = last_setpoint(&drain(&mut c)) {
            assert!(c.config().geofence.contains_ned(p.map(f64::from)), "{p:?}");
        }
    }
}

#[test]
fn on_breach_return_flies_back_inside_and_holds() {
    let mut config = SessionCoreConfig::default();
    config.geofence.on_breach = OnBreach::Return;
    let (mut c, t0) = flying_with(config);
    c.fly_to(
        t0,
        super::super::GoTo {
            pos_m: [0.1, 1.9, -0.5],
            yaw_rad: 0.0,
            relative: false,
            duration: Some(ms(5000)),
        },
    )
    .unwrap();
    // Above the top by 0.3 m.
    let t = t0 + ms(10);
    c.handle_event(t, Event::Pose(pose(t, -2.8)));
    assert_eq!(c.state(), SessionState::Flying);
    assert_eq!(
        c.status().motion,
        super::super::MotionKind::Idle,
        "the go-to stopped"
    );
    let sp = last_setpoint(&drain(&mut c)).unwrap().0;
    assert_eq!(sp, [0.1, -0.2, -2.5]);
    // It does not fire again while it comes back, and again after it was inside once.
    let t = t + ms(10);
    c.handle_event(t, Event::Pose(pose(t, -2.7)));
    assert!(last_setpoint(&drain(&mut c)).is_none());
    let t = t + ms(10);
    c.handle_event(t, Event::Pose(pose(t, -2.4)));
    let t = t + ms(10);
    c.handle_event(t, Event::Pose(pose(t, -2.7)));
    assert_eq!(last_setpoint(&drain(&mut c)).unwrap().0, [0.1, -0.2, -2.5]);
}

#[test]
fn outside_helpers() {
    let f = Geofence::default();
    assert_eq!(outside_by_m(&f, [0.0, 0.0, 1.0]), 0.0);
    assert!((outside_by_m(&f, [2.3, 0.0, 1.0]) - 0.3).abs() < 1e-9);
    assert!((outside_by_m(&f, [0.0, 0.0, -0.2]) - 0.2).abs() < 1e-9);
    assert_eq!(clamp_into_ned(&f, [3.0, 3.0, -3.0]), [2.0, 2.0, -2.5]);
    assert_eq!(clamp_into_ned(&f, [0.5, -0.5, -1.0]), [0.5, -0.5, -1.0]);
}

/// Chaos seeds 3, 13 and 44: a 0.9–1.1 V sag read 2.6–2.8 V in hover, and the guard waited
/// its second while the vehicle sank at full thrust, reported FLYING. A reading that far
/// under the landing voltage lands at once; one just under it still waits.
#[test]
fn a_reading_far_under_the_landing_voltage_lands_at_once() {
    let (mut c, t0) = flying();
    let land_v = GuardConfig::default().battery_land_v;
    hover_on(
        &mut c,
        t0,
        t0,
        land_v - BATTERY_CRITICAL_BELOW_LAND_V + 0.01,
    );
    assert_eq!(c.state(), SessionState::Flying);
    hover_on(&mut c, t0 + ms(100), t0 + ms(100), 2.6);
    assert_eq!(c.state(), SessionState::Landing);
    assert!(matches!(
        c.status().reason,
        Some(GuardReason::BatteryLand { volts }) if (volts - 2.6).abs() < 1e-6
    ));
}

/// Chaos seed 99: a 1.16 V sag left full command barely over the weight; the landing's ramp,
/// leading at the full landing speed, pulled enough thrust off for the vehicle to reach
/// 0.50 m/s before the sink rule held it, and full command could not brake it. While the
/// battery reads below the landing voltage, the ramp runs at half the landing speed; once the
/// reading is back above it, at the full speed again.
#[test]
fn a_landing_on_a_sagged_battery_descends_at_half_speed() {
    let (mut c, t0) = flying();
    hover_on(&mut c, t0, t0, 2.6);
    assert_eq!(c.state(), SessionState::Landing);
    let speed = SessionCoreConfig::default().landing_speed_mps;
    // The vehicle follows the ramp: 0.5 s of poses at the setpoint.
    let ramp = |c: &mut SessionCore, from: Duration| {
        let top = c.status().setpoint.unwrap().pos_m[2];
        let mut t = from;
        for _ in 0..50 {
            t += ms(10);
            let z = c.status().setpoint.unwrap().pos_m[2];
            c.handle_event(t, Event::Pose(pose(t, z)));
        }
        ((c.status().setpoint.unwrap().pos_m[2] - top) / 0.5, t)
    };
    let (sagged, t) = ramp(&mut c, t0);
    assert!(
        (sagged - speed * BATTERY_LANDING_SPEED_FACTOR).abs() < 0.02,
        "{sagged} m/s on a sagged battery"
    );
    c.handle_event(t, Event::Battery { volts: 3.7 });
    let (recovered, _) = ramp(&mut c, t);
    assert!((recovered - speed).abs() < 0.02, "{recovered} m/s");
}
