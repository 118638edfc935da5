//! radiod's configuration: one TOML file, or none with `radiod --sim N`.
//!
//! # Sections
//! | section | what |
//! |---|---|
//! | `[daemon]` | gRPC `listen` (default `127.0.0.1:50051`), `tls_cert`/`tls_key`, `token`, `recording_dir`, `log_level`; `[daemon.limits]`; `[daemon.recording]` `split_after_s` (1–3600, default 300), `split_after_mb` (1–4096, default 512); `[daemon.live_view]` `enabled` (default false), `listen` (default `127.0.0.1:8765`), `allow_remote`, `queue` (64–65536, default 4096), `client_backlog` (16–65536, default 1024), `max_viewers` (1–64, default 8) |
//! | `[[radio]]` | `name`, `dongle` (index or USB serial), `kind` (`"pa"`, `"2.0"`, `"sim"`), `power_dbm`, `arc` |
//! | `[[crazyflie]]` | `name`, `uri`, `radio`, `agent`, `rigid_body`, `firmware`, `controller`, `computation`, `takeoff`, `[[crazyflie.log]]`, `groups` |
//! | `[takeoff.<name>]` | `steps = [{ base_thrust, until = { elapsed_s } \| { height_m } }, …, { base_thrust }]` |
//! | `[[mocap]]` | `kind` (`natnet`, `vrpn`, `sim`, `federation`), `address`, `multicast_group`, `interface`, `frame`, `stale_after_ms`, `room` (an identifier, default `main`; one source per room) |
//! | `[network]` | `topology` (+ `columns`, `k`, `hub`) or `edges` or `adjacency`; `default_link`, `[[network.edge_link]]`, `[[network.partitions]]` |
//! | `[geofence]` | `min_m`, `max_m` (`[x, y, z]`, world frame), `max_speed_mps` (go-to and setpoint speed limit), `margin_m` (0–1, default 0.1), `on_breach` (`land` or `return`) |
//! | `[safety]` | `mocap_stale_ms`, `on_stale`, `stale_hold_ms`, `on_airborne`, `estop_repeats`, `reconnect_backoff_min_ms`/`_max_ms`, `battery_warn_v`/`battery_land_v` (2.8–4.2 V, warn ≥ land; defaults 3.3/3.2), `link_lost_ms` (100–1900, default 500) |
//! | `[scheduler]` | `burst`, `defer_switch_max_ms`, `coalesce_window_ms`, `poll_idle_ms`, `poll_busy_ms` (all optional) |
//! | `[gateway]` | `enabled`, `bind`, `base_port`, `allow`, `idle_timeout_ms`, `max_clients` (`docs/gateway.md`) |
//! | `[federation]` | `enabled` (default false), `lab` (default `lab`), `host`, `mode` (`peer` or `client`), `listen`, `connect` (`tcp/<host>:<port>`, or `tls/…` with TLS), `multicast_scouting` (default false), `allow_remote`, `tls_ca`/`tls_cert`/`tls_key` (TLS between hosts; all three or none), `tls_client_auth` (default true: mutual TLS), `lease_ms` (500–60000, default 3000), `state_rate_hz` (1–100, default 10) (`docs/federation.md`) |
//!
//! A `udp://host:port` Crazyflie (a `cfsim` vehicle) needs no `[[radio]]` and may not name
//! one: all of them run on the daemon's own `udp` scheduler, next to any radios. With a
//! `[[mocap]] kind = "sim"` source its poses are cfsim's ground truth, so it needs a log block
//! with `sim.x`, `sim.y` and `sim.z` (`examples/cfsim.toml`; docs/cfsim.md, "radiod over UDP").
//!
//! The structs are in [`schema`]; `examples/sim.toml` and `examples/lab.toml` are annotated
//! examples, and `radiod --sim 4 --print-config` prints [`Config::sim`] through
//! [`Config::to_toml`].
//!
//! # Frames
//! - **World frame** (geofence, takeoff heights, what people measure in the room): metres,
//!   right-handed, z **up**, floor at z = 0.
//! - **NED** (what goes on the air on port 12, thesis-errata): `(x, −y, −z)` of the world
//!   frame. So the takeoff condition `height_m = 0.3` is the thesis's `z < −0.3 m`
//!   ([`schema::Until::ned_z_threshold_m`]).
//! - Each `[[mocap]]` source's `frame` maps its own coordinates to NED: `"zup_to_ned"` (the
//!   default; a source that reports the world frame), `"yup_to_ned"` (Motive's default
//!   axes), `"identity"`, `"thesis"` (the thesis ground station's mapping, from appendix A),
//!   or an explicit proper rotation plus offset.
//!
//! # What validation checks
//! Names (radios, Crazyflies, log blocks, takeoff routines, groups) are identifiers and
//! unique; agent numbers are unique and < 16; a Crazyflie's radio exists, fits its URI's
//! scheme and does not contradict the URI's dongle; no two Crazyflies share a link or a
//! rigid body; at most 48 per radio; takeoff routines exist, end in one final step and have
//! positive conditions below the geofence top; a udp:// Crazyflie names no radio and, under a
//! sim mocap source, logs `sim.x/y/z`; rates are 1–1000 Hz; every float is finite
//! and fits an f32; `i_limit ≥ 0`; SGSF K_s and K_i are 4×12; thesis-only features are not
//! asked of stock firmware; localization has an agent and a free TDMA slot (0–15); log periods
//! are 1–65535 ms (START_BLOCK_V2, so no 10 ms restriction) with `group.name` variables;
//! mocap addresses and multicast groups fit the kind; the network names only existing
//! agents, has no self-loops or duplicate edges, and probabilities are 0–1; geofence
//! min < max; a non-loopback listen address has a token; TLS has both halves; a non-loopback
//! live view has `allow_remote = true`, and listens elsewhere than the gRPC address; federation
//! names its host when enabled, its lab and host are identifiers, its endpoints are
//! `tcp/<host>:<port>` (listen ones on a loopback IP unless `allow_remote`), a client has
//! somewhere to connect and a peer some way to reach another host.
//!
//! # Invariants
//! - Link tables parse into `netemu::LinkModel` ([`link_keys`]), refusing negative or
//!   non-finite delays and a zero bandwidth as they parse; the rest of a model (its
//!   probabilities) is checked by [`validate`] like every other value.
//! - Loading is two passes. serde rejects unknown keys, wrong types and missing keys; then
//!   [`validate`] checks what relates values to each other (unique names and agents,
//!   references, ranges, finite numbers, matrix shapes, graph edges). A [`Config`] that
//!   [`Config::from_str_with_origin`] returns has passed both.
//! - Every error is one [`ConfigError`] whose `Display` is `file:line:column: message`
//!   naming the key path; validation errors are located by looking their key path up in the
//!   span-carrying TOML tree (a defaulted key points to its table).
//! - `Config::from_str(to_toml(c)) == c` for every valid `c` (tested for [`Config::sim`]).
//! - Nothing here panics on any input text.

