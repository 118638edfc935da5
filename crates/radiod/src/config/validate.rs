//! The second pass: what serde cannot see because it relates values to each other or to
//! physical limits.
//!
//! Every finding carries the [`KeyPath`] of the value it is about, so that the caller can
//! point to its line. Findings come in a fixed section order; the caller sorts them by line.

use std::collections::{BTreeMap, BTreeSet};

use crtp::thesis::BiasMode;
use crtp::uri::Uri;

use super::error::{KeyPath, Problem};
use super::schema::*;

/// The highest agent number + 1 (the firmware's neighbour table, docs/protocol.md).
pub const MAX_AGENTS: u8 = 16;
/// The highest `[geofence] max_speed_mps` accepted: well above what a Crazyflie flies indoors
/// under mocap, so a typo (15 for 1.5) is refused rather than flown.
pub const MAX_SPEED_LIMIT_MPS: f64 = 5.0;
/// UWB TDMA slots (docs/protocol.md).
pub const MAX_TDMA_SLOTS: u8 = crtp::thesis::MAX_TDMA_SLOTS;
/// `safety.battery_*_v` range: a 1S LiPo's brown-out to full charge.
pub const BATTERY_MIN_V: f64 = 2.8;
pub const BATTERY_MAX_V: f64 = 4.2;
/// `safety.link_lost_ms` range: under 100 ms ordinary loss trips it; from 1900 ms on, LOST
/// would come too close to the firmware's earliest cut (`fleet::core::FIRMWARE_EARLIEST_CUT`,
/// 2.3 s after its last position) to mean anything.
pub const LINK_LOST_MIN_MS: u32 = 100;
pub const LINK_LOST_MAX_MS: u32 = 1900;
/// `geofence.margin_m` at most (the margin is for tracking error, not a second box).
pub const MAX_FENCE_MARGIN_M: f64 = 1.0;
/// Most Crazyflies one radio carries: with the stock packed positions (four to a packet)
/// 48 CFs' positions go out within 4.9 ms of a mocap frame on a Crazyradio 2.0 in inline mode
/// (the position latency target is 5 ms), and on a PA within its 10 ms; beyond 48 no dongle
/// keeps every vehicle's positions at 100 Hz within its target (`docs/BENCHMARKS.md`, "48 CFs
/// on a 2.0 in inline mode"). Whether a radio's whole load fits its air is the daemon's
/// warning at start (`radio::budget`), not a validation error: the model is a model.
pub const MAX_CRAZYFLIES_PER_RADIO: usize = 48;

/// `gateway.idle_timeout_ms` range: from 1 s (the shortest lease, `server::lease::TTL_RANGE`)
/// to 60 s (the longest).
pub const GATEWAY_IDLE_MS: (u32, u32) = (1000, 60_000);
/// `gateway.max_clients` at most: each client may hold log blocks of the vehicle's 16.
pub const GATEWAY_MAX_CLIENTS: u16 = 8;

/// `federation.lease_ms` range: under 500 ms a loaded host's keep-alives (a quarter of the
/// lease) miss it; over 60 s a vanished host would stay "reachable" for a minute.
pub const FEDERATION_LEASE_MS: (u32, u32) = (500, 60_000);
/// `federation.state_rate_hz` at most: the telemetry API's highest rate.
pub const FEDERATION_MAX_STATE_RATE_HZ: u32 = 100;
/// Endpoints per `federation.listen` / `federation.connect` list at most.
pub const FEDERATION_MAX_ENDPOINTS: usize = 16;

/// A `tcp/<host>:<port>` or `tls/<host>:<port>` Zenoh endpoint, as `[federation]` takes it:
/// the two transports this build's Zenoh has (TLS runs over TCP). `host` is an IP address or a
/// DNS name (IPv6 in brackets).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TcpEndpoint {
    pub host: String,
    pub port: u16,
    /// `tls/`: the link is TLS (`[federation] tls_*`).
    pub tls: bool,
}

impl TcpEndpoint {
    /// Parses `tcp/<host>:<port>` or `tls/<host>:<port>`; the error says what is wrong.
    pub fn parse(s: &str) -> Result<TcpEndpoint, String> {
        let (tls, rest) = match (s.strip_prefix("tcp/"), s.strip_prefix("tls/")) {
            (Some(rest), _) => (false, rest),
            (None, Some(rest)) => (true, rest),
            (None, None) => {
                return Err(format!(
                    "{s:?}: only tcp/<host>:<port> or tls/<host>:<port> endpoints (this \
                     radiod's Zenoh has the TCP and TLS transports only)"
                ))
            }
        };
        let Some((host, port)) = rest.rsplit_once(':') else {
            return Err(format!("{s:?}: no port (want tcp/<host>:<port>)"));
        };
        let port: u16 = port
            .parse()
            .map_err(|_| format!("{s:?}: the port {port:?} is not 0-65535"))?;
        let bare = host
            .strip_prefix('[')
            .and_then(|h| h.strip_suffix(']'))
            .unwrap_or(host);
        let name_ok = !bare.is_empty()
            && bare.len() <= 253
            && bare
                .bytes()
                .all(|b| b.is_ascii_alphanumeric() || b"-._:".contains(&b));
        if !name_ok {
            return Err(format!("{s:?}: {host:?} is not an address or host name"));
        }
        Ok(TcpEndpoint {
            host: bare.to_owned(),
            port,
            tls,
        })
    }

    /// The host as an IP address, if it is one.
    pub fn ip(&self) -> Option<std::net::IpAddr> {
        self.host.parse().ok()
    }

    /// Whether only this machine can reach it.
    pub fn is_loopback(&self) -> bool {
        self.ip().is_some_and(|ip| ip.is_loopback()) || self.host == "localhost"
    }
}

/// The log variables a udp:// Crazyflie's poses come from under a sim mocap source
/// (cfsim's ground truth, ENU).
pub const UDP_TRUTH_VARIABLES: [&str; 3] = ["sim.x", "sim.y", "sim.z"];

/// One finding.
pub type Finding = (KeyPath, Problem);

/// All findings.
pub fn validate(c: &Config) -> Vec<Finding> {
    let mut v = Validator::default();
    v.daemon(&c.daemon);
    v.radios(&c.radios);
    v.crazyflies(c);
    v.takeoffs(c);
    v.mocaps(&c.mocap);
    v.network(c);
    v.geofence(&c.geofence);
    v.safety(&c.safety);
    v.scheduler(&c.scheduler);
    v.gateway(c);
    v.federation(&c.federation);
    v.mocap_rooms(c);
    v.out
}

#[derive(Default)]
struct Validator {
    out: Vec<Finding>,
}

fn other(s: impl Into<String>) -> Problem {
    Problem::Other(s.into())
}

fn range(value: impl ToString, expected: &str) -> Problem {
    Problem::OutOfRange {
        value: value.to_string(),
        expected: expected.to_owned(),
    }
}

