//! The whole daemon over the simulated fleet, in virtual time.

use std::collections::{BTreeMap, BTreeSet};
use std::time::Duration;

use super::*;
use crate::fleet::SessionState;
use crate::sim_fleet::world::lock;

pub(super) fn config(n: usize, dir: &std::path::Path) -> Config {
    let mut c = Config::sim(n);
    c.daemon.recording_dir = dir.join("rec");
    c.daemon.toc_cache_dir = Some(dir.join("toc"));
    c
}

fn truth(d: &Daemon, v: usize) -> [f64; 3] {
    let w = lock(d.sim_world().unwrap());
    let p = w.fleet().world().truth(v).unwrap().body.position_ned_m;
    [p.x, p.y, p.z]
}

async fn all_reach(d: &Daemon, want: SessionState, within: Duration) {
    let r = tokio::time::timeout(within, async {
        for (_, h) in d.fleet().sessions() {
            h.wait_for(|s| s == want || s == SessionState::Emergency)
                .await;
        }
    })
    .await;
    let states: Vec<_> = d
        .fleet()
        .sessions()
        .into_iter()
        .map(|(n, h)| (n.to_owned(), h.state()))
        .collect();
    assert!(r.is_ok(), "not all {want:?} within {within:?}: {states:?}");
    assert!(states.iter().all(|(_, s)| *s == want), "{states:?}");
}

/// The daemon over `config(n, dir)`, once every Crazyflie is Ready.
async fn ready(
    n: usize,
    dir: &std::path::Path,
    options: DaemonOptions,
    shutdown: &CancellationToken,
) -> Daemon {
    let d = Daemon::start(config(n, dir), options, shutdown.clone())
        .await
        .unwrap();
    let states = d.wait_started(Duration::from_secs(30)).await;
    assert!(
        states.values().all(|s| *s == SessionState::Ready),
        "{states:?}"
    );
    d
}

#[tokio::test(start_paused = true)]
async fn four_simulated_crazyflies_fly_end_to_end() {
    let dir = tempfile::tempdir().unwrap();
    let shutdown = CancellationToken::new();
    let options = DaemonOptions {
        record: true,
        ..DaemonOptions::default()
    };
    let d = ready(4, dir.path(), options, &shutdown).await;
    // Wait for poses to arrive, then take all four off with the table-driven routine.
    tokio::time::sleep(Duration::from_millis(200)).await;
    let starts: Vec<[f64; 3]> = (0..4).map(|v| truth(&d, v)).collect();
    for (_, h) in d.fleet().sessions() {
        h.takeoff().await.unwrap();
    }
    all_reach(&d, SessionState::Flying, Duration::from_secs(20)).await;
    // Config::sim's takeoff ends at the vehicle's hover trim; the 16 s are what the untrimmed
    // table 4.1 needed for the z integrator to settle, kept as a margin.
    tokio::time::sleep(Duration::from_secs(16)).await;
    for (v, s) in starts.iter().enumerate() {
        let p = truth(&d, v);
        let climbed = s[2] - p[2];
        assert!(climbed > 0.3, "cf{} climbed only {climbed:.2} m", v + 1);
    }
    // Go-to: each 0.5 m forward of where it hovers.
    let mut goals = Vec::new();
    for (v, (_, h)) in d.fleet().sessions().into_iter().enumerate() {
        let sp = h.status().borrow().setpoint.unwrap();
        let goal = [sp.pos_m[0] + 0.5, sp.pos_m[1], sp.pos_m[2]];
        h.go_to(goal, 0.0).await.unwrap();
        goals.push((v, goal));
    }
    tokio::time::sleep(Duration::from_secs(8)).await;
    for (v, g) in &goals {
        let p = truth(&d, *v);
        let err = ((p[0] - f64::from(g[0])).powi(2)
            + (p[1] - f64::from(g[1])).powi(2)
            + (p[2] - f64::from(g[2])).powi(2))
        .sqrt();
        eprintln!("cf{} go-to error {err:.3} m at {p:?} goal {g:?}", v + 1);
        assert!(err < 0.08, "cf{} is {err:.3} m from its go-to goal", v + 1);
    }
    for (_, h) in d.fleet().sessions() {
        h.land().await.unwrap();
    }
    all_reach(&d, SessionState::Landed, Duration::from_secs(20)).await;
    for v in 0..4 {
        assert!(truth(&d, v)[2] > -0.1, "cf{} not down", v + 1);
    }
    let info = d.stop().await.unwrap();
    assert!(info.stats.finished, "{:?}", info.stats);
    let topics = &info.stats.messages;
    for t in [
        "/cf/cf1/pose",
        "/cf/cf4/state",
        "/cf/cf2/log",
        "/cf/cf3/setpoint",
        "/cf/cf3/setpoint_pose",
        // The scene pump's, once a second, and the file's `map` → `world` transform.
        "/geofence",
        "/network",
        "/tf_static",
    ] {
        assert!(
            topics.get(t).copied().unwrap_or(0) > 0,
            "no {t} in {topics:?}"
        );
    }
    // One file, so one fixed transform.
    assert_eq!(topics["/tf_static"], 1, "{topics:?}");
}

