use super::*;
use std::path::PathBuf;
use std::time::Duration;

fn examples_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../examples")
}

fn load(text: &str) -> Result<Config, ConfigError> {
    Config::from_str_with_origin(text, "t.toml")
}

/// The error `text` produces, as displayed.
fn err(text: &str) -> String {
    load(text)
        .expect_err("config should be rejected")
        .to_string()
}

/// One simulated radio and a Crazyflie on it, with extra lines appended to the Crazyflie.
fn one_cf(extra: &str) -> String {
    format!(
        "[[radio]]\nname = \"s\"\nkind = \"sim\"\n\n[[crazyflie]]\nname = \"cf1\"\nuri = \"sim://1\"\n{extra}"
    )
}

// ---------------------------------------------------------------- examples

#[test]
fn every_example_loads_and_validates() {
    let mut n = 0;
    for entry in std::fs::read_dir(examples_dir()).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_some_and(|e| e == "toml") {
            Config::load(&path).unwrap_or_else(|e| panic!("{e}"));
            n += 1;
        }
    }
    assert!(n >= 2, "expected sim.toml and lab.toml, found {n} examples");
}

#[test]
fn sim_example_is_sim_4() {
    let c = Config::load(examples_dir().join("sim.toml")).unwrap();
    // `radiod --sim 4`'s config, its takeoff trimmed to the default simulated vehicle's hover
    // (sim_fleet::tests checks the trim against the simulator).
    assert_eq!(c, Config::sim(4));
}

#[test]
fn lab_example_has_what_it_says() {
    let c = Config::load(examples_dir().join("lab.toml")).unwrap();
    assert_eq!(c.radios.len(), 2);
    assert!(c
        .radios
        .iter()
        .all(|r| r.kind == RadioKind::Pa && matches!(r.dongle, Some(DongleSpec::Serial(_)))));
    assert_eq!(c.crazyflies.len(), 4);
    let kinds: Vec<_> = c.crazyflies.iter().map(|cf| cf.controller.kind).collect();
    assert_eq!(
        kinds,
        [
            ControllerKind::Pid,
            ControllerKind::Pid,
            ControllerKind::Pid,
            ControllerKind::Sgsf
        ]
    );
    assert!(c
        .crazyflies
        .iter()
        .all(|cf| cf.firmware == FirmwareKind::Thesis
            && cf.computation.kind == ComputationKind::Localization));
    // cf2 overrides z only; the other loops keep table 7.1.
    let cf2 = c.controller_of("cf2");
    assert_eq!(cf2.pid_gains().z.kp, -11000.0);
    assert_eq!(cf2.pid_gains().x, defaults::pid_table_7_1().x);
    assert_eq!(c.crazyflies[0].rigid_body(), "CF_01");
    assert_eq!(
        c.takeoff_for(&c.crazyflies[0]),
        Some(TakeoffRoutine::table_4_1())
    );
    let m = &c.mocap[0];
    assert_eq!(m.kind, MocapKind::Natnet);
    assert!(m.multicast_group.unwrap().is_multicast());
    assert_eq!(c.network_edges().unwrap().len(), 8);
    assert!(c.geofence.contains_world([2.0, 1.5, 2.0]));
    assert!(!c.geofence.contains_world([2.4, 0.0, 1.0]));
    assert!(c.daemon.token.is_some());
}

impl Config {
    fn controller_of(&self, name: &str) -> &ControllerConfig {
        &self
            .crazyflies
            .iter()
            .find(|c| c.name == name)
            .unwrap()
            .controller
    }
}

/// Every variant the schema has, for the round trip.
const KITCHEN_SINK: &str = r#"
[daemon]
listen = "[::1]:6000"
tls_cert = "c.pem"
tls_key = "k.pem"

[[radio]]
name = "pa"
dongle = 1
kind = "2.0"
power_dbm = -6
arc = 10

[[radio]]
name = "sim"
kind = "sim"

[[crazyflie]]
name = "a"
uri = "radio://1/80/250K/E7E7E7E701?safelink=0"
agent = 3
firmware = "thesis"
controller = { type = "bypass", sgsf = {} }
takeoff = { steps = [{ base_thrust = 30000, until = { height_m = 0.5 } }, { base_thrust = 40000 }] }
groups = ["g"]
computation = { type = "localization", rate_hz = 1000, enabled = false, localization = { tdma_slot = 7, k1 = 0.5 } }

[[crazyflie]]
name = "b"
uri = "sim://9"
radio = "sim"
agent = 4

[[crazyflie]]
name = "c"
uri = "udp://127.0.0.1:19850"
firmware = "stock"
takeoff = "slow"

[takeoff.slow]
steps = [{ base_thrust = 20000, until = { elapsed_s = 2.5 } }, { base_thrust = 45000 }]

[[mocap]]
kind = "vrpn"
address = "mocap.lab:3883"
frame = { matrix = [[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]], offset_m = [0.1, 0.0, 0.0] }

[[mocap]]
kind = "natnet"
address = "10.0.0.2"
frame = "yup_to_ned"

[network]
edges = [[3, 4], [4, 3]]
default_link = { delay_ms = 3.0, jitter_ms = 1.0, loss = 0.01, duplicate = 0.001, bandwidth_bps = 250000 }

[[network.edge_link]]
from = 3
to = 4
both_ways = true
link = { burst = { p_good_to_bad = 0.01, p_bad_to_good = 0.3 } }

[[network.partitions]]
agents = [3]
start_s = 10.0
end_s = 12.5

[safety]
on_stale = "hold"
stale_hold_ms = 80
on_airborne = "take_over"
"#;

#[test]
fn every_variant_round_trips() {
    let c = load(KITCHEN_SINK).unwrap_or_else(|e| panic!("{e}"));
    assert!(matches!(
        c.crazyflies[0].takeoff,
        Some(TakeoffRef::Inline(_))
    ));
    assert!(matches!(c.mocap[0].frame, FrameTransform::Explicit(_)));
    assert_eq!(c.radios[0].dongle, Some(DongleSpec::Index(1)));
    assert_eq!(c.crazyflies[0].computation.localization.unwrap().k2, 1.0);
    assert_eq!(
        c.takeoff_for(&c.crazyflies[2]).unwrap().steps[0].base_thrust,
        20000
    );
    let Some(netemu::LinkModel {
        loss: netemu::Loss::GilbertElliott(burst),
        ..
    }) = c.network.edge_link[0].link
    else {
        panic!("a burst link: {:?}", c.network.edge_link[0].link);
    };
    assert_eq!(
        burst.loss_bad, 1.0,
        "default: the bad state loses everything"
    );
    let text = c.to_toml().unwrap();
    assert_eq!(load(&text).unwrap_or_else(|e| panic!("{e}\n{text}")), c);
    let lab = Config::load(examples_dir().join("lab.toml")).unwrap();
    assert_eq!(load(&lab.to_toml().unwrap()).unwrap(), lab);
}

// ---------------------------------------------------------------- defaults

#[test]
fn an_empty_file_is_all_defaults() {
    let c = load("").unwrap();
    assert_eq!(c.daemon.listen.to_string(), "127.0.0.1:50051");
    assert_eq!(c.daemon.recording_dir, PathBuf::from("recordings"));
    assert_eq!(c.daemon.log_level, "info");
    assert!(c.daemon.token.is_none() && c.daemon.tls_cert.is_none());
    assert!(c.radios.is_empty() && c.crazyflies.is_empty() && c.mocap.is_empty());
    assert_eq!(c.geofence.min_m, [-2.0, -2.0, 0.0]);
    assert_eq!(c.geofence.max_m, [2.0, 2.0, 2.5]);
    assert_eq!(c.geofence.max_speed_mps, 1.5);
    assert_eq!(c.safety.mocap_stale_ms, 200);
    assert_eq!(c.safety.on_stale, OnStale::Land);
    assert_eq!(c.safety.stale_hold_ms, 50);
    assert_eq!(c.safety.on_airborne, OnAirborne::Land);
    assert_eq!(c.network_edges(), Some(vec![]));
}

#[test]
fn a_hold_that_outlasts_the_firmware_cut_is_refused_by_line_and_key() {
    let c = load(KITCHEN_SINK).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(c.safety.stale_hold_ms, 80);
    assert_eq!(c.safety.on_airborne, OnAirborne::TakeOver);
    // The firmware's earliest cut is 2.3 s after its last position (fleet::core).
    let e = err("[safety]\nmocap_stale_ms = 500\nstale_hold_ms = 1800\n");
    assert!(e.contains(":3:") && e.contains("stale_hold_ms"), "{e}");
    assert!(e.contains("< 1800 ms"), "{e}");
    assert!(load("[safety]\nmocap_stale_ms = 500\nstale_hold_ms = 1799\n").is_ok());
    let e = err("[safety]\non_airborne = \"hover\"\n");
    assert!(e.contains("on_airborne"), "{e}");
}

