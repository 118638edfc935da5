//! radiod as a lab service: `examples/radiod.service` (the systemd unit), `examples/radiod.sysusers`
//! (its user), `examples/radiod.toml` (its config) and the udev rule, checked against each
//! other and against the binary (docs/deploy.md installs them).
//!
//! - The unit passes `systemd-analyze verify` with no warning (an unknown key or a bad value
//!   is only a warning there, so stderr must be empty), with its `radiod` paths pointed at the
//!   binary under test.
//! - The options that make it a hardened service are read back from the file.
//! - Its `ExecStartPre` command, `radiod --check-config`, passes on its config, and refuses
//!   what the start would refuse, with exit status 2.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

const INSTALLED: &str = "/usr/local/bin/radiod";

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn read(relative: &str) -> String {
    let path = repo().join(relative);
    std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// A unit file's `(section, key)` → its values, in order (a key may repeat).
fn parse_unit(text: &str) -> BTreeMap<(String, String), Vec<String>> {
    let mut section = String::new();
    let mut keys: BTreeMap<(String, String), Vec<String>> = BTreeMap::new();
    for line in text.lines().map(str::trim) {
        if line.is_empty() || line.starts_with('#') || line.starts_with(';') {
            continue;
        }
        if let Some(name) = line.strip_prefix('[').and_then(|l| l.strip_suffix(']')) {
            section = name.to_owned();
            continue;
        }
        let (key, value) = line.split_once('=').expect("key=value");
        keys.entry((section.clone(), key.trim().to_owned()))
            .or_default()
            .push(value.trim().to_owned());
    }
    keys
}

struct Unit(BTreeMap<(String, String), Vec<String>>);

impl Unit {
    fn load() -> Unit {
        Unit(parse_unit(&read("examples/radiod.service")))
    }

    fn all(&self, section: &str, key: &str) -> Vec<String> {
        self.0
            .get(&(section.to_owned(), key.to_owned()))
            .cloned()
            .unwrap_or_default()
    }

    /// The one value of `key`.
    fn one(&self, section: &str, key: &str) -> String {
        match self.all(section, key).as_slice() {
            [v] => v.clone(),
            other => panic!("[{section}] {key}: want one value, got {other:?}"),
        }
    }

    fn service(&self, key: &str) -> String {
        self.one("Service", key)
    }
}

/// The group the udev rule gives the Crazyradio (every rule in the file names the same one).
fn udev_group() -> String {
    let rules = read("crates/radiod/udev/99-crazyradio.rules");
    let groups: Vec<&str> = rules
        .lines()
        .filter(|l| !l.trim_start().starts_with('#'))
        .filter_map(|l| l.split("GROUP=\"").nth(1))
        .filter_map(|rest| rest.split('"').next())
        .collect();
    assert!(
        rules.contains("ATTRS{idVendor}==\"1915\", ATTRS{idProduct}==\"7777\""),
        "the rule covers the Crazyradio"
    );
    assert!(!groups.is_empty());
    assert!(groups.iter().all(|g| *g == groups[0]), "{groups:?}");
    groups[0].to_owned()
}

/// `--config FILE` in a command line.
fn config_of(command: &str) -> String {
    let words: Vec<&str> = command.split_whitespace().collect();
    let at = words
        .iter()
        .position(|w| *w == "--config")
        .expect("--config");
    words[at + 1].to_owned()
}

#[test]
fn the_unit_runs_as_its_own_user_in_the_udev_rules_group() {
    let unit = Unit::load();
    assert_eq!(unit.service("User"), "radiod");
    assert_eq!(unit.service("Group"), "radiod");
    assert_eq!(unit.service("SupplementaryGroups"), udev_group());
    // The sysusers file creates that user and puts it in the same group.
    let sysusers = read("examples/radiod.sysusers");
    let lines: Vec<Vec<&str>> = sysusers
        .lines()
        .filter(|l| !l.trim().is_empty() && !l.starts_with('#'))
        .map(|l| l.split_whitespace().collect())
        .collect();
    assert!(lines.iter().any(|l| l[..2] == ["u", "radiod"]), "{lines:?}");
    assert!(
        lines
            .iter()
            .any(|l| l.len() == 3 && l[..2] == ["m", "radiod"] && l[2] == udev_group()),
        "{lines:?}"
    );
}

#[test]
fn the_unit_is_hardened_and_restarts_within_a_limit() {
    let unit = Unit::load();
    for (key, want) in [
        ("ProtectSystem", "strict"),
        ("ProtectHome", "yes"),
        ("PrivateTmp", "yes"),
        ("NoNewPrivileges", "yes"),
        ("ProtectKernelTunables", "yes"),
        ("ProtectKernelModules", "yes"),
        ("ProtectKernelLogs", "yes"),
        ("ProtectControlGroups", "yes"),
        ("RestrictNamespaces", "yes"),
        ("RestrictSUIDSGID", "yes"),
        ("LockPersonality", "yes"),
        ("MemoryDenyWriteExecute", "yes"),
        ("SystemCallArchitectures", "native"),
        ("CapabilityBoundingSet", ""),
        ("DevicePolicy", "closed"),
        // The dongles: /dev/bus/usb/*, character devices of class usb_device.
        ("DeviceAllow", "char-usb_device rw"),
        ("Restart", "on-failure"),
    ] {
        assert_eq!(unit.service(key), want, "{key}");
    }
    let families: Vec<String> = unit
        .service("RestrictAddressFamilies")
        .split_whitespace()
        .map(str::to_owned)
        .collect();
    // gRPC and mocap (IPv4/IPv6), libusb's hotplug (netlink); no packet sockets.
    for f in ["AF_INET", "AF_INET6", "AF_NETLINK"] {
        assert!(families.iter().any(|x| x == f), "{f} in {families:?}");
    }
    assert!(!families.iter().any(|x| x == "AF_PACKET"));
    // A bounded restart loop: at most StartLimitBurst starts in StartLimitIntervalSec.
    let burst: u32 = unit.one("Unit", "StartLimitBurst").parse().unwrap();
    let interval = unit.one("Unit", "StartLimitIntervalSec");
    assert!((1..=10).contains(&burst), "{burst}");
    assert!(interval.parse::<u32>().unwrap() >= 30, "{interval}");
}

#[test]
fn the_config_is_checked_before_the_start_and_points_into_the_state_directory() {
    let unit = Unit::load();
    let start = unit.service("ExecStart");
    let pre = unit.service("ExecStartPre");
    assert!(start.starts_with(INSTALLED), "{start}");
    assert!(
        pre.starts_with(&format!("{INSTALLED} --check-config ")),
        "{pre}"
    );
    assert_eq!(config_of(&pre), config_of(&start));
    assert_eq!(config_of(&start), "/etc/radiod/radiod.toml");

    // The shipped config is the one the docs install there; it points at the state dirs.
    let config = radiod::config::Config::load(repo().join("examples/radiod.toml"))
        .expect("examples/radiod.toml loads");
    let state: Vec<PathBuf> = unit
        .service("StateDirectory")
        .split_whitespace()
        .map(|d| Path::new("/var/lib").join(d))
        .collect();
    let recordings = &config.daemon.recording_dir;
    let toc = config
        .daemon
        .toc_cache_dir
        .as_ref()
        .expect("toc_cache_dir set");
    assert!(state.contains(recordings), "{recordings:?} in {state:?}");
    assert!(state.contains(toc), "{toc:?} in {state:?}");
    assert!(
        config.daemon.listen.ip().is_loopback(),
        "no TLS in the example"
    );
}

#[test]
fn systemd_analyze_verifies_the_unit_without_a_warning() {
    let Ok(version) = Command::new("systemd-analyze").arg("--version").output() else {
        // scripts/bootstrap.sh installs it (Debian's systemd); the test above checks the
        // options that matter without it.
        eprintln!("systemd-analyze is not installed: skipping its verify");
        return;
    };
    assert!(version.status.success());
    let dir = tempfile::tempdir().unwrap();
    let unit = read("examples/radiod.service").replace(INSTALLED, env!("CARGO_BIN_EXE_radiod"));
    let path = dir.path().join("radiod.service");
    std::fs::write(&path, unit).unwrap();
    let out = Command::new("systemd-analyze")
        .args(["verify", "--man=no", "--generators=no"])
        .arg(&path)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success() && stderr.trim().is_empty(), "{out:?}");

    // And it is a real check: a misspelt value is reported.
    let broken = read("examples/radiod.service")
        .replace(INSTALLED, env!("CARGO_BIN_EXE_radiod"))
        .replace("ProtectSystem=strict", "ProtectSystem=stricter");
    std::fs::write(&path, broken).unwrap();
    let out = Command::new("systemd-analyze")
        .args(["verify", "--man=no", "--generators=no"])
        .arg(&path)
        .output()
        .unwrap();
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("stricter"),
        "{out:?}"
    );
}

