//! Unit tests of [`SessionCore`]: every transition without tokio.

use super::*;
use crtp::header::Direction;
use crtp::message::Service;

pub(super) fn ms(v: u64) -> Duration {
    Duration::from_millis(v)
}

pub(super) fn pose(t: Duration, z: f32) -> Position {
    Position {
        x: 0.1,
        y: -0.2,
        z,
        yaw: 0.0,
        t_mocap: t,
    }
}

pub(super) fn drain(c: &mut SessionCore) -> Vec<Command> {
    std::iter::from_fn(|| c.poll_command()).collect()
}

fn decode_sp(bytes: &[u8]) -> ([f32; 3], u16, bool) {
    match ThesisCommander::decode(
        Direction::Uplink,
        crtp::header::Channel::C1,
        bytes.get(1..).unwrap(),
    )
    .unwrap()
    {
        ThesisCommander::Setpoint {
            x_m,
            y_m,
            z_m,
            base_thrust,
            reset_controllers,
            ..
        } => ([x_m, y_m, z_m], base_thrust, reset_controllers),
        m => panic!("{m:?}"),
    }
}

/// Whether an encoded setpoint carries the arm flag (a takeoff's).
pub(super) fn arms(bytes: &[u8]) -> bool {
    matches!(
        ThesisCommander::decode(
            Direction::Uplink,
            crtp::header::Channel::C1,
            bytes.get(1..).unwrap(),
        ),
        Ok(ThesisCommander::Setpoint { arm: true, .. })
    )
}

pub(super) fn last_setpoint(cmds: &[Command]) -> Option<([f32; 3], u16, bool)> {
    cmds.iter().rev().find_map(|c| match c {
        Command::SetSetpoint(b) => Some(decode_sp(b)),
        _ => None,
    })
}

pub(super) fn ready() -> SessionCore {
    let mut c = SessionCore::new(SessionCoreConfig::default());
    assert_eq!(c.state(), SessionState::Connecting);
    c.handle_event(ms(0), Event::Connected);
    assert_eq!(c.state(), SessionState::Initializing);
    c.handle_event(ms(0), Event::Initialized);
    assert_eq!(c.state(), SessionState::Ready);
    c
}

/// Runs the takeoff to `Flying`, feeding poses that climb after 1.5 s.
pub(super) fn fly(c: &mut SessionCore) -> Duration {
    c.handle_event(ms(0), Event::Pose(pose(ms(0), 0.0)));
    c.takeoff(ms(0)).unwrap();
    let mut t = ms(0);
    while c.state() == SessionState::TakingOff {
        t += ms(10);
        // Through the table's 0.3 m, then at the 0.5 m hover height.
        let z = if t > ms(2000) {
            -0.48
        } else if t > ms(1500) {
            -0.35
        } else {
            0.0
        };
        c.handle_event(t, Event::Pose(pose(t, z)));
        assert!(t < ms(5000));
    }
    drain(c);
    t
}

#[test]
fn full_cycle_takeoff_table_advances_on_time_then_height() {
    let mut c = ready();
    c.handle_event(ms(0), Event::Pose(pose(ms(0), 0.0)));
    drain(&mut c);
    c.takeoff(ms(0)).unwrap();
    assert_eq!(c.state(), SessionState::TakingOff);
    let cmds = drain(&mut c);
    assert_eq!(
        cmds.first(),
        Some(&Command::ThrustControl { enable: false })
    );
    let (pos, thrust, reset) = last_setpoint(&cmds).unwrap();
    assert_eq!(thrust, 19000);
    assert!(reset, "first takeoff setpoint resets the controllers");
    assert!(
        (pos[2] + 0.5).abs() < 1e-6,
        "hover target is 0.5 m up (NED z −0.5)"
    );

    // Step 0 lasts 1 s (elapsed).
    for t in (10..1000).step_by(10) {
        c.handle_event(ms(t), Event::Pose(pose(ms(t), 0.0)));
    }
    assert_eq!(c.status().takeoff_step, Some(0));
    c.handle_event(ms(1000), Event::Pose(pose(ms(1000), 0.0)));
    assert_eq!(c.status().takeoff_step, Some(1));
    assert_eq!(last_setpoint(&drain(&mut c)).unwrap().1, 54000);

    // Step 1 waits for height: −0.29 is not enough, −0.31 is (z < −0.3).
    c.handle_event(ms(3000), Event::Pose(pose(ms(3000), -0.29)));
    assert_eq!(c.state(), SessionState::TakingOff);
    c.handle_event(ms(3010), Event::Pose(pose(ms(3010), -0.31)));
    let cmds = drain(&mut c);
    assert_eq!(last_setpoint(&cmds).unwrap().1, 50000);
    assert!(cmds.contains(&Command::ThrustControl { enable: true }));
    // The final step climbs closed loop; FLYING means at the hover height (±5 cm).
    assert_eq!(c.state(), SessionState::TakingOff);
    assert_eq!(c.status().takeoff_step, Some(2));
    c.handle_event(ms(3500), Event::Pose(pose(ms(3500), -0.44)));
    assert_eq!(c.state(), SessionState::TakingOff);
    c.handle_event(ms(3510), Event::Pose(pose(ms(3510), -0.46)));
    assert_eq!(c.state(), SessionState::Flying);
    assert_eq!(c.status().takeoff_step, None);
    assert!(
        !drain(&mut c).contains(&Command::ThrustControl { enable: true }),
        "the thrust controller is turned on once"
    );

    // Land: the setpoint ramps to the floor, then base thrust 0.
    c.land(ms(3520)).unwrap();
    assert_eq!(c.state(), SessionState::Landing);
    let mut t = 3520;
    let mut last_z: f32 = -1.0;
    while c.state() == SessionState::Landing {
        t += 10;
        let z = last_z.min(0.0);
        c.handle_event(ms(t), Event::Pose(pose(ms(t), z)));
        if let Some((p, thr, _)) = last_setpoint(&drain(&mut c)) {
            assert!(p[2] >= last_z - 1e-6, "the landing setpoint only descends");
            last_z = p[2];
            if c.state() == SessionState::Landed {
                assert_eq!(thr, 0);
            }
        }
        assert!(t < 10_000, "landing never finished");
    }
    assert_eq!(c.state(), SessionState::Landed);
    // 0.46 m at 0.3 m/s (about a second and a half), then the press onto the floor (0.4 s)
    // and the dwell (0.25 s).
    assert!((5600..=6000).contains(&t), "{t}");
    // The zero-thrust setpoint keeps streaming briefly, then the slot is cleared.
    c.handle_event(ms(t + 600), Event::Tick);
    assert!(drain(&mut c).contains(&Command::ClearSetpoint));
    // Landing a landed CF is a failed precondition; it may take off again.
    assert!(matches!(
        c.land(ms(t + 700)),
        Err(SessionError::FailedPrecondition(_))
    ));
    c.handle_event(ms(t + 700), Event::Pose(pose(ms(t + 700), 0.0)));
    c.takeoff(ms(t + 700)).unwrap();
}

