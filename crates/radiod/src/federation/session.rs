//! The Zenoh side of [`super::Federation`]: the session, the tokens, the subscribers and the
//! publishing task (feature `federation`).

use std::collections::BTreeMap;
use std::sync::PoisonError;
use std::time::{Duration, SystemTime};

use prost::Message;
use radiod_api::v1 as pb;
use tokio_util::sync::CancellationToken;
use zenoh::liveliness::LivelinessToken;
use zenoh::pubsub::Publisher;
use zenoh::qos::{CongestionControl, Priority};
use zenoh::query::{ConsolidationMode, Query, QueryTarget};
use zenoh::sample::{Locality, Sample, SampleKind};
use zenoh::Session;

use super::{Federation, FederationError, ESTOP_QUERY_TIMEOUT};
use crate::config::{FederationConfig, FederationMode};
use crate::server::Api;

/// The Zenoh config of `c`: only what `[federation]` says, over Zenoh's defaults.
pub fn zenoh_config(c: &FederationConfig) -> Result<zenoh::Config, FederationError> {
    fn set(z: &mut zenoh::Config, key: &str, value: String) -> Result<(), FederationError> {
        z.insert_json5(key, &value)
            .map_err(|e| FederationError::Config {
                key: key.to_owned(),
                message: e.to_string(),
            })
    }
    let json = |v: &[String]| serde_json::to_string(v).unwrap_or_else(|_| "[]".to_owned());
    let mut z = zenoh::Config::default();
    let mode = match c.mode {
        FederationMode::Peer => "\"peer\"",
        FederationMode::Client => "\"client\"",
    };
    set(&mut z, "mode", mode.to_owned())?;
    // Explicit, even when empty: Zenoh's own default for a peer listens on every interface.
    set(&mut z, "listen/endpoints", json(&c.listen))?;
    set(&mut z, "connect/endpoints", json(&c.connect))?;
    set(
        &mut z,
        "scouting/multicast/enabled",
        c.multicast_scouting.to_string(),
    )?;
    set(&mut z, "transport/link/tx/lease", c.lease_ms.to_string())?;
    if let Some(tls) = super::tls::check(c)? {
        // One certificate and key for both directions: presented when listening, and (mutual
        // TLS) when connecting. The server name is checked on connect (Zenoh's default).
        let path = |p: &std::path::Path| {
            serde_json::to_string(&p.display().to_string()).unwrap_or_default()
        };
        let link = [
            ("root_ca_certificate", path(&tls.ca)),
            ("listen_certificate", path(&tls.cert)),
            ("listen_private_key", path(&tls.key)),
            ("connect_certificate", path(&tls.cert)),
            ("connect_private_key", path(&tls.key)),
            ("enable_mtls", tls.client_auth.to_string()),
            ("verify_name_on_connect", "true".to_owned()),
        ];
        for (key, value) in link {
            set(&mut z, &format!("transport/link/tls/{key}"), value)?;
        }
    }
    Ok(z)
}

/// Zenoh retries a refused or failed connection quietly (at debug level): one warning, a lease
/// after the start, when none of the `connect` endpoints has led to another host.
async fn warn_if_alone(
    session: Session,
    lease_ms: u32,
    connect: Vec<String>,
    stop: CancellationToken,
) {
    tokio::select! {
        () = stop.cancelled() => return,
        () = tokio::time::sleep(Duration::from_millis(u64::from(lease_ms))) => {}
    }
    let info = session.info();
    let peers = info.peers_zid().await.count() + info.routers_zid().await.count();
    if peers == 0 {
        tracing::warn!(
            ?connect,
            "federation: connected to no other host {lease_ms} ms after start: it is down or \
             unreachable, or refused this host's certificate (or this host refused its: the \
             refusing host's log has the TLS link's reason, target zenoh_link_tls)"
        );
    }
}

fn shown(p: Option<&std::path::Path>) -> String {
    p.map(|p| p.display().to_string()).unwrap_or_default()
}

