//! `radiod.v1.Fleet`: list, watch, add, remove and reconnect Crazyflies.

use std::sync::atomic::Ordering;
use std::time::{Duration, SystemTime};

use radiod_api::v1 as pb;
use radiod_api::v1::fleet_server::Fleet;
use tonic::{Request, Response, Status};

use super::convert::{required_cf, resolve, session_status, state_to_pb, Roster};
use super::stream::{self, DropOldestStream};
use super::Api;
use crate::config::CrazyflieConfig;
use crate::federation::forward::forward_or_return;
use crate::fleet::{SessionHandle, SessionState, SessionStatus};

#[derive(Debug, Clone)]
pub struct FleetService {
    api: Api,
}

impl FleetService {
    pub fn new(api: Api) -> FleetService {
        FleetService { api }
    }

    /// `cf`'s session, once the lease allows it and the Crazyflie is on the ground (`why`:
    /// what being airborne would make the request do).
    fn grounded(&self, cf: &str, lease_id: &str, why: &str) -> Result<SessionHandle, Status> {
        let h = self.api.session(cf)?;
        self.api
            .check_lease(lease_id, std::slice::from_ref(&cf.to_owned()))?;
        if h.state().is_airborne() {
            return Err(Status::failed_precondition(format!(
                "{cf} is airborne: {why}"
            )));
        }
        Ok(h)
    }
}

impl Api {
    /// The rooms whose mocap this host publishes to the federation, with their counters and
    /// the alarm when another host publishes one too.
    fn mocap_publishers(&self) -> Vec<pb::MocapPublisher> {
        let Some(f) = self.federation.get() else {
            return Vec::new();
        };
        let links = self.daemon.mocap_links();
        let view = f.view();
        links
            .published_rooms()
            .iter()
            .zip(links.publish_stats())
            .map(|(room, s)| pb::MocapPublisher {
                room: room.clone(),
                published: s.published.load(Ordering::Relaxed),
                outbox_full: s.outbox_full.load(Ordering::Relaxed),
                put_errors: s.put_errors.load(Ordering::Relaxed),
                conflict_hosts: view
                    .room_conflict(room)
                    .map(<[String]>::to_vec)
                    .unwrap_or_default(),
            })
            .collect()
    }
}

impl Roster for Api {
    fn names(&self) -> Vec<String> {
        self.daemon.fleet().names()
    }
    fn groups_of(&self, name: &str) -> Vec<String> {
        self.daemon
            .fleet()
            .crazyflie_config(name)
            .map(|c| c.groups)
            .unwrap_or_default()
    }
    fn remote_refusal(&self, name: &str) -> Option<Status> {
        self.federation.get()?.remote_refusal(name)
    }
}

pub fn timestamp(t: SystemTime) -> prost_types::Timestamp {
    prost_types::Timestamp::from(t)
}

pub fn duration(d: Duration) -> prost_types::Duration {
    prost_types::Duration {
        seconds: i64::try_from(d.as_secs()).unwrap_or(i64::MAX),
        nanos: i32::try_from(d.subsec_nanos()).unwrap_or(0),
    }
}

/// The stock firmware's typical LiPo charge curve (its power manager's table): the voltage
/// at 0 %, 10 %, … 90 % charge.
const LIPO_CHARGE_CURVE_V: [f32; 10] = [3.00, 3.78, 3.83, 3.87, 3.89, 3.92, 3.96, 4.00, 4.04, 4.10];

/// The remaining charge, 0–0.9 in steps of 0.1, as the stock firmware computes its
/// `pm.batteryLevel` from the voltage: the number of curve points the voltage is above,
/// at most 9, tenths. The firmware never reports more than 90 %; neither does this.
pub fn battery_level(v: f32) -> f64 {
    let above = LIPO_CHARGE_CURVE_V
        .iter()
        .filter(|&&c| v > c)
        .count()
        .min(9);
    above as f64 / 10.0
}

/// `pm.state` values of the stock firmware's power manager.
const PM_CHARGING: i8 = 1;
const PM_LOW_POWER: i8 = 3;

/// Why a link is down while its dongle is gone: in `Health.issues` and, while LOST,
/// `Cf.state_reason`.
pub const RADIO_UNPLUGGED: &str = "radio unplugged";

