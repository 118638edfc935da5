//! A small fixed set of chaos seeds (`radiod::chaos`): the daemon over the simulated air under
//! random fault plans, in virtual time, with the safety invariants checked every 10 ms.
#![cfg(feature = "sim")]

#[tokio::test(start_paused = true)]
#[ignore = "not verified yet: no chaos seed has finished a run; see issue 14"]
async fn a_fixed_set_of_chaos_seeds_keeps_every_invariant() {
    let mut failures = Vec::new();
    for seed in 1..=3 {
        let dir = tempfile::tempdir().expect("tempdir");
        let r = radiod::chaos::run_seed(seed, 2, dir.path()).await;
        if !r.passed() {
            failures.push(format!(
                "seed {seed}: {:?}\n{}",
                r.violations,
                r.plan.to_toml()
            ));
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}
