//! The simulated fleet end to end, in virtual time: radio, scheduler, the sim's CRTP side and
//! the C core, with positions from the simulated mocap.

use std::time::Duration;

use crtp::thesis::{Controller, ControllerType, ThesisCommander};
use crtp::{Direction, Message};
use sim::params::THESIS_240MAH;
use tokio_util::sync::CancellationToken;

use super::world::lock;
use super::*;
use crate::scheduler::{ReplyMatcher, RequestOptions};

fn ms(n: u64) -> Duration {
    Duration::from_millis(n)
}

async fn start(n: usize, seed: u64) -> (SimFleet, CancellationToken) {
    let shutdown = CancellationToken::new();
    let f = SimFleet::start(n, seed, THESIS_240MAH, SimDongle::Pa, shutdown.clone())
        .await
        .unwrap();
    (f, shutdown)
}

fn encode(m: Message) -> Vec<u8> {
    m.to_bytes().unwrap().to_vec()
}

/// A port-10 request through the scheduler, its reply decoded.
async fn request(f: &SimFleet, cf: &SimCf, m: Controller) -> Controller {
    let bytes = encode(Message::Controller(m));
    let matcher = ReplyMatcher::echo_prefix(&bytes, 1).unwrap();
    let reply = f
        .handle_of(cf)
        .unwrap()
        .request(cf.id, &bytes, matcher, RequestOptions::default())
        .await
        .unwrap();
    match Message::decode(Direction::Downlink, &reply).unwrap() {
        Message::Controller(c) => c,
        other => panic!("not a controller reply: {other:?}"),
    }
}

fn setpoint(xyz: [f32; 3], base_thrust: u16) -> Vec<u8> {
    encode(Message::ThesisCommander(ThesisCommander::Setpoint {
        x_m: xyz[0],
        y_m: xyz[1],
        z_m: xyz[2],
        yaw_rad: 0.0,
        base_thrust,
        reset_controllers: false,
        // The test's climb is a takeoff: every setpoint may arm.
        arm: true,
        reserved_flags: 0,
    }))
}

/// True position (NED) of vehicle `v`.
fn truth(f: &SimFleet, v: usize) -> [f64; 3] {
    let p = lock(&f.world)
        .fleet()
        .world()
        .truth(v)
        .unwrap()
        .body
        .position_ned_m;
    [p.x, p.y, p.z]
}

/// Table 4.1 on every CF at once: thrust controller on (port 10 ch 2), then base thrust 19000
/// for 1 s, 54000 until 0.3 m above the start, then 50000, setpoint `height` above the start.
/// Returns the setpoints (NED).
async fn takeoff(f: &SimFleet, height: f64) -> Vec<[f32; 3]> {
    let mut sps = Vec::new();
    for cf in &f.cfs {
        let r = request(f, cf, Controller::ThrustControl { enable: true }).await;
        assert!(
            matches!(r, Controller::ThrustControlReply { enable: true, .. }),
            "{r:?}"
        );
        let p = truth(f, cf.vehicle);
        sps.push([p[0] as f32, p[1] as f32, (p[2] - height) as f32]);
    }
    let starts: Vec<f64> = f.cfs.iter().map(|c| truth(f, c.vehicle)[2]).collect();
    let set_all = |thrusts: &[u16]| {
        for ((cf, sp), t) in f.cfs.iter().zip(&sps).zip(thrusts) {
            f.handle_of(cf)
                .unwrap()
                .set_setpoint(cf.id, &setpoint(*sp, *t))
                .unwrap();
        }
    };
    let n = f.cfs.len();
    set_all(&vec![19000; n]);
    tokio::time::sleep(ms(1000)).await;
    let mut thrust = vec![54000; n];
    set_all(&thrust);
    // 0.3 m up or 3 s, whichever first; each CF switches on its own.
    for _ in 0..300 {
        tokio::time::sleep(ms(10)).await;
        let mut changed = false;
        for (k, cf) in f.cfs.iter().enumerate() {
            if thrust[k] == 54000 && starts[k] - truth(f, cf.vehicle)[2] >= 0.3 {
                thrust[k] = 50000;
                changed = true;
            }
        }
        if changed {
            set_all(&thrust);
        }
        if thrust.iter().all(|t| *t == 50000) {
            break;
        }
    }
    assert!(thrust.iter().all(|t| *t == 50000), "did not climb 0.3 m");
    sps
}