/// One line at start saying what protects the link, so that a lab reads it in the log.
fn log_link_security(c: &FederationConfig) {
    let remote = c
        .listen
        .iter()
        .any(|e| crate::config::validate::TcpEndpoint::parse(e).is_ok_and(|ep| !ep.is_loopback()));
    match (c.tls(), c.tls_client_auth) {
        (true, true) => tracing::info!(
            ca = %shown(c.tls_ca.as_deref()),
            cert = %shown(c.tls_cert.as_deref()),
            "federation: mutual TLS; a peer without a certificate of the lab's CA is refused"
        ),
        (true, false) => tracing::warn!(
            ca = %shown(c.tls_ca.as_deref()),
            "federation: TLS without client certificates (tls_client_auth = false): the link \
             is encrypted, and anyone who reaches a listening endpoint may join"
        ),
        (false, _) if remote => tracing::warn!(
            "federation: plain TCP off loopback (allow_remote = true): no encryption and no \
             authentication; anyone who reaches the port reads the fleet and can stop it"
        ),
        (false, _) => {}
    }
}

fn declare_error(what: &str) -> impl FnOnce(zenoh::Error) -> FederationError + '_ {
    move |e| FederationError::Declare {
        what: what.to_owned(),
        message: e.to_string(),
    }
}

impl Federation {
    fn count_published(&self, ok: bool) {
        let c = if ok {
            &self.shared.stats.published
        } else {
            &self.shared.stats.publish_errors
        };
        c.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    }

    fn on_token(&self, s: &Sample) {
        let Ok(token) = self.keys().parse_token(s.key_expr().as_str()) else {
            tracing::debug!(key = %s.key_expr(), "federation: not a token of ours");
            return;
        };
        let alive = s.kind() == SampleKind::Put;
        let now = self.now();
        let events = self.view().handle_token(now, &token, alive);
        self.log(&events);
    }

    fn on_state(&self, s: &Sample) {
        let Ok(cf) = self.keys().parse_state(s.key_expr().as_str()) else {
            return;
        };
        let host = s.attachment().and_then(|a| a.try_to_string().ok());
        let state = pb::CfState::decode(&*s.payload().to_bytes());
        match (host, state) {
            (Some(host), Ok(state)) if state.cf == cf => {
                let now = self.now();
                self.view().handle_state(now, cf, &host, state);
            }
            _ => {
                tracing::debug!(key = %s.key_expr(), "federation: a state that does not decode");
                self.shared
                    .stats
                    .bad_states
                    .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            }
        }
    }
}

impl Federation {
    /// Another host's emergency stop: stop this host's part of its target (at once, on
    /// Zenoh's thread: the stops are non-blocking sends), then answer on the runtime.
    fn on_estop(&self, api: &Api, runtime: &tokio::runtime::Handle, query: Query) {
        let from = query
            .parameters()
            .get("from")
            .unwrap_or("an unnamed host")
            .to_owned();
        let request = query
            .payload()
            .map(|p| pb::EmergencyStopRequest::decode(&*p.to_bytes()));
        let answer = match request {
            Some(Ok(r)) => match crate::server::convert::split(api, r.target.as_ref()) {
                Ok(part) => {
                    self.shared
                        .stats
                        .estops_served
                        .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    Ok(crate::server::flight::stop_here(
                        api,
                        &part.here,
                        &r.reason,
                        Some(&from),
                    ))
                }
                Err(status) => Err(status.message().to_owned()),
            },
            Some(Err(e)) => Err(format!("not a radiod.v1.EmergencyStopRequest: {e}")),
            None => Err("no payload: a radiod.v1.EmergencyStopRequest is needed".to_owned()),
        };
        if let Err(why) = &answer {
            tracing::warn!(%from, "federation: an emergency-stop query refused: {why}");
            self.shared
                .stats
                .bad_estops
                .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        }
        let key = self.keys().estop(self.host());
        runtime.spawn(async move {
            let sent = match answer {
                Ok(response) => query.reply(key, response.encode_to_vec()).await,
                Err(why) => query.reply_err(why).await,
            };
            if let Err(e) = sent {
                tracing::warn!("federation: cannot answer an emergency stop: {e}");
            }
        });
    }