#[test]
fn takeoff_needs_ready_and_a_fresh_pose() {
    let mut c = SessionCore::new(SessionCoreConfig::default());
    assert!(matches!(
        c.takeoff(ms(0)),
        Err(SessionError::FailedPrecondition(_))
    ));
    c.handle_event(ms(0), Event::LinkLost);
    assert!(matches!(
        c.takeoff(ms(0)),
        Err(SessionError::Unavailable(_))
    ));
    let mut c = ready();
    assert!(matches!(
        c.takeoff(ms(0)),
        Err(SessionError::FailedPrecondition(_))
    ));
    c.handle_event(ms(0), Event::Pose(pose(ms(0), 0.0)));
    assert!(matches!(
        c.takeoff(ms(500)),
        Err(SessionError::FailedPrecondition(_))
    ));
    assert!(matches!(
        c.land(ms(0)),
        Err(SessionError::FailedPrecondition(_))
    ));
    assert!(matches!(
        c.go_to(ms(0), [0.0, 0.0, -1.0], 0.0),
        Err(SessionError::FailedPrecondition(_))
    ));
}

#[test]
fn geofence_and_nan_are_rejected_and_nothing_is_sent() {
    let mut c = ready();
    let t = fly(&mut c);
    for bad in [
        [f32::NAN, 0.0, -1.0],
        [0.0, f32::INFINITY, -1.0],
        [3.0, 0.0, -1.0], // x beyond 2 m
        [0.0, 0.0, -3.0], // 3 m up, above 2.5 m
        [0.0, 0.0, 0.5],  // below the floor
    ] {
        assert!(
            matches!(c.go_to(t, bad, 0.0), Err(SessionError::InvalidArgument(_))),
            "{bad:?}"
        );
    }
    assert!(matches!(
        c.go_to(t, [0.0, 0.0, -1.0], f32::NAN),
        Err(SessionError::InvalidArgument(_))
    ));
    assert!(drain(&mut c).is_empty());
    c.go_to(t, [1.0, 1.0, -1.0], 0.5).unwrap();
    let (p, thr, _) = last_setpoint(&drain(&mut c)).unwrap();
    assert_eq!(p, [1.0, 1.0, -1.0]);
    assert_eq!(thr, 50000);
}

#[test]
fn mocap_stale_in_flight_lands_or_holds() {
    // Land (the default).
    let mut c = ready();
    let t = fly(&mut c);
    c.handle_event(t + ms(150), Event::Tick);
    assert_eq!(c.state(), SessionState::Flying);
    c.handle_event(t + ms(250), Event::Tick);
    assert_eq!(c.state(), SessionState::Landing);
    assert!(c.status().mocap_stale);

    // Hold: the setpoint stays, the state stays.
    let mut c = SessionCore::new(SessionCoreConfig {
        on_stale: OnStale::Hold,
        ..SessionCoreConfig::default()
    });
    c.handle_event(ms(0), Event::Connected);
    c.handle_event(ms(0), Event::Initialized);
    let t = fly(&mut c);
    let sp = c.status().setpoint;
    c.handle_event(t + ms(250), Event::Tick);
    assert_eq!(c.state(), SessionState::Flying);
    assert!(c.status().mocap_stale);
    assert_eq!(c.status().setpoint, sp);
    assert!(last_setpoint(&drain(&mut c)).is_none());

    // Mid-takeoff, holding is impossible (z loop open): it lands even when told to hold.
    let mut c = SessionCore::new(SessionCoreConfig {
        on_stale: OnStale::Hold,
        ..SessionCoreConfig::default()
    });
    c.handle_event(ms(0), Event::Connected);
    c.handle_event(ms(0), Event::Initialized);
    c.handle_event(ms(0), Event::Pose(pose(ms(0), 0.0)));
    c.takeoff(ms(0)).unwrap();
    c.handle_event(ms(300), Event::Tick);
    assert_eq!(c.state(), SessionState::Landing);
    assert!(drain(&mut c).contains(&Command::ThrustControl { enable: true }));
}

#[test]
fn local_frame_switch_keeps_the_commanded_position() {
    let mut c = ready();
    let t = fly(&mut c);
    c.go_to(t, [0.5, 0.5, -1.0], 0.0).unwrap();
    let p = Position {
        x: 0.45,
        y: 0.52,
        z: -0.98,
        yaw: 0.0,
        t_mocap: t,
    };
    c.handle_event(t, Event::Pose(p));
    drain(&mut c);
    let before = c.status().setpoint.unwrap();

    c.set_local_frame(t, true).unwrap();
    let cmds = drain(&mut c);
    let air_pos = cmds
        .iter()
        .find_map(|c| match c {
            Command::SetPosition(p) => Some(*p),
            _ => None,
        })
        .unwrap();
    let (air_sp, _, reset) = last_setpoint(&cmds).unwrap();
    assert!(!reset);
    // On the air: the position is the local origin (0), the setpoint moved by the same
    // offset, so the firmware's error is unchanged.
    assert!(air_pos.x.abs() < 1e-6 && air_pos.z.abs() < 1e-6);
    let err_before = [
        before.pos_m[0] - p.x,
        before.pos_m[1] - p.y,
        before.pos_m[2] - p.z,
    ];
    let err_after = [
        air_sp[0] - air_pos.x,
        air_sp[1] - air_pos.y,
        air_sp[2] - air_pos.z,
    ];
    for (a, b) in err_before.iter().zip(&err_after) {
        assert!((a - b).abs() < 1e-5, "{err_before:?} {err_after:?}");
    }
    // The commanded position, globally, did not move.
    assert_eq!(c.status().setpoint.unwrap().pos_m, before.pos_m);
    assert_eq!(c.status().local_origin, Some([p.x, p.y, p.z]));

    // Local coordinates: (0.1, 0, 0) local is 0.1 m ahead of the origin.
    c.go_to(t, [0.1, 0.0, 0.0], 0.0).unwrap();
    let g = c.status().setpoint.unwrap().pos_m;
    assert!((g[0] - (p.x + 0.1)).abs() < 1e-6 && (g[2] - p.z).abs() < 1e-6);
    drain(&mut c);

    // Out again: global setpoint continuous, air setpoint back in global coordinates.
    c.set_local_frame(t, false).unwrap();
    let cmds = drain(&mut c);
    let (air_sp, _, _) = last_setpoint(&cmds).unwrap();
    assert_eq!(air_sp, g);
    assert_eq!(c.status().local_origin, None);
}