/// Largest distance from each CF to its setpoint, sampled every 50 ms over `over`.
async fn worst_error(f: &SimFleet, sps: &[[f32; 3]], over: Duration) -> f64 {
    let mut worst: f64 = 0.0;
    let steps = over.as_millis() / 50;
    for _ in 0..steps {
        tokio::time::sleep(ms(50)).await;
        for (cf, sp) in f.cfs.iter().zip(sps) {
            let p = truth(f, cf.vehicle);
            let d = ((p[0] - f64::from(sp[0])).powi(2)
                + (p[1] - f64::from(sp[1])).powi(2)
                + (p[2] - f64::from(sp[2])).powi(2))
            .sqrt();
            worst = worst.max(d);
        }
    }
    worst
}

#[tokio::test(start_paused = true)]
async fn positions_reach_the_core_at_100_hz() {
    let (f, shutdown) = start(1, 7).await;
    tokio::time::sleep(ms(2000)).await;
    let cf = &f.cfs[0];
    let stats = f.handles[0].stats_now().await.unwrap();
    let s = &stats.cfs[&cf.id];
    // 2 s at 100 Hz, less the model's 1 % dropouts and the first frame's latency.
    assert!(
        (185..=201).contains(&s.positions_sent),
        "{}",
        s.positions_sent
    );
    // Alone on its radio: unicast port 12 ch 0.
    assert_eq!(s.positions_unicast, s.positions_sent);
    let w = lock(&f.world);
    let log = w.fleet().crazyflie(0).unwrap().core().log();
    assert!(log.have_position);
    let t = w.fleet().world().truth(0).unwrap().body.position_ned_m;
    let p = log.position_ned_m;
    let d = ((f64::from(p[0]) - t.x).powi(2)
        + (f64::from(p[1]) - t.y).powi(2)
        + (f64::from(p[2]) - t.z).powi(2))
    .sqrt();
    assert!(d < 0.01, "core position {p:?}, truth {t:?}");
    assert!(w.fleet().crazyflie(0).unwrap().counters().rx_packets >= 185);
    drop(w);
    shutdown.cancel();
}

#[tokio::test(start_paused = true)]
async fn port_10_request_gets_the_c_core_reply() {
    let (f, shutdown) = start(1, 7).await;
    let r = request(&f, &f.cfs[0], Controller::TypeQuery {}).await;
    assert_eq!(
        r,
        Controller::TypeReply {
            controller: ControllerType::Pid
        }
    );
    shutdown.cancel();
}

#[tokio::test(start_paused = true)]
async fn thesis_takeoff_climbs_and_hovers() {
    let (f, shutdown) = start(1, 3).await;
    let sps = takeoff(&f, 0.5).await;
    // Table 4.1's final 50000 is above this profile's hover thrust: the vehicle overshoots
    // (to about 1.1 m) and the core's z integrator brings it down to the setpoint in about
    // 15 s (virtual: the whole test takes well under a second of CPU).
    tokio::time::sleep(ms(16_000)).await;
    let worst = worst_error(&f, &sps, ms(3000)).await;
    assert!(worst < 0.05, "hover error {worst} m");
    // The ground's setpoints flew it: the stock-input emulation never switched the motors on
    // itself, and no gap in the ground's setpoints left it room to.
    {
        let mut w = lock(&f.world);
        let c = w.fleet_mut().crazyflie_mut(0).unwrap();
        assert!(!c.motors_enabled());
        assert_eq!(c.counters().ground_setpoint_lapses, 0);
    }
    shutdown.cancel();
}

#[tokio::test(start_paused = true)]
async fn four_on_one_radio_hover_on_packed_broadcast_positions() {
    let (f, shutdown) = start(4, 11).await;
    assert_eq!(f.handles.len(), 1);
    let sps = takeoff(&f, 0.5).await;
    // Table 4.1's final 50000 is above this profile's hover thrust: the vehicle overshoots
    // (to about 1.1 m) and the core's z integrator brings it down to the setpoint in about
    // 15 s (virtual: the whole test takes well under a second of CPU).
    tokio::time::sleep(ms(16_000)).await;
    let worst = worst_error(&f, &sps, ms(3000)).await;
    assert!(worst < 0.05, "hover error {worst} m");
    let stats = f.handles[0].stats_now().await.unwrap();
    for cf in &f.cfs {
        let s = &stats.cfs[&cf.id];
        assert!(
            s.positions_broadcast > 0 && s.positions_broadcast >= 10 * s.positions_unicast,
            "{cf:?}: {s:?}"
        );
    }
    shutdown.cancel();
}

fn core_error(f: &SimFleet, v: usize) -> f64 {
    let w = lock(&f.world);
    let log = w.fleet().crazyflie(v).unwrap().core().log();
    assert!(log.have_position);
    let t = w.fleet().world().truth(v).unwrap().body.position_ned_m;
    let p = log.position_ned_m.map(f64::from);
    ((p[0] - t.x).powi(2) + (p[1] - t.y).powi(2) + (p[2] - t.z).powi(2)).sqrt()
}

