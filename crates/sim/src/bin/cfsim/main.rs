//! `cfsim`: N simulated Crazyflies in real time, each served to cflib over UDP.
//!
//! Vehicle `i` (`cf1`..`cfN`) listens on `--bind`:`19850 + i` and speaks cflib's `udp://` wire
//! protocol: one CRTP packet per datagram, header byte first, no framing (cflib 0.1.34's
//! `cflib/crtp/udpdriver.py`; its scan probes with a bare `0xFF` null packet and only needs an
//! answer). Replies go to the address the last datagram came from.
//!
//! UDP mode is full duplex, unlike the radio: there is no ack to carry downlink packets, so
//! they are sent as soon as the vehicle produces them (the library's half-duplex
//! `Crazyflie::exchange` is for radiod's radio model).
//!
//! The loop paces the sans-IO [`sim::crazyflie::Fleet`] against the wall clock (`--speed` ×
//! real time); this binary is the only place with a clock, sockets or signals. A fleet the
//! machine cannot step that fast runs slower than asked, and says so on stderr ([`pace`]).
//! Each vehicle's position data comes from the sim's motion-capture model unless
//! `--no-mocap-feed`.
//!
//! With `--natnet ADDR` and/or `--vrpn ADDR` the same mocap frames (true pose plus the
//! world's mocap noise, latency and dropouts) are also streamed as rigid bodies `cf1`..`cfN`,
//! z up, by a NatNet and a VRPN server ([`mocap_net`], [`sim::mocap_stream`]).
//!
//! `--fault-plan FILE` and `--fault SPEC` inject the faults that make sense without a dongle
//! (`sim::fault`, `docs/faults.md`), on the world's clock: mocap cuts and NaN, stale or
//! out-of-order garbage on the NatNet/VRPN output (the vehicles' own `--mocap-feed` is not
//! cut), radio loss as UDP loss (`uplink`: datagrams to the vehicle, `downlink`/`ack`:
//! datagrams from it), reboots and battery sags. The other kinds (dongle, USB, names, a client
//! vanishing) are refused at start.

mod mocap_net;
mod pace;

use anyhow::{bail, Context, Result};
use clap::Parser;
use sim::crazyflie::fleet::firmware_config_of;
use sim::crazyflie::{Fleet, FleetConfig};
use sim::fault::{FaultInjector, FaultPlan, LossDirection, ScheduledFault};
use sim::firmware::Firmware;
use sim::mocap_stream::MocapStream;
use sim::{SimTime, UwbConfig, Vec3, WorldConfig};
use std::net::{SocketAddr, UdpSocket};
use std::sync::mpsc;
use std::time::{Duration, Instant};

/// Simulated Crazyflies for cflib (`udp://HOST:19850`, `udp://HOST:19851`, …).
#[derive(Parser, Debug)]
#[command(version, about)]
struct Args {
    /// Number of vehicles (cf1..cfN).
    #[arg(long, default_value_t = 1)]
    count: usize,
    /// Threads that step the world (default: the machine's parallelism, at most 64). A world
    /// uses one per 32 vehicles at most; the count never changes the flight.
    #[arg(long, value_parser = clap::value_parser!(u16).range(1..=64))]
    threads: Option<u16>,
    /// World seed (noise, biases); the same seed and inputs replay the same flight.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Vehicle profile: thesis-none, thesis-240mah, thesis-380mah, cf2x, cf2-realistic (the
    /// 240 mAh vehicle with rotor drag, ground effect and a seeded motor spread), or a profile
    /// file (`sysid profile`'s TOML; a name is looked up first).
    #[arg(long, default_value = "thesis-240mah")]
    profile: String,
    /// Localization target for UWB ranging, `x,y,z` in metres, cflib's frame (z up).
    #[arg(long, value_parser = parse_xyz)]
    target: Option<[f64; 3]>,
    /// Do not feed positions from the sim's mocap: wait for external positions (port 6).
    #[arg(long)]
    no_mocap_feed: bool,
    /// Address to bind the vehicles' UDP sockets to.
    #[arg(long, default_value = "127.0.0.1")]
    bind: String,
    /// UDP port of cf1; cfN listens on `base_port + N - 1`.
    #[arg(long, default_value_t = 19850)]
    base_port: u16,
    /// Simulated seconds per wall-clock second.
    #[arg(long, default_value_t = 1.0)]
    speed: f64,
    /// Vehicles start on the floor on a grid with this spacing (m).
    #[arg(long, default_value_t = 0.5)]
    spacing: f64,
    /// Serve the vehicles' mocap poses over NatNet: the command socket's address
    /// (e.g. `127.0.0.1:1510`); frames go unicast to each client's `--natnet-data-port`.
    #[arg(long, value_name = "ADDR")]
    natnet: Option<SocketAddr>,
    /// The data port announced in SERVERINFO, where clients receive frames.
    #[arg(long, default_value_t = 1511)]
    natnet_data_port: u16,
    /// Serve the vehicles' mocap poses over VRPN (TCP and UDP callback on this address,
    /// e.g. `127.0.0.1:3883`): trackers `cf1`..`cfN`.
    #[arg(long, value_name = "ADDR")]
    vrpn: Option<SocketAddr>,
    /// A fault plan (TOML `[[fault]]` tables or JSON; docs/faults.md).
    #[arg(long, value_name = "FILE")]
    fault_plan: Option<std::path::PathBuf>,
    /// One fault, `KIND[:TARGET]@AT[+DURATION][,KEY=VALUE]...` (docs/faults.md), e.g.
    /// `mocap-cut:cf2@5s+2s`. Repeatable; added to --fault-plan's.
    #[arg(long = "fault", value_name = "SPEC", value_parser = parse_fault)]
    faults: Vec<ScheduledFault>,
}

