//! The subcommands that talk to a running radiod over gRPC (`radiod.v1`).
//!
//! Every subcommand opens one channel ([`Conn`]), makes its calls and prints either a human
//! table or, with `--json`, one JSON document (or one JSON object per line for streams).
//!
//! # Leases
//! Commanding subcommands (takeoff, land, goto, the setters) need a control lease
//! (`lease.proto`). Without `--lease-id`, crazyctl acquires one on exactly the targeted
//! Crazyflies for the command's duration, as holder `crazyctl@<host>`, renews it while it waits,
//! and releases it with end action HOLD, so that airborne vehicles keep hovering where they are
//! when crazyctl exits (and also if crazyctl is killed: the lease then expires after its TTL,
//! with the same HOLD). "The command's duration" means until the motion is over: takeoff waits
//! until every vehicle is FLYING, land until they are on the ground, goto for its flight time;
//! releasing earlier would stop them where they are. With `--lease-id ID`, crazyctl uses that
//! lease, never releases it, and returns as soon as radiod accepted the command.
//!
//! # Exit codes
//! A failed call exits with a code chosen by its gRPC status, so that scripts can tell why
//! (see [`exit_code`]): 0 success, 1 a local I/O error, 2 a usage error, 3 INVALID_ARGUMENT or
//! OUT_OF_RANGE, 4 NOT_FOUND, 5 FAILED_PRECONDITION, ALREADY_EXISTS or ABORTED,
//! 6 PERMISSION_DENIED (lease), 7 UNAUTHENTICATED (token), 8 RESOURCE_EXHAUSTED,
//! 9 UNAVAILABLE or DEADLINE_EXCEEDED (radiod unreachable, link lost, a wait timed out),
//! 10 UNIMPLEMENTED (this radiod does not serve the service), 11 any other status.

pub(crate) mod compute;
pub(crate) mod controller;
pub(crate) mod doctor;
pub(crate) mod fault;
pub(crate) mod fleet;
pub(crate) mod flight;
pub(crate) mod log;
pub(crate) mod net;
pub(crate) mod params;
pub(crate) mod record;
pub(crate) mod render;

use std::collections::BTreeMap;
use std::io::{IsTerminal, Write};
use std::path::PathBuf;
use std::time::Duration;

use clap::Args;
use radiod_api::v1 as pb;
use tokio_stream::StreamExt;
use tonic::metadata::{Ascii, MetadataValue};
use tonic::service::interceptor::InterceptedService;
use tonic::service::Interceptor;
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Endpoint};
use tonic::{Code, Status};

use crate::CliError;

/// How to reach radiod; every online subcommand takes these.
#[derive(Debug, Clone, Args)]
pub(crate) struct ConnArgs {
    /// radiod's gRPC address.
    #[arg(
        long,
        global = true,
        env = "RADIOD_ADDR",
        default_value = "http://127.0.0.1:50051"
    )]
    pub(crate) addr: String,
    /// PEM file of the CA that signed radiod's certificate; turns TLS on.
    #[arg(long, global = true, env = "RADIOD_TLS_CA", value_name = "FILE")]
    pub(crate) tls_ca: Option<PathBuf>,
    /// Bearer token, when radiod requires one.
    #[arg(long, global = true, env = "RADIOD_TOKEN", hide_env_values = true)]
    pub(crate) token: Option<String>,
    /// Print JSON instead of tables (one object per line for streams).
    #[arg(long, global = true)]
    pub(crate) json: bool,
}

/// The `authorization: Bearer` header on every call, when a token was given.
#[derive(Debug, Clone)]
pub(crate) struct Bearer(Option<MetadataValue<Ascii>>);

impl Interceptor for Bearer {
    fn call(&mut self, mut req: tonic::Request<()>) -> Result<tonic::Request<()>, Status> {
        if let Some(v) = &self.0 {
            req.metadata_mut().insert("authorization", v.clone());
        }
        Ok(req)
    }
}

pub(crate) type Svc = InterceptedService<Channel, Bearer>;

/// One channel to radiod, and a client of each service on it (all cheap clones).
#[derive(Debug, Clone)]
pub(crate) struct Conn {
    channel: Channel,
    bearer: Bearer,
    pub(crate) json: bool,
}

macro_rules! client {
    ($fn:ident, $module:ident, $ty:ident) => {
        pub(crate) fn $fn(&self) -> pb::$module::$ty<Svc> {
            pb::$module::$ty::with_interceptor(self.channel.clone(), self.bearer.clone())
        }
    };
}

