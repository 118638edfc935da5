//! The chaos runner: per seed, the whole daemon over the simulated air, flown through a short
//! scenario under a random fault plan, in virtual time, with the safety invariants checked
//! every 10 ms (`radiod::chaos`).
//!
//! ```text
//! cargo run --release -p radiod --example chaos -- --seeds 20 [--first 1] [--cfs 2] \
//!     [--jobs 2] [--json chaos.json] [--log info]
//! ```
//!
//! Seeds run on `--jobs` worker threads, each on its own paused runtime; they are reported in
//! seed order, and nothing in a report depends on the number of jobs. Each failing seed prints
//! its violations, the command that replays it exactly, and its fault plan as a file
//! `radiod --sim N --seed S --fault-plan FILE` injects in real time. At the end a Markdown
//! table gives, per fault class, the faults injected, the violations after them and the time
//! from a fault's start to the moment every vehicle it hit was safe (p50/p99); `--json FILE`
//! writes the same figures and the failing seeds with their plans. The exit code is 1 when
//! any seed failed.

use std::process::ExitCode;
use std::time::Instant;

use clap::Parser;
use radiod::chaos::{radiod_command, replay_command, run_seeds, Summary};

#[derive(Parser, Debug)]
struct Args {
    /// How many seeds to run.
    #[arg(long, default_value_t = 10)]
    seeds: u64,
    /// The first seed.
    #[arg(long, default_value_t = 1)]
    first: u64,
    /// Simulated Crazyflies per run.
    #[arg(long, default_value_t = 2)]
    cfs: usize,
    /// Worker threads, each running one seed at a time.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u16).range(1..=256))]
    jobs: u16,
    /// Write the figures and the failing seeds as JSON to this file.
    #[arg(long, value_name = "FILE")]
    json: Option<std::path::PathBuf>,
    /// Print each run's log to stderr with this filter (e.g. `info`, `radiod=debug`).
    #[arg(long)]
    log: Option<String>,
}

fn main() -> ExitCode {
    let args = Args::parse();
    let dir = match tempfile::tempdir() {
        Ok(d) => d,
        Err(e) => {
            eprintln!("chaos: no temporary directory: {e}");
            return ExitCode::FAILURE;
        }
    };
    let Some(last) = args.first.checked_add(args.seeds) else {
        eprintln!("chaos: --first + --seeds overflows");
        return ExitCode::FAILURE;
    };
    let seeds: Vec<u64> = (args.first..last).collect();
    let cfs = args.cfs;
    let wall = Instant::now();
    let reports = run_seeds(
        &seeds,
        cfs,
        usize::from(args.jobs),
        dir.path(),
        args.log.as_deref(),
        |r, took| {
            let took = took.as_secs_f64();
            for f in &r.free_falls {
                println!("seed {}: excused fall {f}", r.seed);
            }
            for f in &r.unprotected_repeats {
                println!("seed {}: excused repeat {f}", r.seed);
            }
            if r.passed() {
                println!(
                    "seed {}: ok ({} faults, {} computation packets, {took:.1} s, hash {:016x})",
                    r.seed,
                    r.plan.faults.len(),
                    r.computation_matched,
                    r.state_hash
                );
                return;
            }
            println!(
                "seed {}: {} violation(s) ({took:.1} s)",
                r.seed,
                r.violations.len() + r.more
            );
            for v in &r.violations {
                println!("  {v}");
            }
            if r.more > 0 {
                println!("  … and {} more", r.more);
            }
            println!(
                "  replay: {}\n  in real time: {}\n# chaos-{}.toml\n{}",
                replay_command(r.seed, cfs),
                radiod_command(r.seed, cfs),
                r.seed,
                r.plan.to_toml()
            );
        },
    );
    let summary = Summary::of(&reports);
    println!(
        "\n{} of {} seed(s) failed; {:.1} s wall on {} job(s), {cfs} Crazyflies per seed; \
         {} of {} routed computation packets matched\n",
        summary.failed.len(),
        summary.seeds,
        wall.elapsed().as_secs_f64(),
        args.jobs,
        summary.computation_matched,
        summary.computation_routed,
    );
    print!("{}", summary.to_markdown());
    if let Some(path) = &args.json {
        let json = summary.to_json(&reports, cfs);
        let text = match serde_json::to_string_pretty(&json) {
            Ok(t) => t,
            Err(e) => {
                eprintln!("chaos: the summary does not serialize: {e}");
                return ExitCode::FAILURE;
            }
        };
        if let Err(e) = std::fs::write(path, text + "\n") {
            eprintln!("chaos: {}: {e}", path.display());
            return ExitCode::FAILURE;
        }
    }
    if summary.failed.is_empty() {
        ExitCode::SUCCESS
    } else {
        ExitCode::FAILURE
    }
}
