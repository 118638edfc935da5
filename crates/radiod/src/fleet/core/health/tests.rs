//! Unit tests of the firmware-report handling: state is truth, no re-arm, the stale hold's
//! limit, and a vehicle airborne at connect.

use super::super::tests::{arms, drain, fly, last_setpoint, ms, pose, ready};
use super::*;

fn thesis(mode: u8, fallbacks: u32, cuts: u32) -> Event {
    Event::Firmware(FirmwareState::Thesis {
        mode,
        fallbacks: Some(fallbacks),
        cuts: Some(cuts),
        base_thrust: Some(if mode == MODE_FLY || mode == MODE_FALLBACK {
            41000
        } else {
            0
        }),
    })
}

fn holding() -> SessionCore {
    let mut c = SessionCore::new(SessionCoreConfig {
        on_stale: OnStale::Hold,
        ..SessionCoreConfig::default()
    });
    c.handle_event(ms(0), Event::Connected);
    c.handle_event(ms(0), Event::Initialized);
    c
}

/// What the scheduler's setpoint slot streams after `cmds`: the last setpoint, unless a clear
/// came after it.
fn streaming(cmds: &[Command]) -> Option<u16> {
    cmds.iter().rev().find_map(|c| match c {
        Command::ClearSetpoint => Some(None),
        Command::SetSetpoint(_) => Some(last_setpoint(std::slice::from_ref(c)).map(|s| s.1)),
        _ => None,
    })?
}

/// Issue 14, problem 1: with `on_stale = "hold"`, mocap cut in flight; the firmware's watchdog
/// falls back at 300 ms and cuts at its earliest (its descent budget spent in the air); mocap
/// comes back. The vehicle must not be FLYING
/// after the cut, and no setpoint with a base thrust (which re-arms the thesis core) may be
/// streaming when positions return.
#[test]
fn a_watchdog_cut_ends_the_flight_and_nothing_re_arms_when_mocap_returns() {
    let mut c = holding();
    c.handle_event(ms(0), thesis(MODE_IDLE, 0, 0));
    let t = fly(&mut c);
    c.handle_event(t, thesis(MODE_FLY, 0, 0));
    let mut cmds = Vec::new();
    // Mocap gone: ticks only, and the firmware's reports as its watchdog sees it.
    for k in 1..=250u64 {
        let now = t + ms(10 * k);
        c.handle_event(now, Event::Tick);
        if k % 10 == 0 {
            let age = ms(10 * k);
            let fw = if age >= FIRMWARE_EARLIEST_CUT {
                thesis(MODE_CUT, 1, 1)
            } else if age >= FIRMWARE_POSITION_TIMEOUT {
                thesis(MODE_FALLBACK, 1, 0)
            } else {
                thesis(MODE_FLY, 0, 0)
            };
            c.handle_event(now, fw);
        }
        cmds.extend(drain(&mut c));
        if ms(10 * k) >= FIRMWARE_EARLIEST_CUT {
            assert_ne!(
                c.state(),
                SessionState::Flying,
                "FLYING with the motors cut"
            );
        }
    }
    assert_eq!(c.state(), SessionState::Landed);
    assert_eq!(c.status().fault, Some(FirmwareFault::WatchdogCut));
    // Mocap returns: poses flow, the core sends nothing that could spin the motors.
    let back = t + ms(2600);
    for k in 0..100u64 {
        let now = back + ms(10 * k);
        c.handle_event(now, Event::Pose(pose(now, 0.0)));
        c.handle_event(now, thesis(MODE_CUT, 1, 1));
        cmds.extend(drain(&mut c));
    }
    assert_eq!(c.state(), SessionState::Landed);
    assert_eq!(streaming(&cmds), None, "a setpoint is still streaming");
    // After the cut, every setpoint sent has a zero base thrust.
    let cut_at = cmds
        .iter()
        .position(|c| matches!(last_setpoint(std::slice::from_ref(c)), Some((_, 0, _))))
        .expect("a zero-thrust setpoint at the cut");
    assert!(cmds[cut_at..]
        .iter()
        .filter_map(|c| last_setpoint(std::slice::from_ref(c)))
        .all(|(_, thrust, _)| thrust == 0));
    // A client taking off again is the only way back into the air.
    c.takeoff(back + ms(1000)).unwrap();
    assert_eq!(c.state(), SessionState::TakingOff);
    assert_eq!(c.status().fault, None);
}

