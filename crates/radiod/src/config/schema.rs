//! The config file's sections as plain serde structs.
//!
//! Every struct denies unknown keys, so a typo is an error rather than a silently ignored
//! setting. Defaults live next to the field they fill (`#[serde(default = …)]`) or, for
//! sections that are all defaults, in the section's `Default`. Everything here is data: the
//! checks that relate one value to another are in [`super::validate`].

use std::collections::BTreeMap;
use std::net::{Ipv4Addr, SocketAddr};
use std::path::PathBuf;

use crtp::uri::Uri;
use crtp::usb::AutoRetry;
use serde::de::{self, MapAccess, Visitor};
use serde::{Deserialize, Deserializer, Serialize};

/// `[takeoff.<name>]`, `[geofence]` and `safety.on_stale` deserialize straight into the session
/// core's own types (serde derives beside them), which know nothing of this module.
pub use crate::fleet::core::{Geofence, OnAirborne, OnStale, TakeoffRoutine, TakeoffStep, Until};

// Scalar defaults of single fields. The thesis's tables (PID, SGSF) are the `Default`s of
// their types, in `super::defaults`, which imports this module (not back); table 4.1's
// takeoff is `TakeoffRoutine`'s, beside it in the session core.

/// The thesis's computation rate (section 4.2.3, 8.4.2).
pub fn computation_rate_hz() -> u16 {
    100
}

/// Mocap staleness (and the safety reaction's default), ms: the session core's
/// [`DEFAULT_MOCAP_STALE`](crate::fleet::core::DEFAULT_MOCAP_STALE) in the config's unit.
pub fn stale_ms() -> u32 {
    crate::fleet::core::DEFAULT_MOCAP_STALE.as_millis() as u32
}

fn yes() -> bool {
    true
}

fn zero3() -> Vec<f64> {
    vec![0.0; 3]
}

/// The whole file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    #[serde(default)]
    pub daemon: DaemonConfig,
    /// `[[radio]]`: the Crazyradio dongles (or simulated radios).
    #[serde(default, rename = "radio", skip_serializing_if = "Vec::is_empty")]
    pub radios: Vec<RadioSection>,
    /// `[[crazyflie]]`: the fleet.
    #[serde(default, rename = "crazyflie", skip_serializing_if = "Vec::is_empty")]
    pub crazyflies: Vec<CrazyflieConfig>,
    /// `[takeoff.<name>]`: named takeoff routines. [`DEFAULT_TAKEOFF`] (table 4.1) exists
    /// without being written; a file may override it.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub takeoff: BTreeMap<String, TakeoffRoutine>,
    /// `[[mocap]]`: motion-capture sources.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub mocap: Vec<MocapConfig>,
    #[serde(default)]
    pub network: NetworkConfig,
    #[serde(default)]
    pub geofence: Geofence,
    #[serde(default)]
    pub safety: SafetyConfig,
    /// `[scheduler]`: the radio schedulers' policy, for every radio. Unset keys keep the
    /// built-in values.
    #[serde(default, skip_serializing_if = "SchedulerSection::is_empty")]
    pub scheduler: SchedulerSection,
    /// `[gateway]`: each Crazyflie as a CRTP-over-UDP endpoint for cflib (`docs/gateway.md`).
    /// Off unless enabled.
    #[serde(default, skip_serializing_if = "GatewayConfig::is_default")]
    pub gateway: GatewayConfig,
    /// `[federation]`: several radiod hosts sharing one fleet view over Zenoh
    /// (`docs/federation.md`). Off unless enabled.
    #[serde(default, skip_serializing_if = "FederationConfig::is_default")]
    pub federation: FederationConfig,
}

/// `[federation]` (`docs/federation.md`): this host's place in a lab of radiod hosts.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FederationConfig {
    /// Off by default: no Zenoh session is opened unless this is `true` (or
    /// `radiod --federation-host`).
    pub enabled: bool,
    /// The lab's name, the second chunk of every key (`radiod/<lab>/…`): hosts of one lab
    /// share it, and two labs on one network never see each other's keys.
    pub lab: String,
    /// This host's name, unique in the lab (`radiod/<lab>/host/<host>`). Required when
    /// enabled.
    pub host: String,
    /// Zenoh's mode: `peer` (the default; hosts connect to each other) or `client` (through
    /// a Zenoh router or peer named in `connect`).
    pub mode: FederationMode,
    /// Zenoh endpoints to listen on, `tcp/<ip>:<port>`. Loopback unless `allow_remote`.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub listen: Vec<String>,
    /// Zenoh endpoints to connect to, `tcp/<host>:<port>` (other hosts, or a router).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub connect: Vec<String>,
    /// Zenoh's multicast scouting (peers finding each other on the LAN). Off unless asked
    /// for: a lab names its hosts.
    pub multicast_scouting: bool,
    /// Listening off loopback where peers are not authenticated (plain `tcp/`, or TLS with
    /// `tls_client_auth = false`): anyone who reaches the port reads the fleet's state and can
    /// stop it. Not needed with mutual TLS, which authenticates every peer.
    pub allow_remote: bool,
    /// TLS (`docs/federation.md`, "TLS between hosts"): the lab's CA, PEM. A peer's
    /// certificate must chain to it. TLS is on when this, `tls_cert` and `tls_key` are set;
    /// every endpoint is then `tls/<host>:<port>`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub tls_ca: Option<PathBuf>,
    /// This host's certificate (chain), PEM, signed by the lab's CA: presented when it listens
    /// and, with `tls_client_auth`, when it connects.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub tls_cert: Option<PathBuf>,
    /// The private key of `tls_cert`, PEM (PKCS#8, PKCS#1 or SEC1). Only its path is in the
    /// config: the key itself is never logged or printed.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub tls_key: Option<PathBuf>,
    /// Mutual TLS (default true): a host that connects must present a certificate of the
    /// lab's CA, or its connection is refused. Off, the link is encrypted and the listening
    /// host authenticated, but anyone may connect.
    pub tls_client_auth: bool,
    /// How long a silent peer keeps its session (Zenoh's lease): the bound, together with
    /// one tick, on how long a host that vanished without closing its socket still counts
    /// as alive.
    pub lease_ms: u32,
    /// How often each local Crazyflie's state is published (`radiod/<lab>/cf/<name>/state`).
    pub state_rate_hz: u32,
    /// The lab's computation agents, every host's (`docs/federation.md`, "Computation across
    /// hosts"): every host of the lab lists the same numbers, so that `[network]` (a generated
    /// topology, or edges) is the same graph on each. An agent no local Crazyflie has is
    /// another host's; its packets go to that host over Zenoh. Empty: this host's agents only.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub agents: Vec<u8>,
}