/// Names clients type and the file cross-references: no spaces, no quoting surprises.
fn is_ident(s: &str) -> bool {
    !s.is_empty()
        && s.len() <= 64
        && s.bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-')
}

impl Validator {
    fn push(&mut self, path: KeyPath, p: Problem) {
        self.out.push((path, p));
    }

    fn finite(&mut self, path: KeyPath, x: f64) -> bool {
        if x.is_finite() {
            // The wire carries f32: a finite f64 beyond its range would become infinite.
            if x.abs() > f64::from(f32::MAX) {
                self.push(path, range(x, "it must fit an f32 (|x| ≤ 3.4e38)"));
                return false;
            }
            true
        } else {
            self.push(path, Problem::NotFinite { value: x });
            false
        }
    }

    fn name(&mut self, path: KeyPath, s: &str) {
        if !is_ident(s) {
            self.push(
                path,
                other(format!(
                    "{s:?} is not a valid name: use 1-64 letters, digits, '_' or '-'"
                )),
            );
        }
    }

    /// Records `name` at `path`, reporting a duplicate of an earlier one.
    fn unique(
        &mut self,
        seen: &mut BTreeMap<String, KeyPath>,
        what: &'static str,
        name: String,
        path: KeyPath,
    ) {
        if let Some(first) = seen.get(&name) {
            self.push(
                path,
                Problem::Duplicate {
                    what,
                    name,
                    first: first.clone(),
                },
            );
        } else {
            seen.insert(name, path);
        }
    }

    fn daemon(&mut self, d: &DaemonConfig) {
        let p = KeyPath::root().key("daemon");
        let l = &d.limits;
        for (key, value) in [
            ("max_connections", l.max_connections),
            ("max_streams_per_connection", l.max_streams_per_connection),
            ("max_streams_total", l.max_streams_total),
            (
                "max_http2_streams_per_connection",
                l.max_http2_streams_per_connection,
            ),
            ("max_request_bytes", l.max_request_bytes),
            ("max_header_list_bytes", l.max_header_list_bytes),
            ("handshake_timeout_ms", l.handshake_timeout_ms),
            ("keepalive_interval_ms", l.keepalive_interval_ms),
            ("keepalive_timeout_ms", l.keepalive_timeout_ms),
        ] {
            if value == 0 {
                self.push(
                    p.key("limits").key(key),
                    range(value, "at least 1 (a zero limit would refuse every client)"),
                );
            }
        }
        if d.tls_cert.is_some() != d.tls_key.is_some() {
            let missing = if d.tls_cert.is_some() {
                "tls_key"
            } else {
                "tls_cert"
            };
            self.push(
                p.key(if d.tls_cert.is_some() {
                    "tls_cert"
                } else {
                    "tls_key"
                }),
                other(format!(
                    "TLS needs both tls_cert and tls_key; {missing} is missing"
                )),
            );
        }
        if !d.listen.ip().is_loopback() && d.token.is_none() {
            self.push(
                p.key("listen"),
                other(format!(
                    "listening on {} (not loopback) needs a token: anyone on the network could \
                     fly the fleet",
                    d.listen
                )),
            );
        }
        if matches!(&d.token, Some(t) if t.len() < 16) {
            self.push(
                p.key("token"),
                other("the token must be at least 16 characters"),
            );
        }
        if d.log_level.trim().is_empty() {
            self.push(
                p.key("log_level"),
                other("must not be empty (e.g. \"info\")"),
            );
        }
        if d.recording_dir.as_os_str().is_empty() {
            self.push(p.key("recording_dir"), other("must not be empty"));
        }
        let v = &d.live_view;
        let lv = p.key("live_view");
        if !v.listen.ip().is_loopback() && !v.allow_remote {
            self.push(
                lv.key("listen"),
                other(format!(
                    "the live view on {} (not loopback) needs `allow_remote = true`: the \
                     Foxglove protocol has no token, so anyone who reaches it sees the whole run",
                    v.listen
                )),
            );
        }
        if v.enabled && v.listen.port() != 0 && v.listen == d.listen {
            self.push(
                lv.key("listen"),
                other(format!("{} is the gRPC listen address", v.listen)),
            );
        }
        if !LIVE_VIEW_QUEUE.contains(&v.queue) {
            self.push(lv.key("queue"), range(v.queue, "64 to 65536 events"));
        }
        if !LIVE_VIEW_BACKLOG.contains(&v.client_backlog) {
            self.push(
                lv.key("client_backlog"),
                range(v.client_backlog, "16 to 65536 messages"),
            );
        }
        if !LIVE_VIEW_VIEWERS.contains(&v.max_viewers) {
            self.push(
                lv.key("max_viewers"),
                range(v.max_viewers, "1 to 64 viewers"),
            );
        }
        let r = &d.recording;
        if !(1..=SPLIT_AFTER_S_MAX).contains(&r.split_after_s) {
            self.push(
                p.key("recording").key("split_after_s"),
                range(r.split_after_s, &format!("1 to {SPLIT_AFTER_S_MAX} s")),
            );
        }
        if !(1..=SPLIT_AFTER_MB_MAX).contains(&r.split_after_mb) {
            self.push(
                p.key("recording").key("split_after_mb"),
                range(r.split_after_mb, &format!("1 to {SPLIT_AFTER_MB_MAX} MiB")),
            );
        }
    }

    fn radios(&mut self, radios: &[RadioSection]) {
        let mut names = BTreeMap::new();
        let mut dongles = BTreeMap::new();
        for (i, r) in radios.iter().enumerate() {
            let p = KeyPath::root().key("radio").index(i);
            self.name(p.key("name"), &r.name);
            self.unique(&mut names, "radio name", r.name.clone(), p.key("name"));
            match (&r.dongle, r.kind) {
                (Some(_), RadioKind::Sim) => self.push(
                    p.key("dongle"),
                    other("a simulated radio has no dongle; remove `dongle` or change `kind`"),
                ),
                (None, RadioKind::Pa | RadioKind::Crazyradio2) => self.push(
                    p.key("dongle"),
                    other("a Crazyradio needs `dongle` (an index like 0, or its USB serial)"),
                ),
                (Some(d), _) => {
                    let key = match d {
                        DongleSpec::Index(n) => n.to_string(),
                        DongleSpec::Serial(s) => s.to_ascii_uppercase(),
                    };
                    self.unique(&mut dongles, "dongle", key, p.key("dongle"));
                }
                (None, RadioKind::Sim) => {}
            }
            if ![-18, -12, -6, 0].contains(&r.power_dbm) {
                self.push(
                    p.key("power_dbm"),
                    range(r.power_dbm, "one of -18, -12, -6, 0"),
                );
            }
        }
    }

