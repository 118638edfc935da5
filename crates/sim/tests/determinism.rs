//! The same seed gives the same run, bit for bit; streams are independent per vehicle.
//!
//! `SIM_SEED_LOOP=1 cargo test -p sim --test determinism` also runs a loop over fresh random
//! seeds (`SIM_SEED_LOOP_COUNT`, default 50) and prints `SIM_SEED=…` for the first that fails;
//! `SIM_SEED=… cargo test -p sim --test determinism replay` replays one.

use proptest::prelude::*;
use sim::powertrain::mix_eq_5_3;
use sim::{MocapConfig, SimTime, UwbConfig, Vec3, World, WorldConfig};

/// A scenario that exercises everything: takeoff, manoeuvres, landing, every sensor on. The
/// commands are a deterministic function of the step and vehicle index.
fn scenario(seed: u64, vehicles: usize, steps: u64) -> Result<(u64, World), String> {
    scenario_with(sim::params::THESIS_240MAH, seed, vehicles, steps)
}

/// [`scenario`] with another vehicle profile.
fn scenario_with(
    profile: sim::Profile,
    seed: u64,
    vehicles: usize,
    steps: u64,
) -> Result<(u64, World), String> {
    let mut w = World::new(WorldConfig {
        profile,
        vehicle_count: vehicles,
        seed,
        mocap: Some(MocapConfig {
            dropout_probability: 0.05,
            ..MocapConfig::default()
        }),
        uwb: Some(UwbConfig {
            target_position_ned_m: Vec3::new(0.5, 0.5, -0.2),
            ..UwbConfig::default()
        }),
        ..WorldConfig::default()
    })
    .map_err(|e| e.to_string())?;
    for k in 0..steps {
        for i in 0..vehicles {
            let phase = (k / 100 + i as u64) % 4;
            let base = if k < steps / 2 { 50_000.0 } else { 20_000.0 };
            let cmds = match phase {
                0 => mix_eq_5_3(base, 300.0, 0.0, 0.0),
                1 => mix_eq_5_3(base, 0.0, -300.0, 0.0),
                2 => mix_eq_5_3(base, 0.0, 0.0, 800.0),
                _ => mix_eq_5_3(base, -200.0, 200.0, -800.0),
            };
            w.set_motor_commands(i, cmds).map_err(|e| e.to_string())?;
            let _ = w.poll_imu(i);
            if k % 3 == 0 {
                while let Ok(Some(_)) = w.poll_mocap(i) {}
            }
        }
        w.step().map_err(|e| format!("step {k}: {e}"))?;
    }
    Ok((w.state_hash(), w))
}

#[test]
fn the_thesis_profiles_keep_their_golden_hashes() {
    // A profile without the aero terms (rotor drag, ground effect, motor spread) must run
    // exactly the thesis model's arithmetic. Recorded before those terms went in, and again
    // once when the vectors and quaternions moved to nalgebra (issue 18: the quaternion norm's
    // summation order and the normalisation's division moved last bits).
    // The hashes depend on libm's last bits (see the crate docs), so they are pinned for
    // x86_64 Linux, where CI runs; elsewhere the test only prints them.
    use sim::params::{CF2X, THESIS_240MAH, THESIS_380MAH, THESIS_NONE};
    let golden = [
        (THESIS_NONE, 0xd709_9fd4_43e0_9125_u64),
        (THESIS_240MAH, 0xde7f_6b83_a1ae_26ce),
        (THESIS_380MAH, 0xdb8e_17ec_8ff8_de1e),
        (CF2X, 0x3b84_fc43_4b2e_f8c7),
    ];
    // Every hash is printed before any is compared, so a change meant to change the run
    // reads all the new values from one failing run.
    let got: Vec<_> = golden
        .iter()
        .map(|&(p, want)| {
            let (h, _) = scenario_with(p, 42, 3, 1500).unwrap();
            println!("golden {} {h:#018x}", p.name);
            (p.name, h, want)
        })
        .collect();
    if cfg!(all(target_arch = "x86_64", target_os = "linux")) {
        for (name, h, want) in got {
            assert_eq!(h, want, "{name}: {h:#018x}");
        }
    }
}

