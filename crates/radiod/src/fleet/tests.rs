//! Sessions end to end in virtual time: the scheduler over a `SimRadio` and `FakeFleetAir`.

use std::sync::{Arc, Mutex};
use std::time::Duration;

use crtp::header::{Channel, Direction};
use crtp::message::Service;
use crtp::thesis::ThesisCommander;
use tokio::time::Instant;

use super::*;
use crate::config::{Config, OnStale};
use crate::fleet::core::FIRMWARE_POSITION_CUTOFF;
use crate::radio::fake_air::{FakeCf, FakeFleetAir};
use crate::radio::sim::{RadioLoss, SimRadio, SimRadioConfig};
use crate::scheduler::{self, Position, SchedulerConfig};

struct Rig {
    air: Arc<Mutex<FakeFleetAir>>,
    sched: SchedulerHandle,
    fleet: Sessions,
    shutdown: CancellationToken,
}

fn target(k: u32) -> Target {
    default_target(&crtp::uri::Uri::Sim(k)).unwrap()
}

/// Gives `cf` the firmware core's health variables in its log TOC and makes it answer block
/// `health_id` every 100 ms: Idle, no fallbacks or cuts, no thrust (11 bytes), and `pm.vbat`
/// (from the fake's stock TOC) at 4.0 V.
fn give_health_block(cf: &mut FakeCf, health_id: u8) {
    for (ty, name) in [
        (1, "mode"),
        (3, "wdFallbacks"),
        (3, "wdCuts"),
        (2, "baseThrust"),
    ] {
        cf.log_toc.push((ty, "rfw".to_owned(), name.to_owned()));
    }
    let mut report = vec![0; 11];
    report.extend_from_slice(&4.0f32.to_le_bytes());
    cf.log_data = (health_id, report);
    cf.log_rate_hz = 10.0;
}

fn air_with(present: &[u32]) -> Arc<Mutex<FakeFleetAir>> {
    let mut air = FakeFleetAir::new();
    for k in present {
        let t = target(*k);
        air.add(FakeCf::new(t.address, t.channel, t.rate));
    }
    air.shared()
}

async fn rig_with(
    n: usize,
    air: Arc<Mutex<FakeFleetAir>>,
    cache: &std::path::Path,
    tune: impl Fn(&mut SessionConfig),
) -> Rig {
    rig_on(n, air, SimRadioConfig::default(), cache, tune).await
}

async fn rig_on(
    n: usize,
    air: Arc<Mutex<FakeFleetAir>>,
    radio: SimRadioConfig,
    cache: &std::path::Path,
    tune: impl Fn(&mut SessionConfig),
) -> Rig {
    let through = Box::new(air.clone());
    rig_over(&Config::sim(n), air, through, radio, cache, |sc| {
        sc.connect_timeout = Duration::from_secs(2);
        tune(sc);
    })
    .await
}

/// `config`'s sessions over one scheduler whose radio reaches `air` through `through`
/// (`air` itself, or a wrapper around it), with a TOC cache in `cache`.
async fn rig_over(
    config: &Config,
    air: Arc<Mutex<FakeFleetAir>>,
    through: Box<dyn crate::radio::sim::Air>,
    radio: SimRadioConfig,
    cache: &std::path::Path,
    tune: impl Fn(&mut SessionConfig),
) -> Rig {
    let shutdown = CancellationToken::new();
    let radio = SimRadio::new(radio, through);
    let (sched, _join) =
        scheduler::spawn(radio, SchedulerConfig::default(), shutdown.child_token());
    let schedulers = BTreeMap::from([("sim0".to_owned(), sched.clone())]);
    let cache = cache.to_owned();
    let fleet = Sessions::start_with(
        config,
        &schedulers,
        shutdown.clone(),
        |cf| default_target(&cf.uri),
        |sc| {
            sc.toc_cache = Some(TocCache::new(&cache));
            tune(sc);
        },
    )
    .await;
    Rig {
        air,
        sched,
        fleet,
        shutdown,
    }
}

async fn rig(n: usize, cache: &std::path::Path) -> Rig {
    let present: Vec<u32> = (1..=u32::try_from(n).unwrap()).collect();
    rig_with(n, air_with(&present), cache, |_| {}).await
}

/// Feeds poses at 100 Hz from a shared "true" height (NED z); `None` stops the feed.
fn pose_feeder(h: SessionHandle, sched: SchedulerHandle) -> Arc<Mutex<Option<f32>>> {
    let z = Arc::new(Mutex::new(Some(0.0f32)));
    let zz = z.clone();
    tokio::spawn(async move {
        loop {
            tokio::time::sleep(Duration::from_millis(10)).await;
            let v = *zz.lock().unwrap();
            if let Some(z) = v {
                h.set_pose(Position {
                    x: 0.2,
                    y: 0.1,
                    z,
                    yaw: 0.0,
                    t_mocap: sched.now(),
                });
            }
        }
    });
    z
}

async fn wait_state(h: &SessionHandle, want: SessionState, within: Duration) {
    let r = tokio::time::timeout(within, h.wait_for(|s| s == want)).await;
    assert!(
        r.is_ok(),
        "{} never reached {want:?}: {:?}",
        h.name(),
        h.state()
    );
}

fn decode_setpoint(f: &[u8]) -> Option<([f32; 3], u16)> {
    match ThesisCommander::decode(Direction::Uplink, Channel::C1, f.get(1..)?) {
        Ok(ThesisCommander::Setpoint {
            x_m,
            y_m,
            z_m,
            base_thrust,
            ..
        }) => Some(([x_m, y_m, z_m], base_thrust)),
        _ => None,
    }
}

fn fake_last_setpoint(air: &Arc<Mutex<FakeFleetAir>>, k: u32) -> Option<([f32; 3], u16)> {
    let a = air.lock().unwrap();
    let cf = a.cf(target(k).address)?;
    cf.setpoints.last().and_then(|(_, f)| decode_setpoint(f))
}

