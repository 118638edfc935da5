//! The day-one hardware check (`radiod --check-hardware`): everything a lab verifies before
//! its first flight, one [`Check`] per line, each failure with the fix.
//!
//! It lives in the daemon's library because radiod owns the dongles: the checks drive the same
//! code a flight does (the USB listing of [`crate::radio::list_dongles`], [`Daemon::start`]
//! with its radios, schedulers, sessions and mocap sources), so what passes here is what
//! radiod will fly with. A separate client could not open the dongles while radiod runs, and
//! could not see them at all when it does not.
//!
//! # What is checked, in order
//! 1. **Dongles** ([`check_dongles`]): every Crazyradio on the bus (index, serial, kind,
//!    firmware version), whether it can be opened (the udev rule), and which one each
//!    `[[radio]]` will use. [`check_udev`] looks for an installed rule for VID:PID 1915:7777.
//!    Simulated radios have no USB: one line says so.
//! 2. **Start**: the daemon starts from the config (no recording), and each session gets
//!    [`DoctorOptions::connect_timeout`] to finish its startup.
//! 3. **Per Crazyflie** ([`vehicle`]), all of them at once: it answers on its URI (a protocol
//!    version request of its own, so a vehicle whose startup is stuck is still probed); its
//!    CRTP protocol version; its startup reached Ready; the thesis app answers on ports 10 and
//!    11; its battery voltage; mocap poses for its rigid body and their rate; and that pose,
//!    through the configured frame transform, inside the geofence.
//!
//! Nothing here flies: no setpoint, takeoff or arm is ever sent. The startup a session runs
//! anyway (TOCs, the configured controller and computation on ports 10/11, log blocks) is the
//! only traffic besides the probes.
//!
//! # Bounds
//! Every wait has a limit: the start ([`DoctorOptions::connect_timeout`]), each probe
//! ([`DoctorOptions::probe`], plus [`DoctorOptions::query_timeout`] around the port-10/11
//! queries), the mocap and battery sampling ([`DoctorOptions::sample_window`]). The vehicles are
//! checked at once, so a run takes at most `connect_timeout`, then one probe with its retries,
//! two queries and one sample window (about 23 s with the defaults); a silent vehicle stops
//! after its probe.

pub mod vehicle;

// The checks are tested against the simulated fleet and fakes on the simulated air.
#[cfg(all(test, feature = "sim"))]
mod tests;

use std::path::{Path, PathBuf};
use std::time::Duration;

use serde::Serialize;
use tokio_util::sync::CancellationToken;

use crate::config::{Config, DongleSpec, RadioKind, RadioSection};
use crate::daemon::{Daemon, DaemonOptions};
use crate::radio::usb_backend::select_dongle;
use crate::radio::{DongleInfo, RadioError, UDEV_RULE_INSTALL};
use crate::scheduler::RequestOptions;

/// How one check came out.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Level {
    Ok,
    /// Works, but something a lab should know or fix before a long flight.
    Warn,
    /// Will not fly like this.
    Fail,
}

impl Level {
    fn label(self) -> &'static str {
        match self {
            Level::Ok => "ok",
            Level::Warn => "warn",
            Level::Fail => "FAIL",
        }
    }
}

/// One line of the report.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Check {
    /// What was checked: `dongle`, `usb permissions`, `radio`, `start`, `link`, `protocol`,
    /// `startup`, `app`, `battery`, `mocap`, `geofence`.
    pub check: String,
    /// What it was checked on: a dongle, a `[[radio]]` or a Crazyflie's name.
    pub subject: String,
    pub level: Level,
    /// What was found (with the measured values).
    pub detail: String,
    /// What to do; set on every warning and failure.
    pub fix: Option<String>,
}

impl Check {
    pub fn ok(check: &str, subject: &str, detail: impl Into<String>) -> Check {
        Check {
            check: check.to_owned(),
            subject: subject.to_owned(),
            level: Level::Ok,
            detail: detail.into(),
            fix: None,
        }
    }

    pub fn warn(
        check: &str,
        subject: &str,
        detail: impl Into<String>,
        fix: impl Into<String>,
    ) -> Check {
        Check {
            level: Level::Warn,
            fix: Some(fix.into()),
            ..Check::ok(check, subject, detail)
        }
    }

    pub fn fail(
        check: &str,
        subject: &str,
        detail: impl Into<String>,
        fix: impl Into<String>,
    ) -> Check {
        Check {
            level: Level::Fail,
            fix: Some(fix.into()),
            ..Check::ok(check, subject, detail)
        }
    }
}

/// Everything the run found, in the order checked.
#[derive(Debug, Clone, PartialEq, Default, Serialize)]
pub struct Report {
    pub checks: Vec<Check>,
}