#[test]
fn the_realistic_profile_replays_per_seed_and_its_vehicles_differ_across_seeds() {
    use sim::params::{CF2_REALISTIC, THESIS_240MAH};
    let (a, wa) = scenario_with(CF2_REALISTIC, 42, 3, 1500).unwrap();
    let (b, _) = scenario_with(CF2_REALISTIC, 42, 3, 1500).unwrap();
    assert_eq!(a, b);
    let (c, _) = scenario_with(CF2_REALISTIC, 43, 3, 1500).unwrap();
    assert_ne!(a, c);
    // The aero terms change the flight: same seed, same commands, another state.
    let (t, wt) = scenario_with(THESIS_240MAH, 42, 3, 1500).unwrap();
    assert_ne!(a, t);
    let moved = |w: &World| w.truth(0).unwrap().body.position_ned_m;
    assert_ne!(moved(&wa), moved(&wt));
}

fn check_seed(seed: u64) -> Result<(), String> {
    let (a, wa) = scenario(seed, 3, 1500)?;
    let (b, _) = scenario(seed, 3, 1500)?;
    if a != b {
        return Err(format!("hashes differ: {a:#x} vs {b:#x}"));
    }
    if wa.now() != SimTime::from_millis(1500) {
        return Err("time did not advance by dt per step".into());
    }
    for i in 0..3 {
        let t = wa.truth(i).map_err(|e| e.to_string())?;
        if t.body.position_ned_m.z > 0.0 || !t.body.is_finite() {
            return Err(format!("vehicle {i} invalid: {:?}", t.body));
        }
    }
    Ok(())
}

#[test]
fn same_seed_same_hash() {
    let (a, _) = scenario(42, 3, 2000).unwrap();
    let (b, _) = scenario(42, 3, 2000).unwrap();
    assert_eq!(a, b);
    let (c, _) = scenario(43, 3, 2000).unwrap();
    assert_ne!(a, c, "the seed must matter");
}

#[test]
fn adding_a_vehicle_does_not_perturb_the_others() {
    // Vehicle 0's sensor streams in a 1-vehicle and a 5-vehicle world: identical readings.
    let record = |n: usize| {
        let mut w = World::new(WorldConfig {
            vehicle_count: n,
            seed: 7,
            uwb: Some(UwbConfig::default()),
            ..WorldConfig::default()
        })
        .unwrap();
        let mut out = Vec::new();
        for _ in 0..500 {
            w.step().unwrap();
            out.push((
                w.poll_imu(0).unwrap(),
                w.poll_mocap(0).unwrap(),
                w.poll_uwb(0).unwrap(),
            ));
        }
        out
    };
    assert_eq!(record(1), record(5));
}

#[test]
fn hash_covers_the_state() {
    let (_, mut w) = scenario(1, 2, 10).unwrap();
    let h0 = w.state_hash();
    w.set_motor_commands(1, [1, 2, 3, 4]).unwrap();
    assert_ne!(h0, w.state_hash());
}

#[test]
fn replay() {
    // `SIM_SEED=… cargo test -p sim --test determinism replay` to reproduce a failing seed.
    let seed = std::env::var("SIM_SEED")
        .ok()
        .and_then(|s| s.parse::<u64>().ok())
        .unwrap_or(2026);
    if let Err(e) = check_seed(seed) {
        panic!("SIM_SEED={seed}: {e}");
    }
}

#[test]
fn random_seed_loop() {
    if std::env::var("SIM_SEED_LOOP").as_deref() != Ok("1") {
        return;
    }
    let count: u64 = std::env::var("SIM_SEED_LOOP_COUNT")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(50);
    // Fresh seeds from the OS hasher keys: allowed in a test, never in the library.
    use std::hash::{BuildHasher, Hasher};
    let mut h = std::collections::hash_map::RandomState::new().build_hasher();
    for k in 0..count {
        h.write_u64(k);
        let seed = h.finish();
        if let Err(e) = check_seed(seed) {
            eprintln!("SIM_SEED={seed}");
            panic!("SIM_SEED={seed}: {e}");
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 12, ..ProptestConfig::default() })]

    #[test]
    fn prop_same_seed_twice_same_hash(seed in any::<u64>(), n in 1usize..4, steps in 1u64..400) {
        let (a, _) = scenario(seed, n, steps).unwrap();
        let (b, _) = scenario(seed, n, steps).unwrap();
        prop_assert_eq!(a, b);
    }

    #[test]
    fn prop_arbitrary_commands_never_break_invariants(
        seed in any::<u64>(),
        cmds in proptest::collection::vec(any::<[u16; 4]>(), 1..40),
    ) {
        let mut w = World::new(WorldConfig { seed, ..WorldConfig::default() }).unwrap();
        for c in &cmds {
            w.set_motor_commands(0, *c).unwrap();
            for _ in 0..25 {
                // step() checks the invariants and returns Diverged on a violation.
                w.step().unwrap();
            }
        }
        prop_assert!(w.truth(0).unwrap().body.position_ned_m.z <= 0.0);
    }
}