#[test]
fn link_lost_and_reconnect() {
    let mut c = ready();
    let _ = fly(&mut c);
    c.handle_event(ms(9000), Event::LinkLost);
    assert_eq!(c.state(), SessionState::Lost);
    assert!(drain(&mut c).contains(&Command::ClearSetpoint));
    assert!(matches!(
        c.land(ms(9000)),
        Err(SessionError::Unavailable(_))
    ));
    c.handle_event(ms(9500), Event::Connected);
    assert_eq!(c.state(), SessionState::Initializing);
    c.handle_event(ms(9600), Event::InitFailed);
    assert_eq!(c.state(), SessionState::Connecting);
    c.handle_event(ms(9700), Event::Connected);
    c.handle_event(ms(9800), Event::Initialized);
    // It was flying when the link went, and nothing says it still is: the flight is over.
    assert_eq!(c.state(), SessionState::Landed);
    assert!(!drain(&mut c)
        .iter()
        .any(|cmd| matches!(cmd, Command::SetSetpoint(_))));
    // A link lost on the ground comes back Ready.
    c.handle_event(ms(9900), Event::LinkLost);
    c.handle_event(ms(9950), Event::Connected);
    c.handle_event(ms(9990), Event::Initialized);
    assert_eq!(c.state(), SessionState::Ready);
}

fn thesis_mode(mode: u8) -> Event {
    Event::Firmware(health::FirmwareState::Thesis {
        mode,
        fallbacks: Some(0),
        cuts: Some(0),
        base_thrust: Some(0),
    })
}

/// A dongle unplugged in flight and plugged back: what the vehicle's firmware did meanwhile
/// decides the state after the reconnect, never the state before the loss.
#[test]
fn after_a_link_lost_in_flight_the_firmware_decides_the_state() {
    use health::{MODE_CUT, MODE_FALLBACK, MODE_IDLE};
    // Cut by its watchdog: Landed, with the fault; nothing that could spin a motor.
    let mut c = ready();
    let t = fly(&mut c);
    c.handle_event(t, Event::LinkLost);
    c.handle_event(t + ms(2500), Event::Connected);
    c.handle_event(t + ms(2600), thesis_mode(MODE_CUT));
    c.handle_event(t + ms(2600), Event::Initialized);
    assert_eq!(c.state(), SessionState::Landed);
    assert_eq!(c.status().fault, Some(FirmwareFault::WatchdogCut));
    assert!(!drain(&mut c)
        .iter()
        .any(|cmd| matches!(cmd, Command::SetSetpoint(_))));
    // No re-arm: only a new takeoff flies it.
    for k in 0..50 {
        c.handle_event(t + ms(2700 + 10 * k), Event::Tick);
    }
    assert_eq!(c.state(), SessionState::Landed);
    assert!(drain(&mut c).is_empty());

    // Still in its fallback: taken over or landed as `on_airborne` says (Land by default).
    let mut c = ready();
    let t = fly(&mut c);
    c.handle_event(t, Event::LinkLost);
    c.handle_event(t + ms(1000), Event::Connected);
    c.handle_event(t + ms(1100), thesis_mode(MODE_FALLBACK));
    c.handle_event(t + ms(1100), Event::Initialized);
    assert_eq!(c.state(), SessionState::Landing);

    // Idle on the ground when the link went: Ready again.
    let mut c = ready();
    c.handle_event(ms(100), Event::LinkLost);
    c.handle_event(ms(1000), Event::Connected);
    c.handle_event(ms(1100), thesis_mode(MODE_IDLE));
    c.handle_event(ms(1100), Event::Initialized);
    assert_eq!(c.state(), SessionState::Ready);
}

#[test]
fn emergency_stop_is_terminal() {
    let mut c = ready();
    let t = fly(&mut c);
    c.emergency_stop(t);
    assert_eq!(c.state(), SessionState::Emergency);
    assert_eq!(
        drain(&mut c),
        vec![Command::EmergencyStop, Command::ClearSetpoint]
    );
    c.handle_event(t, Event::Connected);
    c.handle_event(t, Event::LinkLost);
    assert_eq!(c.state(), SessionState::Emergency);
    assert!(c.takeoff(t).is_err());
    assert!(c.land(t).is_err());
}

#[test]
fn non_finite_poses_are_ignored() {
    let mut c = ready();
    c.handle_event(ms(0), Event::Pose(pose(ms(0), f32::NAN)));
    assert_eq!(c.status().pose, None);
    assert!(drain(&mut c).is_empty());
}

#[test]
fn poses_accepted_counts_finite_poses_only() {
    let mut c = ready();
    let before = c.status().poses_accepted;
    for i in 0..5 {
        c.handle_event(ms(i * 10), Event::Pose(pose(ms(i * 10), 0.0)));
    }
    c.handle_event(ms(60), Event::Pose(pose(ms(60), f32::NAN)));
    assert_eq!(c.status().poses_accepted - before, 5);
}

