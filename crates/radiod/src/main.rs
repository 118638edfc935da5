//! `radiod`: parse flags, set up tracing and signals, run the daemon.
//!
//! Everything else lives in the library ([`radiod::daemon`] and [`radiod::server`]); this file
//! only turns flags into a [`radiod::config::Config`] and waits for SIGINT/SIGTERM.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use clap::Parser;
use radiod::config::Config;
use radiod::daemon::DaemonOptions;
#[cfg(feature = "sim")]
use radiod::daemon::SimOptions;
use radiod::server::{self, ServeOptions};
use tokio_util::sync::CancellationToken;

/// jemalloc gives freed memory back to the kernel within seconds; glibc's malloc kept it, so
/// the daemon's RSS grew about 100 kB a minute with a flat heap and a heavy client's memory
/// stayed after it left (ARCHITECTURE.md's library table, docs/BENCHMARKS.md "Soak").
#[global_allocator]
static GLOBAL: tikv_jemallocator::Jemalloc = tikv_jemallocator::Jemalloc;

/// The ground-station daemon for a Crazyflie swarm.
///
/// `radiod --sim 4` flies four simulated Crazyflies (no hardware, no file);
/// `radiod --config lab.toml` runs a lab.
#[derive(Parser, Debug)]
#[command(version, about, long_about = None)]
struct Args {
    /// Simulate N Crazyflies (cf1..cfN) with simulated radios and mocap; needs no file. They
    /// are laid out on as few radios as their load allows (--print-config shows the layout
    /// and each radio's air time). (A build without the `sim` feature refuses it.)
    #[arg(long, value_name = "N", conflicts_with = "config")]
    sim: Option<usize>,
    /// The lab's TOML configuration (see examples/lab.toml).
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
    /// gRPC listen address (overrides `daemon.listen`; default 127.0.0.1:50051). A
    /// non-loopback address needs TLS and a token.
    #[arg(long, value_name = "ADDR", env = "RADIOD_LISTEN")]
    listen: Option<SocketAddr>,
    /// Bearer token clients must present (overrides `daemon.token`).
    #[arg(long, env = "RADIOD_TOKEN", hide_env_values = true)]
    token: Option<String>,
    /// PEM certificate chain for TLS (overrides `daemon.tls_cert`).
    #[arg(long, value_name = "FILE", requires = "tls_key")]
    tls_cert: Option<PathBuf>,
    /// PEM private key for TLS (overrides `daemon.tls_key`).
    #[arg(long, value_name = "FILE", requires = "tls_cert")]
    tls_key: Option<PathBuf>,
    /// Where recordings go (overrides `daemon.recording_dir`).
    #[arg(long, value_name = "DIR")]
    recording_dir: Option<PathBuf>,
    /// Do not start recording at startup (a client can still start one).
    #[arg(long)]
    no_record: bool,
    /// Serve the live view for Foxglove (turns `[daemon.live_view]` on; docs/live-view.md):
    /// open `ws://127.0.0.1:8765` (the URL is logged at start) in Foxglove's "Open connection".
    #[arg(long)]
    live_view: bool,
    /// The live view's listen address (overrides `daemon.live_view.listen`, turns the view on;
    /// port 0 takes a free one). Off loopback it needs `allow_remote = true` in the file.
    #[arg(long, value_name = "ADDR")]
    live_view_listen: Option<SocketAddr>,
    /// Serve every Crazyflie to cflib's `udp://` driver (turns `[gateway]` on; the ports are
    /// printed at start, docs/gateway.md).
    #[arg(long)]
    gateway: bool,
    /// The first gateway port (overrides `gateway.base_port`, default 19850; cflib's scan
    /// probes 19850-19859).
    #[arg(long, value_name = "PORT")]
    gateway_base_port: Option<u16>,
    /// This host's name in a federated lab (turns `[federation]` on, overrides
    /// `federation.host`; docs/federation.md).
    #[arg(long, value_name = "NAME")]
    federation_host: Option<String>,
    /// The federated lab's name (overrides `federation.lab`).
    #[arg(long, value_name = "NAME")]
    federation_lab: Option<String>,
    /// The lab's computation agents, every host's, comma-separated (overrides
    /// `federation.agents`): the network's topology is built over them, and packets for an
    /// agent no local Crazyflie has go to its host (docs/federation.md).
    #[arg(long, value_name = "N,N,...", value_delimiter = ',')]
    federation_agents: Vec<u8>,
    /// A Zenoh endpoint to listen on, `tcp/<ip>:<port>` or `tls/<ip>:<port>` (repeatable; replaces
    /// `federation.listen`).
    #[arg(long, value_name = "ENDPOINT")]
    federation_listen: Vec<String>,
    /// A Zenoh endpoint to connect to, `tcp/<host>:<port>` or `tls/…` (repeatable; replaces
    /// `federation.connect`).
    #[arg(long, value_name = "ENDPOINT")]
    federation_connect: Vec<String>,
    /// The lab's CA for TLS between federated hosts, PEM (overrides `federation.tls_ca`;
    /// with --federation-tls-cert and --federation-tls-key; docs/federation.md).
    #[arg(long, value_name = "FILE", requires_all = ["federation_tls_cert", "federation_tls_key"])]
    federation_tls_ca: Option<PathBuf>,
    /// This host's certificate for TLS between federated hosts, PEM (overrides
    /// `federation.tls_cert`).
    #[arg(long, value_name = "FILE", requires_all = ["federation_tls_ca", "federation_tls_key"])]
    federation_tls_cert: Option<PathBuf>,
    /// Its private key, PEM (overrides `federation.tls_key`).
    #[arg(long, value_name = "FILE", requires_all = ["federation_tls_ca", "federation_tls_cert"])]
    federation_tls_key: Option<PathBuf>,
    /// How long a silent federated host keeps its session, ms (overrides
    /// `federation.lease_ms`).
    #[arg(long, value_name = "MS")]
    federation_lease_ms: Option<u32>,
    /// Take room ROOM's mocap frames from the federation, in place of the config's (or the
    /// simulator's) mocap sources: a `[[mocap]] kind = "federation"` source of that room
    /// (docs/federation.md, "Mocap across hosts").
    #[arg(long, value_name = "ROOM")]
    mocap_federation: Option<String>,
    #[cfg(feature = "sim")]
    /// With --sim N: name the Crazyflies cfK..cfK+N-1 instead of cf1..cfN (their sim:// URIs
    /// stay 1..N), so that several simulated hosts of one federated lab have disjoint names;
    /// their computation agents follow the names (cfK is agent K-1, up to agent 15).
    #[arg(long, value_name = "K", default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..=100_000))]
    sim_first: u32,
    #[cfg(feature = "sim")]
    /// Seed of the simulated world (noise, biases, loss): the same seed replays the same run.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    #[cfg(feature = "sim")]
    /// Simulated vehicle profile: thesis-none, thesis-240mah, thesis-380mah, cf2x,
    /// cf2-realistic (the 240 mAh vehicle with rotor drag, ground effect and a seeded motor
    /// spread), or a profile file (`sysid profile`'s TOML; a name is looked up first).
    /// `--sim-profile` is the same flag.
    #[arg(long, visible_alias = "sim-profile", default_value = "thesis-240mah")]
    profile: String,
    #[cfg(feature = "sim")]
    /// The simulated battery's capacity in mAh, instead of the profile's (its mass and
    /// inertia stay the profile's): a pack that lasts a long run, as the soak bench flies
    /// (scripts/soak.py). Not for a bench-supply profile (thesis-none).
    #[arg(long, value_name = "MAH")]
    battery_mah: Option<f64>,
    #[cfg(feature = "sim")]
    /// The simulated dongles: cr2-inline (Crazyradio 2.0 in inline mode: settings travel in
    /// every frame), cr2 (2.0 in legacy mode), pa (Crazyradio PA with broadcast), pa-old (PA
    /// release firmware, no broadcast). On a PA every address change costs a 1 ms control
    /// transfer, and four Crazyflies running the thesis's 100 Hz ring computation, a 50 Hz log
    /// block and go-to setpoints saturate one radio (docs/BENCHMARKS.md).
    #[arg(long, default_value = "cr2-inline", value_parser = parse_dongle)]
    sim_dongle: radiod::radio::sim::SimDongle,
    #[cfg(feature = "sim")]
    /// Simulated UWB target node, `x,y,z` in metres in the mocap world frame (z up). The
    /// simulated Crazyflies range to it (with the sim's +0.3 m bias and 0.1 m noise) for the
    /// localization computation.
    #[arg(long, value_parser = parse_xyz, default_value = "1,-1,0")]
    uwb_target: [f64; 3],
    #[cfg(feature = "sim")]
    /// A fault plan to inject into the simulated air (TOML `[[fault]]` tables or JSON;
    /// docs/faults.md). Only with --sim or simulated radios.
    #[arg(long, value_name = "FILE")]
    fault_plan: Option<PathBuf>,
    #[cfg(feature = "sim")]
    /// One fault to inject, in the short form `KIND[:TARGET]@AT[+DURATION][,KEY=VALUE]...`,
    /// e.g. `mocap-cut:cf2@5s+2s` or `radio-loss@3s+1s,direction=uplink,p=0.3`
    /// (docs/faults.md). Repeatable; added to --fault-plan's.
    #[arg(long = "fault", value_name = "SPEC", value_parser = parse_fault)]
    faults: Vec<sim::fault::ScheduledFault>,
    #[cfg(feature = "sim")]
    /// No simulated UWB ranging (the localization computation then has nothing to do).
    #[arg(long)]
    no_uwb: bool,
    #[cfg(feature = "sim")]
    /// Moves every simulated vehicle's start by `x,y,z` metres (mocap world frame, z up; 0 or
    /// above), so that the vehicles of several simulated hosts of one lab stand apart.
    #[arg(long, value_parser = parse_xyz, default_value = "0,0,0")]
    sim_offset: [f64; 3],
    #[cfg(feature = "sim")]
    /// With --sim N: the room the simulated mocap covers, and under `[federation]` publishes
    /// (`radiod/<lab>/mocap/<room>/frame`). Default: `sim-<host>` when federated (each
    /// simulated world is a room of its own, so several `--sim` hosts raise no
    /// one-publisher alarm), `main` otherwise. Name a room to share this world's mocap with
    /// hosts that take it with `--mocap-federation ROOM` (docs/federation.md, "One publisher
    /// per room").
    #[arg(long, value_name = "ROOM", requires = "sim")]
    sim_mocap_room: Option<String>,
    #[cfg(feature = "sim")]
    /// Exact simulated UWB ranges (no bias, no noise), as the localization tests range.
    #[arg(long, conflicts_with = "no_uwb")]
    uwb_exact: bool,
    #[cfg(feature = "sim")]
    /// Threads that step the simulated world (default: the machine's parallelism, at most 64).
    /// A world uses one per 32 vehicles at most; the count never changes the simulation.
    #[arg(long, value_name = "N", value_parser = clap::value_parser!(u16).range(1..=64))]
    sim_threads: Option<u16>,
    /// Print the effective configuration as TOML and exit.
    #[arg(long)]
    print_config: bool,
    /// Check the configuration and exit: every error in the file with its line and key, then
    /// (flags and environment applied) the log filter, the listen rule, the TLS files and the
    /// recording directory. Exit code 0 when it would start, 2 otherwise. With --sim, prints
    /// the effective config.
    #[arg(long)]
    check_config: bool,
    /// Run the day-one hardware check and exit (docs/bringup.md): dongles, USB permissions,
    /// then each Crazyflie's link, protocol version, thesis app, battery, mocap and geofence.
    /// One line per check; exit code 1 when any check fails. Works with --sim N too.
    #[arg(long)]
    check_hardware: bool,
    /// Print the udev rule that gives group plugdev the Crazyradios and Crazyflies over USB,
    /// and exit: `radiod --print-udev-rule | sudo tee /etc/udev/rules.d/99-crazyradio.rules`.
    #[arg(long, exclusive = true)]
    print_udev_rule: bool,
    /// With --check-hardware: print the report as JSON.
    #[arg(long, requires = "check_hardware")]
    json: bool,
    /// Tracing filter (overrides `daemon.log_level`), e.g. `info,radiod::scheduler=debug`.
    #[arg(long, env = "RADIOD_LOG")]
    log: Option<String>,
}