#[tokio::test(start_paused = true)]
async fn six_on_two_radios_each_on_its_own_channel() {
    let (f, shutdown) = start(6, 2).await;
    assert_eq!(f.handles.len(), 2);
    let channels: Vec<u8> = f.cfs.iter().map(|c| c.target.channel.get()).collect();
    assert_eq!(channels, [80, 80, 80, 80, 82, 82]);
    tokio::time::sleep(ms(500)).await;
    for cf in &f.cfs {
        assert!(core_error(&f, cf.vehicle) < 0.01, "{}", cf.name);
    }
    let exits = f.stop(&shutdown).await;
    assert_eq!(exits, vec![Some(SchedulerExit::Shutdown); 2]);
}

#[tokio::test(start_paused = true)]
async fn stock_positions_are_sent_in_enu() {
    // Stock packed positions (localization port, ENU): the sim's stock side turns them back
    // into NED for the core, so the core's position matches the truth only if radiod's frame
    // map was right.
    let shutdown = CancellationToken::new();
    let mut cfg = SimFleetConfig::new(4, 4, THESIS_240MAH, SimDongle::Cr2Inline);
    cfg.position_format = PositionFormat::StockPacked;
    let f = SimFleet::start_with(cfg, shutdown.clone()).await.unwrap();
    tokio::time::sleep(ms(500)).await;
    // Some vehicle of the 2 × 2 grid is off the x axis, so that a sign error in y shows.
    assert!(f.cfs.iter().any(|c| truth(&f, c.vehicle)[1].abs() > 0.1));
    for cf in &f.cfs {
        assert!(core_error(&f, cf.vehicle) < 0.01, "{}", cf.name);
    }
    let stats = f.handles[0].stats_now().await.unwrap();
    assert!(stats.cfs.values().all(|s| s.positions_broadcast > 0));
    f.stop(&shutdown).await;
}

#[tokio::test(start_paused = true)]
async fn hovers_through_a_lossy_link() {
    // 10 % of packets lost on every link (broadcast copies per receiver too): positions and
    // setpoints are latest-wins, so losing some costs freshness, not correctness.
    let shutdown = CancellationToken::new();
    let mut cfg = SimFleetConfig::new(4, 9, THESIS_240MAH, SimDongle::Pa);
    cfg.link = RadioLoss {
        packet_loss: 0.1,
        ack_loss: 0.05,
    };
    let f = SimFleet::start_with(cfg, shutdown.clone()).await.unwrap();
    let sps = takeoff(&f, 0.5).await;
    tokio::time::sleep(ms(16_000)).await;
    let worst = worst_error(&f, &sps, ms(3000)).await;
    assert!(worst < 0.05, "hover error {worst} m");
    f.stop(&shutdown).await;
}

/// What would show a watchdog on board tripping: the core's position-watchdog fallbacks and
/// cuts, and gaps of more than 500 ms in the ground's port-12 setpoints
/// (`ground_setpoint_lapses`).
fn watchdog_trips(f: &SimFleet) -> Vec<(u32, u32, u64)> {
    let w = lock(&f.world);
    f.cfs
        .iter()
        .map(|cf| {
            let c = w.fleet().crazyflie(cf.vehicle).unwrap();
            let log = c.core().log();
            (
                log.watchdog_fallbacks,
                log.watchdog_cuts,
                c.counters().ground_setpoint_lapses,
            )
        })
        .collect()
}

#[tokio::test(start_paused = true)]
async fn thirty_percent_loss_each_way_never_trips_a_watchdog_on_board() {
    // docs/daemon.md, "Re-sends under loss", has the arithmetic this checks.
    let shutdown = CancellationToken::new();
    let mut cfg = SimFleetConfig::new(4, 11, THESIS_240MAH, SimDongle::Pa);
    cfg.link = RadioLoss {
        packet_loss: 0.3,
        ack_loss: 0.3,
    };
    let f = SimFleet::start_with(cfg, shutdown.clone()).await.unwrap();
    let _ = takeoff(&f, 0.5).await;
    // A minute of hover on held setpoints (nothing new is set: only re-sends keep them).
    tokio::time::sleep(ms(60_000)).await;
    let trips = watchdog_trips(&f);
    assert!(trips.iter().all(|t| *t == (0, 0, 0)), "{trips:?}");
    for cf in &f.cfs {
        assert!(truth(&f, cf.vehicle)[2] < -0.4, "{} came down", cf.name);
    }
    f.stop(&shutdown).await;
}