impl Report {
    /// No check failed (warnings allowed).
    pub fn passed(&self) -> bool {
        self.checks.iter().all(|c| c.level != Level::Fail)
    }

    pub fn count(&self, level: Level) -> usize {
        self.checks.iter().filter(|c| c.level == level).count()
    }

    /// One line per check, `level  subject  check: detail`, the fix after it, and a summary.
    pub fn render(&self) -> String {
        let width = self
            .checks
            .iter()
            .map(|c| c.subject.chars().count())
            .max()
            .unwrap_or(0);
        let mut out = String::new();
        for c in &self.checks {
            out.push_str(&format!(
                "{:<4}  {:<width$}  {}: {}",
                c.level.label(),
                c.subject,
                c.check,
                c.detail
            ));
            if let Some(fix) = &c.fix {
                out.push_str(&format!(" -- fix: {fix}"));
            }
            out.push('\n');
        }
        out.push_str(&format!(
            "{} ok, {} warn, {} FAIL\n",
            self.count(Level::Ok),
            self.count(Level::Warn),
            self.count(Level::Fail)
        ));
        out
    }

    /// `{"passed": bool, "checks": [{check, subject, level, detail, fix}, …]}`.
    pub fn to_json(&self) -> String {
        #[derive(Serialize)]
        struct Out<'a> {
            passed: bool,
            checks: &'a [Check],
        }
        serde_json::to_string_pretty(&Out {
            passed: self.passed(),
            checks: &self.checks,
        })
        .unwrap_or_else(|e| format!("{{\"error\": \"{e}\"}}"))
    }
}

/// The limits and thresholds of a run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DoctorOptions {
    /// How long sessions get to finish their startup before the per-vehicle checks.
    pub connect_timeout: Duration,
    /// The link probe (a protocol version request): per-try timeout and retries.
    pub probe: RequestOptions,
    /// Limit on each port-10/11 query (the session's own request options apply inside it).
    pub query_timeout: Duration,
    /// How long mocap poses are counted (and a battery reading awaited).
    pub sample_window: Duration,
    /// Below this many poses per second the mocap check warns.
    pub mocap_min_hz: f64,
    /// A resting 1S LiPo below this warns (volts).
    pub battery_warn_v: f32,
    /// A resting 1S LiPo below this fails: the pack is nearly empty (volts).
    pub battery_fail_v: f32,
    /// A pose this far below the geofence's floor still counts as standing on it (metres).
    pub floor_tolerance_m: f32,
}

impl Default for DoctorOptions {
    fn default() -> Self {
        DoctorOptions {
            connect_timeout: Duration::from_secs(15),
            probe: RequestOptions {
                timeout: Duration::from_millis(200),
                retries: 4,
            },
            query_timeout: Duration::from_secs(2),
            sample_window: Duration::from_secs(2),
            mocap_min_hz: 30.0,
            // About 30 % and 10 % charge of a resting pack; under hover load it sags ~0.3 V
            // more, and the firmware's own low-battery warning is at 3.2 V under load.
            battery_warn_v: 3.8,
            battery_fail_v: 3.6,
            floor_tolerance_m: 0.05,
        }
    }
}