/// A 0.5 m takeoff on `Config::sim`'s table (its final step at the vehicle's hover trim,
/// `config::SIM_HOVER_BASE_THRUST`) settles at its setpoint: from 7 s after the takeoff on, the
/// true height is within 5 cm of 0.5 m (measured: 2.1 cm), and the climb's overshoot stays
/// under 0.7 m (measured: 0.66 m; the open-loop 54000 step leaves it climbing fast).
#[tokio::test(start_paused = true)]
async fn a_half_metre_takeoff_hovers_at_half_a_metre() {
    let dir = tempfile::tempdir().unwrap();
    let shutdown = CancellationToken::new();
    let d = ready(1, dir.path(), DaemonOptions::default(), &shutdown).await;
    tokio::time::sleep(Duration::from_millis(200)).await;
    let (_, h) = d.fleet().sessions().into_iter().next().unwrap();
    h.takeoff_to(0.5).await.unwrap();
    let (mut peak, mut worst) = (0.0f64, 0.0f64);
    // 10 s sampled every 50 ms: heights above the floor (the world is NED).
    for i in 0..200 {
        tokio::time::sleep(Duration::from_millis(50)).await;
        let up = -truth(&d, 0)[2];
        peak = peak.max(up);
        if i >= 140 {
            worst = worst.max((up - 0.5).abs());
        }
    }
    eprintln!("0.5 m takeoff: peak {peak:.3} m, hover error {worst:.3} m over 7-10 s");
    assert_eq!(h.state(), SessionState::Flying);
    assert!(worst < 0.05, "hover error {worst:.3} m");
    assert!(peak < 0.7, "climbed to {peak:.3} m");
    shutdown.cancel();
}

#[tokio::test(start_paused = true)]
async fn a_stop_lands_what_is_in_the_air_before_it_lets_go() {
    // What SIGTERM does first (server::run): every flying vehicle is landed under control,
    // not left to its firmware's watchdog.
    let dir = tempfile::tempdir().unwrap();
    let shutdown = CancellationToken::new();
    let d = ready(2, dir.path(), DaemonOptions::default(), &shutdown).await;
    tokio::time::sleep(Duration::from_millis(200)).await;
    for (_, h) in d.fleet().sessions() {
        h.takeoff().await.unwrap();
    }
    all_reach(&d, SessionState::Flying, Duration::from_secs(20)).await;
    tokio::time::sleep(Duration::from_secs(3)).await;
    assert!((0..2).all(|v| -truth(&d, v)[2] > 0.3));
    let left = d.land_airborne(crate::server::LAND_ON_STOP).await;
    assert!(left.is_empty(), "{left:?}");
    for (name, h) in d.fleet().sessions() {
        assert_eq!(h.state(), SessionState::Landed, "{name}");
    }
    assert!((0..2).all(|v| -truth(&d, v)[2] < 0.05));
    // Nothing was airborne the second time: nothing to do, at once.
    assert!(d.land_airborne(Duration::ZERO).await.is_empty());
    shutdown.cancel();
}