/// `radiod --sim N` runs the same code on the real clock.
#[tokio::test]
async fn runs_in_real_time_too() {
    let (f, shutdown) = start(1, 1).await;
    tokio::time::sleep(ms(300)).await;
    let stats = f.handles[0].stats_now().await.unwrap();
    let sent = stats.cfs[&f.cfs[0].id].positions_sent;
    assert!(sent >= 10, "{sent}");
    let now = lock(&f.world).fleet().now();
    assert!(now >= sim::SimTime::from_millis(250), "{now}");
    f.stop(&shutdown).await;
}

async fn run_scenario(seed: u64) -> u64 {
    let (f, shutdown) = start(2, seed).await;
    let _ = takeoff(&f, 0.4).await;
    tokio::time::sleep(ms(1000)).await;
    let h = lock(&f.world).state_hash();
    shutdown.cancel();
    for j in f.schedulers {
        let _ = j.await;
    }
    h
}

#[tokio::test(start_paused = true)]
async fn same_seed_same_world() {
    let a = run_scenario(5).await;
    let b = run_scenario(5).await;
    let c = run_scenario(6).await;
    assert_eq!(a, b);
    assert_ne!(a, c);
}

async fn start_with_faults(n: usize, seed: u64, specs: &[&str]) -> (SimFleet, CancellationToken) {
    let shutdown = CancellationToken::new();
    let mut cfg = SimFleetConfig::new(n, seed, THESIS_240MAH, SimDongle::Pa);
    for s in specs {
        cfg.faults
            .faults
            .push(sim::fault::ScheduledFault::parse_spec(s).unwrap());
    }
    let f = SimFleet::start_with(cfg, shutdown.clone()).await.unwrap();
    (f, shutdown)
}

async fn positions_sent(f: &SimFleet, k: usize) -> u64 {
    let cf = &f.cfs[k];
    let stats = f.handle_of(cf).unwrap().stats_now().await.unwrap();
    stats.cfs[&cf.id].positions_sent
}

#[tokio::test(start_paused = true)]
async fn a_mocap_cut_stops_one_vehicles_positions_for_its_duration() {
    let (f, shutdown) = start_with_faults(2, 7, &["mocap-cut:cf1@500ms+1s"]).await;
    tokio::time::sleep(ms(600)).await;
    let (a1, b1) = (positions_sent(&f, 0).await, positions_sent(&f, 1).await);
    tokio::time::sleep(ms(800)).await;
    let (a2, b2) = (positions_sent(&f, 0).await, positions_sent(&f, 1).await);
    // At most the frame already in the pipeline when the cut began.
    assert!(
        a2 - a1 <= 2,
        "cf1 sent {} positions during its cut",
        a2 - a1
    );
    assert!(b2 - b1 >= 70, "cf2 is not cut: {}", b2 - b1);
    tokio::time::sleep(ms(500)).await;
    assert!(positions_sent(&f, 0).await - a2 >= 20, "back after the cut");
    assert!(lock(&f.world).stats().mocap_frames_cut >= 90);
    f.stop(&shutdown).await;
}

#[tokio::test(start_paused = true)]
async fn a_reboot_and_a_battery_sag_happen_at_their_simulated_time() {
    let (f, shutdown) =
        start_with_faults(2, 7, &["reboot:cf2@1s", "battery-sag:cf1@1s+1s,drop_v=1"]).await;
    let volts = |f: &SimFleet| {
        lock(&f.world)
            .fleet()
            .world()
            .truth(0)
            .unwrap()
            .battery_voltage_v
    };
    tokio::time::sleep(ms(900)).await;
    let before = volts(&f);
    assert_eq!(lock(&f.world).stats().reboots, 0);
    tokio::time::sleep(ms(200)).await;
    assert!(
        (before - volts(&f) - 1.0).abs() < 0.01,
        "{before} → {}",
        volts(&f)
    );
    {
        let w = lock(&f.world);
        assert_eq!(w.stats().reboots, 1);
        assert_eq!(w.stats().faults_started, 2);
        // cf2 rebooted: its counters started again at 1 s.
        let rx = w.fleet().crazyflie(1).unwrap().counters().rx_packets;
        let rx_other = w.fleet().crazyflie(0).unwrap().counters().rx_packets;
        assert!(
            rx < rx_other / 2,
            "cf2 {rx} packets since its reboot, cf1 {rx_other}"
        );
    }
    tokio::time::sleep(ms(1000)).await;
    assert!((volts(&f) - before).abs() < 0.05, "the sag ended");
    f.stop(&shutdown).await;
}

fn rx(f: &SimFleet) -> u64 {
    lock(&f.world)
        .fleet()
        .crazyflie(0)
        .unwrap()
        .counters()
        .rx_packets
}