#[cfg(feature = "sim")]
fn parse_fault(s: &str) -> Result<sim::fault::ScheduledFault, String> {
    sim::fault::ScheduledFault::parse_spec(s).map_err(|e| e.to_string())
}

#[cfg(feature = "sim")]
fn parse_dongle(s: &str) -> Result<radiod::radio::sim::SimDongle, String> {
    use radiod::radio::sim::SimDongle;
    match s {
        "cr2-inline" => Ok(SimDongle::Cr2Inline),
        "cr2" => Ok(SimDongle::Cr2Legacy),
        "pa" => Ok(SimDongle::Pa),
        "pa-old" => Ok(SimDongle::PaNoBroadcast),
        _ => Err(format!("{s:?}: want cr2-inline, cr2, pa or pa-old")),
    }
}

/// `--print-config`'s header for `--sim N`: each simulated radio's modelled air time per
/// mocap frame, which is what placed the Crazyflies on it.
#[cfg(feature = "sim")]
fn sim_layout_comment(config: &Config, dongle: radiod::radio::sim::SimDongle) -> String {
    use std::fmt::Write;
    let mut out = format!(
        "# The layout of --sim {} behind {dongle:?} dongles, by the air-time model \
         (docs/daemon.md, \"The simulated fleet's layout\"): per 10 ms mocap frame\n",
        config.crazyflies.len()
    );
    for (name, b) in radiod::radio::budget::sim_radio_budgets(config, dongle) {
        let _ = writeln!(out, "#   {name}: {b}");
    }
    out
}