/// The Crazyradio lines: one per dongle on the bus, one per `[[radio]]` saying which dongle it
/// gets. Pure, so that no dongle, a denied dongle and a missing serial are tested as data
/// (the same [`DongleInfo`] list [`crate::radio::list_dongles`] reads from the bus).
pub fn check_dongles(
    found: Result<&[DongleInfo], &RadioError>,
    radios: &[RadioSection],
) -> Vec<Check> {
    let real: Vec<&RadioSection> = radios.iter().filter(|r| r.kind != RadioKind::Sim).collect();
    if real.is_empty() {
        let detail = if radios.is_empty() {
            "no [[radio]] configured: no USB dongle to check"
        } else {
            "simulated radios: no USB dongle to check"
        };
        return vec![Check::ok("dongle", "usb", detail)];
    }
    let found = match found {
        Ok(f) => f,
        Err(e) => {
            return vec![Check::fail(
                "dongle",
                "usb",
                format!("cannot list USB devices: {e}"),
                "check that libusb can reach the bus (in a container or VM, pass the USB devices through)",
            )]
        }
    };
    let mut out = Vec::new();
    if found.is_empty() {
        out.push(Check::fail(
            "dongle",
            "usb",
            "no Crazyradio on the USB bus (VID:PID 1915:7777)",
            "plug the Crazyradio in (`lsusb | grep 1915:7777` must list it); on a VM, pass the \
             device through; a dongle in bootloader mode (1915:0101) needs its firmware flashed",
        ));
    }
    for d in found {
        let subject = format!("dongle #{}", d.index);
        let kind = if d.version.is_crazyradio2() {
            "Crazyradio 2.0"
        } else {
            "Crazyradio PA"
        };
        let serial = d.serial.as_deref().unwrap_or("unknown");
        let detail = format!(
            "serial {serial}, {kind}, firmware {}, bus {} port {:?}",
            d.version, d.bus, d.ports
        );
        if !d.accessible {
            out.push(Check::fail(
                "usb permissions",
                &subject,
                format!("{detail}: permission denied"),
                udev_fix(),
            ));
            continue;
        }
        match d.version.check() {
            Ok(crtp::usb::VersionCheck::Supported) => {
                out.push(Check::ok("dongle", &subject, detail))
            }
            Ok(crtp::usb::VersionCheck::Outdated) => out.push(Check::warn(
                "dongle",
                &subject,
                format!("{detail}: firmware older than 0.4"),
                "update the dongle's firmware (Bitcraze's Crazyradio firmware releases)",
            )),
            Err(e) => out.push(Check::fail(
                "dongle",
                &subject,
                format!("{detail}: {e}"),
                "flash a current Crazyradio firmware (0.4 or newer)",
            )),
        }
    }
    for r in real {
        let wanted = match &r.dongle {
            None => crtp::uri::Dongle::Any,
            Some(DongleSpec::Index(n)) => crtp::uri::Dongle::Index(*n),
            Some(DongleSpec::Serial(s)) => match crtp::uri::Serial::new(s) {
                Ok(s) => crtp::uri::Dongle::Serial(s),
                Err(e) => {
                    out.push(Check::fail(
                        "radio",
                        &r.name,
                        format!("dongle serial {s:?}: {e}"),
                        "copy the serial from a `dongle` line above into the radio's `dongle` key",
                    ));
                    continue;
                }
            },
        };
        match select_dongle(found, &wanted) {
            Ok(i) => {
                let Some(d) = found.get(i) else { continue };
                let is2 = d.version.is_crazyradio2();
                let kind_ok = match r.kind {
                    RadioKind::Pa => !is2,
                    RadioKind::Crazyradio2 => is2,
                    RadioKind::Sim => true,
                };
                if kind_ok {
                    out.push(Check::ok(
                        "radio",
                        &r.name,
                        format!("uses dongle {}", d.describe()),
                    ));
                } else {
                    out.push(Check::fail(
                        "radio",
                        &r.name,
                        format!(
                            "dongle {} is a {}, the config says kind = {:?}",
                            d.describe(),
                            if is2 {
                                "Crazyradio 2.0"
                            } else {
                                "Crazyradio PA"
                            },
                            r.kind
                        ),
                        "set the radio's `kind` to what is plugged in (\"pa\" or \"2.0\"), or \
                         name the other dongle by its serial",
                    ));
                }
            }
            Err(RadioError::PermissionDenied { device }) => out.push(Check::fail(
                "radio",
                &r.name,
                format!("cannot open dongle {device}: permission denied"),
                udev_fix(),
            )),
            Err(e) => out.push(Check::fail(
                "radio",
                &r.name,
                e.to_string(),
                match &r.dongle {
                    Some(DongleSpec::Serial(_)) => {
                        "plug that dongle in, or put the serial of a `dongle` line above in the \
                         radio's `dongle` key"
                    }
                    _ => {
                        "plug in one Crazyradio per [[radio]] (or remove the radio from the config)"
                    }
                },
            )),
        }
    }
    out
}

/// The command that installs the udev rule radiod ships.
pub fn udev_fix() -> String {
    format!(
        "install the udev rule: `{UDEV_RULE_INSTALL}`, `sudo usermod -aG plugdev $USER` (log \
         in again), then replug the dongle"
    )
}

/// Where udev reads rules from, in its own order of precedence.
pub const UDEV_RULE_DIRS: [&str; 4] = [
    "/etc/udev/rules.d",
    "/run/udev/rules.d",
    "/usr/lib/udev/rules.d",
    "/lib/udev/rules.d",
];
/// At most this many files are read per directory, and this many bytes per file.
const UDEV_MAX_FILES: usize = 1000;
const UDEV_MAX_BYTES: u64 = 256 * 1024;