async fn acks(f: &SimFleet) -> u64 {
    let s = f.handles[0].stats_now().await.unwrap();
    s.cfs[&f.cfs[0].id].acks
}

// The faults start once the link is up (the scheduler's Safelink handshake is done).
#[tokio::test(start_paused = true)]
async fn uplink_loss_loses_every_packet_to_its_vehicle() {
    let (f, shutdown) =
        start_with_faults(1, 7, &["radio-loss:cf1@500ms+1s,direction=uplink,p=1"]).await;
    tokio::time::sleep(ms(510)).await;
    let (rx0, lost0) = (rx(&f), lock(&f.world).stats().packets_lost_to_faults);
    assert!(rx0 > 10, "the link came up: {rx0}");
    tokio::time::sleep(ms(900)).await;
    assert_eq!(rx(&f), rx0, "nothing reached cf1 during the fault");
    let lost = lock(&f.world).stats().packets_lost_to_faults - lost0;
    assert!(lost > 10, "{lost}");
    tokio::time::sleep(ms(1000)).await;
    assert!(rx(&f) > rx0 + 20, "the link is back: {}", rx(&f));
    f.stop(&shutdown).await;
}

#[tokio::test(start_paused = true)]
async fn ack_loss_lets_the_packets_through_but_no_ack_back() {
    let (f, shutdown) = start_with_faults(1, 7, &["radio-loss@500ms+1s,direction=ack,p=1"]).await;
    let dups = |f: &SimFleet| {
        lock(&f.world)
            .fleet()
            .crazyflie(0)
            .unwrap()
            .counters()
            .rx_duplicates
    };
    tokio::time::sleep(ms(510)).await;
    let (rx0, dup0, acks0) = (rx(&f), dups(&f), acks(&f).await);
    tokio::time::sleep(ms(900)).await;
    // cf1 hears the uplink: its first packet once, then the host's resends of it (no ack
    // came back, so the Safelink bit never moves on), which Safelink does not deliver again.
    assert!(rx(&f) <= rx0 + 1, "{} → {}", rx0, rx(&f));
    assert!(dups(&f) > dup0 + 10, "{} → {}", dup0, dups(&f));
    assert_eq!(acks(&f).await, acks0, "no ack came back");
    f.stop(&shutdown).await;
}

fn link_of(
    s: &crate::scheduler::SchedulerStats,
    f: &SimFleet,
) -> Option<crtp::safelink::LinkState> {
    s.cfs.get(&f.cfs[0].id).and_then(|c| c.link_state)
}

#[tokio::test(start_paused = true)]
async fn a_short_usb_error_is_retried_and_an_unplugged_dongle_is_reopened() {
    use crtp::safelink::LinkState;
    let (f, shutdown) = start_with_faults(
        1,
        7,
        &["usb-error@500ms+20ms,error=pipe", "dongle-unplug@1s+1s"],
    )
    .await;
    tokio::time::sleep(ms(800)).await;
    let s = f.handles[0].stats_now().await.unwrap();
    assert!(s.radio.usb_transient_errors > 0, "{:?}", s.radio);
    assert!(s.radio.usb_retries > 0, "{:?}", s.radio);
    assert_eq!(
        s.radio.unplugs, 0,
        "20 ms of errors is retried, not an unplug"
    );
    assert_eq!(link_of(&s, &f), Some(LinkState::Connected));

    tokio::time::sleep(ms(400)).await;
    let s = f.handles[0].stats_now().await.unwrap();
    assert!(s.radio.unplugged, "{:?}", s.radio);
    assert_eq!(s.radio.unplugs, 1);
    assert!(
        matches!(link_of(&s, &f), Some(LinkState::Lost { .. })),
        "{:?}",
        link_of(&s, &f)
    );

    // Plugged back at 2 s; looked for at most every 500 ms, then a fresh handshake.
    tokio::time::sleep(ms(1300)).await;
    let s = f.handles[0].stats_now().await.unwrap();
    assert!(!s.radio.unplugged, "{:?}", s.radio);
    assert_eq!((s.radio.unplugs, s.radio.replugs), (1, 1));
    assert!(s.radio.reopen_attempts >= 2, "{:?}", s.radio);
    assert_eq!(link_of(&s, &f), Some(LinkState::Connected));
    // The scheduler never stopped.
    let exits = f.stop(&shutdown).await;
    assert_eq!(exits, vec![Some(SchedulerExit::Shutdown)]);
}