#[cfg(feature = "sim")]
fn parse_xyz(s: &str) -> Result<[f64; 3], String> {
    let v: Vec<f64> = s
        .split(',')
        .map(|p| p.trim().parse::<f64>().map_err(|e| format!("{p:?}: {e}")))
        .collect::<Result<_, _>>()?;
    match v.as_slice() {
        [x, y, z] if v.iter().all(|c| c.is_finite()) => Ok([*x, *y, *z]),
        _ => Err(format!("want x,y,z (three finite numbers), got {s:?}")),
    }
}

fn main() -> ExitCode {
    let args = Args::parse();
    match run(args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("radiod: {e:#}");
            ExitCode::from(2)
        }
    }
}

fn load(args: &Args) -> anyhow::Result<Config> {
    let mut config = match (&args.sim, &args.config) {
        #[cfg(not(feature = "sim"))]
        (Some(_), _) => anyhow::bail!(
            "--sim: this radiod was built without the simulator (cargo feature `sim`); run a \
             lab with --config FILE, or build radiod with its default features"
        ),
        #[cfg(feature = "sim")]
        (Some(n), _) => {
            if *n == 0 {
                anyhow::bail!("--sim needs at least one Crazyflie");
            }
            let mut c = Config::sim_by_load(*n, args.sim_dongle);
            // The embedded fleet's takeoff ends at the simulated vehicle's hover thrust, as a
            // lab trims its own: Config::sim's is the default profile's, this one follows
            // --profile and --battery-mah (table 4.1's 50000 is the thesis vehicle's).
            let profile = sim_profile(args)?;
            let trim = radiod::sim_fleet::hover_trim(&profile, &sim::BatteryConfig::default());
            radiod::sim_fleet::trim_takeoff(&mut c, trim);
            for (i, cf) in c.crazyflies.iter_mut().enumerate() {
                let k = u64::from(args.sim_first) + i as u64;
                cf.name = format!("cf{k}");
                if cf.agent.is_some() {
                    cf.agent = u8::try_from(k - 1).ok().filter(|a| *a < 16);
                }
            }
            c
        }
        (None, Some(path)) => Config::load(path)?,
        (None, None) => anyhow::bail!(
            "nothing to run: give --sim N (a simulated fleet) or --config FILE (a lab)"
        ),
    };
    apply_flags(args, &mut config);
    config.validate()?;
    Ok(config)
}