#[test]
fn command_queue_is_bounded() {
    let mut c = ready();
    for t in 0..1000 {
        c.handle_event(ms(t), Event::Pose(pose(ms(t), 0.0)));
    }
    assert!(drain(&mut c).len() <= MAX_PENDING_COMMANDS);
}

#[test]
fn high_level_commander_for_stock_firmware() {
    let mut c = SessionCore::new(SessionCoreConfig {
        commander: FlightCommander::HighLevel,
        ..SessionCoreConfig::default()
    });
    c.handle_event(ms(0), Event::Connected);
    c.handle_event(ms(0), Event::Initialized);
    c.handle_event(ms(0), Event::Pose(pose(ms(0), 0.0)));
    // Positions go out in the stock frame (z up): NED (0.1, −0.2, 0) → (0.1, 0.2, 0).
    let cmds = drain(&mut c);
    assert!(cmds
        .iter()
        .any(|c| matches!(c, Command::SetPosition(p) if p.y == 0.2)));
    c.takeoff(ms(0)).unwrap();
    let cmds = drain(&mut c);
    let hlc: Vec<HighLevel> = cmds
        .iter()
        .filter_map(|c| match c {
            Command::SendOnly(b) => {
                HighLevel::decode(Direction::Uplink, crtp::header::Channel::C0, b.get(1..)?).ok()
            }
            _ => None,
        })
        .collect();
    assert!(matches!(
        hlc.as_slice(),
        [HighLevel::Takeoff2 { height_m, .. }] if (*height_m - 0.5).abs() < 1e-6
    ));
    assert!(cmds.contains(&Command::ClearSetpoint));
    assert!(!cmds
        .iter()
        .any(|c| matches!(c, Command::ThrustControl { .. })));
    for t in (10..=1000).step_by(10) {
        c.handle_event(ms(t), Event::Pose(pose(ms(t), -0.5)));
    }
    assert_eq!(c.state(), SessionState::Flying);
    drain(&mut c);
    c.go_to(ms(1000), [1.0, 1.0, -1.0], 0.0).unwrap();
    let cmds = drain(&mut c);
    let go = cmds.iter().find_map(|c| match c {
        Command::SendOnly(b) => {
            HighLevel::decode(Direction::Uplink, crtp::header::Channel::C0, b.get(1..)?).ok()
        }
        _ => None,
    });
    assert!(
        matches!(go, Some(HighLevel::GoTo2 { x_m, y_m, z_m, .. }) if x_m == 1.0 && y_m == -1.0 && z_m == 1.0),
        "{go:?}"
    );
    assert!(matches!(
        c.set_local_frame(ms(1000), true),
        Err(SessionError::FailedPrecondition(_))
    ));
    c.land(ms(1000)).unwrap();
    assert_eq!(c.state(), SessionState::Landing);
    for t in (1010..=5000).step_by(10) {
        c.handle_event(ms(t), Event::Pose(pose(ms(t), 0.0)));
    }
    assert_eq!(c.state(), SessionState::Landed);
}

#[test]
fn a_table_with_only_a_final_step_goes_straight_to_closed_loop() {
    let mut c = SessionCore::new(SessionCoreConfig {
        takeoff: TakeoffRoutine {
            steps: vec![super::TakeoffStep {
                base_thrust: 42000,
                until: None,
            }],
        },
        ..SessionCoreConfig::default()
    });
    c.handle_event(ms(0), Event::Connected);
    c.handle_event(ms(0), Event::Initialized);
    c.handle_event(ms(0), Event::Pose(pose(ms(0), 0.0)));
    c.takeoff(ms(0)).unwrap();
    assert_eq!(c.state(), SessionState::TakingOff);
    let cmds = drain(&mut c);
    assert_eq!(last_setpoint(&cmds).unwrap().1, 42000);
    assert_eq!(
        cmds.iter()
            .filter(|c| matches!(c, Command::ThrustControl { .. }))
            .collect::<Vec<_>>(),
        vec![
            &Command::ThrustControl { enable: false },
            &Command::ThrustControl { enable: true }
        ]
    );
    // At the height: flying.
    c.handle_event(ms(900), Event::Pose(pose(ms(900), -0.52)));
    assert_eq!(c.state(), SessionState::Flying);
}

/// Takes off until the table's final (closed-loop) step and returns its start time.
fn climb(c: &mut SessionCore) -> Duration {
    c.handle_event(ms(0), Event::Pose(pose(ms(0), 0.0)));
    c.takeoff(ms(0)).unwrap();
    let mut t = ms(0);
    while c.status().takeoff_step != Some(2) {
        t += ms(10);
        let z = if t > ms(1500) { -0.35 } else { 0.0 };
        c.handle_event(t, Event::Pose(pose(t, z)));
        assert!(t < ms(5000));
    }
    drain(c);
    t
}

#[test]
fn a_climb_that_never_arrives_is_flying_after_the_climb_timeout() {
    use super::TAKEOFF_CLIMB_TIMEOUT;
    let mut c = ready();
    let start = climb(&mut c);
    // Stuck 15 cm short (a sagging battery, a heavy payload): still climbing ...
    let mut t = start;
    while t + ms(10) < start + TAKEOFF_CLIMB_TIMEOUT {
        t += ms(10);
        c.handle_event(t, Event::Pose(pose(t, -0.35)));
        assert_eq!(c.state(), SessionState::TakingOff, "{t:?}");
    }
    // ... until the timeout: under closed-loop control, so flying, with the target kept.
    t = start + TAKEOFF_CLIMB_TIMEOUT;
    c.handle_event(t, Event::Pose(pose(t, -0.35)));
    assert_eq!(c.state(), SessionState::Flying);
    assert!((c.status().setpoint.unwrap().pos_m[2] + 0.5).abs() < 1e-6);
}