impl Conn {
    /// `Fleet.ListCfs`: the Crazyflies `target` names (all with `None`), sorted by name.
    pub(crate) async fn list_cfs(
        &self,
        target: Option<pb::Target>,
    ) -> Result<Vec<pb::Cf>, CliError> {
        Ok(self
            .fleet()
            .list_cfs(pb::ListCfsRequest { target })
            .await
            .map_err(rpc("ListCfs"))?
            .into_inner()
            .cfs)
    }

    pub(crate) async fn open(args: &ConnArgs) -> Result<Conn, CliError> {
        let addr = if args.addr.contains("://") {
            args.addr.clone()
        } else if args.tls_ca.is_some() {
            format!("https://{}", args.addr)
        } else {
            format!("http://{}", args.addr)
        };
        let mut endpoint = Endpoint::from_shared(addr.clone())
            .map_err(|e| CliError::usage(anyhow::anyhow!("bad --addr {addr:?}: {e}")))?
            .connect_timeout(Duration::from_secs(5));
        if let Some(ca) = &args.tls_ca {
            let pem = std::fs::read(ca).map_err(|e| {
                CliError::io(anyhow::anyhow!(
                    "cannot read --tls-ca {}: {e}",
                    ca.display()
                ))
            })?;
            endpoint = endpoint
                .tls_config(ClientTlsConfig::new().ca_certificate(Certificate::from_pem(pem)))
                .map_err(|e| CliError::usage(anyhow::anyhow!("TLS: {e}")))?;
        }
        let channel = endpoint.connect().await.map_err(|e| CliError {
            code: 9,
            error: anyhow::anyhow!("cannot connect to radiod at {addr}: {}", source_chain(&e)),
        })?;
        let bearer = match args.token.as_deref().filter(|t| !t.is_empty()) {
            Some(t) => Bearer(Some(format!("Bearer {t}").parse().map_err(|_| {
                CliError::usage(anyhow::anyhow!("the token must be printable ASCII"))
            })?)),
            None => Bearer(None),
        };
        Ok(Conn {
            channel,
            bearer,
            json: args.json,
        })
    }

    client!(fleet, fleet_client, FleetClient);
    client!(flight, flight_client, FlightClient);
    client!(lease, lease_client, LeaseClient);
    client!(controller, controller_client, ControllerClient);
    client!(computation, computation_client, ComputationClient);
    client!(network, network_client, NetworkClient);
    client!(params, params_client, ParamsClient);
    client!(log, log_client, LogClient);
    client!(recording, recording_client, RecordingClient);
    client!(fault, fault_client, FaultClient);
}

fn source_chain(e: &dyn std::error::Error) -> String {
    let mut s = e.to_string();
    let mut cur = e.source();
    while let Some(c) = cur {
        s.push_str(": ");
        s.push_str(&c.to_string());
        cur = c.source();
    }
    s
}

/// The exit code for a gRPC status (module docs).
pub(crate) fn exit_code(code: Code) -> u8 {
    match code {
        Code::Ok => 0,
        Code::InvalidArgument | Code::OutOfRange => 3,
        Code::NotFound => 4,
        Code::FailedPrecondition | Code::AlreadyExists | Code::Aborted => 5,
        Code::PermissionDenied => 6,
        Code::Unauthenticated => 7,
        Code::ResourceExhausted => 8,
        Code::Unavailable | Code::DeadlineExceeded => 9,
        Code::Unimplemented => 10,
        Code::Unknown | Code::Internal | Code::Cancelled | Code::DataLoss => 11,
    }
}

/// A status as crazyctl reports it: the code's name and radiod's message.
pub(crate) fn status_error(what: &str, s: &Status) -> CliError {
    let hint = match s.code() {
        Code::Unimplemented => " (this radiod does not serve that service)",
        Code::Unauthenticated => " (give --token or set RADIOD_TOKEN)",
        _ => "",
    };
    CliError {
        code: exit_code(s.code()),
        error: anyhow::anyhow!("{what}: {:?}: {}{hint}", s.code(), s.message()),
    }
}

/// `map_err` helper: `.await.map_err(rpc("Takeoff"))?`.
pub(crate) fn rpc(what: &'static str) -> impl Fn(Status) -> CliError {
    move |s| status_error(what, &s)
}

