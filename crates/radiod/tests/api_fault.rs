//! radiod.v1.Fault over gRPC: faults injected into the simulated air reach the sessions (a
//! mocap cut makes the session report stale mocap, and it recovers when the faults are
//! cleared), a dongle unplugged in flight is found again and every state stays true, a reboot
//! in flight is reported and never re-armed, bad specs
//! are INVALID_ARGUMENT, the service is behind the token like every other, and a daemon that
//! drives real radios refuses it (FAILED_PRECONDITION) and refuses a fault plan at start.
#![cfg(feature = "sim")]

mod common;

use std::time::Duration;

use common::*;
use radiod::config::Config;
use radiod::daemon::{Daemon, DaemonOptions, StartError};
use radiod::fleet::SessionState;
use radiod_api::v1 as pb;
use tokio_util::sync::CancellationToken;
use tonic::Code;

const TOKEN: &str = "fault-test-token";

fn options() -> ServerOptions {
    ServerOptions {
        cfs: 2,
        token: Some(TOKEN.to_owned()),
        ..ServerOptions::default()
    }
}

type Faults = pb::fault_client::FaultClient<Authed>;

async fn issues(s: &TestServer, name: &str) -> Vec<String> {
    let mut f = pb::fleet_client::FleetClient::new(s.authed().await);
    let cf = f
        .get_cf(pb::GetCfRequest { cf: name.into() })
        .await
        .expect("get_cf")
        .into_inner()
        .cf
        .expect("cf");
    cf.health.map(|h| h.issues).unwrap_or_default()
}