/// 96 vehicles flying the C core on `threads` threads: the [`sim::firmware::Scenario`] path
/// (ground-station work beside the physics, UWB on) for 600 ms of hover. Returns the world's
/// hash and the position packets sent.
fn firmware_hover_on(threads: usize) -> (u64, u64) {
    use sim::firmware::{FirmwareConfig, Scenario};
    let n = 96;
    let cfg = WorldConfig {
        vehicle_count: n,
        seed: 11,
        uwb: Some(UwbConfig::default()),
        threads,
        ..WorldConfig::default()
    };
    let mut s = Scenario::new(cfg, |_| FirmwareConfig::default()).unwrap();
    assert_eq!(
        s.world().threads_used(),
        threads,
        "every thread gets vehicles"
    );
    // Every call split over the threads, however late the OS runs the helpers.
    s.world_mut().set_hand_over_back_off(false);
    for i in 0..n {
        let p = s.world().truth(i).unwrap().body.position_ned_m;
        let z = -0.6 - 0.01 * i as f64;
        s.start_hovering(i, Vec3::new(p.x, p.y, z)).unwrap();
    }
    s.run_until(SimTime::from_millis(600)).unwrap();
    let z = s.world().truth(n - 1).unwrap().body.position_ned_m.z;
    assert!(z < -0.5, "the last vehicle hovers: z = {z}");
    let sent = (0..n).map(|i| s.positions_sent(i)).sum();
    (s.world().state_hash(), sent)
}

/// 96 vehicles of the stock emulation ([`sim::crazyflie::Fleet`], what radiod and cfsim fly)
/// on `threads` threads: a broadcast high-level takeoff, 800 ms. Returns the world's hash and
/// an FNV-1a over every downlink packet in vehicle order.
fn fleet_takeoff_on(threads: usize) -> (u64, u64) {
    use crtp::hlc::{GroupMask, HighLevel};
    use crtp::log::{Log, LogVariable};
    use crtp::value::LogType;
    use sim::crazyflie::{fleet::firmware_config_of, Fleet, FleetConfig};
    use sim::firmware::Firmware;
    let n = 96;
    let mut f = Fleet::new(
        FleetConfig {
            world: WorldConfig {
                vehicle_count: n,
                seed: 12,
                uwb: Some(UwbConfig::default()),
                threads,
                ..WorldConfig::default()
            },
            ..FleetConfig::default()
        },
        |i| Box::new(Firmware::new(firmware_config_of(i)).unwrap()),
    )
    .unwrap();
    assert_eq!(f.world().threads_used(), threads);
    f.world_mut().set_hand_over_back_off(false);
    // Two 50 Hz log blocks on every vehicle, so the downlink carries the logged state (the
    // telemetry each 500 Hz tick refreshes) as well as the flight.
    let blocks: [(u8, &[&str]); 2] = [
        (
            1,
            &[
                "stateEstimate.x",
                "stateEstimate.y",
                "stateEstimate.z",
                "stateEstimate.roll",
                "stateEstimate.pitch",
                "stateEstimate.yaw",
            ],
        ),
        (
            2,
            &[
                "stateEstimate.qx",
                "stateEstimate.qy",
                "stateEstimate.qz",
                "stateEstimate.qw",
                "ctrltarget.z",
                "pm.vbat",
            ],
        ),
    ];
    for i in 0..n {
        for (block_id, names) in blocks {
            let variables = names
                .iter()
                .map(|v| {
                    let id = sim::crazyflie::logging::var_id(v).unwrap();
                    LogVariable::toc(id, LogType::F32)
                })
                .collect();
            for m in [
                Log::CreateBlockV2 {
                    block_id,
                    variables,
                    trailing: Default::default(),
                },
                Log::StartBlock {
                    block_id,
                    period_ms: 20,
                },
            ] {
                f.handle_uplink(i, &crtp::Message::Log(m).to_bytes().unwrap())
                    .unwrap();
            }
        }
    }
    let takeoff = crtp::Message::HighLevel(HighLevel::Takeoff2 {
        group_mask: GroupMask::ALL,
        height_m: 0.5,
        yaw_rad: 0.0,
        use_current_yaw: false,
        duration_s: 0.5,
    });
    f.broadcast(&takeoff.to_bytes().unwrap());
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    let mut frames = 0u64;
    while f.now() < SimTime::from_millis(800) {
        f.step_with_mocap(|i, _| frames += i as u64 + 1).unwrap();
        for i in 0..n {
            while let Some(p) = f.poll_downlink(i).unwrap() {
                for b in p.to_bytes() {
                    h = (h ^ u64::from(b)).wrapping_mul(0x100_0000_01b3);
                }
            }
        }
    }
    assert!(frames > 0, "the tap saw the mocap frames");
    assert!(
        !f.world().truth(n - 1).unwrap().grounded,
        "the fleet took off"
    );
    (f.world().state_hash() ^ frames.rotate_left(17), h)
}