    fn crazyflies(&mut self, c: &Config) {
        let mut names = BTreeMap::new();
        let mut agents = BTreeMap::new();
        let mut slots = BTreeMap::new();
        let mut per_radio: BTreeMap<&str, usize> = BTreeMap::new();
        let mut links = BTreeMap::new();
        let mut bodies = BTreeMap::new();
        for (i, cf) in c.crazyflies.iter().enumerate() {
            let p = KeyPath::root().key("crazyflie").index(i);
            self.name(p.key("name"), &cf.name);
            self.unique(&mut names, "crazyflie name", cf.name.clone(), p.key("name"));
            if let Some(a) = cf.agent {
                if a >= MAX_AGENTS {
                    self.push(p.key("agent"), range(a, "0-15"));
                }
                self.unique(&mut agents, "agent number", a.to_string(), p.key("agent"));
            }
            if let Uri::RadioBroadcast(_) = cf.uri {
                self.push(
                    p.key("uri"),
                    other("a Crazyflie needs a unicast radio:// URI; radiobroadcast:// reaches every Crazyflie on a channel"),
                );
            }
            let radio = self.radio_of(c, cf, &p);
            // Two Crazyflies at one address would answer each other's packets.
            let link = match (&cf.uri, radio) {
                (Uri::Radio(r), Some(radio)) => {
                    Some(format!("{radio}/{}/{}", r.channel(), r.address()))
                }
                (Uri::Radio(_) | Uri::RadioBroadcast(_), _) => None,
                (u, _) => Some(u.to_string()),
            };
            if let Some(link) = link {
                self.unique(&mut links, "link", link, p.key("uri"));
            }
            if let Some(radio) = radio {
                let n = per_radio.entry(radio).or_default();
                *n += 1;
                if *n == MAX_CRAZYFLIES_PER_RADIO + 1 {
                    self.push(
                        p.key("radio"),
                        range(
                            format!("crazyflie #{} on radio {radio:?}", *n),
                            &format!("at most {MAX_CRAZYFLIES_PER_RADIO} per radio"),
                        ),
                    );
                }
            }
            if matches!(&cf.rigid_body, Some(b) if b.trim().is_empty()) {
                self.push(p.key("rigid_body"), other("must not be empty"));
            }
            // One body feeding two vehicles would fly both on one pose.
            let body_key = if cf.rigid_body.is_some() {
                "rigid_body"
            } else {
                "name"
            };
            self.unique(
                &mut bodies,
                "rigid body",
                cf.rigid_body().to_owned(),
                p.key(body_key),
            );
            self.controller(&p.key("controller"), cf);
            self.computation(&p.key("computation"), cf, &mut slots);
            if let Some(TakeoffRef::Inline(r)) = &cf.takeoff {
                self.routine(&p.key("takeoff"), r, &c.geofence);
            }
            let mut blocks = BTreeMap::new();
            for (j, b) in cf.log.iter().enumerate() {
                let bp = p.key("log").index(j);
                self.name(bp.key("name"), &b.name);
                self.unique(
                    &mut blocks,
                    "log block name",
                    b.name.clone(),
                    bp.key("name"),
                );
                self.log_block(&bp, b);
            }
            for (j, g) in cf.groups.iter().enumerate() {
                self.name(p.key("groups").index(j), g);
            }
            self.udp_truth(c, cf, &p);
        }
    }

    /// The sim mocap source positions a udp:// Crazyflie from cfsim's ground truth, which
    /// reaches radiod only as log variables.
    fn udp_truth(&mut self, c: &Config, cf: &CrazyflieConfig, p: &KeyPath) {
        if !matches!(cf.uri, Uri::Udp(_)) || !c.mocap.iter().any(|m| m.kind == MocapKind::Sim) {
            return;
        }
        let has_truth = cf.log.iter().any(|b| {
            UDP_TRUTH_VARIABLES
                .iter()
                .all(|v| b.variables.iter().any(|x| x == v))
        });
        if !has_truth {
            self.push(
                p.key("log"),
                other(
                    "with a `kind = \"sim\"` mocap source, a udp:// Crazyflie is positioned from \
                     cfsim's ground truth: add a log block with sim.x, sim.y and sim.z \
                     (e.g. period_ms = 10)",
                ),
            );
        }
    }