/// A session's health as the API shows it; the battery is low below `battery_low_v` (the
/// configured `[safety] battery_warn_v`, [`Api::battery_low_v`]) or when the firmware says so.
pub fn health(s: &SessionStatus, battery_low_v: f32) -> pb::Health {
    let h = &s.health;
    let mut issues = Vec::new();
    if h.radio_unplugged {
        issues.push(RADIO_UNPLUGGED.to_owned());
    } else if !h.link_up && !matches!(s.state, SessionState::Connecting) {
        issues.push("link down".to_owned());
    }
    if h.ack_rate.is_some_and(|a| a < 0.8) {
        issues.push(format!(
            "ack rate {:.0}%",
            h.ack_rate.unwrap_or(0.0) * 100.0
        ));
    }
    if s.mocap_stale {
        issues.push("mocap stale".to_owned());
    }
    let low = s.battery_v.is_some_and(|v| v < battery_low_v) || s.pm_state == Some(PM_LOW_POWER);
    if low {
        issues.push("battery low".to_owned());
    }
    if let Some(r) = &s.reason {
        issues.push(r.to_string());
    }
    if let Some(e) = &s.last_error {
        issues.push(e.clone());
    }
    // The firmware's own word (fleet::core's health): why the state is what it is.
    if let Some(f) = s.fault {
        issues.push(f.describe().to_owned());
    }
    let cut = s.firmware.is_some_and(|f| f.motors_cut());
    if cut && s.fault.is_none() {
        issues.push("the firmware reports its motors cut or locked".to_owned());
    }
    let status = match s.state {
        SessionState::Lost | SessionState::Emergency => pb::HealthStatus::Failed,
        _ if cut => pb::HealthStatus::Failed,
        _ if issues.is_empty() => pb::HealthStatus::Ok,
        _ => pb::HealthStatus::Degraded,
    };
    pb::Health {
        status: status as i32,
        issues,
        link: Some(pb::LinkHealth {
            ack_rate: f64::from(h.ack_rate.unwrap_or(0.0)),
            retries_per_packet: f64::from(h.retries_per_packet.unwrap_or(0.0)),
            rssi_dbm: h.rssi_dbm.map_or(0, |r| -i32::from(r)),
            downlink_rate_hz: f64::from(h.downlink_hz),
            latency: h.latency.map(duration),
            mocap_age: s.mocap_age.map(duration),
        }),
        battery: s.battery_v.map(|v| pb::Battery {
            voltage: f64::from(v),
            level: battery_level(v),
            charging: s.pm_state == Some(PM_CHARGING),
            low,
        }),
    }
}

/// One Crazyflie as the API shows it.
pub fn cf_message(
    config: &CrazyflieConfig,
    h: &SessionHandle,
    lease_holder: String,
    state_time: SystemTime,
    battery_low_v: f32,
    gateway: Option<crate::gateway::GatewayPort>,
) -> pb::Cf {
    let s = h.status().borrow().clone();
    pb::Cf {
        name: config.name.clone(),
        uri: config.uri.to_string(),
        rigid_body: config
            .rigid_body
            .clone()
            .unwrap_or_else(|| config.name.clone()),
        groups: config.groups.clone(),
        state: state_to_pb(s.state) as i32,
        state_time: Some(timestamp(state_time)),
        health: Some(health(&s, battery_low_v)),
        lease_holder,
        agent: config.agent.map(u32::from),
        // What radiod did on its own (battery, geofence) first, else what the firmware did
        // (a watchdog, an airborne vehicle at connect): either way, why the state is what it is.
        state_reason: s
            .reason
            .map(|r| r.to_string())
            .or_else(|| s.fault.map(|f| f.describe().to_owned()))
            .or_else(|| {
                (s.state == SessionState::Lost && s.health.radio_unplugged)
                    .then(|| RADIO_UNPLUGGED.to_owned())
            })
            .unwrap_or_default(),
        reboots: s.reboots,
        report_losses: s.report_losses,
        gateway_uri: gateway
            .as_ref()
            .map(|g| format!("udp://{}", g.addr))
            .unwrap_or_default(),
        gateway: gateway.map(|g| gateway_stats(&g.stats)),
        federation: None,
    }
}

/// What a local Crazyflie's message says under federation: its host, and a conflict as a
/// FAILED health with the reason first among the issues.
fn federate_local(m: &mut pb::Cf, f: &crate::federation::Federation) {
    let claimed_by = f
        .view()
        .conflict(&m.name)
        .map(<[String]>::to_vec)
        .unwrap_or_default();
    if !claimed_by.is_empty() {
        let why = crate::federation::conflict_sentence(&m.name, &claimed_by);
        if let Some(h) = m.health.as_mut() {
            h.status = pb::HealthStatus::Failed as i32;
            h.issues.insert(0, why);
        }
    }
    m.federation = Some(pb::FederationInfo {
        host: f.host().to_owned(),
        remote: false,
        reachable: true,
        claimed_by,
        state_age: None,
    });
}

