//! Loads the thesis's 4-agent ring, prints the startup block of figure 4.1, sends traffic over a
//! lossy, jittery network for ten simulated seconds, and prints what the router counted.
//!
//!     cargo run -p netemu --example ring_report [SEED]

use netemu::{AgentId, Graph, LinkModel, Router, RouterConfig};
use std::time::Duration;

fn main() -> Result<(), netemu::Error> {
    let seed = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(2017);
    let ring = Graph::ring(&AgentId::range(1, 4))?;
    print!("{}", ring.startup_log());
    println!("Laplacian (D_out - A): {:?}", ring.laplacian());

    let mut r: Router<[u8; 30]> = Router::with_graph(
        RouterConfig {
            seed,
            ..RouterConfig::default()
        },
        &ring,
    )?;
    for e in ring.edges() {
        let model = LinkModel {
            delay: Duration::from_millis(8),
            jitter: Duration::from_millis(4),
            duplicate: 0.01,
            ..LinkModel::lossy(0.05)
        };
        r.set_link(e, Some(model))?;
    }

    // Each agent computes at 100 Hz (the thesis logs computation every 0.01 s) and polls its
    // FIFO once per radio cycle.
    let step = Duration::from_millis(10);
    let mut now = Duration::ZERO;
    while now < Duration::from_secs(10) {
        for a in r.agents().collect::<Vec<_>>() {
            r.handle_packet(now, a, [a.0 as u8; 30])?;
            while r.poll_delivery(now, a)?.is_some() {}
        }
        now += step;
    }

    println!("\nseed {seed}: {:?}", r.stats());
    for (e, s) in r.all_edge_stats() {
        println!(
            "edge {e}: sent {} delivered {} lost {} dup {} latency min {:?} mean {:?} p99 <= {:?} max {:?}",
            s.sent,
            s.delivered,
            s.dropped_model,
            s.duplicated,
            s.latency.min().unwrap_or_default(),
            s.latency.mean().unwrap_or_default(),
            s.latency.p99().unwrap_or_default(),
            s.latency.max().unwrap_or_default(),
        );
    }
    Ok(())
}