    /// Checks `crazyflie.radio` against the URI and the `[[radio]]` list; returns the radio
    /// this Crazyflie ends up on, if any.
    fn radio_of<'c>(
        &mut self,
        c: &'c Config,
        cf: &'c CrazyflieConfig,
        p: &KeyPath,
    ) -> Option<&'c str> {
        let wanted: &[RadioKind] = match &cf.uri {
            Uri::Radio(_) | Uri::RadioBroadcast(_) => &[RadioKind::Pa, RadioKind::Crazyradio2],
            Uri::Sim(_) => &[RadioKind::Sim],
            Uri::Udp(_) => &[],
        };
        let kind_word = if wanted.contains(&RadioKind::Sim) {
            "simulated"
        } else {
            "Crazyradio"
        };
        match &cf.radio {
            Some(name) => {
                let Some(r) = c.radios.iter().find(|r| &r.name == name) else {
                    let known: Vec<_> = c.radios.iter().map(|r| r.name.as_str()).collect();
                    self.push(
                        p.key("radio"),
                        Problem::UnknownReference {
                            what: "radio",
                            name: name.clone(),
                            hint: if known.is_empty() {
                                " (there is no [[radio]] section)".to_owned()
                            } else {
                                format!(" (known radios: {})", known.join(", "))
                            },
                        },
                    );
                    return None;
                };
                if wanted.is_empty() {
                    self.push(
                        p.key("radio"),
                        other("a udp:// Crazyflie is not reached through a radio; remove `radio`"),
                    );
                    return None;
                }
                if !wanted.contains(&r.kind) {
                    self.push(
                        p.key("radio"),
                        other(format!(
                            "{} needs a {kind_word} radio, but radio {name:?} is kind {:?}",
                            cf.uri, r.kind
                        )),
                    );
                }
                if let (Some(uri_dongle), Some(d)) = (uri_dongle(&cf.uri), &r.dongle) {
                    if !same_dongle(uri_dongle, d) {
                        self.push(
                            p.key("uri"),
                            other(format!(
                                "the URI's dongle {uri_dongle} contradicts radio {name:?} (dongle {}); \
                                 write `*` in the URI to let `radio` decide",
                                match d {
                                    DongleSpec::Index(n) => n.to_string(),
                                    DongleSpec::Serial(s) => s.clone(),
                                }
                            )),
                        );
                    }
                }
                Some(&r.name)
            }
            None if wanted.is_empty() => None,
            None => {
                let fitting: Vec<_> = c
                    .radios
                    .iter()
                    .filter(|r| wanted.contains(&r.kind))
                    .collect();
                match fitting.as_slice() {
                    [only] => Some(&only.name),
                    [] => {
                        self.push(
                            p.key("uri"),
                            other(format!(
                                "{} needs a {kind_word} [[radio]]; none is defined",
                                cf.uri
                            )),
                        );
                        None
                    }
                    _ => {
                        self.push(
                            p.key("uri"),
                            other(format!(
                                "there are {} {kind_word} radios: say which with `radio = \"…\"`",
                                fitting.len()
                            )),
                        );
                        None
                    }
                }
            }
        }
    }

    fn controller(&mut self, p: &KeyPath, cf: &CrazyflieConfig) {
        let ctl = &cf.controller;
        if cf.firmware == FirmwareKind::Stock {
            // (key, what): the first thing here that only port 10 can do.
            let thesis_only = match ctl.kind {
                ControllerKind::Sgsf => Some(("type", "controller type \"sgsf\"")),
                ControllerKind::Bypass => Some(("type", "controller type \"bypass\"")),
                ControllerKind::Pid if ctl.pid.is_some() => Some(("pid", "uploading PID gains")),
                ControllerKind::Pid if ctl.sgsf.is_some() => Some(("sgsf", "uploading SGSF gains")),
                ControllerKind::Pid => None,
            };
            if let Some((key, what)) = thesis_only {
                self.push(
                    p.key(key),
                    other(format!(
                        "{what} needs firmware = \"thesis\" (port 10); stock firmware runs its own PID"
                    )),
                );
            }
        }
        if let Some(t) = &ctl.pid {
            for (key, idx) in PidTable::KEYS.iter().zip(crtp::thesis::PidIndex::ALL) {
                let gp = p.key("pid").key(key);
                let gains = t.get(idx);
                for (name, value) in [
                    ("kp", gains.kp),
                    ("ki", gains.ki),
                    ("kd", gains.kd),
                    ("i_limit", gains.i_limit),
                ] {
                    if self.finite(gp.key(name), value) && name == "i_limit" && value < 0.0 {
                        self.push(gp.key(name), range(value, "i_limit must be ≥ 0"));
                    }
                }
            }
        }
        if let Some(s) = &ctl.sgsf {
            let sp = p.key("sgsf");
            self.matrix(&sp.key("k_s"), &s.k_s, 4, 12);
            self.matrix(&sp.key("k_i"), &s.k_i, 4, 12);
        }
    }

    /// `rows × cols`, every entry finite; reports the first wrong row.
    fn matrix(&mut self, p: &KeyPath, m: &[Vec<f64>], rows: usize, cols: usize) {
        let shape = format!("{rows}×{cols}");
        if m.len() != rows {
            self.push(
                p.clone(),
                Problem::Shape {
                    expected: format!("{shape} ({rows} rows)"),
                    found: format!("{} rows", m.len()),
                },
            );
            return;
        }
        for (r, row) in m.iter().enumerate() {
            if row.len() != cols {
                self.push(
                    p.index(r),
                    Problem::Shape {
                        expected: format!("{shape} ({cols} columns in every row)"),
                        found: format!("{} columns in row {}", row.len(), r + 1),
                    },
                );
                return;
            }
            for (k, &x) in row.iter().enumerate() {
                if !self.finite(p.index(r).index(k), x) {
                    return;
                }
            }
        }
    }

    fn computation(
        &mut self,
        p: &KeyPath,
        cf: &CrazyflieConfig,
        slots: &mut BTreeMap<String, KeyPath>,
    ) {
        let comp = &cf.computation;
        if !(1..=1000).contains(&comp.rate_hz) {
            self.push(p.key("rate_hz"), range(comp.rate_hz, "1-1000 Hz"));
        }
        if comp.state_encoding().is_none() {
            let why = if comp.encoding == EncodingKind::I16 {
                range(comp.scale_exp.unwrap_or_default(), "-24..=8")
            } else {
                other("scale_exp is for encoding = \"i16\" only")
            };
            self.push(p.key("scale_exp"), why);
        }
        match comp.bias_setting() {
            Err(BiasSettingError::Gain(g)) => {
                self.push(p.key("bias_gain"), range(g, "(0, 10]"));
            }
            Err(BiasSettingError::Hold(h)) => {
                self.push(p.key("bias_hold_s"), range(h, "0-60 s"));
            }
            Err(BiasSettingError::GateSpeed(v)) => {
                self.push(p.key("bias_gate_speed_m_s"), range(v, "0-10 m/s"));
            }
            Err(BiasSettingError::GateResidual(v)) => {
                self.push(p.key("bias_gate_residual_m"), range(v, "0-10 m"));
            }
            Err(BiasSettingError::SetWhileOff) => {
                // The first key given, in the order the reference lists them.
                let key = [
                    ("bias_gain", comp.bias_gain),
                    ("bias_hold_s", comp.bias_hold_s),
                    ("bias_gate_speed_m_s", comp.bias_gate_speed_m_s),
                    ("bias_gate_residual_m", comp.bias_gate_residual_m),
                ]
                .into_iter()
                .find_map(|(k, v)| v.map(|_| k))
                .unwrap_or("bias_mode");
                self.push(
                    p.key(key),
                    other("with bias_mode = \"off\" (set bias_mode = \"own\" or \"shared\")"),
                );
            }
            Ok(b) if b.mode != BiasMode::Off && comp.kind != ComputationKind::Localization => {
                self.push(
                    p.key("bias_mode"),
                    other("bias estimation is for type = \"localization\" only"),
                );
            }
            Ok(_) => {}
        }
        if comp.kind == ComputationKind::None && comp.encoding != EncodingKind::F32 {
            self.push(
                p.key("encoding"),
                other("an encoding with type = \"none\" (did you mean type = \"localization\"?)"),
            );
        }
        match comp.kind {
            ComputationKind::None => {
                if comp.localization.is_some() {
                    self.push(
                        p.key("localization"),
                        other("localization parameters with type = \"none\" (did you mean type = \"localization\"?)"),
                    );
                }
            }
            ComputationKind::Localization => {
                if cf.firmware == FirmwareKind::Stock {
                    self.push(
                        p.key("type"),
                        other("a computation needs firmware = \"thesis\" (port 11)"),
                    );
                }
                let Some(agent) = cf.agent else {
                    self.push(
                        p.key("type"),
                        other("a computation needs the Crazyflie's `agent` number"),
                    );
                    return;
                };
                let l = comp.localization.unwrap_or_default();
                let lp = p.key("localization");
                if self.finite(lp.key("step_h"), l.step_h) && l.step_h <= 0.0 {
                    self.push(lp.key("step_h"), range(l.step_h, "step_h must be > 0 s"));
                }
                for (k, v) in [("k1", l.k1), ("k2", l.k2), ("k3", l.k3)] {
                    if self.finite(lp.key(k), v) && v < 0.0 {
                        self.push(lp.key(k), range(v, "gains must be ≥ 0"));
                    }
                }
                let slot = l.tdma_slot.unwrap_or(agent);
                if slot >= MAX_TDMA_SLOTS {
                    self.push(lp.key("tdma_slot"), range(slot, "0-15"));
                } else if comp.enabled {
                    // Two decks ranging in one slot collide.
                    self.unique(slots, "TDMA slot", slot.to_string(), lp.key("tdma_slot"));
                }
            }
        }
    }

    fn takeoffs(&mut self, c: &Config) {
        for (name, r) in &c.takeoff {
            let p = KeyPath::root().key("takeoff").key(name);
            self.name(p.clone(), name);
            self.routine(&p, r, &c.geofence);
        }
        for (i, cf) in c.crazyflies.iter().enumerate() {
            if let Some(TakeoffRef::Named(n)) = &cf.takeoff {
                if n != DEFAULT_TAKEOFF && !c.takeoff.contains_key(n) {
                    let mut known: Vec<_> = c.takeoff.keys().map(String::as_str).collect();
                    if !known.contains(&DEFAULT_TAKEOFF) {
                        known.insert(0, DEFAULT_TAKEOFF);
                    }
                    self.push(
                        KeyPath::root().key("crazyflie").index(i).key("takeoff"),
                        Problem::UnknownReference {
                            what: "takeoff routine",
                            name: n.clone(),
                            hint: format!(" (known: {})", known.join(", ")),
                        },
                    );
                }
            }
        }
    }

    fn routine(&mut self, p: &KeyPath, r: &TakeoffRoutine, fence: &Geofence) {
        if r.steps.is_empty() {
            self.push(
                p.key("steps"),
                other("a takeoff routine needs at least one step"),
            );
            return;
        }
        let last = r.steps.len() - 1;
        for (i, s) in r.steps.iter().enumerate() {
            let sp = p.key("steps").index(i);
            match (s.until, i == last) {
                (Some(_), true) => self.push(
                    sp.key("until"),
                    other("the final step holds its thrust until the z controller takes over; remove `until`"),
                ),
                (None, false) => self.push(
                    sp.clone(),
                    other("every step but the last needs `until = { elapsed_s = … }` or `{ height_m = … }`"),
                ),
                (Some(Until::ElapsedS(t)), false) => {
                    let up = sp.key("until").key("elapsed_s");
                    if self.finite(up.clone(), t) && t <= 0.0 {
                        self.push(up, range(t, "elapsed_s must be > 0"));
                    }
                }
                (Some(Until::HeightM(h)), false) => {
                    let up = sp.key("until").key("height_m");
                    let ceiling = fence.max_m[2];
                    if self.finite(up.clone(), h) && (h <= 0.0 || h >= ceiling) {
                        self.push(
                            up,
                            range(
                                h,
                                &format!(
                                    "height_m is metres above the floor (positive up), > 0 and below the geofence top ({ceiling} m)"
                                ),
                            ),
                        );
                    }
                }
                (None, true) => {}
            }
        }
    }

    fn log_block(&mut self, p: &KeyPath, b: &LogBlock) {
        if b.period_ms == 0 {
            self.push(
                p.key("period_ms"),
                range(
                    0,
                    "1-65535 ms (whole milliseconds, started with START_BLOCK_V2)",
                ),
            );
        }
        if b.variables.is_empty() {
            self.push(
                p.key("variables"),
                other("a log block needs at least one variable"),
            );
        }
        let mut seen = BTreeMap::new();
        for (i, v) in b.variables.iter().enumerate() {
            let vp = p.key("variables").index(i);
            let ok = matches!(v.split_once('.'), Some((g, n))
                if !g.is_empty() && !n.is_empty() && !n.contains('.')
                    && v.bytes().all(|c| c.is_ascii_alphanumeric() || c == b'_' || c == b'.'));
            if !ok {
                self.push(
                    vp.clone(),
                    other(format!(
                        "{v:?} is not a log variable name: expected \"group.name\""
                    )),
                );
            }
            self.unique(&mut seen, "log variable", v.clone(), vp);
        }
    }

    fn mocaps(&mut self, sources: &[MocapConfig]) {
        for (i, m) in sources.iter().enumerate() {
            let p = KeyPath::root().key("mocap").index(i);
            match (m.kind, &m.address) {
                (MocapKind::Natnet | MocapKind::Vrpn, None) => self.push(
                    p.key("address"),
                    other("this mocap kind needs the server's `address`"),
                ),
                (MocapKind::Sim, Some(_)) => {
                    self.push(p.key("address"), other("simulated mocap has no address"))
                }
                (MocapKind::Federation, Some(_)) => self.push(
                    p.key("address"),
                    other("a federation source has no address: it takes its room's frames from whichever host publishes them"),
                ),
                (_, Some(a)) if a.trim().is_empty() || a.contains(char::is_whitespace) => self
                    .push(
                        p.key("address"),
                        other(format!("{a:?} is not a host or host:port")),
                    ),
                _ => {}
            }
            if m.kind != MocapKind::Natnet {
                for (key, set) in [
                    ("multicast_group", m.multicast_group.is_some()),
                    ("interface", m.interface.is_some()),
                ] {
                    if set {
                        self.push(p.key(key), other("multicast applies to NatNet only"));
                    }
                }
            }
            if let Some(g) = m.multicast_group {
                if !g.is_multicast() {
                    self.push(
                        p.key("multicast_group"),
                        range(g, "a multicast address, 224.0.0.0-239.255.255.255"),
                    );
                }
            }
            if m.stale_after_ms == 0 {
                self.push(p.key("stale_after_ms"), range(0, "> 0 ms"));
            }
            if let FrameTransform::Explicit(e) = &m.frame {
                let fp = p.key("frame");
                let before = self.out.len();
                self.matrix(&fp.key("matrix"), &e.matrix, 3, 3);
                if e.offset_m.len() != 3 {
                    self.push(
                        fp.key("offset_m"),
                        Problem::Shape {
                            expected: "[x, y, z]".to_owned(),
                            found: format!("{} values", e.offset_m.len()),
                        },
                    );
                } else {
                    for (k, &x) in e.offset_m.iter().enumerate() {
                        self.finite(fp.key("offset_m").index(k), x);
                    }
                }
                if self.out.len() == before && !proper_rotation(&e.matrix) {
                    self.push(
                        fp.key("matrix"),
                        other(
                            "the matrix must be a rotation (orthonormal, determinant +1): a scale \
                             would distort poses and a reflection would make NED left-handed",
                        ),
                    );
                }
            }
        }
    }

    fn network(&mut self, c: &Config) {
        let n = &c.network;
        let p = KeyPath::root().key("network");
        let agents: BTreeSet<u8> = c.network_agents().into_iter().collect();
        let given: Vec<&str> = [
            ("topology", n.topology.is_some()),
            ("edges", n.edges.is_some()),
            ("adjacency", n.adjacency.is_some()),
        ]
        .iter()
        .filter(|(_, s)| *s)
        .map(|(k, _)| *k)
        .collect();
        if given.len() > 1 {
            self.push(
                p.key(given.get(1).copied().unwrap_or("topology")),
                other(format!(
                    "give one of topology, edges or adjacency, not {}",
                    given.join(" and ")
                )),
            );
        }
        // Parameters belong to one topology each.
        for (key, set, owner) in [
            ("columns", n.columns.is_some(), Topology::Grid),
            ("k", n.k.is_some(), Topology::Knn),
            ("hub", n.hub.is_some(), Topology::Star),
        ] {
            if set && n.topology != Some(owner) {
                self.push(
                    p.key(key),
                    other(format!(
                        "`{key}` applies only to topology = {:?}",
                        format!("{owner:?}").to_lowercase()
                    )),
                );
            }
        }
        match n.topology {
            Some(Topology::Grid) => match n.columns {
                None => self.push(
                    p.key("topology"),
                    other("topology = \"grid\" needs `columns`"),
                ),
                Some(0) => self.push(p.key("columns"), range(0, "≥ 1")),
                Some(_) => {}
            },
            Some(Topology::Knn) => match n.k {
                None => self.push(p.key("topology"), other("topology = \"knn\" needs `k`")),
                Some(k) if k == 0 || k >= agents.len().max(1) => self.push(
                    p.key("k"),
                    range(
                        k,
                        &format!("1 to agents − 1 = {}", agents.len().saturating_sub(1)),
                    ),
                ),
                Some(_) => {}
            },
            Some(Topology::Star) => {
                if let Some(h) = n.hub {
                    if !agents.contains(&h) {
                        self.unknown_agent(p.key("hub"), h, &agents);
                    }
                }
            }
            _ => {}
        }
        if let Some(edges) = &n.edges {
            let mut seen = BTreeMap::new();
            for (i, [a, b]) in edges.iter().enumerate() {
                let ep = p.key("edges").index(i);
                self.edge(ep.clone(), *a, *b, &agents);
                self.unique(&mut seen, "edge", format!("{a} → {b}"), ep);
            }
        }
        if let Some(m) = &n.adjacency {
            let size = agents.len();
            let ap = p.key("adjacency");
            if m.len() != size {
                self.push(
                    ap.clone(),
                    Problem::Shape {
                        expected: format!("{size}×{size} (one row per agent, ascending)"),
                        found: format!("{} rows", m.len()),
                    },
                );
            } else {
                'rows: for (r, row) in m.iter().enumerate() {
                    if row.len() != size {
                        self.push(
                            ap.index(r),
                            Problem::Shape {
                                expected: format!("{size} columns"),
                                found: format!("{} in row {}", row.len(), r + 1),
                            },
                        );
                        break;
                    }
                    for (k, &x) in row.iter().enumerate() {
                        if x > 1 {
                            self.push(ap.index(r).index(k), range(x, "0 or 1"));
                            break 'rows;
                        }
                        if x == 1 && r == k {
                            self.push(
                                ap.index(r).index(k),
                                other("self-loop: the diagonal must be 0"),
                            );
                            break 'rows;
                        }
                    }
                }
            }
        }
        self.link(&p.key("default_link"), n.default_link.as_ref());
        for (i, e) in n.edge_link.iter().enumerate() {
            let ep = p.key("edge_link").index(i);
            self.edge(ep.clone(), e.from, e.to, &agents);
            self.link(&ep.key("link"), e.link.as_ref());
        }
        // netemu's serde form has refused an empty list and an empty or negative window.
        for (i, part) in n.partitions.iter().enumerate() {
            let pp = p.key("partitions").index(i);
            for a in &part.agents {
                if !u8::try_from(a.0).is_ok_and(|a| agents.contains(&a)) {
                    self.unknown_agent(pp.key("agents"), a.0, &agents);
                }
            }
        }
    }

    fn edge(&mut self, p: KeyPath, a: u8, b: u8, agents: &BTreeSet<u8>) {
        if a == b {
            self.push(
                p,
                other(format!(
                    "self-loop {a} → {a}: an agent does not send to itself"
                )),
            );
            return;
        }
        for (i, x) in [a, b].into_iter().enumerate() {
            if !agents.contains(&x) {
                self.unknown_agent(p.index(i), x, agents);
            }
        }
    }

    fn unknown_agent(&mut self, p: KeyPath, a: impl ToString, agents: &BTreeSet<u8>) {
        let known: Vec<String> = agents.iter().map(u8::to_string).collect();
        self.push(
            p,
            Problem::UnknownReference {
                what: "agent",
                name: a.to_string(),
                hint: if known.is_empty() {
                    " (no crazyflie has an `agent` number)".to_owned()
                } else {
                    format!(" (agents: {})", known.join(", "))
                },
            },
        );
    }

    /// The probabilities of a parsed link model, under the keys that set them (delays and
    /// the bandwidth were checked as they parsed, `super::link_keys`).
    fn link(&mut self, p: &KeyPath, l: Option<&netemu::LinkModel>) {
        let Some(l) = l else {
            return;
        };
        match l.loss {
            netemu::Loss::None => {}
            netemu::Loss::Bernoulli(v) => self.probability(p.key("loss"), v),
            netemu::Loss::GilbertElliott(b) => {
                let bp = p.key("burst");
                for (k, v) in [
                    ("p_good_to_bad", b.p_good_to_bad),
                    ("p_bad_to_good", b.p_bad_to_good),
                    ("loss_good", b.loss_good),
                    ("loss_bad", b.loss_bad),
                ] {
                    self.probability(bp.key(k), v);
                }
            }
        }
        self.probability(p.key("duplicate"), l.duplicate);
    }

    fn probability(&mut self, p: KeyPath, v: f64) {
        if self.finite(p.clone(), v) && !(0.0..=1.0).contains(&v) {
            self.push(p, range(v, "a probability, 0-1"));
        }
    }

    fn geofence(&mut self, g: &Geofence) {
        let p = KeyPath::root().key("geofence");
        let mut ok = true;
        for (k, arr) in [("min_m", &g.min_m), ("max_m", &g.max_m)] {
            for (i, &x) in arr.iter().enumerate() {
                ok &= self.finite(p.key(k).index(i), x);
            }
        }
        if !ok {
            return;
        }
        for (i, ((axis, &lo), &hi)) in ["x", "y", "z"]
            .iter()
            .zip(&g.min_m)
            .zip(&g.max_m)
            .enumerate()
        {
            if lo >= hi {
                self.push(
                    p.key("max_m").index(i),
                    range(hi, &format!("max {axis} must be > min {axis} ({lo})")),
                );
            }
        }
        if g.max_m[2] <= 0.0 {
            self.push(
                p.key("max_m").index(2),
                other("the top of the box must be above the floor (z up)"),
            );
        }
        let margin = p.key("margin_m");
        if self.finite(margin.clone(), g.margin_m)
            && !(0.0..=MAX_FENCE_MARGIN_M).contains(&g.margin_m)
        {
            self.push(
                margin,
                range(g.margin_m, &format!("0-{MAX_FENCE_MARGIN_M} m")),
            );
        }
        let speed = p.key("max_speed_mps");
        if self.finite(speed.clone(), g.max_speed_mps)
            && !(g.max_speed_mps > 0.0 && g.max_speed_mps <= MAX_SPEED_LIMIT_MPS)
        {
            self.push(
                speed,
                range(
                    g.max_speed_mps,
                    &format!("> 0 and at most {MAX_SPEED_LIMIT_MPS} m/s"),
                ),
            );
        }
    }

    fn scheduler(&mut self, s: &SchedulerSection) {
        let p = KeyPath::root().key("scheduler");
        let mut check =
            |key: &str, v: Option<u32>, ok: std::ops::RangeInclusive<u32>, why: &str| {
                if let Some(v) = v.filter(|v| !ok.contains(v)) {
                    self.push(p.key(key), range(v, why));
                }
            };
        check("burst", s.burst.map(u32::from), 1..=64, "1-64 exchanges");
        check(
            "defer_switch_max_ms",
            s.defer_switch_max_ms,
            0..=1000,
            "0-1000 ms (0: off)",
        );
        check(
            "coalesce_window_ms",
            s.coalesce_window_ms,
            0..=10,
            "0-10 ms: a position must not wait longer than a 100 Hz mocap frame",
        );
        check(
            "poll_idle_ms",
            s.poll_idle_ms,
            10..=1000,
            "10-1000 ms: the link's only traffic when idle",
        );
        check("poll_busy_ms", s.poll_busy_ms, 1..=1000, "1-1000 ms");
        if let (Some(busy), Some(idle)) = (s.poll_busy_ms, s.poll_idle_ms) {
            if busy > idle {
                self.push(
                    p.key("poll_busy_ms"),
                    range(busy, &format!("≤ poll_idle_ms ({idle})")),
                );
            }
        }
    }

    fn gateway(&mut self, c: &Config) {
        let g = &c.gateway;
        let p = KeyPath::root().key("gateway");
        if !g.bind.is_loopback() && g.allow.is_empty() {
            self.push(
                p.key("bind"),
                other(format!(
                    "{} is not a loopback address: UDP carries no token, so a gateway off \
                     loopback needs `allow`, the client addresses it may serve",
                    g.bind
                )),
            );
        }
        if g.base_port == 0 {
            self.push(p.key("base_port"), range(0, "1-65535"));
        } else if !c.crazyflies.is_empty() && g.port_of(c.crazyflies.len() - 1).is_none() {
            self.push(
                p.key("base_port"),
                range(
                    g.base_port,
                    &format!(
                        "at most {}: {} Crazyflies need one port each",
                        u16::MAX as usize + 1 - c.crazyflies.len(),
                        c.crazyflies.len()
                    ),
                ),
            );
        }
        if !(GATEWAY_IDLE_MS.0..=GATEWAY_IDLE_MS.1).contains(&g.idle_timeout_ms) {
            self.push(
                p.key("idle_timeout_ms"),
                range(
                    g.idle_timeout_ms,
                    &format!(
                        "{}-{} ms (cflib pings every 100 ms; a lease the client holds is \
                         renewed for this long)",
                        GATEWAY_IDLE_MS.0, GATEWAY_IDLE_MS.1
                    ),
                ),
            );
        }
        if !(1..=GATEWAY_MAX_CLIENTS).contains(&g.max_clients) {
            self.push(
                p.key("max_clients"),
                range(g.max_clients, &format!("1-{GATEWAY_MAX_CLIENTS}")),
            );
        }
    }

    /// Rooms: identifiers (a key chunk, `radiod/<lab>/mocap/<room>/frame`), under an enabled
    /// `[federation]` one source each (two sources of one room would publish two interleaved
    /// streams under one key), and a
    /// `federation` source only under an enabled `[federation]`, with the frame its payload
    /// is in (the API's world frame, z up: the default `zup_to_ned`).
    fn mocap_rooms(&mut self, c: &Config) {
        let mut seen = BTreeMap::new();
        for (i, m) in c.mocap.iter().enumerate() {
            let p = KeyPath::root().key("mocap").index(i);
            self.name(p.key("room"), &m.room);
            if c.federation.enabled {
                self.unique(&mut seen, "mocap room", m.room.clone(), p.key("room"));
            }
            if m.kind != MocapKind::Federation {
                continue;
            }
            if !c.federation.enabled {
                self.push(
                    p.key("kind"),
                    other("a federation source needs `[federation] enabled = true`"),
                );
            }
            if m.frame != FrameTransform::default() {
                self.push(
                    p.key("frame"),
                    other(
                        "a federation source's frames are in the API's world frame (z up): \
                         leave `frame` at its default; the publishing host applies its own",
                    ),
                );
            }
        }
    }

    fn federation(&mut self, f: &FederationConfig) {
        let p = KeyPath::root().key("federation");
        // Names are key chunks (`radiod/<lab>/host/<host>`): identifiers hold no `/`, `*`,
        // `$`, `#` or `?`, which Zenoh gives meaning to.
        self.name(p.key("lab"), &f.lab);
        if f.enabled && f.host.is_empty() {
            self.push(
                p.key("host"),
                other("federation needs this host's name, unique in the lab"),
            );
        } else if !f.host.is_empty() {
            self.name(p.key("host"), &f.host);
        }
        for (key, list) in [("listen", &f.listen), ("connect", &f.connect)] {
            if list.len() > FEDERATION_MAX_ENDPOINTS {
                self.push(
                    p.key(key),
                    range(
                        list.len(),
                        &format!("at most {FEDERATION_MAX_ENDPOINTS} endpoints"),
                    ),
                );
            }
            for (i, e) in list.iter().enumerate() {
                match TcpEndpoint::parse(e) {
                    Err(why) => self.push(p.key(key).index(i), other(why)),
                    // A tcp/ endpoint beside TLS would carry the lab in the clear to whoever
                    // connects there; a tls/ one without the files could not start.
                    Ok(ep) if f.tls() && !ep.tls => self.push(
                        p.key(key).index(i),
                        other(format!(
                            "{e:?}: TLS is on (tls_ca, tls_cert, tls_key), so every endpoint is \
                             tls/<host>:<port>; a tcp/ one would be plain TCP"
                        )),
                    ),
                    Ok(ep) if !f.tls() && ep.tls => self.push(
                        p.key(key).index(i),
                        other(format!(
                            "{e:?}: a tls/ endpoint needs tls_ca, tls_cert and tls_key"
                        )),
                    ),
                    Ok(ep) if key == "listen" && ep.ip().is_none() => self.push(
                        p.key(key).index(i),
                        other(format!("{e:?}: listen on an IP address, not a name")),
                    ),
                    Ok(ep)
                        if key == "listen"
                            && !ep.is_loopback()
                            && !f.allow_remote
                            && !f.peers_authenticated() =>
                    {
                        let why = if f.tls() {
                            "with tls_client_auth = false anyone may connect"
                        } else {
                            "plain TCP has neither encryption nor authentication"
                        };
                        self.push(
                            p.key(key).index(i),
                            other(format!(
                                "{e:?} is not loopback and {why}: use mutual TLS (tls_ca, \
                                 tls_cert, tls_key; docs/federation.md), or say \
                                 `allow_remote = true`"
                            )),
                        )
                    }
                    Ok(_) => {}
                }
            }
        }
        if f.tls() {
            for (key, v) in [
                ("tls_ca", &f.tls_ca),
                ("tls_cert", &f.tls_cert),
                ("tls_key", &f.tls_key),
            ] {
                match v {
                    None => self.push(
                        p.key(key),
                        other(
                            "TLS needs all of tls_ca, tls_cert and tls_key (the lab's CA, this \
                             host's certificate and its key); this one is missing",
                        ),
                    ),
                    Some(path) if path.as_os_str().is_empty() => {
                        self.push(p.key(key), other("must not be empty"))
                    }
                    Some(_) => {}
                }
            }
        }
        if f.enabled {
            match f.mode {
                FederationMode::Client if f.connect.is_empty() => self.push(
                    p.key("connect"),
                    other("mode = \"client\" needs an endpoint to connect to"),
                ),
                FederationMode::Peer
                    if f.listen.is_empty() && f.connect.is_empty() && !f.multicast_scouting =>
                {
                    self.push(
                        p.key("enabled"),
                        other(
                            "a peer with no listen or connect endpoint and no multicast \
                             scouting reaches no other host",
                        ),
                    )
                }
                _ => {}
            }
        }
        if !(FEDERATION_LEASE_MS.0..=FEDERATION_LEASE_MS.1).contains(&f.lease_ms) {
            self.push(
                p.key("lease_ms"),
                range(
                    f.lease_ms,
                    &format!("{}-{} ms", FEDERATION_LEASE_MS.0, FEDERATION_LEASE_MS.1),
                ),
            );
        }
        if !(1..=FEDERATION_MAX_STATE_RATE_HZ).contains(&f.state_rate_hz) {
            self.push(
                p.key("state_rate_hz"),
                range(
                    f.state_rate_hz,
                    &format!("1-{FEDERATION_MAX_STATE_RATE_HZ}"),
                ),
            );
        }
    }

    fn safety(&mut self, s: &SafetyConfig) {
        let p = KeyPath::root().key("safety");
        // The earliest the thesis firmware's fallback can stop the motors in the air, counted
        // from the last position (`fleet::core::FIRMWARE_EARLIEST_CUT`, stated there once).
        let cut_ms = u64::try_from(crate::fleet::core::FIRMWARE_EARLIEST_CUT.as_millis())
            .unwrap_or(u64::MAX);
        if !(1..cut_ms).contains(&u64::from(s.mocap_stale_ms)) {
            self.push(
                p.key("mocap_stale_ms"),
                range(
                    s.mocap_stale_ms,
                    &format!(
                        "1-{} ms: the firmware's fallback may stop the motors {cut_ms} ms \
                         after its last position",
                        cut_ms - 1
                    ),
                ),
            );
        }
        let hold_end = u64::from(s.mocap_stale_ms) + u64::from(s.stale_hold_ms);
        if hold_end >= cut_ms {
            self.push(
                p.key("stale_hold_ms"),
                range(
                    s.stale_hold_ms,
                    &format!(
                        "< {} ms ({cut_ms} − mocap_stale_ms): the firmware's fallback may stop \
                         the motors {cut_ms} ms after its last position, so the landing must \
                         start before that",
                        cut_ms.saturating_sub(u64::from(s.mocap_stale_ms))
                    ),
                ),
            );
        }
        if s.estop_repeats == 0 {
            self.push(p.key("estop_repeats"), range(0, "≥ 1"));
        }
        let warn = p.key("battery_warn_v");
        let land = p.key("battery_land_v");
        let warn_ok = self.finite(warn.clone(), s.battery_warn_v);
        let land_ok = self.finite(land.clone(), s.battery_land_v);
        if land_ok && !(BATTERY_MIN_V..=BATTERY_MAX_V).contains(&s.battery_land_v) {
            self.push(
                land,
                range(
                    s.battery_land_v,
                    &format!("{BATTERY_MIN_V}-{BATTERY_MAX_V} V (a 1S LiPo under load)"),
                ),
            );
        } else if warn_ok
            && land_ok
            && !(s.battery_land_v..=BATTERY_MAX_V).contains(&s.battery_warn_v)
        {
            self.push(
                warn,
                range(
                    s.battery_warn_v,
                    &format!(
                        "≥ battery_land_v ({}) and ≤ {BATTERY_MAX_V} V",
                        s.battery_land_v
                    ),
                ),
            );
        }
        if !(LINK_LOST_MIN_MS..=LINK_LOST_MAX_MS).contains(&s.link_lost_ms) {
            self.push(
                p.key("link_lost_ms"),
                range(
                    s.link_lost_ms,
                    &format!(
                        "{LINK_LOST_MIN_MS}-{LINK_LOST_MAX_MS} ms: shorter trips on ordinary \
                         loss, longer is past the firmware's earliest motor cut"
                    ),
                ),
            );
        }
        if s.reconnect_backoff_min_ms == 0 {
            self.push(p.key("reconnect_backoff_min_ms"), range(0, "> 0 ms"));
        }
        if s.reconnect_backoff_max_ms < s.reconnect_backoff_min_ms {
            self.push(
                p.key("reconnect_backoff_max_ms"),
                range(
                    s.reconnect_backoff_max_ms,
                    &format!(
                        "≥ reconnect_backoff_min_ms ({})",
                        s.reconnect_backoff_min_ms
                    ),
                ),
            );
        }
    }
}

