//! The thesis's distributed localization end to end through the daemon: `Daemon::start` on
//! `Config::sim(4)` (four simulated Crazyflies with the C core, agents 0–3 on the ring of eq
//! 8.11, h = 0.01 at 100 Hz, configured by the sessions at connect), each ranging to a target
//! through the sim's UWB model with exact ranges (bias and noise off), their port 11 channel 1
//! packets routed by the daemon's netemu network. The four must converge to within 2 cm of
//! the target in under 10 s of simulated time.
// They run the daemon over the in-process simulated air.
#![cfg(feature = "sim")]

#[path = "common/settle.rs"]
mod settle;

use std::collections::BTreeMap;
use std::time::Duration;

use radiod::config::{
    ComputationConfig, ComputationKind, Config, EncodingKind, LocalizationParams, LogBlock,
    Topology,
};
use radiod::daemon::{Daemon, DaemonOptions};
use radiod::fleet::SessionState;
use radiod::network::localization::{run, ExperimentConfig};
use radiod::radio::sim::SimDongle;
use settle::Settle;
use sim::{UwbConfig, Vec3};
use tokio::sync::broadcast::error::TryRecvError;
use tokio_util::sync::CancellationToken;

const TARGET: [f64; 3] = [0.3, 0.6, 0.0];

/// Starts the daemon on `config` with exact UWB ranges to `target` (NED, m), agents on the floor
/// on a 1 m grid, on simulated Crazyradio(s) of `dongle`, the tags ranging in turn.
async fn start(config: Config, target: [f64; 3], dongle: SimDongle) -> (Daemon, tempfile::TempDir) {
    start_biased(config, target, dongle, 0.0).await
}

/// [`start`] with a constant `bias_m` on every range (still no noise).
async fn start_biased(
    config: Config,
    target: [f64; 3],
    dongle: SimDongle,
    bias_m: f64,
) -> (Daemon, tempfile::TempDir) {
    let dir = tempfile::tempdir().unwrap();
    let mut config = config;
    config.daemon.recording_dir = dir.path().join("rec");
    config.daemon.toc_cache_dir = Some(dir.path().join("toc"));
    config.validate().unwrap();
    let mut options = DaemonOptions::default();
    options.sim.dongle = dongle;
    options.sim.world.grid_spacing_m = 1.0;
    // One 4 ms TDMA slot per tag (at least four, as the thesis had): 62.5 Hz each for four,
    // 20.8 Hz each for twelve.
    let uwb = UwbConfig::default();
    let tags = config.agents().len().max(4) as f64;
    options.sim.world.uwb = Some(UwbConfig {
        bias_m,
        noise_std_m: 0.0,
        target_position_ned_m: Vec3::new(target[0], target[1], target[2]),
        rate_hz: 1e9 / (tags * uwb.tdma_slot_ns as f64),
        ..uwb
    });
    let d = Daemon::start(config, options, CancellationToken::new())
        .await
        .unwrap();
    (d, dir)
}

/// Watches the network's trace until every one of `agents` has been within 2 cm of `target`
/// for 2 s; returns how long after all were first heard that began. Fails after `limit`.
async fn converge(d: &Daemon, agents: usize, target: [f64; 3], limit: Duration) -> Duration {
    let mut trace = d.network().subscribe();
    let states = d.wait_started(Duration::from_secs(60)).await;
    assert!(
        states.values().all(|s| *s == SessionState::Ready),
        "{states:?}"
    );
    // Each session enables the computation at the end of its startup; the clock starts when
    // every agent is heard from.
    let mut latest: BTreeMap<u8, [f64; 3]> = BTreeMap::new();
    let mut settle = Settle::new(agents, target);
    let start = tokio::time::Instant::now();
    let mut tick = tokio::time::interval(Duration::from_millis(10));
    let deadline = tokio::time::Instant::now() + limit + Duration::from_secs(30);
    loop {
        tick.tick().await;
        let now = tokio::time::Instant::now();
        assert!(now < deadline, "never settled: {latest:?}");
        loop {
            match trace.try_recv() {
                Ok(p) => {
                    if let Some(l) = p.packet.localization {
                        latest.insert(l.src_agent, [l.x_hat_m, l.y_hat_m, l.z_hat_m]);
                    }
                }
                Err(TryRecvError::Lagged(_)) => continue,
                Err(_) => break,
            }
        }
        let at = now - start;
        // Within 2 cm for 2 s counts as converged.
        if let Some(took) = settle.observe(at, &latest) {
            return took;
        }
        assert!(
            settle.since_heard(at) < limit + Duration::from_secs(4),
            "not within 2 cm: {latest:?}"
        );
    }
}