#[test]
fn a_cut_counted_between_reports_is_a_cut() {
    let mut c = ready();
    let t = fly(&mut c);
    c.handle_event(t, thesis(MODE_FLY, 0, 0));
    // The report that said CUT was lost; the next one is already back in FLY (re-armed by
    // someone else's setpoint), but the counter says it happened.
    c.handle_event(t + ms(100), thesis(MODE_FLY, 1, 1));
    assert_eq!(c.state(), SessionState::Landed);
    assert_eq!(c.status().fault, Some(FirmwareFault::WatchdogCut));
}

#[test]
fn a_fallback_in_flight_starts_a_landing_and_is_reported() {
    let mut c = ready();
    let t = fly(&mut c);
    c.handle_event(t, thesis(MODE_FLY, 0, 0));
    c.handle_event(t + ms(10), thesis(MODE_FALLBACK, 1, 0));
    assert_eq!(c.state(), SessionState::Landing);
    assert_eq!(c.status().fault, Some(FirmwareFault::WatchdogFallback));
    // The firmware then cuts: the landing ends there, reported as the cut it is.
    c.handle_event(t + ms(1700), thesis(MODE_CUT, 1, 1));
    assert_eq!(c.state(), SessionState::Landed);
    assert_eq!(c.status().fault, Some(FirmwareFault::WatchdogCut));
}

#[test]
fn the_stock_supervisor_locking_in_flight_is_not_flying() {
    let mut c = SessionCore::new(SessionCoreConfig {
        commander: FlightCommander::HighLevel,
        ..SessionCoreConfig::default()
    });
    c.handle_event(ms(0), Event::Connected);
    c.handle_event(ms(0), Event::Initialized);
    let t = fly(&mut c);
    assert_eq!(c.state(), SessionState::Flying);
    c.handle_event(
        t,
        Event::Firmware(FirmwareState::Stock {
            info: 0x0B | SUPERVISOR_IS_FLYING,
        }),
    );
    assert_eq!(c.state(), SessionState::Flying);
    c.handle_event(
        t + ms(100),
        Event::Firmware(FirmwareState::Stock {
            info: SUPERVISOR_IS_LOCKED,
        }),
    );
    assert_eq!(c.state(), SessionState::Landed);
    assert_eq!(c.status().fault, Some(FirmwareFault::SupervisorLocked));
    assert!(drain(&mut c).contains(&Command::ClearSetpoint));
}

#[test]
fn a_stock_landing_is_landed_when_the_supervisor_says_not_flying() {
    let mut c = SessionCore::new(SessionCoreConfig {
        commander: FlightCommander::HighLevel,
        ..SessionCoreConfig::default()
    });
    c.handle_event(ms(0), Event::Connected);
    c.handle_event(ms(0), Event::Initialized);
    let t = fly(&mut c);
    c.handle_event(
        t,
        Event::Firmware(FirmwareState::Stock {
            info: SUPERVISOR_IS_FLYING,
        }),
    );
    c.handle_event(t, Event::Pose(pose(t, -0.5)));
    c.land(t).unwrap();
    assert_eq!(c.state(), SessionState::Landing);
    // The landing time (≥ 1 s) is over but the supervisor still says flying: not yet.
    let late = t + ms(2000);
    c.handle_event(late, Event::Pose(pose(late, -0.1)));
    c.handle_event(
        late,
        Event::Firmware(FirmwareState::Stock {
            info: SUPERVISOR_IS_FLYING,
        }),
    );
    assert_eq!(c.state(), SessionState::Landing);
    c.handle_event(
        late + ms(100),
        Event::Firmware(FirmwareState::Stock { info: 0x0B }),
    );
    assert_eq!(c.state(), SessionState::Landed);
}