async fn faulty_scenario(seed: u64) -> (u64, SimWorldStats) {
    let plan = sim::fault::FaultPlan::random(
        seed,
        2000,
        &[
            sim::fault::FaultKind::MocapCut,
            sim::fault::FaultKind::MocapGarbage,
            sim::fault::FaultKind::RadioLoss,
            sim::fault::FaultKind::Reboot,
            sim::fault::FaultKind::BatterySag,
        ],
        2,
    );
    let shutdown = CancellationToken::new();
    let mut cfg = SimFleetConfig::new(2, seed, THESIS_240MAH, SimDongle::Pa);
    cfg.faults = plan;
    let f = SimFleet::start_with(cfg, shutdown.clone()).await.unwrap();
    let _ = takeoff(&f, 0.4).await;
    tokio::time::sleep(ms(1000)).await;
    let (h, stats) = {
        let w = lock(&f.world);
        (w.state_hash(), w.stats())
    };
    f.stop(&shutdown).await;
    (h, stats)
}

#[tokio::test(start_paused = true)]
async fn same_seed_and_plan_same_world() {
    let (a, sa) = faulty_scenario(3).await;
    let (b, sb) = faulty_scenario(3).await;
    assert!(sa.faults_started > 0);
    assert_eq!((a, sa), (b, sb));
}

// ---------------------------------------------------------------------------------------------
// The pieces on their own.

mod unit {
    use std::time::Duration;

    use crtp::uri::{Address, DataRate, RadioChannel};
    use sim::crazyflie::fleet::address_of;
    use sim::crazyflie::{Fleet, FleetConfig, OnboardCore};
    use sim::firmware::{Firmware, FirmwareConfig};
    use sim::{SimTime, WorldConfig};

    use super::super::world::lock;
    use super::super::*;
    use crate::radio::sim::Air;

    fn fleet(n: usize, seed: u64) -> Fleet {
        Fleet::new(
            FleetConfig {
                world: WorldConfig {
                    vehicle_count: n,
                    seed,
                    ..WorldConfig::default()
                },
                mocap_feed: false,
                ..FleetConfig::default()
            },
            |i| -> Box<dyn OnboardCore> {
                Box::new(
                    Firmware::new(FirmwareConfig {
                        address_id: (address_of(i) & 0xFF) as u8,
                        ..FirmwareConfig::default()
                    })
                    .unwrap(),
                )
            },
        )
        .unwrap()
    }

    fn ch(n: u8) -> RadioChannel {
        RadioChannel::new(n).unwrap()
    }

    /// Vehicle 0 on channel 80, vehicle 1 on 82, both 2M.
    fn world(n: usize) -> SharedWorld {
        let f = fleet(n, 1);
        let air = (0..n)
            .map(|i| VehicleAir {
                address: Address::new(address_of(i)).unwrap(),
                channel: ch(80 + 2 * (i as u8 % 2)),
                rate: DataRate::Rate2M,
            })
            .collect();
        SimWorld::new(f, air).into_shared()
    }

    fn addr(i: usize) -> Address {
        Address::new(address_of(i)).unwrap()
    }

    #[tokio::test(start_paused = true)]
    async fn uplinks_honour_address_channel_and_rate() {
        let w = world(2);
        let mut air = FleetAir::new(w.clone());
        let t = Duration::from_millis(5);
        let null = [0xFFu8];
        assert!(air
            .uplink(t, addr(0), ch(80), DataRate::Rate2M, &null)
            .is_some());
        assert!(air
            .uplink(t, addr(1), ch(82), DataRate::Rate2M, &null)
            .is_some());
        // Wrong channel, wrong rate, nobody at the address.
        assert!(air
            .uplink(t, addr(0), ch(82), DataRate::Rate2M, &null)
            .is_none());
        assert!(air
            .uplink(t, addr(0), ch(80), DataRate::Rate1M, &null)
            .is_none());
        assert!(air
            .uplink(t, Address::DEFAULT, ch(80), DataRate::Rate2M, &null)
            .is_none());
        let g = lock(&w);
        assert_eq!(g.stats().uplinks_unanswered, 3);
        // The air answers from the world as its owner left it: it never steps it.
        assert_eq!(g.fleet().now(), SimTime::ZERO);
    }

    #[tokio::test(start_paused = true)]
    async fn broadcasts_reach_the_channel_and_the_loss_model_decides() {
        let w = world(4);
        let mut air = FleetAir::new(w.clone());
        // Vehicles 0 and 2 are on channel 80; the loss model drops vehicle 2's copy.
        let packet = [0xF3u8, 0x00];
        let mut asked = Vec::new();
        air.broadcast(
            Duration::from_millis(1),
            ch(80),
            DataRate::Rate2M,
            &packet,
            &mut |a| {
                asked.push(a);
                a != addr(2)
            },
        );
        // The loss model is asked once per listener, in vehicle order (its draws are seeded,
        // so the order is part of the run), and never for a vehicle on another channel.
        assert_eq!(asked, [addr(0), addr(2)]);
        let g = lock(&w);
        let heard: Vec<u64> = (0..4)
            .map(|i| g.fleet().crazyflie(i).unwrap().counters().rx_broadcasts)
            .collect();
        assert_eq!(heard, [1, 0, 0, 0]);
        assert_eq!(g.stats().broadcast_deliveries, 1);
    }

