//! crazyctl against a real `radiod --sim 4`: the binary next to crazyctl's (built here with
//! `cargo build -p radiod --bin radiod` if it is missing), on a free loopback port, recording
//! into a temporary directory.

use std::io::Read;
use std::net::TcpListener;
use std::path::PathBuf;
use std::process::{Child, Command, Output, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use serde_json::Value;

fn crazyctl_exe() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_crazyctl"))
}

/// `<target>/debug/radiod`, built once per test binary if it is not there.
fn radiod_exe() -> PathBuf {
    static BUILT: OnceLock<PathBuf> = OnceLock::new();
    BUILT
        .get_or_init(|| {
            let exe = crazyctl_exe();
            let dir = exe.parent().expect("crazyctl is in a directory");
            let radiod = dir.join(format!("radiod{}", std::env::consts::EXE_SUFFIX));
            if !radiod.is_file() {
                let target_dir = dir.parent().expect("the profile directory has a parent");
                let status = Command::new(env!("CARGO"))
                    .args(["build", "-p", "radiod", "--bin", "radiod", "--target-dir"])
                    .arg(target_dir)
                    .current_dir(env!("CARGO_MANIFEST_DIR"))
                    .status()
                    .expect("cargo runs");
                assert!(status.success(), "building radiod failed");
            }
            radiod
        })
        .clone()
}

struct Daemon {
    child: Child,
    addr: String,
    _dir: tempfile::TempDir,
    log: PathBuf,
}

impl Daemon {
    fn start() -> Daemon {
        Daemon::start_with(&[])
    }

    fn start_with(extra: &[&str]) -> Daemon {
        Daemon::start_args(&["--sim", "4"], extra)
    }

    /// radiod with `base` (`--sim N` or `--config FILE`) and `extra` flags.
    fn start_args(base: &[&str], extra: &[&str]) -> Daemon {
        let port = TcpListener::bind("127.0.0.1:0")
            .and_then(|l| l.local_addr())
            .expect("a free port")
            .port();
        let addr = format!("127.0.0.1:{port}");
        let dir = tempfile::tempdir().expect("tempdir");
        let log = dir.path().join("radiod.log");
        let out = std::fs::File::create(&log).expect("log file");
        let child = Command::new(radiod_exe())
            .args(base)
            .args(["--listen", &addr, "--recording-dir"])
            .arg(dir.path())
            .args(extra)
            .env_remove("RADIOD_TOKEN")
            .env_remove("RADIOD_LISTEN")
            .stdout(Stdio::null())
            .stderr(out)
            .spawn()
            .expect("radiod starts");
        let d = Daemon {
            child,
            addr: format!("http://{addr}"),
            _dir: dir,
            log,
        };
        // Wait for the port (not for the fleet: `status --wait` does that).
        let deadline = Instant::now() + Duration::from_secs(60);
        let mut d = d;
        while std::net::TcpStream::connect(&addr).is_err() {
            let exited = d.child.try_wait().ok().flatten();
            assert!(exited.is_none(), "radiod exited ({exited:?}):\n{}", d.log());
            assert!(
                Instant::now() < deadline,
                "radiod never listened:\n{}",
                d.log()
            );
            std::thread::sleep(Duration::from_millis(100));
        }
        d
    }

    fn log(&self) -> String {
        let mut s = String::new();
        if let Ok(mut f) = std::fs::File::open(&self.log) {
            let _ = f.read_to_string(&mut s);
        }
        s
    }

    fn run(&self, args: &[&str]) -> Output {
        crazyctl(&self.addr, args)
    }

    /// Run, expect success, return stdout.
    fn ok(&self, args: &[&str]) -> String {
        let out = self.run(args);
        assert!(
            out.status.success(),
            "crazyctl {args:?} failed with {:?}\nstdout: {}\nstderr: {}\nradiod:\n{}",
            out.status.code(),
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr),
            self.log()
        );
        String::from_utf8(out.stdout).expect("utf-8")
    }

    fn json(&self, args: &[&str]) -> Value {
        let mut all = vec!["--json"];
        all.extend_from_slice(args);
        let text = self.ok(&all);
        serde_json::from_str(&text).unwrap_or_else(|e| panic!("{e}: {text}"))
    }

    /// `--json` output of one object per line.
    fn json_lines(&self, args: &[&str]) -> Vec<Value> {
        let mut all = vec!["--json"];
        all.extend_from_slice(args);
        self.ok(&all)
            .lines()
            .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{e}: {l}")))
            .collect()
    }

    fn states(&self) -> Vec<(String, String)> {
        let v = self.json(&["status"]);
        v["cfs"]
            .as_array()
            .expect("cfs")
            .iter()
            .map(|c| {
                (
                    c["name"].as_str().unwrap_or("").to_owned(),
                    c["state"].as_str().unwrap_or("").to_owned(),
                )
            })
            .collect()
    }
}