#[test]
fn recording_split_limits_default_and_are_range_checked() {
    let c = load("").unwrap();
    assert_eq!(c.daemon.recording.split_after(), Duration::from_secs(300));
    assert_eq!(c.daemon.recording.split_after_bytes(), 512 << 20);
    let c = load("[daemon.recording]\nsplit_after_s = 60\nsplit_after_mb = 64\n").unwrap();
    assert_eq!(c.daemon.recording.split_after(), Duration::from_secs(60));
    assert_eq!(c.daemon.recording.split_after_bytes(), 64 << 20);
    let e = err("[daemon.recording]\nsplit_after_s = 0\n");
    assert!(e.contains(":2:") && e.contains("split_after_s"), "{e}");
    assert!(e.contains("1 to 3600"), "{e}");
    let e = err("[daemon.recording]\nsplit_after_mb = 5000\n");
    assert!(
        e.contains("split_after_mb") && e.contains("1 to 4096"),
        "{e}"
    );
    let e = err("[daemon.recording]\nsplit_after = 5\n");
    assert!(e.contains("split_after"), "{e}");
}

#[test]
fn the_live_view_is_off_on_loopback_and_remote_only_when_asked() {
    let c = load("").unwrap();
    let v = &c.daemon.live_view;
    assert!(!v.enabled);
    assert!(v.listen.ip().is_loopback());
    assert_eq!(v.listen.port(), 8765);
    let c = load("[daemon.live_view]\nenabled = true\nlisten = \"127.0.0.1:0\"\n").unwrap();
    assert!(c.daemon.live_view.enabled);
    let e = err("[daemon.live_view]\nenabled = true\nlisten = \"0.0.0.0:8765\"\n");
    assert!(e.contains(":3:") && e.contains("allow_remote"), "{e}");
    // Checked even while off, so turning it on with a flag later cannot open it silently.
    let e = err("[daemon.live_view]\nlisten = \"192.168.1.5:8765\"\n");
    assert!(e.contains("allow_remote"), "{e}");
    let c = load(
        "[daemon.live_view]\nenabled = true\nlisten = \"0.0.0.0:8765\"\nallow_remote = true\n",
    )
    .unwrap();
    assert!(c.daemon.live_view.allow_remote);
    let e = err("[daemon.live_view]\nenabled = true\nlisten = \"127.0.0.1:50051\"\n");
    assert!(e.contains("gRPC listen address"), "{e}");
    let e = err("[daemon.live_view]\nqueue = 10\n");
    assert!(e.contains("queue") && e.contains("64 to 65536"), "{e}");
    let e = err("[daemon.live_view]\nclient_backlog = 0\n");
    assert!(
        e.contains("client_backlog") && e.contains("16 to 65536"),
        "{e}"
    );
    let e = err("[daemon.live_view]\nmax_viewers = 0\n");
    assert!(e.contains("max_viewers") && e.contains("1 to 64"), "{e}");
    let e = err("[daemon.live_view]\nport = 1\n");
    assert!(e.contains("port"), "{e}");
    // A configured view survives the TOML round trip (--print-config).
    let c = load("[daemon.live_view]\nenabled = true\nqueue = 128\n").unwrap();
    assert_eq!(load(&c.to_toml().unwrap()).unwrap(), c);
}

#[test]
fn a_minimal_crazyflie_gets_thesis_defaults() {
    let c = load(&one_cf("")).unwrap();
    let cf = &c.crazyflies[0];
    assert_eq!(cf.radio, None, "left out: the only sim radio is used");
    assert_eq!(cf.rigid_body(), "cf1");
    assert_eq!(cf.firmware, FirmwareKind::Thesis);
    assert_eq!(cf.controller.kind, ControllerKind::Pid);
    assert_eq!(cf.controller.pid_gains(), defaults::pid_table_7_1());
    assert_eq!(cf.controller.sgsf_gains().k_s[3][11], 40000.0);
    assert_eq!(cf.computation.kind, ComputationKind::None);
    assert_eq!(cf.computation.rate_hz, 100);
    assert!(cf.computation.enabled);
    assert_eq!(cf.takeoff_name(), Some(DEFAULT_TAKEOFF));
    assert_eq!(c.takeoff_for(cf), Some(TakeoffRoutine::table_4_1()));
}

#[test]
fn table_7_1_and_4_1_defaults() {
    let t = defaults::pid_table_7_1();
    use crtp::thesis::PidIndex;
    // Figure 4.1's startup log order and values (index 5 yaw k_i is table 7.1's 0.0).
    let expect = [
        (-20.0, -1.0, -22.0, 40.0),
        (20.0, 1.0, 22.0, 40.0),
        (-10000.0, -2000.0, -15000.0, 10000.0),
        (6.0, 1.0, 0.0, 20.0),
        (6.0, 1.0, 0.0, 20.0),
        (6.0, 0.0, 0.35, 360.0),
        (250.0, 500.0, 2.5, 33.3),
        (250.0, 500.0, 2.5, 33.3),
        (70.0, 16.7, 0.0, 166.7),
    ];
    for (idx, (kp, ki, kd, il)) in PidIndex::ALL.into_iter().zip(expect) {
        let g = t.get(idx);
        assert_eq!((g.kp, g.ki, g.kd, g.i_limit), (kp, ki, kd, il), "{idx:?}");
    }
    let steps = TakeoffRoutine::table_4_1().steps;
    assert_eq!(steps.len(), 3);
    assert_eq!(steps[0].base_thrust, 19000);
    assert_eq!(steps[0].until, Some(Until::ElapsedS(1.0)));
    assert_eq!(steps[1].until.unwrap().ned_z_threshold_m(), Some(-0.3));
    assert_eq!(steps[2].until, None);
}

#[test]
fn geofence_is_checked_in_world_frame_from_ned() {
    let g = Geofence::default();
    // 1 m above the floor is NED z = -1.
    assert!(g.contains_ned([0.0, 0.0, -1.0]));
    assert!(!g.contains_ned([0.0, 0.0, 1.0]), "below the floor");
    assert!(!g.contains_ned([0.0, 0.0, -2.6]), "above the ceiling");
}

#[test]
fn frame_presets_are_orthonormal_and_zup_flips_y_and_z() {
    for p in [
        FramePreset::ZupToNed,
        FramePreset::YupToNed,
        FramePreset::Identity,
        FramePreset::Thesis,
    ] {
        let m = p.explicit().matrix;
        // Proper rotations: a right-handed source stays right-handed in NED.
        let det = m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
            - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
            + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0]);
        assert_eq!(det, 1.0, "{p:?}");
        let cfg = format!("[[mocap]]\nkind = \"sim\"\nframe = {{ matrix = {m:?} }}\n");
        load(&cfg).unwrap_or_else(|e| panic!("{p:?}: {e}"));
    }
    // A reflection and a scale are refused.
    let e = err("[[mocap]]\nkind = \"sim\"\nframe = { matrix = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]] }\n");
    assert!(
        e.starts_with("t.toml:3:11: [[mocap]] #1 frame.matrix: the matrix must be a rotation"),
        "{e}"
    );
    let e = err("[[mocap]]\nkind = \"sim\"\nframe = { matrix = [[2.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]] }\n");
    assert!(e.contains("must be a rotation"), "{e}");
    let e = err("[[mocap]]\nkind = \"sim\"\nframe = { matrix = [[1.0, 0.0], [0.0, 1.0]] }\n");
    assert!(
        e.contains("frame.matrix: wrong shape: expected 3×3 (3 rows), got 2 rows"),
        "{e}"
    );
    assert_eq!(
        FramePreset::ZupToNed.explicit().matrix,
        vec![
            vec![1.0, 0.0, 0.0],
            vec![0.0, -1.0, 0.0],
            vec![0.0, 0.0, -1.0]
        ]
    );
}

// ---------------------------------------------------------------- sim_by_load(n)