/// `[federation] mode`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FederationMode {
    #[default]
    Peer,
    Client,
}

impl Default for FederationConfig {
    fn default() -> Self {
        FederationConfig {
            enabled: false,
            lab: "lab".to_owned(),
            host: String::new(),
            mode: FederationMode::Peer,
            listen: Vec::new(),
            connect: Vec::new(),
            multicast_scouting: false,
            allow_remote: false,
            tls_ca: None,
            tls_cert: None,
            tls_key: None,
            tls_client_auth: true,
            lease_ms: 3000,
            state_rate_hz: 10,
            agents: Vec::new(),
        }
    }
}

impl FederationConfig {
    fn is_default(&self) -> bool {
        *self == FederationConfig::default()
    }

    /// Whether TLS is on: any of `tls_ca`, `tls_cert`, `tls_key` set (validation requires
    /// all three then, so a half-given TLS is an error, never plain TCP).
    pub fn tls(&self) -> bool {
        self.tls_ca.is_some() || self.tls_cert.is_some() || self.tls_key.is_some()
    }

    /// Whether every peer that connects is authenticated (mutual TLS).
    pub fn peers_authenticated(&self) -> bool {
        self.tls() && self.tls_client_auth
    }
}

/// `[gateway]` (`docs/gateway.md`): the cflib gateway, one UDP port per Crazyflie.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GatewayConfig {
    /// Off by default: nothing listens unless this is `true` (or `radiod --gateway`).
    pub enabled: bool,
    /// The address the ports are bound on. Loopback by default; any other address needs
    /// `allow`, since UDP carries no token.
    pub bind: std::net::IpAddr,
    /// The first Crazyflie's port (config order); the next one gets `base_port + 1`, and so
    /// on. cflib's `udp://` scan probes 19850–19859.
    pub base_port: u16,
    /// The only source addresses served (every other datagram is dropped and counted).
    /// Empty: any source, which is allowed only on a loopback `bind`.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub allow: Vec<std::net::IpAddr>,
    /// A client heard from for this long is gone: its blocks are deleted and a lease it
    /// holds ends with the vehicle's end action. cflib pings every 100 ms while connected.
    pub idle_timeout_ms: u32,
    /// Clients served at once per Crazyflie; a further one is refused on its console port.
    pub max_clients: u16,
}

impl Default for GatewayConfig {
    fn default() -> Self {
        GatewayConfig {
            enabled: false,
            bind: std::net::IpAddr::V4(Ipv4Addr::LOCALHOST),
            base_port: 19850,
            allow: Vec::new(),
            idle_timeout_ms: 2000,
            max_clients: 4,
        }
    }
}

impl GatewayConfig {
    fn is_default(&self) -> bool {
        *self == GatewayConfig::default()
    }

    /// The port of the `index`th Crazyflie (config order), if it fits in 16 bits.
    pub fn port_of(&self, index: usize) -> Option<u16> {
        u16::try_from(index)
            .ok()
            .and_then(|i| self.base_port.checked_add(i))
    }
}

/// The routine a Crazyflie uses when it names none.
pub const DEFAULT_TAKEOFF: &str = "default";

/// `[daemon]`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DaemonConfig {
    /// The gRPC listen address.
    pub listen: SocketAddr,
    /// PEM certificate chain; TLS is on when this and `tls_key` are set.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub tls_cert: Option<PathBuf>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub tls_key: Option<PathBuf>,
    /// Bearer token clients must present. Required for a non-loopback `listen`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub token: Option<String>,
    /// Where recordings (MCAP) go.
    pub recording_dir: PathBuf,
    /// Where downloaded log/param TOCs are cached, one `%08X.json` per CRC. Absent:
    /// `$XDG_CACHE_HOME/radiod/toc` when that is set, else `<recording_dir>/toc-cache`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub toc_cache_dir: Option<PathBuf>,
    /// A tracing filter: `info`, or directives like `info,radiod::radio=debug`.
    pub log_level: String,
    /// `[daemon.limits]`: what the gRPC server holds for its clients.
    #[serde(skip_serializing_if = "ServerLimits::is_default")]
    pub limits: ServerLimits,
    /// `[daemon.recording]`: how a recording is split into files.
    #[serde(skip_serializing_if = "RecordingSection::is_default")]
    pub recording: RecordingSection,
    /// `[daemon.live_view]`: the Foxglove WebSocket view (off by default).
    #[serde(skip_serializing_if = "LiveViewSection::is_default")]
    pub live_view: LiveViewSection,
}

/// `[daemon.live_view]`: a live view of the run for Foxglove over its WebSocket protocol
/// (`crate::live`, `docs/live-view.md`). Off unless `enabled`; on loopback unless `listen` names
/// another address and `allow_remote` says so, since the protocol carries no token.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LiveViewSection {
    pub enabled: bool,
    /// Where the WebSocket server listens (default `127.0.0.1:8765`, Foxglove's own default
    /// port). Port 0 takes a free port; the URL radiod prints at start has the one it got.
    pub listen: SocketAddr,
    /// A `listen` off loopback is refused unless this is true: anyone who can reach it sees
    /// the whole run, and nothing asks who they are.
    pub allow_remote: bool,
    /// Events waiting between radiod and the view's task: 64 to 65536 (default 4096). When
    /// full, the new event is dropped and counted ([`crate::live::LiveViewStats::dropped`]).
    pub queue: u32,
    /// Frames each viewer's queue holds: 16 to 65536 (default 1024). A viewer that falls
    /// further behind loses its oldest messages, counted for it and in total
    /// ([`crate::live::LiveViewStats::viewer_dropped`]).
    pub client_backlog: u32,
    /// Viewers connected at once: 1 to 64 (default 8). One more is refused (HTTP 503) and
    /// counted.
    pub max_viewers: u32,
}