/// `radiod --check-config --config FILE`, recording into a fresh directory (the unit's state
/// directory does not exist here, and a test may not write where it would).
fn check_config(config: &Path, env: &[(&str, &str)]) -> Output {
    let recordings = tempfile::tempdir().unwrap();
    check_config_args(
        config,
        env,
        &["--recording-dir".as_ref(), recordings.path().as_os_str()],
    )
}

fn check_config_args(config: &Path, env: &[(&str, &str)], args: &[&std::ffi::OsStr]) -> Output {
    let mut c = Command::new(env!("CARGO_BIN_EXE_radiod"));
    c.arg("--check-config")
        .arg("--config")
        .arg(config)
        .args(args);
    for var in ["RADIOD_TOKEN", "RADIOD_LISTEN", "RADIOD_LOG"] {
        c.env_remove(var);
    }
    for (k, v) in env {
        c.env(k, v);
    }
    c.output().expect("radiod runs")
}

fn text(bytes: &[u8]) -> String {
    String::from_utf8_lossy(bytes).into_owned()
}

#[test]
fn check_config_passes_the_units_config() {
    let path = repo().join("examples/radiod.toml");
    let out = check_config(&path, &[]);
    assert_eq!(out.status.code(), Some(0), "{out:?}");
    assert!(text(&out.stdout).trim_end().ends_with(": ok"), "{out:?}");
}