fn parse_fault(s: &str) -> Result<ScheduledFault, String> {
    ScheduledFault::parse_spec(s).map_err(|e| e.to_string())
}

/// The faults cfsim can apply (no dongle here, and its stream's body names are fixed).
fn check_fault(f: &ScheduledFault) -> Result<()> {
    use sim::fault::{Fault, Garbage};
    match &f.fault {
        Fault::DongleUnplug | Fault::UsbError { .. } => {
            bail!(
                "{}: cfsim has no dongle (radiod --sim injects it)",
                f.to_spec()
            )
        }
        Fault::ClientVanish => bail!("{}: a client's action, not cfsim's", f.to_spec()),
        Fault::MocapGarbage {
            garbage: Garbage::WrongName | Garbage::DuplicateName,
            ..
        } => bail!(
            "{}: cfsim's mocap stream names its bodies cf1..cfN (radiod --sim injects it)",
            f.to_spec()
        ),
        _ => Ok(()),
    }
}

/// Reboots due and every vehicle's battery sag, at the start of a step.
fn apply_faults(faults: &mut FaultInjector, fleet: &mut Fleet) -> Result<()> {
    let now = fleet.now();
    while let Some((id, f)) = faults.poll_due(now) {
        eprintln!("cfsim: fault {id} at {now}: {}", f.to_spec());
        if let sim::fault::Fault::Reboot { target } = &f.fault {
            if let Some(v) = faults.vehicle_of(target) {
                fleet.crazyflie_mut(v)?.reboot(now);
            }
        }
    }
    for i in 0..fleet.len() {
        let sag = faults.battery_sag_v(now, i);
        fleet.world_mut().set_battery_fault_drop_v(i, sag)?;
    }
    Ok(())
}

/// A profile file's text, at most `sim::profile_file::MAX_FILE_BYTES`.
fn read_profile_file(path: &std::path::Path) -> std::io::Result<String> {
    use std::io::Read;
    let mut text = String::new();
    std::fs::File::open(path)?
        .take(sim::profile_file::MAX_FILE_BYTES + 1)
        .read_to_string(&mut text)?;
    if text.len() as u64 > sim::profile_file::MAX_FILE_BYTES {
        return Err(std::io::Error::new(
            std::io::ErrorKind::InvalidData,
            "too large for a profile file",
        ));
    }
    Ok(text)
}

fn parse_xyz(s: &str) -> Result<[f64; 3], String> {
    let v: Vec<f64> = s
        .split(',')
        .map(|p| p.trim().parse::<f64>().map_err(|e| e.to_string()))
        .collect::<Result<_, _>>()?;
    match v.as_slice() {
        [x, y, z] if v.iter().all(|c| c.is_finite()) => Ok([*x, *y, *z]),
        _ => Err("expected three finite numbers x,y,z".into()),
    }
}

/// Most datagrams taken from one socket per loop turn, so one flooding client cannot starve
/// the simulation (the rest wait in the OS buffer).
const MAX_RX_PER_TURN: usize = 64;
/// Most steps run per loop turn when the sim has fallen behind the wall clock; past that it
/// runs slower than asked instead of freezing the sockets.
const MAX_STEPS_PER_TURN: usize = 50;