/// The bounds of [`LiveViewSection::queue`].
pub const LIVE_VIEW_QUEUE: std::ops::RangeInclusive<u32> = 64..=65536;
/// The bounds of [`LiveViewSection::client_backlog`].
pub const LIVE_VIEW_BACKLOG: std::ops::RangeInclusive<u32> = 16..=65536;
/// The bounds of [`LiveViewSection::max_viewers`].
pub const LIVE_VIEW_VIEWERS: std::ops::RangeInclusive<u32> = 1..=64;

impl Default for LiveViewSection {
    fn default() -> Self {
        LiveViewSection {
            enabled: false,
            listen: SocketAddr::from(([127, 0, 0, 1], 8765)),
            allow_remote: false,
            queue: 4096,
            client_backlog: 1024,
            max_viewers: 8,
        }
    }
}

impl LiveViewSection {
    fn is_default(&self) -> bool {
        *self == LiveViewSection::default()
    }
}

/// `[daemon.recording]`: a recording is a series of files, each a complete MCAP with its own
/// summary, so that what the recorder holds in memory (the writer's index of every chunk in
/// the file) is bounded however long it runs. A file ends at the first flush after either
/// limit (`docs/daemon.md`, "Recording").
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RecordingSection {
    /// The longest a file stays open, seconds: 1 to 3600 (default 300).
    pub split_after_s: u32,
    /// The largest a file grows, MiB: 1 to 4096 (default 512).
    pub split_after_mb: u32,
}

/// The largest [`RecordingSection::split_after_s`]: an hour of chunk indexes at one chunk a
/// second is about 5.4 MB for 65 channels.
pub const SPLIT_AFTER_S_MAX: u32 = 3600;
/// The largest [`RecordingSection::split_after_mb`].
pub const SPLIT_AFTER_MB_MAX: u32 = 4096;

impl Default for RecordingSection {
    fn default() -> Self {
        RecordingSection {
            split_after_s: 300,
            split_after_mb: 512,
        }
    }
}

impl RecordingSection {
    fn is_default(&self) -> bool {
        *self == RecordingSection::default()
    }

    /// [`crate::record::RecorderConfig::split_after`].
    pub fn split_after(&self) -> std::time::Duration {
        std::time::Duration::from_secs(u64::from(self.split_after_s))
    }

    /// [`crate::record::RecorderConfig::split_after_bytes`].
    pub fn split_after_bytes(&self) -> u64 {
        u64::from(self.split_after_mb) << 20
    }
}

/// `[daemon.limits]`: the gRPC server's bounds, so that no client (and no number of them)
/// can make radiod hold unbounded memory or sockets. What happens when each is reached is in
/// `docs/api.md` ("Limits").
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ServerLimits {
    /// TCP connections held at once; one more is accepted and closed at once.
    pub max_connections: u32,
    /// Server streams (watches, telemetry, logs, console, keep-alives, …) open at once on one
    /// connection; one more is RESOURCE_EXHAUSTED.
    pub max_streams_per_connection: u32,
    /// Server streams open at once over all connections; one more is RESOURCE_EXHAUSTED.
    pub max_streams_total: u32,
    /// HTTP/2 streams (calls of any kind) in flight on one connection: the SETTINGS value
    /// radiod announces; a client waits for a free one.
    pub max_http2_streams_per_connection: u32,
    /// The largest request message radiod decodes, in bytes; a larger one is OUT_OF_RANGE.
    pub max_request_bytes: u32,
    /// The largest HTTP/2 header list (metadata) accepted, in bytes.
    pub max_header_list_bytes: u32,
    /// A connection must send its first bytes (the HTTP/2 preface, or a TLS handshake)
    /// within this time, or it is closed.
    pub handshake_timeout_ms: u32,
    /// HTTP/2 PING interval on a connection that has been quiet this long.
    pub keepalive_interval_ms: u32,
    /// A PING not answered within this time closes the connection.
    pub keepalive_timeout_ms: u32,
}

impl Default for ServerLimits {
    fn default() -> Self {
        ServerLimits {
            max_connections: 256,
            max_streams_per_connection: 64,
            max_streams_total: 512,
            max_http2_streams_per_connection: 200,
            max_request_bytes: 1 << 20,
            max_header_list_bytes: 64 << 10,
            handshake_timeout_ms: 10_000,
            keepalive_interval_ms: 30_000,
            keepalive_timeout_ms: 10_000,
        }
    }
}

impl ServerLimits {
    fn is_default(&self) -> bool {
        *self == ServerLimits::default()
    }
}

impl Default for DaemonConfig {
    fn default() -> Self {
        DaemonConfig {
            listen: SocketAddr::from(([127, 0, 0, 1], 50051)),
            tls_cert: None,
            tls_key: None,
            token: None,
            recording_dir: PathBuf::from("recordings"),
            toc_cache_dir: None,
            log_level: "info".to_owned(),
            limits: ServerLimits::default(),
            recording: RecordingSection::default(),
            live_view: LiveViewSection::default(),
        }
    }
}

/// `[[radio]]`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RadioSection {
    /// What `crazyflie.radio` refers to.
    pub name: String,
    /// Which dongle: an index (`0`) or a USB serial (`"E7E7E7E7E7"`). Not for `kind = "sim"`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub dongle: Option<DongleSpec>,
    /// What the dongle is expected to be; radiod checks it at open.
    #[serde(default)]
    pub kind: RadioKind,
    /// Transmit power in dBm: -18, -12, -6 or 0.
    #[serde(default)]
    pub power_dbm: i8,
    /// Auto-retransmit count, 0–15.
    #[serde(default)]
    pub arc: AutoRetry,
}

/// `radio.kind`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
pub enum RadioKind {
    /// Crazyradio PA.
    #[default]
    #[serde(rename = "pa", alias = "PA")]
    Pa,
    /// Crazyradio 2.0.
    #[serde(rename = "2.0")]
    Crazyradio2,
    /// A simulated radio (no USB).
    #[serde(rename = "sim")]
    Sim,
}

/// `radio.dongle`: an index or a serial.
#[derive(Debug, Clone, PartialEq, Eq, Hash, Serialize)]
#[serde(untagged)]
pub enum DongleSpec {
    Index(u32),
    Serial(String),
}

