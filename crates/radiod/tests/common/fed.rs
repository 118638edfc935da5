//! Helpers of the federation tests: `radiod --sim` processes federated over TCP loopback, or
//! TLS with a CA made at test time (included by `#[path]` from each federation test file).
#![allow(dead_code, unreachable_pub)]

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::{Mutex, PoisonError};
use std::time::{Duration, Instant};

use radiod_api::v1 as pb;
use tonic::transport::Channel;

/// The lease the hosts run with.
pub const LEASE: Duration = Duration::from_millis(2000);
/// The lab the hosts federate in.
pub const LAB: &str = "fedtest";

pub fn free_port() -> u16 {
    let probe = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    probe.local_addr().unwrap().port()
}

/// One radiod process, killed when dropped; its stderr goes to a file printed on failure.
pub struct Host {
    pub name: &'static str,
    /// In a mutex so that the waits, which take `&self`, can ask whether it has exited.
    child: Mutex<Child>,
    pid: u32,
    pub grpc: SocketAddr,
    pub zenoh: String,
    pub log: PathBuf,
}

impl Host {
    /// A host of a radiod the caller spawned with its stderr to `log`.
    pub fn new(
        name: &'static str,
        child: Child,
        grpc: SocketAddr,
        zenoh: String,
        log: PathBuf,
    ) -> Host {
        Host {
            name,
            pid: child.id(),
            child: Mutex::new(child),
            grpc,
            zenoh,
            log,
        }
    }

    pub fn start(dir: &Path, name: &'static str, first: u32, n: u32, connect: &[&str]) -> Host {
        Host::start_with(dir, name, first, n, connect, &["--no-uwb"])
    }

    /// [`Host::start`] with `extra` flags in place of `--no-uwb` (e.g. the simulated UWB's, or
    /// `--mocap-federation main`).
    pub fn start_with(
        dir: &Path,
        name: &'static str,
        first: u32,
        n: u32,
        connect: &[&str],
        extra: &[&str],
    ) -> Host {
        let sim = [
            "--sim".to_owned(),
            n.to_string(),
            "--sim-first".to_owned(),
            first.to_string(),
        ];
        Host::spawn(dir, name, &sim, connect, extra)
    }

    /// [`Host::start_with`] from a config file: `radiod --sim N --sim-first K`'s embedded
    /// config (`--print-config`) passed through `edit`, then started with `--config`.
    pub fn start_edited(
        dir: &Path,
        name: &'static str,
        first: u32,
        n: u32,
        connect: &[&str],
        extra: &[&str],
        edit: fn(&str) -> String,
    ) -> Host {
        let out = Command::new(env!("CARGO_BIN_EXE_radiod"))
            .args(["--sim", &n.to_string(), "--sim-first", &first.to_string()])
            // The room the federated host's own flags would give it (`sim-<host>`).
            .args(["--sim-mocap-room", &format!("sim-{name}")])
            .arg("--print-config")
            .env_remove("RADIOD_TOKEN")
            .env_remove("RADIOD_LISTEN")
            .env_remove("RADIOD_LOG")
            .output()
            .unwrap();
        assert!(out.status.success(), "--print-config: {out:?}");
        let file = dir.join(format!("{name}.toml"));
        std::fs::write(&file, edit(&String::from_utf8(out.stdout).unwrap())).unwrap();
        let config = ["--config".to_owned(), file.display().to_string()];
        Host::spawn(dir, name, &config, connect, extra)
    }