#[tokio::test(start_paused = true)]
async fn a_sim_crazyflie_flies_on_the_radio_its_config_names() {
    // Config::sim puts cf5 on sim1; moved to sim0, it is served there (the air follows the
    // config's layout) and sim1 carries nothing.
    let dir = tempfile::tempdir().unwrap();
    let mut c = config(5, dir.path());
    c.crazyflies[4].radio = Some("sim0".to_owned());
    assert_eq!(
        ready_cfs_per_radio(c, DaemonOptions::default(), &["sim0", "sim1"]).await,
        [5, 0]
    );
}

/// Starts the daemon on `c`, waits until every Crazyflie is Ready, and counts the Crazyflies
/// each of `radios`' schedulers carries.
async fn ready_cfs_per_radio(c: Config, options: DaemonOptions, radios: &[&str]) -> Vec<usize> {
    let d = Daemon::start(c, options, CancellationToken::new())
        .await
        .unwrap();
    let states = d.wait_started(Duration::from_secs(30)).await;
    assert!(
        states.values().all(|s| *s == SessionState::Ready),
        "{states:?}"
    );
    let schedulers = d.schedulers();
    let mut counts = Vec::new();
    for r in radios {
        counts.push(schedulers[*r].stats_now().await.unwrap().cfs.len());
    }
    counts
}

#[tokio::test(start_paused = true)]
async fn the_load_layout_of_radiod_sim_12_connects_every_crazyflie_on_its_radio() {
    use crate::radio::sim::SimDongle;
    let dir = tempfile::tempdir().unwrap();
    let mut c = Config::sim_by_load(12, SimDongle::Cr2Inline);
    c.daemon.recording_dir = dir.path().join("rec");
    c.daemon.toc_cache_dir = Some(dir.path().join("toc"));
    // Five agents on sim0, the other seven beside three agents on sim1.
    let on = |r: &str| {
        c.crazyflies
            .iter()
            .filter(|cf| cf.radio.as_deref() == Some(r))
            .count()
    };
    assert_eq!((c.radios.len(), on("sim0"), on("sim1")), (2, 5, 7));
    let options = DaemonOptions {
        sim: SimOptions {
            dongle: SimDongle::Cr2Inline,
            ..SimOptions::default()
        },
        ..DaemonOptions::default()
    };
    assert_eq!(
        ready_cfs_per_radio(c, options, &["sim0", "sim1"]).await,
        [5, 7]
    );
}

#[tokio::test(start_paused = true)]
async fn network_mocap_poses_reach_their_session_by_rigid_body() {
    use crate::mocap::{BodyPose, PoseSink};
    let dir = tempfile::tempdir().unwrap();
    let mut c = config(2, dir.path());
    // No simulated mocap: only what this test hands the router arrives.
    c.mocap.clear();
    c.crazyflies[1].rigid_body = Some("body_b".to_owned());
    let d = Daemon::start(c, DaemonOptions::default(), CancellationToken::new())
        .await
        .unwrap();
    let pose = |body: &str, x: f32| BodyPose {
        body: body.to_owned(),
        position_ned_m: [x, 0.5, -0.1],
        quaternion: [0.0, 0.0, 0.0, 1.0],
        yaw_rad: 0.0,
        captured: tokio::time::Instant::now(),
    };
    let sink: &dyn PoseSink = d.poses();
    sink.poses(&[
        pose("cf1", 1.0),
        pose("body_b", 2.0),
        pose("cf2", 3.0), // cf2 is tracked as body_b, not by its name
        pose("ghost", 4.0),
        pose("cf1", f32::NAN),
    ]);
    tokio::time::sleep(Duration::from_millis(50)).await;
    let x = |n: &str| d.session(n).unwrap().status().borrow().pose.map(|p| p.x);
    assert_eq!(x("cf1"), Some(1.0));
    assert_eq!(x("cf2"), Some(2.0));
    let s = d.poses().stats();
    assert_eq!((s.routed, s.unknown_body, s.not_finite), (2, 2, 1), "{s:?}");
    d.stop().await;
}

