//! The session's safety fixes of issue 14, over gRPC against a simulated fleet of thesis-firmware
//! Crazyflies flying the real C core: a mocap cut with `on_stale = "hold"` ends in a reported
//! landing and never in a re-arm when mocap returns (cf1), and a vehicle airborne when its
//! session starts is recognised and landed, never READY (cf2). [`serial`] runs them one at a
//! time on one shared server.
#![cfg(feature = "sim")]

mod common;

use std::time::Duration;

use common::*;
use radiod::fleet::core::FirmwareFault;
use radiod::fleet::SessionState;
use radiod_api::v1 as pb;

fn options() -> ServerOptions {
    ServerOptions {
        cfs: 2,
        configure: |c| {
            c.safety.on_stale = radiod::config::OnStale::Hold;
            for cf in &mut c.crazyflies {
                for b in &mut cf.log {
                    b.period_ms = b.period_ms.max(100);
                }
            }
        },
        ..ServerOptions::default()
    }
}

fn server() -> &'static TestServer {
    shared(options)
}

/// Cut `name`'s mocap until further notice (a `mocap-cut` fault with no end in sight), or end
/// every fault.
fn block_mocap(name: &str, blocked: bool) {
    let world = server().daemon().sim_world().expect("sim world");
    let mut w = radiod::sim_fleet::world::lock(world);
    let at = w.sim_now();
    if blocked {
        w.faults_mut()
            .inject(sim::fault::ScheduledFault {
                at,
                duration_ns: u64::MAX / 2,
                fault: sim::fault::Fault::MocapCut {
                    target: Some(name.to_owned()),
                },
            })
            .expect("a mocap cut");
    } else {
        w.faults_mut().clear();
    }
}

async fn take_off(name: &str, lease: &str) {
    let mut f = pb::flight_client::FlightClient::new(server().authed().await);
    f.takeoff(pb::TakeoffRequest {
        target: Some(target(&[name])),
        lease_id: lease.to_owned(),
        height: 0.5,
        ..Default::default()
    })
    .await
    .unwrap();
    server()
        .wait_state(name, Duration::from_secs(20), |s| s == SessionState::Flying)
        .await;
}

async fn issues(name: &str) -> Vec<String> {
    let mut fleet = pb::fleet_client::FleetClient::new(server().authed().await);
    let cf = fleet
        .get_cf(pb::GetCfRequest { cf: name.into() })
        .await
        .unwrap()
        .into_inner()
        .cf
        .unwrap();
    cf.health.unwrap().issues
}

/// Issue 14, problem 1: before the fix the vehicle stayed FLYING through the firmware's cut
/// and climbed back to 0.5 m by itself when mocap returned.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_mocap_cut_while_holding_lands_and_nothing_re_arms_when_mocap_returns() {
    let _g = serial().await;
    let s = server();
    let lease = s.lease(&["cf1"], "safety").await;
    take_off("cf1", &lease).await;
    block_mocap("cf1", true);
    // The hold ends before the firmware's fallback; then it lands, without positions: the
    // firmware's own descent, and the landing ends when the firmware says its motors stopped
    // (a touchdown, IDLE, or its budget spent, CUT: this vehicle is cut off mid-climb, and
    // its descent does not always find the floor; see docs/firmware.md, "Not done / open").
    s.wait_state("cf1", Duration::from_secs(2), |st| {
        st == SessionState::Landing
    })
    .await;
    let mut fastest: f64 = 0.0;
    let deadline = tokio::time::Instant::now() + Duration::from_secs(10);
    let h = s.daemon().session("cf1").unwrap();
    while h.state() != SessionState::Landed {
        assert!(tokio::time::Instant::now() < deadline, "never LANDED");
        fastest = fastest.max(-s.truth_velocity_world("cf1")[2]);
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    let st = h.status().borrow().clone();
    assert!(
        st.firmware.is_some_and(|f| !f.airborne()),
        "LANDED while the firmware says {:?}",
        st.firmware
    );
    assert!(
        matches!(
            st.fault,
            Some(FirmwareFault::StaleHoldExpired | FirmwareFault::WatchdogCut)
        ),
        "{:?}",
        st.fault
    );
    println!("cf1 came down at up to {fastest:.2} m/s");
    // Mocap back: the vehicle stays down, and the session says so.
    block_mocap("cf1", false);
    tokio::time::sleep(Duration::from_secs(3)).await;
    let z = s.truth_world("cf1")[2];
    assert!(z < 0.1, "cf1 re-armed and climbed to z = {z:.2} m");
    assert_eq!(h.state(), SessionState::Landed);
}

/// Issue 14, problem 8: a session that starts while its vehicle flies (radiod restarted)
/// must not say READY; by default it lands the vehicle.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_vehicle_flying_when_its_session_starts_is_landed_not_ready() {
    let _g = serial().await;
    let s = server();
    let lease = s.lease(&["cf2"], "safety").await;
    take_off("cf2", &lease).await;
    // radiod "restarts" for cf2: the session goes, and a new one connects at once.
    let config = s.daemon().fleet().crazyflie_config("cf2").unwrap();
    s.daemon().remove_cf("cf2").await.unwrap();
    let h = s.daemon().add_cf(config).await.unwrap();
    let first = tokio::time::timeout(
        Duration::from_secs(20),
        h.wait_for(|st| !matches!(st, SessionState::Connecting | SessionState::Initializing)),
    )
    .await
    .expect("startup finished");
    assert_ne!(
        first,
        SessionState::Ready,
        "an airborne vehicle reported READY"
    );
    assert!(
        matches!(first, SessionState::Landing | SessionState::Landed),
        "{first:?}"
    );
    assert_eq!(
        h.status().borrow().fault,
        Some(FirmwareFault::AirborneAtConnect)
    );
    assert!(issues("cf2").await.iter().any(|i| i.contains("airborne")));
    // Under control all the way down: slowly, as the sim's default table's untrimmed hover
    // thrust (50 000) is what the firmware was flying with and the z loop has to unwind it.
    s.wait_state("cf2", Duration::from_secs(30), |st| {
        st == SessionState::Landed
    })
    .await;
    let z = s.truth_world("cf2")[2];
    assert!(z < 0.1, "cf2 still at z = {z:.2} m");
}