#[test]
fn the_closed_loop_climb_can_hover_when_mocap_goes_stale_and_lands_when_told_to() {
    // Hold: the climb is closed loop, so holding (keeping the setpoint) is safe.
    let mut c = SessionCore::new(SessionCoreConfig {
        on_stale: OnStale::Hold,
        ..SessionCoreConfig::default()
    });
    c.handle_event(ms(0), Event::Connected);
    c.handle_event(ms(0), Event::Initialized);
    let t = climb(&mut c);
    c.handle_event(t + ms(300), Event::Tick);
    assert!(c.status().mocap_stale);
    assert_eq!(c.state(), SessionState::TakingOff);
    // Land (the default): it descends, and the thrust controller is not asked twice.
    let mut c = ready();
    let t = climb(&mut c);
    c.handle_event(t + ms(300), Event::Tick);
    assert_eq!(c.state(), SessionState::Landing);
    assert!(!drain(&mut c).contains(&Command::ThrustControl { enable: true }));
}

#[test]
fn takeoff_to_a_height_targets_it_and_keeps_the_configured_one() {
    let mut c = ready();
    c.handle_event(ms(0), Event::Pose(pose(ms(0), 0.0)));
    assert!(matches!(
        c.takeoff_to(ms(0), f32::NAN),
        Err(SessionError::InvalidArgument(_))
    ));
    assert!(matches!(
        c.takeoff_to(ms(0), 5.0),
        Err(SessionError::InvalidArgument(_))
    ));
    assert_eq!(c.state(), SessionState::Ready);
    c.takeoff_to(ms(0), 1.2).unwrap();
    let (p, _, _) = last_setpoint(&drain(&mut c)).unwrap();
    assert_eq!(p[2], -1.2);
    assert_eq!(c.config().hover_height_m, 0.5);
}

#[test]
fn a_local_origin_is_set_moved_and_cleared_without_moving_the_vehicle() {
    let mut c = ready();
    let t = fly(&mut c);
    let global = c.status().setpoint.unwrap().pos_m;
    for origin in [Some([1.0, -1.0, 0.0]), Some([0.5, 0.5, 0.0]), None] {
        c.set_local_origin(t, origin).unwrap();
        let cmds = drain(&mut c);
        let o = origin.unwrap_or([0.0; 3]);
        let (sp, _, _) = last_setpoint(&cmds).unwrap();
        assert_eq!(sp, [global[0] - o[0], global[1] - o[1], global[2] - o[2]]);
        assert!(cmds.iter().any(|c| matches!(c, Command::SetPosition(_))));
        assert_eq!(c.status().local_origin, origin);
    }
    // Unchanged: nothing to send.
    c.set_local_origin(t, None).unwrap();
    assert!(drain(&mut c).is_empty());
    assert!(matches!(
        c.set_local_origin(t, Some([f32::NAN, 0.0, 0.0])),
        Err(SessionError::InvalidArgument(_))
    ));
    c.emergency_stop(t);
    assert!(matches!(
        c.set_local_origin(t, Some([0.0; 3])),
        Err(SessionError::FailedPrecondition(_))
    ));
}

#[test]
fn hold_keeps_the_setpoint_and_hover_moves_it_to_the_pose() {
    let mut c = ready();
    let t = fly(&mut c);
    c.go_to(t, [0.5, 0.0, -0.8], 0.0).unwrap();
    drain(&mut c);
    // On its way: 20 cm short.
    c.handle_event(t + ms(10), Event::Pose(pose(t + ms(10), -0.6)));
    drain(&mut c);
    c.hold(t + ms(20)).unwrap();
    let (p, _, _) = last_setpoint(&drain(&mut c)).expect("hold re-sends the setpoint");
    assert_eq!(p, [0.5, 0.0, -0.8], "hold keeps where it was sent");
    c.hover(t + ms(30)).unwrap();
    let (p, _, _) = last_setpoint(&drain(&mut c)).unwrap();
    assert_eq!(p[2], -0.6, "hover stops where it is");
    // Neither is possible on the ground.
    let mut g = ready();
    assert!(matches!(
        g.hold(ms(0)),
        Err(SessionError::FailedPrecondition(_))
    ));
}

#[test]
fn hold_during_a_takeoff_lets_it_reach_its_height() {
    let mut c = ready();
    climb(&mut c);
    c.hold(ms(3000)).unwrap();
    assert_eq!(c.state(), SessionState::TakingOff);
    assert!((c.status().setpoint.unwrap().pos_m[2] + 0.5).abs() < 1e-6);
    c.handle_event(ms(3100), Event::Pose(pose(ms(3100), -0.49)));
    assert_eq!(c.state(), SessionState::Flying);
}

/// Only a takeoff may arm the thesis core: its setpoints carry the arm flag, and nothing sent
/// after it does (the hover, a go-to, the landing ramp, the zero thrust after touchdown), so a
/// core that rebooted, cut or touched down under its fallback is not restarted by the rest of
/// the stream.
#[test]
fn only_the_takeoffs_setpoints_carry_the_arm_flag() {
    let mut c = ready();
    c.handle_event(ms(0), Event::Pose(pose(ms(0), 0.0)));
    c.takeoff(ms(0)).unwrap();
    let mut during = Vec::new();
    let mut t = ms(0);
    while c.state() == SessionState::TakingOff {
        t += ms(10);
        let z = if t > ms(2000) {
            -0.48
        } else if t > ms(1500) {
            -0.35
        } else {
            0.0
        };
        c.handle_event(t, Event::Pose(pose(t, z)));
        during.extend(drain(&mut c));
        assert!(t < ms(5000));
    }
    let sps: Vec<&crtp::safelink::Frame> = during
        .iter()
        .filter_map(|c| match c {
            Command::SetSetpoint(b) => Some(b),
            _ => None,
        })
        .collect();
    // Every setpoint of the takeoff arms, but not the one the slot keeps once it is Flying:
    // the scheduler re-sends that one as its keepalive for as long as the hover lasts.
    let (last, takeoff) = sps.split_last().expect("setpoints");
    assert!(takeoff.len() > 1, "{during:?}");
    assert!(
        takeoff.iter().all(|b| arms(b)),
        "a takeoff setpoint without the arm flag"
    );
    assert!(
        !arms(last),
        "the hover's keepalive would re-arm a rebooted vehicle"
    );
    let mut after = drain(&mut c);
    c.go_to(t, [0.3, -0.2, -0.5], 0.0).unwrap();
    for k in 1..=400u64 {
        let now = t + ms(10 * k);
        if k == 100 {
            c.land(now).unwrap();
        }
        let z = if k < 100 {
            -0.5
        } else {
            (-0.5 + 0.003 * (k - 100) as f32).min(0.0)
        };
        c.handle_event(now, Event::Pose(pose(now, z)));
        after.extend(drain(&mut c));
    }
    assert_eq!(c.state(), SessionState::Landed);
    let n = after
        .iter()
        .filter(|c| matches!(c, Command::SetSetpoint(_)))
        .count();
    assert!(n > 10, "{after:?}");
    assert!(
        after.iter().all(|c| match c {
            Command::SetSetpoint(b) => !arms(b),
            _ => true,
        }),
        "a setpoint after the takeoff carries the arm flag"
    );
}

