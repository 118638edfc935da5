//! `crazyctl`: the command-line client for radiod.
//!
//! The online subcommands mirror radiod's gRPC services (`status`, `watch`, `takeoff`, `land`,
//! `goto`, `estop`, `param`, `log`, `controller`, `compute`, `net`, `record`, `fault`, `scan`, `doctor`; see
//! [`online`] for leases and exit codes); `crtp decode|encode` is the offline CRTP packet
//! inspector; `completions` prints a shell completion script.

use std::process::ExitCode;

use clap::{CommandFactory, Parser, Subcommand};

mod crtp_cmd;
mod online;

#[derive(Debug, Parser)]
#[command(
    name = "crazyctl",
    version,
    about = "Command-line client for radiod",
    after_help = "Targets: Crazyflie names (cf1 cf2), @GROUP, or all.\n\
        Exit codes: 0 ok, 1 I/O, 2 usage, 3 invalid argument, 4 not found, 5 failed \
        precondition, 6 permission denied (lease), 7 unauthenticated, 8 resource exhausted, \
        9 unavailable or timed out, 10 unimplemented, 11 other."
)]
struct Cli {
    #[command(flatten)]
    conn: online::ConnArgs,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// The fleet: each Crazyflie's state, health, battery, link and lease.
    Status(online::fleet::StatusArgs),
    /// A live table of the fleet that refreshes as it changes.
    Watch(online::fleet::WatchArgs),
    /// The cflib gateway: each Crazyflie's port and its counters.
    Gateway(online::fleet::GatewayArgs),
    /// Take off and hover (waits until FLYING; see `--lease-id`).
    Takeoff(online::flight::TakeoffArgs),
    /// Land where they are (waits until on the ground).
    Land(online::flight::LandArgs),
    /// Fly one Crazyflie to a position (waits for the flight time).
    Goto(online::flight::GotoArgs),
    /// Emergency stop: motors off now (no lease needed; no target means all).
    Estop(online::flight::EstopArgs),
    /// Read and write parameters.
    #[command(subcommand)]
    Param(online::params::ParamCommand),
    /// Stream log variables to the terminal or to CSV.
    Log(online::log::LogArgs),
    /// The thesis controllers (port 10): show, PID gains, SGSF matrix, select, thrust.
    #[command(subcommand)]
    Controller(online::controller::ControllerCommand),
    /// The on-board computation (port 11): show, enable, rate, params, stream.
    #[command(subcommand)]
    Compute(online::compute::ComputeCommand),
    /// The emulated agent-to-agent network: show, set an edge, delete, complete graph.
    #[command(subcommand)]
    Net(online::net::NetCommand),
    /// MCAP recordings: start, stop, mark, status.
    #[command(subcommand)]
    Record(online::record::RecordCommand),
    /// Faults in the simulated air (radiod --sim only): inject, list, clear.
    #[command(subcommand)]
    Fault(online::fault::FaultCommand),
    /// The radios and Crazyflies radiod serves (radiod.v1 has no scan RPC).
    Scan(online::fleet::ScanArgs),
    /// Per-vehicle readiness of a running radiod: link, startup, thesis app (port 10),
    /// battery, mocap pose age; one line per check, exit code 5 on a failure. The dongle and
    /// USB checks are `radiod --check-hardware`'s (docs/bringup.md).
    Doctor(online::doctor::DoctorArgs),
    /// Inspect and build CRTP packets offline.
    #[command(subcommand)]
    Crtp(crtp_cmd::CrtpCommand),
    /// Print a shell completion script: `crazyctl completions bash > ~/.local/share/bash-completion/completions/crazyctl`.
    Completions {
        /// The shell.
        #[arg(value_enum)]
        shell: clap_complete::Shell,
    },
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Crtp(cmd) => crtp_cmd::run(cmd, cli.conn.json),
        Command::Completions { shell } => completions(shell),
        online_cmd => run_online(&cli.conn, online_cmd),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        // The reader went away (`crazyctl ... | head`): not an error.
        Err(e) if e.is_broken_pipe() => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("crazyctl: {e:#}");
            ExitCode::from(e.exit_code())
        }
    }
}

/// The script is built in memory and then written: clap_complete panics on a failed write,
/// and a reader that goes away (`crazyctl completions bash | head`) is not an error.
fn completions(shell: clap_complete::Shell) -> Result<(), CliError> {
    use std::io::Write;
    let mut script = Vec::new();
    clap_complete::generate(shell, &mut Cli::command(), "crazyctl", &mut script);
    let mut out = std::io::stdout().lock();
    out.write_all(&script)
        .and_then(|()| out.flush())
        .map_err(CliError::io)
}

fn run_online(conn_args: &online::ConnArgs, command: Command) -> Result<(), CliError> {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(CliError::io)?;
    rt.block_on(async move {
        let conn = online::Conn::open(conn_args).await?;
        match command {
            Command::Status(a) => online::fleet::status(&conn, a).await,
            Command::Gateway(a) => online::fleet::gateway(&conn, a).await,
            Command::Watch(a) => online::fleet::watch(&conn, a).await,
            Command::Scan(a) => online::fleet::scan(&conn, a).await,
            Command::Doctor(a) => online::doctor::run(&conn, a).await,
            Command::Takeoff(a) => online::flight::takeoff(&conn, a).await,
            Command::Land(a) => online::flight::land(&conn, a).await,
            Command::Goto(a) => online::flight::goto(&conn, a).await,
            Command::Estop(a) => online::flight::estop(&conn, a).await,
            Command::Param(c) => online::params::run(&conn, c).await,
            Command::Log(a) => online::log::run(&conn, a).await,
            Command::Controller(c) => online::controller::run(&conn, c).await,
            Command::Compute(c) => online::compute::run(&conn, c).await,
            Command::Net(c) => online::net::run(&conn, c).await,
            Command::Record(c) => online::record::run(&conn, c).await,
            Command::Fault(c) => online::fault::run(&conn, c).await,
            Command::Crtp(_) | Command::Completions { .. } => Ok(()),
        }
    })
}

/// An error with the exit status it maps to. Usage errors (bad hex, an invalid packet, an
/// unknown field) exit with 2, like clap's own usage errors.
#[derive(Debug)]
pub(crate) struct CliError {
    code: u8,
    error: anyhow::Error,
}

impl CliError {
    pub(crate) fn usage(error: impl Into<anyhow::Error>) -> CliError {
        CliError {
            code: 2,
            error: error.into(),
        }
    }

    /// Exit code 5, as FAILED_PRECONDITION: what was checked is not ready (`doctor`).
    pub(crate) fn failed(error: impl Into<anyhow::Error>) -> CliError {
        CliError {
            code: 5,
            error: error.into(),
        }
    }

    pub(crate) fn io(error: impl Into<anyhow::Error>) -> CliError {
        CliError {
            code: 1,
            error: error.into(),
        }
    }

    fn is_broken_pipe(&self) -> bool {
        self.error
            .downcast_ref::<std::io::Error>()
            .is_some_and(|e| e.kind() == std::io::ErrorKind::BrokenPipe)
    }

    fn exit_code(&self) -> u8 {
        self.code
    }
}

impl std::fmt::Display for CliError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        // `{:#}` on anyhow prints the whole cause chain on one line.
        write!(f, "{:#}", self.error)
    }
}
