//! Reboots of a Crazyflie, found and reported, on the daemon over the simulated air in virtual
//! time (tokio's clock paused, so each run replays exactly): a thesis vehicle that reboots in
//! the middle of its takeoff is not re-armed by the takeoff's setpoints that radiod still sends
//! before it notices, and a stock vehicle that reboots in flight is found by the same means as
//! a thesis one (its report goes silent, then its log clock has gone back), reported Landed
//! and counted, and flies again on a new takeoff.
#![cfg(feature = "sim")]

use std::sync::Arc;
use std::time::Duration;

use radiod::config::{ComputationConfig, Config, ControllerConfig, FirmwareKind};
use radiod::daemon::{Daemon, DaemonOptions};
use radiod::fleet::core::FirmwareFault;
use radiod::fleet::{SessionHandle, SessionState};
use radiod::sim_fleet::world::lock;
use radiod::sim_fleet::SharedWorld;
use sim::crazyflie::CoreMode;
use tokio_util::sync::CancellationToken;

/// One simulated vehicle, `cf1`, with `firmware`, trimmed as `radiod --sim` trims its takeoff.
async fn start(firmware: FirmwareKind, dir: &std::path::Path) -> (Arc<Daemon>, SharedWorld) {
    let mut config = Config::sim(1);
    let options = DaemonOptions::default();
    let trim = radiod::sim_fleet::hover_trim(&options.sim.profile, &sim::BatteryConfig::default());
    radiod::sim_fleet::trim_takeoff(&mut config, trim);
    config.daemon.recording_dir = dir.join("rec");
    config.daemon.toc_cache_dir = Some(dir.join("toc"));
    for cf in &mut config.crazyflies {
        cf.firmware = firmware;
        if firmware == FirmwareKind::Stock {
            cf.controller = ControllerConfig::default();
            cf.computation = ComputationConfig::default();
        }
    }
    let d = Daemon::start(config, options, CancellationToken::new())
        .await
        .expect("daemon starts");
    let states = d.wait_started(Duration::from_secs(30)).await;
    assert!(
        states.values().all(|s| *s == SessionState::Ready),
        "{states:?}"
    );
    let world = d.sim_world().cloned().expect("a simulated world");
    // Poses at 100 Hz: a fresh one before the takeoff.
    tokio::time::sleep(Duration::from_millis(300)).await;
    (Arc::new(d), world)
}

/// The simulated core's mode (motors on in FLY and FALLBACK).
fn mode(world: &SharedWorld) -> CoreMode {
    lock(world)
        .fleet()
        .crazyflie(0)
        .expect("vehicle 0")
        .core()
        .log()
        .mode
}

fn reboot(world: &SharedWorld) {
    let mut w = lock(world);
    let now = w.sim_now();
    w.fleet_mut()
        .crazyflie_mut(0)
        .expect("vehicle 0")
        .reboot(now);
}