#[test]
fn without_reports_a_cut_is_presumed_at_the_firmware_cutoff() {
    let mut c = holding();
    let t = fly(&mut c);
    c.handle_event(t + FIRMWARE_POSITION_CUTOFF - ms(10), Event::Tick);
    assert!(c.state().is_airborne());
    c.handle_event(t + FIRMWARE_POSITION_CUTOFF + ms(10), Event::Tick);
    assert_eq!(c.state(), SessionState::Landed);
    assert_eq!(c.status().fault, Some(FirmwareFault::WatchdogCut));
}

/// Issue 14, problem 2: HOLD lasts only `stale_hold` past `mocap_stale`, ending before the
/// firmware's 300 ms fallback; then it lands.
#[test]
fn hold_lands_when_the_hold_time_is_over_before_the_firmware_falls_back() {
    let mut c = holding();
    let t = fly(&mut c);
    let stale = c.config().mocap_stale;
    let limit = stale + c.config().stale_hold;
    assert!(limit < FIRMWARE_POSITION_TIMEOUT);
    c.handle_event(t + stale + ms(10), Event::Tick);
    assert_eq!(c.state(), SessionState::Flying);
    assert!(c.status().mocap_stale);
    c.handle_event(t + limit, Event::Tick);
    assert_eq!(c.state(), SessionState::Flying);
    c.handle_event(t + limit + ms(10), Event::Tick);
    assert_eq!(c.state(), SessionState::Landing);
    assert_eq!(c.status().fault, Some(FirmwareFault::StaleHoldExpired));
}

#[test]
fn mocap_back_during_the_hold_keeps_flying_and_a_second_loss_is_handled_again() {
    let mut c = holding();
    let t = fly(&mut c);
    c.handle_event(t + ms(220), Event::Tick);
    assert!(c.status().mocap_stale);
    let back = t + ms(240);
    c.handle_event(back, Event::Pose(pose(back, -0.5)));
    assert_eq!(c.state(), SessionState::Flying);
    assert!(!c.status().mocap_stale);
    // Lost again: held again, then landed at the hold's end.
    c.handle_event(back + ms(220), Event::Tick);
    assert_eq!(c.state(), SessionState::Flying);
    assert!(c.status().mocap_stale);
    c.handle_event(back + ms(300), Event::Tick);
    assert_eq!(c.state(), SessionState::Landing);
}

fn connect_airborne(on_airborne: OnAirborne, commander: FlightCommander) -> SessionCore {
    let mut c = SessionCore::new(SessionCoreConfig {
        on_airborne,
        commander,
        ..SessionCoreConfig::default()
    });
    c.handle_event(ms(0), Event::Connected);
    c.handle_event(ms(5), Event::Pose(pose(ms(5), -0.8)));
    let fw = match commander {
        FlightCommander::Thesis => thesis(MODE_FALLBACK, 1, 0),
        FlightCommander::HighLevel => Event::Firmware(FirmwareState::Stock {
            info: 0x0B | SUPERVISOR_IS_FLYING,
        }),
    };
    c.handle_event(ms(10), fw);
    drain(&mut c);
    c.handle_event(ms(10), Event::Initialized);
    c
}

/// Issue 14, problem 8: a vehicle in the air at connect is never READY.
#[test]
fn airborne_at_connect_lands_by_default() {
    let mut c = connect_airborne(OnAirborne::Land, FlightCommander::Thesis);
    assert_eq!(c.state(), SessionState::Landing);
    assert_eq!(c.status().fault, Some(FirmwareFault::AirborneAtConnect));
    let cmds = drain(&mut c);
    assert!(cmds.contains(&Command::ThrustControl { enable: true }));
    // The ramp starts where the vehicle is, with the hover thrust, not at the floor.
    let (pos, thrust, _) = last_setpoint(&cmds).unwrap();
    assert!((pos[2] + 0.8).abs() < 1e-6, "{pos:?}");
    assert!(thrust > 0);
    // And descends.
    c.handle_event(ms(510), Event::Pose(pose(ms(510), -0.7)));
    let (pos, _, _) = last_setpoint(&drain(&mut c)).unwrap();
    assert!(pos[2] > -0.8);
}