    fn spawn(
        dir: &Path,
        name: &'static str,
        head: &[String],
        connect: &[&str],
        extra: &[&str],
    ) -> Host {
        let grpc: SocketAddr = format!("127.0.0.1:{}", free_port()).parse().unwrap();
        // TLS between hosts when the flags give its files (`tls_files`), plain TCP otherwise.
        let scheme = if extra.contains(&"--federation-tls-ca") {
            "tls"
        } else {
            "tcp"
        };
        let zenoh = format!("{scheme}/127.0.0.1:{}", free_port());
        let log = dir.join(format!("{name}.log"));
        let mut c = Command::new(env!("CARGO_BIN_EXE_radiod"));
        c.args(head)
            .args(["--sim-threads", "1", "--no-record"])
            .args(extra)
            .args(["--listen", &grpc.to_string()])
            .args(["--federation-host", name, "--federation-lab", LAB])
            .args(["--federation-listen", &zenoh])
            .args(["--federation-lease-ms", &LEASE.as_millis().to_string()])
            .args(["--log", "info,zenoh=warn"])
            .arg("--recording-dir")
            .arg(dir.join(format!("{name}-rec")));
        for e in connect {
            c.args(["--federation-connect", e]);
        }
        let child = c
            .env_remove("RADIOD_TOKEN")
            .env_remove("RADIOD_LISTEN")
            .env_remove("RADIOD_LOG")
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(&log).unwrap())
            .spawn()
            .unwrap();
        Host::new(name, child, grpc, zenoh, log)
    }

    /// The radiod's exit status once it has exited (`None` while it runs).
    pub fn exited(&self) -> Option<ExitStatus> {
        let mut c = self.child.lock().unwrap_or_else(PoisonError::into_inner);
        c.try_wait().expect("waitpid on the radiod child")
    }

    /// Panics at once, with the exit status and the log, when the radiod has exited: a wait
    /// for it to serve or to agree would otherwise run to its limit for nothing.
    pub fn assert_running(&self) {
        if let Some(status) = self.exited() {
            panic!(
                "{} exited ({status}) while the test waited for it:\n{}",
                self.name,
                self.log_text()
            );
        }
    }

    /// Kills the radiod (SIGKILL) and reaps it.
    pub fn kill(&self) {
        let mut c = self.child.lock().unwrap_or_else(PoisonError::into_inner);
        c.kill().unwrap();
        let _ = c.wait();
    }

    pub async fn fleet(&self) -> pb::fleet_client::FleetClient<Channel> {
        let ep = tonic::transport::Endpoint::from_shared(format!("http://{}", self.grpc)).unwrap();
        for _ in 0..600 {
            if let Ok(c) = ep.connect().await {
                return pb::fleet_client::FleetClient::new(c);
            }
            self.assert_running();
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
        panic!(
            "{} did not serve within 60 s:\n{}",
            self.name,
            self.log_text()
        );
    }

    pub async fn channel(&self) -> Channel {
        tonic::transport::Endpoint::from_shared(format!("http://{}", self.grpc))
            .unwrap()
            .connect()
            .await
            .unwrap()
    }

    pub fn log_text(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }

    /// User plus system CPU time so far, from /proc (clock ticks of 10 ms).
    pub fn cpu(&self) -> Duration {
        let stat = std::fs::read_to_string(format!("/proc/{}/stat", self.pid)).unwrap();
        // Fields after the command's closing parenthesis; utime and stime are 14 and 15.
        let rest = stat.rsplit_once(')').unwrap().1;
        let f: Vec<&str> = rest.split_whitespace().collect();
        let ticks: u64 = f[11].parse::<u64>().unwrap() + f[12].parse::<u64>().unwrap();
        Duration::from_millis(ticks * 10)
    }

    pub fn signal(&self, sig: &str) {
        let ok = Command::new("kill")
            .args([sig, &self.pid.to_string()])
            .status()
            .unwrap()
            .success();
        assert!(ok, "kill {sig} {}", self.name);
    }
}

impl Drop for Host {
    fn drop(&mut self) {
        let c = self.child.get_mut().unwrap_or_else(PoisonError::into_inner);
        let _ = c.kill();
        let _ = c.wait();
    }
}

pub async fn list(f: &mut pb::fleet_client::FleetClient<Channel>) -> Vec<pb::Cf> {
    f.list_cfs(pb::ListCfsRequest::default())
        .await
        .unwrap()
        .into_inner()
        .cfs
}

/// name → (host, remote, reachable).
pub fn summary(cfs: &[pb::Cf]) -> Vec<(String, String, bool, bool)> {
    cfs.iter()
        .map(|c| {
            let f = c.federation.clone().unwrap_or_default();
            (c.name.clone(), f.host, f.remote, f.reachable)
        })
        .collect()
}

/// A lease on `cfs` from `l`'s host for `holder`, `ttl_s` seconds long, that lands them when
/// it ends.
pub async fn acquire_lease(
    l: &mut pb::lease_client::LeaseClient<Channel>,
    cfs: &[&str],
    holder: &str,
    ttl_s: i64,
) -> Result<pb::LeaseInfo, tonic::Status> {
    let r = l
        .acquire_lease(pb::AcquireLeaseRequest {
            target: names(cfs),
            holder: holder.into(),
            ttl: Some(prost_types::Duration {
                seconds: ttl_s,
                nanos: 0,
            }),
            end_action: pb::LeaseEndAction::Land as i32,
            ..Default::default()
        })
        .await?;
    Ok(r.into_inner().lease.expect("an acquired lease"))
}