/// The dongle a radio URI names, unless it says `*`.
fn uri_dongle(u: &Uri) -> Option<&crtp::uri::Dongle> {
    let d = match u {
        Uri::Radio(r) => r.dongle(),
        Uri::RadioBroadcast(b) => b.dongle(),
        Uri::Udp(_) | Uri::Sim(_) => return None,
    };
    (!matches!(d, crtp::uri::Dongle::Any)).then_some(d)
}

fn same_dongle(u: &crtp::uri::Dongle, d: &DongleSpec) -> bool {
    match (u, d) {
        (crtp::uri::Dongle::Index(a), DongleSpec::Index(b)) => a == b,
        (crtp::uri::Dongle::Serial(a), DongleSpec::Serial(b)) => a.matches(b),
        _ => false,
    }
}

/// `MᵀM ≈ I` and `det M ≈ +1` for a 3×3 matrix.
fn proper_rotation(m: &[Vec<f64>]) -> bool {
    let at = |r: usize, c: usize| {
        m.get(r)
            .and_then(|row| row.get(c))
            .copied()
            .unwrap_or(f64::NAN)
    };
    let orthonormal = (0..3).all(|i| {
        (0..3).all(|j| {
            let dot: f64 = (0..3).map(|k| at(k, i) * at(k, j)).sum();
            let want = if i == j { 1.0 } else { 0.0 };
            (dot - want).abs() < 1e-6
        })
    });
    let det = at(0, 0) * (at(1, 1) * at(2, 2) - at(1, 2) * at(2, 1))
        - at(0, 1) * (at(1, 0) * at(2, 2) - at(1, 2) * at(2, 0))
        + at(0, 2) * (at(1, 0) * at(2, 1) - at(1, 1) * at(2, 0));
    orthonormal && (det - 1.0).abs() < 1e-6
}
