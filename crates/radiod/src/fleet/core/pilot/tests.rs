//! Unit tests of a flight flown through the stock commanders (a gateway client): the thrust
//! controller a stock flight needs, the state the firmware's reports show, and radiod taking
//! the flight over when it must act.

use super::super::tests::{drain, last_setpoint, ms, pose, ready};
use super::*;

fn fw(mode: u8) -> Event {
    Event::Firmware(FirmwareState::Thesis {
        mode,
        fallbacks: Some(0),
        cuts: Some(0),
        base_thrust: Some(if mode == MODE_FLY { 43805 } else { 0 }),
    })
}

fn thrust_control(cmds: &[Command]) -> Vec<bool> {
    cmds.iter()
        .filter_map(|c| match c {
            Command::ThrustControl { enable } => Some(*enable),
            _ => None,
        })
        .collect()
}

/// Piloted, with a pose at the floor and the firmware idle.
fn piloted() -> SessionCore {
    let mut c = ready();
    c.handle_event(ms(0), Event::Pose(pose(ms(0), 0.0)));
    c.handle_event(ms(0), fw(MODE_IDLE));
    c.pilot_begin(ms(0)).unwrap();
    c
}

/// A pilot's HLC takeoff to 0.5 m, the firmware and poses following it; returns the time
/// it is at the height.
fn takeoff(c: &mut SessionCore) -> Duration {
    c.pilot_intent(ms(10), PilotIntent::Takeoff { height_m: 0.5 });
    c.handle_event(ms(100), fw(MODE_FLY));
    let mut t = ms(100);
    for k in 1..=30u64 {
        t = ms(100 + 50 * k);
        c.handle_event(t, Event::Pose(pose(t, -(0.5f32.min(0.02 * k as f32)))));
    }
    t
}

/// Issue 16: radiod's startup leaves the thesis thrust controller off (its takeoff table
/// runs open loop in z and turns it on itself), and a stock commander's setpoints leave the
/// height to it: a gateway client's HLC takeoff climbed past 0.5 m to 2.5 m. The pilot's
/// flight turns it on, and the lease's end on the ground turns it back off.
#[test]
fn a_pilot_gets_the_thrust_controller_on_and_gives_it_back_off() {
    let mut c = ready();
    drain(&mut c);
    c.pilot_begin(ms(0)).unwrap();
    assert!(c.status().piloted);
    assert_eq!(thrust_control(&drain(&mut c)), [true]);
    // A second begin (another moving packet) asks nothing again.
    c.pilot_begin(ms(5)).unwrap();
    assert!(thrust_control(&drain(&mut c)).is_empty());
    c.end_lease(ms(10), LeaseEnd::Land).unwrap();
    assert!(!c.status().piloted);
    assert_eq!(thrust_control(&drain(&mut c)), [false]);
    // radiod's own takeoff is not taken while a pilot flies it.
    c.pilot_begin(ms(20)).unwrap();
    c.handle_event(ms(20), Event::Pose(pose(ms(20), 0.0)));
    assert!(matches!(
        c.takeoff(ms(20)),
        Err(SessionError::FailedPrecondition(_))
    ));
}

#[test]
fn a_pilot_is_refused_while_radiod_flies_it() {
    let mut c = ready();
    super::super::tests::fly(&mut c);
    assert!(matches!(
        c.pilot_begin(ms(6000)),
        Err(SessionError::FailedPrecondition(_))
    ));
    assert!(!c.status().piloted);
}