#[test]
fn check_config_lists_every_error_with_its_line_and_exits_2() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("radiod.toml");
    let good = read("examples/radiod.toml");
    let bad = good
        .replace("power_dbm = 0", "power_dbm = 7")
        .replace("agent = 1", "agent = 0");
    assert_ne!(bad, good);
    std::fs::write(&path, bad).unwrap();
    let out = check_config(&path, &[]);
    assert_eq!(out.status.code(), Some(2), "{out:?}");
    let err = text(&out.stderr);
    assert!(err.contains("power_dbm"), "{err}");
    assert!(err.contains("agent"), "{err}");
    assert!(err.contains("2 error(s)"), "{err}");
    assert!(out.stdout.is_empty(), "{out:?}");
}

#[test]
fn check_config_refuses_what_the_start_would_refuse() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("radiod.toml");
    let base = read("examples/radiod.toml");
    const TOKEN: &str = "a-token-from-the-env-file";
    const REMOTE: &str = "0.0.0.0:50051";

    // Off loopback in the file without a token: the file's own error, with its line.
    std::fs::write(
        &path,
        base.replace("\"127.0.0.1:50051\"", &format!("{REMOTE:?}")),
    )
    .unwrap();
    let out = check_config(&path, &[]);
    assert_eq!(out.status.code(), Some(2), "{out:?}");
    let line = 1 + base
        .lines()
        .position(|l| l.starts_with("listen = "))
        .unwrap();
    assert!(
        text(&out.stderr).contains(&format!("radiod.toml:{line}:")),
        "{out:?}"
    );
    assert!(text(&out.stderr).contains("needs a token"), "{out:?}");

    // The deployment's way (docs/deploy.md): the file stays on loopback, with the TLS files;
    // the unit's environment file moves it off loopback and gives the token.
    let cert = dir.path().join("radiod.crt");
    let key = dir.path().join("radiod.key");
    let with_tls = base
        .replace(
            "# tls_cert = \"/etc/radiod/tls/radiod.crt\"",
            &format!("tls_cert = {:?}", cert.display().to_string()),
        )
        .replace(
            "# tls_key = \"/etc/radiod/tls/radiod.key\"",
            &format!("tls_key = {:?}", key.display().to_string()),
        );
    assert_ne!(with_tls, base);
    std::fs::write(&path, &with_tls).unwrap();
    // The TLS files are not there yet: the message names the file.
    let out = check_config(&path, &[("RADIOD_LISTEN", REMOTE), ("RADIOD_TOKEN", TOKEN)]);
    assert_eq!(out.status.code(), Some(2), "{out:?}");
    assert!(text(&out.stderr).contains("radiod.crt"), "{out:?}");
    std::fs::write(&cert, "-----BEGIN CERTIFICATE-----\n").unwrap();
    std::fs::write(&key, "-----BEGIN PRIVATE KEY-----\n").unwrap();
    // Off loopback from the environment, but no token: refused.
    let out = check_config(&path, &[("RADIOD_LISTEN", REMOTE)]);
    assert_eq!(out.status.code(), Some(2), "{out:?}");
    assert!(text(&out.stderr).contains("needs a token"), "{out:?}");
    // Both: it would start.
    let out = check_config(&path, &[("RADIOD_LISTEN", REMOTE), ("RADIOD_TOKEN", TOKEN)]);
    assert_eq!(out.status.code(), Some(0), "{out:?}");
    // Off loopback without TLS (the example as shipped), token or not: refused.
    std::fs::write(&path, &base).unwrap();
    let out = check_config(&path, &[("RADIOD_LISTEN", REMOTE), ("RADIOD_TOKEN", TOKEN)]);
    assert_eq!(out.status.code(), Some(2), "{out:?}");
    assert!(text(&out.stderr).contains("without TLS"), "{out:?}");

    // A log filter tracing cannot parse.
    std::fs::write(
        &path,
        base.replace("log_level = \"info\"", "log_level = \"radiod=[\""),
    )
    .unwrap();
    let out = check_config(&path, &[]);
    assert_eq!(out.status.code(), Some(2), "{out:?}");
    assert!(text(&out.stderr).contains("log filter"), "{out:?}");

    // A recording directory that cannot be made (radiod would not start its recording); the
    // probe leaves nothing behind where it can write.
    std::fs::write(&path, &base).unwrap();
    let file = dir.path().join("a-file");
    std::fs::write(&file, "").unwrap();
    let under_a_file = file.join("recordings");
    let out = check_config_args(
        &path,
        &[],
        &["--recording-dir".as_ref(), under_a_file.as_os_str()],
    );
    assert_eq!(out.status.code(), Some(2), "{out:?}");
    assert!(text(&out.stderr).contains("recording_dir"), "{out:?}");
    assert!(text(&out.stderr).contains("not a directory"), "{out:?}");
    let out = check_config_args(
        &path,
        &[],
        &[
            "--no-record".as_ref(),
            "--recording-dir".as_ref(),
            under_a_file.as_os_str(),
        ],
    );
    assert_eq!(
        out.status.code(),
        Some(0),
        "--no-record records nothing: {out:?}"
    );
    let empty = dir.path().join("empty");
    std::fs::create_dir(&empty).unwrap();
    let out = check_config_args(
        &path,
        &[],
        &["--recording-dir".as_ref(), empty.join("new").as_os_str()],
    );
    assert_eq!(out.status.code(), Some(0), "{out:?}");
    assert_eq!(
        std::fs::read_dir(&empty).unwrap().count(),
        0,
        "nothing left in {empty:?}"
    );

    // A file that is not there.
    let out = check_config(&dir.path().join("missing.toml"), &[]);
    assert_eq!(out.status.code(), Some(2), "{out:?}");
    assert!(text(&out.stderr).contains("missing.toml"), "{out:?}");
}

#[test]
fn the_binary_prints_the_shipped_udev_rule() {
    // What an installed radiod's fix text tells a lab to pipe into /etc/udev/rules.d.
    let out = Command::new(env!("CARGO_BIN_EXE_radiod"))
        .arg("--print-udev-rule")
        .output()
        .unwrap();
    assert!(out.status.success(), "{out:?}");
    assert_eq!(
        text(&out.stdout),
        read("crates/radiod/udev/99-crazyradio.rules")
    );
    // It is a mode of its own: nothing else may ride along.
    let both = Command::new(env!("CARGO_BIN_EXE_radiod"))
        .args(["--print-udev-rule", "--sim", "1"])
        .output()
        .unwrap();
    assert!(!both.status.success(), "{both:?}");
}