#[test]
fn airborne_at_connect_can_be_taken_over() {
    let mut c = connect_airborne(OnAirborne::TakeOver, FlightCommander::Thesis);
    assert_eq!(c.state(), SessionState::Flying);
    let (pos, thrust, _) = last_setpoint(&drain(&mut c)).unwrap();
    assert!((pos[2] + 0.8).abs() < 1e-6);
    // The base thrust it was flying with (the firmware's report), not the table's.
    assert_eq!(thrust, 41000);
    c.handle_event(ms(20), Event::Pose(pose(ms(20), -0.8)));
    c.go_to(ms(20), [0.0, 0.0, -1.0], 0.0).unwrap();
}

#[test]
fn airborne_at_connect_on_stock_firmware_lands_through_the_high_level_commander() {
    let mut c = connect_airborne(OnAirborne::Land, FlightCommander::HighLevel);
    assert_eq!(c.state(), SessionState::Landing);
    let landed = drain(&mut c).iter().any(|c| match c {
        Command::SendOnly(b) => matches!(
            HighLevel::decode(
                crtp::header::Direction::Uplink,
                crtp::header::Channel::C0,
                b.get(1..).unwrap_or(&[])
            ),
            Ok(HighLevel::Land2 { .. })
        ),
        _ => false,
    });
    assert!(landed);
}

/// radiod restarted while a stock vehicle hovers: the startup's report says "flying" before
/// any pose has come (the pose block starts after it). Its high-level commander lands it on
/// its own estimate, over the time the geofence's top would take at the landing speed, and
/// the landing ends on the supervisor's "not flying"; whatever `on_airborne` says, since
/// there is nothing to hold it at.
#[test]
fn airborne_at_connect_on_stock_firmware_without_a_pose_lands_through_the_high_level_commander() {
    for on_airborne in [OnAirborne::Land, OnAirborne::TakeOver] {
        let mut c = SessionCore::new(SessionCoreConfig {
            on_airborne,
            commander: FlightCommander::HighLevel,
            ..SessionCoreConfig::default()
        });
        c.handle_event(ms(0), Event::Connected);
        let flying = FirmwareState::Stock {
            info: 0x0B | SUPERVISOR_IS_FLYING,
        };
        c.handle_event(ms(10), Event::Firmware(flying));
        c.handle_event(ms(10), Event::Initialized);
        assert_eq!(c.state(), SessionState::Landing, "{on_airborne:?}");
        assert_eq!(c.status().fault, Some(FirmwareFault::AirborneAtConnect));
        let duration = drain(&mut c).iter().find_map(|c| match c {
            Command::SendOnly(b) => match HighLevel::decode(
                crtp::header::Direction::Uplink,
                crtp::header::Channel::C0,
                b.get(1..).unwrap_or(&[]),
            ) {
                Ok(HighLevel::Land2 { duration_s, .. }) => Some(duration_s),
                _ => None,
            },
            _ => None,
        });
        let top = SessionCoreConfig::default().geofence.max_m[2] as f32;
        let speed = SessionCoreConfig::default().landing_speed_mps;
        assert_eq!(duration, Some((top / speed).max(1.0)), "{on_airborne:?}");
        c.handle_event(ms(500), Event::Firmware(flying));
        assert_eq!(c.state(), SessionState::Landing);
        c.handle_event(
            ms(600),
            Event::Firmware(FirmwareState::Stock { info: 0x0B }),
        );
        assert_eq!(c.state(), SessionState::Landed, "{on_airborne:?}");
    }
}

#[test]
fn on_the_ground_at_connect_is_ready_even_after_an_old_cut() {
    let mut c = SessionCore::new(SessionCoreConfig::default());
    c.handle_event(ms(0), Event::Connected);
    c.handle_event(ms(10), thesis(MODE_CUT, 3, 1));
    c.handle_event(ms(10), Event::Initialized);
    assert_eq!(c.state(), SessionState::Ready);
    assert_eq!(c.status().fault, None);
}