/// Another host's Crazyflie as the API shows it (what that host publishes; fleet.proto's
/// `Cf.federation`).
pub fn remote_cf_message(r: &crate::federation::RemoteCf, wall_now: SystemTime) -> pb::Cf {
    let state = r.state.as_ref();
    let mut issues = Vec::new();
    if !r.reachable {
        issues.push(match r.vanished_for {
            Some(d) => format!(
                "host {} unreachable for {:.1} s (its liveliness token dropped): the vehicle \
                 is in its firmware's hands",
                r.host,
                d.as_secs_f64()
            ),
            None => format!("host {} no longer announces it", r.host),
        });
    }
    if !r.claimed_by.is_empty() {
        issues.push(crate::federation::conflict_sentence(&r.name, &r.claimed_by));
    }
    let status = if !r.reachable || !r.claimed_by.is_empty() {
        pb::HealthStatus::Failed
    } else {
        pb::HealthStatus::Unspecified
    };
    pb::Cf {
        name: r.name.clone(),
        state: state.map_or(pb::FlightState::Unspecified as i32, |s| s.state),
        health: Some(pb::Health {
            status: status as i32,
            issues,
            link: state.and_then(|s| s.link),
            battery: state.and_then(|s| s.battery),
        }),
        federation: Some(pb::FederationInfo {
            host: r.host.clone(),
            remote: true,
            reachable: r.reachable,
            claimed_by: r.claimed_by.clone(),
            state_age: r.state_age.map(duration),
        }),
        state_time: r
            .state_age
            .map(|a| timestamp(wall_now.checked_sub(a).unwrap_or(wall_now))),
        ..pb::Cf::default()
    }
}

/// The gateway's counters of one Crazyflie as the API shows them.
pub fn gateway_stats(s: &crate::gateway::GatewayStats) -> pb::GatewayStats {
    use std::sync::atomic::Ordering::Relaxed;
    pb::GatewayStats {
        clients: u32::try_from(s.clients.load(Relaxed)).unwrap_or(u32::MAX),
        datagrams_in: s.datagrams_in.load(Relaxed),
        not_allowed: s.not_allowed.load(Relaxed),
        clients_refused: s.rejected.load(Relaxed),
        refused: s.refused.load(Relaxed),
        params_refused: s.params_refused.load(Relaxed),
        requests_dropped: s.requests_dropped.load(Relaxed),
        request_failures: s.request_failures.load(Relaxed),
        sent: s.sent.load(Relaxed),
        sent_dropped: s.sent_dropped.load(Relaxed),
        events_lagged: s.events_lagged.load(Relaxed),
        orphan_log_data: s.orphan_log_data.load(Relaxed),
    }
}

impl Api {
    /// Below this the API reports a battery low and refuses a takeoff: the configured
    /// `[safety] battery_warn_v`, the voltage at which the session core warns in flight.
    pub fn battery_low_v(&self) -> f32 {
        self.daemon.config().safety.battery_warn_v as f32
    }

    /// `name` as the API shows it, or NOT_FOUND.
    pub fn cf(&self, name: &str) -> Result<pb::Cf, Status> {
        let fleet = self.daemon.fleet();
        let h = fleet.session(name).map_err(session_status)?;
        let c = fleet.crazyflie_config(name).map_err(session_status)?;
        let mut m = cf_message(
            &c,
            &h,
            self.lease_holder(name),
            SystemTime::now(),
            self.battery_low_v(),
            self.gateway_port(name),
        );
        if let Some(f) = self.federation.get() {
            federate_local(&mut m, f);
        }
        Ok(m)
    }

    /// Another federated host's Crazyflie `name`, if there is one.
    pub fn remote_cf(&self, name: &str) -> Option<pb::Cf> {
        let f = self.federation.get()?;
        let r = f.view().remote(f.now(), name)?;
        Some(remote_cf_message(&r, SystemTime::now()))
    }

    /// Every other federated host's Crazyflie, by name (empty without federation).
    pub fn remote_cfs(&self) -> Vec<pb::Cf> {
        let Some(f) = self.federation.get() else {
            return Vec::new();
        };
        let remotes = f.view().remotes(f.now());
        let wall_now = SystemTime::now();
        remotes
            .iter()
            .map(|r| remote_cf_message(r, wall_now))
            .collect()
    }
}

fn stamp_watch(m: &mut pb::WatchFleetResponse, d: u64) {
    m.dropped = d;
}

/// Events buffered per WatchFleet stream.
pub const WATCH_CAPACITY: usize = 256;

#[tonic::async_trait]
impl Fleet for FleetService {
    async fn list_cfs(
        &self,
        request: Request<pb::ListCfsRequest>,
    ) -> Result<Response<pb::ListCfsResponse>, Status> {
        use pb::target::Selector;
        let target = request.get_ref().target.as_ref();
        let selector = target.and_then(|t| t.selector.as_ref());
        // Another host's names are listed too (marked remote): all of them for every
        // Crazyflie, those named for names. Groups are each host's own.
        let mut cfs: Vec<pb::Cf> = match selector {
            Some(Selector::Names(n)) if !n.names.is_empty() => {
                let mut out = Vec::new();
                let mut names: Vec<&String> = n.names.iter().collect();
                names.sort();
                names.dedup();
                for name in names {
                    match self.api.cf(name) {
                        Ok(c) => out.push(c),
                        Err(e) => out.push(self.api.remote_cf(name).ok_or(e)?),
                    }
                }
                out
            }
            _ => {
                let names = resolve(&self.api, target, true)?;
                let mut out: Vec<pb::Cf> =
                    names.iter().filter_map(|n| self.api.cf(n).ok()).collect();
                if matches!(selector, None | Some(Selector::All(true))) {
                    out.extend(self.api.remote_cfs());
                }
                out
            }
        };
        cfs.sort_by(|a, b| a.name.cmp(&b.name));
        Ok(Response::new(pb::ListCfsResponse {
            cfs,
            mocap_publishers: self.api.mocap_publishers(),
        }))
    }