fn thrust_control_packets(air: &Arc<Mutex<FakeFleetAir>>, k: u32) -> Vec<u8> {
    let a = air.lock().unwrap();
    a.cf(target(k).address)
        .unwrap()
        .delivered
        .iter()
        .filter(|(_, f)| f.first() == Some(&0xA2))
        .filter_map(|(_, f)| f.get(1).copied())
        .collect()
}

#[tokio::test(start_paused = true)]
async fn full_cycle_with_takeoff_table_on_time_and_height() {
    let dir = tempfile::tempdir().unwrap();
    let r = rig(1, dir.path()).await;
    let h = r.fleet.session("cf1").unwrap().clone();
    let states = r.fleet.wait_started(Duration::from_secs(5)).await;
    assert_eq!(states.get("cf1"), Some(&SessionState::Ready), "{states:?}");
    {
        let s = h.status().borrow().clone();
        assert_eq!(s.protocol_version, Some(12));
        assert_eq!(s.toc_cached, Some((false, false)));
        let a = r.air.lock().unwrap();
        let cf = a.cf(target(1).address).unwrap();
        // Both configured log blocks were created; the 9 PID loops were written.
        assert_eq!(cf.log_blocks, vec![1, 2]);
        let pid = cf
            .delivered
            .iter()
            .filter(|(_, f)| f.first() == Some(&0xA1))
            .count();
        assert_eq!(pid, 9);
    }
    let z = pose_feeder(h.clone(), r.sched.clone());
    tokio::time::sleep(Duration::from_millis(50)).await;

    let t0 = Instant::now();
    h.takeoff().await.unwrap();
    assert_eq!(h.state(), SessionState::TakingOff);
    tokio::time::sleep(Duration::from_millis(500)).await;
    assert_eq!(h.status().borrow().takeoff_step, Some(0));
    assert_eq!(fake_last_setpoint(&r.air, 1).unwrap().1, 19000);
    // Table 4.1 step 0 ends after 1 s.
    tokio::time::sleep(Duration::from_millis(600)).await;
    assert_eq!(h.status().borrow().takeoff_step, Some(1));
    assert_eq!(fake_last_setpoint(&r.air, 1).unwrap().1, 54000);
    // Step 1 ends on height: z < −0.3.
    tokio::time::sleep(Duration::from_secs(2)).await;
    assert_eq!(
        h.state(),
        SessionState::TakingOff,
        "no climb yet, no advance"
    );
    *z.lock().unwrap() = Some(-0.35);
    tokio::time::sleep(Duration::from_millis(100)).await;
    assert_eq!(
        fake_last_setpoint(&r.air, 1).unwrap().1,
        crate::config::SIM_HOVER_BASE_THRUST
    );
    // Thrust controller: off at startup and at takeoff, on at the final step.
    assert_eq!(thrust_control_packets(&r.air, 1), vec![0, 0, 1]);
    // The final step climbs under the thrust controller; FLYING once at 0.5 m (±5 cm).
    assert_eq!(h.state(), SessionState::TakingOff);
    *z.lock().unwrap() = Some(-0.47);
    wait_state(&h, SessionState::Flying, Duration::from_millis(100)).await;
    assert!(t0.elapsed() >= Duration::from_secs(3));
    assert_eq!(thrust_control_packets(&r.air, 1), vec![0, 0, 1]);

    // Land: the vehicle follows the descending setpoint.
    h.land().await.unwrap();
    assert_eq!(h.state(), SessionState::Landing);
    let follow = {
        let h = h.clone();
        let z = z.clone();
        tokio::spawn(async move {
            loop {
                tokio::time::sleep(Duration::from_millis(10)).await;
                if let Some(sp) = h.status().borrow().setpoint {
                    *z.lock().unwrap() = Some(sp.pos_m[2]);
                }
            }
        })
    };
    wait_state(&h, SessionState::Landed, Duration::from_secs(5)).await;
    follow.abort();
    tokio::time::sleep(Duration::from_millis(50)).await;
    assert_eq!(fake_last_setpoint(&r.air, 1).unwrap().1, 0);
    assert!(matches!(
        h.land().await,
        Err(SessionError::FailedPrecondition(_))
    ));
    r.shutdown.cancel();
}

#[tokio::test(start_paused = true)]
async fn geofence_nan_and_not_found() {
    let dir = tempfile::tempdir().unwrap();
    let r = rig(1, dir.path()).await;
    assert!(matches!(
        r.fleet.session("nope"),
        Err(SessionError::NotFound(_))
    ));
    let h = r.fleet.session("cf1").unwrap().clone();
    r.fleet.wait_started(Duration::from_secs(5)).await;
    let z = pose_feeder(h.clone(), r.sched.clone());
    tokio::time::sleep(Duration::from_millis(50)).await;
    // Not flying yet.
    assert!(matches!(
        h.go_to([0.0, 0.0, -1.0], 0.0).await,
        Err(SessionError::FailedPrecondition(_))
    ));
    h.takeoff().await.unwrap();
    tokio::time::sleep(Duration::from_millis(1100)).await;
    *z.lock().unwrap() = Some(-0.5);
    wait_state(&h, SessionState::Flying, Duration::from_millis(100)).await;
    for p in [[f32::NAN, 0.0, -1.0], [5.0, 0.0, -1.0], [0.0, 0.0, 1.0]] {
        assert!(matches!(
            h.go_to(p, 0.0).await,
            Err(SessionError::InvalidArgument(_))
        ));
    }
    let bad = crate::config::PidGains {
        kp: f64::NAN,
        ki: 0.0,
        kd: 0.0,
        i_limit: 1.0,
    };
    assert!(matches!(
        h.set_pid_gains(crtp::thesis::PidIndex::X, bad).await,
        Err(SessionError::InvalidArgument(_))
    ));
    h.go_to([1.0, -1.0, -1.2], 0.3).await.unwrap();
    tokio::time::sleep(Duration::from_millis(50)).await;
    assert_eq!(fake_last_setpoint(&r.air, 1).unwrap().0, [1.0, -1.0, -1.2]);
    // Runtime configuration reaches the firmware.
    h.set_computation_rate(50).await.unwrap();
    h.select_controller(crate::config::ControllerKind::Pid)
        .await
        .unwrap();
    r.shutdown.cancel();
}

