//! The thesis's distributed localization (eq 8.9, the ring of eq 8.11, h = 0.01 at 100 Hz)
//! through radiod and netemu: four simulated agents with the C core, ranging to a target
//! through the sim's UWB model with exact ranges, converge within 2 cm in under 10 s of
//! simulated time.
#![cfg(feature = "sim")]

use std::time::Duration;

use radiod::network::localization::{run, ExperimentConfig};

#[tokio::test(start_paused = true)]
async fn four_agents_on_the_ring_find_the_target_within_2_cm_in_10_s() {
    let cfg = ExperimentConfig::static_exact(Duration::from_secs(12));
    let r = run(&cfg).await.unwrap();
    let t = r
        .time_to_target
        .unwrap_or_else(|| panic!("never within 2 cm: final errors {:?}", r.final_error_m));
    assert!(
        t < Duration::from_secs(10),
        "within 2 cm of the target only after {t:?}"
    );
    assert!(r.worst_final_error_m() < 0.02, "{:?}", r.final_error_m);
    // Every agent was heard by its two ring neighbours, through the network.
    assert_eq!(r.network.edges.len(), 8);
    assert!(r
        .network
        .edges
        .iter()
        .all(|e| e.delivered > 0 && e.dropped_unreachable == 0));
    assert_eq!(r.network.router.unaccounted(), 0);
}