/// Mocap garbage: a second body with cf1's name a metre away (chaos `duplicate-name`). Which
/// one is cf1 is not known, so cf1 gets neither (its positions go stale, handled as such);
/// cf2, in the same frame, keeps its pose.
#[tokio::test(start_paused = true)]
async fn a_body_seen_twice_in_a_frame_gets_no_pose_and_the_others_keep_theirs() {
    use crate::mocap::{BodyPose, PoseSink};
    let dir = tempfile::tempdir().unwrap();
    let mut c = config(2, dir.path());
    c.mocap.clear();
    let d = Daemon::start(c, DaemonOptions::default(), CancellationToken::new())
        .await
        .unwrap();
    let pose = |body: &str, x: f32| BodyPose {
        body: body.to_owned(),
        position_ned_m: [x, 0.5, -0.1],
        quaternion: [0.0, 0.0, 0.0, 1.0],
        yaw_rad: 0.0,
        captured: tokio::time::Instant::now(),
    };
    let sink: &dyn PoseSink = d.poses();
    sink.poses(&[pose("cf1", 1.0), pose("cf2", 3.0), pose("cf1", 2.0)]);
    tokio::time::sleep(Duration::from_millis(50)).await;
    let x = |n: &str| d.session(n).unwrap().status().borrow().pose.map(|p| p.x);
    assert_eq!(x("cf1"), None);
    assert_eq!(x("cf2"), Some(3.0));
    let s = d.poses().stats();
    assert_eq!((s.routed, s.duplicate_body), (1, 2), "{s:?}");
    // The next frame with one cf1 is routed again.
    sink.poses(&[pose("cf1", 1.1)]);
    tokio::time::sleep(Duration::from_millis(50)).await;
    assert_eq!(x("cf1"), Some(1.1));
    d.stop().await;
}

/// The same rule in a swarm-sized frame (over `SCAN_BODIES_MAX` bodies, where the router counts
/// the names instead of scanning the frame per body): cf1 twice gets nothing, cf2 keeps its
/// pose, a NaN copy of cf2 is no twin, and the unknown bodies are counted.
#[tokio::test(start_paused = true)]
async fn a_large_frame_finds_twins_and_unknown_bodies_as_a_small_one_does() {
    use crate::mocap::{BodyPose, PoseSink};
    let dir = tempfile::tempdir().unwrap();
    let mut c = config(2, dir.path());
    c.mocap.clear();
    let d = Daemon::start(c, DaemonOptions::default(), CancellationToken::new())
        .await
        .unwrap();
    let pose = |body: &str, x: f32| BodyPose {
        body: body.to_owned(),
        position_ned_m: [x, 0.5, -0.1],
        quaternion: [0.0, 0.0, 0.0, 1.0],
        yaw_rad: 0.0,
        captured: tokio::time::Instant::now(),
    };
    let mut frame = vec![pose("cf1", 1.0), pose("cf2", 3.0), pose("cf2", f32::NAN)];
    frame.extend((0..30).map(|i| pose(&format!("ghost{i}"), 0.0)));
    frame.push(pose("cf1", 2.0));
    let sink: &dyn PoseSink = d.poses();
    sink.poses(&frame);
    tokio::time::sleep(Duration::from_millis(50)).await;
    let x = |n: &str| d.session(n).unwrap().status().borrow().pose.map(|p| p.x);
    assert_eq!(x("cf1"), None);
    assert_eq!(x("cf2"), Some(3.0));
    let s = d.poses().stats();
    assert_eq!(
        (s.routed, s.duplicate_body, s.unknown_body, s.not_finite),
        (1, 2, 30, 1),
        "{s:?}"
    );
    d.stop().await;
}

#[test]
fn the_files_scheduler_keys_and_estop_repeats_reach_every_scheduler() {
    let base = SchedulerConfig::default();
    let mut c = Config::sim(1);
    assert_eq!(scheduler_config(&c, base), base);
    c.safety.estop_repeats = 9;
    c.scheduler.burst = Some(3);
    c.scheduler.defer_switch_max_ms = Some(0);
    c.scheduler.poll_idle_ms = Some(40);
    let s = scheduler_config(&c, base);
    assert_eq!(s.core.estop_repeats, 9);
    assert_eq!(s.core.burst, 3);
    assert_eq!(s.core.defer_switch_max, Duration::ZERO);
    assert_eq!(s.core.poll.idle_interval, Duration::from_millis(40));
    // Unset keys keep the daemon's own.
    assert_eq!(s.core.coalesce_window, base.core.coalesce_window);
    assert_eq!(s.core.poll.busy_interval, base.core.poll.busy_interval);
}