    async fn get_cf(
        &self,
        request: Request<pb::GetCfRequest>,
    ) -> Result<Response<pb::GetCfResponse>, Status> {
        let name = &request.get_ref().cf;
        required_cf(name)?;
        let cf = match self.api.cf(name) {
            Ok(c) => c,
            Err(e) => self.api.remote_cf(name).ok_or(e)?,
        };
        Ok(Response::new(pb::GetCfResponse { cf: Some(cf) }))
    }

    type WatchFleetStream = DropOldestStream<pb::WatchFleetResponse>;

    async fn watch_fleet(
        &self,
        request: Request<pb::WatchFleetRequest>,
    ) -> Result<Response<Self::WatchFleetStream>, Status> {
        // Counted first: a full server starts nothing (docs/api.md, "Limits").
        let permit = self.api.streams.acquire(request.remote_addr())?;
        let target = request.into_inner().target;
        // Resolved once for the names and groups it names; `all` (or no target) also follows
        // Crazyflies added later.
        let follow_all = target
            .as_ref()
            .and_then(|t| t.selector.as_ref())
            .is_none_or(|s| matches!(s, pb::target::Selector::All(true)));
        // Another host's names, as ListCfs lists them: watched through the view.
        let named = match target.as_ref().and_then(|t| t.selector.as_ref()) {
            Some(pb::target::Selector::Names(n)) => Some(n.names.clone()),
            _ => None,
        };
        let (remote, names) = match named {
            Some(given) => {
                let local = self.api.daemon.fleet().names();
                let (here, remote): (Vec<String>, Vec<String>) = given
                    .into_iter()
                    .partition(|x| local.contains(x) || self.api.remote_cf(x).is_none());
                let names = if here.is_empty() && !remote.is_empty() {
                    Vec::new()
                } else {
                    let here = pb::Target {
                        selector: Some(pb::target::Selector::Names(pb::CfNames { names: here })),
                    };
                    resolve(&self.api, Some(&here), true)?
                };
                (remote, names)
            }
            None => (Vec::new(), resolve(&self.api, target.as_ref(), true)?),
        };
        let (tx, rx) = stream::channel(WATCH_CAPACITY, stamp_watch);
        let api = self.api.clone();
        tokio::spawn(watch_task(api, names, remote, follow_all, tx));
        Ok(Response::new(rx.holding(permit)))
    }

    async fn add_cf(
        &self,
        request: Request<pb::AddCfRequest>,
    ) -> Result<Response<pb::AddCfResponse>, Status> {
        let r = request.into_inner();
        let cf = crazyflie_from_request(&self.api, &r)?;
        let name = cf.name.clone();
        // Two hosts flying one name is the conflict federation alarms on: not made here.
        if let Some(refusal) = self.api.remote_refusal(&name) {
            return Err(refusal);
        }
        self.api.daemon.add_cf(cf).await.map_err(|e| match e {
            crate::fleet::SessionError::FailedPrecondition(m) if m.contains("already") => {
                Status::already_exists(m)
            }
            e => session_status(e),
        })?;
        crate::gateway::add(&self.api, &name).await;
        Ok(Response::new(pb::AddCfResponse {
            cf: Some(self.api.cf(&name)?),
        }))
    }

    async fn remove_cf(
        &self,
        request: Request<pb::RemoveCfRequest>,
    ) -> Result<Response<pb::RemoveCfResponse>, Status> {
        let r = request.into_inner();
        self.grounded(&r.cf, &r.lease_id, "land it before removing it")?;
        self.api
            .daemon
            .remove_cf(&r.cf)
            .await
            .map_err(session_status)?;
        crate::gateway::remove(&self.api, &r.cf).await;
        self.api.forget_cf(&r.cf);
        Ok(Response::new(pb::RemoveCfResponse {}))
    }