#[test]
fn sim_by_load_fills_each_radio_as_far_as_its_air_allows() {
    use crate::radio::budget::{
        budget, cf_loads, latency_target, sim_positions, sim_radio_budgets, HEADROOM,
    };
    use crate::radio::sim::{SimDongle, SimTiming};
    for dongle in [SimDongle::Cr2Inline, SimDongle::Pa] {
        for n in [1usize, 4, 8, 16, 48, 100] {
            let c = Config::sim_by_load(n, dongle);
            c.validate()
                .unwrap_or_else(|e| panic!("sim_by_load({n}, {dongle:?}): {e}"));
            assert_eq!(c.crazyflies.len(), n);
            // Same fleet as sim(n), only the radios differ.
            let fixed = Config::sim(n);
            for (a, b) in c.crazyflies.iter().zip(&fixed.crazyflies) {
                assert_eq!((&a.name, &a.uri, a.agent), (&b.name, &b.uri, b.agent));
            }
            let budgets = sim_radio_budgets(&c, dongle);
            assert_eq!(budgets.len(), c.radios.len());
            assert_eq!(budgets.iter().map(|(_, b)| b.cfs).sum::<usize>(), n);
            let loads = cf_loads(&c);
            let mut first = 0;
            for (k, (name, b)) in budgets.iter().enumerate() {
                assert_eq!(name, &format!("sim{k}"));
                assert!(b.cfs >= 1);
                // Each radio fits (or carries one CF)...
                assert!(
                    b.cfs == 1 || b.fits(HEADROOM, latency_target(dongle)),
                    "{dongle:?} {n}: {name} {b:?}"
                );
                // ... and the next CF would not have fitted: the radios are full.
                let next = first + b.cfs;
                if next < n {
                    let more = budget(
                        dongle,
                        &SimTiming::default(),
                        sim_positions(&c.crazyflies[next]),
                        &loads[first..=next],
                    );
                    assert!(
                        !more.fits(HEADROOM, latency_target(dongle)),
                        "{dongle:?} {n}: {name}"
                    );
                }
                first = next;
            }
        }
    }
    // The localization agents cost the most: fewer share a radio than other CFs do.
    let c = Config::sim_by_load(48, SimDongle::Cr2Inline);
    let b = sim_radio_budgets(&c, SimDongle::Cr2Inline);
    assert!(b[0].1.cfs < b[b.len() - 1].1.cfs || b.len() == 1, "{b:?}");
    assert!(
        c.radios.len() < 48usize.div_ceil(SIM_CRAZYFLIES_PER_RADIO),
        "{b:?}"
    );
}

#[test]
fn sim_by_load_round_trips_through_its_toml() {
    let c = Config::sim_by_load(20, crate::radio::sim::SimDongle::Cr2Inline);
    let text = c.to_toml().unwrap();
    assert_eq!(Config::from_str_with_origin(&text, "<t>").unwrap(), c);
}

#[test]
fn a_radio_takes_at_most_48_crazyflies() {
    let mut c = Config::sim(49);
    for cf in &mut c.crazyflies {
        cf.radio = Some("sim0".to_owned());
    }
    let e = c.validate().unwrap_err().to_string();
    assert!(e.contains("at most 48 per radio"), "{e}");
    c.crazyflies.pop();
    c.validate().unwrap();
}

// ---------------------------------------------------------------- sim(n)

#[test]
fn sim_n_for_1_4_24() {
    for n in [0usize, 1, 4, 24] {
        let c = Config::sim(n);
        c.validate().unwrap_or_else(|e| panic!("sim({n}): {e}"));
        assert_eq!(c.crazyflies.len(), n);
        assert_eq!(c.radios.len(), n.div_ceil(SIM_CRAZYFLIES_PER_RADIO));
        for (i, cf) in c.crazyflies.iter().enumerate() {
            assert_eq!(cf.name, format!("cf{}", i + 1));
            assert_eq!(cf.uri, Uri::Sim(u32::try_from(i + 1).unwrap()));
            assert_eq!(cf.radio.as_deref(), Some(&*format!("sim{}", i / 4)));
            assert_eq!(cf.controller.pid_gains(), defaults::pid_table_7_1());
            let localizes = cf.computation.kind == ComputationKind::Localization;
            assert_eq!(localizes, i < 8, "cf{}", i + 1);
            assert_eq!(cf.agent, u8::try_from(i).ok().filter(|a| *a < 8));
        }
        assert_eq!(c.mocap[0].kind, MocapKind::Sim);
        // Table 4.1, its final step at the simulated vehicle's hover.
        let mut table = TakeoffRoutine::table_4_1();
        if let Some(last) = table.steps.last_mut() {
            last.base_thrust = SIM_HOVER_BASE_THRUST;
        }
        assert_eq!(c.takeoff_for(&Config::sim(1).crazyflies[0]), Some(table));
        assert_eq!(c.daemon.listen.to_string(), "127.0.0.1:50051");
        // Ring over the agents, both ways.
        let agents = n.min(8);
        let edges = c.network_edges().unwrap();
        let want = match agents {
            0 | 1 => 0,
            2 => 2,
            a => 2 * a,
        };
        assert_eq!(edges.len(), want, "sim({n})");
        let text = c.to_toml().unwrap();
        assert_eq!(load(&text).unwrap(), c, "sim({n}) round trip");
    }
}

#[test]
fn ring_of_four_is_figure_4_1() {
    let c = Config::sim(4);
    let mut adj = [[0u8; 4]; 4];
    for [a, b] in c.network_edges().unwrap() {
        adj[usize::from(a)][usize::from(b)] = 1;
    }
    assert_eq!(
        adj,
        [[0, 1, 0, 1], [1, 0, 1, 0], [0, 1, 0, 1], [1, 0, 1, 0]]
    );
}

#[test]
fn generated_topologies() {
    let net = |t: &str| -> NetworkConfig { toml::from_str(t).unwrap() };
    let agents = [0u8, 1, 2, 3, 4, 5];
    let count = |t: &str| net(t).edges_for(&agents).unwrap().len();
    assert_eq!(count("topology = \"line\""), 10);
    assert_eq!(count("topology = \"complete\""), 30);
    assert_eq!(count("topology = \"star\"\nhub = 2"), 10);
    // 2 rows of 3: 4 horizontal + 3 vertical undirected edges.
    assert_eq!(count("topology = \"grid\"\ncolumns = 3"), 14);
    assert_eq!(net("topology = \"knn\"\nk = 2").edges_for(&agents), None);
    let pos = BTreeMap::from([
        (0, [0.0, 0.0, 0.0]),
        (1, [1.0, 0.0, 0.0]),
        (2, [5.0, 0.0, 0.0]),
    ]);
    assert_eq!(
        NetworkConfig::knn_edges(1, &pos),
        vec![[0, 1], [1, 0], [1, 2], [2, 1]]
    );
    let adj = net("adjacency = [[0, 1], [0, 0]]");
    assert_eq!(adj.edges_for(&[3, 7]), Some(vec![[3, 7]]));
}

// ---------------------------------------------------------------- errors

#[test]
fn unknown_key_at_top_level() {
    assert_eq!(
        err("[daemon]\nlisten = \"127.0.0.1:1\"\n\n[deamon]\n"),
        "t.toml:4:2: unknown key \"deamon\" in the top level (expected one of: daemon, radio, \
         crazyflie, takeoff, mocap, network, geofence, safety, scheduler, gateway, federation)"
    );
}

#[test]
fn unknown_key_in_second_crazyflie() {
    let text = format!(
        "{}\n[[crazyflie]]\nname = \"cf2\"\nuri = \"sim://2\"\nrigidbody = \"CF_02\"\n",
        one_cf("")
    );
    let e = err(&text);
    assert!(
        e.starts_with(
            "t.toml:12:1: unknown key \"rigidbody\" in [[crazyflie]] #2 (expected one of: \
             name, uri, radio, agent, rigid_body,"
        ),
        "{e}"
    );
}

#[test]
fn unknown_key_nested_deep() {
    let e = err(&one_cf(
        "[crazyflie.controller]\ntype = \"pid\"\npid = { z = { kp = 1.0, ki = 0.0, kd = 0.0, ilimit = 1.0 } }\n",
    ));
    assert_eq!(
        e,
        "t.toml:10:45: unknown key \"ilimit\" in [[crazyflie]] #1 controller.pid.z \
         (expected one of: kp, ki, kd, i_limit)"
    );
    // Inside an inline takeoff routine, where serde says "expected `a` or `b`".
    let e = err(&one_cf(
        "takeoff = { steps = [{ base_thrust = 1, untl = 2 }] }\n",
    ));
    assert_eq!(
        e,
        "t.toml:8:41: unknown key \"untl\" in [[crazyflie]] #1 takeoff.steps[0] \
         (expected one of: base_thrust, until)"
    );
}

#[test]
fn wrong_type() {
    let e = err(&one_cf("agent = \"one\"\n"));
    assert_eq!(
        e,
        "t.toml:8:9: [[crazyflie]] #1 agent: invalid type: string \"one\", expected u8"
    );
    let e = err("[geofence]\nmin_m = [0.0, 0.0]\n");
    assert!(
        e.starts_with("t.toml:2:9: [geofence] min_m: invalid length 2"),
        "{e}"
    );
}

#[test]
fn bad_uri_and_bad_enum_value() {
    let e = err(&one_cf("").replace("sim://1", "simm://1"));
    assert_eq!(
        e,
        "t.toml:7:7: [[crazyflie]] #1 uri: unknown scheme \"simm\": expected radio, \
         radiobroadcast, udp or sim"
    );
    let e = err(&one_cf("firmware = \"bitcraze\"\n"));
    assert!(
        e.starts_with("t.toml:8:12: [[crazyflie]] #1 firmware: unknown variant `bitcraze`"),
        "{e}"
    );
}