/// Crazyflies as the command line names them: `all`, `@GROUP`, or names.
#[derive(Debug, Clone, Args)]
pub(crate) struct TargetArgs {
    /// Crazyflies: names (cf1 cf2), `@GROUP` for a group, or `all`.
    #[arg(value_name = "TARGET", required = true, num_args = 1..)]
    pub(crate) target: Vec<String>,
}

/// Reports the Crazyflies a change reached: `{"names": [...]}` with `--json`, else
/// `WHAT: names`.
pub(crate) fn changed(conn: &Conn, what: &str, names: &[String]) -> Result<(), CliError> {
    if conn.json {
        print_json(&serde_json::json!({ "names": names }))
    } else {
        print_text(&format!("{what}: {}\n", render::names(names)))
    }
}

/// One change under a lease: takes the lease on `words`' target (`lease`: our own for the
/// command, or the one given), runs `call` with the target and the lease id, gives our lease
/// back whatever the call did, then reports the names the call returns as [`changed`].
pub(crate) async fn leased_change(
    conn: &Conn,
    words: &[String],
    lease: &LeaseArgs,
    what: &str,
    call: impl AsyncFnOnce(pb::Target, String) -> Result<Vec<String>, CliError>,
) -> Result<(), CliError> {
    let t = target(words)?;
    let l = CmdLease::take(conn, lease, &t).await?;
    let r = call(t, l.id.clone()).await;
    l.finish().await?;
    changed(conn, what, &r?)
}

/// Turn `all`, `@group` or names into a Target.
pub(crate) fn target(words: &[String]) -> Result<pb::Target, CliError> {
    use pb::target::Selector;
    let selector = match words {
        [] => Selector::All(true),
        [one] if one == "all" => Selector::All(true),
        [one] if one.starts_with('@') => Selector::Group(one.trim_start_matches('@').to_owned()),
        many => {
            if many.iter().any(|w| w == "all" || w.starts_with('@')) {
                return Err(CliError::usage(anyhow::anyhow!(
                    "give either `all`, one `@GROUP`, or Crazyflie names, not a mix"
                )));
            }
            Selector::Names(pb::CfNames {
                names: many.to_vec(),
            })
        }
    };
    Ok(pb::Target {
        selector: Some(selector),
    })
}

/// The Crazyflie names `words` (`all`, `@GROUP` or names) stand for, for commands that ask one
/// Crazyflie at a time. Plain names are taken as given (radiod says NOT_FOUND for an unknown
/// one); `all` and a group are resolved with `Fleet.ListCfs`.
pub(crate) async fn names(conn: &Conn, words: &[String]) -> Result<Vec<String>, CliError> {
    let t = target(words)?;
    if let Some(pb::target::Selector::Names(n)) = &t.selector {
        return Ok(n.names.clone());
    }
    let cfs = conn.list_cfs(Some(t)).await?;
    Ok(cfs.into_iter().map(|c| c.name).collect())
}

/// Lease options of a commanding subcommand.
#[derive(Debug, Clone, Args)]
pub(crate) struct LeaseArgs {
    /// Use this lease (from `Lease.AcquireLease`) instead of acquiring one; crazyctl then
    /// neither waits for the motion nor releases the lease.
    #[arg(long, env = "RADIOD_LEASE_ID", hide_env_values = true)]
    pub(crate) lease_id: Option<String>,
    /// Take the vehicles even if another client holds them (operator role).
    #[arg(long)]
    pub(crate) preempt: bool,
}

/// "crazyctl@<host>": who crazyctl says it is when it takes a lease.
pub(crate) fn holder() -> String {
    let host = std::fs::read_to_string("/proc/sys/kernel/hostname")
        .ok()
        .map(|h| h.trim().to_owned())
        .filter(|h| !h.is_empty())
        .or_else(|| std::env::var("HOSTNAME").ok())
        .unwrap_or_else(|| "localhost".to_owned());
    format!("crazyctl@{host}")
}

/// The lease a command runs under: acquired by crazyctl (renewed in the background and
/// released with HOLD by [`CmdLease::finish`]), or given with `--lease-id`.
#[derive(Debug)]
pub(crate) struct CmdLease {
    pub(crate) id: String,
    owned: bool,
    renew: Option<tokio::task::JoinHandle<()>>,
    conn: Conn,
}

const LEASE_TTL: Duration = Duration::from_secs(5);