/// Poll every 10 ms (virtual) until `done`, for at most `within`.
async fn wait_for(within: Duration, what: &str, mut done: impl FnMut() -> bool) {
    let end = tokio::time::Instant::now() + within;
    while !done() {
        assert!(
            tokio::time::Instant::now() < end,
            "{what}: not within {within:?}"
        );
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
}

/// The checks after a reboot: the session ends Landed with the reboot's fault and counts, and
/// for `quiet` the core never runs its motors (nothing re-arms it).
async fn reported_down_and_never_re_armed(h: &SessionHandle, world: &SharedWorld) {
    let mut states = vec![h.state()];
    let mut modes = vec![mode(world)];
    for _ in 0..400 {
        tokio::time::sleep(Duration::from_millis(10)).await;
        let (s, m) = (h.state(), mode(world));
        if states.last() != Some(&s) {
            states.push(s);
        }
        if modes.last() != Some(&m) {
            modes.push(m);
        }
    }
    assert!(
        !modes
            .iter()
            .any(|m| matches!(m, CoreMode::Fly | CoreMode::Fallback)),
        "the rebooted core ran its motors again: modes {modes:?}, states {states:?}"
    );
    let status = h.status().borrow().clone();
    assert_eq!(status.state, SessionState::Landed, "states {states:?}");
    assert_eq!(status.fault, Some(FirmwareFault::Rebooted), "{status:?}");
    assert_eq!(status.reboots, 1, "{status:?}");
    assert!(status.report_losses >= 1, "{status:?}");
    // Not reported flying after the reboot: off TAKING_OFF/FLYING at the first state change.
    let after: Vec<_> = states.iter().skip(1).collect();
    assert!(
        !after
            .iter()
            .any(|s| matches!(s, SessionState::Flying | SessionState::TakingOff)),
        "states {states:?}"
    );
}

/// Issue 14: a thesis vehicle reboots 0.5 s into its takeoff (the table's first, 1 s step).
/// For up to the report's silence limit radiod does not know and goes on sending the takeoff's
/// setpoints; a freshly booted core must not take them as a new takeoff and start its motors.
#[tokio::test(start_paused = true)]
async fn a_reboot_during_the_takeoff_is_not_re_armed_by_the_takeoffs_setpoints() {
    let dir = tempfile::tempdir().expect("tempdir");
    let (d, world) = start(FirmwareKind::Thesis, dir.path()).await;
    let h = d.session("cf1").expect("cf1");
    h.takeoff().await.expect("takeoff");
    wait_for(
        Duration::from_secs(2),
        "the core flying the takeoff",
        || mode(&world) == CoreMode::Fly,
    )
    .await;
    // Past radiod's confirmation that the takeoff armed the core (`TAKEOFF_ARM_CONFIRM` and
    // the next report): from then on the takeoff's setpoints cannot arm.
    tokio::time::sleep(Duration::from_millis(500)).await;
    assert_eq!(h.state(), SessionState::TakingOff);
    reboot(&world);
    assert_eq!(mode(&world), CoreMode::Idle);
    reported_down_and_never_re_armed(&h, &world).await;

    // A client's takeoff is a new flight: it arms and flies.
    h.takeoff().await.expect("takeoff after the reboot");
    wait_for(Duration::from_secs(20), "flying again", || {
        h.state() == SessionState::Flying
    })
    .await;
    assert_eq!(mode(&world), CoreMode::Fly);
    d.stop().await;
}

/// Issue 14: reboot detection on the stock firmware (its `supervisor.info` report, the
/// high-level commander flying it): in flight, the report goes silent, the link is restarted,
/// and the startup's first sample has a log clock that went back.
#[tokio::test(start_paused = true)]
async fn a_stock_vehicle_rebooted_in_flight_is_found_reported_and_flies_again() {
    let dir = tempfile::tempdir().expect("tempdir");
    let (d, world) = start(FirmwareKind::Stock, dir.path()).await;
    let h = d.session("cf1").expect("cf1");
    h.takeoff().await.expect("takeoff");
    wait_for(Duration::from_secs(20), "flying", || {
        h.state() == SessionState::Flying
    })
    .await;
    tokio::time::sleep(Duration::from_secs(1)).await;
    let before = h.status().borrow().clone();
    assert_eq!((before.reboots, before.report_losses), (0, 0), "{before:?}");
    reboot(&world);
    // Off FLYING within the report's silence limit and a tick or two.
    wait_for(
        radiod::fleet::core::FIRMWARE_SILENCE + Duration::from_millis(100),
        "off FLYING",
        || h.state() != SessionState::Flying,
    )
    .await;
    reported_down_and_never_re_armed(&h, &world).await;
    assert!(
        h.status().borrow().firmware.is_some(),
        "no firmware report after the reboot"
    );

    h.takeoff().await.expect("takeoff after the reboot");
    wait_for(Duration::from_secs(20), "flying again", || {
        h.state() == SessionState::Flying
    })
    .await;
    d.stop().await;
}
