//! The thesis's localization experiment (chapter 8.5) in virtual time, written out as CSVs for
//! `scripts/plot-localization.py` and the tables of `docs/localization.md`.
//!
//! ```text
//! cargo run -p radiod --example localization -- target/localization
//! python3 scripts/plot-localization.py target/localization docs/img
//! cargo run -p radiod --example localization -- target/localization static-exact static-exact-f16
//! ```
//! (names after the directory run only those scenarios). Besides the named list, any name of
//! the form `<static|flight>-bias-shared-g<gain>[-hold<s>][-v<speed>][-e<residual>][-seed<n>]`
//! runs that test (+0.3 m bias, 0.1 m noise) with that shared-bias gain, hold and gate
//! (`docs/localization.md`, "A gate on the bias"), and `<static|flight>-bias-default[-seed<n>]`
//! with the setting a lab gets when it names only the mode (`radiod::config::BiasSetting`);
//! `-rangebias<m>` after either sets the sensor's bias instead of 0.3 m.
//!
//! Each scenario writes `<dir>/<name>.csv` (one row per agent per 10 ms: `t_s, agent, x_hat,
//! y_hat, z_hat, range, x, y, z, error`, NED metres; in the shared-bias scenarios `range` is the
//! agent's bias estimate) and one line of `<dir>/summary.csv`. After `static-bias` and
//! `flight-bias`, the centralised R-LS baseline (`sysid::rangels`) on that run's samples (every
//! agent's range with its true position, every 10 ms) goes to `<dir>/rls.csv`, without and
//! with a shared bias in the model.

use std::fmt::Write as _;
use std::io::Write as _;
use std::path::PathBuf;
use std::time::Duration;

use crtp::thesis::{BiasMode, StateEncoding};
use radiod::network::localization::{run, ExperimentConfig, ExperimentResult, Flight};
use radiod::network::{PartitionSpec, Topology};

fn secs(s: u64) -> Duration {
    Duration::from_secs(s)
}

/// The flight test: 30 s, the agents hovering 1 m up from 5 s, agent 0 climbing 0.5 m at 10 s.
fn flight(mut c: ExperimentConfig) -> ExperimentConfig {
    c.duration = secs(30);
    c.flight = Some(Flight {
        height_m: 1.0,
        settle: secs(5),
        climber: 0,
        climb_at: secs(10),
        climb_m: 0.5,
    });
    c
}

fn scenarios() -> Vec<(String, ExperimentConfig)> {
    let exact = ExperimentConfig::static_exact(secs(20));
    let biased = {
        let mut c = exact.clone();
        c.uwb.bias_m = 0.3;
        c.uwb.noise_std_m = 0.1;
        c
    };
    let unbiased_noisy = {
        let mut c = biased.clone();
        c.uwb.bias_m = 0.0;
        c
    };
    let topo = |t: Topology| {
        let mut c = exact.clone();
        c.topology = t;
        c
    };
    let lossy = {
        let mut c = exact.clone();
        c.link = Some(netemu::LinkModel {
            delay: Duration::from_millis(50),
            loss: netemu::Loss::Bernoulli(0.1),
            ..netemu::LinkModel::default()
        });
        c
    };
    let partition = {
        let mut c = exact.clone();
        c.partition = Some(PartitionSpec {
            agents: [netemu::AgentId(0), netemu::AgentId(1)].into(),
            start_after: secs(2),
            duration: secs(4),
        });
        c
    };
    let encoded = |mut c: ExperimentConfig, e: StateEncoding| {
        c.encoding = e;
        c
    };
    let i16 = StateEncoding::I16 { scale_exp: -12 };
    let estimating = |mut c: ExperimentConfig, mode: BiasMode, gain: f32| {
        c.bias_mode = mode;
        c.bias_gain = gain;
        c
    };
    let mut v: Vec<(&str, ExperimentConfig)> = vec![
        ("static-exact", exact.clone()),
        (
            "static-exact-f16",
            encoded(exact.clone(), StateEncoding::F16),
        ),
        ("static-exact-i16", encoded(exact.clone(), i16)),
        (
            "static-bias-f16",
            encoded(biased.clone(), StateEncoding::F16),
        ),
        ("static-bias-i16", encoded(biased.clone(), i16)),
        ("static-bias", biased.clone()),
        ("static-nobias", unbiased_noisy.clone()),
        ("flight-exact", flight(exact.clone())),
        (
            "static-bias-own",
            estimating(biased.clone(), BiasMode::Own, 0.1),
        ),
        (
            "static-bias-shared",
            estimating(biased.clone(), BiasMode::Shared, 0.1),
        ),
        ("flight-bias", flight(biased.clone())),
        (
            "flight-bias-own",
            estimating(flight(biased.clone()), BiasMode::Own, 0.1),
        ),
        (
            "flight-bias-shared",
            estimating(flight(biased.clone()), BiasMode::Shared, 0.1),
        ),
        ("flight-nobias", flight(unbiased_noisy)),
        ("topology-ring", topo(Topology::Ring)),
        ("topology-line", topo(Topology::Line)),
        ("topology-star", topo(Topology::Star { hub: None })),
        ("topology-complete", topo(Topology::Complete)),
        ("link-50ms-10pct", lossy),
        ("partition-heals", partition),
    ];
    let mut v: Vec<(String, ExperimentConfig)> =
        v.drain(..).map(|(n, c)| (n.to_owned(), c)).collect();
    // The bias gain against the target: the shared mode at other gains than 0.1.
    for gain in [0.03f32, 0.05, 0.3, 1.0] {
        for (test, base) in [
            ("static", biased.clone()),
            ("flight", flight(biased.clone())),
        ] {
            v.push((
                format!("{test}-bias-shared-g{gain}"),
                estimating(base, BiasMode::Shared, gain),
            ));
        }
    }
    // The gain schedule: the bias held at 0 for a while, then a larger gain.
    for gain in [0.1f32, 0.2, 0.3, 1.0] {
        for hold_s in [3.0f32, 6.0, 10.0, 12.0, 15.0] {
            for (test, base) in [
                ("static", biased.clone()),
                ("flight", flight(biased.clone())),
            ] {
                let mut c = estimating(base, BiasMode::Shared, gain);
                c.bias_hold_s = hold_s;
                v.push((format!("{test}-bias-shared-g{gain}-hold{hold_s}"), c));
            }
        }
    }
    v
}