#[tokio::test(start_paused = true)]
async fn four_agents_through_the_daemon_find_the_target_within_2_cm_in_10_s() {
    let (d, _dir) = start(Config::sim(4), TARGET, SimDongle::Pa).await;
    let took = converge(&d, 4, TARGET, Duration::from_secs(10)).await;
    println!("through the daemon: all four within 2 cm {took:?} after all were heard");
    assert!(
        took < Duration::from_secs(10),
        "within 2 cm only after {took:?}"
    );

    // The packets went through the network along the ring, and nothing was lost there.
    let s = d.network().stats().await.unwrap();
    assert_eq!(s.edges.len(), 8, "{:?}", s.edges);
    for e in &s.edges {
        assert!(e.delivered > 100, "{e:?}");
        assert_eq!(e.dropped_unreachable + e.dropped_queue, 0, "{e:?}");
    }
    assert_eq!(s.input_dropped, 0);
    assert_eq!(s.router.unaccounted(), 0);
    d.stop().await;
}

/// What a lab does with the bias estimation: the config's `computation.bias_mode = "shared"`
/// with `bias_gain = 0.3` (faster than the default 0.15 on this static layout without noise;
/// the hold and the gate are left at their defaults, none and the residual's at 0.4 m) on four
/// agents through the daemon, every range
/// +0.3 m long, and each vehicle's `comp.bias` read over the log path (a 10 Hz log block, as
/// telemetry, the recorder and cfclient see it). Every agent's estimate must come within 2 cm
/// of the injected 0.3 m and stay there for 1 s, within 25 s of simulated time; with the mode
/// off `comp.bias` stays 0, so the check fails when the config's setting is not written.
#[tokio::test(start_paused = true)]
async fn the_bias_estimate_read_over_the_log_path_finds_the_injected_bias() {
    let mut config = Config::sim(4);
    for cf in &mut config.crazyflies {
        cf.computation.bias_mode = crtp::thesis::BiasMode::Shared;
        cf.computation.bias_gain = Some(0.3);
        cf.log.push(LogBlock {
            name: "bias".into(),
            period_ms: 100,
            variables: vec!["comp.bias".into()],
        });
    }
    let (d, _dir) = start_biased(config, TARGET, SimDongle::Pa, 0.3).await;
    let states = d.wait_started(Duration::from_secs(60)).await;
    assert!(
        states.values().all(|s| *s == SessionState::Ready),
        "{states:?}"
    );
    let mut events: Vec<_> = ["cf1", "cf2", "cf3", "cf4"]
        .iter()
        .map(|n| d.session(n).unwrap().subscribe())
        .collect();
    let start = tokio::time::Instant::now();
    let mut latest = [f64::NAN; 4];
    let mut within_since = None;
    loop {
        tokio::time::sleep(Duration::from_millis(100)).await;
        for (i, rx) in events.iter_mut().enumerate() {
            loop {
                match rx.try_recv() {
                    Ok(radiod::fleet::CfEvent::Log { block, values, .. }) if block == "bias" => {
                        if let Some((_, v)) = values.iter().find(|(n, _)| n == "comp.bias") {
                            latest[i] = *v;
                        }
                    }
                    Ok(_) | Err(TryRecvError::Lagged(_)) => {}
                    Err(_) => break,
                }
            }
        }
        let now = tokio::time::Instant::now();
        let near = latest.iter().all(|b| (b - 0.3).abs() <= 0.02);
        match (near, within_since) {
            (true, None) => within_since = Some(now),
            (false, _) => within_since = None,
            _ => {}
        }
        if within_since.is_some_and(|w| now - w >= Duration::from_secs(1)) {
            break;
        }
        assert!(
            now - start < Duration::from_secs(25),
            "comp.bias not within 2 cm of 0.3 m: {latest:?}"
        );
    }
    println!(
        "comp.bias over the log path: within 2 cm of 0.3 m after {:?}: {latest:?}",
        within_since.unwrap() - start
    );
    d.stop().await;
}

/// Issue 15's end-to-end load: twelve agents on one simulated Crazyradio 2.0 (inline), the
/// localization at 100 Hz in float16 (both ring neighbours' states in one packet), positions
/// at 100 Hz and a 10 Hz log block each, on `topology`.
fn twelve_on_one_radio(topology: Topology, k: Option<usize>) -> Config {
    let mut c = Config::sim(12);
    c.radios.truncate(1);
    for (i, cf) in c.crazyflies.iter_mut().enumerate() {
        let agent = u8::try_from(i).unwrap();
        cf.radio = Some(c.radios[0].name.clone());
        cf.agent = Some(agent);
        cf.computation = ComputationConfig {
            kind: ComputationKind::Localization,
            localization: Some(LocalizationParams {
                tdma_slot: Some(agent),
                ..LocalizationParams::default()
            }),
            encoding: EncodingKind::F16,
            ..ComputationConfig::default()
        };
        cf.log.retain(|b| b.name == "state");
        cf.log[0].period_ms = 100;
    }
    c.network.topology = Some(topology);
    c.network.k = k;
    c
}