impl Drop for Daemon {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn crazyctl(addr: &str, args: &[&str]) -> Output {
    Command::new(crazyctl_exe())
        .arg("--addr")
        .arg(addr)
        .args(args)
        .env_remove("RADIOD_TOKEN")
        .env_remove("RADIOD_ADDR")
        .env_remove("RADIOD_TLS_CA")
        .output()
        .expect("crazyctl runs")
}

fn code(out: &Output) -> Option<i32> {
    out.status.code()
}

#[test]
fn fleet_status_flight_and_errors_against_sim_4() {
    let d = Daemon::start();

    // The fleet comes up; the table names every Crazyflie.
    let table = d.ok(&["status", "--wait", "--timeout", "120"]);
    for n in ["cf1", "cf2", "cf3", "cf4"] {
        assert!(table.contains(n), "{table}");
    }
    assert!(table.starts_with("NAME"), "{table}");
    let states = d.states();
    assert_eq!(states.len(), 4);
    assert!(
        states.iter().all(|(_, s)| s == "FLIGHT_STATE_READY"),
        "{states:?}"
    );

    // watch --json: one SNAPSHOT event per Crazyflie to start with.
    let watch = d.ok(&["--json", "watch", "--duration", "1"]);
    let kinds: Vec<Value> = watch
        .lines()
        .map(|l| serde_json::from_str::<Value>(l).expect("one JSON object per line"))
        .collect();
    let snapshots = kinds
        .iter()
        .filter(|e| e["kind"] == "FLEET_EVENT_KIND_SNAPSHOT")
        .count();
    assert_eq!(snapshots, 4, "{watch}");

    // gateway: this radiod serves none, so every row says so, and the JSON has no counters.
    let gateway = d.ok(&["gateway"]);
    assert!(gateway.starts_with("NAME"), "{gateway}");
    assert_eq!(
        gateway.lines().filter(|l| l.contains("  -  ")).count(),
        4,
        "{gateway}"
    );
    let gateway: Value = serde_json::from_str(&d.ok(&["--json", "gateway"])).unwrap();
    let cfs = gateway["cfs"].as_array().expect("cfs");
    assert_eq!(cfs.len(), 4);
    assert!(
        cfs.iter()
            .all(|c| c["gateway"].is_null() && c["gateway_uri"] == ""),
        "{gateway}"
    );

    // scan says where the list comes from.
    let scan = d.run(&["scan"]);
    assert_eq!(code(&scan), Some(0));
    assert!(String::from_utf8_lossy(&scan.stderr).contains("no scan RPC"));
    assert!(String::from_utf8_lossy(&scan.stdout).contains("cf4"));

    // Errors: an unknown Crazyflie is NOT_FOUND (exit 4) and the message names it.
    let bad = d.run(&["goto", "nope", "0", "0", "1"]);
    assert_eq!(code(&bad), Some(4), "{bad:?}");
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(err.contains("NotFound") && err.contains("nope"), "{err}");
    let bad = d.run(&["status", "cf9"]);
    assert_eq!(code(&bad), Some(4), "{bad:?}");

    // The controllers and computations, one Crazyflie at a time for `all`.
    let shown = d.json_lines(&["controller", "show", "all"]);
    let active: Vec<_> = shown
        .iter()
        .map(|v| (v["cf"].clone(), v["active"].clone()))
        .collect();
    assert_eq!(active.len(), 4, "{shown:?}");
    assert!(
        active.iter().all(|(_, a)| a == "CONTROLLER_TYPE_PID"),
        "{shown:?}"
    );
    d.ok(&["controller", "select", "sgsf", "cf4"]);
    let cf4 = d.json_lines(&["controller", "show", "cf4"]);
    assert_eq!(cf4[0]["active"], "CONTROLLER_TYPE_SGSF", "{cf4:?}");
    d.ok(&["controller", "select", "pid", "cf4"]);
    d.ok(&["compute", "rate", "50", "cf2", "cf3"]);
    let comp = d.json_lines(&["compute", "show", "all"]);
    let rates: Vec<_> = comp
        .iter()
        .map(|v| {
            (
                v["cf"].as_str().unwrap_or("").to_owned(),
                v["rate_hz"].clone(),
            )
        })
        .collect();
    assert_eq!(
        rates,
        [("cf1", 100), ("cf2", 50), ("cf3", 50), ("cf4", 100)]
            .map(|(n, r)| (n.to_owned(), Value::from(r)))
            .to_vec(),
        "{comp:?}"
    );
    d.ok(&["compute", "encoding", "i16", "cf2", "--scale-exp", "-10"]);
    let cf2 = d.json_lines(&["compute", "show", "cf2"]);
    assert_eq!(
        (&cf2[0]["encoding"], &cf2[0]["scale_exp"]),
        (&Value::from("STATE_ENCODING_I16"), &Value::from(-10)),
        "{cf2:?}"
    );
    let bad = d.run(&["compute", "encoding", "f16", "cf2", "--scale-exp", "-10"]);
    assert_eq!(code(&bad), Some(3), "an exponent for f16: {bad:?}");
    d.ok(&["compute", "encoding", "f32", "cf2"]);
    // The bias estimation: set, read back, a gain out of range refused before the air.
    d.ok(&[
        "compute", "bias", "shared", "cf2", "--gain", "0.5", "--hold", "4",
    ]);
    let cf2 = d.json_lines(&["compute", "show", "cf2"]);
    assert_eq!(
        (
            &cf2[0]["bias_mode"],
            &cf2[0]["bias_gain"],
            &cf2[0]["bias_hold_s"]
        ),
        (
            &Value::from("BIAS_MODE_SHARED"),
            &Value::from(0.5),
            &Value::from(4.0)
        ),
        "{cf2:?}"
    );
    // The gate, given by half: the residual's half keeps its default.
    assert_eq!(
        (
            &cf2[0]["bias_gate_speed_m_s"],
            &cf2[0]["bias_gate_residual_m"]
        ),
        (&Value::from(0.0), &Value::from(0.4f32 as f64)),
        "the default gate: {cf2:?}"
    );
    d.ok(&["compute", "bias", "shared", "cf2", "--gate-speed", "1.5"]);
    let cf2 = d.json_lines(&["compute", "show", "cf2"]);
    assert_eq!(
        (
            &cf2[0]["bias_gain"],
            &cf2[0]["bias_gate_speed_m_s"],
            &cf2[0]["bias_gate_residual_m"]
        ),
        (
            &Value::from(0.15f32 as f64),
            &Value::from(1.5),
            &Value::from(0.4f32 as f64)
        ),
        "{cf2:?}"
    );
    let bad = d.run(&["compute", "bias", "shared", "cf2", "--gate-residual", "12"]);
    assert_eq!(code(&bad), Some(3), "a gate residual beyond 10: {bad:?}");
    let bad = d.run(&["compute", "bias", "off", "cf2", "--gate-speed", "1"]);
    assert_eq!(code(&bad), Some(3), "a gate with the mode off: {bad:?}");
    let cf2 = d.json_lines(&["compute", "show", "cf2"]);
    assert_eq!(
        (&cf2[0]["bias_mode"], &cf2[0]["bias_gate_speed_m_s"]),
        (&Value::from("BIAS_MODE_SHARED"), &Value::from(1.5)),
        "a refused setting writes nothing: {cf2:?}"
    );
    let bad = d.run(&["compute", "bias", "own", "cf2", "--gain", "11"]);
    assert_eq!(code(&bad), Some(3), "a gain beyond 10: {bad:?}");
    let bad = d.run(&["compute", "bias", "off", "cf2", "--gain", "0.1"]);
    assert_eq!(code(&bad), Some(3), "a gain with the mode off: {bad:?}");
    d.ok(&["compute", "bias", "off", "cf2"]);
    let bad = d.run(&["compute", "show", "cf1", "cf9"]);
    assert_eq!(code(&bad), Some(4), "{bad:?}");
    let bad = d.run(&["controller", "show", "@nobody"]);
    assert_eq!(code(&bad), Some(4), "{bad:?}");

    // Parameters: write on two, read back fresh from each.
    d.ok(&["param", "set", "comp.k1", "0.5", "cf1", "cf2"]);
    for cf in ["cf1", "cf2", "cf3"] {
        let v = d.ok(&["param", "get", cf, "comp.k1"]);
        let want = if cf == "cf3" { "1.0" } else { "0.5" };
        assert_eq!(v.trim(), want, "{cf}");
    }
    let bad = d.run(&["param", "set", "comp.nope", "1", "cf1"]);
    assert_eq!(code(&bad), Some(3), "{bad:?}");

    // Take off all four: crazyctl waits until they fly, then releases its lease with HOLD.
    d.ok(&["takeoff", "all", "--height", "0.5"]);
    let states = d.states();
    assert!(
        states.iter().all(|(_, s)| s == "FLIGHT_STATE_FLYING"),
        "{states:?}"
    );
    let v = d.json(&["status"]);
    for c in v["cfs"].as_array().expect("cfs") {
        assert_eq!(c["lease_holder"], "", "the lease was released: {c}");
    }

    // Go to, relative to where cf1 hovers.
    d.ok(&[
        "goto",
        "cf1",
        "0.2",
        "-0.1",
        "0",
        "--relative",
        "--duration",
        "1",
    ]);
    let states = d.states();
    assert!(
        states
            .iter()
            .any(|(n, s)| n == "cf1" && s == "FLIGHT_STATE_FLYING"),
        "{states:?}\nradiod:\n{}",
        d.log()
    );

    // A NaN is refused before anything moves (INVALID_ARGUMENT, exit 3).
    let nan = d.run(&["goto", "cf1", "NaN", "0", "0.5"]);
    assert_eq!(code(&nan), Some(3), "{nan:?}");

    // Land all, and they are on the ground.
    d.ok(&["land", "all"]);
    let states = d.states();
    assert!(
        states
            .iter()
            .all(|(_, s)| s == "FLIGHT_STATE_LANDED" || s == "FLIGHT_STATE_READY"),
        "{states:?}"
    );

    // Landing a landed Crazyflie is FAILED_PRECONDITION (exit 5).
    let again = d.run(&["land", "cf1"]);
    assert_eq!(code(&again), Some(5), "{again:?}");

    // The emulated network: show it, change an edge, read the statistics, refuse a self-loop.
    let g = d.json(&["net", "show"]);
    assert_eq!(g["edges"].as_array().map(Vec::len), Some(8), "{g}");
    d.ok(&[
        "net",
        "set",
        "cf1",
        "cf3",
        "--delay-ms",
        "50",
        "--loss",
        "0.1",
    ]);
    let g = d.json(&["net", "show", "--stats"]);
    let e = g["edges"]
        .as_array()
        .and_then(|es| es.iter().find(|e| e["src"] == "cf1" && e["dst"] == "cf3"))
        .cloned()
        .unwrap_or_default();
    assert_eq!(e["model"]["loss"], 0.1, "{g}");
    assert!(
        g["stats"]["agents"]
            .as_array()
            .is_some_and(|a| a.len() == 4),
        "{g}"
    );
    let bad = d.run(&["net", "set", "cf1", "cf1"]);
    assert_eq!(code(&bad), Some(3), "{bad:?}");
    d.ok(&["net", "delete", "cf1", "cf3"]);

    // Emergency stop needs no lease; the session ends in EMERGENCY.
    let stop = d.json(&["estop", "cf2", "--reason", "test"]);
    assert_eq!(stop["names"][0], "cf2", "{stop}");
    let states = d.states();
    assert!(
        states
            .iter()
            .any(|(n, s)| n == "cf2" && s == "FLIGHT_STATE_EMERGENCY"),
        "{states:?}"
    );
}

#[test]
fn an_unreachable_radiod_is_exit_code_9() {
    let port = TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .expect("a free port")
        .port();
    // Nothing listens there once the listener is dropped.
    let out = crazyctl(&format!("http://127.0.0.1:{port}"), &["status"]);
    assert_eq!(code(&out), Some(9), "{out:?}");
    assert!(String::from_utf8_lossy(&out.stderr).contains("cannot connect"));
}

#[test]
fn param_arguments_in_the_wrong_order_are_a_usage_error_before_connecting() {
    // Nothing listens on port 9 here: a usage error must come before any connection.
    for args in [
        ["param", "set", "cf1", "comp.k1", "0.5"].as_slice(),
        ["param", "get", "comp.k1", "cf1"].as_slice(),
    ] {
        let out = crazyctl("http://127.0.0.1:9", args);
        assert_eq!(code(&out), Some(2), "{args:?}: {out:?}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains("NAME VALUE TARGET"), "{err}");
    }
}

#[test]
fn completions_for_every_shell() {
    for shell in ["bash", "zsh", "fish"] {
        let out = Command::new(crazyctl_exe())
            .args(["completions", shell])
            .output()
            .expect("runs");
        assert!(out.status.success(), "{shell}");
        let text = String::from_utf8_lossy(&out.stdout);
        assert!(
            text.contains("takeoff") && text.contains("crazyctl"),
            "{shell}"
        );
    }
}

/// A reader that stops early (`| head`) ends crazyctl quietly, with status 0, not a panic.
#[test]
fn completions_into_a_closed_pipe_exit_quietly() {
    let mut child = Command::new(crazyctl_exe())
        .args(["completions", "zsh"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("runs");
    // Close the read end before crazyctl writes: its first write fails with EPIPE.
    drop(child.stdout.take());
    let out = child.wait_with_output().expect("exits");
    assert_eq!(out.status.code(), Some(0), "{out:?}");
    assert!(
        out.stderr.is_empty(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// The bash script, installed where bash-completion looks (README, docs/deploy.md), loads in a
/// plain bash and completes: a subcommand from its prefix, a nested one, a flag.
#[test]
fn the_bash_completion_script_loads_and_completes() {
    let Ok(bash) = Command::new("bash").arg("--version").output() else {
        eprintln!("no bash here: skipping the completion run");
        return;
    };
    assert!(bash.status.success());
    let dir = tempfile::tempdir().unwrap();
    let script = dir.path().join("crazyctl");
    let out = Command::new(crazyctl_exe())
        .args(["completions", "bash"])
        .output()
        .expect("runs");
    assert!(out.status.success(), "{out:?}");
    std::fs::write(&script, &out.stdout).unwrap();
    // What bash does on TAB: COMP_WORDS/COMP_CWORD set, the registered function called with
    // (command, word, previous word); COMPREPLY holds the candidates.
    let complete = |words: &[&str]| -> Vec<String> {
        let cword = words.len() - 1;
        let line = words.join(" ");
        let quoted: Vec<String> = words.iter().map(|w| format!("'{w}'")).collect();
        let prev = if cword > 0 { words[cword - 1] } else { "" };
        let program = format!(
            "source '{}' && complete -p crazyctl >/dev/null && \
             COMP_WORDS=({}) COMP_CWORD={cword} COMP_LINE='{line}' COMP_POINT={} && \
             \"$(complete -p crazyctl | sed -E 's/.*-F ([^ ]+).*/\\1/')\" crazyctl '{}' '{prev}' && \
             printf '%s\\n' \"${{COMPREPLY[@]}}\"",
            script.display(),
            quoted.join(" "),
            line.len(),
            words[cword],
        );
        let out = Command::new("bash")
            .args(["--norc", "--noprofile", "-c", &program])
            .output()
            .expect("bash runs");
        assert!(out.status.success(), "{words:?}: {out:?}");
        String::from_utf8_lossy(&out.stdout)
            .split_whitespace()
            .map(str::to_owned)
            .collect()
    };
    assert_eq!(complete(&["crazyctl", "tak"]), ["takeoff"]);
    let record = complete(&["crazyctl", "record", ""]);
    for sub in ["start", "stop", "mark", "status"] {
        assert!(record.iter().any(|c| c == sub), "{sub} in {record:?}");
    }
    assert!(complete(&["crazyctl", "takeoff", "--he"]).contains(&"--height".to_owned()));
}

#[test]
fn a_token_is_sent_from_the_flag_or_the_environment() {
    let d = Daemon::start_with(&["--token", "s3cret-token-for-tests"]);
    let without = d.run(&["status"]);
    assert_eq!(code(&without), Some(7), "{without:?}");
    assert!(String::from_utf8_lossy(&without.stderr).contains("Unauthenticated"));
    let wrong = d.run(&["--token", "nope", "status"]);
    assert_eq!(code(&wrong), Some(7), "{wrong:?}");
    assert!(d
        .ok(&["--token", "s3cret-token-for-tests", "status"])
        .contains("cf1"));
    let env = Command::new(crazyctl_exe())
        .args(["--addr", &d.addr, "status"])
        .env("RADIOD_TOKEN", "s3cret-token-for-tests")
        .output()
        .expect("runs");
    assert!(env.status.success(), "{env:?}");
}

#[test]
fn doctor_passes_on_the_simulated_fleet() {
    let d = Daemon::start();
    let text = d.ok(&["doctor", "--timeout", "60"]);
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines.len(), 4 * 4, "{text}");
    assert!(lines.iter().all(|l| l.starts_with("ok ")), "{text}");
    for check in ["link: ", "app: ", "battery: ", "mocap: "] {
        assert_eq!(
            lines.iter().filter(|l| l.contains(check)).count(),
            4,
            "{text}"
        );
    }
    let v = d.json(&["doctor", "cf2"]);
    assert_eq!(v["passed"], true, "{v}");
    assert_eq!(v["checks"].as_array().map(Vec::len), Some(4), "{v}");
}

#[test]
fn doctor_fails_a_crazyflie_that_does_not_answer_with_exit_code_5() {
    // The --sim 1 layout, a second simulated vehicle declared stock, and a udp:// Crazyflie on
    // a port nobody serves.
    let dir = tempfile::tempdir().expect("tempdir");
    let printed = Command::new(radiod_exe())
        .args(["--sim", "1", "--print-config"])
        .output()
        .expect("radiod runs");
    assert!(printed.status.success());
    let mut config = String::from_utf8(printed.stdout).expect("utf-8");
    let silent = std::net::UdpSocket::bind("127.0.0.1:0").expect("udp");
    let port = silent.local_addr().expect("addr").port();
    config.push_str(&format!(
        "\n[[crazyflie]]\nname = \"off\"\nuri = \"udp://127.0.0.1:{port}\"\n\n\
         [[crazyflie.log]]\nname = \"truth\"\nperiod_ms = 10\n\
         variables = [\"sim.x\", \"sim.y\", \"sim.z\"]\n"
    ));
    config.push_str(
        "\n[[crazyflie]]\nname = \"plain\"\nuri = \"sim://2\"\nradio = \"sim0\"\n\
         firmware = \"stock\"\n",
    );
    let path = dir.path().join("lab.toml");
    std::fs::write(&path, config).expect("write config");
    let d = Daemon::start_args(&["--config", path.to_str().expect("utf-8 path")], &[]);
    let out = d.run(&["--json", "doctor", "--timeout", "20"]);
    assert_eq!(
        code(&out),
        Some(5),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: Value = serde_json::from_slice(&out.stdout).expect("json");
    assert_eq!(v["passed"], false, "{v}");
    let checks = v["checks"].as_array().expect("checks");
    let off: Vec<&Value> = checks.iter().filter(|c| c["subject"] == "off").collect();
    assert_eq!(off.len(), 1, "{v}");
    assert_eq!(off[0]["check"], "link");
    assert_eq!(off[0]["level"], "fail");
    assert!(
        off[0]["fix"]
            .as_str()
            .unwrap_or("")
            .contains("--check-hardware"),
        "{v}"
    );
    // The stock one is not asked for the app it was declared not to have.
    let app = checks
        .iter()
        .find(|c| c["subject"] == "plain" && c["check"] == "app")
        .expect("plain's app line");
    assert_eq!(app["level"], "ok", "{v}");
    assert!(
        app["detail"].as_str().unwrap_or("").contains("stock"),
        "{v}"
    );
    // cf1 answers and is ready.
    assert!(
        checks
            .iter()
            .filter(|c| c["subject"] == "cf1")
            .all(|c| c["level"] == "ok"),
        "{v}"
    );
    drop(silent);
}

#[test]
fn fault_inject_list_clear_against_sim_4() {
    let d = Daemon::start();
    d.ok(&["status", "--wait", "--timeout", "120"]);
    let v = d.json(&["fault", "inject", "mocap-cut:cf2@0s+30s", "reboot:cf3@60s"]);
    let faults = v["faults"].as_array().expect("faults");
    assert_eq!(faults.len(), 2, "{v}");
    assert_eq!(faults[0]["kind"], "mocap-cut", "{v}");
    assert_eq!(faults[0]["duration_s"], 30.0, "{v}");
    assert_eq!(faults[1]["target"], "cf3", "{v}");
    let list = d.ok(&["fault", "list"]);
    assert!(
        list.contains("2 fault(s)") && list.contains("mocap-cut:cf2@"),
        "{list}"
    );
    // A bad spec is the server's INVALID_ARGUMENT, not a panic or a usage error.
    let bad = d.run(&["fault", "inject", "mocap-cut:cf9@0s+1s"]);
    assert!(!bad.status.success());
    assert!(
        String::from_utf8_lossy(&bad.stderr).contains("cf9"),
        "{bad:?}"
    );
    assert_eq!(d.json(&["fault", "clear"])["cleared"], 2);
    assert!(d.ok(&["fault", "list"]).contains("0 fault(s)"));
}

fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .expect("a free port")
        .port()
}

/// Two federated hosts: `takeoff all` and `land all` on one fly and land that host's vehicle
/// and wait for it alone; the other host's vehicle, which its status and watch list beside
/// it, stays where it was (before, the wait counted it too and timed out).
#[test]
fn takeoff_and_land_on_a_federated_host_wait_for_its_own_vehicles_only() {
    let za = format!("tcp/127.0.0.1:{}", free_port());
    let zb = format!("tcp/127.0.0.1:{}", free_port());
    let fed = |host: &'static str, listen: &str, connect: Option<&str>| {
        let mut v = vec![
            "--federation-host".to_owned(),
            host.to_owned(),
            "--federation-lab".to_owned(),
            "crazyctl-test".to_owned(),
            "--federation-listen".to_owned(),
            listen.to_owned(),
            "--no-uwb".to_owned(),
        ];
        if let Some(c) = connect {
            v.extend(["--federation-connect".to_owned(), c.to_owned()]);
        }
        v
    };
    let fa = fed("a", &za, None);
    let fb = fed("b", &zb, Some(&za));
    let a = Daemon::start_args(
        &["--sim", "1"],
        &fa.iter().map(String::as_str).collect::<Vec<_>>(),
    );
    let b = Daemon::start_args(
        &["--sim", "1", "--sim-first", "2"],
        &fb.iter().map(String::as_str).collect::<Vec<_>>(),
    );
    b.ok(&["status", "--wait", "--timeout", "120"]);
    // a lists b's cf2, READY, beside its own cf1.
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        let mut s = a.states();
        s.sort();
        let want = [
            ("cf1".to_owned(), "FLIGHT_STATE_READY".to_owned()),
            ("cf2".to_owned(), "FLIGHT_STATE_READY".to_owned()),
        ];
        if s == want {
            break;
        }
        assert!(
            Instant::now() < deadline,
            "{s:?}\na:\n{}\nb:\n{}",
            a.log(),
            b.log()
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    a.ok(&["takeoff", "all", "--height", "0.4", "--timeout", "60"]);
    let own = |d: &Daemon, name: &str| {
        d.states()
            .into_iter()
            .find(|(n, _)| n == name)
            .map(|(_, s)| s)
    };
    assert_eq!(own(&b, "cf2").as_deref(), Some("FLIGHT_STATE_READY"));
    assert_eq!(own(&a, "cf1").as_deref(), Some("FLIGHT_STATE_FLYING"));
    a.ok(&["land", "all", "--timeout", "60"]);
    let landed = own(&a, "cf1");
    assert!(
        matches!(
            landed.as_deref(),
            Some("FLIGHT_STATE_LANDED" | "FLIGHT_STATE_READY")
        ),
        "{landed:?}"
    );
}