    #[tokio::test(start_paused = true)]
    async fn catch_up_is_bounded_and_keeps_no_lag() {
        let w = world(1);
        let mut g = lock(&w);
        assert_eq!(g.advance_to(Duration::from_millis(20)), Ok(20));
        // 25 s: 10 s are stepped, and the world is 14.98 s behind.
        let r = g.advance_to(Duration::from_secs(25));
        assert_eq!(
            r,
            Err(AdvanceError::Behind {
                behind: Duration::from_millis(14_980)
            })
        );
        assert_eq!(g.fleet().now(), SimTime::from_millis(10_020));
        assert_eq!(g.now(), Duration::from_millis(10_020));
        assert_eq!(g.stats().catch_ups, 1);
        // The next calls step on until the world is at the clock again: no offset is kept.
        let r = g.advance_to(Duration::from_secs(25));
        assert!(matches!(r, Err(AdvanceError::Behind { .. })), "{r:?}");
        assert_eq!(g.advance_to(Duration::from_millis(25_005)), Ok(4_985));
        assert_eq!(g.now(), Duration::from_millis(25_005));
        assert_eq!(g.stats().catch_ups, 2);
        // Going backwards steps nothing.
        assert_eq!(g.advance_to(Duration::from_secs(1)), Ok(0));
    }

    /// On a multi-threaded runtime the owner is a thread of its own: the world keeps stepping
    /// to the clock while the runtime's only worker is blocked (a task could not), and the
    /// owner ends on shutdown.
    #[tokio::test(flavor = "multi_thread", worker_threads = 1)]
    async fn on_a_multi_threaded_runtime_the_world_steps_beside_a_blocked_worker() {
        let w = world(2);
        let shutdown = tokio_util::sync::CancellationToken::new();
        let driver = SimFleetDriver::default().spawn(w.clone(), shutdown.clone());
        std::thread::sleep(Duration::from_millis(300));
        let now = lock(&w).fleet().now();
        assert!(now >= SimTime::from_millis(200), "{now}");
        shutdown.cancel();
        tokio::time::timeout(Duration::from_secs(5), driver)
            .await
            .expect("the owner ends on shutdown")
            .expect("the owner did not panic");
    }

    /// A simulated radio whose exchange finds the world locked (its owner stepping, or
    /// preempted mid-step) waits without holding its worker: on a runtime of one worker,
    /// another task still runs, and only that task lets the lock go. Were the exchange to
    /// block the worker on the lock, that task could not run before the holder gives up
    /// (10 s) and the test fails.
    #[tokio::test(flavor = "multi_thread", worker_threads = 1)]
    async fn a_radio_waiting_for_the_world_leaves_its_worker_to_other_tasks() {
        use crate::radio::sim::{SimRadio, SimRadioConfig};
        use crate::radio::{Radio, Target};

        let w = world(1);
        let (held_tx, held_rx) = std::sync::mpsc::channel();
        let (go_tx, go_rx) = std::sync::mpsc::channel::<()>();
        let holder = std::thread::spawn({
            let w = w.clone();
            move || {
                let _g = lock(&w);
                held_tx.send(()).unwrap();
                go_rx.recv_timeout(Duration::from_secs(10)).is_ok()
            }
        });
        held_rx.recv().unwrap();
        let air = FleetAir::new(w.clone());
        let exchange = tokio::spawn(async move {
            // Runs on the one worker once this task waits (or never, if it blocks).
            tokio::spawn(async move { go_tx.send(()).ok() });
            let mut radio = SimRadio::new(SimRadioConfig::default(), Box::new(air));
            let target = Target {
                channel: ch(80),
                rate: DataRate::Rate2M,
                address: addr(0),
            };
            radio.exchange(target, &[0xFF]).await
        });
        let reply = exchange.await.unwrap().unwrap();
        assert!(
            holder.join().unwrap(),
            "the exchange blocked the runtime's only worker while the world was locked"
        );
        assert!(reply.acked());
    }