impl<'de> Deserialize<'de> for DongleSpec {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl Visitor<'_> for V {
            type Value = DongleSpec;
            fn expecting(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
                f.write_str("a dongle index (0, 1, …) or a USB serial string")
            }
            fn visit_i64<E: de::Error>(self, v: i64) -> Result<DongleSpec, E> {
                u32::try_from(v)
                    .map(DongleSpec::Index)
                    .map_err(|_| E::custom(format!("dongle index {v} is out of range")))
            }
            fn visit_u64<E: de::Error>(self, v: u64) -> Result<DongleSpec, E> {
                u32::try_from(v)
                    .map(DongleSpec::Index)
                    .map_err(|_| E::custom(format!("dongle index {v} is out of range")))
            }
            fn visit_str<E: de::Error>(self, v: &str) -> Result<DongleSpec, E> {
                // Same rule as the URI's dongle segment, so a serial here is one there too.
                crtp::uri::Serial::new(v)
                    .map(|s| DongleSpec::Serial(s.as_str().to_owned()))
                    .map_err(E::custom)
            }
        }
        d.deserialize_any(V)
    }
}

/// `[[crazyflie]]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CrazyflieConfig {
    /// Unique; clients address the Crazyflie by it.
    pub name: String,
    /// `radio://…`, `sim://n` or `udp://host:port`.
    pub uri: Uri,
    /// The `[[radio]]` that carries it. May be left out when exactly one radio of the right
    /// kind exists; must be left out for `udp://` (those run on the daemon's `udp`
    /// scheduler).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub radio: Option<String>,
    /// Agent number in the computation network, 0–15, unique. Required when the computation
    /// is not `none`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub agent: Option<u8>,
    /// The mocap rigid body that tracks it; defaults to `name`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rigid_body: Option<String>,
    #[serde(default)]
    pub firmware: FirmwareKind,
    #[serde(default)]
    pub controller: ControllerConfig,
    #[serde(default)]
    pub computation: ComputationConfig,
    /// A routine name from `[takeoff]`, or an inline routine. Default: [`DEFAULT_TAKEOFF`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub takeoff: Option<TakeoffRef>,
    /// `[[crazyflie.log]]`: log blocks started at connect.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub log: Vec<LogBlock>,
    /// Groups a client can address together (`"front"`, `"all-pid"`).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub groups: Vec<String>,
}

impl CrazyflieConfig {
    /// The rigid-body name mocap reports it under.
    pub fn rigid_body(&self) -> &str {
        self.rigid_body.as_deref().unwrap_or(&self.name)
    }

    /// The takeoff routine's name, if it names one (not inline).
    pub fn takeoff_name(&self) -> Option<&str> {
        match &self.takeoff {
            None => Some(DEFAULT_TAKEOFF),
            Some(TakeoffRef::Named(n)) => Some(n),
            Some(TakeoffRef::Inline(_)) => None,
        }
    }
}

/// `crazyflie.firmware`: what the Crazyflie runs, which decides the wire formats.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FirmwareKind {
    /// The thesis's additions (`firmware/`): positions and setpoints on port 12 (NED),
    /// controller selection and gains on port 10, computation on port 11.
    #[default]
    Thesis,
    /// Stock Crazyflie firmware: external position on the localization port, setpoints via the
    /// commander; no port 10/11, so no SGSF, bypass, gain upload or computation.
    Stock,
}

/// `crazyflie.controller`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ControllerConfig {
    /// The controller selected at connect.
    #[serde(rename = "type")]
    pub kind: ControllerKind,
    /// PID gains to upload; absent means table 7.1 ([`PidTable::default`]). Loops left out
    /// of a given table also keep their table-7.1 gains.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pid: Option<PidTable>,
    /// SGSF gains to upload; absent means the firmware's defaults ([`SgsfGains::default`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sgsf: Option<SgsfGains>,
}

impl Default for ControllerConfig {
    fn default() -> Self {
        ControllerConfig {
            kind: ControllerKind::Pid,
            pid: None,
            sgsf: None,
        }
    }
}

impl ControllerConfig {
    /// The PID gains in effect.
    pub fn pid_gains(&self) -> PidTable {
        self.pid.clone().unwrap_or_default()
    }
    /// The SGSF gains in effect.
    pub fn sgsf_gains(&self) -> SgsfGains {
        self.sgsf.clone().unwrap_or_default()
    }
}

/// `controller.type`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ControllerKind {
    Pid,
    Sgsf,
    Bypass,
}

impl From<ControllerKind> for crtp::thesis::ControllerType {
    fn from(k: ControllerKind) -> Self {
        match k {
            ControllerKind::Pid => crtp::thesis::ControllerType::Pid,
            ControllerKind::Sgsf => crtp::thesis::ControllerType::Sgsf,
            ControllerKind::Bypass => crtp::thesis::ControllerType::Bypass,
        }
    }
}

/// One PID's gains, in the firmware's units (thesis-errata "Firmware PID units").
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PidGains {
    pub kp: f64,
    pub ki: f64,
    pub kd: f64,
    /// Bound on the integral state (error·s), ≥ 0.
    pub i_limit: f64,
}

/// `controller.pid`: the nine loops by name, each defaulting to table 7.1.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PidTable {
    pub x: PidGains,
    pub y: PidGains,
    pub z: PidGains,
    pub roll: PidGains,
    pub pitch: PidGains,
    pub yaw: PidGains,
    pub roll_rate: PidGains,
    pub pitch_rate: PidGains,
    pub yaw_rate: PidGains,
}

impl PidTable {
    /// The gains of one loop.
    pub fn get(&self, index: crtp::thesis::PidIndex) -> PidGains {
        use crtp::thesis::PidIndex as I;
        match index {
            I::X => self.x,
            I::Y => self.y,
            I::Z => self.z,
            I::Roll => self.roll,
            I::Pitch => self.pitch,
            I::Yaw => self.yaw,
            I::RollRate => self.roll_rate,
            I::PitchRate => self.pitch_rate,
            I::YawRate => self.yaw_rate,
        }
    }

    /// The config key of each loop, in port-10 index order.
    pub const KEYS: [&'static str; 9] = [
        "x",
        "y",
        "z",
        "roll",
        "pitch",
        "yaw",
        "roll_rate",
        "pitch_rate",
        "yaw_rate",
    ];
}