#[test]
fn custom_deserializers_keep_the_location() {
    let e = err("[[mocap]]\nkind = \"sim\"\nframe = \"zup\"\n");
    assert!(
        e.starts_with("t.toml:3:9: [[mocap]] #1 frame: unknown variant `zup`, expected one of"),
        "{e}"
    );
    let e = err("[[radio]]\nname = \"a\"\ndongle = \"bad serial\"\n");
    assert!(
        e.starts_with("t.toml:3:10: [[radio]] #1 dongle: invalid dongle"),
        "{e}"
    );
    let e = err("[[radio]]\nname = \"a\"\ndongle = -1\n");
    assert!(
        e.starts_with("t.toml:3:10: [[radio]] #1 dongle: dongle index -1 is out of range"),
        "{e}"
    );
    let e = err(&one_cf("takeoff = 3\n"));
    assert!(e.starts_with("t.toml:8:11: [[crazyflie]] #1 takeoff: invalid type: integer `3`, expected a takeoff routine name"), "{e}");
}

#[test]
fn missing_required_key() {
    let e = err("[[radio]]\nname = \"s\"\nkind = \"sim\"\n\n[[crazyflie]]\nname = \"cf1\"\n");
    assert_eq!(
        e,
        "t.toml:5:1: missing required key \"uri\" in [[crazyflie]] #1"
    );
    let e = err(&one_cf(
        "[crazyflie.controller]\ntype = \"pid\"\n[crazyflie.controller.pid]\nx = { kp = 1.0, ki = 1.0, kd = 0.0 }\n",
    ));
    assert_eq!(
        e,
        "t.toml:11:5: missing required key \"i_limit\" in [[crazyflie]] #1 controller.pid.x"
    );
}

#[test]
fn nan_and_inf_are_rejected() {
    let e = err(&one_cf(
        "[crazyflie.controller]\ntype = \"pid\"\n[crazyflie.controller.pid]\nroll = { kp = nan, ki = 1.0, kd = 0.0, i_limit = 1.0 }\n",
    ));
    assert_eq!(
        e,
        "t.toml:11:10: [[crazyflie]] #1 controller.pid.roll.kp: must be finite, got NaN"
    );
    let e = err("[geofence]\nmin_m = [-2.0, -2.0, 0.0]\nmax_m = [2.0, inf, 2.5]\n");
    assert_eq!(
        e,
        "t.toml:3:15: [geofence] max_m[1]: must be finite, got inf"
    );
    let e = err(&one_cf(
        "agent = 0\n[crazyflie.computation]\ntype = \"localization\"\nlocalization = { step_h = -inf }\n",
    ));
    assert!(
        e.contains("computation.localization.step_h: must be finite, got -inf"),
        "{e}"
    );
    assert!(e.starts_with("t.toml:11:"), "{e}");
}

#[test]
fn duplicate_names_and_agents() {
    let text = format!(
        "{}agent = 1\n\n[[crazyflie]]\nname = \"cf1\"\nuri = \"sim://2\"\n",
        one_cf("")
    );
    assert_eq!(
        err(&text),
        "t.toml:11:1: [[crazyflie]] #2 name: crazyflie name \"cf1\" is used twice (first at \
         [[crazyflie]] #1 name)"
    );
    let text = format!(
        "{}agent = 1\n\n[[crazyflie]]\nname = \"cf2\"\nuri = \"sim://2\"\nagent = 1\n",
        one_cf("")
    );
    assert_eq!(
        err(&text),
        "t.toml:13:1: [[crazyflie]] #2 agent: agent number \"1\" is used twice (first at \
         [[crazyflie]] #1 agent)"
    );
}

#[test]
fn bad_references() {
    assert_eq!(
        err(&one_cf("radio = \"pa0\"\n")),
        "t.toml:8:1: [[crazyflie]] #1 radio: refers to radio \"pa0\", which is not defined \
         (known radios: s)"
    );
    assert_eq!(
        err(&one_cf("takeoff = \"gentle\"\n")),
        "t.toml:8:1: [[crazyflie]] #1 takeoff: refers to takeoff routine \"gentle\", which is \
         not defined (known: default)"
    );
    let e = err(&format!(
        "{}agent = 0\n[network]\nedges = [[0, 5]]\n",
        one_cf("")
    ));
    assert_eq!(
        e,
        "t.toml:10:14: [network] edges[0][1]: refers to agent \"5\", which is not defined \
         (agents: 0)"
    );
    let e = err(&format!(
        "{}agent = 0\n[network]\nedges = [[0, 0]]\n",
        one_cf("")
    ));
    assert!(
        e.starts_with("t.toml:10:10: [network] edges[0]: self-loop 0 → 0"),
        "{e}"
    );
    // A radio:// Crazyflie on a simulated radio.
    let e = err(&one_cf("radio = \"s\"\n").replace("sim://1", "radio://0/80/2M"));
    assert!(e.contains("needs a Crazyradio radio"), "{e}");
}

#[test]
fn out_of_range_rate() {
    let e = err(&one_cf(
        "agent = 0\n\n[crazyflie.computation]\ntype = \"localization\"\nrate_hz = 5000\n",
    ));
    assert_eq!(
        e,
        "t.toml:12:1: [[crazyflie]] #1 computation.rate_hz: 5000 is out of range: 1-1000 Hz"
    );
    let e = err(&one_cf("agent = 16\n"));
    assert_eq!(
        e,
        "t.toml:8:1: [[crazyflie]] #1 agent: 16 is out of range: 0-15"
    );
    let e = err(&one_cf(
        "[[crazyflie.log]]\nname = \"b\"\nperiod_ms = 0\nvariables = [\"pm.vbat\"]\n",
    ));
    assert!(
        e.starts_with(
            "t.toml:10:1: [[crazyflie]] #1 log[0].period_ms: 0 is out of range: 1-65535 ms"
        ),
        "{e}"
    );
}

#[test]
fn bad_matrix_shape() {
    let e = err(&one_cf(
        "[crazyflie.controller]\ntype = \"sgsf\"\n[crazyflie.controller.sgsf]\n\
         k_s = [\n  [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],\n  [0.0, 0.0],\n  [],\n  []\n]\n",
    ));
    assert_eq!(
        e,
        "t.toml:13:3: [[crazyflie]] #1 controller.sgsf.k_s[1]: wrong shape: expected 4×12 \
         (12 columns in every row), got 2 columns in row 2"
    );
    let e = err(&one_cf(
        "controller = { type = \"sgsf\", sgsf = { k_i = [[1.0]] } }\n",
    ));
    assert_eq!(
        e,
        "t.toml:8:40: [[crazyflie]] #1 controller.sgsf.k_i: wrong shape: expected 4×12 \
         (4 rows), got 1 rows"
    );
}

#[test]
fn broken_toml_syntax() {
    let e = err("[daemon]\nlisten = \"127.0.0.1:50051\"\n\n[[crazyflie]\nname = \"x\"\n");
    assert!(e.starts_with("t.toml:4:"), "{e}");
    assert!(e.contains("TOML syntax error"), "{e}");
    let e = err("[daemon]\nlisten = 127.0.0.1\n");
    assert!(e.starts_with("t.toml:2:"), "{e}");
}