pub mod defaults;
pub mod error;
pub mod link_keys;
pub mod schema;
pub mod validate;

#[cfg(test)]
mod tests;

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

use crtp::uri::Uri;
use toml::de::DeTable;

pub use error::{ConfigError, ErrorKind, KeyPath, Location, Problem};
pub use schema::*;

/// Crazyflies per simulated radio in [`Config::sim`]: four poses fill one broadcast packet,
/// so each radio's poses go out in a single packet per cycle (and the limit,
/// [`validate::MAX_CRAZYFLIES_PER_RADIO`], leaves room to add more by hand).
pub const SIM_CRAZYFLIES_PER_RADIO: usize = 4;

/// The final (closed-loop) base thrust of [`Config::sim`]'s takeoff and of the shipped
/// simulated configs (`examples/sim.toml`, `examples/cfsim.toml`): the hover trim of the
/// default simulated vehicle, `thesis-240mah` at a full battery, as
/// `sim_fleet::hover_trim` works it out (`docs/sim.md`, "Hover trim"; a test checks the two
/// agree, and another that a 0.5 m takeoff on it hovers within 5 cm). Table 4.1's 50000 was
/// the thesis vehicle's: here it is a constant upward bias that made a 0.5 m takeoff climb
/// to about 0.9 m before the z integrator brought it down.
pub const SIM_HOVER_BASE_THRUST: u16 = 43_805;

/// Table 4.1 with its final step at the simulated vehicle's hover ([`SIM_HOVER_BASE_THRUST`]).
fn sim_takeoff() -> TakeoffRoutine {
    let mut t = TakeoffRoutine::table_4_1();
    if let Some(last) = t.steps.last_mut() {
        last.base_thrust = SIM_HOVER_BASE_THRUST;
    }
    t
}

/// Simulated radio `r` of [`Config::sim`] and [`Config::sim_by_load`].
/// How many of [`Config::sim`]'s Crazyflies run the localization (the thesis flew four; eight
/// keep a ring's air time within two simulated radios).
pub const SIM_AGENTS: u8 = 8;