fn main() -> Result<()> {
    let args = Args::parse();
    if !(args.speed.is_finite() && args.speed > 0.0) {
        bail!("--speed must be a positive number");
    }
    let profile = sim::profile_file::profile_from_arg(&args.profile, read_profile_file)?;
    eprintln!(
        "cfsim: profile {}: {} kg, hover at {:.1} rad/s per rotor",
        args.profile,
        profile.mass_kg,
        profile.hover_rotor_speed_rad_s()
    );
    let world = WorldConfig {
        profile,
        vehicle_count: args.count,
        seed: args.seed,
        grid_spacing_m: args.spacing,
        uwb: args.target.map(|[x, y, z]| UwbConfig {
            target_position_ned_m: Vec3::new(x, -y, -z),
            ..UwbConfig::default()
        }),
        threads: match args.threads {
            Some(n) => usize::from(n),
            None => std::thread::available_parallelism()
                .map_or(1, |n| n.get())
                .min(sim::world::MAX_THREADS),
        },
        ..WorldConfig::default()
    };
    let mut build_error = None;
    let mut fleet = Fleet::new(
        FleetConfig {
            world,
            mocap_feed: !args.no_mocap_feed,
            ..FleetConfig::default()
        },
        |i| match Firmware::new(firmware_config_of(i)) {
            Ok(fw) => Box::new(fw),
            Err(e) => {
                build_error.get_or_insert(e);
                Box::new(sim::crazyflie::NullCore::default())
            }
        },
    )
    .context("building the world")?;
    if let Some(e) = build_error {
        bail!("the firmware core would not start: {e}");
    }

    let mut sockets = Vec::with_capacity(fleet.len());
    for i in 0..fleet.len() {
        let port = u16::try_from(usize::from(args.base_port) + i).context("port out of range")?;
        let s = UdpSocket::bind((args.bind.as_str(), port))
            .with_context(|| format!("binding {}:{port}", args.bind))?;
        s.set_nonblocking(true)?;
        eprintln!(
            "cfsim: {} on udp://{}:{port}",
            fleet.world().vehicle_name(i)?,
            args.bind
        );
        sockets.push(s);
    }
    let mut peers: Vec<Option<SocketAddr>> = vec![None; fleet.len()];
    let names = (0..fleet.len())
        .map(|i| fleet.world().vehicle_name(i).map(str::to_owned))
        .collect::<Result<Vec<_>, _>>()?;
    let mut plan = match &args.fault_plan {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("--fault-plan {}", path.display()))?;
            FaultPlan::parse(&text).with_context(|| format!("--fault-plan {}", path.display()))?
        }
        None => FaultPlan::default(),
    };
    plan.faults.extend(args.faults.iter().cloned());
    for f in &plan.faults {
        check_fault(f)?;
    }
    let mut faults =
        FaultInjector::with_plan(sim::fault::injector_seed(args.seed), names.clone(), &plan)?;
    let mut previous_capture: Vec<Option<SimTime>> = vec![None; fleet.len()];
    let mut stream = MocapStream::new(names.clone());
    let mut natnet = match args.natnet {
        Some(addr) => {
            let n = mocap_net::NatNetOut::bind(addr, args.natnet_data_port, stream.model_def())?;
            eprintln!(
                "cfsim: natnet commands on {addr}, frames to <client ip>:{} (NatNet 4.1, unicast, z up)",
                args.natnet_data_port
            );
            Some(n)
        }
        None => None,
    };
    let mut vrpn = match args.vrpn {
        Some(addr) => {
            let v = mocap_net::VrpnOut::bind(addr, names)?;
            eprintln!("cfsim: vrpn trackers cf1.. on {addr} (TCP or UDP callback, z up)");
            Some(v)
        }
        None => None,
    };
    let (stop_tx, stop_rx) = mpsc::sync_channel::<()>(1);
    shutdown_signal(stop_tx)?;
    eprintln!("cfsim: running at {}x real time; Ctrl-C stops", args.speed);
    eprintln!("cfsim: ready");

    let start = Instant::now();
    let dt_ns = fleet.world().dt_ns();
    let mut buf = [0u8; 64];
    let mut send_errors = 0u64;
    let mut pace = pace::Pace::default();
    loop {
        if stop_rx.try_recv().is_ok() {
            break;
        }
        for (i, s) in sockets.iter().enumerate() {
            for _ in 0..MAX_RX_PER_TURN {
                match s.recv_from(&mut buf) {
                    Ok((n, from)) => {
                        let Some(bytes) = buf.get(..n) else { break };
                        if faults.drop_packet(fleet.now(), i, LossDirection::Uplink) {
                            continue;
                        }
                        if let (Some(p), Some(peer)) = (peers.get_mut(i), Some(from)) {
                            *p = Some(peer);
                        }
                        if let Some(reply) = handle_datagram(&mut fleet, i, bytes)? {
                            if !faults.drop_packet(fleet.now(), i, LossDirection::Downlink) {
                                let _ = s.send_to(&reply, from);
                            }
                        }
                    }
                    Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => break,
                    // ICMP port unreachable from a client that went away, and the like.
                    Err(_) => break,
                }
            }
        }
        let wall = start.elapsed();
        if let Some(n) = natnet.as_mut() {
            n.poll(wall);
        }
        if let Some(v) = vrpn.as_mut() {
            v.poll();
        }
        let wall_ns = (wall.as_secs_f64() * args.speed * 1e9) as u64;
        let mut steps = 0;
        while fleet.now() < SimTime(wall_ns) && steps < MAX_STEPS_PER_TURN {
            apply_faults(&mut faults, &mut fleet)?;
            let t = fleet.now();
            let (faults, previous) = (&faults, &mut previous_capture);
            fleet
                .step_with_mocap(|i, f| {
                    if faults.mocap_cut(t, i) {
                        return;
                    }
                    let mut f = *f;
                    if let Some(g) = faults.mocap_garbage(t, i) {
                        g.garble(&mut f, previous.get(i).copied().flatten());
                    }
                    if let Some(p) = previous.get_mut(i) {
                        *p = Some(f.captured_at);
                    }
                    stream.handle_frame(i, &f);
                })
                .context("simulation diverged")?;
            steps += 1;
            // One stream frame per capture, sent when the world delivers it.
            if let Some(frame) = stream.poll_frame(fleet.now()) {
                if let Some(n) = natnet.as_mut() {
                    n.emit(&frame, wall)?;
                }
                if let Some(v) = vrpn.as_mut() {
                    v.emit(&frame);
                }
            }
        }
        for (i, s) in sockets.iter().enumerate() {
            let Some(peer) = peers.get(i).copied().flatten() else {
                continue; // nobody to send to: packets wait in the vehicle's bounded queue
            };
            while let Some(p) = fleet.poll_downlink(i)? {
                if faults.drop_packet(fleet.now(), i, LossDirection::Downlink) {
                    continue;
                }
                if s.send_to(&p.to_bytes(), peer).is_err() {
                    send_errors += 1;
                }
            }
        }
        let sim_ns = fleet.now().as_nanos();
        if let Some(e) = pace.observe(wall.as_nanos() as u64, wall_ns, sim_ns) {
            eprintln!("{}", pace::Pace::message(e, fleet.len(), args.speed));
        }
        if steps == 0 {
            // Ahead of the wall clock: wait about one step.
            let ns = (dt_ns as f64 / args.speed) as u64;
            std::thread::sleep(Duration::from_nanos(ns.clamp(100_000, 2_000_000)));
        }
    }
    let wall = start.elapsed().as_secs_f64();
    eprintln!(
        "cfsim: stopped at {} after {wall:.1} s of wall time ({:.2}x real time; asked {}x)",
        fleet.now(),
        fleet.now().as_nanos() as f64 / 1e9 / wall.max(1e-9),
        args.speed
    );
    for i in 0..fleet.len() {
        let c = fleet.crazyflie(i)?.counters();
        eprintln!(
            "cfsim: {}: rx {} (decode errors {}, unsupported {}), tx {} (log dropped {}, other dropped {})",
            fleet.world().vehicle_name(i)?,
            c.rx_packets,
            c.rx_decode_errors,
            c.rx_unsupported,
            c.tx_packets,
            c.tx_log_dropped,
            c.tx_other_dropped
        );
    }
    if let Some(n) = &natnet {
        if n.bad_commands() > 0 {
            eprintln!(
                "cfsim: natnet: {} commands did not decode",
                n.bad_commands()
            );
        }
    }
    if send_errors > 0 {
        eprintln!("cfsim: {send_errors} datagrams could not be sent");
    }
    Ok(())
}

