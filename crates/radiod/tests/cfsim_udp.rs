//! radiod's fleet through the real `cfsim` binary over UDP, in real time: startup, takeoff by
//! the table-driven routine (table 4.1), hover, go-to and landing, for four Crazyflies on
//! `examples/cfsim.toml`; a lost link; udp:// Crazyflies added and removed at run time; and a
//! stock-firmware vehicle found already flying when radiod starts.
//!
//! cfsim is a binary of crate `sim`, so Cargo gives this test no `CARGO_BIN_EXE_cfsim`: the
//! test builds it with the Cargo that builds the test, into the same target directory and
//! profile, and runs it from there. A guard kills it however the test ends.
//!
//! What the test can see of the vehicles is what radiod sees: each session's pose, which for
//! a udp:// Crazyflie is cfsim's ground truth from the `sim.*` log variables.

#![cfg(feature = "sim")]

use std::net::UdpSocket;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use radiod::config::Config;
use radiod::daemon::{Daemon, DaemonOptions, UDP_RADIO};
use radiod::fleet::{SessionHandle, SessionState};
use tokio_util::sync::CancellationToken;

/// Kills cfsim when dropped, whether the test passed, failed or panicked.
struct KillOnDrop(Child);

impl Drop for KillOnDrop {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// `target/<profile>` of this test binary (`target/<profile>/deps/cfsim_udp-…`).
fn profile_dir() -> PathBuf {
    let exe = std::env::current_exe().expect("test binary path");
    exe.parent()
        .and_then(Path::parent)
        .expect("target/<profile>/deps")
        .to_path_buf()
}

/// Build cfsim with the same Cargo, target directory and profile as this test.
fn build_cfsim() -> PathBuf {
    let dir = profile_dir();
    let profile = match dir.file_name().and_then(|n| n.to_str()) {
        Some("debug") => "dev".to_owned(),
        Some(p) => p.to_owned(),
        None => panic!("no profile directory in {}", dir.display()),
    };
    let target_dir = dir.parent().expect("target directory");
    let status = Command::new(env!("CARGO"))
        .args([
            "build",
            "--quiet",
            "-p",
            "sim",
            "--bin",
            "cfsim",
            "--profile",
        ])
        .arg(&profile)
        .arg("--target-dir")
        .arg(target_dir)
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .status()
        .expect("running cargo build for cfsim");
    assert!(status.success(), "cargo build -p sim --bin cfsim failed");
    let exe = dir.join(format!("cfsim{}", std::env::consts::EXE_SUFFIX));
    assert!(exe.exists(), "cfsim was not built at {}", exe.display());
    exe
}

/// A base port with `n` free UDP ports from it on 127.0.0.1 (free when checked: another
/// process could still take one, which would show as a bind error from cfsim).
fn free_base_port(n: u16) -> u16 {
    for _ in 0..100 {
        let probe = UdpSocket::bind("127.0.0.1:0").expect("bind");
        let base = probe.local_addr().expect("addr").port();
        drop(probe);
        if base.checked_add(n).is_none() {
            continue;
        }
        let all: Vec<_> = (0..n)
            .map(|k| UdpSocket::bind(("127.0.0.1", base + k)))
            .collect();
        if all.iter().all(Result::is_ok) {
            return base;
        }
    }
    panic!("no {n} consecutive free UDP ports");
}

/// `examples/cfsim.toml` with the vehicles on `base..base+3` and the files in `dir`.
fn config(base: u16, dir: &Path) -> Config {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../examples/cfsim.toml");
    let mut text = std::fs::read_to_string(&path).expect("examples/cfsim.toml");
    for k in 0..4u16 {
        text = text.replace(
            &format!("udp://127.0.0.1:{}", 19850 + k),
            &format!("udp://127.0.0.1:{}", base + k),
        );
    }
    let mut c = Config::from_str_with_origin(&text, "examples/cfsim.toml").expect("valid config");
    c.daemon.recording_dir = dir.join("rec");
    c.daemon.toc_cache_dir = Some(dir.join("toc"));
    c
}

/// The session's latest pose (NED, metres): cfsim's ground truth.
fn pose(h: &SessionHandle) -> [f32; 3] {
    let p = h.status().borrow().pose.expect("a pose");
    [p.x, p.y, p.z]
}

fn dist(a: [f32; 3], b: [f32; 3]) -> f32 {
    a.iter()
        .zip(&b)
        .map(|(x, y)| (x - y) * (x - y))
        .sum::<f32>()
        .sqrt()
}

/// Poll `ok` every 20 ms until it holds; fail after `within` (cfsim under load runs slower
/// than real time, so the test waits for what it wants to see instead of a fixed time).
async fn wait_until(within: Duration, what: &str, mut ok: impl FnMut() -> bool) {
    let r = tokio::time::timeout(within, async {
        while !ok() {
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    })
    .await;
    assert!(r.is_ok(), "{what}: not within {within:?}");
}

/// The tests run one at a time: each runs in real time against its own cfsim, and two at
/// once on a small machine slow both simulations down.
static SERIAL: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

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
        .map(|(n, h)| (n, h.state()))
        .collect();
    assert!(r.is_ok(), "not all {want:?} within {within:?}: {states:?}");
    assert!(states.iter().all(|(_, s)| *s == want), "{states:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn four_crazyflies_fly_through_cfsim_over_udp_in_real_time() {
    let _serial = SERIAL.lock().await;
    let exe = build_cfsim();
    let dir = tempfile::tempdir().expect("tempdir");
    let base = free_base_port(4);
    let _cfsim = KillOnDrop(
        Command::new(&exe)
            .args([
                "--count",
                "4",
                "--seed",
                "3",
                "--no-mocap-feed",
                "--base-port",
            ])
            .arg(base.to_string())
            .stdin(Stdio::null())
            .spawn()
            .expect("starting cfsim"),
    );

    let shutdown = CancellationToken::new();
    let d = Daemon::start(
        config(base, dir.path()),
        DaemonOptions {
            record: true,
            ..DaemonOptions::default()
        },
        shutdown.clone(),
    )
    .await
    .expect("daemon starts");
    assert_eq!(
        d.schedulers().keys().collect::<Vec<_>>(),
        vec![UDP_RADIO],
        "udp:// Crazyflies need no [[radio]]"
    );
    let states = d.wait_started(Duration::from_secs(20)).await;
    assert!(
        states.values().all(|s| *s == SessionState::Ready),
        "{states:?}"
    );
    let sessions = d.fleet().sessions();
    assert_eq!(sessions.len(), 4);

    // Poses arrive from cfsim's truth log: on the floor, on cfsim's 0.5 m grid.
    let fresh = tokio::time::timeout(Duration::from_secs(5), async {
        loop {
            if sessions
                .iter()
                .all(|(_, h)| h.status().borrow().pose.is_some())
            {
                break;
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    })
    .await;
    assert!(fresh.is_ok(), "no poses from the truth log block");
    let starts: Vec<[f32; 3]> = sessions.iter().map(|(_, h)| pose(h)).collect();
    for (k, s) in starts.iter().enumerate() {
        assert!(s[2].abs() < 0.05, "cf{} starts at {s:?}", k + 1);
    }
    for (a, sa) in starts.iter().enumerate() {
        for sb in starts.iter().skip(a + 1) {
            assert!(
                dist(*sa, *sb) > 0.3,
                "{sa:?} and {sb:?}: not distinct vehicles"
            );
        }
    }

    // Takeoff by table 4.1: the sessions step through it on the poses.
    for (_, h) in &sessions {
        h.takeoff().await.expect("takeoff");
    }
    all_reach(&d, SessionState::Flying, Duration::from_secs(10)).await;
    let climbed = |h: &SessionHandle, s: &[f32; 3]| s[2] - pose(h)[2];
    wait_until(Duration::from_secs(15), "all 0.3 m up", || {
        sessions
            .iter()
            .zip(&starts)
            .all(|((_, h), s)| climbed(h, s) > 0.3)
    })
    .await;
    // Hover: the takeoff ends at the vehicles' hover trim; they stay up and over their start.
    tokio::time::sleep(Duration::from_secs(3)).await;
    for ((name, h), s) in sessions.iter().zip(&starts) {
        let p = pose(h);
        let up = climbed(h, s);
        assert!(up > 0.3, "{name} is only {up:.2} m up: {p:?}");
        assert!(
            dist([p[0], p[1], 0.0], [s[0], s[1], 0.0]) < 0.2,
            "{name} drifted: {p:?} from {s:?}"
        );
        assert_eq!(h.state(), SessionState::Flying, "{name}");
    }

    // Go-to: each 0.5 m forward of its setpoint.
    let mut goals = Vec::new();
    for (name, h) in &sessions {
        let sp = h.status().borrow().setpoint.expect("a setpoint").pos_m;
        let goal = [sp[0] + 0.5, sp[1], sp[2]];
        h.go_to(goal, 0.0).await.expect("go-to");
        goals.push((name.clone(), h.clone(), goal));
    }
    // Settled at the goals: all within 0.1 m at every sample for a whole second. A 0.5 m go-to
    // at its default 0.5 m/s overshoots by 0.14-0.18 m (table 7.1's position gains; radiod's
    // in-process simulator in virtual time shows the same) and swings back through the goal
    // over about 1.5 s, so the first sample within 0.1 m can be a vehicle on its way out, and
    // a second later it could be 0.09-0.12 m past the goal (and 2-3 cm low, the z sag of the
    // tilt), depending on where in the swing the wait happened to end.
    let err = |h: &SessionHandle, g: &[f32; 3]| dist(pose(h), *g);
    let mut inside_since: Option<std::time::Instant> = None;
    wait_until(
        Duration::from_secs(20),
        "all settled at their go-to goals",
        || {
            if goals.iter().all(|(_, h, g)| err(h, g) < 0.1) {
                let since = *inside_since.get_or_insert_with(std::time::Instant::now);
                since.elapsed() >= Duration::from_secs(1)
            } else {
                inside_since = None;
                false
            }
        },
    )
    .await;
    // And they stay there.
    tokio::time::sleep(Duration::from_secs(1)).await;
    for (name, h, g) in &goals {
        let p = pose(h);
        let err = dist(p, *g);
        eprintln!("{name}: go-to error {err:.3} m at {p:?}, goal {g:?}");
        assert!(err < 0.12, "{name} is {err:.3} m from its go-to goal");
    }

    for (_, h) in &sessions {
        h.land().await.expect("land");
    }
    all_reach(&d, SessionState::Landed, Duration::from_secs(20)).await;
    for (name, h) in &sessions {
        let p = pose(h);
        assert!(p[2] > -0.1, "{name} not down: {p:?}");
        let health = h.status().borrow().health;
        assert!(health.link_up, "{name}: {health:?}");
    }

    let stats = d.schedulers()[UDP_RADIO].stats_now().await.expect("stats");
    for (id, cf) in &stats.cfs {
        assert!(cf.positions_sent > 500, "{id:?}: {cf:?}");
    }
    let info = d.stop().await.expect("a recording");
    assert!(info.stats.finished, "{:?}", info.stats);
    for t in [
        "/cf/cf1/pose",
        "/cf/cf4/state",
        "/cf/cf2/log",
        "/cf/cf3/setpoint",
    ] {
        assert!(
            info.stats.messages.get(t).copied().unwrap_or(0) > 0,
            "no {t} in {:?}",
            info.stats.messages
        );
    }
}

/// No cfsim on the port: the Crazyflie never connects (Lost after the connect timeout); cfsim
/// starts: it connects and starts up; cfsim dies: the link is lost again.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_cfsim_that_is_not_running_or_stops_is_a_lost_link() {
    let _serial = SERIAL.lock().await;
    let exe = build_cfsim();
    let dir = tempfile::tempdir().expect("tempdir");
    let base = free_base_port(1);
    let mut c = config(base, dir.path());
    c.crazyflies.truncate(1);
    let d = Daemon::start(c, DaemonOptions::default(), CancellationToken::new())
        .await
        .expect("daemon starts");
    let h = d.session("cf1").expect("cf1");
    let within = |s: Duration, want: SessionState| {
        let h = h.clone();
        async move {
            let r = tokio::time::timeout(s, h.wait_for(|x| x == want)).await;
            assert!(r.is_ok(), "not {want:?} within {s:?}: {:?}", h.state());
        }
    };
    within(Duration::from_secs(10), SessionState::Lost).await;
    assert_eq!(
        h.status().borrow().init_attempts,
        0,
        "nobody there to start up"
    );

    let cfsim = KillOnDrop(
        Command::new(&exe)
            .args(["--count", "1", "--no-mocap-feed", "--base-port"])
            .arg(base.to_string())
            .stdin(Stdio::null())
            .spawn()
            .expect("starting cfsim"),
    );
    within(Duration::from_secs(20), SessionState::Ready).await;
    assert!(h.status().borrow().health.link_up);

    drop(cfsim);
    within(Duration::from_secs(10), SessionState::Lost).await;
    assert!(!h.status().borrow().health.link_up);
    d.stop().await;
}

/// Until `h` is in state `want`, or fail after `s`.
async fn reach(h: &SessionHandle, want: SessionState, s: Duration) {
    let r = tokio::time::timeout(s, h.wait_for(|x| x == want)).await;
    assert!(
        r.is_ok(),
        "{}: not {want:?} within {s:?}: {:?}",
        h.name(),
        h.state()
    );
}

/// A daemon started without udp:// Crazyflies gets them at run time, as `Fleet.AddCf` adds
/// them: the first add starts the "udp" scheduler, each added Crazyflie starts up over UDP
/// and gets truth poses, and a removed one's URI can be added again.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn udp_crazyflies_added_at_run_time_start_up_and_can_be_removed_and_added_again() {
    let _serial = SERIAL.lock().await;
    let exe = build_cfsim();
    let dir = tempfile::tempdir().expect("tempdir");
    let base = free_base_port(2);
    let _cfsim = KillOnDrop(
        Command::new(&exe)
            .args(["--count", "2", "--no-mocap-feed", "--base-port"])
            .arg(base.to_string())
            .stdin(Stdio::null())
            .spawn()
            .expect("starting cfsim"),
    );
    let mut c = config(base, dir.path());
    let mut cfs = std::mem::take(&mut c.crazyflies);
    cfs.truncate(2);
    let d = Daemon::start(c, DaemonOptions::default(), CancellationToken::new())
        .await
        .expect("daemon starts");
    assert!(d.schedulers().is_empty(), "no udp:// Crazyflie yet");

    let mut handles = Vec::new();
    for cf in &cfs {
        let h = d.add_cf(cf.clone()).await.expect("add_cf");
        handles.push(h);
    }
    assert_eq!(d.schedulers().keys().collect::<Vec<_>>(), vec![UDP_RADIO]);
    for h in &handles {
        reach(h, SessionState::Ready, Duration::from_secs(20)).await;
    }
    wait_until(Duration::from_secs(5), "truth poses for both", || {
        handles.iter().all(|h| h.status().borrow().pose.is_some())
    })
    .await;
    let first = pose(&handles[0]);
    assert!(first[2].abs() < 0.05, "cf1 on the floor: {first:?}");
    assert!(
        dist(first, pose(&handles[1])) > 0.3,
        "two distinct vehicles"
    );

    // The same URI twice is refused while it is in the fleet.
    let mut again = cfs[0].clone();
    again.name = "cf1-again".to_owned();
    let e = d.add_cf(again).await.expect_err("a duplicate URI");
    assert!(e.to_string().contains("already in the fleet"), "{e}");

    // Removed, cf1's link is freed: added again, it starts up again over UDP.
    d.remove_cf("cf1").await.expect("remove_cf");
    assert!(d.session("cf1").is_err());
    let h = d.add_cf(cfs[0].clone()).await.expect("add_cf again");
    reach(&h, SessionState::Ready, Duration::from_secs(20)).await;
    wait_until(
        Duration::from_secs(5),
        "a truth pose after the re-add",
        || h.status().borrow().pose.is_some(),
    )
    .await;
    assert!(
        dist(pose(&h), first) < 0.05,
        "the same vehicle: {:?}",
        pose(&h)
    );
    assert_eq!(handles[1].state(), SessionState::Ready, "cf2 is unaffected");
    assert_eq!(d.fleet().sessions().len(), 2);
    d.stop().await;
}

/// Issue 14, "Restart", on stock firmware: radiod stops while a stock-firmware vehicle hovers
/// under its high-level commander, and a new radiod starts. The supervisor's `supervisor.info`
/// says "flying", so the vehicle is recognised as airborne at connect: never `Ready`, and
/// landed as `[safety] on_airborne` says by default. cfsim feeds the vehicle its own positions
/// here (a lab whose vehicles position themselves on board), so it is still in the air when
/// the second radiod connects.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stock_vehicle_flying_when_radiod_starts_is_landed_and_never_ready() {
    let _serial = SERIAL.lock().await;
    let exe = build_cfsim();
    let dir = tempfile::tempdir().expect("tempdir");
    let base = free_base_port(1);
    let _cfsim = KillOnDrop(
        Command::new(&exe)
            .args(["--count", "1", "--base-port"])
            .arg(base.to_string())
            .stdin(Stdio::null())
            .spawn()
            .expect("starting cfsim"),
    );
    let stock = || {
        let mut c = config(base, dir.path());
        c.crazyflies.truncate(1);
        c.crazyflies[0].firmware = radiod::config::FirmwareKind::Stock;
        c
    };
    let d = Daemon::start(stock(), DaemonOptions::default(), CancellationToken::new())
        .await
        .expect("daemon starts");
    let h = d.session("cf1").expect("cf1");
    reach(&h, SessionState::Ready, Duration::from_secs(20)).await;
    // Ready can come before the first pose (its log block starts last).
    wait_until(Duration::from_secs(10), "a fresh pose for cf1", || {
        let s = h.status().borrow().clone();
        s.pose.is_some() && !s.mocap_stale
    })
    .await;
    h.takeoff().await.expect("takeoff");
    reach(&h, SessionState::Flying, Duration::from_secs(20)).await;
    wait_until(Duration::from_secs(10), "cf1 at its hover height", || {
        -pose(&h)[2] > 0.4
    })
    .await;
    d.stop().await;
    drop(h);
    drop(d);

    // The vehicle hovers on alone; a new radiod connects to it.
    tokio::time::sleep(Duration::from_millis(500)).await;
    let d = Daemon::start(stock(), DaemonOptions::default(), CancellationToken::new())
        .await
        .expect("second daemon starts");
    let h = d.session("cf1").expect("cf1");
    let mut rx = h.status();
    let mut seen = Vec::new();
    let end = tokio::time::timeout(Duration::from_secs(30), async {
        loop {
            let s = rx.borrow_and_update().clone();
            if seen.last() != Some(&s.state) {
                seen.push(s.state);
            }
            if s.state == SessionState::Landed {
                return s;
            }
            if rx.changed().await.is_err() {
                panic!("the session stopped: {seen:?}");
            }
        }
    })
    .await;
    let status = end.unwrap_or_else(|_| panic!("not Landed within 30 s: {seen:?}"));
    assert!(!seen.contains(&SessionState::Ready), "{seen:?}");
    assert!(seen.contains(&SessionState::Landing), "{seen:?}");
    assert_eq!(
        status.fault,
        Some(radiod::fleet::core::FirmwareFault::AirborneAtConnect),
        "{status:?}"
    );
    wait_until(Duration::from_secs(5), "cf1 on the floor", || {
        -pose(&h)[2] < 0.05
    })
    .await;
    d.stop().await;
}