/// The target of the twelve-agent runs: inside their 3 × 4 m grid, on no agent's row or column.
const TARGET_12: [f64; 3] = [1.3, 1.6, 0.0];

async fn twelve_agents_converge(topology: Topology, k: Option<usize>, edges: usize) {
    let (d, _dir) = start(
        twelve_on_one_radio(topology, k),
        TARGET_12,
        SimDongle::Cr2Inline,
    )
    .await;
    let took = converge(&d, 12, TARGET_12, Duration::from_secs(40)).await;
    println!(
        "twelve agents on one Crazyradio 2.0, {topology:?}: within 2 cm {took:?} after all \
         were heard"
    );
    assert!(
        took < Duration::from_secs(40),
        "within 2 cm only after {took:?}"
    );
    let s = d.network().stats().await.unwrap();
    assert_eq!(s.edges.len(), edges, "{:?}", s.edges);
    for e in &s.edges {
        assert!(e.delivered > 100, "{e:?}");
        assert_eq!(e.dropped_unreachable + e.dropped_queue, 0, "{e:?}");
    }
    assert_eq!(s.router.unaccounted(), 0);
    d.stop().await;
}

#[tokio::test(start_paused = true)]
async fn twelve_agents_on_one_crazyradio_2_0_converge_on_a_ring() {
    twelve_agents_converge(Topology::Ring, None, 24).await;
}

#[tokio::test(start_paused = true)]
async fn twelve_agents_on_one_crazyradio_2_0_converge_on_three_nearest() {
    // Each agent's three nearest on the 3 × 4 grid, both ways: 42 directed edges.
    twelve_agents_converge(Topology::Knn, Some(3), 42).await;
}

/// The same check on the experiment harness that makes docs/localization.md's figures (the
/// simulated fleet and the network without sessions, configured over the radio directly).
#[tokio::test(start_paused = true)]
async fn the_experiment_harness_converges_within_2_cm_in_10_s() {
    let cfg = ExperimentConfig::static_exact(Duration::from_secs(12));
    let r = run(&cfg).await.unwrap();
    let t = r
        .time_to_target
        .unwrap_or_else(|| panic!("never within 2 cm: final errors {:?}", r.final_error_m));
    assert!(t < Duration::from_secs(10), "within 2 cm only after {t:?}");
    assert!(r.worst_final_error_m() < 0.02, "{:?}", r.final_error_m);
    assert_eq!(r.network.edges.len(), 8);
    assert!(r
        .network
        .edges
        .iter()
        .all(|e| e.delivered > 0 && e.dropped_unreachable == 0));
    assert_eq!(r.network.router.unaccounted(), 0);
}

/// Issue 18's targets for the on-board bias estimation (docs/localization.md, "A gate on the
/// bias"), with the setting a lab gets when it names only the shared mode: the flight test with
/// a +0.3 m bias and 0.1 m noise on every range ends within 10 cm of the target (without the
/// estimation 0.28 m; 6 cm at seed 1), and the static test in the same run of the test ends
/// within 5 cm (0.68 m without; 3.4 cm at seed 1, against 3.2 cm with the bias ungated from
/// the start, which the flight test cannot take).
#[tokio::test(start_paused = true)]
async fn the_default_shared_bias_estimate_meets_both_targets() {
    let setting = radiod::config::BiasSetting::new(
        crtp::thesis::BiasMode::Shared,
        radiod::config::BiasRequest::default(),
    )
    .expect("the default setting");
    let mut cfg = ExperimentConfig::static_exact(Duration::from_secs(30));
    cfg.uwb.bias_m = 0.3;
    cfg.uwb.noise_std_m = 0.1;
    cfg.bias_mode = setting.mode;
    cfg.bias_gain = setting.gain;
    cfg.bias_hold_s = setting.hold_s;
    cfg.bias_gate = setting.gate;
    let mut flight = cfg.clone();
    flight.flight = Some(radiod::network::localization::Flight {
        height_m: 1.0,
        settle: Duration::from_secs(5),
        climber: 0,
        climb_at: Duration::from_secs(10),
        climb_m: 0.5,
    });
    let r = run(&flight).await.unwrap();
    assert!(
        r.worst_final_error_m() < 0.10,
        "flight: {:?}",
        r.final_error_m
    );
    // The last field of each state is the agent's bias estimate in this mode.
    let last = r.samples.iter().rev().take(4);
    for s in last {
        assert!((s.range_m - 0.3).abs() < 0.1, "{s:?}");
    }
    let mut fixed = cfg;
    fixed.duration = Duration::from_secs(20);
    let r = run(&fixed).await.unwrap();
    assert!(
        r.worst_final_error_m() < 0.05,
        "static: {:?}",
        r.final_error_m
    );
    for s in r.samples.iter().rev().take(4) {
        assert!((s.range_m - 0.3).abs() < 0.05, "{s:?}");
    }
}