#[test]
fn cross_field_checks() {
    // Localization without an agent number.
    let e = err(&one_cf(
        "[crazyflie.computation]\ntype = \"localization\"\n",
    ));
    assert!(
        e.contains("computation.type: a computation needs the Crazyflie's `agent`"),
        "{e}"
    );
    // Stock firmware cannot select SGSF.
    let e = err(&one_cf(
        "firmware = \"stock\"\ncontroller = { type = \"sgsf\" }\n",
    ));
    assert!(e.contains("needs firmware = \"thesis\""), "{e}");
    // The takeoff's last step holds; the others need a condition.
    let e = err("[takeoff.t]\nsteps = [{ base_thrust = 1 }, { base_thrust = 2 }]\n");
    assert!(
        e.starts_with("t.toml:2:") && e.contains("steps[0]: every step but the last"),
        "{e}"
    );
    // The speed limit is positive, finite and at most 5 m/s.
    let c = load("[geofence]\nmax_speed_mps = 0.8\n").unwrap();
    assert_eq!(c.geofence.max_speed_mps, 0.8);
    let e = err("[geofence]\nmax_speed_mps = 0.0\n");
    assert!(
        e.starts_with("t.toml:2:1: [geofence] max_speed_mps: 0 is out of range"),
        "{e}"
    );
    let e = err("[geofence]\nmax_speed_mps = 15.0\n");
    assert!(e.contains("at most 5 m/s"), "{e}");
    let e = err("[geofence]\nmax_speed_mps = nan\n");
    assert!(e.contains("max_speed_mps: must be finite"), "{e}");
    // Geofence min < max.
    let e = err("[geofence]\nmin_m = [0.0, 0.0, 0.0]\nmax_m = [1.0, 0.0, 1.0]\n");
    assert!(
        e.contains("[geofence] max_m[1]: 0 is out of range: max y must be > min y (0)"),
        "{e}"
    );
    // A non-loopback listen address needs a token.
    let e = err("[daemon]\nlisten = \"0.0.0.0:50051\"\n");
    assert!(
        e.starts_with("t.toml:2:1: [daemon] listen: listening on 0.0.0.0:50051"),
        "{e}"
    );
    // Two radios with the same dongle.
    let e = err("[[radio]]\nname = \"a\"\ndongle = 0\n[[radio]]\nname = \"b\"\ndongle = 0\n");
    assert!(
        e.starts_with("t.toml:6:1: [[radio]] #2 dongle: dongle \"0\" is used twice"),
        "{e}"
    );
    // A URI dongle that contradicts the named radio.
    let e = err("[[radio]]\nname = \"a\"\ndongle = 0\n[[crazyflie]]\nname = \"c\"\nuri = \"radio://1/80/2M\"\nradio = \"a\"\n");
    assert!(e.contains("contradicts radio \"a\""), "{e}");
    // Two Crazyflies at one sim index, and on one radio address.
    let text = format!(
        "{}[[crazyflie]]\nname = \"c2\"\nuri = \"sim://1\"\n",
        one_cf("")
    );
    let e = err(&text);
    assert!(
        e.starts_with("t.toml:10:1: [[crazyflie]] #2 uri: link \"sim://1\" is used twice"),
        "{e}"
    );
    let text = "[[radio]]\nname = \"a\"\ndongle = 0\n[[crazyflie]]\nname = \"c1\"\nuri = \"radio://0/80/2M/E7E7E7E701\"\n[[crazyflie]]\nname = \"c2\"\nuri = \"radio://*/80/1M/E7E7E7E701\"\n";
    let e = err(text);
    assert!(e.contains("link \"a/80/E7E7E7E701\" is used twice"), "{e}");
    // A broadcast URI is not a Crazyflie.
    let e = err("[[radio]]\nname = \"a\"\ndongle = 0\n[[crazyflie]]\nname = \"c1\"\nuri = \"radiobroadcast://0/80/2M\"\n");
    assert!(e.contains("needs a unicast radio:// URI"), "{e}");
    // ARC is 0-15 (checked by crtp's type while parsing).
    let e = err("[[radio]]\nname = \"a\"\ndongle = 0\narc = 16\n");
    assert!(
        e.starts_with("t.toml:4:7: [[radio]] #1 arc: ARC must be 0-15"),
        "{e}"
    );
    // Duplicate edge.
    let e = err(&format!("{}agent = 0\n[[crazyflie]]\nname = \"c2\"\nuri = \"sim://2\"\nagent = 1\n[network]\nedges = [[0, 1], [0, 1]]\n", one_cf("")));
    assert!(
        e.contains("[network] edges[1]: edge \"0 → 1\" is used twice"),
        "{e}"
    );
    // Two vehicles on one rigid body (the second by its default, its name).
    let text = format!(
        "{}rigid_body = \"cf2\"\n[[crazyflie]]\nname = \"cf2\"\nuri = \"sim://2\"\n",
        one_cf("")
    );
    let e = err(&text);
    assert!(
        e.starts_with("t.toml:10:1: [[crazyflie]] #2 name: rigid body \"cf2\" is used twice"),
        "{e}"
    );
    // Shared TDMA slot.
    let text = format!(
        "{}agent = 0\ncomputation = {{ type = \"localization\" }}\n[[crazyflie]]\nname = \"c2\"\nuri = \"sim://2\"\nagent = 1\ncomputation = {{ type = \"localization\", localization = {{ tdma_slot = 0 }} }}\n",
        one_cf("")
    );
    let e = err(&text);
    assert!(e.contains("TDMA slot \"0\" is used twice"), "{e}");
}

#[test]
fn check_lists_every_problem_by_line() {
    let text = format!(
        "[safety]\nestop_repeats = 0\n\n{}agent = 99\nradio = \"nope\"\n",
        one_cf("")
    );
    let (config, errors) = Config::check(&text, "t.toml");
    assert!(config.is_none());
    let lines: Vec<_> = errors.iter().map(|e| e.line().unwrap()).collect();
    assert_eq!(lines, [2, 11, 12], "{errors:?}");
    // And the single-error form reports the first of them.
    assert!(err(&text).starts_with("t.toml:2:1: [safety] estop_repeats"));
}

#[test]
fn defaulted_key_points_to_its_table() {
    // tdma_slot is not written (it defaults to agent 16, out of range like the agent): its
    // error points to the computation table's key.
    let text = one_cf("agent = 16\n[crazyflie.computation]\ntype = \"localization\"\n");
    let (_, errors) = Config::check(&text, "t.toml");
    let slot = errors
        .iter()
        .find(|e| e.to_string().contains("tdma_slot"))
        .unwrap_or_else(|| panic!("{errors:?}"));
    assert_eq!(slot.line(), Some(9), "{slot}");
}

#[test]
fn io_error_names_the_file() {
    let e = Config::load("/nonexistent/radiod.toml").unwrap_err();
    assert!(
        e.to_string()
            .starts_with("/nonexistent/radiod.toml: cannot read the file"),
        "{e}"
    );
}

#[test]
fn no_prefix_of_the_lab_config_panics() {
    // Truncated files hit every parser and validator path on the way; each must be a
    // located error or a valid config, never a panic.
    let text = std::fs::read_to_string(examples_dir().join("lab.toml")).unwrap();
    for (i, _) in text.char_indices().step_by(7) {
        if let Err(e) = load(&text[..i]) {
            let _ = e.to_string();
        }
    }
}

#[test]
fn frame_presets_agree_with_the_mocap_crate() {
    use mocap::mapping::FrameTransform;
    for (p, m) in [
        (FramePreset::ZupToNed, FrameTransform::zup_to_ned()),
        (FramePreset::Identity, FrameTransform::identity()),
        (FramePreset::Thesis, FrameTransform::thesis_appendix_a()),
    ] {
        assert_eq!(p.explicit().matrix, m.matrix(), "{p:?}");
    }
    // Appendix A: a vehicle whose front faces the camera's −y flies 1 m forward (NED +x)
    // when it moves 1 m along camera −y.
    let m = FramePreset::Thesis.explicit().matrix;
    let v = [0.0, -1.0, 0.0];
    let ned: Vec<f64> = m
        .iter()
        .map(|r| r.iter().zip(v).map(|(a, b)| a * b).sum())
        .collect();
    assert_eq!(ned, vec![1.0, 0.0, 0.0]);
}

// ---------------------------------------------------------------- udp://

#[test]
fn cfsim_example_is_four_udp_crazyflies_without_radios() {
    let c = Config::load(examples_dir().join("cfsim.toml")).unwrap();
    assert!(c.radios.is_empty());
    let uris: Vec<String> = c.crazyflies.iter().map(|cf| cf.uri.to_string()).collect();
    assert_eq!(
        uris,
        (0..4)
            .map(|k| format!("udp://127.0.0.1:{}", 19850 + k))
            .collect::<Vec<_>>()
    );
    assert!(c.crazyflies.iter().all(|cf| cf.radio.is_none()));
}

#[test]
fn udp_crazyflies_under_sim_mocap_need_the_truth_log_and_no_radio() {
    let cf = "[[crazyflie]]\nname = \"u\"\nuri = \"udp://127.0.0.1:19850\"\n";
    let mocap = "\n[[mocap]]\nkind = \"sim\"\n";
    // Without a sim mocap source nothing is asked of its log.
    load(cf).unwrap();
    let e = err(&format!("{cf}{mocap}"));
    assert!(
        e.starts_with("t.toml:1:1: [[crazyflie]] #1 log:") && e.contains("sim.x, sim.y and sim.z"),
        "{e}"
    );
    let partial =
        "[[crazyflie.log]]\nname = \"t\"\nperiod_ms = 10\nvariables = [\"sim.x\", \"sim.y\"]\n";
    assert!(err(&format!("{cf}{partial}{mocap}")).contains("sim.z"));
    let truth = "[[crazyflie.log]]\nname = \"t\"\nperiod_ms = 10\n\
                 variables = [\"sim.x\", \"sim.y\", \"sim.z\"]\n";
    load(&format!("{cf}{truth}{mocap}")).unwrap();
    let e = err(&format!(
        "[[radio]]\nname = \"r\"\nkind = \"sim\"\n\n{cf}radio = \"r\"\n"
    ));
    assert!(e.contains("not reached through a radio"), "{e}");
}