/// The `.rules` files in `dirs` with a rule for the Crazyradio's vendor and product ids
/// (bounded: at most 1000 files per directory, 256 KiB of each).
pub fn find_udev_rules(dirs: &[&Path]) -> Vec<PathBuf> {
    use std::io::Read;
    let mut out = Vec::new();
    for dir in dirs {
        let Ok(entries) = std::fs::read_dir(dir) else {
            continue;
        };
        for e in entries.flatten().take(UDEV_MAX_FILES) {
            let path = e.path();
            if path.extension().and_then(|x| x.to_str()) != Some("rules") {
                continue;
            }
            let Ok(f) = std::fs::File::open(&path) else {
                continue;
            };
            let mut text = String::new();
            if f.take(UDEV_MAX_BYTES).read_to_string(&mut text).is_err() {
                continue;
            }
            if rule_covers_crazyradio(&text) {
                out.push(path);
            }
        }
    }
    out.sort();
    out
}

/// A rule line (not a comment) matching vendor 1915 and product 7777.
pub fn rule_covers_crazyradio(text: &str) -> bool {
    text.lines()
        .map(str::trim)
        .filter(|l| !l.starts_with('#'))
        .any(|l| {
            let l = l.to_ascii_lowercase();
            l.contains("1915") && l.contains("7777")
        })
}

/// The udev line: a rule found, or none (a failure when a dongle was denied, else a warning:
/// root or a `uaccess` seat can open it without one).
pub fn check_udev(rules: &[PathBuf], dongles: &[DongleInfo]) -> Check {
    let denied = dongles.iter().any(|d| !d.accessible);
    if let Some(first) = rules.first() {
        if denied {
            return Check::fail(
                "usb permissions",
                "udev",
                format!(
                    "rule {} is installed but a dongle is still denied",
                    first.display()
                ),
                "reload the rules and replug (`sudo udevadm control --reload-rules && sudo \
                 udevadm trigger`), and check `groups` lists plugdev (log in again after \
                 `sudo usermod -aG plugdev $USER`)",
            );
        }
        return Check::ok(
            "usb permissions",
            "udev",
            format!("rule {}", first.display()),
        );
    }
    if !cfg!(target_os = "linux") {
        return Check::ok("usb permissions", "udev", "not Linux: no udev rule needed");
    }
    if denied {
        Check::fail(
            "usb permissions",
            "udev",
            "no udev rule for 1915:7777",
            udev_fix(),
        )
    } else if dongles.is_empty() {
        Check::warn(
            "usb permissions",
            "udev",
            "no udev rule for 1915:7777",
            udev_fix(),
        )
    } else {
        Check::warn(
            "usb permissions",
            "udev",
            "no udev rule for 1915:7777 (the dongles open now, as root or through a seat ACL)",
            udev_fix(),
        )
    }
}

/// Run every check against `config`: the dongles first, then the daemon with its sessions.
/// The daemon is stopped before this returns.
pub async fn run(config: Config, options: DaemonOptions, doctor: DoctorOptions) -> Report {
    let mut report = Report::default();
    let real_radios = config.radios.iter().any(|r| r.kind != RadioKind::Sim);
    if real_radios {
        let listing = rusb::Context::new()
            .map_err(|e| RadioError::from_usb(e, "libusb"))
            .and_then(|ctx| crate::radio::list_dongles(&ctx));
        let dirs: Vec<&Path> = UDEV_RULE_DIRS.iter().map(Path::new).collect();
        let rules = find_udev_rules(&dirs);
        report
            .checks
            .extend(check_dongles(listing.as_deref(), &config.radios));
        report
            .checks
            .push(check_udev(&rules, listing.as_deref().unwrap_or(&[])));
    } else {
        report.checks.extend(check_dongles(Ok(&[]), &config.radios));
    }
    report
        .checks
        .extend(run_daemon(config, options, doctor).await);
    report
}

/// Start the daemon, run the per-vehicle checks, stop it.
pub async fn run_daemon(
    config: Config,
    options: DaemonOptions,
    doctor: DoctorOptions,
) -> Vec<Check> {
    let options = DaemonOptions {
        record: false,
        ..options
    };
    let shutdown = CancellationToken::new();
    let daemon = match Daemon::start(config, options, shutdown.clone()).await {
        Ok(d) => d,
        Err(e) => {
            return vec![Check::fail(
                "start",
                "radiod",
                e.to_string(),
                "fix the failures above (`radiod --config FILE --check-config` lists every error in the file)",
            )]
        }
    };
    let mut out = vec![Check::ok(
        "start",
        "radiod",
        format!(
            "{} Crazyflie session(s) started",
            daemon.fleet().names().len()
        ),
    )];
    for (name, e) in daemon.fleet().failed() {
        out.push(Check::fail(
            "start",
            &name,
            format!("no session: {e}"),
            "fix this Crazyflie's entry in the config",
        ));
    }
    daemon.wait_started(doctor.connect_timeout).await;
    out.extend(vehicle::check_all(&daemon, &doctor).await);
    daemon.stop().await;
    out
}