/// A takeoff arms only until the firmware says its motors run, in a report that arrives at
/// least `TAKEOFF_ARM_CONFIRM` into the takeoff (an earlier one may be from before the first
/// setpoint arrived): then the current setpoint goes out again without the flag, and so does
/// every later one, so a core that reboots in the rest of the takeoff is not re-armed.
#[test]
fn a_takeoff_stops_arming_once_the_firmware_reports_its_motors_running() {
    let mut c = ready();
    c.handle_event(ms(0), Event::Pose(pose(ms(0), 0.0)));
    c.takeoff(ms(0)).unwrap();
    let first = drain(&mut c);
    assert!(last_setpoint_arms(&first), "{first:?}");
    // Too early to be this takeoff's doing: the takeoff goes on arming.
    c.handle_event(ms(100), thesis_mode(MODE_FLY));
    c.handle_event(ms(100), Event::Pose(pose(ms(100), 0.0)));
    let early = drain(&mut c);
    assert!(
        early
            .iter()
            .all(|c| !matches!(c, Command::SetSetpoint(b) if !arms(b))),
        "{early:?}"
    );
    // Idle, late enough: not armed yet, still arming.
    c.handle_event(TAKEOFF_ARM_CONFIRM, thesis_mode(MODE_IDLE));
    assert!(drain(&mut c)
        .iter()
        .all(|c| !matches!(c, Command::SetSetpoint(b) if !arms(b))));
    // Flying, late enough: confirmed. The slot's setpoint is replaced by one without the flag.
    let t = TAKEOFF_ARM_CONFIRM + ms(100);
    c.handle_event(t, thesis_mode(MODE_FLY));
    let confirmed = drain(&mut c);
    assert!(!last_setpoint_arms(&confirmed), "{confirmed:?}");
    assert_eq!(c.state(), SessionState::TakingOff);
    // The rest of the takeoff (the next step at 1 s, the climb) arms nothing.
    let mut rest = Vec::new();
    let mut now = t;
    while c.state() == SessionState::TakingOff {
        now += ms(10);
        let z = if now > ms(2000) {
            -0.48
        } else if now > ms(1500) {
            -0.35
        } else {
            0.0
        };
        c.handle_event(now, Event::Pose(pose(now, z)));
        rest.extend(drain(&mut c));
        assert!(now < ms(5000));
    }
    let sps: Vec<_> = rest
        .iter()
        .filter_map(|c| match c {
            Command::SetSetpoint(b) => Some(b),
            _ => None,
        })
        .collect();
    assert!(sps.len() > 1, "{rest:?}");
    assert!(sps.iter().all(|b| !arms(b)), "{rest:?}");
}

fn last_setpoint_arms(cmds: &[Command]) -> bool {
    cmds.iter()
        .rev()
        .find_map(|c| match c {
            Command::SetSetpoint(b) => Some(arms(b)),
            _ => None,
        })
        .expect("a setpoint")
}

/// Chaos seeds 2 and 5: the vehicle follows the ramp 8 cm behind at 0.3 m/s. Its motors
/// stopped as its pose crossed 5 cm, still descending, and it fell onto the floor at
/// 0.64–0.67 m/s. Now, with the ramp at the floor, the base thrust is pressed down (never
/// to 0), and the motors stop only once the vehicle has sat still under the full press.
#[test]
fn a_landing_stops_the_motors_only_once_the_vehicle_sits_on_the_floor() {
    let mut c = ready();
    let mut t = fly(&mut c);
    c.land(t).unwrap();
    let base = last_setpoint(&drain(&mut c)).unwrap().1;
    let mut z: f32 = -0.48;
    let mut on_floor_at = None;
    let mut lowest = base;
    while c.state() == SessionState::Landing {
        t += ms(10);
        z = (z + 0.003).min(0.0);
        if z == 0.0 {
            on_floor_at.get_or_insert(t);
        }
        c.handle_event(t, Event::Pose(pose(t, z)));
        if let Some((_, thr, _)) = last_setpoint(&drain(&mut c)) {
            if c.state() == SessionState::Landing {
                assert!(
                    thr > 0,
                    "a zero base thrust at z = {z} before the touchdown"
                );
                lowest = lowest.min(thr);
            } else {
                assert_eq!(thr, 0);
            }
        }
        assert!(
            c.state() == SessionState::Landing || on_floor_at.is_some(),
            "landed at z = {z} while still descending"
        );
        assert!(t < ms(10_000), "never landed");
    }
    assert_eq!(c.state(), SessionState::Landed);
    let on_floor_at = on_floor_at.unwrap();
    assert_eq!(
        lowest,
        (f32::from(base) * (1.0 - PRESS_DEPTH)).round() as u16,
        "pressed to its depth"
    );
    // The press deepens once the sink speed, measured over SINK_WINDOW, has dropped.
    let press = Duration::from_secs_f32(PRESS_DEPTH / PRESS_RATE_PER_S);
    let after = t - on_floor_at;
    assert!(
        after + ms(20) >= press + TOUCHDOWN_DWELL
            && after <= press + TOUCHDOWN_DWELL + SINK_WINDOW + ms(30),
        "landed {after:?} after reaching the floor"
    );
}