/// The flags (and their environment variables: `RADIOD_TOKEN`, `RADIOD_LISTEN`, `RADIOD_LOG`)
/// over the file's `[daemon]`.
fn apply_flags(args: &Args, config: &mut Config) {
    if let Some(l) = args.listen {
        config.daemon.listen = l;
    }
    if let Some(t) = &args.token {
        config.daemon.token = Some(t.clone());
    }
    if let (Some(c), Some(k)) = (&args.tls_cert, &args.tls_key) {
        config.daemon.tls_cert = Some(c.clone());
        config.daemon.tls_key = Some(k.clone());
    }
    if let Some(d) = &args.recording_dir {
        config.daemon.recording_dir = d.clone();
    }
    if let Some(l) = &args.log {
        config.daemon.log_level = l.clone();
    }
    if args.live_view || args.live_view_listen.is_some() {
        config.daemon.live_view.enabled = true;
    }
    if let Some(l) = args.live_view_listen {
        config.daemon.live_view.listen = l;
    }
    if args.gateway {
        config.gateway.enabled = true;
    }
    if let Some(p) = args.gateway_base_port {
        config.gateway.base_port = p;
    }
    let f = &mut config.federation;
    if let Some(h) = &args.federation_host {
        f.enabled = true;
        f.host = h.clone();
    }
    if let Some(l) = &args.federation_lab {
        f.lab = l.clone();
    }
    if !args.federation_listen.is_empty() {
        f.listen = args.federation_listen.clone();
    }
    if !args.federation_connect.is_empty() {
        f.connect = args.federation_connect.clone();
    }
    if let Some(ms) = args.federation_lease_ms {
        f.lease_ms = ms;
    }
    if let (Some(ca), Some(cert), Some(key)) = (
        &args.federation_tls_ca,
        &args.federation_tls_cert,
        &args.federation_tls_key,
    ) {
        f.tls_ca = Some(ca.clone());
        f.tls_cert = Some(cert.clone());
        f.tls_key = Some(key.clone());
    }
    if let Some(room) = &args.mocap_federation {
        let stale_after_ms = config
            .mocap
            .first()
            .map_or_else(radiod::config::stale_ms, |m| m.stale_after_ms);
        config.mocap = vec![radiod::config::MocapConfig {
            kind: radiod::config::MocapKind::Federation,
            address: None,
            multicast_group: None,
            interface: None,
            frame: radiod::config::FrameTransform::default(),
            stale_after_ms,
            room: room.clone(),
        }];
    }
    if !args.federation_agents.is_empty() {
        f.agents = args.federation_agents.clone();
    }
    // After the federation flags: the default room is this host's.
    #[cfg(feature = "sim")]
    if args.sim.is_some() {
        config.name_sim_room(args.sim_mocap_room.as_deref());
    }
}