/// `controller.sgsf`: `K = [K_s | K_i]`, rows `u_T, u_A, u_E, u_R`, columns the states
/// `[u v w p q r x y z φ θ ψ]` (docs/protocol.md). Kept as nested vectors so that a wrong
/// shape is a validation error that says which row is wrong, not a serde length error.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SgsfGains {
    /// 4×12 state gains.
    pub k_s: Vec<Vec<f64>>,
    /// 4×12 gains on the state errors' integrals.
    pub k_i: Vec<Vec<f64>>,
}

/// `crazyflie.computation`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ComputationConfig {
    #[serde(rename = "type")]
    pub kind: ComputationKind,
    /// Computation rate, 1–1000 Hz (table 4.5 opcode 2; the thesis ran at 100 Hz).
    #[serde(default = "computation_rate_hz")]
    pub rate_hz: u16,
    /// Whether the computation runs from connect (table 4.5 opcode 0).
    #[serde(default = "yes")]
    pub enabled: bool,
    /// Parameters for `type = "localization"`; absent means [`LocalizationParams::default`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub localization: Option<LocalizationParams>,
    /// How the vehicle sends its state (port 11 opcode 3, `docs/protocol.md` "State
    /// encodings"): `"f32"` (the default, one 30-byte packet per neighbour), `"f16"` or
    /// `"i16"` (16-bit states, both neighbours' in one packet).
    #[serde(default, skip_serializing_if = "EncodingKind::is_f32")]
    pub encoding: EncodingKind,
    /// `encoding = "i16"` only: the step is 2^scale_exp (-24..=8; default
    /// [`DEFAULT_SCALE_EXP`], 0.24 mm over ±8 m).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scale_exp: Option<i8>,
    /// On-board estimation of the ranges' constant bias (port 11 opcode 4,
    /// `docs/localization.md` "Bias estimation"): `"off"` (the default, eq. 8.9 as the
    /// thesis has it), `"own"` (each agent its own) or `"shared"` (one for all agents).
    #[serde(default, skip_serializing_if = "is_bias_off")]
    pub bias_mode: crtp::thesis::BiasMode,
    /// The bias's gain, in (0, 10]; absent: [`DEFAULT_BIAS_GAIN`]. Not with `bias_mode = "off"`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bias_gain: Option<f32>,
    /// The gain schedule's hold, 0–60 s of the computation's own time: the bias stays at 0
    /// this long after each enable; absent: [`DEFAULT_BIAS_HOLD_S`]. Not with `bias_mode = "off"`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bias_hold_s: Option<f32>,
    /// The gate's speed `v0` (m/s of the computation's own time, 0–10; 0: no speed factor);
    /// absent: [`DEFAULT_BIAS_GATE`]'s. Not with `bias_mode = "off"`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bias_gate_speed_m_s: Option<f32>,
    /// The gate's range residual `e0` (m, 0–10; 0: no residual factor); absent:
    /// [`DEFAULT_BIAS_GATE`]'s. Not with `bias_mode = "off"`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bias_gate_residual_m: Option<f32>,
}

fn is_bias_off(m: &crtp::thesis::BiasMode) -> bool {
    *m == crtp::thesis::BiasMode::Off
}

/// `computation.bias_gain` when a bias mode is on and the key is absent. With no hold
/// ([`DEFAULT_BIAS_HOLD_S`]) and [`DEFAULT_BIAS_GATE`] it met both of issue 18's targets on
/// seeds 1–5: the biased flight test 5.0–7.0 cm, the static test 2.4–3.9 cm, within 0.3 cm of
/// the ungated g = 0.1 with no hold, seed by seed (`docs/localization.md`, "A gate on the bias").
pub const DEFAULT_BIAS_GAIN: f32 = 0.15;
/// `computation.bias_hold_s` when a bias mode is on and the key is absent (same source): no
/// hold, the gate doing what the hold did.
pub const DEFAULT_BIAS_HOLD_S: f32 = 0.0;
/// The gate a bias setting with a mode on sends when neither of its values is given (opcode 4's
/// [`crtp::thesis::BiasGate`]; same source): the residual's factor at 0.4 m, no speed factor
/// (agents that keep moving keep the estimate moving, and it would keep the bias slow). Each of
/// `computation.bias_gate_speed_m_s` and `bias_gate_residual_m` replaces its own half.
pub const DEFAULT_BIAS_GATE: crtp::thesis::BiasGate = crtp::thesis::BiasGate {
    speed_m_s: 0.0,
    residual_m: 0.4,
};

/// What a config or a request names besides the mode (port 11 opcode 4); each value absent
/// takes its default ([`DEFAULT_BIAS_GAIN`], [`DEFAULT_BIAS_HOLD_S`], [`DEFAULT_BIAS_GATE`]'s
/// half). [`BiasSetting::new`] checks it.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct BiasRequest {
    pub gain: Option<f32>,
    pub hold_s: Option<f32>,
    pub gate_speed_m_s: Option<f32>,
    pub gate_residual_m: Option<f32>,
}

impl BiasRequest {
    /// Whether nothing but the mode is named.
    pub fn is_empty(&self) -> bool {
        *self == BiasRequest::default()
    }
}

/// One bias-estimation setting (port 11 opcode 4), checked by [`BiasSetting::new`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BiasSetting {
    pub mode: crtp::thesis::BiasMode,
    pub gain: f32,
    pub hold_s: f32,
    /// The gain's gate: what was asked for, by half, else [`DEFAULT_BIAS_GATE`]'s, with a mode
    /// on; off with the mode off. Both halves 0 is no gate (opcode 4 goes out without it).
    pub gate: crtp::thesis::BiasGate,
}

/// Why a bias setting was refused (config, API and session share the rules).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum BiasSettingError {
    #[error(
        "bias gain {0} is outside (0, 10] (a gain of 0 never moves the estimate: use mode off)"
    )]
    Gain(f32),
    #[error("bias hold {0} s is outside 0-60 s")]
    Hold(f32),
    #[error("bias gate speed {0} m/s is outside 0-10 m/s (0 turns the speed factor off)")]
    GateSpeed(f32),
    #[error("bias gate residual {0} m is outside 0-10 m (0 turns the residual factor off)")]
    GateResidual(f32),
    #[error("a bias gain, hold or gate with the bias mode off")]
    SetWhileOff,
}