/// Chaos seed 827: after a mocap cut the vehicle's z integrator held it hovering still 11 cm
/// up with the ramp on the floor. The floor timeout took it for one sitting on a raised
/// floor and stopped its motors there; it fell onto the floor at 1.25 m/s. Now it is pressed
/// where it is: it comes down under the press (here, at 0.15 m/s once the base thrust is 3 %
/// under its hover value), no faster than the press allows, and its motors stop only once
/// it sits on the floor.
#[test]
fn a_vehicle_hovering_still_above_the_floor_is_pressed_down_not_dropped() {
    let mut c = ready();
    let mut t = fly(&mut c);
    c.land(t).unwrap();
    let hover = last_setpoint(&drain(&mut c)).unwrap().1;
    let mut z: f32 = -0.48;
    let mut base = hover;
    let mut fastest: f32 = 0.0;
    while c.state() == SessionState::Landing {
        t += ms(10);
        let before = z;
        z = if z < -0.11 {
            z + 0.003
        } else if f32::from(base) < 0.97 * f32::from(hover) {
            (z + 0.0015).min(0.0)
        } else {
            z
        };
        fastest = fastest.max((z - before) / 0.01);
        c.handle_event(t, Event::Pose(pose(t, z)));
        if let Some((_, thr, _)) = last_setpoint(&drain(&mut c)) {
            if c.state() == SessionState::Landing {
                base = thr;
            } else {
                assert_eq!(thr, 0);
                assert_eq!(z, 0.0, "motors stopped {} m up", -z);
            }
        }
        assert!(t < ms(20_000), "never landed");
    }
    assert_eq!(c.state(), SessionState::Landed);
    assert!(fastest <= 0.3 + 1e-3, "{fastest} m/s");
}

/// A vehicle whose pose, inside the band, moves again under the press (it was in the air, 2 cm
/// up) is not down: the still time starts again.
#[test]
fn a_vehicle_that_moves_under_the_press_is_not_down() {
    let mut c = ready();
    let mut t = fly(&mut c);
    c.land(t).unwrap();
    let mut z: f32 = -0.48;
    while z < -0.02 {
        t += ms(10);
        z += 0.003;
        c.handle_event(t, Event::Pose(pose(t, z)));
    }
    // Hovering 2 cm up until the ramp is at the floor and the press is full.
    for _ in 0..60 {
        t += ms(10);
        c.handle_event(t, Event::Pose(pose(t, -0.02)));
    }
    assert_eq!(c.state(), SessionState::Landing);
    // Pushed down by the press: it moves, and the dwell starts again once it is still.
    for k in 0..4 {
        t += ms(10);
        c.handle_event(t, Event::Pose(pose(t, -0.02 + 0.005 * (k + 1) as f32)));
    }
    let moved = t;
    while c.state() == SessionState::Landing {
        t += ms(10);
        c.handle_event(t, Event::Pose(pose(t, 0.0)));
        assert!(t < moved + ms(1000), "never landed");
    }
    assert!(t >= moved + TOUCHDOWN_DWELL - ms(10), "{:?}", t - moved);
}

/// Chaos seeds 2 (a wrong name) and 7 (out-of-order frames): positions stopped mid-landing
/// and the ramp went on, so the firmware flew blind for 300 ms towards a setpoint running
/// away from its last position, pulling thrust off: 0.7 m/s by its fallback. The ramp now
/// waits for positions, and when they come back below it (the fallback went on down) it
/// starts again from the vehicle instead of pulling it back up.
#[test]
fn the_landing_ramp_waits_without_positions_and_resumes_from_the_vehicle() {
    let mut c = ready();
    let mut t = fly(&mut c);
    c.land(t).unwrap();
    for _ in 0..20 {
        t += ms(10);
        c.handle_event(t, Event::Pose(pose(t, -0.45)));
    }
    drain(&mut c);
    let last_pose = t;
    // No pose: the setpoint waits from 60 ms to the firmware's fallback at 300 ms...
    let mut held = None;
    for _ in 0..60 {
        t += ms(10);
        c.handle_event(t, Event::Tick);
        let z = c.status().setpoint.unwrap().pos_m[2];
        let age = t - last_pose;
        if age > RAMP_POSE_MAX_AGE && age < FIRMWARE_POSITION_TIMEOUT {
            let h = *held.get_or_insert(z);
            assert_eq!(z, h, "the ramp moved at {age:?} without positions");
        }
    }
    // ...then descends with the fallback, at the landing's rate.
    let waited = c.status().setpoint.unwrap().pos_m[2];
    let moved = waited - held.unwrap();
    assert!(
        (0.08..0.1).contains(&moved),
        "{moved:.3} m in 300 ms of fallback"
    );
    assert_eq!(c.state(), SessionState::Landing);
    // Back, 15 cm lower than the ramp: it goes on from the vehicle.
    let low = waited + 0.15;
    t += ms(10);
    c.handle_event(t, Event::Pose(pose(t, low)));
    let (p, thr, _) = last_setpoint(&drain(&mut c)).unwrap();
    assert!(
        p[2] >= low,
        "the setpoint {:.3} is above the vehicle {low:.3}",
        p[2]
    );
    assert!(thr > 0);
    t += ms(100);
    c.handle_event(t, Event::Pose(pose(t, low + 0.02)));
    let (p2, _, _) = last_setpoint(&drain(&mut c)).unwrap();
    assert!(p2[2] > p[2], "the ramp goes on down with positions");
}

/// Chaos seed 266: mocap cut while the vehicle came down 3 cm behind the ramp. The ramp's
/// wait held the setpoint below the last position the firmware had, and its z loop, blind,
/// pushed down on that error for 300 ms (0.52 to 0.97 m/s down; 1.32 m/s at the floor).
/// The wait holds at the last pose when the ramp is below it, and the ramp still descends
/// with the fallback after the firmware's position timeout.
#[test]
fn the_landing_ramp_waits_no_lower_than_the_last_pose() {
    let mut c = ready();
    let mut t = fly(&mut c);
    c.land(t).unwrap();
    // The vehicle lags the ramp: 3 cm above it when the poses stop.
    let mut last_z = 0.0;
    for _ in 0..30 {
        t += ms(10);
        c.handle_event(t, Event::Tick);
        last_z = c.status().setpoint.unwrap().pos_m[2] - 0.03;
        c.handle_event(t, Event::Pose(pose(t, last_z)));
    }
    drain(&mut c);
    let last_pose = t;
    let mut seen = 0;
    for _ in 0..40 {
        t += ms(10);
        c.handle_event(t, Event::Tick);
        let age = t - last_pose;
        if age > RAMP_POSE_MAX_AGE && age < FIRMWARE_POSITION_TIMEOUT {
            let z = c.status().setpoint.unwrap().pos_m[2];
            assert!(
                z <= last_z + 1e-6,
                "at {age:?} the setpoint {z:.3} is below the last pose {last_z:.3}"
            );
            seen += 1;
        }
    }
    assert!(seen > 10);
    // The fallback's descent: the ramp goes on down from the last pose.
    let z = c.status().setpoint.unwrap().pos_m[2];
    assert!(
        z > last_z + 0.02,
        "the ramp {z:.3} did not descend with the fallback"
    );
    assert_eq!(c.state(), SessionState::Landing);
}

