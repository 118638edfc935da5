//! The checks against the simulated fleet (everything passes), and against fakes for each
//! failure: no dongle and a denied dongle (as the bus listing reports them), a Crazyflie that
//! does not answer (a udp:// URI nobody serves), a stock firmware without the thesis app (a
//! simulated Crazyflie whose on-board core answers nothing, over UDP), and no mocap.

use std::collections::BTreeMap;
use std::net::UdpSocket;
use std::sync::mpsc;
use std::time::{Duration, Instant};

use crtp::usb::FirmwareVersion;
use sim::crazyflie::{Fleet as SimFleet, FleetConfig, NullCore};

use super::*;
use crate::config::{CrazyflieConfig, FirmwareKind, LogBlock, MocapKind};

fn sim_config(n: usize, dir: &Path) -> Config {
    let mut c = Config::sim(n);
    c.daemon.recording_dir = dir.join("rec");
    c.daemon.toc_cache_dir = Some(dir.join("toc"));
    c
}

/// Check level by `(subject, check)`.
fn levels(r: &Report) -> BTreeMap<(String, String), Level> {
    r.checks
        .iter()
        .map(|c| ((c.subject.clone(), c.check.clone()), c.level))
        .collect()
}

fn find<'a>(r: &'a Report, subject: &str, check: &str) -> &'a Check {
    r.checks
        .iter()
        .find(|c| c.subject == subject && c.check == check)
        .unwrap_or_else(|| panic!("no {check} check for {subject}:\n{}", r.render()))
}

const VEHICLE_CHECKS: [&str; 7] = [
    "link", "protocol", "startup", "app", "battery", "mocap", "geofence",
];

#[tokio::test(start_paused = true)]
async fn the_simulated_fleet_passes_every_check() {
    let dir = tempfile::tempdir().unwrap();
    let r = run(
        sim_config(4, dir.path()),
        DaemonOptions::default(),
        DoctorOptions::default(),
    )
    .await;
    assert!(r.passed(), "{}", r.render());
    assert_eq!(r.count(Level::Warn), 0, "{}", r.render());
    for cf in ["cf1", "cf2", "cf3", "cf4"] {
        for check in VEHICLE_CHECKS {
            assert_eq!(find(&r, cf, check).level, Level::Ok);
        }
        assert!(find(&r, cf, "protocol").detail.contains("version 12"));
        assert!(find(&r, cf, "app")
            .detail
            .contains("port 10 controller Pid"));
        assert!(find(&r, cf, "battery").detail.ends_with(" V"));
        // The sim's mocap runs at 100 Hz; the session sees most of it.
        let m = &find(&r, cf, "mocap").detail;
        let hz: f64 = m
            .split(": ")
            .nth(1)
            .and_then(|s| s.split(' ').next())
            .and_then(|s| s.parse().ok())
            .unwrap_or_else(|| panic!("{m}"));
        assert!((30.0..=101.0).contains(&hz), "{m}");
    }
    assert_eq!(find(&r, "usb", "dongle").level, Level::Ok);
}