/// What [`firmware_hover_on`] and [`fleet_takeoff_on`] gave before the per-tick caches (the
/// param ids the commander reads, the mocap pipeline's due time, the telemetry the log
/// blocks read in place): work moved out of the tick must not change a bit. A change that
/// is meant to change the run (the physics, the sensors, the core, the emulation) updates
/// these and says why in its commit (last: the move to nalgebra's types, issue 18).
const FIRMWARE_HOVER_GOLDEN: (u64, u64) = (0xcb7b_ea79_3c73_52d1, 5609);
const FLEET_TAKEOFF_GOLDEN: (u64, u64) = (0x8a31_96a1_6b8a_3faa, 0xd9c8_b931_841e_049c);

#[test]
fn the_thread_count_never_changes_the_run() {
    let one = firmware_hover_on(1);
    let fleet_one = fleet_takeoff_on(1);
    // Both printed before either is compared (see the thesis profiles' test).
    println!("golden firmware hover ({:#018x}, {})", one.0, one.1);
    println!(
        "golden fleet takeoff ({:#018x}, {:#018x})",
        fleet_one.0, fleet_one.1
    );
    assert_eq!(one, FIRMWARE_HOVER_GOLDEN, "firmware in the loop, 1 thread");
    assert_eq!(firmware_hover_on(2), one, "firmware in the loop, 2 threads");
    assert_eq!(firmware_hover_on(3), one, "firmware in the loop, 3 threads");
    let one = fleet_one;
    assert_eq!(one, FLEET_TAKEOFF_GOLDEN, "stock emulation, 1 thread");
    assert_eq!(fleet_takeoff_on(2), one, "stock emulation, 2 threads");
    assert_eq!(fleet_takeoff_on(3), one, "stock emulation, 3 threads");
}

/// 40 vehicles flying the C core with the port-11 computation on (every vehicle's packets
/// forwarded to the others at step boundaries), on two threads: `Scenario::run_until`, which
/// hands the world several steps at a time between computation packets, against one
/// `Scenario::step` at a time. Returns the hash, the positions sent, the computation packets
/// the cores produced and every core's log (the localization's estimates, which the world's
/// hash does not see).
fn computation_run(batched: bool) -> (u64, u64, u64, Vec<sim::firmware::FirmwareLog>) {
    use sim::firmware::{FirmwareConfig, FirmwareController, Scenario};
    let n = 40;
    let cfg = WorldConfig {
        vehicle_count: n,
        seed: 21,
        uwb: Some(UwbConfig::default()),
        threads: 2,
        ..WorldConfig::default()
    };
    let mut s = Scenario::new(cfg, |_| FirmwareConfig::default()).unwrap();
    for i in 0..n {
        let p = s.world().truth(i).unwrap().body.position_ned_m;
        s.start_hovering(i, Vec3::new(p.x, p.y, -0.8)).unwrap();
        // Port 11 ch 2, op 0: enable the computation.
        let r = s
            .send(i, crtp::Port::COMPUTATION, crtp::Channel::C2, &[0x00, 1])
            .unwrap()
            .unwrap();
        assert_eq!(r.payload.as_slice(), &[0, 0], "computation enabled");
    }
    let end = SimTime::from_millis(300);
    if batched {
        s.run_until(end).unwrap();
    } else {
        while s.now() < end {
            s.step().unwrap();
        }
    }
    let sent = (0..n).map(|i| s.positions_sent(i)).sum();
    let computed = (0..n)
        .map(|i| {
            s.world_mut()
                .controller_as::<FirmwareController>(i)
                .unwrap()
                .counters()
                .computation_packets
        })
        .sum();
    let logs = (0..n).map(|i| s.log(i).unwrap()).collect();
    (s.world().state_hash(), sent, computed, logs)
}