async fn wait_issue(s: &TestServer, name: &str, want: bool, within: Duration) {
    let deadline = tokio::time::Instant::now() + within;
    loop {
        let stale = issues(s, name).await.iter().any(|i| i.contains("mocap"));
        if stale == want {
            return;
        }
        assert!(
            tokio::time::Instant::now() < deadline,
            "{name}: mocap stale is still {stale} after {within:?}: {:?}",
            issues(s, name).await
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_mocap_cut_through_the_api_makes_the_session_report_stale_mocap() {
    let s = start(options()).await;
    let mut faults: Faults = pb::fault_client::FaultClient::new(s.authed().await);
    wait_issue(&s, "cf1", false, Duration::from_secs(5)).await;

    let r = faults
        .inject_faults(pb::InjectFaultsRequest {
            specs: vec!["mocap-cut:cf1@0s+30s".into()],
        })
        .await
        .expect("inject")
        .into_inner();
    assert_eq!(r.faults.len(), 1);
    let f = &r.faults[0];
    assert_eq!((f.kind.as_str(), f.target.as_str()), ("mocap-cut", "cf1"));
    assert_eq!(f.duration.as_ref().map(|d| d.seconds), Some(30));
    wait_issue(&s, "cf1", true, Duration::from_secs(5)).await;
    assert!(
        !issues(&s, "cf2").await.iter().any(|i| i.contains("mocap")),
        "cf2 is not cut"
    );

    let list = faults
        .list_faults(pb::ListFaultsRequest {})
        .await
        .expect("list")
        .into_inner();
    assert_eq!(list.faults.len(), 1);
    assert!(list.faults[0].active);
    // The listed spec is the --fault form, with the absolute start.
    let start = list.faults[0].start.expect("start");
    assert!(list.faults[0].spec.starts_with("mocap-cut:cf1@"));
    assert!(list.sim_time.expect("sim time").seconds >= start.seconds);

    let cleared = faults
        .clear_faults(pb::ClearFaultsRequest {})
        .await
        .expect("clear")
        .into_inner();
    assert_eq!(cleared.cleared, 1);
    wait_issue(&s, "cf1", false, Duration::from_secs(5)).await;
    s.stop();
}

async fn get_cf(s: &TestServer, name: &str) -> pb::Cf {
    let mut f = pb::fleet_client::FleetClient::new(s.authed().await);
    f.get_cf(pb::GetCfRequest { cf: name.into() })
        .await
        .expect("get_cf")
        .into_inner()
        .cf
        .expect("cf")
}

/// Issue 14: the dongle unplugged for 1.5 s while cf1 flies and cf2 waits on the ground.
/// Before the fix the scheduler stopped at the disconnect and never came back.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_dongle_unplugged_in_flight_is_found_again_and_every_state_stays_true() {
    let s = start(options()).await;
    let lease = s.lease(&["cf1"], "replug").await;
    let mut flight = pb::flight_client::FlightClient::new(s.authed().await);
    flight
        .takeoff(pb::TakeoffRequest {
            target: Some(target(&["cf1"])),
            lease_id: lease.clone(),
            height: 0.5,
            ..Default::default()
        })
        .await
        .expect("takeoff");
    s.wait_state("cf1", Duration::from_secs(20), |st| {
        st == SessionState::Flying
    })
    .await;
    let scheduler = s
        .daemon()
        .schedulers()
        .into_values()
        .next()
        .expect("the simulated radio's scheduler");

    let mut faults: Faults = pb::fault_client::FaultClient::new(s.authed().await);
    faults
        .inject_faults(pb::InjectFaultsRequest {
            specs: vec!["dongle-unplug@0s+1500ms".into()],
        })
        .await
        .expect("inject");
    // At once: both links are lost, and the API says why.
    for name in ["cf1", "cf2"] {
        s.wait_state(name, Duration::from_secs(1), |st| st == SessionState::Lost)
            .await;
    }
    let cf = get_cf(&s, "cf1").await;
    assert_eq!(cf.state_reason, "radio unplugged");
    let health = cf.health.expect("health");
    assert_eq!(health.status, pb::HealthStatus::Failed as i32);
    assert!(
        health.issues.iter().any(|i| i == "radio unplugged"),
        "{:?}",
        health.issues
    );
    assert!(scheduler.stats().borrow().radio.unplugged);

    // Plugged back: the idle vehicle is Ready again; the flying one is down or coming down,
    // as its firmware says (cut by its watchdog, or still in its fallback and landed).
    s.wait_state("cf2", Duration::from_secs(15), |st| {
        st == SessionState::Ready
    })
    .await;
    let after = s
        .wait_state("cf1", Duration::from_secs(15), |st| {
            !matches!(
                st,
                SessionState::Lost | SessionState::Connecting | SessionState::Initializing
            )
        })
        .await;
    assert!(
        matches!(after, SessionState::Landed | SessionState::Landing),
        "cf1 after the replug: {after:?}"
    );
    s.wait_state("cf1", Duration::from_secs(15), |st| {
        st == SessionState::Landed
    })
    .await;
    // Cut (the fault says so), or brought down by its own fallback and idle on the floor, or
    // (positions back while its fallback was still descending: it holds where it is) landed by
    // radiod. In that last case the landing can end on the floor a little before the next
    // firmware report (every 100 ms) shows the motors off: wait for that report, boundedly.
    let mut status = None;
    for _ in 0..20 {
        let st = s
            .daemon()
            .session("cf1")
            .expect("cf1")
            .status()
            .borrow()
            .clone();
        let down = st.firmware.is_some_and(|fw| !fw.airborne());
        status = Some(st);
        if down {
            break;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let status = status.expect("a status");
    assert_eq!(status.state, SessionState::Landed);
    let fw = status.firmware.expect("the firmware's report");
    assert!(!fw.airborne(), "Landed while airborne: {status:?}");
    assert!(
        !fw.motors_cut() || status.fault.is_some(),
        "a cut without its fault: {status:?}"
    );
    let radio = scheduler.stats().borrow().radio.clone();
    assert_eq!((radio.unplugs, radio.replugs), (1, 1), "{radio:?}");
    assert!(!radio.unplugged);

    // Nothing re-arms it: it stays on the floor, Landed, until a client takes off again.
    tokio::time::sleep(Duration::from_secs(1)).await;
    for _ in 0..30 {
        let z = s.truth_world("cf1")[2];
        assert!(z < 0.1, "cf1 re-armed and climbed to z = {z:.2} m");
        assert_eq!(
            s.daemon().session("cf1").expect("cf1").state(),
            SessionState::Landed
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    s.stop();
}

/// Issue 14, chaos seeds 3 and 6: cf1 reboots in flight. Its motors stop and it falls; its log
/// blocks and Safelink bits are gone, so its reports stop. radiod must notice (the report's
/// silence, then the firmware's clock gone back at the startup that follows), say so (Landed,
/// "vehicle rebooted", counted), re-create the log blocks so the firmware's report resumes,
/// and never re-arm it: the rebooted core stays on the floor until a client takes off again,
/// which then flies.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_reboot_in_flight_is_reported_landed_and_nothing_re_arms_it() {
    let s = start(options()).await;
    let lease = s.lease(&["cf1"], "reboot").await;
    let mut flight = pb::flight_client::FlightClient::new(s.authed().await);
    let takeoff = pb::TakeoffRequest {
        target: Some(target(&["cf1"])),
        lease_id: lease.clone(),
        height: 0.5,
        ..Default::default()
    };
    flight.takeoff(takeoff.clone()).await.expect("takeoff");
    s.wait_state("cf1", Duration::from_secs(20), |st| {
        st == SessionState::Flying
    })
    .await;
    let session = s.daemon().session("cf1").expect("cf1");
    let attempts = session.status().borrow().init_attempts;
    let before = get_cf(&s, "cf1").await;
    assert_eq!((before.reboots, before.report_losses), (0, 0), "{before:?}");

    let mut faults: Faults = pb::fault_client::FaultClient::new(s.authed().await);
    faults
        .inject_faults(pb::InjectFaultsRequest {
            specs: vec!["reboot:cf1@0s".into()],
        })
        .await
        .expect("inject");
    // Off FLYING within the firmware report's silence and a tick or two.
    s.wait_state("cf1", Duration::from_secs(2), |st| {
        st != SessionState::Flying
    })
    .await;
    s.wait_state("cf1", Duration::from_secs(15), |st| {
        st == SessionState::Landed
    })
    .await;
    let status = session.status().borrow().clone();
    assert_eq!(status.reboots, 1, "{status:?}");
    assert!(status.report_losses >= 1, "{status:?}");
    assert!(status.init_attempts > attempts, "{status:?}");
    let cf = get_cf(&s, "cf1").await;
    assert!(
        cf.state_reason.contains("rebooted"),
        "{:?}",
        cf.state_reason
    );
    // The API counts it too (Cf.reboots, Cf.report_losses), and only for cf1.
    assert_eq!(cf.reboots, 1, "{cf:?}");
    assert_eq!(cf.report_losses, status.report_losses, "{cf:?}");
    let cf2 = get_cf(&s, "cf2").await;
    assert_eq!((cf2.reboots, cf2.report_losses), (0, 0), "{cf2:?}");

    // The log blocks are back: the firmware's report arrives again.
    let mut events = session.subscribe();
    let report = tokio::time::timeout(Duration::from_secs(3), async {
        loop {
            match events.recv().await {
                Ok(radiod::fleet::CfEvent::Log { block, .. })
                    if block == radiod::fleet::startup::HEALTH_BLOCK =>
                {
                    return;
                }
                Ok(_) | Err(tokio::sync::broadcast::error::RecvError::Lagged(_)) => {}
                Err(e) => panic!("events: {e}"),
            }
        }
    })
    .await;
    assert!(report.is_ok(), "no firmware report after the reboot");

    // Nothing re-arms it.
    for _ in 0..30 {
        let z = s.truth_world("cf1")[2];
        assert!(z < 0.1, "cf1 re-armed and climbed to z = {z:.2} m");
        assert_eq!(session.state(), SessionState::Landed);
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    // A client's takeoff is a new flight: it arms and flies.
    flight
        .takeoff(takeoff)
        .await
        .expect("takeoff after the reboot");
    s.wait_state("cf1", Duration::from_secs(20), |st| {
        st == SessionState::Flying
    })
    .await;
    assert!(s.truth_world("cf1")[2] > 0.3);
    s.stop();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_specs_are_invalid_and_the_service_needs_the_token() {
    let s = start(ServerOptions {
        ready: false,
        ..options()
    })
    .await;
    let mut faults: Faults = pb::fault_client::FaultClient::new(s.authed().await);
    for (specs, what) in [
        (vec![], "no specs"),
        (vec!["mocap-cut:cf1@0s".to_owned()], "no duration"),
        (vec!["mocap-cut:cf9@0s+1s".to_owned()], "unknown vehicle"),
        (vec!["client-vanish@0s".to_owned()], "client-side"),
        (vec!["x".repeat(300)], "too long"),
        // All or nothing: the good first spec is not injected either.
        (
            vec!["mocap-cut@0s+1s".to_owned(), "reboot@1s".to_owned()],
            "one bad of two",
        ),
    ] {
        let r = faults
            .inject_faults(pb::InjectFaultsRequest { specs })
            .await;
        assert_eq!(code(r, what), Code::InvalidArgument, "{what}");
    }
    let list = faults.list_faults(pb::ListFaultsRequest {}).await.unwrap();
    assert!(list.into_inner().faults.is_empty(), "nothing was injected");

    let mut anon = pb::fault_client::FaultClient::new(s.with_token(None).await);
    let r = anon.list_faults(pb::ListFaultsRequest {}).await;
    assert_eq!(code(r, "list without a token"), Code::Unauthenticated);
    let r = anon
        .inject_faults(pb::InjectFaultsRequest {
            specs: vec!["mocap-cut@0s+1s".into()],
        })
        .await;
    assert_eq!(code(r, "inject without a token"), Code::Unauthenticated);
    s.stop();
}

/// A daemon without the simulated air: no simulated radio, no Crazyflie (nothing to open).
fn real_config(c: &mut Config) {
    c.crazyflies.clear();
    c.radios.clear();
    c.mocap.clear();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn real_radios_refuse_faults() {
    let s = start(ServerOptions {
        cfs: 1,
        ready: false,
        configure: real_config,
        ..ServerOptions::default()
    })
    .await;
    let mut faults: Faults = pb::fault_client::FaultClient::new(s.authed().await);
    let r = faults
        .inject_faults(pb::InjectFaultsRequest {
            specs: vec!["mocap-cut@0s+1s".into()],
        })
        .await;
    assert_eq!(code(r, "inject on real radios"), Code::FailedPrecondition);
    let r = faults.list_faults(pb::ListFaultsRequest {}).await;
    assert_eq!(code(r, "list on real radios"), Code::FailedPrecondition);
    let r = faults.clear_faults(pb::ClearFaultsRequest {}).await;
    assert_eq!(code(r, "clear on real radios"), Code::FailedPrecondition);
    s.stop();

    // A fault plan (radiod --fault) with real radios: the daemon does not start.
    let mut c = Config::sim(1);
    real_config(&mut c);
    let dir = tempfile::tempdir().expect("tempdir");
    c.daemon.recording_dir = dir.path().join("rec");
    let mut o = DaemonOptions::default();
    o.sim
        .faults
        .faults
        .push(sim::fault::ScheduledFault::parse_spec("mocap-cut@1s+1s").unwrap());
    let e = Daemon::start(c, o, CancellationToken::new())
        .await
        .unwrap_err();
    assert!(matches!(e, StartError::FaultsNeedSim), "{e}");
}

/// Health's battery-low flag follows the configured `[safety] battery_warn_v` (it was a fixed
/// 3.3 V): a sag to about 3.6 V is low under a 3.8 V warning voltage.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_battery_is_low_below_the_configured_warning_voltage() {
    let s = start_own(ServerOptions {
        cfs: 1,
        configure: |c| c.safety.battery_warn_v = 3.8,
        ..ServerOptions::default()
    });
    let mut faults = pb::fault_client::FaultClient::new(s.channel().await);
    faults
        .inject_faults(pb::InjectFaultsRequest {
            specs: vec!["battery-sag:cf1@0s+120s,drop_v=0.6".into()],
        })
        .await
        .expect("inject");
    let mut f = pb::fleet_client::FleetClient::new(s.channel().await);
    // Bounded wait for a pm.vbat sample taken during the sag.
    let mut seen = None;
    for _ in 0..200 {
        let cf = f
            .get_cf(pb::GetCfRequest { cf: "cf1".into() })
            .await
            .expect("get_cf")
            .into_inner()
            .cf
            .expect("cf");
        let h = cf.health.expect("health");
        if let Some(b) = h.battery.filter(|b| b.voltage < 3.8) {
            seen = Some((b, h.issues));
            break;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let (battery, issues) = seen.expect("no battery sample under 3.8 V during the sag");
    // Above the old fixed 3.3 V, under the configured 3.8 V.
    assert!(battery.voltage > 3.3, "{battery:?}");
    assert!(battery.low, "{battery:?}");
    assert!(issues.iter().any(|i| i == "battery low"), "{issues:?}");
    s.stop();
}