/// The room a federated `--sim` host's simulated mocap covers when none is named
/// ([`Config::name_sim_room`]): `sim-<host>`, an identifier since `host` is one.
pub fn sim_room(host: &str) -> String {
    format!("sim-{host}")
}

fn sim_radio(r: usize) -> RadioSection {
    RadioSection {
        name: format!("sim{r}"),
        dongle: None,
        kind: RadioKind::Sim,
        power_dbm: 0,
        arc: Default::default(),
    }
}

impl Config {
    /// Reads, parses and validates a file; errors name the file as given.
    pub fn load(path: impl AsRef<Path>) -> Result<Config, ConfigError> {
        let path = path.as_ref();
        let origin = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|e| ConfigError {
            origin: origin.clone(),
            location: None,
            kind: Box::new(ErrorKind::Io {
                message: e.to_string(),
            }),
        })?;
        Config::from_str_with_origin(&text, &origin)
    }

    /// Parses and validates `text`; `origin` names it in errors (a path, `<stdin>`).
    /// The first problem in the file (by line) is the error.
    pub fn from_str_with_origin(text: &str, origin: &str) -> Result<Config, ConfigError> {
        let (config, problems) = Config::check(text, origin);
        match (config, problems.into_iter().next()) {
            (Some(c), None) => Ok(c),
            (_, Some(e)) => Err(e),
            // `check` returns a config or at least one error; keep the type honest anyway.
            (None, None) => Err(ConfigError {
                origin: origin.to_owned(),
                location: None,
                kind: Box::new(ErrorKind::Syntax {
                    message: "no config".to_owned(),
                }),
            }),
        }
    }

    /// Every problem in `text`, ordered by line (what a `--check-config` would list), and
    /// the config if there are none. A parse error stops at the first problem, since serde
    /// cannot go on; validation reports them all.
    pub fn check(text: &str, origin: &str) -> (Option<Config>, Vec<ConfigError>) {
        let config: Config = match toml::from_str(text) {
            Ok(c) => c,
            Err(e) => return (None, vec![ConfigError::from_toml(origin, text, &e)]),
        };
        // The text parsed, so it parses again into the tree that locates keys.
        let tree = DeTable::parse(text).ok();
        let tree = tree.as_ref().map(|t| t.get_ref());
        let mut errors: Vec<ConfigError> = validate::validate(&config)
            .into_iter()
            .map(|(path, problem)| ConfigError::invalid(origin, tree, text, path, problem))
            .collect();
        // Stable: problems on one line keep the validator's order.
        errors.sort_by_key(|e| e.location.map(|l| (l.line, l.column)));
        if errors.is_empty() {
            (Some(config), errors)
        } else {
            (None, errors)
        }
    }

    /// Runs the second pass on a config built in code.
    pub fn validate(&self) -> Result<(), ConfigError> {
        match validate::validate(self).into_iter().next() {
            None => Ok(()),
            Some((path, problem)) => Err(ConfigError::invalid("<config>", None, "", path, problem)),
        }
    }

    /// The TOML text of this config (what `--print-config` shows).
    pub fn to_toml(&self) -> Result<String, ConfigError> {
        toml::to_string_pretty(self).map_err(|e| ConfigError {
            origin: "<config>".to_owned(),
            location: None,
            kind: Box::new(ErrorKind::Serialize {
                message: e.to_string(),
            }),
        })
    }

    /// The fixed simulated fleet of the tests and the chaos runner: `cf1..cfN` on
    /// `sim://1..N`, four per simulated radio (`sim0`, `sim1`, …), thesis firmware, PID with table 7.1, simulated
    /// mocap, the default geofence, table-4.1 takeoff ending at [`SIM_HOVER_BASE_THRUST`], and the localization computation on a
    /// ring: the first [`SIM_AGENTS`] Crazyflies are agents 0–7 on the ring, and any further
    /// ones fly without a computation.
    pub fn sim(n: usize) -> Config {
        let radios = (0..n.div_ceil(SIM_CRAZYFLIES_PER_RADIO))
            .map(sim_radio)
            .collect();
        let crazyflies = (1..=n)
            .map(|k| {
                let agent = u8::try_from(k - 1).ok().filter(|a| *a < SIM_AGENTS);
                let computation = match agent {
                    Some(_) => ComputationConfig {
                        kind: ComputationKind::Localization,
                        localization: Some(LocalizationParams::default()),
                        ..ComputationConfig::default()
                    },
                    None => ComputationConfig::default(),
                };
                CrazyflieConfig {
                    name: format!("cf{k}"),
                    uri: Uri::Sim(u32::try_from(k).unwrap_or(u32::MAX)),
                    radio: Some(format!("sim{}", (k - 1) / SIM_CRAZYFLIES_PER_RADIO)),
                    agent,
                    rigid_body: None,
                    firmware: FirmwareKind::Thesis,
                    controller: ControllerConfig {
                        kind: ControllerKind::Pid,
                        pid: Some(defaults::pid_table_7_1()),
                        sgsf: None,
                    },
                    computation,
                    takeoff: None,
                    log: vec![
                        LogBlock {
                            name: "battery".to_owned(),
                            period_ms: 500,
                            variables: vec!["pm.vbat".to_owned()],
                        },
                        LogBlock {
                            name: "state".to_owned(),
                            period_ms: 20,
                            variables: ["x", "y", "z", "roll", "pitch", "yaw"]
                                .iter()
                                .map(|v| format!("stateEstimate.{v}"))
                                .collect(),
                        },
                    ],
                    groups: Vec::new(),
                }
            })
            .collect();
        Config {
            daemon: DaemonConfig::default(),
            radios,
            crazyflies,
            takeoff: BTreeMap::from([(DEFAULT_TAKEOFF.to_owned(), sim_takeoff())]),
            mocap: vec![MocapConfig {
                kind: MocapKind::Sim,
                address: None,
                multicast_group: None,
                interface: None,
                frame: FrameTransform::default(),
                stale_after_ms: defaults::stale_ms(),
                room: default_room(),
            }],
            network: NetworkConfig {
                topology: Some(Topology::Ring),
                ..NetworkConfig::default()
            },
            geofence: Geofence::default(),
            safety: SafetyConfig::default(),
            scheduler: SchedulerSection::default(),
            gateway: GatewayConfig::default(),
            federation: FederationConfig::default(),
        }
    }

    /// The room of the simulated mocap sources (`kind = "sim"`) of a `--sim` run: `room` when
    /// given, else, under an enabled `[federation]`, [`sim_room`] of this host (a simulated
    /// world is a room of its own: two `--sim` hosts never publish one room by default), else
    /// the config's own (`main`). Call it after the federation flags.
    pub fn name_sim_room(&mut self, room: Option<&str>) {
        let room = match room {
            Some(r) => r.to_owned(),
            None if self.federation.enabled => sim_room(&self.federation.host),
            None => return,
        };
        for m in self.mocap.iter_mut().filter(|m| m.kind == MocapKind::Sim) {
            m.room = room.clone();
        }
    }

    /// The routine a Crazyflie takes off with (the built-in table 4.1 for
    /// [`DEFAULT_TAKEOFF`] unless the file overrides it).
    pub fn takeoff_for(&self, cf: &CrazyflieConfig) -> Option<TakeoffRoutine> {
        match &cf.takeoff {
            Some(TakeoffRef::Inline(r)) => Some(r.clone()),
            _ => {
                let name = cf.takeoff_name().unwrap_or(DEFAULT_TAKEOFF);
                match self.takeoff.get(name) {
                    Some(r) => Some(r.clone()),
                    None if name == DEFAULT_TAKEOFF => Some(TakeoffRoutine::default()),
                    None => None,
                }
            }
        }
    }

    /// The embedded config of `radiod --sim N`: [`Config::sim`]'s fleet, laid out on as few
    /// simulated radios behind `dongle`s as its load allows. Crazyflies go onto `sim0` in
    /// order until the next one would take the radio past [`crate::radio::budget::HEADROOM`] of a
    /// frame or its positions past the latency target ([`crate::radio::budget::latency_target`]),
    /// then onto `sim1`, and so on; a radio always takes at least one. The localization
    /// agents (the first eight) cost the most (two deliveries per 10 ms each on the ring),
    /// so they fill the first radios.
    pub fn sim_by_load(n: usize, dongle: crate::radio::sim::SimDongle) -> Config {
        use crate::radio::budget::{budget, cf_loads, latency_target, sim_positions, HEADROOM};
        let mut c = Config::sim(n);
        let loads = cf_loads(&c);
        let timing = crate::radio::sim::SimTiming::default();
        let latency = latency_target(dongle);
        let mut radio = 0usize;
        let mut on: Vec<crate::radio::budget::CfLoad> = Vec::new();
        for (cf, load) in c.crazyflies.iter_mut().zip(loads) {
            on.push(load);
            if on.len() > 1
                && !budget(dongle, &timing, sim_positions(cf), &on).fits(HEADROOM, latency)
            {
                radio += 1;
                on = vec![load];
            }
            cf.radio = Some(format!("sim{radio}"));
        }
        let radios = if c.crazyflies.is_empty() {
            0
        } else {
            radio + 1
        };
        c.radios = (0..radios).map(sim_radio).collect();
        c
    }

    /// The agent numbers in use, ascending.
    pub fn agents(&self) -> Vec<u8> {
        let set: BTreeSet<u8> = self.crazyflies.iter().filter_map(|c| c.agent).collect();
        set.into_iter().collect()
    }

    /// The agents of the computation network's graph: this host's, and with federation
    /// enabled the lab's (`[federation] agents`, other hosts' among them), ascending.
    pub fn network_agents(&self) -> Vec<u8> {
        let mut set: BTreeSet<u8> = self.crazyflies.iter().filter_map(|c| c.agent).collect();
        if self.federation.enabled {
            set.extend(self.federation.agents.iter().copied());
        }
        set.into_iter().collect()
    }

    /// The directed edges of the computation network, for every topology except `knn`
    /// (which needs positions: [`NetworkConfig::knn_edges`]).
    pub fn network_edges(&self) -> Option<Vec<[u8; 2]>> {
        self.network.edges_for(&self.network_agents())
    }
}