pub fn names(v: &[&str]) -> Option<pb::Target> {
    Some(pb::Target {
        selector: Some(pb::target::Selector::Names(pb::CfNames {
            names: v.iter().map(|s| s.to_string()).collect(),
        })),
    })
}

/// Polls `check` on every host's list until it holds for all of them, or panics after
/// `within` with the last lists and the logs. Returns how long it took.
pub async fn until(
    hosts: &[&Host],
    within: Duration,
    what: &str,
    check: impl Fn(&str, &[pb::Cf]) -> bool,
) -> Duration {
    let t0 = Instant::now();
    let mut clients = Vec::new();
    for h in hosts {
        clients.push(h.fleet().await);
    }
    loop {
        let mut last = Vec::new();
        for (h, c) in hosts.iter().zip(clients.iter_mut()) {
            h.assert_running();
            let cfs = list(c).await;
            last.push((h.name, check(h.name, &cfs), summary(&cfs)));
        }
        if last.iter().all(|(_, ok, _)| *ok) {
            return t0.elapsed();
        }
        if t0.elapsed() > within {
            let logs: String = hosts
                .iter()
                .map(|h| format!("--- {}\n{}", h.name, h.log_text()))
                .collect();
            panic!("{what}: not within {within:?}: {last:#?}\n{logs}");
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

/// `text` without the terminal's colour codes (`ESC [ … m`).
pub fn plain(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    let mut chars = text.chars();
    while let Some(c) = chars.next() {
        if c == '\u{1b}' {
            for d in chars.by_ref() {
                if d == 'm' {
                    break;
                }
            }
        } else {
            out.push(c);
        }
    }
    out
}

pub fn expect_fleet(cfs: &[pb::Cf], me: &str, want: &[(&str, &str, bool)]) -> bool {
    let got = summary(cfs);
    got.len() == want.len()
        && got
            .iter()
            .zip(want)
            .all(|((n, h, remote, reach), (wn, wh, wreach))| {
                n == wn && h == wh && *remote == (*wh != me) && reach == wreach
            })
}

/// A CA made at test time (rcgen), and host certificates it signs.
pub struct TestCa {
    cert: rcgen::Certificate,
    key: rcgen::KeyPair,
}

impl TestCa {
    pub fn new(name: &str) -> TestCa {
        let key = rcgen::KeyPair::generate().unwrap();
        let mut p = rcgen::CertificateParams::new(Vec::<String>::new()).unwrap();
        p.is_ca = rcgen::IsCa::Ca(rcgen::BasicConstraints::Unconstrained);
        p.distinguished_name
            .push(rcgen::DnType::CommonName, format!("{name} federation CA"));
        TestCa {
            cert: p.self_signed(&key).unwrap(),
            key,
        }
    }

    /// Writes `<stem>-ca.pem` (this CA), `<stem>.pem` and `<stem>.key` (a host certificate
    /// for 127.0.0.1 and localhost, with no key-usage limits: it serves and connects) in
    /// `dir`, and returns the radiod flags that use them with `ca`'s file as the root.
    pub fn host_flags(&self, dir: &Path, stem: &str, ca: &TestCa) -> Vec<String> {
        let key = rcgen::KeyPair::generate().unwrap();
        let p = rcgen::CertificateParams::new(vec!["127.0.0.1".to_owned(), "localhost".to_owned()])
            .unwrap();
        let cert = p.signed_by(&key, &self.cert, &self.key).unwrap();
        let write = |name: String, text: String| {
            let path = dir.join(name);
            std::fs::write(&path, text).unwrap();
            path.display().to_string()
        };
        vec![
            "--federation-tls-ca".to_owned(),
            write(format!("{stem}-ca.pem"), ca.cert.pem()),
            "--federation-tls-cert".to_owned(),
            write(format!("{stem}.pem"), cert.pem()),
            "--federation-tls-key".to_owned(),
            write(format!("{stem}.key"), key.serialize_pem()),
        ]
    }
}