/// `--check-config --config FILE` (a service's `ExecStartPre`): every error in the file, each
/// with its line and key; then, with the flags and their environment applied, what the start
/// itself would refuse before touching a radio: the log filter, the listen address without TLS
/// or a token, a TLS file the running user cannot read, a recording directory it cannot write.
/// `FILE: ok` and exit 0, or each problem on stderr and exit 2.
fn check_config(args: &Args, path: &Path) -> anyhow::Result<()> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| anyhow::anyhow!("cannot read {}: {e}", path.display()))?;
    let (config, errors) = Config::check(&text, &path.display().to_string());
    let Some(mut config) = config else {
        for e in &errors {
            eprintln!("{e}");
        }
        anyhow::bail!("{} error(s) in {}", errors.len(), path.display());
    };
    apply_flags(args, &mut config);
    config.validate()?;
    log_filter(&config.daemon.log_level)?;
    ServeOptions::from_config(&config.daemon)
        .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    if config.federation.enabled {
        radiod::federation::tls::check(&config.federation)
            .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    }
    // The start creates the directory and fails if it cannot (unless nothing is recorded).
    if !args.no_record {
        writable_dir(&config.daemon.recording_dir)
            .map_err(|e| anyhow::anyhow!("{}: [daemon] recording_dir: {e}", path.display()))?;
    }
    println!("{}: ok", path.display());
    Ok(())
}