impl BiasSetting {
    /// Off, as a vehicle boots.
    pub const OFF: BiasSetting = BiasSetting {
        mode: crtp::thesis::BiasMode::Off,
        gain: 0.0,
        hold_s: 0.0,
        gate: crtp::thesis::BiasGate::OFF,
    };

    /// A setting from a mode and what else the request names (absent: the defaults). With the
    /// mode off nothing else may be named. The gain must be finite in (0, 10]
    /// ([`crtp::thesis::BIAS_GAIN_MAX`]), the hold finite in 0..=60 s, each gate value finite in
    /// 0..=10 ([`crtp::thesis::BIAS_GATE_SPEED_MAX_M_S`], [`crtp::thesis::BIAS_GATE_RESIDUAL_MAX_M`]).
    pub fn new(
        mode: crtp::thesis::BiasMode,
        r: BiasRequest,
    ) -> Result<BiasSetting, BiasSettingError> {
        if mode == crtp::thesis::BiasMode::Off {
            return if r.is_empty() {
                Ok(BiasSetting::OFF)
            } else {
                Err(BiasSettingError::SetWhileOff)
            };
        }
        let gain = r.gain.unwrap_or(DEFAULT_BIAS_GAIN);
        let hold_s = r.hold_s.unwrap_or(DEFAULT_BIAS_HOLD_S);
        let gate = crtp::thesis::BiasGate {
            speed_m_s: r.gate_speed_m_s.unwrap_or(DEFAULT_BIAS_GATE.speed_m_s),
            residual_m: r.gate_residual_m.unwrap_or(DEFAULT_BIAS_GATE.residual_m),
        };
        // NaN fails every comparison.
        if !(gain > 0.0 && gain <= crtp::thesis::BIAS_GAIN_MAX) {
            return Err(BiasSettingError::Gain(gain));
        }
        if !(0.0..=crtp::thesis::BIAS_HOLD_MAX_S).contains(&hold_s) {
            return Err(BiasSettingError::Hold(hold_s));
        }
        if !(0.0..=crtp::thesis::BIAS_GATE_SPEED_MAX_M_S).contains(&gate.speed_m_s) {
            return Err(BiasSettingError::GateSpeed(gate.speed_m_s));
        }
        if !(0.0..=crtp::thesis::BIAS_GATE_RESIDUAL_MAX_M).contains(&gate.residual_m) {
            return Err(BiasSettingError::GateResidual(gate.residual_m));
        }
        Ok(BiasSetting {
            mode,
            gain,
            hold_s,
            gate,
        })
    }

    /// The opcode 4 packet for the localization.
    pub fn message(&self) -> crtp::thesis::Computation {
        crtp::thesis::Computation::SetBiasEstimation {
            computation: crtp::thesis::ComputationType::Localization,
            mode: self.mode,
            gain: self.gain,
            hold_s: self.hold_s,
            gate: self.gate,
        }
    }
}

/// `computation.scale_exp` when `encoding = "i16"` does not set it.
pub const DEFAULT_SCALE_EXP: i8 = -12;

/// `computation.encoding`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EncodingKind {
    #[default]
    F32,
    F16,
    I16,
}

impl EncodingKind {
    fn is_f32(&self) -> bool {
        *self == EncodingKind::F32
    }
}

impl ComputationConfig {
    /// The wire encoding these keys name, or `None` when `scale_exp` is out of range or set
    /// for an encoding without one (the validator reports those).
    pub fn state_encoding(&self) -> Option<crtp::thesis::StateEncoding> {
        use crtp::thesis::StateEncoding;
        match (self.encoding, self.scale_exp) {
            (EncodingKind::F32, None) => Some(StateEncoding::F32),
            (EncodingKind::F16, None) => Some(StateEncoding::F16),
            (EncodingKind::I16, e) => {
                let scale_exp = e.unwrap_or(DEFAULT_SCALE_EXP);
                crtp::thesis::SCALE_EXP
                    .contains(&scale_exp)
                    .then_some(StateEncoding::I16 { scale_exp })
            }
            _ => None,
        }
    }

    /// The bias estimation these keys name (the validator reports a refused one).
    pub fn bias_setting(&self) -> Result<BiasSetting, BiasSettingError> {
        BiasSetting::new(
            self.bias_mode,
            BiasRequest {
                gain: self.bias_gain,
                hold_s: self.bias_hold_s,
                gate_speed_m_s: self.bias_gate_speed_m_s,
                gate_residual_m: self.bias_gate_residual_m,
            },
        )
    }
}

impl Default for ComputationConfig {
    fn default() -> Self {
        ComputationConfig {
            kind: ComputationKind::None,
            rate_hz: computation_rate_hz(),
            enabled: true,
            localization: None,
            encoding: EncodingKind::F32,
            scale_exp: None,
            bias_mode: crtp::thesis::BiasMode::Off,
            bias_gain: None,
            bias_hold_s: None,
            bias_gate_speed_m_s: None,
            bias_gate_residual_m: None,
        }
    }
}

/// `computation.type`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ComputationKind {
    None,
    Localization,
}

/// `computation.localization`: the port-11 localization update (chapter 8).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LocalizationParams {
    /// Forward-Euler step h of eq. 8.10, in seconds (> 0; the thesis used 0.01).
    pub step_h: f64,
    /// Consensus penalty gains k1, k2, k3 of eq. 8.6 (≥ 0).
    pub k1: f64,
    pub k2: f64,
    pub k3: f64,
    /// UWB TDMA slot 0–15; defaults to the agent number.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub tdma_slot: Option<u8>,
}

impl Default for LocalizationParams {
    /// The firmware's defaults (firmware/core/src/localization.c).
    fn default() -> Self {
        LocalizationParams {
            step_h: 0.01,
            k1: 1.0,
            k2: 1.0,
            k3: 1.0,
            tdma_slot: None,
        }
    }
}

/// `crazyflie.takeoff`: a name or an inline routine.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(untagged)]
pub enum TakeoffRef {
    Named(String),
    Inline(TakeoffRoutine),
}