async fn fly_one(
    on_stale: OnStale,
) -> (
    Rig,
    SessionHandle,
    Arc<Mutex<Option<f32>>>,
    tempfile::TempDir,
) {
    let dir = tempfile::tempdir().unwrap();
    let r = rig_with(1, air_with(&[1]), dir.path(), |sc| {
        sc.core.on_stale = on_stale
    })
    .await;
    let h = r.fleet.session("cf1").unwrap().clone();
    r.fleet.wait_started(Duration::from_secs(5)).await;
    let z = pose_feeder(h.clone(), r.sched.clone());
    tokio::time::sleep(Duration::from_millis(50)).await;
    h.takeoff().await.unwrap();
    tokio::time::sleep(Duration::from_millis(1100)).await;
    *z.lock().unwrap() = Some(-0.5);
    wait_state(&h, SessionState::Flying, Duration::from_millis(100)).await;
    (r, h, z, dir)
}

#[tokio::test(start_paused = true)]
async fn mocap_stale_in_flight_lands() {
    let (r, h, z, _dir) = fly_one(OnStale::Land).await;
    *z.lock().unwrap() = None;
    tokio::time::sleep(Duration::from_millis(150)).await;
    assert_eq!(h.state(), SessionState::Flying, "not stale yet");
    wait_state(&h, SessionState::Landing, Duration::from_millis(100)).await;
    let age = h.status().borrow().mocap_age.unwrap();
    assert!(age > Duration::from_millis(200), "{age:?}");
    // Without mocap and without firmware reports (the fake Crazyflie has no `rfw.mode`) the
    // thesis core may still be descending on its own after radiod's ramp and floor timeout:
    // no zero base thrust before its longest blind flight is over.
    tokio::time::sleep(Duration::from_secs(6)).await;
    assert_eq!(
        h.state(),
        SessionState::Landing,
        "landed while the firmware may descend"
    );
    wait_state(&h, SessionState::Landed, Duration::from_secs(5)).await;
    let age = h.status().borrow().mocap_age.unwrap();
    assert!(age >= FIRMWARE_POSITION_CUTOFF, "{age:?}");
    r.shutdown.cancel();
}

#[tokio::test(start_paused = true)]
async fn mocap_stale_in_flight_holds_when_configured_then_lands_when_the_hold_is_over() {
    let (r, h, z, _dir) = fly_one(OnStale::Hold).await;
    let sp = h.status().borrow().setpoint;
    *z.lock().unwrap() = None;
    // Stale at 200 ms, held until 200 + 50 (the default `stale_hold_ms`).
    tokio::time::sleep(Duration::from_millis(225)).await;
    assert_eq!(h.state(), SessionState::Flying);
    assert_eq!(h.status().borrow().setpoint, sp);
    assert!(h.status().borrow().mocap_stale);
    // Then it lands, before the firmware's own fallback at 300 ms.
    wait_state(&h, SessionState::Landing, Duration::from_millis(75)).await;
    r.shutdown.cancel();
}

#[tokio::test(start_paused = true)]
async fn local_frame_switch_keeps_the_commanded_position() {
    let (r, h, _z, _dir) = fly_one(OnStale::Land).await;
    h.go_to([0.5, 0.5, -1.0], 0.0).await.unwrap();
    tokio::time::sleep(Duration::from_millis(50)).await;
    let before = h.status().borrow().setpoint.unwrap();
    h.set_local_frame(true).await.unwrap();
    tokio::time::sleep(Duration::from_millis(50)).await;
    let s = h.status().borrow().clone();
    assert_eq!(
        s.setpoint.unwrap().pos_m,
        before.pos_m,
        "commanded position continuous"
    );
    let o = s.local_origin.unwrap();
    assert_eq!(o, [0.2, 0.1, -0.5], "origin at the pose");
    // On the air both moved by the origin.
    let (air_sp, _) = fake_last_setpoint(&r.air, 1).unwrap();
    for i in 0..3 {
        assert!((air_sp[i] - (before.pos_m[i] - o[i])).abs() < 1e-6);
    }
    let last_pos = {
        let a = r.air.lock().unwrap();
        a.cf(target(1).address)
            .unwrap()
            .positions
            .last()
            .unwrap()
            .xyz
    };
    assert!(last_pos.iter().all(|v| v.abs() < 1e-6), "{last_pos:?}");
    h.set_local_frame(false).await.unwrap();
    tokio::time::sleep(Duration::from_millis(50)).await;
    assert_eq!(fake_last_setpoint(&r.air, 1).unwrap().0, before.pos_m);
    r.shutdown.cancel();
}

#[tokio::test(start_paused = true)]
async fn emergency_stop_goes_out_and_is_terminal() {
    let (r, h, _z, _dir) = fly_one(OnStale::Land).await;
    h.emergency_stop();
    wait_state(&h, SessionState::Emergency, Duration::from_millis(20)).await;
    tokio::time::sleep(Duration::from_millis(20)).await;
    assert!(!r
        .air
        .lock()
        .unwrap()
        .cf(target(1).address)
        .unwrap()
        .estops
        .is_empty());
    assert!(h.takeoff().await.is_err());
    r.shutdown.cancel();
}

