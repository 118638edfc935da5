//! The chaos runner: per seed, the whole daemon over the simulated air, flown through a short
//! scenario under a random fault plan, in virtual time, with the safety invariants checked
//! every 10 ms (`radiod::chaos`).
//!
//! ```text
//! cargo run --release -p radiod --example chaos -- --seeds 20 [--first 1] [--cfs 2]
//! ```
//!
//! Each failing seed prints its violations and its fault plan as a file `radiod --sim N
//! --seed S --fault-plan FILE` replays; the exit code is 1 when any seed failed.

use std::process::ExitCode;

use clap::Parser;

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
}

fn main() -> ExitCode {
    let args = Args::parse();
    let mut failed = 0;
    for seed in args.first..args.first.saturating_add(args.seeds) {
        let dir = match tempfile::tempdir() {
            Ok(d) => d,
            Err(e) => {
                eprintln!("chaos: no temporary directory: {e}");
                return ExitCode::FAILURE;
            }
        };
        let rt = match tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .start_paused(true)
            .build()
        {
            Ok(rt) => rt,
            Err(e) => {
                eprintln!("chaos: no runtime: {e}");
                return ExitCode::FAILURE;
            }
        };
        let cfs = args.cfs;
        let path = dir.path().to_owned();
        let run = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            rt.block_on(radiod::chaos::run_seed(seed, cfs, &path))
        }));
        match run {
            Ok(r) if r.passed() => println!("seed {seed}: ok ({} faults)", r.plan.faults.len()),
            Ok(r) => {
                failed += 1;
                println!("seed {seed}: {} violation(s)", r.violations.len() + r.more);
                for v in &r.violations {
                    println!("  {v}");
                }
                if r.more > 0 {
                    println!("  … and {} more", r.more);
                }
                println!(
                    "  replay: radiod --sim {cfs} --seed {seed} --fault-plan chaos-{seed}.toml\n\
                     # chaos-{seed}.toml\n{}",
                    r.plan.to_toml()
                );
            }
            Err(_) => {
                failed += 1;
                println!(
                    "seed {seed}: PANIC (see above); plan:\n{}",
                    radiod::chaos::plan(seed, cfs).to_toml()
                );
            }
        }
    }
    println!("{failed} of {} seed(s) failed", args.seeds);
    if failed > 0 {
        ExitCode::FAILURE
    } else {
        ExitCode::SUCCESS
    }
}