/// Whether `dir` can hold radiod's files: the directory, or the nearest ancestor that exists
/// when it does not yet (the start creates it), takes a new file. Probed with a file created
/// and removed at once, since permission bits alone miss a read-only mount (a service's
/// `ProtectSystem=strict`) and what the running user may do.
fn writable_dir(dir: &Path) -> anyhow::Result<()> {
    let dir = if dir.is_absolute() {
        dir.to_owned()
    } else {
        std::env::current_dir()?.join(dir)
    };
    let existing = dir
        .ancestors()
        .find(|a| a.exists())
        .ok_or_else(|| anyhow::anyhow!("{}: no part of it exists", dir.display()))?;
    if !existing.is_dir() {
        anyhow::bail!(
            "{}: {} is not a directory",
            dir.display(),
            existing.display()
        );
    }
    let probe = existing.join(format!(".radiod-check-config-{}", std::process::id()));
    std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .open(&probe)
        .map_err(|e| {
            anyhow::anyhow!(
                "{}: cannot write in {}: {e}",
                dir.display(),
                existing.display()
            )
        })?;
    std::fs::remove_file(&probe)
        .map_err(|e| anyhow::anyhow!("cannot remove the probe {}: {e}", probe.display()))?;
    Ok(())
}

fn log_filter(level: &str) -> anyhow::Result<tracing_subscriber::EnvFilter> {
    tracing_subscriber::EnvFilter::try_new(level)
        .map_err(|e| anyhow::anyhow!("bad log filter {level:?}: {e}"))
}

fn run(args: Args) -> anyhow::Result<()> {
    if args.print_udev_rule {
        print!("{}", radiod::radio::UDEV_RULE);
        return Ok(());
    }
    if let (true, Some(path)) = (args.check_config, &args.config) {
        return check_config(&args, path);
    }
    let config = load(&args)?;
    if args.print_config || args.check_config {
        #[cfg(feature = "sim")]
        if args.sim.is_some() {
            print!("{}", sim_layout_comment(&config, args.sim_dongle));
        }
        print!("{}", config.to_toml()?);
        return Ok(());
    }
    // The check's report is the output; the daemon's own log only says what went wrong.
    let log_level = match (args.check_hardware, &args.log) {
        (true, None) => "warn",
        _ => config.daemon.log_level.as_str(),
    };
    let filter = log_filter(log_level)?;
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .init();
    let options = options(&args)?;
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    if args.check_hardware {
        let report = rt.block_on(radiod::doctor::run(config, options, Default::default()));
        if args.json {
            println!("{}", report.to_json());
        } else {
            print!("{}", report.render());
        }
        if !report.passed() {
            std::process::exit(1);
        }
        return Ok(());
    }
    // Refuse an unsafe listen address, and federation's TLS files, before touching any radio.
    let serve = ServeOptions::from_config(&config.daemon)?;
    if config.federation.enabled {
        radiod::federation::tls::check(&config.federation)?;
    }
    rt.block_on(async move {
        let shutdown = CancellationToken::new();
        let listener = tokio::net::TcpListener::bind(config.daemon.listen)
            .await
            .map_err(|e| anyhow::anyhow!("cannot listen on {}: {e}", config.daemon.listen))?;
        let stop = CancellationToken::new();
        let signals = tokio::spawn(wait_for_signal(stop.clone(), shutdown.clone()));
        let r = server::run(config, options, serve, listener, stop, shutdown.clone()).await;
        shutdown.cancel();
        signals.abort();
        r.map_err(anyhow::Error::from)
    })
}