impl<'de> Deserialize<'de> for TakeoffRef {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl<'de> Visitor<'de> for V {
            type Value = TakeoffRef;
            fn expecting(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
                f.write_str("a takeoff routine name or an inline { steps = [...] }")
            }
            fn visit_str<E: de::Error>(self, v: &str) -> Result<TakeoffRef, E> {
                Ok(TakeoffRef::Named(v.to_owned()))
            }
            fn visit_map<A: MapAccess<'de>>(self, m: A) -> Result<TakeoffRef, A::Error> {
                TakeoffRoutine::deserialize(de::value::MapAccessDeserializer::new(m))
                    .map(TakeoffRef::Inline)
            }
        }
        d.deserialize_any(V)
    }
}

/// `[[crazyflie.log]]`: a log block.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LogBlock {
    pub name: String,
    /// Sampling period in whole milliseconds, 1–65535: the block is started with
    /// START_BLOCK_V2 (1 ms units), which both firmwares support; the V1 START_BLOCK's
    /// 10 ms units would forbid e.g. 5 ms.
    pub period_ms: u16,
    /// TOC names, `group.name`.
    pub variables: Vec<String>,
}

/// `[[mocap]]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MocapConfig {
    pub kind: MocapKind,
    /// NatNet: the server's address (`"192.168.1.10"` or with a command port
    /// `"192.168.1.10:1510"`). VRPN: `"host[:port]"`. Not for `sim`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub address: Option<String>,
    /// NatNet multicast group for frame data (Motive's default is 239.255.42.99); absent
    /// means unicast.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub multicast_group: Option<Ipv4Addr>,
    /// Local interface address to join the multicast group on.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub interface: Option<Ipv4Addr>,
    /// How this source's coordinates map into the thesis's NED frame.
    #[serde(default)]
    pub frame: FrameTransform,
    /// A rigid body not reported for this long counts as lost.
    #[serde(default = "stale_ms")]
    pub stale_after_ms: u32,
    /// The flight room this source covers (an identifier). Under `[federation]`, a NatNet,
    /// VRPN or sim source publishes its frames as `radiod/<lab>/mocap/<room>/frame`, and a
    /// `federation` source takes that room's frames from whichever host publishes them.
    #[serde(default = "default_room")]
    pub room: String,
}

/// `mocap.room` when none is given.
pub fn default_room() -> String {
    DEFAULT_ROOM.to_owned()
}

/// The room of a `[[mocap]]` source that names none.
pub const DEFAULT_ROOM: &str = "main";

/// `mocap.kind`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MocapKind {
    Natnet,
    Vrpn,
    Sim,
    /// The room's frames from another host of the federation (`docs/federation.md`, "Mocap
    /// across hosts").
    Federation,
}

/// `mocap.frame`: a preset name or `{ matrix = [[…], […], […]], offset_m = [x, y, z] }`,
/// meaning `p_ned = matrix · p_source + offset_m`.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(untagged)]
pub enum FrameTransform {
    Preset(FramePreset),
    Explicit(ExplicitTransform),
}

impl Default for FrameTransform {
    fn default() -> Self {
        FrameTransform::Preset(FramePreset::ZupToNed)
    }
}

impl FrameTransform {
    /// The rotation/reflection and offset this transform stands for.
    pub fn explicit(&self) -> ExplicitTransform {
        match self {
            FrameTransform::Explicit(e) => e.clone(),
            FrameTransform::Preset(p) => p.explicit(),
        }
    }
}

impl<'de> Deserialize<'de> for FrameTransform {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl<'de> Visitor<'de> for V {
            type Value = FrameTransform;
            fn expecting(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
                f.write_str(
                    "\"zup_to_ned\", \"yup_to_ned\", \"identity\", \"thesis\" or \
                     { matrix = [[..], [..], [..]], offset_m = [x, y, z] }",
                )
            }
            fn visit_str<E: de::Error>(self, v: &str) -> Result<FrameTransform, E> {
                FramePreset::deserialize(de::value::StrDeserializer::<E>::new(v))
                    .map(FrameTransform::Preset)
            }
            fn visit_map<A: MapAccess<'de>>(self, m: A) -> Result<FrameTransform, A::Error> {
                ExplicitTransform::deserialize(de::value::MapAccessDeserializer::new(m))
                    .map(FrameTransform::Explicit)
            }
        }
        d.deserialize_any(V)
    }
}

/// Named frame transforms.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FramePreset {
    /// Source is right-handed z-up (x forward, y left): NED is `(x, −y, −z)`. Motive with
    /// "Up axis: Z", VRPN servers, our sim.
    ZupToNed,
    /// Source is Motive's default y-up (x, y up, z): NED is `(x, z, −y)`.
    YupToNed,
    /// Source already reports NED.
    Identity,
    /// The thesis's lab, appendix A inconsistency 7: the vehicles' fronts faced the z-up
    /// camera frame's −y axis, so in the vehicles' NED frame x (front) is camera −y, y (right)
    /// is camera −x and z (down) is camera −z: NED is `(−y, −x, −z)`. A proper rotation (180°
    /// about the x = −y diagonal), unlike a bare swap; the same matrix as
    /// `mocap::mapping::FrameTransform::thesis_appendix_a`.
    Thesis,
}

impl FramePreset {
    pub fn explicit(self) -> ExplicitTransform {
        let matrix = match self {
            FramePreset::ZupToNed => [[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]],
            FramePreset::Thesis => [[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]],
            FramePreset::YupToNed => [[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]],
            FramePreset::Identity => [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        };
        ExplicitTransform {
            matrix: matrix.iter().map(|r| r.to_vec()).collect(),
            offset_m: vec![0.0; 3],
        }
    }
}

/// An explicit transform. Nested vectors, so the shape check can say which row is wrong.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExplicitTransform {
    /// 3×3, a proper rotation (orthonormal, determinant +1).
    pub matrix: Vec<Vec<f64>>,
    /// Added after the rotation, metres, NED.
    #[serde(default = "zero3")]
    pub offset_m: Vec<f64>,
}