/// A scenario by its name alone, as the module doc gives the forms.
fn parse_named(name: &str) -> Option<ExperimentConfig> {
    let (test, rest) = name.split_once("-bias-")?;
    let mut c = ExperimentConfig::static_exact(secs(20));
    c.uwb.bias_m = 0.3;
    c.uwb.noise_std_m = 0.1;
    match test {
        "static" => {}
        "flight" => c = flight(c),
        _ => return None,
    }
    let mut parts = rest.split('-');
    match parts.next()? {
        "default" => {
            let d = radiod::config::BiasSetting::new(BiasMode::Shared, Default::default()).ok()?;
            c.bias_mode = d.mode;
            c.bias_gain = d.gain;
            c.bias_hold_s = d.hold_s;
            c.bias_gate = d.gate;
        }
        "shared" => c.bias_mode = BiasMode::Shared,
        _ => return None,
    }
    for p in parts {
        if let Some(v) = p.strip_prefix("seed") {
            c.seed = v.parse().ok()?;
        } else if let Some(v) = p.strip_prefix("rangebias") {
            c.uwb.bias_m = v.parse().ok()?;
        } else if c.bias_mode == BiasMode::Shared && c.bias_gain == 0.0 {
            c.bias_gain = p.strip_prefix('g')?.parse().ok()?;
        } else if let Some(v) = p.strip_prefix("hold") {
            c.bias_hold_s = v.parse().ok()?;
        } else if let Some(v) = p.strip_prefix('v') {
            c.bias_gate.speed_m_s = v.parse().ok()?;
        } else if let Some(v) = p.strip_prefix('e') {
            c.bias_gate.residual_m = v.parse().ok()?;
        } else {
            return None;
        }
    }
    Some(c)
}

fn opt_s(d: Option<Duration>) -> String {
    d.map_or_else(|| "never".to_owned(), |d| format!("{:.2}", d.as_secs_f64()))
}

fn write_run(dir: &std::path::Path, name: &str, r: &ExperimentResult) -> std::io::Result<()> {
    let mut out = String::from("t_s,agent,x_hat,y_hat,z_hat,range,x,y,z,error\n");
    for s in &r.samples {
        let e = s
            .estimate_ned_m
            .iter()
            .zip(r.target_ned_m)
            .map(|(a, b)| (a - b) * (a - b))
            .sum::<f64>()
            .sqrt();
        let [xh, yh, zh] = s.estimate_ned_m;
        let [x, y, z] = s.position_ned_m;
        let _ = writeln!(
            out,
            "{:.3},{},{xh:.5},{yh:.5},{zh:.5},{:.5},{x:.5},{y:.5},{z:.5},{e:.5}",
            s.t.as_secs_f64(),
            s.agent,
            s.range_m
        );
    }
    std::fs::write(dir.join(format!("{name}.csv")), out)
}