    async fn reconnect_cf(
        &self,
        request: Request<pb::ReconnectCfRequest>,
    ) -> Result<Response<pb::ReconnectCfResponse>, Status> {
        forward_or_return!(self.api, request, cf, ReconnectCf);
        let r = request.into_inner();
        self.grounded(&r.cf, &r.lease_id, "a reconnect would drop its setpoints")?;
        // Re-add the same configuration: a fresh session runs the whole startup again.
        let config = self
            .api
            .daemon
            .fleet()
            .crazyflie_config(&r.cf)
            .map_err(session_status)?;
        self.api
            .daemon
            .remove_cf(&r.cf)
            .await
            .map_err(session_status)?;
        // The gateway's task follows the old session: it goes with it, and a new one serves
        // the new session on the same port.
        crate::gateway::remove(&self.api, &r.cf).await;
        self.api
            .daemon
            .add_cf(config)
            .await
            .map_err(session_status)?;
        crate::gateway::add(&self.api, &r.cf).await;
        Ok(Response::new(pb::ReconnectCfResponse {
            cf: Some(self.api.cf(&r.cf)?),
        }))
    }
}

/// A Crazyflie from an AddCf request, validated.
/// An AddCf's `agent`: in range (as the config's), and no other Crazyflie of the fleet's.
fn add_agent(api: &Api, agent: u32) -> Result<u8, Status> {
    let max = crate::config::validate::MAX_AGENTS;
    let a = u8::try_from(agent)
        .ok()
        .filter(|a| *a < max)
        .ok_or_else(|| {
            Status::invalid_argument(format!("agent {agent}: an agent number is 0-{}", max - 1))
        })?;
    let fleet = api.daemon.fleet();
    if let Some(n) = fleet
        .names()
        .into_iter()
        .find(|n| fleet.crazyflie_config(n).is_ok_and(|c| c.agent == Some(a)))
    {
        return Err(Status::already_exists(format!(
            "agent {a} is {n}'s: an agent number is unique in the fleet"
        )));
    }
    Ok(a)
}

fn crazyflie_from_request(api: &Api, r: &pb::AddCfRequest) -> Result<CrazyflieConfig, Status> {
    let name_ok = !r.name.is_empty()
        && r.name.len() <= 64
        && r.name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-');
    if !name_ok {
        return Err(Status::invalid_argument(format!(
            "name {:?}: 1-64 characters of letters, digits, '_' and '-'",
            r.name
        )));
    }
    let uri: crtp::uri::Uri = r
        .uri
        .parse()
        .map_err(|e| Status::invalid_argument(format!("uri {:?}: {e}", r.uri)))?;
    let config = api.daemon.config();
    // Start from the first Crazyflie with the same kind of URI (its controller, computation,
    // takeoff and log blocks), else from the embedded simulated default.
    let template = api
        .daemon
        .fleet()
        .names()
        .iter()
        .filter_map(|n| api.daemon.fleet().crazyflie_config(n).ok())
        .find(|c| std::mem::discriminant(&c.uri) == std::mem::discriminant(&uri))
        .or_else(|| config.crazyflies.first().cloned())
        // `Config::sim`'s Crazyflie (thesis firmware).
        .unwrap_or_else(|| crate::config::Config::sim(1).crazyflies.remove(0));
    let agent = r.agent.map(|a| add_agent(api, a)).transpose()?;
    let mut cf = CrazyflieConfig {
        name: r.name.clone(),
        uri,
        radio: None,
        agent,
        rigid_body: (!r.rigid_body.is_empty()).then(|| r.rigid_body.clone()),
        groups: r.groups.clone(),
        computation: crate::config::ComputationConfig::default(),
        ..template
    };
    // A cfsim vehicle under a `kind = "sim"` mocap source takes its poses from its ground
    // truth: a template of another kind has no block that logs it.
    let sim_mocap = config
        .mocap
        .iter()
        .any(|m| m.kind == crate::config::MocapKind::Sim);
    let logs_truth = cf
        .log
        .iter()
        .any(|b| b.variables.iter().any(|v| v == "sim.x"));
    if matches!(cf.uri, crtp::uri::Uri::Udp(_)) && sim_mocap && !logs_truth {
        let mut name = TRUTH_BLOCK.to_owned();
        while cf.log.iter().any(|b| b.name == name) {
            name.push('_');
        }
        cf.log.push(crate::config::LogBlock {
            name,
            period_ms: 10,
            variables: ["sim.x", "sim.y", "sim.z", "stateEstimate.yaw"]
                .map(String::from)
                .to_vec(),
        });
    }
    Ok(cf)
}

/// The log block a udp:// Crazyflie added over gRPC gets for its ground-truth poses (100 Hz,
/// as `examples/cfsim.toml` has it).
const TRUTH_BLOCK: &str = "truth";