/// Issue 14, problem 2: the floor timeout stopped the motors of a vehicle still 0.36 m up
/// (its z loop lagging the ramp). With a fresh pose it waits while the vehicle is descending.
#[test]
fn the_landing_timeout_never_stops_a_vehicle_that_is_still_coming_down() {
    let mut c = ready();
    let t = fly(&mut c);
    c.handle_event(t, Event::Pose(pose(t, -0.5)));
    c.land(t).unwrap();
    // The ramp is at the floor after ~1.7 s; the vehicle lags, 2 cm per 100 ms.
    let mut z = -0.5f32;
    let mut now = t;
    for _ in 0..60 {
        now += ms(100);
        z = (z + 0.025).min(-0.06);
        c.handle_event(now, Event::Pose(pose(now, z)));
        assert_eq!(c.state(), SessionState::Landing, "landed at z = {z}");
        if z >= -0.06 {
            break;
        }
    }
    // Now it sits still above the floor (a raised floor): after the timeout it is pressed,
    // and landed once it has sat still under the full press.
    let still = now;
    let base = c.status().setpoint.unwrap().base_thrust;
    let mut pressed = false;
    while c.state() == SessionState::Landing {
        now += ms(100);
        c.handle_event(now, Event::Pose(pose(now, z)));
        if c.state() == SessionState::Landing {
            pressed |= c.status().setpoint.unwrap().base_thrust < base;
        }
        let press = Duration::from_secs_f32(PRESS_DEPTH / PRESS_RATE_PER_S);
        assert!(now - still <= LANDING_FLOOR_TIMEOUT + press + TOUCHDOWN_DWELL + ms(200));
    }
    assert!(pressed, "stopped without a press");
    assert_eq!(c.state(), SessionState::Landed);
}

#[test]
fn a_takeoff_after_a_cut_is_not_ended_by_the_reports_from_before_it() {
    let mut c = ready();
    let t = fly(&mut c);
    c.handle_event(t, thesis(MODE_FLY, 0, 0));
    c.handle_event(t + ms(100), thesis(MODE_CUT, 1, 1));
    assert_eq!(c.state(), SessionState::Landed);
    // On the floor, mocap back; a client takes off again.
    let now = t + ms(3000);
    c.handle_event(now, Event::Pose(pose(now, 0.0)));
    c.takeoff(now).unwrap();
    // The firmware has not seen the new setpoint yet: still CUT in the next reports.
    c.handle_event(now + ms(50), thesis(MODE_CUT, 1, 1));
    c.handle_event(now + ms(150), thesis(MODE_FLY, 1, 1));
    assert_eq!(c.state(), SessionState::TakingOff);
    // A second cut in this flight still counts.
    c.handle_event(now + ms(250), thesis(MODE_CUT, 1, 2));
    assert_eq!(c.state(), SessionState::Landed);
}

/// The watchdog timing radiod assumes is the C core's own (`rfw_config_default`), read through
/// the simulator's FFI; the fallback's 2 s minimum budget is `RFW_FB_BUDGET_EXTRA_S`.
#[cfg(feature = "sim")]
#[test]
fn the_watchdog_timing_is_the_c_cores() {
    let c = sim::firmware::FirmwareConfig::default();
    assert_eq!(
        FIRMWARE_POSITION_TIMEOUT,
        ms(u64::from(c.position_timeout_ms))
    );
    assert_eq!(
        FIRMWARE_POSITION_CUTOFF,
        ms(u64::from(c.position_cutoff_ms))
    );
    assert!(FIRMWARE_EARLIEST_CUT > FIRMWARE_POSITION_TIMEOUT);
    assert!(FIRMWARE_EARLIEST_CUT < FIRMWARE_POSITION_CUTOFF);
}