#[test]
fn scheduler_keys_are_optional_and_checked() {
    let c = load(&format!(
        "[scheduler]\nburst = 4\ndefer_switch_max_ms = 0\npoll_idle_ms = 50\n\n{}",
        one_cf("")
    ))
    .unwrap();
    assert_eq!(c.scheduler.burst, Some(4));
    assert_eq!(c.scheduler.defer_switch_max_ms, Some(0));
    assert_eq!(c.scheduler.coalesce_window_ms, None);
    // Round trip: only what was set is written back.
    let again = load(&c.to_toml().unwrap()).unwrap();
    assert_eq!(again.scheduler, c.scheduler);
    assert!(!c.to_toml().unwrap().contains("coalesce_window_ms"));
    // An empty file writes no [scheduler] at all.
    assert!(!Config::sim(2).to_toml().unwrap().contains("[scheduler]"));

    let e = err(&format!("[scheduler]\nburst = 0\n\n{}", one_cf("")));
    assert!(e.starts_with("t.toml:2:1: [scheduler] burst"), "{e}");
    let e = err(&format!(
        "[scheduler]\npoll_busy_ms = 200\npoll_idle_ms = 100\n\n{}",
        one_cf("")
    ));
    assert!(
        e.contains("poll_busy_ms") && e.contains("poll_idle_ms (100)"),
        "{e}"
    );
    let e = err(&format!("[scheduler]\nburts = 4\n\n{}", one_cf("")));
    assert!(e.contains("burts"), "{e}");
}

// ---------------------------------------------------------------- network links

/// `[network]` over agents 0 and 1 with `extra` lines appended.
fn two_agents_network(extra: &str) -> String {
    format!(
        "{}agent = 0\n[[crazyflie]]\nname = \"c2\"\nuri = \"sim://2\"\nradio = \"s\"\nagent = 1\n\
         [network]\nedges = [[0, 1]]\n{extra}",
        one_cf("radio = \"s\"\n")
    )
}

#[test]
fn link_keys_parse_into_netemu_models() {
    let c = load(&two_agents_network(
        "default_link = { delay_ms = 2.5, loss = 0.1, bandwidth_bps = 80 }\n\
         [[network.edge_link]]\nfrom = 0\nto = 1\nlink = {}\n",
    ))
    .unwrap_or_else(|e| panic!("{e}"));
    let m = c.network.default_link.clone().expect("a model");
    assert_eq!(m.delay, std::time::Duration::from_micros(2500));
    assert_eq!(m.loss, netemu::Loss::Bernoulli(0.1));
    assert_eq!(m.bandwidth, Some(netemu::Bandwidth::bytes_per_sec(10, 32)));
    assert_eq!(c.network.edge_link[0].link, None, "an empty table is ideal");
    assert_eq!(load(&c.to_toml().unwrap()).unwrap(), c);
}

#[test]
fn bad_link_keys_name_the_key() {
    let line = 17;
    let e = err(&two_agents_network("default_link = { delay_ms = -1.0 }\n"));
    assert_eq!(
        e,
        format!("t.toml:{line}:29: [network] default_link.delay_ms: -1 is out of range: ≥ 0 ms")
    );
    let e = err(&two_agents_network("default_link = { jitter_ms = nan }\n"));
    assert_eq!(
        e,
        format!("t.toml:{line}:30: [network] default_link.jitter_ms: must be finite, got NaN")
    );
    let e = err(&two_agents_network(
        "default_link = { bandwidth_bps = 0 }\n",
    ));
    assert_eq!(
        e,
        format!(
            "t.toml:{line}:34: [network] default_link.bandwidth_bps: 0 is out of range: > 0 \
             (leave it out for unlimited)"
        )
    );
    let e = err(&two_agents_network("default_link = { loss = 1.5 }\n"));
    assert_eq!(
        e,
        format!("t.toml:{line}:18: [network] default_link.loss: 1.5 is out of range: a probability, 0-1")
    );
    let e = err(&two_agents_network(
        "[[network.edge_link]]\nfrom = 0\nto = 1\nlink = { burst = { p_good_to_bad = 2.0, p_bad_to_good = 0.5 } }\n",
    ));
    assert_eq!(
        e,
        format!(
            "t.toml:{}:20: [network] edge_link[0].link.burst.p_good_to_bad: 2 is out of range: \
             a probability, 0-1",
            line + 3
        )
    );
}

#[test]
fn partitions_parse_into_netemu_specs() {
    let c = load(&two_agents_network(
        "[[network.partitions]]\nagents = [1, 0, 1]\nstart_s = 0.5\nend_s = 2.0\n",
    ))
    .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(
        c.network.partitions,
        [netemu::PartitionSpec {
            agents: [netemu::AgentId(0), netemu::AgentId(1)].into(),
            start_after: std::time::Duration::from_millis(500),
            duration: std::time::Duration::from_millis(1500),
        }]
    );
    assert_eq!(load(&c.to_toml().unwrap()).unwrap(), c);
}

#[test]
fn bad_partitions_name_the_key() {
    let part = |body: &str| {
        err(&two_agents_network(&format!(
            "[[network.partitions]]\n{body}"
        )))
    };
    let pin = |body: &str, want: &str| assert_eq!(part(body), format!("t.toml:{want}"));
    pin(
        "agents = []\nstart_s = 0\nend_s = 1\n",
        "18:10: [network] partitions[0].agents: a partition needs at least one agent",
    );
    pin(
        "agents = [0]\nstart_s = -1.0\nend_s = 1\n",
        "19:11: [network] partitions[0].start_s: -1 is out of range: ≥ 0 s",
    );
    pin(
        "agents = [0]\nstart_s = nan\nend_s = 1\n",
        "19:11: [network] partitions[0].start_s: must be finite, got NaN",
    );
    pin(
        "agents = [0]\nstart_s = 1\nend_s = 1e30\n",
        "20:9: [network] partitions[0].end_s: 1000000000000000000000000000000 is out of range: \
         ≥ 0 s and at most 1.8e19 s",
    );
    // The window is a relation between two keys: the error names both, at the table.
    pin(
        "agents = [0]\nstart_s = 2.0\nend_s = 1.5\n",
        "17:1: [network] partitions[0]: end_s = 1.5 is out of range: > start_s (2)",
    );
    pin(
        "agents = [0]\nstart_s = 1\nend_s = 1.0000000000000001\n",
        "17:1: [network] partitions[0]: end_s = 1 is out of range: > start_s (1)",
    );
    pin(
        "agents = [0, 7]\nstart_s = 1\nend_s = 2\n",
        "18:1: [network] partitions[0].agents: refers to agent \"7\", which is not defined \
         (agents: 0, 1)",
    );
    pin(
        "agents = [0]\nstart_s = 1\nend_s = 2\nlabel = \"x\"\n",
        "21:1: unknown key \"label\" in [network] partitions[0] (expected one of: agents, \
         start_s, end_s)",
    );
}

#[test]
fn guard_and_link_keys_have_defaults_and_ranges() {
    let c = load("").unwrap();
    assert_eq!(c.safety.battery_warn_v, f64::from(3.3f32));
    assert_eq!(c.safety.battery_land_v, f64::from(3.2f32));
    assert_eq!(c.safety.link_lost_ms, 500);
    assert_eq!(c.geofence.margin_m, 0.1);
    assert_eq!(c.geofence.on_breach, crate::fleet::core::OnBreach::Land);
    let c = load(
        "[safety]\nbattery_warn_v = 3.5\nbattery_land_v = 3.4\nlink_lost_ms = 300\n\
         [geofence]\nmargin_m = 0.25\non_breach = \"return\"\n",
    )
    .unwrap();
    assert_eq!(
        (
            c.safety.battery_warn_v,
            c.safety.battery_land_v,
            c.safety.link_lost_ms
        ),
        (3.5, 3.4, 300)
    );
    assert_eq!(c.geofence.on_breach, crate::fleet::core::OnBreach::Return);
    let e = err("[safety]\nbattery_warn_v = 3.1\nbattery_land_v = 3.2\n");
    assert!(
        e.starts_with("t.toml:2:1: [safety] battery_warn_v: 3.1 is out of range: ≥ battery_land_v"),
        "{e}"
    );
    let e = err("[safety]\nbattery_land_v = 5.0\n");
    assert!(
        e.contains("[safety] battery_land_v: 5 is out of range: 2.8-4.2 V"),
        "{e}"
    );
    let e = err("[safety]\nbattery_land_v = nan\n");
    assert!(e.contains("battery_land_v: must be finite"), "{e}");
    let e = err("[safety]\nlink_lost_ms = 2500\n");
    assert!(
        e.starts_with("t.toml:2:1: [safety] link_lost_ms: 2500 is out of range: 100-1900 ms"),
        "{e}"
    );
    let e = err("[geofence]\nmargin_m = -0.1\n");
    assert!(
        e.contains("[geofence] margin_m: -0.1 is out of range: 0-1 m"),
        "{e}"
    );
    let e = err("[geofence]\non_breach = \"ignore\"\n");
    assert!(e.contains("on_breach"), "{e}");
}