    /// Asks every other live host to stop its part of `request`, waits at most
    /// [`ESTOP_QUERY_TIMEOUT`] for their answers and adds them to `out`: what they stopped,
    /// and as unreachable the targeted Crazyflies of hosts that did not answer or are gone
    /// (for a group target only the answers: another host's groups are not known here).
    pub async fn emergency_stop_others(
        &self,
        request: &pb::EmergencyStopRequest,
        out: &mut pb::EmergencyStopResponse,
    ) {
        use pb::target::Selector;
        let Some(session) = self.shared.session.get() else {
            return;
        };
        let now = self.now();
        let remotes = self.view().remotes(now);
        let mut answered = std::collections::BTreeSet::new();
        let selector = format!("{}?from={}", self.keys().all_estops(), self.host());
        let replies = session
            .get(selector)
            .payload(request.encode_to_vec())
            .target(QueryTarget::All)
            .consolidation(ConsolidationMode::None)
            .allowed_destination(Locality::Remote)
            .priority(Priority::RealTime)
            .express(true)
            .timeout(ESTOP_QUERY_TIMEOUT)
            .await;
        match replies {
            Ok(replies) => {
                // The channel closes when every queryable has answered or at the timeout.
                while let Ok(reply) = replies.recv_async().await {
                    let sample = match reply.result() {
                        Ok(s) => s,
                        Err(e) => {
                            tracing::warn!(
                                "federation: a host refused the emergency stop: {}",
                                e.payload().try_to_string().unwrap_or_default()
                            );
                            continue;
                        }
                    };
                    let Ok(host) = self.keys().parse_estop(sample.key_expr().as_str()) else {
                        continue;
                    };
                    match pb::EmergencyStopResponse::decode(&*sample.payload().to_bytes()) {
                        Ok(r) => {
                            answered.insert(host.to_owned());
                            out.names.extend(r.names);
                            out.unreachable.extend(r.unreachable);
                        }
                        Err(e) => {
                            tracing::warn!(%host, "federation: an emergency-stop answer that does not decode: {e}");
                        }
                    }
                }
            }
            Err(e) => tracing::error!("federation: cannot send the emergency stop: {e}"),
        }
        let selector = request.target.as_ref().and_then(|t| t.selector.as_ref());
        let targeted = |name: &str| match selector {
            Some(Selector::All(true)) => true,
            Some(Selector::Names(n)) => n.names.iter().any(|x| x == name),
            _ => false,
        };
        let silent: Vec<String> = remotes
            .into_iter()
            .filter(|r| targeted(&r.name) && !answered.contains(&r.host))
            .map(|r| r.name)
            .filter(|n| !out.names.contains(n) && !out.unreachable.contains(n))
            .collect();
        if !silent.is_empty() {
            tracing::error!(
                cfs = ?silent,
                "federation: emergency stop not confirmed: their hosts did not answer within \
                 {ESTOP_QUERY_TIMEOUT:?} or are gone"
            );
        }
        out.unreachable.extend(silent);
    }
}