#[tokio::test(start_paused = true)]
async fn link_lost_then_reconnect_with_backoff() {
    let dir = tempfile::tempdir().unwrap();
    let r = rig_with(1, air_with(&[1]), dir.path(), |sc| {
        sc.backoff_min = Duration::from_millis(400);
    })
    .await;
    let h = r.fleet.session("cf1").unwrap().clone();
    r.fleet.wait_started(Duration::from_secs(5)).await;
    assert_eq!(h.state(), SessionState::Ready);
    let cf = r
        .air
        .lock()
        .unwrap()
        .cfs
        .remove(&target(1).address)
        .unwrap();
    wait_state(&h, SessionState::Lost, Duration::from_secs(3)).await;
    assert!(matches!(
        h.takeoff().await,
        Err(SessionError::Unavailable(_))
    ));
    let back = Instant::now();
    r.air
        .lock()
        .unwrap()
        .add(FakeCf::new(cf.address, cf.channel, cf.rate));
    wait_state(&h, SessionState::Ready, Duration::from_secs(5)).await;
    let took = back.elapsed();
    assert!(
        took >= Duration::from_millis(400),
        "startup waited for the backoff: {took:?}"
    );
    let s = h.status().borrow().clone();
    assert_eq!(s.init_attempts, 2);
    // The second start found both TOCs in the cache.
    assert_eq!(s.toc_cached, Some((true, true)));
    r.shutdown.cancel();
}

#[tokio::test(start_paused = true)]
async fn toc_cache_hit_on_second_start_sends_no_item_requests() {
    let dir = tempfile::tempdir().unwrap();
    let r = rig(1, dir.path()).await;
    r.fleet.wait_started(Duration::from_secs(5)).await;
    let first = r
        .air
        .lock()
        .unwrap()
        .cf(target(1).address)
        .unwrap()
        .toc_item_requests;
    assert_eq!(first, 7 + 2, "every log and param item downloaded once");
    assert!(dir.path().join("4C0C0001.json").exists());
    assert!(dir.path().join("9A7A0001.json").exists());
    r.shutdown.cancel();

    let t0 = Instant::now();
    let r = rig(1, dir.path()).await;
    let states = r.fleet.wait_started(Duration::from_secs(5)).await;
    assert_eq!(states.get("cf1"), Some(&SessionState::Ready));
    let h = r.fleet.session("cf1").unwrap();
    assert_eq!(h.status().borrow().toc_cached, Some((true, true)));
    let second = r
        .air
        .lock()
        .unwrap()
        .cf(target(1).address)
        .unwrap()
        .toc_item_requests;
    assert_eq!(second, 0);
    assert!(t0.elapsed() < Duration::from_secs(2));
    r.shutdown.cancel();
}

#[tokio::test(start_paused = true)]
async fn parallel_startup_with_one_missing_cf() {
    let dir = tempfile::tempdir().unwrap();
    let t0 = Instant::now();
    let r = rig_with(3, air_with(&[1, 3]), dir.path(), |_| {}).await;
    let progress = r.fleet.progress();
    let (a, c) = (
        r.fleet.session("cf1").unwrap().clone(),
        r.fleet.session("cf3").unwrap().clone(),
    );
    // The present ones are ready well before the missing one times out (2 s).
    wait_state(&a, SessionState::Ready, Duration::from_millis(1500)).await;
    wait_state(&c, SessionState::Ready, Duration::from_millis(1500)).await;
    assert!(t0.elapsed() < Duration::from_secs(2));
    assert_eq!(
        r.fleet.session("cf2").unwrap().state(),
        SessionState::Connecting
    );
    let states = r.fleet.wait_started(Duration::from_secs(5)).await;
    assert_eq!(states.get("cf2"), Some(&SessionState::Lost), "{states:?}");
    assert_eq!(states.get("cf1"), Some(&SessionState::Ready));
    assert_eq!(
        progress.borrow().get("cf3").map(|p| p.state),
        Some(SessionState::Ready)
    );
    assert_eq!(
        progress.borrow().get("cf2").map(|p| p.state),
        Some(SessionState::Lost)
    );
    r.shutdown.cancel();
}

#[tokio::test(start_paused = true)]
async fn health_battery_and_latency() {
    let dir = tempfile::tempdir().unwrap();
    let air = air_with(&[1]);
    {
        let mut a = air.lock().unwrap();
        let cf = a.cf_mut(target(1).address).unwrap();
        // Block 1 is the sim config's "battery" block: pm.vbat, f32.
        cf.log_data = (1, 3.7f32.to_le_bytes().to_vec());
        cf.log_rate_hz = 20.0;
    }
    let r = rig_with(1, air, dir.path(), |_| {}).await;
    let h = r.fleet.session("cf1").unwrap().clone();
    r.fleet.wait_started(Duration::from_secs(5)).await;
    tokio::time::sleep(Duration::from_secs(3)).await;
    let s = h.status().borrow().clone();
    assert_eq!(s.battery_v, Some(3.7));
    let hl = s.health;
    assert!(hl.link_up);
    assert!(hl.ack_rate.unwrap() > 0.99, "{hl:?}");
    assert!(hl.latency.unwrap() < Duration::from_millis(50), "{hl:?}");
    assert!((15.0..=25.0).contains(&hl.downlink_hz), "{hl:?}");
    // A lossless link: nothing was sent twice.
    assert_eq!(hl.retries_per_packet, Some(0.0), "{hl:?}");
    assert_eq!(s.pm_state, None);
    r.shutdown.cancel();
}