/// Chaos seeds 3 and 6: a vehicle rebooted in flight. The session gave the link up (its
/// reports stopped), and the startup that followed found the firmware's clock gone back: the
/// flight is over. Landed with the reason, never Flying, and nothing that could spin a motor
/// is streamed until a client takes off again; that takeoff arms again.
#[test]
fn a_reboot_found_after_a_silent_link_is_landed_and_nothing_re_arms() {
    let mut c = ready();
    c.handle_event(ms(0), thesis(MODE_IDLE, 0, 0));
    let t = fly(&mut c);
    c.handle_event(t, thesis(MODE_FLY, 0, 0));
    assert_eq!(c.state(), SessionState::Flying);
    // The report stopped: the session takes the link for lost.
    c.handle_event(t + ms(400), Event::LinkLost);
    assert_eq!(c.state(), SessionState::Lost);
    c.handle_event(t + ms(600), Event::Connected);
    // The rebooted core: idle, counters back at zero.
    c.handle_event(t + ms(900), thesis(MODE_IDLE, 0, 0));
    c.handle_event(t + ms(900), Event::Rebooted);
    c.handle_event(t + ms(900), Event::Initialized);
    assert_eq!(c.state(), SessionState::Landed);
    assert_eq!(c.status().fault, Some(FirmwareFault::Rebooted));
    assert!(FirmwareFault::Rebooted.describe().contains("rebooted"));
    let mut cmds = drain(&mut c);
    for k in 1..=200u64 {
        let now = t + ms(900 + 10 * k);
        c.handle_event(now, Event::Pose(pose(now, -0.1)));
        c.handle_event(now, Event::Tick);
        if k % 10 == 0 {
            c.handle_event(now, thesis(MODE_IDLE, 0, 0));
        }
        cmds.extend(drain(&mut c));
    }
    assert_eq!(c.state(), SessionState::Landed);
    assert!(
        cmds.iter().all(|c| !matches!(c, Command::SetSetpoint(_))),
        "{cmds:?}"
    );
    assert_eq!(streaming(&cmds), None);
    // A client takes off again: that is a new flight, and it may arm.
    let now = t + ms(3000);
    c.handle_event(now, Event::Pose(pose(now, 0.0)));
    c.takeoff(now).unwrap();
    assert_eq!(c.status().fault, None);
    let sp = drain(&mut c)
        .into_iter()
        .find_map(|c| match c {
            Command::SetSetpoint(b) => Some(b),
            _ => None,
        })
        .unwrap();
    assert!(arms(&sp));
}

/// A reboot reported while radiod still thinks it flies (no silent link before it) ends the
/// flight like a cut: Landed, zero thrust, then the stream stops.
#[test]
fn a_reboot_in_the_air_ends_the_flight() {
    let mut c = ready();
    c.handle_event(ms(0), thesis(MODE_IDLE, 0, 0));
    let t = fly(&mut c);
    c.handle_event(t, Event::Rebooted);
    assert_eq!(c.state(), SessionState::Landed);
    assert_eq!(c.status().fault, Some(FirmwareFault::Rebooted));
    let mut cmds = drain(&mut c);
    assert_eq!(last_setpoint(&cmds).map(|s| s.1), Some(0));
    for k in 1..=60u64 {
        c.handle_event(t + ms(10 * k), Event::Tick);
        cmds.extend(drain(&mut c));
    }
    assert_eq!(streaming(&cmds), None);
}

#[test]
fn the_firmware_clock_tells_a_reboot() {
    let s = Duration::from_secs;
    // Advanced as radiod's clock did, give or take the downlink's delays: no reboot.
    assert_eq!(
        firmware_restarted((s(10), 5_000), (s(12), 7_300)),
        Some(false)
    );
    assert_eq!(
        firmware_restarted((s(10), 5_000), (s(10), 5_000)),
        Some(false)
    );
    // Across the 24-bit wrap.
    let near_wrap = (1 << 24) - 500;
    assert_eq!(
        firmware_restarted((s(10), near_wrap), (s(11), 500)),
        Some(false)
    );
    // Advanced more than the time that passed: the earlier sample came late (3.5 s here, as
    // `radiod --sim 200` showed on a congested link), not a reboot.
    assert_eq!(
        firmware_restarted(
            (Duration::from_millis(24_788), 21_263),
            (Duration::from_millis(30_035), 30_013)
        ),
        Some(false)
    );
    // Gone back, or advanced far less than the time that passed: restarted.
    assert_eq!(firmware_restarted((s(10), 9_000), (s(11), 800)), Some(true));
    assert_eq!(
        firmware_restarted((s(10), 3_000), (s(20), 4_000)),
        Some(true)
    );
    // Gone back by little, long after the earlier sample: restarted too.
    assert_eq!(
        firmware_restarted((s(10), 40_000), (s(100), 39_000)),
        Some(true)
    );
    // A wrap period apart, or out of order: cannot tell.
    assert_eq!(firmware_restarted((s(0), 0), (s(20_000), 10)), None);
    assert_eq!(firmware_restarted((s(10), 0), (s(9), 0)), None);
}