/// R-LS on every sample of a run: (true position, range) pairs.
fn rls(
    out: &mut std::fs::File,
    name: &str,
    r: &ExperimentResult,
) -> Result<(), Box<dyn std::error::Error>> {
    use sysid::rangels::{fit, BiasModel, RangeSample};
    let samples: Vec<RangeSample> = r
        .samples
        .iter()
        .map(|s| RangeSample {
            sensor_m: s.position_ned_m,
            range_m: s.range_m,
        })
        .collect();
    for (model, label) in [(BiasModel::None, "none"), (BiasModel::Shared, "shared")] {
        let f = fit(&samples, model)?;
        let e = f
            .position_m
            .iter()
            .zip(r.target_ned_m)
            .map(|(a, b)| (a - b) * (a - b))
            .sum::<f64>()
            .sqrt();
        let [x, y, z] = f.position_m;
        let line = format!(
            "{name},{label},{},{x:.4},{y:.4},{z:.4},{:.4},{e:.4},{:.4},{:.2e}",
            samples.len(),
            f.bias_m,
            f.rms_residual_m,
            f.conditioning
        );
        println!("rls {line}");
        writeln!(out, "{line}")?;
    }
    Ok(())
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let dir = PathBuf::from(
        std::env::args()
            .nth(1)
            .unwrap_or_else(|| "target/localization".to_owned()),
    );
    std::fs::create_dir_all(&dir)?;
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_time()
        .start_paused(true)
        .build()?;
    let mut summary = std::fs::File::create(dir.join("summary.csv"))?;
    writeln!(
        summary,
        "scenario,range_bias_m,range_noise_m,time_to_2cm_s,time_to_10cm_s,consensus_2cm_s,consensus_10cm_s,final_error_worst_m,final_error_mean_m,delivered,dropped_loss,dropped_partition,p99_added_latency_ms"
    )?;
    let mut rls_out = std::fs::File::create(dir.join("rls.csv"))?;
    writeln!(
        rls_out,
        "scenario,bias_model,ranges,x,y,z,bias_m,error_m,rms_residual_m,conditioning"
    )?;
    let only: Vec<String> = std::env::args().skip(2).collect();
    let mut runs: Vec<(String, ExperimentConfig)> = scenarios()
        .into_iter()
        .filter(|(n, _)| only.is_empty() || only.contains(n))
        .collect();
    for n in &only {
        if !runs.iter().any(|(r, _)| r == n) {
            let cfg = parse_named(n).ok_or_else(|| format!("no scenario named {n}"))?;
            runs.push((n.clone(), cfg));
        }
    }
    for (name, cfg) in runs {
        let name = name.as_str();
        let r = rt.block_on(run(&cfg))?;
        write_run(&dir, name, &r)?;
        let mean = r.final_error_m.values().sum::<f64>() / r.final_error_m.len().max(1) as f64;
        let sum = |f: fn(&radiod::network::EdgeReport) -> u64| -> u64 {
            r.network.edges.iter().map(f).sum()
        };
        let p99 = r
            .network
            .added_latency
            .p99()
            .map_or(0.0, |d| d.as_secs_f64() * 1e3);
        let line = format!(
            "{name},{:.2},{:.2},{},{},{},{},{:.4},{:.4},{},{},{},{p99:.2}",
            cfg.uwb.bias_m,
            cfg.uwb.noise_std_m,
            opt_s(r.time_to_target_within(cfg.agents, 0.02)),
            opt_s(r.time_to_target_within(cfg.agents, 0.10)),
            opt_s(r.time_to_consensus_within(cfg.agents, 0.02)),
            opt_s(r.time_to_consensus_within(cfg.agents, 0.10)),
            r.worst_final_error_m(),
            mean,
            sum(|e| e.delivered),
            sum(|e| e.dropped_loss),
            sum(|e| e.dropped_partition),
        );
        println!("{line}");
        writeln!(summary, "{line}")?;
        if name == "static-bias" || name == "flight-bias" {
            rls(&mut rls_out, name, &r)?;
        }
        if cfg.bias_mode == BiasMode::Shared {
            // The last field is each agent's bias estimate here: its last value.
            let mut last = std::collections::BTreeMap::new();
            for s in &r.samples {
                last.insert(s.agent, s.range_m);
            }
            println!("  {name}: final bias estimates {last:?}");
        }
    }
    Ok(())
}