impl CmdLease {
    pub(crate) async fn take(
        conn: &Conn,
        args: &LeaseArgs,
        target: &pb::Target,
    ) -> Result<CmdLease, CliError> {
        if let Some(id) = &args.lease_id {
            return Ok(CmdLease {
                id: id.clone(),
                owned: false,
                renew: None,
                conn: conn.clone(),
            });
        }
        let resp = conn
            .lease()
            .acquire_lease(pb::AcquireLeaseRequest {
                target: Some(target.clone()),
                ttl: Some(prost_duration(LEASE_TTL)),
                end_action: pb::LeaseEndAction::Hold as i32,
                holder: holder(),
                preempt: args.preempt,
            })
            .await
            .map_err(rpc("AcquireLease"))?
            .into_inner();
        let id = resp.lease.map(|l| l.lease_id).unwrap_or_default();
        let mut client = conn.lease();
        let renew_id = id.clone();
        // Renew at a third of the TTL, as lease.proto advises; a failed renewal is left to
        // the command's own calls to report (they fail with PERMISSION_DENIED).
        let renew = tokio::spawn(async move {
            loop {
                tokio::time::sleep(LEASE_TTL / 3).await;
                let r = client
                    .renew_lease(pb::RenewLeaseRequest {
                        lease_id: renew_id.clone(),
                    })
                    .await;
                if r.is_err() {
                    break;
                }
            }
        });
        Ok(CmdLease {
            id,
            owned: true,
            renew: Some(renew),
            conn: conn.clone(),
        })
    }

    /// True when crazyctl acquired the lease (so it should wait for the motion to end).
    pub(crate) fn owned(&self) -> bool {
        self.owned
    }

    /// Release an acquired lease with end action HOLD; a `--lease-id` lease is left alone.
    pub(crate) async fn finish(mut self) -> Result<(), CliError> {
        if let Some(r) = self.renew.take() {
            r.abort();
        }
        if !self.owned {
            return Ok(());
        }
        self.conn
            .lease()
            .release_lease(pb::ReleaseLeaseRequest {
                lease_id: self.id.clone(),
                end_action: pb::LeaseEndAction::Hold as i32,
            })
            .await
            .map_err(rpc("ReleaseLease"))?;
        Ok(())
    }
}

impl Drop for CmdLease {
    fn drop(&mut self) {
        if let Some(r) = self.renew.take() {
            r.abort();
        }
    }
}

pub(crate) fn prost_duration(d: Duration) -> prost_types::Duration {
    prost_types::Duration {
        seconds: i64::try_from(d.as_secs()).unwrap_or(i64::MAX),
        nanos: i32::try_from(d.subsec_nanos()).unwrap_or(0),
    }
}

pub(crate) fn secs(s: f64, what: &str) -> Result<prost_types::Duration, CliError> {
    if !s.is_finite() || s < 0.0 {
        return Err(CliError::usage(anyhow::anyhow!(
            "{what} must be a finite number of seconds ≥ 0"
        )));
    }
    Ok(prost_duration(Duration::from_secs_f64(s)))
}

/// Wait until every Crazyflie `target` resolves to is in one of `want`, watching the fleet,
/// with a progress bar on a terminal's stderr. Fails when one enters a state in `fail` or
/// after `timeout` (DEADLINE_EXCEEDED, exit code 9).
pub(crate) async fn wait_for(
    conn: &Conn,
    target: &pb::Target,
    want: &[pb::FlightState],
    fail: &[pb::FlightState],
    timeout: Duration,
    label: &str,
) -> Result<Vec<pb::Cf>, CliError> {
    let mut stream = conn
        .fleet()
        .watch_fleet(pb::WatchFleetRequest {
            target: Some(target.clone()),
        })
        .await
        .map_err(rpc("WatchFleet"))?
        .into_inner();
    // The names come from ListCfs, so that the wait knows how many to expect before the
    // snapshot events have all arrived. A group or `all` command applies to this host's own
    // vehicles only, so another federated host's (listed and watched too) are left out; a
    // command naming another host's vehicles went to that host, and its state is followed.
    let named = matches!(target.selector, Some(pb::target::Selector::Names(_)));
    let follows = |c: &pb::Cf| named || !remote(c);
    let list = conn.list_cfs(Some(target.clone())).await?;
    let mut cfs: BTreeMap<String, pb::Cf> = list
        .into_iter()
        .filter(|c| follows(c))
        .map(|c| (c.name.clone(), c))
        .collect();
    let mut bar = Progress::new(label, cfs.len());
    let deadline = tokio::time::Instant::now() + timeout;
    loop {
        let done = cfs.values().filter(|c| want.contains(&c.state())).count();
        bar.show(done, &cfs);
        if let Some(bad) = cfs.values().find(|c| fail.contains(&c.state())) {
            bar.clear();
            return Err(CliError {
                code: 5,
                error: anyhow::anyhow!(
                    "{} is {} ({})",
                    bad.name,
                    render::state(bad.state()),
                    render::issues(bad)
                ),
            });
        }
        if done == cfs.len() {
            bar.clear();
            return Ok(cfs.into_values().collect());
        }
        let next = tokio::time::timeout_at(deadline, stream.next()).await;
        match next {
            Err(_) => {
                bar.clear();
                let waiting: Vec<String> = cfs
                    .values()
                    .filter(|c| !want.contains(&c.state()))
                    .map(|c| format!("{} {}", c.name, render::state(c.state())))
                    .collect();
                return Err(CliError {
                    code: 9,
                    error: anyhow::anyhow!(
                        "timed out after {:.0} s waiting for {label}: {}",
                        timeout.as_secs_f64(),
                        waiting.join(", ")
                    ),
                });
            }
            Ok(None) => {
                bar.clear();
                return Err(fleet_stream_closed());
            }
            Ok(Some(Err(s))) => {
                bar.clear();
                return Err(status_error("WatchFleet", &s));
            }
            Ok(Some(Ok(ev))) if ev.cf.as_ref().is_none_or(follows) => {
                apply_fleet_event(&mut cfs, ev)
            }
            Ok(Some(Ok(_))) => {}
        }
    }
}