#[tokio::test(start_paused = true)]
async fn no_mocap_fails_the_mocap_check_and_says_to_add_a_source() {
    let dir = tempfile::tempdir().unwrap();
    let mut c = sim_config(2, dir.path());
    c.mocap.clear();
    let r = run(c, DaemonOptions::default(), DoctorOptions::default()).await;
    assert!(!r.passed());
    for cf in ["cf1", "cf2"] {
        let m = find(&r, cf, "mocap");
        assert_eq!(m.level, Level::Fail, "{}", r.render());
        assert!(m.detail.contains("no pose for rigid body"), "{}", m.detail);
        assert!(m.fix.as_deref().unwrap().contains("[[mocap]]"));
        // Without a pose there is nothing to hold against the fence.
        assert!(!levels(&r).contains_key(&(cf.to_owned(), "geofence".to_owned())));
        // The rest is unaffected.
        assert_eq!(find(&r, cf, "app").level, Level::Ok);
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_natnet_server_that_never_answers_fails_the_mocap_check_with_its_state() {
    let dir = tempfile::tempdir().unwrap();
    // A port nobody serves NatNet on: the source never connects, no pose arrives.
    let silent = UdpSocket::bind("127.0.0.1:0").unwrap();
    let port = silent.local_addr().unwrap().port();
    let mut c = sim_config(1, dir.path());
    c.mocap = vec![crate::config::MocapConfig {
        kind: MocapKind::Natnet,
        address: Some(format!("127.0.0.1:{port}")),
        multicast_group: None,
        interface: None,
        frame: Default::default(),
        stale_after_ms: 200,
        room: crate::config::DEFAULT_ROOM.to_owned(),
    }];
    let r = run(c, DaemonOptions::default(), quick()).await;
    let m = find(&r, "cf1", "mocap");
    assert_eq!(m.level, Level::Fail, "{}", r.render());
    assert!(m.detail.contains("not connected"), "{}", m.detail);
    assert!(
        m.detail.contains(&format!("127.0.0.1:{port}")),
        "{}",
        m.detail
    );
    assert!(m.fix.as_deref().unwrap().contains("\"cf1\""), "{:?}", m.fix);
    drop(silent);
}

#[tokio::test(start_paused = true)]
async fn a_pose_outside_the_geofence_fails_with_the_frame_fix() {
    let dir = tempfile::tempdir().unwrap();
    let mut c = sim_config(1, dir.path());
    // cf1 stands at the origin; a fence that starts at x = 1 m leaves it outside.
    c.geofence.min_m = [1.0, -2.0, 0.0];
    let r = run(c, DaemonOptions::default(), DoctorOptions::default()).await;
    let g = find(&r, "cf1", "geofence");
    assert_eq!(g.level, Level::Fail, "{}", r.render());
    assert!(g.fix.as_deref().unwrap().contains("zup_to_ned"));
    assert!(!r.passed());
}

#[tokio::test(start_paused = true)]
async fn no_battery_variable_is_a_warning_not_a_failure() {
    let dir = tempfile::tempdir().unwrap();
    let mut c = sim_config(1, dir.path());
    for cf in &mut c.crazyflies {
        for b in &mut cf.log {
            b.variables.retain(|v| !v.starts_with("pm."));
        }
        cf.log.retain(|b| !b.variables.is_empty());
    }
    let r = run(c, DaemonOptions::default(), DoctorOptions::default()).await;
    let b = find(&r, "cf1", "battery");
    assert_eq!(b.level, Level::Warn, "{}", r.render());
    assert!(b.fix.as_deref().unwrap().contains("pm.vbat"));
    assert!(r.passed(), "{}", r.render());
}

/// A udp:// Crazyflie (as `cfsim` serves them) with the given firmware setting.
fn udp_cf(name: &str, port: u16, firmware: FirmwareKind) -> CrazyflieConfig {
    let mut u = Config::sim(1).crazyflies[0].clone();
    u.name = name.to_owned();
    u.uri = format!("udp://127.0.0.1:{port}").parse().unwrap();
    u.radio = None;
    u.agent = None;
    u.rigid_body = None;
    u.firmware = firmware;
    if firmware == FirmwareKind::Stock {
        // Stock firmware runs its own PID: no gains to upload.
        u.controller.pid = None;
        u.controller.sgsf = None;
    }
    u.computation = Default::default();
    u.log.push(LogBlock {
        name: "truth".to_owned(),
        period_ms: 10,
        variables: vec!["sim.x".into(), "sim.y".into(), "sim.z".into()],
    });
    u
}

/// Quick limits for the real-time tests over UDP.
fn quick() -> DoctorOptions {
    DoctorOptions {
        connect_timeout: Duration::from_secs(4),
        query_timeout: Duration::from_millis(800),
        sample_window: Duration::from_secs(1),
        ..DoctorOptions::default()
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_crazyflie_that_does_not_answer_fails_its_link_check_only() {
    let dir = tempfile::tempdir().unwrap();
    // Bound and never read: datagrams to it vanish, as to a Crazyflie that is off.
    let silent = UdpSocket::bind("127.0.0.1:0").unwrap();
    let port = silent.local_addr().unwrap().port();
    let mut c = sim_config(1, dir.path());
    c.network = Default::default();
    c.crazyflies.push(udp_cf("off", port, FirmwareKind::Thesis));
    let r = run(c, DaemonOptions::default(), quick()).await;
    let l = find(&r, "off", "link");
    assert_eq!(l.level, Level::Fail, "{}", r.render());
    assert!(
        l.detail.contains(&format!("udp://127.0.0.1:{port}")),
        "{}",
        l.detail
    );
    assert!(l
        .fix
        .as_deref()
        .unwrap()
        .contains("switch the Crazyflie on"));
    let off_lines = r.checks.iter().filter(|c| c.subject == "off").count();
    assert_eq!(off_lines, 1, "{}", r.render());
    // The vehicle that answers is checked in full, and still passes.
    assert_eq!(find(&r, "cf1", "app").level, Level::Ok, "{}", r.render());
    assert!(!r.passed());
    drop(silent);
}

/// A simulated Crazyflie served over UDP like `cfsim`'s, but whose on-board core answers
/// nothing: the stock services (platform, log, param, …) reply, ports 10–12 are silent, as on
/// a stock firmware without the thesis app. Stops when the handle is dropped.
struct StockCf {
    port: u16,
    _stop: mpsc::Sender<()>,
}

fn spawn_stock_cf() -> StockCf {
    let sock = UdpSocket::bind("127.0.0.1:0").unwrap();
    sock.set_read_timeout(Some(Duration::from_millis(1)))
        .unwrap();
    let port = sock.local_addr().unwrap().port();
    let (stop, stopped) = mpsc::channel::<()>();
    let mut fleet = SimFleet::new(
        FleetConfig {
            world: sim::WorldConfig {
                vehicle_count: 1,
                ..sim::WorldConfig::default()
            },
            mocap_feed: false,
            ..FleetConfig::default()
        },
        |_| Box::new(NullCore::default()),
    )
    .unwrap();
    std::thread::spawn(move || {
        let start = Instant::now();
        let mut peer = None;
        let mut buf = [0u8; 64];
        while let Err(mpsc::TryRecvError::Empty) = stopped.try_recv() {
            if let Ok((n, from)) = sock.recv_from(&mut buf) {
                peer = Some(from);
                let bytes = &buf[..n];
                fleet.handle_uplink(0, bytes).unwrap();
                // cfsim's answer to a bare null packet: it is alive.
                if bytes.first().is_some_and(|b| b & 0xF3 == 0xF3) {
                    let _ = sock.send_to(&[0xF3], from);
                }
            }
            let now = sim::SimTime(start.elapsed().as_nanos() as u64);
            fleet.run_until(now).unwrap();
            if let Some(p) = peer {
                while let Some(d) = fleet.poll_downlink(0).unwrap() {
                    let _ = sock.send_to(&d.to_bytes(), p);
                }
            }
        }
    });
    StockCf { port, _stop: stop }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stock_firmware_without_the_app_fails_the_app_check() {
    let dir = tempfile::tempdir().unwrap();
    let stock = spawn_stock_cf();
    let mut c = sim_config(1, dir.path());
    c.network = Default::default();
    c.crazyflies
        .push(udp_cf("stock", stock.port, FirmwareKind::Thesis));
    let r = run(c, DaemonOptions::default(), quick()).await;
    // It answers, with its protocol version...
    assert_eq!(find(&r, "stock", "link").level, Level::Ok, "{}", r.render());
    assert!(find(&r, "stock", "protocol").detail.contains("version 12"));
    // ...but ports 10 and 11 are silent: the app check says to flash it or declare it stock,
    let app = find(&r, "stock", "app");
    assert_eq!(app.level, Level::Fail, "{}", r.render());
    // (the session's own retries give up first, or the doctor's limit does on a loaded machine)
    let silent = |port: &str| {
        app.detail
            .contains(&format!("port {port}: unavailable: no reply"))
            || app.detail.contains(&format!("port {port}: no answer in"))
    };
    assert!(silent("10") && silent("11"), "{}", app.detail);
    assert!(app.fix.as_deref().unwrap().contains("firmware/README.md"));
    // and the startup, which configures the controller on port 10, never finishes.
    let s = find(&r, "stock", "startup");
    assert_eq!(s.level, Level::Fail);
    assert!(s.detail.starts_with("still "), "{}", s.detail);
    assert!(s.fix.as_deref().unwrap().contains("port 10"), "{:?}", s.fix);
    assert!(!r.passed());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_same_vehicle_declared_stock_passes() {
    let dir = tempfile::tempdir().unwrap();
    let stock = spawn_stock_cf();
    let mut c = sim_config(1, dir.path());
    c.network = Default::default();
    c.crazyflies
        .push(udp_cf("stock", stock.port, FirmwareKind::Stock));
    let r = run(c, DaemonOptions::default(), quick()).await;
    for check in VEHICLE_CHECKS {
        assert_eq!(find(&r, "stock", check).level, Level::Ok, "{}", r.render());
    }
    assert!(find(&r, "stock", "app").detail.contains("stock"));
}

fn dongle(index: u32, serial: Option<&str>, bcd: u16, accessible: bool) -> DongleInfo {
    DongleInfo {
        index,
        serial: serial.map(str::to_owned),
        version: FirmwareVersion::from_bcd_device(bcd),
        bus: 1,
        ports: vec![index as u8 + 1],
        accessible,
    }
}

fn radio(name: &str, serial: Option<&str>, kind: RadioKind) -> RadioSection {
    RadioSection {
        name: name.to_owned(),
        dongle: serial.map(|s| DongleSpec::Serial(s.to_owned())),
        kind,
        power_dbm: 0,
        arc: Default::default(),
    }
}

#[test]
fn dongles_are_listed_by_serial_kind_and_firmware() {
    let found = [
        dongle(0, Some("A1B2C3D4E5"), 0x0054, true),
        dongle(1, Some("F6E5D4C3B2"), 0x0504, true),
    ];
    let radios = [
        radio("left", Some("A1B2C3D4E5"), RadioKind::Pa),
        radio("right", Some("F6E5D4C3B2"), RadioKind::Crazyradio2),
    ];
    let checks = check_dongles(Ok(&found), &radios);
    let r = Report { checks };
    assert!(r.passed(), "{}", r.render());
    let d0 = find(&r, "dongle #0", "dongle");
    assert!(
        d0.detail
            .contains("serial A1B2C3D4E5, Crazyradio PA, firmware 0.54"),
        "{}",
        d0.detail
    );
    let d1 = find(&r, "dongle #1", "dongle");
    assert!(
        d1.detail.contains("Crazyradio 2.0, firmware 5.4"),
        "{}",
        d1.detail
    );
    assert!(find(&r, "right", "radio").detail.contains("F6E5D4C3B2"));
}

#[test]
fn no_dongle_fails_with_what_to_plug_in() {
    let radios = [radio("left", Some("A1B2C3D4E5"), RadioKind::Pa)];
    let r = Report {
        checks: check_dongles(Ok(&[]), &radios),
    };
    let usb = find(&r, "usb", "dongle");
    assert_eq!(usb.level, Level::Fail);
    assert!(usb.detail.contains("1915:7777"));
    assert!(usb.fix.as_deref().unwrap().contains("lsusb"));
    let left = find(&r, "left", "radio");
    assert_eq!(left.level, Level::Fail);
    assert!(left.detail.contains("A1B2C3D4E5"), "{}", left.detail);
    // A listing error is one failure too.
    let r = Report {
        checks: check_dongles(Err(&RadioError::Usb(rusb::Error::Other)), &radios),
    };
    assert!(!r.passed());
}

#[test]
fn a_denied_dongle_fails_with_the_udev_install_command() {
    let found = [dongle(0, None, 0x0054, false)];
    let radios = [radio("left", Some("A1B2C3D4E5"), RadioKind::Pa)];
    let r = Report {
        checks: check_dongles(Ok(&found), &radios),
    };
    for (subject, check) in [("dongle #0", "usb permissions"), ("left", "radio")] {
        let c = find(&r, subject, check);
        assert_eq!(c.level, Level::Fail, "{}", r.render());
        let fix = c.fix.as_deref().unwrap();
        assert!(
            fix.contains("radiod --print-udev-rule | sudo tee")
                && fix.contains("/etc/udev/rules.d/99-crazyradio.rules"),
            "{fix}"
        );
        assert!(fix.contains("udevadm trigger"), "{fix}");
    }
    // No rule installed and a dongle denied: the udev line fails with the same fix.
    let u = check_udev(&[], &found);
    if cfg!(target_os = "linux") {
        assert_eq!(u.level, Level::Fail);
        assert!(u.fix.unwrap().contains("99-crazyradio.rules"));
    }
    // A rule that is there while the dongle is still denied: reload, replug, plugdev.
    let u = check_udev(
        &[PathBuf::from("/etc/udev/rules.d/99-crazyradio.rules")],
        &found,
    );
    assert_eq!(u.level, Level::Fail);
    assert!(u.fix.unwrap().contains("plugdev"));
}

#[test]
fn a_wrong_kind_or_old_firmware_is_reported() {
    let found = [dongle(0, Some("A1B2C3D4E5"), 0x0504, true)];
    let r = Report {
        checks: check_dongles(Ok(&found), &[radio("left", None, RadioKind::Pa)]),
    };
    let c = find(&r, "left", "radio");
    assert_eq!(c.level, Level::Fail);
    assert!(c.detail.contains("Crazyradio 2.0"), "{}", c.detail);
    let old = [dongle(0, None, 0x0025, true)];
    let r = Report {
        checks: check_dongles(Ok(&old), &[radio("left", None, RadioKind::Pa)]),
    };
    assert_eq!(
        find(&r, "dongle #0", "dongle").level,
        Level::Fail,
        "{}",
        r.render()
    );
    let outdated = [dongle(0, None, 0x0035, true)];
    let r = Report {
        checks: check_dongles(Ok(&outdated), &[radio("left", None, RadioKind::Pa)]),
    };
    assert_eq!(
        find(&r, "dongle #0", "dongle").level,
        Level::Warn,
        "{}",
        r.render()
    );
}

#[test]
fn the_shipped_udev_rule_is_found_where_udev_reads_rules() {
    let shipped = include_str!("../../udev/99-crazyradio.rules");
    assert!(rule_covers_crazyradio(shipped));
    assert!(!rule_covers_crazyradio(
        "# ATTRS{idVendor}==\"1915\", ATTRS{idProduct}==\"7777\""
    ));
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("99-crazyradio.rules"), shipped).unwrap();
    std::fs::write(dir.path().join("50-other.rules"), "SUBSYSTEM==\"usb\"").unwrap();
    std::fs::write(dir.path().join("notes.txt"), shipped).unwrap();
    let found = find_udev_rules(&[dir.path(), Path::new("/nonexistent/rules.d")]);
    assert_eq!(found, vec![dir.path().join("99-crazyradio.rules")]);
    let ok = check_udev(&found, &[dongle(0, Some("A1"), 0x0054, true)]);
    assert_eq!(ok.level, Level::Ok);
    // No rule but the dongle opens (root, a seat ACL): a warning with the install command.
    let w = check_udev(&[], &[dongle(0, Some("A1"), 0x0054, true)]);
    if cfg!(target_os = "linux") {
        assert_eq!(w.level, Level::Warn);
        assert!(w.fix.unwrap().contains("udevadm"));
    }
}

#[test]
fn the_report_renders_one_line_per_check_and_as_json() {
    let r = Report {
        checks: vec![
            Check::ok("link", "cf1", "answers"),
            Check::fail("app", "cf1", "silent", "flash it"),
        ],
    };
    let text = r.render();
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines.len(), 3, "{text}");
    assert!(lines[0].starts_with("ok    cf1  link: answers"), "{text}");
    assert!(
        lines[1].starts_with("FAIL  cf1  app: silent -- fix: flash it"),
        "{text}"
    );
    assert_eq!(lines[2], "1 ok, 0 warn, 1 FAIL");
    let v: serde_json::Value = serde_json::from_str(&r.to_json()).unwrap();
    assert_eq!(v["passed"], false);
    assert_eq!(v["checks"][1]["level"], "fail");
    assert_eq!(v["checks"][1]["fix"], "flash it");
    assert_eq!(v["checks"][0]["fix"], serde_json::Value::Null);
}