#[test]
fn the_computation_encoding_is_a_key_checked_by_line() {
    use crtp::thesis::StateEncoding;
    let c = |extra: &str| {
        one_cf(&format!(
            "agent = 0\n\n[crazyflie.computation]\ntype = \"localization\"\n{extra}"
        ))
    };
    let enc = |extra: &str| {
        load(&c(extra)).unwrap().crazyflies[0]
            .computation
            .state_encoding()
    };
    assert_eq!(enc(""), Some(StateEncoding::F32));
    assert_eq!(enc("encoding = \"f16\"\n"), Some(StateEncoding::F16));
    assert_eq!(
        enc("encoding = \"i16\"\n"),
        Some(StateEncoding::I16 { scale_exp: -12 })
    );
    assert_eq!(
        enc("encoding = \"i16\"\nscale_exp = -10\n"),
        Some(StateEncoding::I16 { scale_exp: -10 })
    );
    let e = err(&c("encoding = \"i16\"\nscale_exp = 9\n"));
    assert!(
        e.contains("computation.scale_exp: 9 is out of range: -24..=8"),
        "{e}"
    );
    let e = err(&c("encoding = \"f16\"\nscale_exp = -3\n"));
    assert!(
        e.contains("scale_exp is for encoding = \"i16\" only"),
        "{e}"
    );
    let e = err(&c("encoding = \"f8\"\n"));
    assert!(e.contains("f8"), "{e}");
    let e = err(&one_cf(
        "[crazyflie.computation]\ntype = \"none\"\nencoding = \"f16\"\n",
    ));
    assert!(e.contains("computation.encoding"), "{e}");
}

#[test]
fn the_gateway_is_off_and_on_loopback_by_default_and_checked_by_line() {
    let c = load("").unwrap();
    assert!(!c.gateway.enabled);
    assert!(c.gateway.bind.is_loopback());
    assert_eq!(c.gateway.port_of(3), Some(19853));
    let c = load(&one_cf("[gateway]\nenabled = true\nbase_port = 20000\n")).unwrap();
    assert!(c.gateway.enabled);
    assert_eq!(c.gateway.port_of(0), Some(20000));
    // Off loopback, the allow list is required: UDP has no token.
    let e = err("[gateway]\nenabled = true\nbind = \"0.0.0.0\"\n");
    assert!(
        e.starts_with("t.toml:3:1: [gateway] bind: 0.0.0.0 is not a loopback address"),
        "{e}"
    );
    let c = load("[gateway]\nbind = \"0.0.0.0\"\nallow = [\"10.0.0.7\"]\n").unwrap();
    assert_eq!(
        c.gateway.allow,
        ["10.0.0.7".parse::<std::net::IpAddr>().unwrap()]
    );
    let e = err("[gateway]\nidle_timeout_ms = 50\n");
    assert!(
        e.starts_with("t.toml:2:1: [gateway] idle_timeout_ms: 50 is out of range: 1000-60000"),
        "{e}"
    );
    let e = err("[gateway]\nmax_clients = 0\n");
    assert!(
        e.contains("[gateway] max_clients: 0 is out of range: 1-8"),
        "{e}"
    );
    let two = one_cf("\n[[crazyflie]]\nname = \"cf2\"\nuri = \"sim://2\"\n");
    let e = err(&format!("{two}[gateway]\nbase_port = 65535\n"));
    assert!(
        e.contains("[gateway] base_port: 65535 is out of range"),
        "{e}"
    );
    let e = err("[gateway]\nport = 1\n");
    assert!(
        e.starts_with("t.toml:2:1: unknown key \"port\" in [gateway]"),
        "{e}"
    );
}

#[test]
fn federation_is_off_by_default_and_checked_by_line() {
    let c = load("").unwrap();
    assert!(!c.federation.enabled);
    assert!(!c.federation.multicast_scouting);
    assert_eq!(c.federation.lab, "lab");
    let ok = "[federation]\nenabled = true\nlab = \"flight-room\"\nhost = \"ground-a\"\n\
              listen = [\"tcp/127.0.0.1:7447\"]\nconnect = [\"tcp/ground-b.lab:7447\"]\n";
    let c = load(ok).unwrap();
    assert!(c.federation.enabled);
    assert_eq!(c.federation.mode, FederationMode::Peer);
    assert_eq!(
        validate::TcpEndpoint::parse(&c.federation.connect[0]).unwrap(),
        validate::TcpEndpoint {
            host: "ground-b.lab".to_owned(),
            port: 7447,
            tls: false,
        }
    );
    // A config that says it round-trips.
    assert_eq!(
        Config::from_str_with_origin(&c.to_toml().unwrap(), "t").unwrap(),
        c
    );

    let e = err("[federation]\nenabled = true\nlisten = [\"tcp/127.0.0.1:7447\"]\n");
    assert!(
        e.starts_with("t.toml:1:2: [federation] host: federation needs this host's name"),
        "{e}"
    );
    let e = err("[federation]\nhost = \"a/b\"\n");
    assert!(
        e.starts_with("t.toml:2:1: [federation] host: \"a/b\" is not a valid name"),
        "{e}"
    );
    let e = err("[federation]\nlab = \"**\"\n");
    assert!(
        e.contains("[federation] lab: \"**\" is not a valid name"),
        "{e}"
    );
    let e = err("[federation]\nlisten = [\"udp/127.0.0.1:7447\"]\n");
    assert!(
        e.contains("only tcp/<host>:<port> or tls/<host>:<port> endpoints"),
        "{e}"
    );
    let e = err("[federation]\nconnect = [\"tcp/127.0.0.1\"]\n");
    assert!(e.contains("no port"), "{e}");
    let e = err("[federation]\nconnect = [\"tcp/127.0.0.1:70000\"]\n");
    assert!(e.contains("is not 0-65535"), "{e}");
    let e = err("[federation]\nlisten = [\"tcp/a b:1\"]\n");
    assert!(e.contains("is not an address or host name"), "{e}");
    let e = err("[federation]\nlisten = [\"tcp/somehost:7447\"]\n");
    assert!(e.contains("listen on an IP address"), "{e}");
    // Off loopback only when asked for: no TLS, no authentication.
    let e = err("[federation]\nlisten = [\"tcp/0.0.0.0:7447\"]\n");
    assert!(
        e.contains("plain TCP has neither encryption nor authentication")
            && e.contains("or say `allow_remote = true`"),
        "{e}"
    );
    load("[federation]\nlisten = [\"tcp/0.0.0.0:7447\"]\nallow_remote = true\n").unwrap();
    load("[federation]\nlisten = [\"tcp/[::1]:7447\"]\n").unwrap();
    let e = err("[federation]\nenabled = true\nhost = \"a\"\nmode = \"client\"\n");
    assert!(
        e.contains("[federation] connect: mode = \"client\" needs an endpoint"),
        "{e}"
    );
    let e = err("[federation]\nenabled = true\nhost = \"a\"\n");
    assert!(
        e.starts_with("t.toml:2:1: [federation] enabled: a peer with no listen or connect"),
        "{e}"
    );
    load("[federation]\nenabled = true\nhost = \"a\"\nmulticast_scouting = true\n").unwrap();
    let e = err("[federation]\nmode = \"router\"\n");
    assert!(e.contains("router"), "{e}");
    let e = err("[federation]\nlease_ms = 100\n");
    assert!(
        e.starts_with("t.toml:2:1: [federation] lease_ms: 100 is out of range: 500-60000 ms"),
        "{e}"
    );
    let e = err("[federation]\nstate_rate_hz = 0\n");
    assert!(
        e.contains("[federation] state_rate_hz: 0 is out of range: 1-100"),
        "{e}"
    );
    let e = err("[federation]\nscouting = true\n");
    assert!(
        e.starts_with("t.toml:2:1: unknown key \"scouting\" in [federation]"),
        "{e}"
    );
}