#[tokio::test(start_paused = true)]
async fn a_telemetry_record_in_a_state_is_a_health_sample_and_the_state_goes_on_without_it() {
    // Port 11 opcode 5: the fake sends its 10 Hz log as a record on one f16 state in ten.
    let dir = tempfile::tempdir().unwrap();
    let air = air_with(&[1]);
    {
        let mut a = air.lock().unwrap();
        let cf = a.cf_mut(target(1).address).unwrap();
        cf.computation_rate_hz = 100.0;
        cf.computation_encoding = crtp::thesis::StateEncoding::F16;
        cf.log_rate_hz = 10.0;
        cf.telemetry_in_state = true;
    }
    let r = rig_with(1, air, dir.path(), |_| {}).await;
    let h = r.fleet.session("cf1").unwrap().clone();
    r.fleet.wait_started(Duration::from_secs(5)).await;
    let mut rx = h.subscribe();
    let (mut health, mut states, mut longer) = (0, 0, 0);
    let end = Instant::now() + Duration::from_secs(1);
    while let Ok(Ok(e)) = tokio::time::timeout_at(end, rx.recv()).await {
        match e {
            CfEvent::Log { block, values, .. } if block == startup::HEALTH_BLOCK => {
                health += 1;
                assert_eq!(values.len(), 5, "{values:?}");
            }
            CfEvent::Computation { packet, .. } => {
                states += 1;
                longer += usize::from(packet.len() != 19);
            }
            _ => {}
        }
    }
    assert!((9..=11).contains(&health), "{health} health samples");
    assert!(states >= 95, "{states} states");
    assert_eq!(
        longer, 0,
        "every state reaches the network as the 18-byte form"
    );
    // The record's battery reached the guard's reading.
    assert_eq!(h.status().borrow().battery_v, Some(3.7));
    r.shutdown.cancel();
}

#[tokio::test(start_paused = true)]
async fn a_runtime_encoding_change_turns_the_telemetry_record_and_the_health_block_over() {
    // Port 11 opcode 5 follows SetComputationEncoding as the startup sets it: on with the
    // health block stopped for a 16-bit encoding, off with the block started for f32.
    let dir = tempfile::tempdir().unwrap();
    let config = Config::sim(1);
    let health_id = u8::try_from(config.crazyflies[0].log.len() + 1).unwrap();
    let air = air_with(&[1]);
    {
        let mut a = air.lock().unwrap();
        give_health_block(a.cf_mut(target(1).address).unwrap(), health_id);
    }
    let r = rig_with(1, air.clone(), dir.path(), |_| {}).await;
    let h = r.fleet.session("cf1").unwrap().clone();
    r.fleet.wait_started(Duration::from_secs(5)).await;
    // What the vehicle was told from `from` on: opcode 5's periods, and the health block's
    // stops and starts.
    let told = |from: usize| {
        let a = air.lock().unwrap();
        let cf = a.cf(target(1).address).unwrap();
        let mut out = Vec::new();
        for (_, f) in cf.delivered.iter().skip(from) {
            match crtp::Message::decode(Direction::Uplink, f) {
                Ok(crtp::Message::Computation(crtp::thesis::Computation::SetTelemetry {
                    period_ms,
                })) => out.push(format!("telemetry {period_ms}")),
                Ok(crtp::Message::Log(crtp::log::Log::StopBlock { block_id }))
                    if block_id == health_id =>
                {
                    out.push("stop".to_owned())
                }
                Ok(crtp::Message::Log(crtp::log::Log::StartBlockV2 { block_id, .. }))
                    if block_id == health_id =>
                {
                    out.push("start".to_owned())
                }
                _ => {}
            }
        }
        (out, cf.delivered.len())
    };
    // The sim config's localization is f32: the startup turned the record off.
    let (at_start, mut seen) = told(0);
    assert_eq!(
        at_start.first().map(String::as_str),
        Some("start"),
        "{at_start:?}"
    );
    assert!(at_start.contains(&"telemetry 0".to_owned()), "{at_start:?}");
    assert!(!at_start.contains(&"stop".to_owned()), "{at_start:?}");
    for (encoding, want) in [
        (crtp::thesis::StateEncoding::F16, ["telemetry 100", "stop"]),
        (crtp::thesis::StateEncoding::F32, ["telemetry 0", "start"]),
        (
            crtp::thesis::StateEncoding::I16 { scale_exp: -10 },
            ["telemetry 100", "stop"],
        ),
    ] {
        h.set_computation_encoding(encoding).await.unwrap();
        let (now_told, n) = told(seen);
        seen = n;
        assert_eq!(now_told, want, "after {encoding:?}");
    }
    r.shutdown.cancel();
}

#[tokio::test(start_paused = true)]
async fn health_measures_resends_and_reads_the_power_state() {
    let dir = tempfile::tempdir().unwrap();
    let air = air_with(&[1]);
    {
        let mut a = air.lock().unwrap();
        let cf = a.cf_mut(target(1).address).unwrap();
        cf.log_toc.push((4, "pm".to_owned(), "state".to_owned()));
        // Block 1, the battery block with pm.state added: pm.vbat (f32), pm.state (i8, 1 is
        // charging).
        let mut data = 3.9f32.to_le_bytes().to_vec();
        data.push(1);
        cf.log_data = (1, data);
        cf.log_rate_hz = 20.0;
    }
    // One exchange in five lost: 1 / (1 − 0.2) = 1.25 transfers per ack, 0.25 resends.
    let radio = SimRadioConfig {
        default_link: RadioLoss {
            packet_loss: 0.2,
            ack_loss: 0.0,
        },
        ..SimRadioConfig::default()
    };
    let r = rig_on(1, air, radio, dir.path(), |sc| {
        sc.crazyflie.log[0].variables.push("pm.state".to_owned());
    })
    .await;
    let h = r.fleet.session("cf1").unwrap().clone();
    r.fleet.wait_started(Duration::from_secs(5)).await;
    tokio::time::sleep(Duration::from_secs(3)).await;
    let s = h.status().borrow().clone();
    assert_eq!(s.battery_v, Some(3.9));
    assert_eq!(s.pm_state, Some(1));
    let retries = s
        .health
        .retries_per_packet
        .expect("a full window has passed");
    assert!((0.15..=0.35).contains(&retries), "{:?}", s.health);
    r.shutdown.cancel();
}

