//! A small fixed set of chaos seeds (`radiod::chaos`): the daemon over the simulated air under
//! random fault plans, in virtual time, with the safety invariants checked every 10 ms.
#![cfg(feature = "sim")]

use radiod::chaos::{run_seeds, SeedReport, Summary};

/// The seeds the README's test command runs (each a 30 s scenario in virtual time, about 4 s
/// of CPU in a debug build). Each was a failing seed once and holds what fixed it: 1 (a USB
/// pipe error mid-flight), 2 (mocap garbage in a landing: the firmware's fallback entered
/// 9 cm up under the hover command), 6 (an in-air reboot: no re-arm, the free fall excused), 7
/// and 8 (dongle unplugs, a return from the fallback, mocap garbage), 4 (the first to pass),
/// 3 (a 1.14 V battery sag in flight: 0.53 m/s at the floor until the firmware's thrust
/// scale went as 1/V below 3.2 V; its in-air reboot's free fall is excused) and 181 (a
/// neighbour landing after mocap garbage starved a flying vehicle's downlink on the shared
/// dongle, and its session restarted the link in flight), 827 (a mocap cut in a landing: the
/// fallback's hand-back left the vehicle hovering 11 cm over its floor setpoint, and the floor
/// timeout dropped it, 1.25 m/s), 99 (a 1.16 V sag: the full-speed landing ramp took the
/// vehicle to 0.50 m/s), and 221 and 806 (a client vanishing during a 2 s dongle unplug: the
/// reopen, the link-up news, the startup behind the queue the vehicles built up, then the
/// land, within the unplug's bound), and 924 (a 1.12 V sag inside a mocap cut: with the
/// fallback at its full descent rate the hover command was 90-95 % of full, nothing was left
/// to brake, 0.51 m/s at the floor; the fallback's rate now shrinks with the thrust margin).
const SEEDS: [u64; 13] = [1, 2, 3, 4, 6, 7, 8, 181, 827, 99, 221, 806, 924];

#[tokio::test(start_paused = true)]
async fn a_fixed_set_of_chaos_seeds_keeps_every_invariant() {
    let mut failures = Vec::new();
    for seed in SEEDS {
        let dir = tempfile::tempdir().expect("tempdir");
        let r = radiod::chaos::run_seed(seed, 2, dir.path()).await;
        assert!(!r.faults.is_empty(), "seed {seed} injected no fault");
        // The localization runs between the two vehicles, so the duplicate check sees real
        // packets: a run in which none flowed checks nothing.
        assert!(
            r.computation_routed > 0 && r.computation_matched > 0,
            "seed {seed}: no computation packet went through the duplicate check ({} routed, {} \
             matched)",
            r.computation_routed,
            r.computation_matched
        );
        if !r.passed() {
            let lines: Vec<String> = r.violations.iter().map(ToString::to_string).collect();
            failures.push(format!(
                "seed {seed}:\n  {}\n{}",
                lines.join("\n  "),
                r.plan.to_toml()
            ));
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

/// Where two runs of one seed first part: the first simulated second their worlds differ.
fn first_difference(a: &SeedReport, b: &SeedReport) -> String {
    match a
        .hash_trace
        .iter()
        .zip(&b.hash_trace)
        .position(|(x, y)| x != y)
    {
        Some(i) => format!("the worlds first differ at {} s", i + 1),
        None => "the worlds agree every second".to_owned(),
    }
}

/// Seed 4 passes and seed 5 fails (today), so both kinds of report are compared. With two
/// jobs the seeds run at once on two threads and seed 5 may finish first.
#[test]
fn the_same_seeds_give_the_same_reports_on_one_job_or_two() {
    let seeds = [4, 5];
    let run = |jobs| {
        let dir = tempfile::tempdir().expect("tempdir");
        let mut order = Vec::new();
        let reports = run_seeds(&seeds, 2, jobs, dir.path(), None, |r, _| order.push(r.seed));
        assert_eq!(order, seeds, "{jobs} job(s): reported out of order");
        reports
    };
    let one = run(1);
    let two = run(2);
    for (a, b) in one.iter().zip(&two) {
        assert_ne!(a.state_hash, 0, "seed {}: no world", a.seed);
        // The scenario is 30 s after the startup.
        assert!(
            a.hash_trace.len() >= 30,
            "seed {}: {:?}",
            a.seed,
            a.hash_trace
        );
        assert!(
            a == b,
            "seed {}: {}\n{a:#?}\n{b:#?}",
            a.seed,
            first_difference(a, b)
        );
    }
    assert_eq!(Summary::of(&one), Summary::of(&two));
}