    /// Every simulated radio of a layout gets a channel of its own that its dongle transmits
    /// on (a 2.0 stops at 100), so a large layout (`radiod --sim 1000`: 57 radios) has no
    /// radio that cannot transmit and no two radios sharing their broadcasts.
    #[test]
    fn each_simulated_radio_has_its_own_channel_within_its_dongle() {
        use crate::radio::sim::SimDongle;
        for (dongle, count) in [(SimDongle::Cr2Inline, 101), (SimDongle::Pa, 126)] {
            let max = dongle.max_tx_channel();
            let chans: Vec<u8> = (0..count)
                .map(|r| sim_channel(r, dongle).unwrap().get())
                .collect();
            let distinct: std::collections::BTreeSet<u8> = chans.iter().copied().collect();
            assert_eq!(distinct.len(), count, "{dongle:?}");
            assert!(chans.iter().all(|&c| c <= max), "{dongle:?}: {chans:?}");
            assert_eq!(sim_channel(count, dongle), None, "{dongle:?}");
            // The first radios keep the channels small layouts always had: 80, 82, …
            assert_eq!(&chans[..3], &[80, 82, 84]);
        }
        assert_eq!(sim_channel(10, SimDongle::Cr2Inline), Some(ch(100)));
        assert_eq!(sim_channel(11, SimDongle::Cr2Inline), Some(ch(0)));
        assert_eq!(sim_channel(22, SimDongle::Pa), Some(ch(124)));
    }

    #[tokio::test(start_paused = true)]
    async fn stepping_matches_fleet_step_bit_for_bit() {
        // One advance_to of 700 steps: calls of up to 32 steps (no fault held), against one
        // step per call.
        let w = world(2);
        let mut reference = fleet(2, 1);
        lock(&w).advance_to(Duration::from_millis(700)).unwrap();
        reference.run_until(SimTime::from_millis(700)).unwrap();
        assert_eq!(lock(&w).state_hash(), reference.world().state_hash());
        // And the mocap frames were kept for radiod instead of being lost.
        assert!(lock(&w).take_mocap(0).is_some());
        assert!(lock(&w).take_mocap(0).is_none());
    }
}

#[test]
fn the_takeoff_trim_sets_only_final_steps_and_follows_the_vehicle() {
    use crate::config::{TakeoffRoutine, TakeoffStep, Until};
    let battery = sim::BatteryConfig::default();
    let light = hover_trim(&sim::params::THESIS_240MAH, &battery);
    let heavy = hover_trim(&sim::params::THESIS_380MAH, &battery);
    assert!(light < heavy, "{light} {heavy}");
    assert!(heavy < 50_000, "table 4.1's 50000 is above both: {heavy}");
    let mut c = Config::sim(2);
    c.takeoff.insert(
        "open".to_owned(),
        TakeoffRoutine {
            steps: vec![TakeoffStep {
                base_thrust: 30_000,
                until: Some(Until::ElapsedS(1.0)),
            }],
        },
    );
    trim_takeoff(&mut c, light);
    let table: Vec<u16> = c.takeoff["default"]
        .steps
        .iter()
        .map(|s| s.base_thrust)
        .collect();
    assert_eq!(table, vec![19_000, 54_000, light]);
    assert_eq!(
        c.takeoff["open"].steps[0].base_thrust, 30_000,
        "no final step, untouched"
    );
}

/// `Config::sim` and the shipped configs that fly simulated vehicles (`sim.toml` in process,
/// `cfsim.toml` over UDP; both the default `thesis-240mah` at a full battery) end their
/// takeoffs at that vehicle's hover thrust, as `radiod --sim` trims its own: table 4.1's 50000
/// made a 0.5 m takeoff climb to about 0.9 m. (`lab.toml` flies real vehicles, whose trim only
/// a first flight's log gives.)
#[test]
fn the_shipped_simulated_configs_are_trimmed() {
    let want = hover_trim(&THESIS_240MAH, &sim::BatteryConfig::default());
    assert_eq!(crate::config::SIM_HOVER_BASE_THRUST, want);
    let routine = &Config::sim(1).takeoff[crate::config::DEFAULT_TAKEOFF];
    assert_eq!(routine.steps.last().map(|s| s.base_thrust), Some(want));
    let examples = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../examples");
    for file in ["sim.toml", "cfsim.toml"] {
        let c = Config::load(examples.join(file)).unwrap_or_else(|e| panic!("{file}: {e}"));
        assert!(!c.takeoff.is_empty(), "{file}: no takeoff routine");
        for (name, routine) in &c.takeoff {
            let last = routine.steps.last().expect("a step");
            assert!(last.until.is_none(), "{file}: {name} ends with a condition");
            assert_eq!(
                last.base_thrust, want,
                "{file}: [takeoff.{name}]'s final base_thrust is not the hover trim"
            );
        }
    }
}
