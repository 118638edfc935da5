//! The thesis's setup end to end: the 4-agent ring of figure 4.1 / eq. 8.11, and a consensus
//! iteration `x ← x − h·L·x` computed by agents that only know what the router delivers.

use netemu::{AgentId, Edge, Graph, LinkModel, Router, RouterConfig};
use std::collections::BTreeMap;
use std::time::Duration;

const FIGURE_4_1: &str = "\
Edge from 1 to 2 added
Edge from 1 to 4 added
Edge from 2 to 1 added
Edge from 2 to 3 added
Edge from 3 to 2 added
Edge from 3 to 4 added
Edge from 4 to 1 added
Edge from 4 to 3 added
Network adjacency matrix
 0 1 0 1
 1 0 1 0
 0 1 0 1
 1 0 1 0
";

#[derive(Clone, Copy, Debug, PartialEq)]
struct State {
    x: f64,
}

/// One agent's view: its own value and the latest value heard from each in-neighbour.
fn consensus(r: &mut Router<State>, steps: usize, dt: Duration) -> Vec<f64> {
    let ids: Vec<AgentId> = r.agents().collect();
    let mut x: BTreeMap<AgentId, f64> = ids
        .iter()
        .enumerate()
        .map(|(i, a)| (*a, [1.0, 5.0, -2.0, 8.0][i % 4]))
        .collect();
    let mut heard: BTreeMap<(AgentId, AgentId), f64> = BTreeMap::new();
    let graph = r.graph();
    let h = 0.1;
    let mut now = Duration::ZERO;
    for _ in 0..steps {
        for a in &ids {
            r.handle_packet(now, *a, State { x: x[a] }).unwrap();
        }
        now += dt;
        for a in &ids {
            while let Some(d) = r.poll_delivery(now, *a).unwrap() {
                heard.insert((*a, d.from), d.payload.x);
            }
        }
        // e_iᵀ L x over what agent i has heard (its in-neighbours; the ring is symmetric).
        let next: BTreeMap<AgentId, f64> = ids
            .iter()
            .map(|a| {
                let nbrs: Vec<AgentId> = graph
                    .agents()
                    .filter(|b| graph.contains_edge(Edge { src: *b, dst: *a }))
                    .collect();
                let lx: f64 = nbrs
                    .iter()
                    .map(|b| x[a] - heard.get(&(*a, *b)).copied().unwrap_or(x[a]))
                    .sum();
                (*a, x[a] - h * lx)
            })
            .collect();
        x = next;
    }
    x.values().copied().collect()
}

#[test]
fn figure_4_1_round_trip_and_eq_8_11() {
    let ring = Graph::ring(&AgentId::range(1, 4)).unwrap();
    assert_eq!(ring.startup_log(), FIGURE_4_1);
    let matrix: String = FIGURE_4_1
        .lines()
        .skip(9)
        .map(|l| format!("{l}\n"))
        .collect();
    assert_eq!(Graph::parse_adjacency(&matrix, 1).unwrap(), ring);
    let edges: String = FIGURE_4_1
        .lines()
        .take(8)
        .map(|l| {
            let w: Vec<&str> = l.split_whitespace().collect();
            format!("{}->{}\n", w[2], w[4])
        })
        .collect();
    assert_eq!(Graph::parse_edge_list(&edges).unwrap(), ring);
    assert_eq!(
        ring.laplacian(),
        vec![
            vec![2, -1, 0, -1],
            vec![-1, 2, -1, 0],
            vec![0, -1, 2, -1],
            vec![-1, 0, -1, 2]
        ]
    );
    let r: Router<State> = Router::with_graph(RouterConfig::default(), &ring).unwrap();
    assert_eq!(r.graph().laplacian(), ring.laplacian());
}

#[test]
fn consensus_over_ideal_ring_matches_the_matrix_iteration() {
    let ring = Graph::ring(&AgentId::range(1, 4)).unwrap();
    let mut r = Router::with_graph(RouterConfig::default(), &ring).unwrap();
    let via_router = consensus(&mut r, 200, Duration::from_millis(10));
    // The same iteration with L directly.
    let l = ring.laplacian();
    let mut x = vec![1.0, 5.0, -2.0, 8.0];
    for _ in 0..200 {
        let lx: Vec<f64> = l
            .iter()
            .map(|row| row.iter().zip(&x).map(|(lij, xj)| *lij as f64 * xj).sum())
            .collect();
        x = x.iter().zip(&lx).map(|(xi, v)| xi - 0.1 * v).collect();
    }
    for (a, b) in via_router.iter().zip(&x) {
        assert!((a - b).abs() < 1e-9, "{a} vs {b}");
        assert!((a - 3.0).abs() < 1e-6, "converges to the mean, got {a}");
    }
    let s = r.stats();
    assert_eq!((s.sent, s.delivered, s.unaccounted()), (1600, 1600, 0));
}

#[test]
fn consensus_survives_a_lossy_delayed_network() {
    let ring = Graph::ring(&AgentId::range(1, 4)).unwrap();
    let mut r = Router::with_graph(
        RouterConfig {
            seed: 2017,
            ..RouterConfig::default()
        },
        &ring,
    )
    .unwrap();
    for e in ring.edges() {
        let m = LinkModel {
            delay: Duration::from_millis(15),
            jitter: Duration::from_millis(10),
            ..LinkModel::lossy(0.2)
        };
        r.set_link(e, Some(m)).unwrap();
    }
    let x = consensus(&mut r, 400, Duration::from_millis(10));
    let spread =
        x.iter().cloned().fold(f64::MIN, f64::max) - x.iter().cloned().fold(f64::MAX, f64::min);
    assert!(spread < 1e-3, "agents still disagree by {spread}: {x:?}");
    let s = r.stats();
    assert!(s.dropped_model > 0);
    assert_eq!(s.unaccounted(), 0);
}