/// Opens the session of `[federation]` and starts its task, which ends with `shutdown`
/// (closing the session, so the other hosts see this one go at once). `None` when the
/// section is off.
pub async fn start(
    api: &Api,
    config: &FederationConfig,
    shutdown: &CancellationToken,
) -> Result<Option<Federation>, FederationError> {
    if !config.enabled {
        return Ok(None);
    }
    let fed = Federation::new(config);
    // The rooms this host publishes, known before any other host's token arrives (one
    // publisher per room: the view's room conflicts).
    let rooms = api.daemon.mocap_links().published_rooms().to_vec();
    let events = fed.view().set_local_rooms(rooms.iter().cloned());
    fed.log(&events);
    let session = zenoh::open(zenoh_config(config)?)
        .await
        .map_err(|e| FederationError::Open(e.to_string()))?;
    log_link_security(config);
    let keys = fed.keys().clone();
    let me = fed.host().to_owned();
    let f = fed.clone();
    // History: the tokens already declared arrive first, as puts.
    let tokens = session
        .liveliness()
        .declare_subscriber(keys.all_tokens())
        .history(true)
        .callback(move |s| f.on_token(&s))
        .await
        .map_err(declare_error("the liveliness subscriber"))?;
    let f = fed.clone();
    let states = session
        .declare_subscriber(keys.all_states())
        .callback(move |s| f.on_state(&s))
        .await
        .map_err(declare_error("the state subscriber"))?;
    let (f, a, runtime) = (fed.clone(), api.clone(), tokio::runtime::Handle::current());
    let estops = session
        .declare_queryable(keys.estop(&me))
        .callback(move |q| f.on_estop(&a, &runtime, q))
        .await
        .map_err(declare_error("the emergency-stop queryable"))?;
    // The rooms' mocap frames, both ways (super::mocap).
    let mocap = super::mocap::start(&session, &fed, api.daemon.mocap_links(), shutdown).await?;
    let commands = super::forward::declare(&session, &fed, api).await?;
    let setpoint_streams = super::stream::declare(&session, &fed, api).await?;
    let agents: Vec<u8> = fleet_agents(api).into_iter().collect();
    let remote: Vec<u8> = api
        .daemon
        .config()
        .network_agents()
        .into_iter()
        .filter(|a| !agents.contains(a))
        .collect();
    let net =
        super::net::start(&session, &keys, &me, api.daemon.network(), &agents, &remote).await?;
    let mut fixed = vec![session
        .liveliness()
        .declare_token(keys.host(&me))
        .await
        .map_err(declare_error("the host token"))?];
    for r in &api.daemon.config().radios {
        fixed.push(
            session
                .liveliness()
                .declare_token(keys.radio_token(&me, &r.name))
                .await
                .map_err(declare_error("a radio token"))?,
        );
    }
    for room in &rooms {
        fixed.push(
            session
                .liveliness()
                .declare_token(keys.mocap_token(&me, room))
                .await
                .map_err(declare_error("a mocap room token"))?,
        );
    }
    tracing::info!(lab = %keys.lab(), host = %me, listen = ?config.listen,
        connect = ?config.connect, "federation: Zenoh session open");
    let _ = fed.shared.session.set(session.clone());
    if !config.connect.is_empty() {
        let (s, stop) = (session.clone(), shutdown.clone());
        let (lease, connect) = (config.lease_ms, config.connect.clone());
        tokio::spawn(async move { warn_if_alone(s, lease, connect, stop).await });
    }
    let task = Task {
        fed: fed.clone(),
        api: api.clone(),
        session,
        local: BTreeMap::new(),
        net,
        period: Duration::from_secs(1) / config.state_rate_hz.clamp(1, 1000),
    };
    let shutdown = shutdown.clone();
    tokio::spawn(async move {
        task.run(shutdown).await;
        // Dropped after the session's close, which undeclared them already.
        drop((
            tokens,
            states,
            estops,
            commands,
            setpoint_streams,
            fixed,
            mocap,
        ));
    });
    Ok(Some(fed))
}

/// The computation agents of the fleet's Crazyflies now.
fn fleet_agents(api: &Api) -> std::collections::BTreeSet<u8> {
    let fleet = api.daemon.fleet();
    fleet
        .names()
        .iter()
        .filter_map(|n| fleet.crazyflie_config(n).ok().and_then(|c| c.agent))
        .collect()
}

