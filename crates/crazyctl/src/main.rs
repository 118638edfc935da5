//! `crazyctl`: the command-line client for radiod.
//!
//! For now it holds the offline CRTP packet inspector (`crazyctl crtp decode|encode`); the
//! subcommands that talk to a running radiod arrive with the gRPC API.

use std::process::ExitCode;

use clap::{Parser, Subcommand};

mod crtp_cmd;

#[derive(Debug, Parser)]
#[command(name = "crazyctl", version, about = "Command-line client for radiod")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Inspect and build CRTP packets offline.
    #[command(subcommand)]
    Crtp(crtp_cmd::CrtpCommand),
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Crtp(cmd) => crtp_cmd::run(cmd),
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