#[tokio::test(start_paused = true)]
async fn emergency_stop_all() {
    let dir = tempfile::tempdir().unwrap();
    let r = rig(2, dir.path()).await;
    r.fleet.wait_started(Duration::from_secs(5)).await;
    r.fleet.emergency_stop_all();
    for name in ["cf1", "cf2"] {
        let h = r.fleet.session(name).unwrap();
        wait_state(&h, SessionState::Emergency, Duration::from_millis(20)).await;
    }
    tokio::time::sleep(Duration::from_millis(20)).await;
    let a = r.air.lock().unwrap();
    for k in [1, 2] {
        assert!(!a.cf(target(k).address).unwrap().estops.is_empty());
    }
    drop(a);
    r.shutdown.cancel();
}

#[tokio::test(start_paused = true)]
async fn a_scheduler_first_used_by_add_is_emergency_stopped_too() {
    let dir = tempfile::tempdir().unwrap();
    let r = rig(1, dir.path()).await;
    // A second radio that no startup session uses (like the daemon's lazily started "udp").
    let air2 = air_with(&[2]);
    let radio = SimRadio::new(SimRadioConfig::default(), Box::new(air2.clone()));
    let (sched2, _join) =
        scheduler::spawn(radio, SchedulerConfig::default(), r.shutdown.child_token());
    let config = Config::sim(2);
    let cf2 = config.crazyflies[1].clone();
    r.fleet
        .add(&config, cf2, &sched2, target(2), |sc| {
            sc.toc_cache = Some(TocCache::new(dir.path()));
        })
        .await
        .unwrap();
    let used = |f: &Sessions| f.schedulers.read().unwrap().len();
    assert_eq!(used(&r.fleet), 2);
    // Another session on a known scheduler adds nothing.
    let mut cf3 = config.crazyflies[1].clone();
    cf3.name = "cf3".to_owned();
    cf3.uri = crtp::uri::Uri::Sim(3);
    r.fleet
        .add(&config, cf3, &r.sched, target(3), |_| {})
        .await
        .unwrap();
    assert_eq!(used(&r.fleet), 2);
    r.fleet.wait_started(Duration::from_secs(5)).await;
    r.fleet.emergency_stop_all();
    tokio::time::sleep(Duration::from_millis(20)).await;
    assert!(!air2
        .lock()
        .unwrap()
        .cf(target(2).address)
        .unwrap()
        .estops
        .is_empty());
    r.shutdown.cancel();
}

#[tokio::test(start_paused = true)]
async fn failed_startup_retries_with_backoff_and_reports_the_error() {
    let dir = tempfile::tempdir().unwrap();
    let air = air_with(&[1]);
    air.lock()
        .unwrap()
        .cf_mut(target(1).address)
        .unwrap()
        .protocol_version = 3;
    let r = rig_with(1, air, dir.path(), |sc| {
        sc.backoff_min = Duration::from_millis(100);
        sc.backoff_max = Duration::from_millis(800);
    })
    .await;
    let h = r.fleet.session("cf1").unwrap().clone();
    tokio::time::sleep(Duration::from_secs(4)).await;
    let s = h.status().borrow().clone();
    assert_ne!(s.state, SessionState::Ready);
    assert!(
        s.last_error.as_deref().unwrap_or("").contains("too old"),
        "{s:?}"
    );
    // 100, 200, 400, 800, 800 ms apart: a handful of attempts in 4 s, not hundreds.
    assert!((3..=8).contains(&s.init_attempts), "{}", s.init_attempts);
    // Fixed firmware: the next attempt succeeds.
    r.air
        .lock()
        .unwrap()
        .cf_mut(target(1).address)
        .unwrap()
        .protocol_version = 12;
    wait_state(&h, SessionState::Ready, Duration::from_secs(2)).await;
    r.shutdown.cancel();
}

/// An air in front of the fake fleet that loses every `n`-th exchange (0: none) while the
/// test says so: a link that goes bad part-way through a run.
struct Lossy {
    inner: Arc<Mutex<FakeFleetAir>>,
    every: Arc<std::sync::atomic::AtomicU32>,
    count: u32,
}

impl crate::radio::sim::Air for Lossy {
    fn uplink(
        &mut self,
        now: Duration,
        address: crtp::uri::Address,
        channel: crtp::uri::RadioChannel,
        rate: crtp::uri::DataRate,
        bytes: &[u8],
    ) -> Option<crtp::safelink::Frame> {
        let n = self.every.load(std::sync::atomic::Ordering::Relaxed);
        self.count = self.count.wrapping_add(1);
        if n > 0 && self.count.is_multiple_of(n) {
            return None;
        }
        self.inner.uplink(now, address, channel, rate, bytes)
    }

    fn broadcast(
        &mut self,
        now: Duration,
        channel: crtp::uri::RadioChannel,
        rate: crtp::uri::DataRate,
        bytes: &[u8],
        reaches: &mut dyn FnMut(crtp::uri::Address) -> bool,
    ) {
        self.inner.broadcast(now, channel, rate, bytes, reaches)
    }
}

/// `config`'s one Crazyflie behind a [`Lossy`] air that loses nothing until the returned
/// knob is set.
async fn lossy_rig(
    config: Config,
    cache: &std::path::Path,
) -> (Rig, Arc<std::sync::atomic::AtomicU32>) {
    let fake = air_with(&[1]);
    let every = Arc::new(std::sync::atomic::AtomicU32::new(0));
    let lossy = Lossy {
        inner: fake.clone(),
        every: every.clone(),
        count: 0,
    };
    let radio = SimRadioConfig::default();
    let r = rig_over(&config, fake, Box::new(lossy), radio, cache, |_| {}).await;
    (r, every)
}