/// One local Crazyflie's token and state publisher.
struct Local {
    _token: LivelinessToken,
    publisher: Publisher<'static>,
    /// Its agent number, published in its state.
    agent: Option<u8>,
}

struct Task {
    fed: Federation,
    api: Api,
    session: Session,
    local: BTreeMap<String, Local>,
    /// The computation subscriptions, one per local agent (a Crazyflie added or removed at
    /// run time adds or ends its agent's).
    net: super::net::Net,
    period: Duration,
}

impl Task {
    async fn run(mut self, shutdown: CancellationToken) {
        let mut generation = self.api.daemon.fleet().generation();
        let mut tick = tokio::time::interval(self.period);
        // A late tick is taken late, never twice: states are never replayed.
        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        self.follow_fleet().await;
        loop {
            tokio::select! {
                () = shutdown.cancelled() => break,
                r = generation.changed() => {
                    if r.is_err() {
                        break;
                    }
                    self.follow_fleet().await;
                }
                _ = tick.tick() => {
                    self.publish().await;
                    let now = self.fed.now();
                    let events = self.fed.view().poll(now);
                    self.fed.log(&events);
                }
            }
        }
        self.local.clear();
        if let Err(e) = self.session.close().await {
            tracing::warn!("federation: closing the Zenoh session: {e}");
        }
    }

    /// Tokens and publishers for the fleet's Crazyflies now.
    async fn follow_fleet(&mut self) {
        let names = self.api.daemon.fleet().names();
        self.local.retain(|n, _| names.contains(n));
        let keys = self.fed.keys().clone();
        let me = self.fed.host().to_owned();
        for n in &names {
            if self.local.contains_key(n) {
                continue;
            }
            let token = self
                .session
                .liveliness()
                .declare_token(keys.cf_token(&me, n))
                .await;
            let publisher = self
                .session
                .declare_publisher(keys.state(n))
                .congestion_control(CongestionControl::Drop)
                .await;
            match (token, publisher) {
                (Ok(t), Ok(p)) => {
                    self.local.insert(
                        n.clone(),
                        Local {
                            _token: t,
                            publisher: p,
                            // Set below, with every other's.
                            agent: None,
                        },
                    );
                }
                (Err(e), _) | (_, Err(e)) => {
                    tracing::error!(cf = %n, "federation: cannot announce it: {e}");
                }
            }
        }
        // A name removed and added again between two changes may have a new agent.
        let fleet = self.api.daemon.fleet();
        for (n, l) in &mut self.local {
            l.agent = fleet.crazyflie_config(n).ok().and_then(|c| c.agent);
        }
        let events = self.fed.view().set_local(names);
        self.fed.log(&events);
        self.net.follow(&fleet_agents(&self.api)).await;
    }

    /// Every local Crazyflie's state, as Telemetry.StreamState shows it.
    async fn publish(&self) {
        let wall_now = SystemTime::now();
        let battery_low_v = self.api.battery_low_v();
        let fleet = self.api.daemon.fleet();
        let states: Vec<(&Local, Vec<u8>)> = {
            let estimates = self
                .api
                .estimates
                .lock()
                .unwrap_or_else(PoisonError::into_inner);
            self.local
                .iter()
                .filter_map(|(n, l)| {
                    let h = fleet.session(n).ok()?;
                    let status = h.status().borrow().clone();
                    let s = pb::CfState {
                        // Other hosts' Network services name it by it.
                        agent: l.agent.map(u32::from),
                        ..crate::server::telemetry::cf_state(
                            n,
                            &status,
                            estimates.get(n),
                            h.scheduler().now(),
                            wall_now,
                            battery_low_v,
                        )
                    };
                    Some((l, s.encode_to_vec()))
                })
                .collect()
        };
        for (l, bytes) in states {
            let r = l
                .publisher
                .put(bytes)
                .attachment(self.fed.host().to_owned())
                .await;
            self.fed.count_published(r.is_ok());
        }
    }
}