/// One WatchFleet stream: polls every 50 ms and sends what changed. With `follow_all` it also
/// follows the other federated hosts' Crazyflies (`api.remote_cfs()`), as ListCfs lists them.
async fn watch_task(
    api: Api,
    names: Vec<String>,
    remote: Vec<String>,
    follow_all: bool,
    tx: stream::DropOldest<pb::WatchFleetResponse>,
) {
    use std::collections::BTreeMap;
    let now = || Some(timestamp(SystemTime::now()));
    let send = |kind: pb::FleetEventKind, cf: pb::Cf| {
        tx.send(pb::WatchFleetResponse {
            kind: kind as i32,
            cf: Some(cf),
            time: now(),
            dropped: 0,
        })
    };
    // What each watched Crazyflie looked like when last sent: who has it (this host's session,
    // a Crazyflie removed and added back between two looks being a new one, or the remote
    // host's name), state, health status and holder.
    let mut last: BTreeMap<String, (String, i32, i32, String)> = BTreeMap::new();
    let key = |c: &pb::Cf| {
        let owner = match c.federation.as_ref().filter(|f| f.remote) {
            Some(f) => format!("host {}", f.host),
            None => api
                .daemon
                .session(&c.name)
                .map_or_else(|_| "none".to_owned(), |h| format!("session {}", h.id().0)),
        };
        (
            owner,
            c.state,
            c.health.as_ref().map_or(0, |h| h.status),
            c.lease_holder.clone(),
        )
    };
    // The watched Crazyflies now, by name: this host's (gone ones skipped), then the others'.
    let look = |names: &[String]| -> BTreeMap<String, pb::Cf> {
        let mut out: BTreeMap<String, pb::Cf> = names
            .iter()
            .filter_map(|n| api.cf(n).ok().map(|c| (n.clone(), c)))
            .collect();
        if follow_all {
            for c in api.remote_cfs() {
                out.entry(c.name.clone()).or_insert(c);
            }
        }
        for n in &remote {
            if let Some(c) = api.remote_cf(n) {
                out.entry(n.clone()).or_insert(c);
            }
        }
        out
    };
    for (n, c) in look(&names) {
        last.insert(n, key(&c));
        if !send(pb::FleetEventKind::Snapshot, c) {
            return;
        }
    }
    let mut tick = tokio::time::interval(Duration::from_millis(50));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let shutdown = api.daemon.shutdown_token().clone();
    loop {
        tokio::select! {
            () = shutdown.cancelled() => {
                tx.fail(Status::unavailable("radiod is shutting down"));
                return;
            }
            _ = tick.tick() => {}
        }
        if tx.is_cancelled() {
            return;
        }
        let current = if follow_all {
            look(&api.daemon.fleet().names())
        } else {
            look(&names)
        };
        for (n, c) in &current {
            let k = key(c);
            match last.get(n) {
                None => {
                    last.insert(n.clone(), k);
                    send(pb::FleetEventKind::Added, c.clone());
                }
                Some(prev) if prev.0 != k.0 => {
                    last.insert(n.clone(), k);
                    send(
                        pb::FleetEventKind::Removed,
                        pb::Cf {
                            name: n.clone(),
                            ..pb::Cf::default()
                        },
                    );
                    send(pb::FleetEventKind::Added, c.clone());
                }
                Some(prev) if *prev != k => {
                    last.insert(n.clone(), k);
                    send(pb::FleetEventKind::Updated, c.clone());
                }
                Some(_) => {}
            }
        }
        let gone: Vec<String> = last
            .keys()
            .filter(|n| !current.contains_key(*n))
            .cloned()
            .collect();
        for n in gone {
            last.remove(&n);
            send(
                pb::FleetEventKind::Removed,
                pb::Cf {
                    name: n,
                    ..pb::Cf::default()
                },
            );
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fleet::core::DEFAULT_BATTERY_WARN_V;
    use tokio_stream::StreamExt;

    #[test]
    fn battery_level_follows_the_firmware_curve() {
        // The firmware's steps, not a straight line from 3.0 to 4.2 V (which gives 0.5 at 3.6 V).
        assert_eq!(battery_level(2.9), 0.0);
        assert_eq!(battery_level(3.0), 0.0);
        assert_eq!(battery_level(3.6), 0.1);
        assert_eq!(battery_level(3.78), 0.1);
        assert_eq!(battery_level(3.8), 0.2);
        assert_eq!(battery_level(3.9), 0.5);
        assert_eq!(battery_level(4.05), 0.9);
        assert_eq!(battery_level(4.2), 0.9);
    }

    #[test]
    fn health_reports_measured_retries_and_the_power_state() {
        let mut s = SessionStatus {
            state: SessionState::Ready,
            battery_v: Some(3.95),
            pm_state: Some(PM_CHARGING),
            ..SessionStatus::default()
        };
        s.health.link_up = true;
        s.health.retries_per_packet = Some(0.25);
        let h = health(&s, DEFAULT_BATTERY_WARN_V);
        let link = h.link.unwrap();
        assert_eq!(link.retries_per_packet, 0.25);
        let b = h.battery.unwrap();
        assert!(b.charging);
        assert!(!b.low);
        assert_eq!(b.level, 0.6);
        // The firmware's low-power state is low whatever the voltage says.
        s.pm_state = Some(PM_LOW_POWER);
        let b = health(&s, DEFAULT_BATTERY_WARN_V).battery.unwrap();
        assert!(b.low && !b.charging);
        // On battery (0) or with no pm.state logged: not charging.
        s.pm_state = None;
        assert!(!health(&s, DEFAULT_BATTERY_WARN_V).battery.unwrap().charging);
    }

    #[test]
    fn the_battery_is_low_below_the_voltage_given() {
        let s = SessionStatus {
            state: SessionState::Ready,
            battery_v: Some(3.5),
            ..SessionStatus::default()
        };
        assert!(!health(&s, 3.3).battery.unwrap().low);
        let h = health(&s, 3.6);
        assert!(h.battery.unwrap().low);
        assert!(
            h.issues.iter().any(|i| i == "battery low"),
            "{:?}",
            h.issues
        );
    }

    #[test]
    fn health_says_why_the_firmware_stopped_the_flight() {
        use crate::fleet::core::{FirmwareFault, FirmwareState, MODE_CUT};
        let mut s = SessionStatus {
            state: SessionState::Landed,
            fault: Some(FirmwareFault::WatchdogCut),
            firmware: Some(FirmwareState::Thesis {
                mode: MODE_CUT,
                fallbacks: Some(1),
                cuts: Some(1),
                base_thrust: Some(0),
            }),
            ..SessionStatus::default()
        };
        s.health.link_up = true;
        let h = health(&s, DEFAULT_BATTERY_WARN_V);
        assert_eq!(h.status, pb::HealthStatus::Failed as i32);
        assert!(
            h.issues.iter().any(|i| i.contains("cut the motors")),
            "{:?}",
            h.issues
        );
        // Airborne at connect, being landed: degraded, and said.
        s.fault = Some(FirmwareFault::AirborneAtConnect);
        s.firmware = None;
        s.state = SessionState::Landing;
        let h = health(&s, DEFAULT_BATTERY_WARN_V);
        assert_eq!(h.status, pb::HealthStatus::Degraded as i32);
        assert!(
            h.issues.iter().any(|i| i.contains("airborne")),
            "{:?}",
            h.issues
        );
    }

    /// Every reason the code can put in `Cf.state_reason` and `Health.issues` is written out in
    /// fleet.proto's comments (the sentences with numbers in them by their fixed words).
    #[test]
    fn every_reason_is_documented_in_the_proto() {
        use crate::fleet::core::{FirmwareFault, FirmwareState, GuardReason, OnBreach, MODE_CUT};
        let proto = include_str!("../../../../proto/radiod/v1/fleet.proto");
        // The comment text, one line: a sentence may be wrapped over two comment lines.
        let text: String = proto
            .lines()
            .filter_map(|l| l.trim().strip_prefix("//"))
            .map(str::trim)
            .collect::<Vec<_>>()
            .join(" ");
        let fault = |f: FirmwareFault| match f {
            // A new variant must be added here, and then to the proto's list.
            FirmwareFault::WatchdogFallback
            | FirmwareFault::WatchdogCut
            | FirmwareFault::SupervisorLocked
            | FirmwareFault::AirborneAtConnect
            | FirmwareFault::StaleHoldExpired
            | FirmwareFault::Rebooted => f.describe().to_owned(),
        };
        let guard = |g: GuardReason| match g {
            GuardReason::BatteryLow { .. }
            | GuardReason::BatteryLand { .. }
            | GuardReason::OutsideFence { .. } => g.to_string(),
        };
        let mut reasons: Vec<String> = [
            FirmwareFault::WatchdogFallback,
            FirmwareFault::WatchdogCut,
            FirmwareFault::SupervisorLocked,
            FirmwareFault::AirborneAtConnect,
            FirmwareFault::StaleHoldExpired,
            FirmwareFault::Rebooted,
        ]
        .into_iter()
        .map(fault)
        .collect();
        // The documented examples' numbers, so that the whole sentence must match.
        reasons.extend(
            [
                GuardReason::BatteryLow { volts: 3.25 },
                GuardReason::BatteryLand { volts: 3.15 },
                GuardReason::OutsideFence {
                    by_m: 0.12,
                    action: OnBreach::Land,
                },
            ]
            .into_iter()
            .map(guard),
        );
        reasons.push(
            GuardReason::OutsideFence {
                by_m: 0.12,
                action: OnBreach::Return,
            }
            .to_string()
            .replace(
                "measured 0.12 m outside the geofence (more than its margin)",
                "...",
            ),
        );
        // The fixed issues `health` adds itself.
        let mut s = SessionStatus {
            state: SessionState::Ready,
            battery_v: Some(3.0),
            mocap_stale: true,
            firmware: Some(FirmwareState::Thesis {
                mode: MODE_CUT,
                fallbacks: None,
                cuts: None,
                base_thrust: None,
            }),
            ..SessionStatus::default()
        };
        s.health.ack_rate = Some(0.62);
        reasons.extend(health(&s, DEFAULT_BATTERY_WARN_V).issues);
        s.health.radio_unplugged = true;
        reasons.extend(health(&s, DEFAULT_BATTERY_WARN_V).issues);
        assert!(reasons.iter().any(|r| r == RADIO_UNPLUGGED), "{reasons:?}");
        assert!(reasons.iter().any(|r| r == "link down"), "{reasons:?}");
        for r in &reasons {
            assert!(
                text.contains(&format!("\"{r}\"")),
                "fleet.proto does not document {r:?}"
            );
        }
    }

    #[tokio::test(start_paused = true)]
    async fn a_udp_crazyflie_added_over_grpc_logs_its_ground_truth_under_sim_mocap() {
        let dir = tempfile::tempdir().unwrap();
        let api = super::super::sim_api(1, dir.path()).await;
        let req = |uri: &str| pb::AddCfRequest {
            name: "u1".into(),
            uri: uri.into(),
            ..pb::AddCfRequest::default()
        };
        let cf = crazyflie_from_request(&api, &req("udp://127.0.0.1:19850")).unwrap();
        let truth: Vec<_> = cf
            .log
            .iter()
            .filter(|b| b.variables.iter().any(|v| v == "sim.x"))
            .collect();
        assert_eq!(truth.len(), 1, "{:?}", cf.log);
        assert_eq!(truth[0].name, TRUTH_BLOCK);
        assert!(["sim.y", "sim.z"]
            .iter()
            .all(|v| truth[0].variables.iter().any(|x| x == v)));
        // The template's own blocks stay; a sim:// Crazyflie gets no truth block.
        assert!(cf.log.len() > 1);
        let sim = crazyflie_from_request(&api, &req("sim://2")).unwrap();
        assert!(!sim
            .log
            .iter()
            .any(|b| b.variables.iter().any(|v| v == "sim.x")));
    }

    /// An added Crazyflie's agent: in range, and nobody else's (cf1 is agent 0 here).
    #[tokio::test(start_paused = true)]
    async fn an_added_crazyflies_agent_is_checked() {
        let dir = tempfile::tempdir().unwrap();
        let api = super::super::sim_api(1, dir.path()).await;
        let req = |agent: Option<u32>| pb::AddCfRequest {
            name: "cf2".into(),
            uri: "sim://2".into(),
            agent,
            ..pb::AddCfRequest::default()
        };
        let cf = crazyflie_from_request(&api, &req(Some(5))).unwrap();
        assert_eq!(cf.agent, Some(5));
        assert_eq!(
            crazyflie_from_request(&api, &req(None)).unwrap().agent,
            None
        );
        let e = crazyflie_from_request(&api, &req(Some(0))).unwrap_err();
        assert_eq!(e.code(), tonic::Code::AlreadyExists, "{e:?}");
        assert!(e.message().contains("agent 0 is cf1's"), "{e:?}");
        for bad in [16, 256, u32::MAX] {
            let e = crazyflie_from_request(&api, &req(Some(bad))).unwrap_err();
            assert_eq!(e.code(), tonic::Code::InvalidArgument, "{e:?}");
            assert!(e.message().contains("0-15"), "{e:?}");
        }
    }

    /// A watcher that never reads keeps only the newest events, and the first one it reads
    /// says how many went.
    #[tokio::test(start_paused = true)]
    async fn a_watcher_that_does_not_read_keeps_the_newest_events() {
        let dir = tempfile::tempdir().unwrap();
        let api = super::super::sim_api(2, dir.path()).await;
        let (tx, mut rx) = stream::channel(8, stamp_watch);
        tokio::spawn(watch_task(
            api.clone(),
            vec!["cf1".into(), "cf2".into()],
            Vec::new(),
            false,
            tx,
        ));
        // The snapshots first.
        tokio::time::sleep(Duration::from_millis(100)).await;
        // Then 40 holders in turn, each seen by at least one of the watcher's 50 ms looks.
        for i in 0..40 {
            api.leases
                .acquire(
                    vec!["cf1".into()],
                    format!("holder{i}"),
                    Duration::from_secs(60),
                    None,
                    true,
                )
                .unwrap();
            tokio::time::sleep(Duration::from_millis(120)).await;
        }
        let mut got = Vec::new();
        while let Ok(Some(m)) = tokio::time::timeout(Duration::from_millis(10), rx.next()).await {
            got.push(m.unwrap());
        }
        assert_eq!(got.len(), 8, "{got:?}");
        // 2 snapshots + 40 changes, of which the newest 8 are kept.
        assert_eq!(got[0].dropped, 34);
        assert!(got.windows(2).all(|w| w[0].dropped <= w[1].dropped));
        let last = got.last().unwrap().cf.as_ref().unwrap();
        assert_eq!(last.lease_holder, "holder39");
        assert!(got
            .iter()
            .all(|m| m.kind == pb::FleetEventKind::Updated as i32));
    }
}