#[tokio::test(start_paused = true)]
async fn the_ack_rate_is_measured_over_the_last_second() {
    let dir = tempfile::tempdir().unwrap();
    let (r, every) = lossy_rig(Config::sim(1), dir.path()).await;
    let h = r.fleet.session("cf1").unwrap().clone();
    r.fleet.wait_started(Duration::from_secs(5)).await;
    let _z = pose_feeder(h.clone(), r.sched.clone());
    // Ten clean seconds, then every other exchange lost.
    tokio::time::sleep(Duration::from_secs(10)).await;
    let clean = h.status().borrow().health.ack_rate.unwrap();
    assert!(clean > 0.99, "{clean}");
    every.store(2, std::sync::atomic::Ordering::Relaxed);
    tokio::time::sleep(Duration::from_millis(2500)).await;
    let s = h.status().borrow().clone();
    let bad = s.health.ack_rate.unwrap();
    // Since the start this would still read above 0.8.
    assert!((0.4..=0.6).contains(&bad), "{:?}", s.health);
    assert_eq!(
        s.state,
        SessionState::Ready,
        "half the acks is not a lost link"
    );
    r.shutdown.cancel();
}

#[tokio::test(start_paused = true)]
async fn no_ack_for_link_lost_ms_is_lost() {
    let dir = tempfile::tempdir().unwrap();
    let mut config = Config::sim(1);
    config.safety.link_lost_ms = 300;
    let (r, every) = lossy_rig(config, dir.path()).await;
    let h = r.fleet.session("cf1").unwrap().clone();
    r.fleet.wait_started(Duration::from_secs(5)).await;
    assert_eq!(h.state(), SessionState::Ready);
    // Every exchange lost from now on.
    every.store(1, std::sync::atomic::Ordering::Relaxed);
    let t0 = Instant::now();
    // Sampled every 10 ms (the session publishes on its own ticks).
    while h.state() != SessionState::Lost {
        tokio::time::sleep(Duration::from_millis(10)).await;
        assert!(t0.elapsed() < Duration::from_secs(2), "never lost");
    }
    let took = t0.elapsed();
    // The configured 300 ms since the last ack, plus at most one stats publication (100 ms)
    // and a session tick; the default would be 500 ms, the 100-failure count longer still.
    assert!(
        (Duration::from_millis(200)..Duration::from_millis(450)).contains(&took),
        "{took:?}"
    );
    r.shutdown.cancel();
}

#[tokio::test(start_paused = true)]
async fn a_flat_battery_in_flight_lands_and_says_why() {
    let (r, h, _z, _dir) = fly_one(OnStale::Land).await;
    {
        let mut a = r.air.lock().unwrap();
        let cf = a.cf_mut(target(1).address).unwrap();
        // Block 1 is the sim config's "battery" block: pm.vbat, f32.
        cf.log_data = (1, 3.0f32.to_le_bytes().to_vec());
        cf.log_rate_hz = 20.0;
    }
    wait_state(&h, SessionState::Landing, Duration::from_secs(2)).await;
    let s = h.status().borrow().clone();
    assert!(
        matches!(s.reason, Some(crate::fleet::core::GuardReason::BatteryLand { volts }) if volts == 3.0),
        "{:?}",
        s.reason
    );
    // Nothing brings it back up.
    assert!(h.go_to([0.0, 0.0, -1.0], 0.0).await.is_err());
    r.shutdown.cancel();
}

#[tokio::test(start_paused = true)]
async fn a_vehicle_measured_outside_the_fence_is_landed_inside() {
    let (r, h, z, _dir) = fly_one(OnStale::Land).await;
    // The vehicle drifts 0.2 m above the 2.5 m top (it was told nothing of the kind).
    *z.lock().unwrap() = Some(-2.7);
    wait_state(&h, SessionState::Landing, Duration::from_millis(100)).await;
    let s = h.status().borrow().clone();
    assert!(
        matches!(
            s.reason,
            Some(crate::fleet::core::GuardReason::OutsideFence { .. })
        ),
        "{:?}",
        s.reason
    );
    tokio::time::sleep(Duration::from_millis(50)).await;
    let sp = fake_last_setpoint(&r.air, 1).unwrap().0;
    assert!(sp[2] >= -2.5, "the ramp starts inside the box: {sp:?}");
    r.shutdown.cancel();
}

#[test]
fn a_udp_crazyflie_re_sends_its_setpoint_four_times_as_often() {
    // docs/daemon.md, "Re-sends under loss": UDP has no acks, so no Safelink retries.
    let config = Config::sim(1);
    let mut cf = config.crazyflies[0].clone();
    let acked = SessionConfig::new(&config, &cf, crate::scheduler::CfId(1), target(1));
    assert_eq!(acked.cf.setpoint_keepalive, Duration::from_millis(100));
    assert_eq!(
        acked.cf.link.loss.max_silence,
        Some(Duration::from_millis(500))
    );
    cf.uri = crtp::uri::Uri::Udp(crtp::uri::UdpUri::new("127.0.0.1", 19850).unwrap());
    let udp = SessionConfig::new(&config, &cf, crate::scheduler::CfId(1), target(1));
    assert_eq!(udp.cf.setpoint_keepalive, Duration::from_millis(25));
}