/// Another federated host's Crazyflie (`Cf.federation.remote`).
fn remote(c: &pb::Cf) -> bool {
    c.federation.as_ref().is_some_and(|f| f.remote)
}

/// One WatchFleet event applied to the fleet as last seen, by name.
pub(crate) fn apply_fleet_event(cfs: &mut BTreeMap<String, pb::Cf>, ev: pb::WatchFleetResponse) {
    let removed = ev.kind() == pb::FleetEventKind::Removed;
    if let Some(cf) = ev.cf {
        if removed {
            cfs.remove(&cf.name);
        } else {
            cfs.insert(cf.name.clone(), cf);
        }
    }
}

/// WatchFleet ended while the command still needed it.
pub(crate) fn fleet_stream_closed() -> CliError {
    CliError {
        code: 9,
        error: anyhow::anyhow!("radiod closed the fleet stream"),
    }
}

/// A one-line progress bar on stderr, drawn only when stderr is a terminal.
#[derive(Debug)]
pub(crate) struct Progress {
    label: String,
    total: usize,
    tty: bool,
    drawn: bool,
}

impl Progress {
    pub(crate) fn new(label: &str, total: usize) -> Progress {
        Progress {
            label: label.to_owned(),
            total,
            tty: std::io::stderr().is_terminal(),
            drawn: false,
        }
    }

    pub(crate) fn show(&mut self, done: usize, cfs: &BTreeMap<String, pb::Cf>) {
        if !self.tty {
            return;
        }
        const WIDTH: usize = 24;
        let filled = (done * WIDTH).checked_div(self.total).unwrap_or(WIDTH);
        let states: Vec<String> = cfs
            .values()
            .map(|c| format!("{}:{}", c.name, render::state(c.state())))
            .collect();
        let mut line = format!(
            "\r{} [{}{}] {done}/{} {}",
            self.label,
            "#".repeat(filled),
            " ".repeat(WIDTH.saturating_sub(filled)),
            self.total,
            states.join(" ")
        );
        line.truncate(200);
        let mut err = std::io::stderr();
        let _ = write!(err, "{line}\x1b[K");
        let _ = err.flush();
        self.drawn = true;
    }

    pub(crate) fn clear(&mut self) {
        if self.drawn {
            let mut err = std::io::stderr();
            let _ = write!(err, "\r\x1b[K");
            let _ = err.flush();
            self.drawn = false;
        }
    }
}

/// Print a JSON value as one line.
pub(crate) fn print_json(v: &serde_json::Value) -> Result<(), CliError> {
    let mut out = std::io::stdout().lock();
    serde_json::to_writer(&mut out, v).map_err(CliError::io)?;
    writeln!(out).map_err(CliError::io)?;
    out.flush().map_err(CliError::io)
}

/// Print text as is.
pub(crate) fn print_text(s: &str) -> Result<(), CliError> {
    let mut out = std::io::stdout().lock();
    out.write_all(s.as_bytes()).map_err(CliError::io)?;
    out.flush().map_err(CliError::io)
}