impl NetworkConfig {
    /// Directed edges over `agents` (ascending), or `None` for `knn`.
    pub fn edges_for(&self, agents: &[u8]) -> Option<Vec<[u8; 2]>> {
        let both = |pairs: Vec<(u8, u8)>| -> Vec<[u8; 2]> {
            let mut set = BTreeSet::new();
            for (a, b) in pairs {
                if a != b {
                    set.insert([a, b]);
                    set.insert([b, a]);
                }
            }
            set.into_iter().collect()
        };
        let n = agents.len();
        let pairs_of = |f: &dyn Fn(usize, usize) -> bool| -> Vec<(u8, u8)> {
            let mut v = Vec::new();
            for (i, &a) in agents.iter().enumerate() {
                for (j, &b) in agents.iter().enumerate() {
                    if i < j && f(i, j) {
                        v.push((a, b));
                    }
                }
            }
            v
        };
        if let Some(e) = &self.edges {
            return Some(e.clone());
        }
        if let Some(m) = &self.adjacency {
            let mut v = Vec::new();
            for (r, row) in m.iter().enumerate() {
                for (c, &x) in row.iter().enumerate() {
                    if let (1, Some(&a), Some(&b)) = (x, agents.get(r), agents.get(c)) {
                        v.push([a, b]);
                    }
                }
            }
            return Some(v);
        }
        let edges = match self.topology {
            None => Vec::new(),
            Some(Topology::Ring) => both(pairs_of(&|i, j| j == i + 1 || (i == 0 && j + 1 == n))),
            Some(Topology::Line) => both(pairs_of(&|i, j| j == i + 1)),
            Some(Topology::Complete) => both(pairs_of(&|_, _| true)),
            Some(Topology::Star) => {
                let hub = self.hub.or_else(|| agents.first().copied());
                both(agents.iter().filter_map(|&a| hub.map(|h| (h, a))).collect())
            }
            Some(Topology::Grid) => {
                let cols = self.columns.unwrap_or(1).max(1);
                both(pairs_of(&|i, j| {
                    (j == i + 1 && j % cols != 0) || j == i + cols
                }))
            }
            Some(Topology::Knn) => return None,
        };
        Some(edges)
    }

    /// `knn`: each agent to its `k` nearest (by the given positions), both ways.
    pub fn knn_edges(k: usize, positions_m: &BTreeMap<u8, [f64; 3]>) -> Vec<[u8; 2]> {
        let mut set = BTreeSet::new();
        for (&a, pa) in positions_m {
            let mut others: Vec<(f64, u8)> = positions_m
                .iter()
                .filter(|(&b, _)| b != a)
                .map(|(&b, pb)| {
                    let d2: f64 = pa.iter().zip(pb).map(|(x, y)| (x - y) * (x - y)).sum();
                    (d2, b)
                })
                .collect();
            others.sort_by(|x, y| x.0.total_cmp(&y.0).then(x.1.cmp(&y.1)));
            for &(_, b) in others.iter().take(k) {
                set.insert([a, b]);
                set.insert([b, a]);
            }
        }
        set.into_iter().collect()
    }
}