/// The state is the vehicle's: READY until the firmware says its motors run, TAKING_OFF until
/// the takeoff's height, FLYING, LANDING on the pilot's land, LANDED when the motors stop.
/// radiod sends no setpoint of its own meanwhile.
#[test]
fn the_state_follows_the_pilots_flight_as_the_firmware_reports_it() {
    let mut c = piloted();
    drain(&mut c);
    c.pilot_intent(ms(10), PilotIntent::Takeoff { height_m: 0.5 });
    assert_eq!(c.state(), SessionState::Ready, "nothing runs yet");
    c.handle_event(ms(100), fw(MODE_FLY));
    assert_eq!(c.state(), SessionState::TakingOff);
    c.handle_event(ms(200), Event::Pose(pose(ms(200), -0.3)));
    assert_eq!(c.state(), SessionState::TakingOff);
    c.handle_event(ms(300), Event::Pose(pose(ms(300), -0.47)));
    assert_eq!(c.state(), SessionState::Flying);
    c.pilot_intent(ms(400), PilotIntent::Move);
    assert_eq!(c.state(), SessionState::Flying);
    c.pilot_intent(ms(500), PilotIntent::Land);
    assert_eq!(c.state(), SessionState::Landing);
    c.handle_event(ms(600), Event::Pose(pose(ms(600), -0.2)));
    c.handle_event(ms(2000), fw(MODE_IDLE));
    assert_eq!(c.state(), SessionState::Landed);
    let cmds = drain(&mut c);
    assert!(
        !cmds.iter().any(|c| matches!(
            c,
            Command::SetSetpoint(_) | Command::SendOnly(_) | Command::ThrustControl { .. }
        )),
        "{cmds:?}"
    );
    assert!(c.status().piloted, "the lease is still the pilot's");
}

/// A low battery lands a piloted flight through radiod: it takes the flight over at the
/// vehicle's pose with the base thrust the firmware reports, and the pilot's control ends.
#[test]
fn the_battery_guard_takes_a_piloted_flight_over_and_lands_it() {
    let mut c = piloted();
    let t = takeoff(&mut c);
    assert_eq!(c.state(), SessionState::Flying);
    drain(&mut c);
    let land_v = c.config().guard.battery_land_v;
    c.handle_event(
        t,
        Event::Battery {
            volts: land_v - 0.5,
        },
    );
    assert_eq!(c.state(), SessionState::Landing);
    assert!(!c.status().piloted);
    let (pos, base, _) = last_setpoint(&drain(&mut c)).expect("radiod's landing setpoint");
    assert_eq!(base, 43805, "the z loop keeps the thrust it flies with");
    assert!((pos[2] + 0.5).abs() < 0.01, "from where it is: {pos:?}");
}

#[test]
fn the_geofence_guard_takes_a_piloted_flight_over() {
    let mut c = piloted();
    let t = takeoff(&mut c);
    drain(&mut c);
    let top = c.config().geofence.max_m[2] as f32;
    let margin = c.config().geofence.margin_m as f32;
    let high = -(top + margin + 0.1);
    c.handle_event(t + ms(10), Event::Pose(pose(t + ms(10), high)));
    assert!(!c.status().piloted);
    assert!(c.state().is_airborne());
    let (pos, base, _) = last_setpoint(&drain(&mut c)).expect("radiod's setpoint");
    assert_eq!(base, 43805);
    assert!(pos[2] >= -top - 1e-3, "inside the fence: {pos:?}");
}

/// A stop of radiod lands what is in the air (`Daemon::land_airborne` asks `land`), a
/// piloted flight too; and a lease that ends in the air lands it through radiod.
#[test]
fn a_land_or_the_leases_end_in_the_air_lands_a_piloted_flight() {
    for by_lease in [false, true] {
        let mut c = piloted();
        let t = takeoff(&mut c);
        drain(&mut c);
        if by_lease {
            c.end_lease(t, LeaseEnd::Land).unwrap();
        } else {
            c.land(t).unwrap();
        }
        assert_eq!(c.state(), SessionState::Landing);
        assert!(!c.status().piloted);
        let (_, base, _) = last_setpoint(&drain(&mut c)).expect("radiod's landing");
        assert!(base > 0, "never motors off in the air");
    }
}

#[test]
fn a_cut_in_a_piloted_flight_is_landed_with_its_fault() {
    let mut c = piloted();
    takeoff(&mut c);
    c.handle_event(
        ms(2000),
        Event::Firmware(FirmwareState::Thesis {
            mode: MODE_CUT,
            fallbacks: Some(1),
            cuts: Some(1),
            base_thrust: Some(0),
        }),
    );
    assert_eq!(c.state(), SessionState::Landed);
    assert_eq!(c.fault(), Some(FirmwareFault::WatchdogCut));
}