/// Mocap garbage in time (chaos `out-of-order`, `stale`): a pose captured before the last
/// one taken, or older than the staleness limit, is not the vehicle's position now. It is
/// neither kept nor sent; the next good one is.
#[test]
fn poses_out_of_order_or_older_than_the_limit_are_refused() {
    let mut c = ready();
    // Stale before any other: captured 2.5 s ago.
    c.handle_event(ms(3000), Event::Pose(pose(ms(500), -0.1)));
    assert_eq!(c.status().pose, None);
    assert!(drain(&mut c).is_empty());
    c.handle_event(ms(3000), Event::Pose(pose(ms(3000), -0.1)));
    assert!(drain(&mut c)
        .iter()
        .any(|m| matches!(m, Command::SetPosition(_))));
    // Out of order: captured 50 ms before the one taken.
    c.handle_event(ms(3010), Event::Pose(pose(ms(2950), -0.2)));
    // Captured 2 s ago: out of order and stale.
    c.handle_event(ms(3020), Event::Pose(pose(ms(1020), -0.3)));
    assert!(drain(&mut c).is_empty());
    assert_eq!(c.status().pose.map(|p| p.z), Some(-0.1));
    assert_eq!(c.mocap_age(ms(3020)), Some(ms(20)));
    c.handle_event(ms(3030), Event::Pose(pose(ms(3025), -0.4)));
    assert_eq!(c.status().pose.map(|p| p.z), Some(-0.4));
    assert!(drain(&mut c)
        .iter()
        .any(|m| matches!(m, Command::SetPosition(_))));
}

/// Chaos seed 13: a 1.11 V battery sag left the motors at full command and the vehicle sank
/// at 0.26 m/s, 35 cm below its 0.5 m hover, with the z loop pushing up. A ramp started
/// where the vehicle was took that push away and it touched down at 0.56 m/s. A flying
/// vehicle more than a tracking error below the height it holds starts the ramp from that
/// height; one within it or above it, or a takeoff still climbing, starts from where it is.
#[test]
fn a_landing_from_below_the_held_height_starts_the_ramp_at_that_height() {
    let start = |c: &mut SessionCore, t: Duration, z: f32| {
        c.handle_event(t, Event::Pose(pose(t, z)));
        drain(c);
        c.land(t).unwrap();
        last_setpoint(&drain(c)).unwrap().0[2]
    };
    // Sunk below the hover: the ramp starts at the hover height, above the vehicle...
    let mut c = ready();
    let t = fly(&mut c);
    let held = c.status().setpoint.unwrap().pos_m[2];
    let z0 = start(&mut c, t + ms(10), -0.134);
    assert_eq!(z0, held, "the ramp starts at {z0}, not at the held {held}");
    // ...and comes down at the landing speed, without jumping to the vehicle.
    let mut t = t + ms(10);
    let mut last = z0;
    for _ in 0..50 {
        t += ms(10);
        c.handle_event(t, Event::Pose(pose(t, -0.134)));
        if let Some((p, _, _)) = last_setpoint(&drain(&mut c)) {
            assert!(p[2] >= last && p[2] - last < 0.01, "{last} -> {}", p[2]);
            last = p[2];
        }
    }
    assert!(
        last < -0.134,
        "the ramp reached the vehicle too soon: {last}"
    );
    // A tracking error under the hover: from where it is.
    let mut c = ready();
    let t = fly(&mut c);
    let z0 = start(&mut c, t + ms(10), held + 0.04);
    assert_eq!(z0, held + 0.04);
    // Above the hover: from where it is, not pulled down first.
    let mut c = ready();
    let t = fly(&mut c);
    let z0 = start(&mut c, t + ms(10), -0.55);
    assert_eq!(z0, -0.55);
    // A takeoff's climb: from where it is, not on up to the takeoff height.
    let mut c = ready();
    c.handle_event(ms(0), Event::Pose(pose(ms(0), 0.0)));
    c.takeoff(ms(0)).unwrap();
    assert_eq!(c.state(), SessionState::TakingOff);
    let z0 = start(&mut c, ms(100), -0.1);
    assert_eq!(z0, -0.1);
}

/// Chaos seed 13 after the guard's immediate landing: the ramp led a vehicle sinking under a
/// battery sag by 1–2 cm and its z loop pushed less, 0.65 m/s at the floor. The ramp waits
/// while the vehicle sinks faster than the landing speed by the margin, and goes on with a
/// vehicle that follows it.
#[test]
fn the_landing_ramp_waits_while_the_vehicle_sinks_faster_than_it() {
    let run = |sink_mps: f32| {
        let mut c = ready();
        let mut t = fly(&mut c);
        c.land(t).unwrap();
        let top = c.status().setpoint.unwrap().pos_m[2];
        let mut z = top;
        for _ in 0..40 {
            t += ms(10);
            z += sink_mps * 0.01;
            c.handle_event(t, Event::Pose(pose(t, z)));
        }
        c.status().setpoint.unwrap().pos_m[2] - top
    };
    let speed = SessionCoreConfig::default().landing_speed_mps;
    let fast = run(speed + RAMP_SINK_MARGIN_MPS + 0.2);
    assert!(
        fast < 0.03,
        "the ramp moved {fast:.3} m beside a sinking vehicle"
    );
    let follows = run(speed);
    assert!(
        (0.1..0.13).contains(&follows),
        "the ramp moved {follows:.3} m in 0.4 s with a vehicle following it"
    );
}