/// The simulated vehicle: `--profile`, with `--battery-mah`'s capacity if given.
#[cfg(feature = "sim")]
fn sim_profile(args: &Args) -> anyhow::Result<sim::Profile> {
    let profile = sim::profile_file::profile_from_arg(&args.profile, read_profile_file)
        .map_err(|e| anyhow::anyhow!("--profile: {e}"))?;
    match args.battery_mah {
        None => Ok(profile),
        Some(mah) => profile.with_capacity_mah(mah).map_err(|e| {
            anyhow::anyhow!("--battery-mah {mah} with --profile {}: {e}", args.profile)
        }),
    }
}

/// A profile file's text, at most `sim::profile_file::MAX_FILE_BYTES`.
#[cfg(feature = "sim")]
fn read_profile_file(path: &Path) -> std::io::Result<String> {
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

/// The daemon's options from the flags (the simulated world's among them).
#[cfg(feature = "sim")]
fn options(args: &Args) -> anyhow::Result<DaemonOptions> {
    let profile = sim_profile(args)?;
    let mut world = sim::WorldConfig {
        threads: match args.sim_threads {
            Some(n) => usize::from(n),
            None => std::thread::available_parallelism()
                .map_or(1, |n| n.get())
                .min(sim::world::MAX_THREADS),
        },
        ..sim::WorldConfig::default()
    };
    if !args.no_uwb {
        let [x, y, z] = args.uwb_target;
        world.uwb = Some(sim::UwbConfig {
            // The world is NED; the flag is z up like the API.
            target_position_ned_m: sim::Vec3::new(x, -y, -z),
            bias_m: if args.uwb_exact {
                0.0
            } else {
                sim::UwbConfig::default().bias_m
            },
            noise_std_m: if args.uwb_exact {
                0.0
            } else {
                sim::UwbConfig::default().noise_std_m
            },
            ..sim::UwbConfig::default()
        });
    }
    let mut faults = match &args.fault_plan {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .map_err(|e| anyhow::anyhow!("--fault-plan {}: {e}", path.display()))?;
            sim::fault::FaultPlan::parse(&text)
                .map_err(|e| anyhow::anyhow!("--fault-plan {}: {e}", path.display()))?
        }
        None => sim::fault::FaultPlan::default(),
    };
    faults.faults.extend(args.faults.iter().cloned());
    Ok(DaemonOptions {
        sim: SimOptions {
            seed: args.seed,
            profile,
            dongle: args.sim_dongle,
            world,
            faults,
            // The world is NED; the flag is z up like the API.
            offset_ned_m: [args.sim_offset[0], -args.sim_offset[1], -args.sim_offset[2]],
            ..SimOptions::default()
        },
        record: !args.no_record,
        ..DaemonOptions::default()
    })
}

/// The daemon's options from the flags.
#[cfg(not(feature = "sim"))]
fn options(args: &Args) -> anyhow::Result<DaemonOptions> {
    Ok(DaemonOptions {
        record: !args.no_record,
        ..DaemonOptions::default()
    })
}

/// The first SIGINT or SIGTERM cancels `stop` (radiod lands what is in the air, then shuts
/// down); a second one cancels `shutdown` at once.
async fn wait_for_signal(stop: CancellationToken, shutdown: CancellationToken) {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{signal, SignalKind};
        let Ok(mut term) = signal(SignalKind::terminate()) else {
            let _ = tokio::signal::ctrl_c().await;
            shutdown.cancel();
            return;
        };
        tokio::select! {
            _ = tokio::signal::ctrl_c() => {}
            _ = term.recv() => {}
        }
        tracing::info!(
            "stopping: landing what is in the air (at most {} s; signal again to stop at once)",
            server::LAND_ON_STOP.as_secs()
        );
        stop.cancel();
        tokio::select! {
            _ = tokio::signal::ctrl_c() => {}
            _ = term.recv() => {}
            _ = shutdown.cancelled() => return,
        }
    }
    #[cfg(not(unix))]
    {
        let _ = tokio::signal::ctrl_c().await;
        stop.cancel();
        let _ = tokio::signal::ctrl_c().await;
    }
    tracing::info!("shutting down");
    shutdown.cancel();
}