/// A scheduler that stops closes its stats watch; the session must stop listening to it
/// rather than spin on a `changed()` that is ready at once forever. A spinning task keeps a
/// paused clock from ever advancing, so the check is that virtual time still moves: the body
/// runs on its own thread, and a run that never finishes is reported, not waited for.
#[test]
fn a_stopped_scheduler_does_not_make_its_sessions_spin() {
    let (done_tx, done_rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .start_paused(true)
            .build()
            .unwrap();
        rt.block_on(async {
            let dir = tempfile::tempdir().unwrap();
            let config = Config::sim(1);
            let shutdown = CancellationToken::new();
            let sched_stop = CancellationToken::new();
            let radio = SimRadio::new(SimRadioConfig::default(), Box::new(air_with(&[1])));
            let (sched, join) =
                scheduler::spawn(radio, SchedulerConfig::default(), sched_stop.clone());
            let schedulers = BTreeMap::from([("sim0".to_owned(), sched)]);
            let cache = dir.path().to_owned();
            let fleet = Sessions::start_with(
                &config,
                &schedulers,
                shutdown.clone(),
                |cf| default_target(&cf.uri),
                |sc| sc.toc_cache = Some(TocCache::new(&cache)),
            )
            .await;
            fleet.wait_started(Duration::from_secs(5)).await;
            let h = fleet.session("cf1").unwrap().clone();
            assert_eq!(h.state(), SessionState::Ready);
            sched_stop.cancel();
            let _ = join.await;
            drop(schedulers);
            let t0 = Instant::now();
            tokio::time::sleep(Duration::from_secs(2)).await;
            assert!(t0.elapsed() >= Duration::from_secs(2));
            assert!(!h.status().borrow().health.link_up);
            shutdown.cancel();
        });
        let _ = done_tx.send(());
    });
    // A liveness bound, not a speed figure: the body takes milliseconds when time moves.
    assert!(
        done_rx.recv_timeout(Duration::from_secs(120)).is_ok(),
        "virtual time stopped: a session spins on its stopped scheduler"
    );
}

#[tokio::test(start_paused = true)]
async fn a_query_without_a_reply_names_its_crazyflie_once() {
    let dir = tempfile::tempdir().unwrap();
    let r = rig(1, dir.path()).await;
    let h = r.fleet.session("cf1").unwrap().clone();
    let states = r.fleet.wait_started(Duration::from_secs(5)).await;
    assert_eq!(states.get("cf1"), Some(&SessionState::Ready), "{states:?}");
    r.air
        .lock()
        .unwrap()
        .cf_mut(target(1).address)
        .unwrap()
        .answer_requests = false;
    // The session's error names nobody; the server's status names the Crazyflie, once.
    let controller = h.query_controller().await.unwrap_err();
    let computation = h.query_computation().await.unwrap_err();
    for e in [controller, computation] {
        assert!(matches!(e, SessionError::Unavailable(_)), "{e:?}");
        let s = crate::server::convert::named(e, h.name());
        assert_eq!(s.code(), tonic::Code::Unavailable);
        assert!(s.message().starts_with("cf1: "), "{}", s.message());
        assert_eq!(s.message().matches("cf1").count(), 1, "{}", s.message());
    }
    r.shutdown.cancel();
}

/// An air that stops answering port 10/11 requests for `mute` from the moment the startup
/// creates the health block (`health_id`): the startup's steps after its first health sample
/// (the controller's requests) wait for a retry, so the startup ends well after that sample.
struct MuteAfterHealth {
    inner: Arc<Mutex<FakeFleetAir>>,
    health_id: u8,
    mute: Duration,
    muted_at: Option<Duration>,
}

impl crate::radio::sim::Air for MuteAfterHealth {
    fn uplink(
        &mut self,
        now: Duration,
        address: crtp::uri::Address,
        channel: crtp::uri::RadioChannel,
        rate: crtp::uri::DataRate,
        bytes: &[u8],
    ) -> Option<crtp::safelink::Frame> {
        if let Some(cf) = self.inner.lock().unwrap().cf_mut(address) {
            match self.muted_at {
                None if cf.log_blocks.contains(&self.health_id) => {
                    self.muted_at = Some(now);
                    cf.answer_requests = false;
                }
                Some(at) if now >= at + self.mute => cf.answer_requests = true,
                _ => {}
            }
        }
        self.inner.uplink(now, address, channel, rate, bytes)
    }

    fn broadcast(
        &mut self,
        now: Duration,
        channel: crtp::uri::RadioChannel,
        rate: crtp::uri::DataRate,
        bytes: &[u8],
        reaches: &mut dyn FnMut(crtp::uri::Address) -> bool,
    ) {
        self.inner.broadcast(now, channel, rate, bytes, reaches)
    }
}

/// Chaos seed 51: after a USB error the startup ran again, and its first health sample was
/// more than the silence limit old when the startup ended (the controller and log-block steps
/// after it took that long). The silence watch counted from that sample, so a healthy link,
/// its report arriving every 100 ms, was declared silent the tick after Ready: Lost, a link
/// restart and two more startups while the vehicle flew on. The watch counts from the
/// startup's end.
#[tokio::test(start_paused = true)]
async fn a_slow_startup_is_not_mistaken_for_a_silent_firmware() {
    let dir = tempfile::tempdir().unwrap();
    let config = Config::sim(1);
    let health_id = u8::try_from(config.crazyflies[0].log.len() + 1).unwrap();
    let t = target(1);
    let mut cf = FakeCf::new(t.address, t.channel, t.rate);
    give_health_block(&mut cf, health_id);
    let mut air = FakeFleetAir::new();
    air.add(cf);
    let air = air.shared();
    let mute = MuteAfterHealth {
        inner: air.clone(),
        health_id,
        mute: Duration::from_millis(200),
        muted_at: None,
    };
    let request = crate::scheduler::RequestOptions {
        timeout: Duration::from_millis(450),
        retries: 3,
    };
    let r = rig_over(
        &config,
        air,
        Box::new(mute),
        SimRadioConfig::default(),
        dir.path(),
        |sc| {
            sc.connect_timeout = Duration::from_secs(2);
            sc.request = request;
        },
    )
    .await;
    let h = r.fleet.session("cf1").unwrap().clone();
    r.fleet.wait_started(Duration::from_secs(10)).await;
    assert_eq!(h.state(), SessionState::Ready);
    let ready = h.status().borrow().clone();
    assert!(ready.firmware.is_some(), "no health block: {ready:?}");
    tokio::time::sleep(Duration::from_secs(2)).await;
    let s = h.status().borrow().clone();
    assert_eq!(h.state(), SessionState::Ready, "{s:?}");
    assert_eq!(s.report_losses, 0, "{s:?}");
    assert_eq!(s.init_attempts, 1, "{s:?}");
    r.shutdown.cancel();
}
