//! The chaos runner: per seed, the whole daemon over the simulated air, flown through a short
//! scenario under a random fault plan, in virtual time, with the safety invariants checked
//! every 10 ms (`radiod::chaos`).
//!
//! ```text
//! cargo run --release -p radiod --example chaos -- --seeds 20 [--first 1] [--cfs 2] [--log info]
//! ```
//!
//! Each failing seed prints its violations and its fault plan as a file `radiod --sim N
//! --seed S --fault-plan FILE` replays. At the end a Markdown table gives, per fault class,
//! the faults injected, the violations after them and the time from a fault's start to the
//! moment every vehicle it hit was safe (p50/p99). The exit code is 1 when any seed failed.

use std::collections::BTreeMap;
use std::process::ExitCode;
use std::time::{Duration, Instant};

use clap::Parser;
use sim::fault::FaultKind;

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
    /// Print each run's log to stderr with this filter (e.g. `info`, `radiod=debug`).
    #[arg(long)]
    log: Option<String>,
}

#[derive(Default)]
struct Class {
    injected: u64,
    violations: u64,
    never_safe: u64,
    to_safe: Vec<Duration>,
}

fn quantile(sorted: &[Duration], q: f64) -> Option<Duration> {
    if sorted.is_empty() {
        return None;
    }
    let i = ((sorted.len() as f64 - 1.0) * q).round() as usize;
    sorted.get(i).copied()
}

fn ms(d: Option<Duration>) -> String {
    d.map_or_else(
        || "–".to_owned(),
        |d| format!("{:.0}", d.as_secs_f64() * 1e3),
    )
}

fn main() -> ExitCode {
    let args = Args::parse();
    let mut failed = 0;
    let mut classes: BTreeMap<FaultKind, Class> = BTreeMap::new();
    let mut unattributed = 0u64;
    let wall = Instant::now();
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
        let log = args.log.clone();
        let started = Instant::now();
        let run = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            rt.block_on(radiod::chaos::run_seed_logged(
                seed,
                cfs,
                &path,
                log.as_deref(),
            ))
        }));
        let took = started.elapsed().as_secs_f64();
        match run {
            Ok(r) => {
                for f in &r.faults {
                    let c = classes.entry(f.kind).or_default();
                    c.injected += 1;
                    match f.to_safe {
                        Some(d) => c.to_safe.push(d),
                        None => c.never_safe += 1,
                    }
                }
                for v in &r.violations {
                    match v.class {
                        Some(k) => classes.entry(k).or_default().violations += 1,
                        None => unattributed += 1,
                    }
                }
                unattributed += r.more as u64;
                if r.passed() {
                    println!(
                        "seed {seed}: ok ({} faults, {took:.1} s, hash {:016x})",
                        r.plan.faults.len(),
                        r.state_hash
                    );
                } else {
                    failed += 1;
                    println!(
                        "seed {seed}: {} violation(s) ({took:.1} s)",
                        r.violations.len() + r.more
                    );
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
            }
            Err(_) => {
                failed += 1;
                unattributed += 1;
                println!(
                    "seed {seed}: PANIC (see above); plan:\n{}",
                    radiod::chaos::plan(seed, cfs).to_toml()
                );
            }
        }
    }
    println!(
        "\n{failed} of {} seed(s) failed; {:.1} s wall, {} Crazyflies per seed\n",
        args.seeds,
        wall.elapsed().as_secs_f64(),
        args.cfs
    );
    println!("| fault class | injected | violations | never safe | to safe p50 (ms) | to safe p99 (ms) |");
    println!("|---|---:|---:|---:|---:|---:|");
    for (k, c) in &mut classes {
        c.to_safe.sort();
        println!(
            "| {k} | {} | {} | {} | {} | {} |",
            c.injected,
            c.violations,
            c.never_safe,
            ms(quantile(&c.to_safe, 0.5)),
            ms(quantile(&c.to_safe, 0.99))
        );
    }
    if unattributed > 0 {
        println!("| (before any fault, or a panic) | – | {unattributed} | – | – | – |");
    }
    if failed > 0 {
        ExitCode::FAILURE
    } else {
        ExitCode::SUCCESS
    }
}