#[test]
fn federation_tls_is_all_three_files_and_tls_endpoints_only() {
    let files = "tls_ca = \"ca.pem\"\ntls_cert = \"a.pem\"\ntls_key = \"a.key\"\n";
    let tls = format!(
        "[federation]\nenabled = true\nhost = \"a\"\n{files}\
         listen = [\"tls/0.0.0.0:7447\"]\nconnect = [\"tls/ground-b.lab:7447\"]\n"
    );
    // Mutual TLS authenticates every peer: off loopback needs no allow_remote.
    let c = load(&tls).unwrap();
    assert!(c.federation.tls() && c.federation.tls_client_auth);
    assert!(c.federation.peers_authenticated());
    assert!(
        validate::TcpEndpoint::parse(&c.federation.listen[0])
            .unwrap()
            .tls
    );
    assert_eq!(
        Config::from_str_with_origin(&c.to_toml().unwrap(), "t").unwrap(),
        c
    );
    // Without client certificates anyone may connect: allow_remote again.
    let e = err(&format!("{tls}tls_client_auth = false\n"));
    assert!(
        e.contains("[federation] listen[0]: \"tls/0.0.0.0:7447\" is not loopback and with tls_client_auth = false anyone may connect"),
        "{e}"
    );
    load(&format!(
        "{tls}tls_client_auth = false\nallow_remote = true\n"
    ))
    .unwrap();
    // Half a TLS is an error naming the missing key, not plain TCP.
    let e = err("[federation]\ntls_ca = \"ca.pem\"\ntls_cert = \"a.pem\"\n");
    assert!(
        e.contains("[federation] tls_key: TLS needs all of tls_ca, tls_cert and tls_key"),
        "{e}"
    );
    let e = err("[federation]\ntls_ca = \"\"\ntls_cert = \"a.pem\"\ntls_key = \"a.key\"\n");
    assert!(e.contains("[federation] tls_ca: must not be empty"), "{e}");
    // TLS on: a tcp/ endpoint is refused (it would carry the lab in the clear) …
    let e = err(&format!(
        "[federation]\n{files}connect = [\"tls/127.0.0.1:1\", \"tcp/127.0.0.1:2\"]\n"
    ));
    assert!(
        e.contains("[federation] connect[1]: \"tcp/127.0.0.1:2\": TLS is on"),
        "{e}"
    );
    // … and TLS off, a tls/ one.
    let e = err("[federation]\nlisten = [\"tls/127.0.0.1:7447\"]\n");
    assert!(
        e.contains("[federation] listen[0]: \"tls/127.0.0.1:7447\": a tls/ endpoint needs tls_ca"),
        "{e}"
    );
}

#[test]
fn mocap_rooms_and_federation_sources_are_checked_by_line() {
    let c = load("[[mocap]]\nkind = \"sim\"\n").unwrap();
    assert_eq!(c.mocap[0].room, DEFAULT_ROOM);
    let fed = "[federation]\nenabled = true\nhost = \"a\"\nlisten = [\"tcp/127.0.0.1:7447\"]\n";
    let c = load(&format!(
        "{fed}[[mocap]]\nkind = \"federation\"\nroom = \"north\"\n"
    ))
    .unwrap();
    assert_eq!(
        (c.mocap[0].kind, c.mocap[0].room.as_str()),
        (MocapKind::Federation, "north")
    );
    let e = err("[[mocap]]\nkind = \"federation\"\n");
    assert!(
        e.starts_with("t.toml:2:1: [[mocap]] #1 kind: a federation source needs `[federation]"),
        "{e}"
    );
    let e = err("[[mocap]]\nkind = \"sim\"\nroom = \"a/b\"\n");
    assert!(
        e.contains("[[mocap]] #1 room: \"a/b\" is not a valid name"),
        "{e}"
    );
    let e = err(&format!(
        "{fed}[[mocap]]\nkind = \"federation\"\naddress = \"10.0.0.1\"\n"
    ));
    assert!(
        e.contains("[[mocap]] #1 address: a federation source has no address"),
        "{e}"
    );
    let e = err(&format!(
        "{fed}[[mocap]]\nkind = \"federation\"\nframe = \"yup_to_ned\"\n"
    ));
    assert!(
        e.contains("[[mocap]] #1 frame: a federation source's frames"),
        "{e}"
    );
    // Two sources of one room: two streams under one key, refused under federation only.
    let two = "[[mocap]]\nkind = \"sim\"\n[[mocap]]\nkind = \"natnet\"\naddress = \"10.0.0.1\"\n";
    assert!(load(two).is_ok());
    let e = err(&format!("{fed}{two}"));
    assert!(e.contains("[[mocap]] #2 room"), "{e}");
}

#[test]
fn a_federated_sim_hosts_mocap_is_a_room_of_its_own_unless_one_is_named() {
    let rooms = |c: &Config| -> Vec<String> { c.mocap.iter().map(|m| m.room.clone()).collect() };
    // Not federated: the config's room stays.
    let mut c = Config::sim(2);
    c.name_sim_room(None);
    assert_eq!(rooms(&c), [DEFAULT_ROOM]);
    // Federated: sim-<host>, valid as a room (the config still validates).
    c.federation.enabled = true;
    c.federation.host = "ground-b".to_owned();
    c.federation.listen = vec!["tcp/127.0.0.1:7447".to_owned()];
    c.name_sim_room(None);
    assert_eq!(rooms(&c), ["sim-ground-b"]);
    c.validate().unwrap();
    // A named room wins, federated or not: two hosts naming one room share it (and raise
    // the one-publisher alarm if both publish it).
    c.name_sim_room(Some("main"));
    assert_eq!(rooms(&c), ["main"]);
    // Only simulated sources are renamed.
    c.mocap[0].kind = MocapKind::Natnet;
    c.mocap[0].address = Some("10.0.0.1".to_owned());
    c.name_sim_room(None);
    assert_eq!(rooms(&c), ["main"]);
}

#[test]
fn the_bias_estimation_keys_are_checked_by_line() {
    use crtp::thesis::{BiasGate, BiasMode};
    let c = |extra: &str| {
        one_cf(&format!(
            "agent = 0\n\n[crazyflie.computation]\ntype = \"localization\"\n{extra}"
        ))
    };
    let bias = |extra: &str| {
        load(&c(extra)).unwrap().crazyflies[0]
            .computation
            .bias_setting()
    };
    assert_eq!(bias(""), Ok(BiasSetting::OFF));
    // The mode alone takes the documented schedule.
    assert_eq!(
        bias("bias_mode = \"shared\"\n"),
        Ok(BiasSetting {
            mode: BiasMode::Shared,
            gain: DEFAULT_BIAS_GAIN,
            hold_s: DEFAULT_BIAS_HOLD_S,
            gate: DEFAULT_BIAS_GATE,
        })
    );
    assert_eq!(
        bias("bias_mode = \"own\"\nbias_gain = 0.5\nbias_hold_s = 0.0\n"),
        Ok(BiasSetting {
            mode: BiasMode::Own,
            gain: 0.5,
            hold_s: 0.0,
            gate: DEFAULT_BIAS_GATE,
        })
    );
    let e = err(&c("bias_mode = \"shared\"\nbias_gain = 0.0\n"));
    assert!(
        e.contains("computation.bias_gain: 0 is out of range: (0, 10]"),
        "{e}"
    );
    let e = err(&c("bias_mode = \"shared\"\nbias_gain = 10.5\n"));
    assert!(e.contains("computation.bias_gain"), "{e}");
    let e = err(&c("bias_mode = \"shared\"\nbias_hold_s = 61.0\n"));
    assert!(
        e.contains("computation.bias_hold_s: 61 is out of range: 0-60 s"),
        "{e}"
    );
    let e = err(&c("bias_gain = 0.1\n"));
    assert!(
        e.contains("computation.bias_gain") && e.contains("off"),
        "{e}"
    );
    // The gate: each key replaces its half of the default; both 0 is no gate.
    let gate = |extra: &str| bias(&format!("bias_mode = \"shared\"\n{extra}")).map(|b| b.gate);
    assert_eq!(
        gate("bias_gate_speed_m_s = 0.5\n"),
        Ok(BiasGate {
            speed_m_s: 0.5,
            residual_m: DEFAULT_BIAS_GATE.residual_m,
        })
    );
    assert_eq!(
        gate("bias_gate_speed_m_s = 2.0\nbias_gate_residual_m = 0.25\n"),
        Ok(BiasGate {
            speed_m_s: 2.0,
            residual_m: 0.25,
        })
    );
    assert_eq!(
        gate("bias_gate_speed_m_s = 0.0\nbias_gate_residual_m = 0.0\n"),
        Ok(BiasGate::OFF)
    );
    let e = err(&c("bias_mode = \"shared\"\nbias_gate_speed_m_s = 10.5\n"));
    assert!(
        e.contains("computation.bias_gate_speed_m_s: 10.5 is out of range: 0-10 m/s"),
        "{e}"
    );
    let e = err(&c("bias_mode = \"own\"\nbias_gate_residual_m = -0.1\n"));
    assert!(
        e.contains("computation.bias_gate_residual_m: -0.1 is out of range: 0-10 m"),
        "{e}"
    );
    let e = err(&c("bias_mode = \"own\"\nbias_gate_residual_m = nan\n"));
    assert!(e.contains("computation.bias_gate_residual_m: NaN"), "{e}");
    let e = err(&c("bias_gate_residual_m = 0.4\n"));
    assert!(
        e.contains("computation.bias_gate_residual_m") && e.contains("off"),
        "{e}"
    );
    let e = err(&c("bias_mode = \"both\"\n"));
    assert!(e.contains("both"), "{e}");
    let e = err(&one_cf(
        "[crazyflie.computation]\ntype = \"none\"\nbias_mode = \"own\"\n",
    ));
    assert!(e.contains("computation.bias_mode"), "{e}");
}