#[test]
fn several_steps_per_hand_over_are_the_steps_one_by_one() {
    let one_by_one = computation_run(false);
    assert!(
        one_by_one.2 > 40 * 20,
        "the computation ran: {}",
        one_by_one.2
    );
    assert_eq!(computation_run(true), one_by_one, "Scenario::run_until");

    // The stock emulation: Fleet::step_n_with_mocap against step_with_mocap, the tap's
    // frames in the same order with the same times.
    use sim::crazyflie::{fleet::firmware_config_of, Fleet, FleetConfig};
    use sim::firmware::Firmware;
    let fleet = |threads: usize| {
        Fleet::new(
            FleetConfig {
                world: WorldConfig {
                    vehicle_count: 50,
                    seed: 22,
                    threads,
                    ..WorldConfig::default()
                },
                ..FleetConfig::default()
            },
            |i| Box::new(Firmware::new(firmware_config_of(i)).unwrap()),
        )
        .unwrap()
    };
    let takeoff = crtp::Message::HighLevel(crtp::hlc::HighLevel::Takeoff2 {
        group_mask: crtp::hlc::GroupMask::ALL,
        height_m: 0.5,
        yaw_rad: 0.0,
        use_current_yaw: false,
        duration_s: 0.2,
    })
    .to_bytes()
    .unwrap();
    let mut a = fleet(1);
    let mut b = fleet(2);
    a.broadcast(&takeoff);
    b.broadcast(&takeoff);
    let (mut ta, mut tb) = (Vec::new(), Vec::new());
    for _ in 0..300 {
        let t = a
            .step_with_mocap(|i, f| ta.push((i, f.captured_at)))
            .unwrap();
        ta.push((usize::MAX, t));
    }
    for k in 0..20 {
        // 1, 2, … 20 steps per call: 210 steps, then the last 90 in one-step calls.
        let t = b
            .step_n_with_mocap(k + 1, |at, i, f| tb.push((i, f.captured_at, at)))
            .unwrap();
        assert_eq!(t, b.now());
    }
    while b.now() < a.now() {
        b.step_n_with_mocap(1, |at, i, f| tb.push((i, f.captured_at, at)))
            .unwrap();
    }
    assert!(!a.world().truth(49).unwrap().grounded, "the fleet took off");
    assert_eq!(a.world().state_hash(), b.world().state_hash());
    // Rebuild a's tap as (vehicle, capture, delivered_at) from the step ends it recorded.
    let mut tagged = Vec::new();
    let mut pending = Vec::new();
    for (i, c) in ta {
        if i == usize::MAX {
            tagged.extend(pending.drain(..).map(|(i, f)| (i, f, c)));
        } else {
            pending.push((i, c));
        }
    }
    assert!(tagged.len() > 50 * 20, "{} frames", tagged.len());
    assert_eq!(tb, tagged);
}

#[test]
fn a_call_takes_one_to_the_most_steps() {
    let mut w = World::new(WorldConfig::default()).unwrap();
    let mut none = [()];
    for steps in [0, sim::MAX_STEPS_PER_CALL + 1] {
        assert_eq!(
            w.step_each_n(steps, &mut none, |_, _| Ok(())),
            Err(sim::WorldError::StepCount { steps })
        );
    }
    assert_eq!(w.now(), SimTime::ZERO);
    let t = w
        .step_each_n(sim::MAX_STEPS_PER_CALL, &mut none, |_, _| Ok(()))
        .unwrap();
    assert_eq!(t, SimTime::from_millis(u64::from(sim::MAX_STEPS_PER_CALL)));
}