/// Without the thrust controller a stock flight climbs on base thrust alone: if it does not
/// turn on, the pilot does not fly (on the ground), or radiod lands it (in the air).
#[test]
fn no_thrust_controller_no_pilot() {
    let mut c = piloted();
    c.handle_event(
        ms(50),
        Event::ThrustControlDone {
            enable: true,
            ok: false,
        },
    );
    assert!(!c.status().piloted);
    assert_eq!(c.state(), SessionState::Ready);

    let mut c = piloted();
    let t = takeoff(&mut c);
    drain(&mut c);
    c.handle_event(
        t,
        Event::ThrustControlDone {
            enable: true,
            ok: false,
        },
    );
    assert!(!c.status().piloted);
    assert_eq!(c.state(), SessionState::Landing);
    let (_, base, _) = last_setpoint(&drain(&mut c)).expect("radiod's landing");
    assert!(base > 0);
}

/// Issue 16: from radiod's take-over in the air until the vehicle is down, the status says
/// why radiod flies it (the gateway holds the lease under radiod's name meanwhile); it ends
/// when the firmware reports the motors stopped, and a new pilot starts with none.
#[test]
fn a_take_over_lasts_until_the_vehicle_is_down() {
    let mut c = piloted();
    let t = takeoff(&mut c);
    assert_eq!(c.status().taken_over, None, "the pilot flies it");
    let land_v = c.config().guard.battery_land_v;
    c.handle_event(
        t,
        Event::Battery {
            volts: land_v - 0.5,
        },
    );
    assert!(matches!(
        c.status().taken_over,
        Some(TakeOver::Guard(GuardReason::BatteryLand { .. }))
    ));
    let text = c.status().taken_over.unwrap().to_string();
    assert!(text.contains("below the landing voltage"), "{text}");
    // Still landing a while later: still radiod's.
    c.handle_event(t + ms(500), Event::Pose(pose(t + ms(500), -0.35)));
    assert_eq!(c.state(), SessionState::Landing);
    assert!(c.status().taken_over.is_some());
    c.handle_event(t + ms(2000), fw(MODE_IDLE));
    assert_eq!(c.state(), SessionState::Landed);
    assert_eq!(c.status().taken_over, None);
    // It does not come back, and a new pilot's flight starts clean.
    c.handle_event(t + ms(2100), Event::Tick);
    assert_eq!(c.status().taken_over, None);
    c.pilot_begin(t + ms(2200)).unwrap();
    assert_eq!(c.status().taken_over, None);
}

/// A lease that ends in the air with HOLD: radiod holds it where it is, and that is settled
/// at once (a client may lease and fly it); with LAND radiod's until it is down.
#[test]
fn a_lease_end_in_the_air_is_radiods_until_held_or_down() {
    let mut c = piloted();
    let t = takeoff(&mut c);
    c.end_lease(t, LeaseEnd::Hold).unwrap();
    assert_eq!(c.state(), SessionState::Flying);
    assert!(!c.status().piloted);
    assert_eq!(c.status().taken_over, None, "held: nothing left to finish");

    let mut c = piloted();
    let t = takeoff(&mut c);
    c.end_lease(t, LeaseEnd::Land).unwrap();
    assert_eq!(c.state(), SessionState::Landing);
    assert_eq!(c.status().taken_over, Some(TakeOver::LeaseEnded));
}

/// A geofence return is radiod's until a pose is back inside the box.
#[test]
fn a_geofence_return_is_radiods_until_it_is_back_inside() {
    let mut c = SessionCore::new(SessionCoreConfig {
        geofence: Geofence {
            on_breach: OnBreach::Return,
            ..Geofence::default()
        },
        ..SessionCoreConfig::default()
    });
    c.handle_event(ms(0), Event::Connected);
    c.handle_event(ms(0), Event::Initialized);
    c.handle_event(ms(0), Event::Pose(pose(ms(0), 0.0)));
    c.handle_event(ms(0), fw(MODE_IDLE));
    c.pilot_begin(ms(0)).unwrap();
    let t = takeoff(&mut c);
    let top = c.config().geofence.max_m[2] as f32;
    let margin = c.config().geofence.margin_m as f32;
    c.handle_event(
        t + ms(10),
        Event::Pose(pose(t + ms(10), -(top + margin + 0.1))),
    );
    assert_eq!(c.state(), SessionState::Flying);
    assert!(matches!(
        c.status().taken_over,
        Some(TakeOver::Guard(GuardReason::OutsideFence { .. }))
    ));
    c.handle_event(t + ms(20), Event::Pose(pose(t + ms(20), -(top - 0.1))));
    assert_eq!(c.status().taken_over, None, "back inside, held there");
}