#[test]
fn a_radios_power_and_retries_reach_its_dongle() {
    let mut c = Config::sim(1);
    let r = &mut c.radios[0];
    assert_eq!(open_config(r), crate::radio::OpenConfig::default());
    r.power_dbm = -12;
    r.arc = crtp::usb::AutoRetry::new(10).unwrap();
    let o = open_config(r);
    assert_eq!(o.radio.power, crtp::usb::Power::Neg12Dbm);
    assert_eq!(o.radio.arc.get(), 10);
    assert_eq!(
        o.inline_mode,
        crate::radio::OpenConfig::default().inline_mode
    );
}

#[tokio::test(start_paused = true)]
async fn a_knn_network_is_built_from_the_agents_first_poses() {
    let dir = tempfile::tempdir().unwrap();
    let mut c = config(4, dir.path());
    c.network.topology = Some(crate::config::Topology::Knn);
    c.network.k = Some(1);
    let d = Daemon::start(c, DaemonOptions::default(), CancellationToken::new())
        .await
        .expect("knn needs no positions at startup");
    d.wait_started(Duration::from_secs(30)).await;
    tokio::time::sleep(Duration::from_secs(1)).await;
    let g = d.network().graph().await.unwrap();
    // The nearest neighbour of each agent by its true position, both ways.
    let mut truths = BTreeMap::new();
    for (name, _) in d.fleet().sessions() {
        let cf = d.fleet().crazyflie_config(&name).unwrap();
        let v = usize::try_from(match cf.uri {
            crtp::uri::Uri::Sim(k) => k - 1,
            _ => unreachable!(),
        })
        .unwrap();
        truths.insert(cf.agent.unwrap(), truth(&d, v));
    }
    // Ties (the vehicles start on a grid) may fall either way with mocap noise: each agent
    // has an edge to one of its nearest, within a centimetre, and every edge goes both ways.
    let got: BTreeSet<[u8; 2]> = g.edges.iter().map(|e| [e.src, e.dst]).collect();
    let dist = |a: u8, b: u8| {
        let (p, q) = (truths[&a], truths[&b]);
        ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2)).sqrt()
    };
    for &a in truths.keys() {
        let nearest = truths
            .keys()
            .filter(|&&b| b != a)
            .map(|&b| dist(a, b))
            .fold(f64::INFINITY, f64::min);
        assert!(
            got.iter()
                .any(|&[s, t]| s == a && dist(a, t) < nearest + 0.01),
            "agent {a} has no edge to a nearest neighbour: {got:?}"
        );
    }
    assert!(got.iter().all(|&[s, t]| got.contains(&[t, s])), "{got:?}");
    assert!(got.len() <= 2 * truths.len(), "{got:?}");
    d.stop().await;
}

#[tokio::test(start_paused = true)]
async fn the_live_view_is_fed_with_no_recording_running() {
    let dir = tempfile::tempdir().unwrap();
    let shutdown = CancellationToken::new();
    let mut c = config(2, dir.path());
    c.daemon.live_view.enabled = true;
    c.daemon.live_view.listen = "127.0.0.1:0".parse().unwrap();
    let d = Daemon::start(c, DaemonOptions::default(), shutdown.clone())
        .await
        .unwrap();
    d.wait_started(Duration::from_secs(30)).await;
    let view = d.live_view().expect("the live view runs");
    assert_ne!(view.addr().port(), 0, "the port the server got");
    assert!(d.recording().current().is_none());
    let before = view.stats();
    assert_eq!(before.url, format!("ws://{}", view.addr()));
    assert_eq!(before.clients, 0);
    // Poses (about 100 a second per vehicle) and the once-a-second scenes go out although no
    // file is written.
    tokio::time::sleep(Duration::from_secs(2)).await;
    let after = view.stats();
    assert!(after.published > before.published + 200, "{after:?}");
    d.stop().await;
}