/// `[network]`: the computation network graph over agent numbers (thesis 4.1.5) and how
/// each link behaves.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct NetworkConfig {
    /// A generated graph. At most one of `topology`, `edges`, `adjacency`; none means no
    /// edges. Generated graphs are undirected (each edge both ways), over the agents in
    /// ascending order.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub topology: Option<Topology>,
    /// `topology = "grid"`: agents per row (row-major over ascending agents).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub columns: Option<usize>,
    /// `topology = "knn"`: neighbours per agent, by the distance between the agents' first
    /// poses (radiod waits up to 30 s for them; until then the network has no edges).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub k: Option<usize>,
    /// `topology = "star"`: the hub agent (default: the lowest agent number).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub hub: Option<u8>,
    /// Directed edges `[from, to]` by agent number.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub edges: Option<Vec<[u8; 2]>>,
    /// 0/1 matrix, row = from, column = to, over the agents in ascending order (as the
    /// thesis prints it in figure 4.1).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub adjacency: Option<Vec<Vec<u8>>>,
    /// The link model of every edge without an override (`None`: ideal), written with the
    /// keys of [`super::link_keys`].
    #[serde(with = "super::link_keys", skip_serializing_if = "Option::is_none")]
    pub default_link: Option<netemu::LinkModel>,
    /// `[[network.edge_link]]`: per-edge link models.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub edge_link: Vec<EdgeLink>,
    /// `[[network.partitions]]`: agents cut off from the rest for a while, timed from when the
    /// network is installed, in netemu's serde form (`agents`, `start_s`, `end_s`).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub partitions: Vec<netemu::PartitionSpec>,
}

/// `network.topology`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Topology {
    Ring,
    Line,
    Star,
    Complete,
    Grid,
    Knn,
}

/// `network.*.burst`: netemu's two-state bursty loss, as netemu (de)serializes it.
pub use netemu::GilbertElliott;

/// `[[network.edge_link]]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EdgeLink {
    pub from: u8,
    pub to: u8,
    /// Also apply to `to → from`.
    #[serde(default)]
    pub both_ways: bool,
    /// `None`: this edge is ideal whatever `default_link` says.
    #[serde(with = "super::link_keys")]
    pub link: Option<netemu::LinkModel>,
}

/// Default `safety.link_lost_ms` (docs/daemon.md, "Link quality", has the arithmetic): the
/// thesis firmware falls back 300 ms after its last position and the stock commander levels
/// out at 500 ms. LOST at 300 ms would be reported under 30 % loss each way every few minutes
/// of a healthy flight (an exchange fails with p = 0.51, and the scheduler's backoff leaves
/// about 14 attempts in 300 ms: 0.51^14 ≈ 8e-5 per run of failures, about 30 runs a second);
/// at 500 ms (about 18 attempts) once in hours. A false LOST clears the setpoint, so 500 ms:
/// at most 200 ms after the firmware's own fallback, far before its earliest cut (2.3 s).
pub const DEFAULT_LINK_LOST_MS: u32 = 500;

/// `[safety]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SafetyConfig {
    /// A flying Crazyflie whose pose is older than this triggers `on_stale`. Must be below
    /// the earliest the firmware's own fallback may stop the motors (2.3 s after the last
    /// position, `fleet::core::FIRMWARE_EARLIEST_CUT`).
    pub mocap_stale_ms: u32,
    pub on_stale: OnStale,
    /// `on_stale = "hold"` holds for at most this long past `mocap_stale_ms`, then lands.
    /// The default 50 ms starts the landing at 250 ms of mocap age, before the thesis
    /// firmware's own fallback at 300 ms; `mocap_stale_ms + stale_hold_ms` must stay below
    /// the firmware's earliest cut (2.3 s).
    pub stale_hold_ms: u32,
    /// What to do with a Crazyflie that is already airborne when radiod connects to it
    /// (after a restart): `"land"` it (the default) or `"take_over"` (hold it where it is).
    pub on_airborne: OnAirborne,
    /// How many times an emergency stop is sent (it is unacknowledged on broadcast).
    pub estop_repeats: u8,
    /// Reconnect backoff, doubling from min to max.
    pub reconnect_backoff_min_ms: u32,
    pub reconnect_backoff_max_ms: u32,
    /// In flight, `pm.vbat` below this for a second sets the "battery low" reason.
    pub battery_warn_v: f64,
    /// In flight, `pm.vbat` below this for a second lands the vehicle, whatever its lease's
    /// end action; a takeoff below it is refused.
    pub battery_land_v: f64,
    /// A link without an ack for this long is LOST (docs/daemon.md, "Link quality").
    pub link_lost_ms: u32,
}

impl Default for SafetyConfig {
    fn default() -> Self {
        SafetyConfig {
            mocap_stale_ms: stale_ms(),
            on_stale: OnStale::Land,
            stale_hold_ms: crate::fleet::core::DEFAULT_STALE_HOLD.as_millis() as u32,
            on_airborne: OnAirborne::Land,
            estop_repeats: 5,
            reconnect_backoff_min_ms: 100,
            reconnect_backoff_max_ms: 5000,
            battery_warn_v: f64::from(crate::fleet::core::DEFAULT_BATTERY_WARN_V),
            battery_land_v: f64::from(crate::fleet::core::DEFAULT_BATTERY_LAND_V),
            link_lost_ms: DEFAULT_LINK_LOST_MS,
        }
    }
}

/// `[scheduler]`: tuning for every radio's scheduler (docs/daemon.md, "The scheduler"). Each key
/// is optional; an unset one keeps the built-in value, shown in brackets.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SchedulerSection {
    /// The most exchanges one Crazyflie's turn runs back to back while it has traffic, and
    /// the longest run of computation packets a waiting request sits behind [8].
    #[serde(skip_serializing_if = "Option::is_none")]
    pub burst: Option<u8>,
    /// Outside inline mode, how long a Crazyflie's traffic may wait for the next position
    /// broadcast instead of costing an address change now; 0 turns the wait off [50].
    #[serde(skip_serializing_if = "Option::is_none")]
    pub defer_switch_max_ms: Option<u32>,
    /// How long a position broadcast waits for the rest of its group's fresh poses [2].
    #[serde(skip_serializing_if = "Option::is_none")]
    pub coalesce_window_ms: Option<u32>,
    /// The longest a quiet Crazyflie goes unpolled: the floor of its downlink rate [100].
    #[serde(skip_serializing_if = "Option::is_none")]
    pub poll_idle_ms: Option<u32>,
    /// The longest a Crazyflie with log or computation traffic goes unpolled [10].
    #[serde(skip_serializing_if = "Option::is_none")]
    pub poll_busy_ms: Option<u32>,
}

impl SchedulerSection {
    /// Nothing set.
    pub fn is_empty(&self) -> bool {
        *self == SchedulerSection::default()
    }
}