/// Issue 16: radiod's stale-mocap policy applies to a piloted flight as to its own. With
/// HOLD it takes the flight over at the last pose, holds for at most `stale_hold`, then lands;
/// with LAND it lands at once.
#[test]
fn stale_mocap_in_a_piloted_flight_is_radiods_policy() {
    for on_stale in [OnStale::Hold, OnStale::Land] {
        let mut c = SessionCore::new(SessionCoreConfig {
            on_stale,
            ..SessionCoreConfig::default()
        });
        c.handle_event(ms(0), Event::Connected);
        c.handle_event(ms(0), Event::Initialized);
        c.handle_event(ms(0), Event::Pose(pose(ms(0), 0.0)));
        c.handle_event(ms(0), fw(MODE_IDLE));
        c.pilot_begin(ms(0)).unwrap();
        let t = takeoff(&mut c);
        drain(&mut c);
        let stale = c.config().mocap_stale;
        // Fresh for as long as the limit: still the pilot's.
        c.handle_event(t + stale, Event::Tick);
        assert!(c.status().piloted, "{on_stale:?}");
        c.handle_event(t + stale + ms(10), Event::Tick);
        assert!(!c.status().piloted, "{on_stale:?}: radiod took it over");
        assert!(c.status().mocap_stale);
        let (pos, base, _) = last_setpoint(&drain(&mut c)).expect("radiod's setpoint");
        assert_eq!(base, 43805, "the thrust it flies with");
        assert!(
            (pos[2] + 0.5).abs() < 0.01,
            "where it was last seen: {pos:?}"
        );
        match on_stale {
            OnStale::Hold => {
                assert_eq!(c.state(), SessionState::Flying);
                assert_eq!(c.status().taken_over, Some(TakeOver::MocapStale));
                let hold = c.config().stale_hold;
                c.handle_event(t + stale + hold, Event::Tick);
                assert_eq!(c.state(), SessionState::Flying, "holding");
                c.handle_event(t + stale + hold + ms(20), Event::Tick);
                assert_eq!(c.state(), SessionState::Landing, "the hold is over");
                assert_eq!(c.fault(), Some(FirmwareFault::StaleHoldExpired));
            }
            OnStale::Land => {
                assert_eq!(c.state(), SessionState::Landing);
                assert_eq!(c.status().taken_over, Some(TakeOver::MocapStale));
            }
        }
        assert!(c.status().taken_over.is_some(), "radiod's until it is down");
    }
}

/// Positions coming back during the stale hold: radiod holds it, and the take-over is over
/// (a client may lease it again).
#[test]
fn positions_back_during_the_stale_hold_leave_it_held() {
    let mut c = SessionCore::new(SessionCoreConfig {
        on_stale: OnStale::Hold,
        ..SessionCoreConfig::default()
    });
    c.handle_event(ms(0), Event::Connected);
    c.handle_event(ms(0), Event::Initialized);
    c.handle_event(ms(0), Event::Pose(pose(ms(0), 0.0)));
    c.handle_event(ms(0), fw(MODE_IDLE));
    c.pilot_begin(ms(0)).unwrap();
    let t = takeoff(&mut c);
    let later = t + c.config().mocap_stale + ms(50);
    c.handle_event(later, Event::Tick);
    assert_eq!(c.status().taken_over, Some(TakeOver::MocapStale));
    c.handle_event(later + ms(10), Event::Pose(pose(later + ms(10), -0.5)));
    assert_eq!(c.state(), SessionState::Flying);
    assert!(!c.status().piloted);
    assert_eq!(c.status().taken_over, None);
}