/// One datagram for vehicle `i`. Every packet goes to the vehicle, nulls included: over the
/// radio any packet is link activity, and the vehicle drops its log blocks after 1 s without
/// any (radiod's poll-only periods, a cflib client between requests). A bare null packet
/// (cflib's scan probe, radiod's liveness probe) also wants an answer at once: `0xF3`.
fn handle_datagram(fleet: &mut Fleet, i: usize, bytes: &[u8]) -> Result<Option<[u8; 1]>> {
    fleet.handle_uplink(i, bytes)?;
    Ok(bytes
        .first()
        .is_some_and(|b| b & 0xF3 == 0xF3)
        .then_some([0xF3]))
}

/// SIGINT and SIGTERM tell the loop to stop through `stop` (the `ctrlc` crate's handler thread;
/// its `termination` feature adds SIGTERM). A second signal while stopping is ignored.
fn shutdown_signal(stop: mpsc::SyncSender<()>) -> anyhow::Result<()> {
    ctrlc::set_handler(move || {
        // Full means a stop is already pending: nothing more to say.
        let _ = stop.try_send(());
    })?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crtp::log::{Log, LogVariable};
    use crtp::value::LogType;
    use crtp::Message;

    fn fleet() -> Fleet {
        let world = WorldConfig {
            vehicle_count: 1,
            ..WorldConfig::default()
        };
        Fleet::new(
            FleetConfig {
                world,
                ..FleetConfig::default()
            },
            |_| Box::new(sim::crazyflie::NullCore::default()),
        )
        .unwrap()
    }

    /// Null datagrams alone keep the vehicle's log blocks, as nulls over the radio do; with
    /// no datagram at all they go after a second.
    #[test]
    fn null_probes_are_answered_and_keep_the_link_active() {
        for nulls in [true, false] {
            let mut f = fleet();
            let x = sim::crazyflie::logging::var_id("stateEstimate.x").unwrap();
            let create = Message::Log(Log::CreateBlockV2 {
                block_id: 1,
                variables: [LogVariable::toc(x, LogType::F32)].into_iter().collect(),
                trailing: Default::default(),
            });
            assert_eq!(
                handle_datagram(&mut f, 0, &create.to_bytes().unwrap()).unwrap(),
                None
            );
            assert_eq!(f.crazyflie(0).unwrap().log_service().block_count(), 1);
            for k in 0..15u64 {
                f.run_until(SimTime::from_millis(100 * (k + 1))).unwrap();
                if nulls {
                    // Safelink bits set or not, a null is a null.
                    let b = if k % 2 == 0 { 0xFF } else { 0xF3 };
                    assert_eq!(handle_datagram(&mut f, 0, &[b]).unwrap(), Some([0xF3]));
                }
            }
            let blocks = f.crazyflie(0).unwrap().log_service().block_count();
            assert_eq!(blocks, usize::from(nulls), "nulls sent: {nulls}");
        }
    }

    #[test]
    fn faults_without_a_dongle_are_refused_and_reboots_and_sags_apply() {
        for spec in [
            "dongle-unplug@1s+1s",
            "usb-error@1s+1s,error=pipe",
            "client-vanish@1s",
            "mocap-garbage@1s+1s,garbage=wrong-name",
        ] {
            assert!(
                check_fault(&ScheduledFault::parse_spec(spec).unwrap()).is_err(),
                "{spec}"
            );
        }
        let cfg = FleetConfig {
            world: WorldConfig {
                vehicle_count: 2,
                ..WorldConfig::default()
            },
            ..FleetConfig::default()
        };
        let mut fleet = Fleet::new(cfg, |_| Box::new(sim::crazyflie::NullCore::default())).unwrap();
        let plan = FaultPlan {
            faults: ["reboot:cf2@5ms", "battery-sag:cf1@5ms+1s,drop_v=0.5"]
                .iter()
                .map(|s| ScheduledFault::parse_spec(s).unwrap())
                .collect(),
        };
        for f in &plan.faults {
            check_fault(f).unwrap();
        }
        let names = vec!["cf1".to_owned(), "cf2".to_owned()];
        let mut faults = FaultInjector::with_plan(1, names, &plan).unwrap();
        let rest = fleet.world().truth(0).unwrap().battery_voltage_v;
        for _ in 0..20 {
            apply_faults(&mut faults, &mut fleet).unwrap();
            fleet.step().unwrap();
        }
        let sagged = fleet.world().truth(0).unwrap().battery_voltage_v;
        assert!((rest - sagged - 0.5).abs() < 0.01, "{rest} → {sagged}");
        assert!(faults
            .list(fleet.now())
            .iter()
            .all(|h| h.fault.fault.kind() != sim::fault::FaultKind::Reboot));
    }
}
