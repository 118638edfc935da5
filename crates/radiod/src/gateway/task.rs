//! The gateway's tokio side: one UDP socket and one task per Crazyflie around a
//! [`GatewayCore`].
//!
//! ```text
//!  cflib ──datagram──▶ socket ─▶ core.handle_datagram ─▶ reply at once (TOCs, ping, RESET)
//!                                      ├─ request ─▶ a small task: SchedulerHandle::request
//!                                      │                └─ reply ─▶ bounded mpsc ─▶ core ─▶ cflib
//!                                      ├─ control ─▶ lease check/renew ─▶ SchedulerHandle::send_only
//!                                      └─ estop ───▶ SessionHandle::emergency_stop
//!  session events (log data, console, HLC results) ─▶ core ─▶ the block's owner / every client / the driver
//! ```
//!
//! # Full policies
//! - **Sending to a client** never waits: `try_send_to`; a datagram the socket cannot take
//!   now is dropped and counted (`GatewayStats::sent_dropped`).
//! - **Requests in flight**: at most [`MAX_IN_FLIGHT`] per Crazyflie; one more is dropped
//!   and counted (`requests_dropped`); the client's own retry is what recovers it. A request
//!   the vehicle's queue refuses (`Busy`) or that times out is the same.
//! - **Replies** come back through a bounded mpsc of [`MAX_IN_FLIGHT`]: each request task
//!   holds one slot's worth, so it never fills.
//! - **Control packets** go through the scheduler's send-only FIFO (drop-oldest when full,
//!   counted there), below positions, emergency stops and radiod's own setpoints; radiod
//!   never repeats them (a client that stops streaming is left to the firmware's watchdog).
//! - **Session events**: a `broadcast` receiver; lagging loses the oldest (counted in
//!   `events_lagged`), the session never waits for the gateway.

use std::net::SocketAddr;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use tokio::net::UdpSocket;
use tokio::sync::broadcast::error::RecvError;
use tokio::sync::mpsc;
use tokio_util::sync::CancellationToken;

use super::core::{
    console_packets, CoreConfig, GatewayCore, LeaseNeed, Rejected, ReplyKind, Uplink,
};
use crate::config::GatewayConfig;
use crate::fleet::{CfEvent, LeaseEnd, SessionHandle, SessionState, TakeOver};
use crate::scheduler::{ReplyMatcher, RequestError, RequestOptions};
use crate::server::lease::EndAction;
use crate::server::lease::TTL_RANGE;
use crate::server::Api;

/// Requests to the vehicle in flight at once per Crazyflie (module docs).
pub const MAX_IN_FLIGHT: usize = 32;
/// How often idle clients are looked for.
const IDLE_TICK: Duration = Duration::from_millis(100);
/// The patience of a request for a client: as a parameter request's.
const REQUEST: RequestOptions = crate::server::params::PARAM_REQUEST;
/// A client's lease outlives its idle timeout by this much, so that the gateway's own end of
/// it (`Vehicle::idle`, which hands a flight in the air to radiod first) always comes before
/// the lease table's expiry.
const LEASE_SLACK: Duration = Duration::from_secs(1);

/// The lease the gateway holds for its Crazyflie.
#[derive(Debug, Clone, PartialEq, Eq)]
enum Held {
    /// The driving client's.
    Client(String),
    /// radiod's own, after it took the client's flight over in the air, until the vehicle is
    /// down or held (`fleet::core` `pilot.rs`, `server::lease`).
    Radiod { id: String, why: String },
}

/// Why the gateway could not start.
#[derive(Debug, thiserror::Error)]
pub enum GatewayError {
    #[error("gateway: cannot bind {addr} for {cf}: {source} (is cfsim or another radiod using it? set [gateway] base_port)")]
    Bind {
        cf: String,
        addr: SocketAddr,
        source: std::io::Error,
    },
    #[error("gateway: {cf} has no port: [gateway] base_port + its index passes 65535")]
    NoPort { cf: String },
}

/// One Crazyflie's counters, since its port opened (the Fleet service's `Cf.gateway`,
/// `crazyctl gateway`).
#[derive(Debug, Default)]
pub struct GatewayStats {
    /// Datagrams received.
    pub datagrams_in: AtomicU64,
    /// Datagrams from an address `allow` does not name, dropped.
    pub not_allowed: AtomicU64,
    /// Datagrams of a new client while `max_clients` were served, dropped.
    pub rejected: AtomicU64,
    /// Packets refused with a console notice (radiod's ports, radio commands, a moving
    /// packet without the lease, ...).
    pub refused: AtomicU64,
    /// Writes of params radiod owns, not written (`core::RADIOD_PARAMS`).
    pub params_refused: AtomicU64,
    /// Requests dropped with `MAX_IN_FLIGHT` in flight.
    pub requests_dropped: AtomicU64,
    /// Requests that got no reply (a full vehicle queue, a timeout).
    pub request_failures: AtomicU64,
    /// Datagrams sent to clients.
    pub sent: AtomicU64,
    /// Datagrams to clients the socket could not take now, dropped.
    pub sent_dropped: AtomicU64,
    /// Session events (log data, console) lost because the gateway lagged.
    pub events_lagged: AtomicU64,
    /// Log data of a block no client owns any more.
    pub orphan_log_data: AtomicU64,
    /// Clients served now.
    pub clients: AtomicU64,
}

/// One served Crazyflie.
#[derive(Debug, Clone)]
pub struct GatewayPort {
    pub cf: String,
    pub addr: SocketAddr,
    pub stats: Arc<GatewayStats>,
}

/// A port and its task.
#[derive(Debug)]
struct Served {
    port: GatewayPort,
    cancel: CancellationToken,
    task: tokio::task::JoinHandle<()>,
}

#[derive(Debug, Default)]
struct Ports {
    /// `None` while `[gateway]` is off.
    config: Option<GatewayConfig>,
    shutdown: CancellationToken,
    served: Vec<Served>,
    /// The port each Crazyflie was last served on: one removed and added back (a
    /// `Fleet.ReconnectCf`, say) gets its port again.
    assigned: std::collections::BTreeMap<String, u16>,
}

/// The running gateway: its ports, in config order, then those of Crazyflies added at run
/// time ([`add`], [`remove`]). Cheap to clone.
#[derive(Debug, Clone, Default)]
pub struct Gateway {
    inner: Arc<std::sync::Mutex<Ports>>,
}

/// Ports tried for a Crazyflie added at run time before it is left without one.
pub const ADDED_PORT_TRIES: u16 = 16;

/// How long a removal waits for the port's task to let go of its socket.
const REMOVE_WAIT: Duration = Duration::from_secs(2);

impl Gateway {
    fn lock(&self) -> std::sync::MutexGuard<'_, Ports> {
        self.inner
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    /// The ports served now.
    pub fn ports(&self) -> Vec<GatewayPort> {
        self.lock().served.iter().map(|s| s.port.clone()).collect()
    }

    /// The port of `cf`, if it is served.
    pub fn port(&self, cf: &str) -> Option<GatewayPort> {
        self.lock()
            .served
            .iter()
            .find(|s| s.port.cf == cf)
            .map(|s| s.port.clone())
    }

    /// The address of `cf`'s port, if it is served.
    pub fn port_of(&self, cf: &str) -> Option<SocketAddr> {
        self.port(cf).map(|p| p.addr)
    }
}

async fn bind(cf: &str, addr: SocketAddr) -> Result<(SocketAddr, UdpSocket), GatewayError> {
    let socket = UdpSocket::bind(addr)
        .await
        .map_err(|source| GatewayError::Bind {
            cf: cf.to_owned(),
            addr,
            source,
        })?;
    Ok((socket.local_addr().unwrap_or(addr), socket))
}

/// Start serving `cf` on `socket`: false when it has no session (removed meanwhile).
fn serve(api: &Api, ports: &mut Ports, cf: &str, addr: SocketAddr, socket: UdpSocket) -> bool {
    let Some(config) = ports.config.clone() else {
        return false;
    };
    let Ok(session) = api.daemon.session(cf) else {
        tracing::warn!(%cf, "gateway: no session (removed?); its port is not served");
        return false;
    };
    let stats = Arc::new(GatewayStats::default());
    let vehicle = Vehicle::new(api.clone(), &config, session, socket, Arc::clone(&stats));
    let cancel = ports.shutdown.child_token();
    let task = tokio::spawn(vehicle.run(cancel.clone()));
    tracing::info!(%cf, %addr, "gateway: serving udp://{addr}");
    ports.assigned.insert(cf.to_owned(), addr.port());
    ports.served.push(Served {
        port: GatewayPort {
            cf: cf.to_owned(),
            addr,
            stats,
        },
        cancel,
        task,
    });
    true
}

/// Bind every Crazyflie's port and start its task (nothing when `[gateway]` is off).
pub async fn start(
    api: &Api,
    config: &GatewayConfig,
    shutdown: &CancellationToken,
) -> Result<Gateway, GatewayError> {
    let gateway = Gateway::default();
    if !config.enabled {
        return Ok(gateway);
    }
    let daemon_config = Arc::clone(api.daemon.config());
    let mut bound = Vec::new();
    for (i, cf) in daemon_config.crazyflies.iter().enumerate() {
        let port = config.port_of(i).ok_or_else(|| GatewayError::NoPort {
            cf: cf.name.clone(),
        })?;
        let (addr, socket) = bind(&cf.name, SocketAddr::new(config.bind, port)).await?;
        bound.push((cf.name.clone(), addr, socket));
    }
    let mut ports = gateway.lock();
    ports.config = Some(config.clone());
    ports.shutdown = shutdown.child_token();
    for (cf, addr, socket) in bound {
        serve(api, &mut ports, &cf, addr, socket);
    }
    drop(ports);
    Ok(gateway)
}

/// A Crazyflie added at run time (`Fleet.AddCf`, or the second half of a reconnect) gets a
/// port: the one it had before if it had one, else the lowest from `base_port` that no other
/// Crazyflie has had, trying [`ADDED_PORT_TRIES`] of them. `None` when the gateway is off or
/// no port could be bound (logged: the Crazyflie is served without a gateway port).
pub async fn add(api: &Api, cf: &str) -> Option<SocketAddr> {
    let gateway = api.gateway.get()?;
    let (config, candidates) = {
        let ports = gateway.lock();
        let config = ports.config.clone()?;
        if let Some(s) = ports.served.iter().find(|s| s.port.cf == cf) {
            return Some(s.port.addr);
        }
        let taken: Vec<u16> = ports
            .assigned
            .iter()
            .filter(|(n, _)| n.as_str() != cf)
            .map(|(_, p)| *p)
            .chain(ports.served.iter().map(|s| s.port.addr.port()))
            .collect();
        let fresh = (0..=u16::MAX - config.base_port)
            .map(|i| config.base_port + i)
            .filter(|p| !taken.contains(p))
            .take(usize::from(ADDED_PORT_TRIES));
        let candidates: Vec<u16> = ports
            .assigned
            .get(cf)
            .copied()
            .into_iter()
            .chain(fresh)
            .collect();
        (config, candidates)
    };
    for port in candidates {
        let Ok((addr, socket)) = bind(cf, SocketAddr::new(config.bind, port)).await else {
            continue;
        };
        let mut ports = gateway.lock();
        return serve(api, &mut ports, cf, addr, socket).then_some(addr);
    }
    tracing::warn!(%cf, "gateway: no free port for a Crazyflie added at run time; not served");
    None
}

/// A Crazyflie removed at run time loses its port: its task ends (its client's lease with it)
/// and lets go of the socket before this returns (at most [`REMOVE_WAIT`]).
pub async fn remove(api: &Api, cf: &str) {
    let Some(gateway) = api.gateway.get() else {
        return;
    };
    let served = {
        let mut ports = gateway.lock();
        let Some(i) = ports.served.iter().position(|s| s.port.cf == cf) else {
            return;
        };
        ports.served.remove(i)
    };
    served.cancel.cancel();
    if tokio::time::timeout(REMOVE_WAIT, served.task)
        .await
        .is_err()
    {
        tracing::warn!(%cf, "gateway: the port's task did not end in time");
    }
    tracing::info!(%cf, addr = %served.port.addr, "gateway: port closed (Crazyflie removed)");
}

/// The holder radiod's own lease shows after a take-over (`Cf.lease_holder`, and in the
/// refusal another client gets).
fn radiod_holder(landing: bool, why: &str) -> String {
    let doing = if landing { "landing" } else { "holding" };
    format!("radiod: {doing} after gateway take-over ({why})")
}

type Replied = (
    SocketAddr,
    ReplyKind,
    Result<crtp::safelink::Frame, RequestError>,
);

struct Vehicle {
    api: Api,
    session: SessionHandle,
    socket: UdpSocket,
    core: GatewayCore,
    allow: Vec<std::net::IpAddr>,
    lease_ttl: Duration,
    /// The lease taken for the driver, or radiod's after a take-over.
    lease: Option<Held>,
    in_flight: Arc<()>,
    replies_tx: mpsc::Sender<Replied>,
    replies_rx: mpsc::Receiver<Replied>,
    stats: Arc<GatewayStats>,
}

impl Vehicle {
    fn new(
        api: Api,
        config: &GatewayConfig,
        session: SessionHandle,
        socket: UdpSocket,
        stats: Arc<GatewayStats>,
    ) -> Vehicle {
        let idle = Duration::from_millis(u64::from(config.idle_timeout_ms));
        let (replies_tx, replies_rx) = mpsc::channel(MAX_IN_FLIGHT);
        Vehicle {
            api,
            session,
            socket,
            core: GatewayCore::new(CoreConfig {
                max_clients: usize::from(config.max_clients),
                idle_timeout: idle,
            }),
            allow: config.allow.clone(),
            lease_ttl: idle.max(TTL_RANGE.0) + LEASE_SLACK,
            lease: None,
            in_flight: Arc::new(()),
            replies_tx,
            replies_rx,
            stats,
        }
    }

    fn now(&self) -> Duration {
        self.session.scheduler().now()
    }

    async fn run(mut self, shutdown: CancellationToken) {
        let mut events = self.session.subscribe();
        let mut status = self.session.status();
        // A closed watch answers at once, every time: its branch goes when it closes.
        let mut status_open = true;
        let mut tick = tokio::time::interval(IDLE_TICK);
        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        let mut buf = [0u8; 64];
        loop {
            tokio::select! {
                _ = shutdown.cancelled() => break,
                r = self.socket.recv_from(&mut buf) => match r {
                    Ok((n, from)) => {
                        let bytes = buf.get(..n).unwrap_or(&[]).to_vec();
                        self.datagram(from, &bytes).await;
                    }
                    // ICMP errors from a client that went away show up here on some systems.
                    Err(e) => tracing::debug!(cf = %self.session.name(), %e, "gateway: recv"),
                },
                Some((from, kind, r)) = self.replies_rx.recv() => self.replied(from, kind, r),
                e = events.recv() => match e {
                    Ok(e) => self.event(e),
                    Err(RecvError::Lagged(n)) => {
                        self.stats.events_lagged.fetch_add(n, Ordering::Relaxed);
                    }
                    Err(RecvError::Closed) => break,
                },
                r = status.changed(), if status_open => match r {
                    Ok(()) => self.follow_status(),
                    Err(_) => status_open = false,
                },
                _ = tick.tick() => self.idle().await,
            }
        }
        match self.lease.take() {
            Some(Held::Client(id)) => self.end_lease(&id).await,
            Some(Held::Radiod { id, .. }) => self.end_radiods(&id),
            None => {}
        }
        let s = &self.stats;
        let n = |c: &AtomicU64| c.load(Ordering::Relaxed);
        tracing::info!(cf = %self.session.name(), datagrams_in = n(&s.datagrams_in),
            not_allowed = n(&s.not_allowed), rejected = self.core.rejected,
            refused = n(&s.refused), params_refused = n(&s.params_refused),
            requests_dropped = n(&s.requests_dropped),
            request_failures = n(&s.request_failures), sent = n(&s.sent),
            sent_dropped = n(&s.sent_dropped), events_lagged = n(&s.events_lagged),
            orphan_log_data = self.core.orphan_log_data, "gateway: stopped");
    }

    fn send(&self, to: SocketAddr, packet: &[u8]) {
        match self.socket.try_send_to(packet, to) {
            Ok(_) => {
                self.stats.sent.fetch_add(1, Ordering::Relaxed);
            }
            Err(_) => {
                self.stats.sent_dropped.fetch_add(1, Ordering::Relaxed);
            }
        }
    }

    /// Tell `to` on its console port, at most once per `NOTICE_INTERVAL`.
    fn notice(&mut self, to: SocketAddr, text: &str) {
        if !self.core.take_notice(self.now(), to) {
            return;
        }
        for p in console_packets(&format!("radiod gateway: {text}")) {
            self.send(to, &p);
        }
    }

    async fn datagram(&mut self, from: SocketAddr, bytes: &[u8]) {
        self.stats.datagrams_in.fetch_add(1, Ordering::Relaxed);
        if !self.allow.is_empty() && !self.allow.contains(&from.ip()) {
            self.stats.not_allowed.fetch_add(1, Ordering::Relaxed);
            return;
        }
        let now = self.now();
        let report = self.session.init_report();
        let uplink = match self
            .core
            .handle_datagram(now, from, bytes, report.as_deref())
        {
            Ok(u) => u,
            Err(Rejected::TooManyClients(n)) => {
                self.stats.rejected.fetch_add(1, Ordering::Relaxed);
                // Not a client, so not rate-limited by the core: a console line per datagram
                // would answer a flood with a flood; only the counter moves.
                tracing::debug!(cf = %self.session.name(), %from, n, "gateway: client refused");
                return;
            }
        };
        if self.core.driver() == Some(from) {
            self.renew();
        }
        self.act(from, uplink).await;
    }

    async fn act(&mut self, from: SocketAddr, uplink: Uplink) {
        match uplink {
            Uplink::Reply(_) | Uplink::Request { .. } => self.forward(from, uplink),
            Uplink::Reset { deletes, reply } => {
                for d in deletes {
                    self.forward(from, d);
                }
                self.send(from, &reply);
            }
            Uplink::Send(p) => self.send_only(&p),
            Uplink::Control { packet, lease } => self.control(from, &packet, lease).await,
            Uplink::EmergencyStop => {
                tracing::warn!(cf = %self.session.name(), %from, "gateway: emergency stop");
                self.session.emergency_stop();
            }
            Uplink::Refused(r) => {
                self.stats.refused.fetch_add(1, Ordering::Relaxed);
                self.notice(from, &r.message());
            }
            Uplink::ParamRefused { then, name } => {
                self.stats.params_refused.fetch_add(1, Ordering::Relaxed);
                tracing::info!(cf = %self.session.name(), %from, %name, "gateway: a write of a param radiod owns refused");
                self.notice(from, &format!("{name} is radiod's own: not written"));
                self.forward(from, *then);
            }
            Uplink::Ignored => {}
        }
    }

    /// The plain half of [`Self::act`]: a reply the gateway answers itself, or a request it
    /// passes to the vehicle. Nothing else is forwarded (a reset's deletes and a refused
    /// param write's follow-up are one of these two by construction).
    fn forward(&mut self, from: SocketAddr, uplink: Uplink) {
        match uplink {
            Uplink::Reply(p) => self.send(from, &p),
            Uplink::Request {
                packet,
                expect,
                kind,
            } => self.request(from, &packet, expect, kind),
            _ => {}
        }
    }

    fn send_only(&self, packet: &[u8]) {
        if let Err(e) = self
            .session
            .scheduler()
            .send_only(self.session.id(), packet)
        {
            tracing::debug!(cf = %self.session.name(), %e, "gateway: not sent");
        }
    }

    fn request(
        &mut self,
        from: SocketAddr,
        packet: &[u8],
        expect: super::core::Expect,
        kind: ReplyKind,
    ) {
        // Each task holds a clone; the count of clones is the count in flight.
        if Arc::strong_count(&self.in_flight) > MAX_IN_FLIGHT {
            self.stats.requests_dropped.fetch_add(1, Ordering::Relaxed);
            self.core.handle_request_failed(from, kind);
            return;
        }
        let Some(&h) = packet.first() else { return };
        let header = crtp::Header::from_byte(h);
        let matcher = ReplyMatcher::Prefix {
            port: header.port,
            channel: header.channel,
            prefix: expect,
        };
        let scheduler = self.session.scheduler().clone();
        let id = self.session.id();
        let packet = packet.to_vec();
        let tx = self.replies_tx.clone();
        let token = Arc::clone(&self.in_flight);
        tokio::spawn(async move {
            let r = scheduler.request(id, &packet, matcher, REQUEST).await;
            // The channel has a slot for every task in flight.
            let _ = tx.send((from, kind, r)).await;
            drop(token);
        });
    }

    fn replied(
        &mut self,
        from: SocketAddr,
        kind: ReplyKind,
        r: Result<crtp::safelink::Frame, RequestError>,
    ) {
        match r {
            Ok(reply) => {
                let p = self.core.handle_reply(from, kind, &reply);
                self.send(from, &p);
            }
            Err(e) => {
                self.stats.request_failures.fetch_add(1, Ordering::Relaxed);
                tracing::debug!(cf = %self.session.name(), %from, %e, "gateway: request failed");
                self.core.handle_request_failed(from, kind);
            }
        }
    }

    /// Keep the driver's lease alive while it is heard; a lease that ended meanwhile
    /// (preempted, expired) leaves nobody driving.
    fn renew(&mut self) {
        let Some(Held::Client(id)) = &self.lease else {
            self.core.lease_lost();
            return;
        };
        if self.api.leases.renew(id).is_err() {
            tracing::info!(cf = %self.session.name(), "gateway: the client's lease has ended");
            self.lease = None;
            self.core.lease_lost();
        }
    }

    async fn control(&mut self, from: SocketAddr, packet: &[u8], need: LeaseNeed) {
        // A take-over the status watch has not shown yet: radiod's before anything is sent.
        self.follow_status();
        if need == LeaseNeed::Acquire {
            let name = self.session.name().to_owned();
            let info = match self.api.leases.acquire(
                vec![name.clone()],
                format!("gateway udp client {from}"),
                self.lease_ttl,
                None,
                false,
            ) {
                Ok((info, _)) => info,
                Err(status) => {
                    self.stats.refused.fetch_add(1, Ordering::Relaxed);
                    self.notice(from, &format!("not flown: {}", status.message()));
                    return;
                }
            };
            // The session puts the vehicle in the state a stock-commander flight needs (the
            // thrust controller on) and follows the flight; it refuses while radiod flies it.
            if let Err(e) = self.session.pilot_begin().await {
                let _ = self.api.leases.end(
                    &info.lease_id,
                    radiod_api::v1::LeaseEndReason::Released,
                    None,
                );
                self.stats.refused.fetch_add(1, Ordering::Relaxed);
                self.notice(from, &format!("not flown: {e}"));
                return;
            }
            tracing::info!(cf = %name, %from, packet = ?packet, "gateway: lease taken for a client");
            self.lease = Some(Held::Client(info.lease_id));
            self.core.lease_taken(from);
        } else if self.core.driver() != Some(from) {
            // Its lease ended in `renew` just now (ask again next packet), or radiod took the
            // flight over in `follow_status`.
            self.stats.refused.fetch_add(1, Ordering::Relaxed);
            let text = match &self.lease {
                Some(Held::Radiod { why, .. }) => format!(
                    "not flown: radiod took this flight over ({why}) and holds the lease until \
                     it is down"
                ),
                _ => "not flown: the lease ended".to_owned(),
            };
            self.notice(from, &text);
            return;
        } else if !self.session.status().borrow().piloted {
            // The pilot's control ended without a flight to take over (on the ground, or
            // after the link was lost): the client's lease ends.
            self.stats.refused.fetch_add(1, Ordering::Relaxed);
            self.notice(from, "not flown: radiod took this flight over");
            if let Some(Held::Client(id)) = self.lease.take() {
                let _ = self
                    .api
                    .leases
                    .end(&id, radiod_api::v1::LeaseEndReason::Released, None);
            }
            self.core.lease_lost();
            return;
        }
        let height_m = self.session.status().borrow().pose.map_or(0.0, |p| -p.z);
        if let Some(intent) = super::core::pilot_intent(packet, height_m) {
            if let Err(e) = self.session.pilot_intent(intent).await {
                tracing::debug!(cf = %self.session.name(), %e, "gateway: intent not taken");
            }
        }
        self.send_only(packet);
    }

    async fn idle(&mut self) {
        let now = self.now();
        for gone in self.core.poll_idle(now) {
            tracing::info!(cf = %self.session.name(), addr = %gone.addr, "gateway: client gone");
            for d in gone.deletes {
                if let Uplink::Request {
                    packet,
                    expect,
                    kind,
                } = d
                {
                    self.request(gone.addr, &packet, expect, kind);
                }
            }
            if gone.was_driver {
                if let Some(Held::Client(id)) = self.lease.clone() {
                    self.lease = None;
                    self.end_client_lease(&id).await;
                }
            }
        }
        if let Some(Held::Radiod { id, .. }) = &self.lease {
            if self.api.leases.renew(id).is_err() {
                // Ended elsewhere (the Crazyflie was removed): nothing left to hold.
                self.lease = None;
            }
        }
        self.follow_status();
        self.stats
            .rejected
            .store(self.core.rejected, Ordering::Relaxed);
        self.stats
            .orphan_log_data
            .store(self.core.orphan_log_data, Ordering::Relaxed);
        self.stats
            .clients
            .store(self.core.clients().count() as u64, Ordering::Relaxed);
    }

    /// The driver went quiet: in the air its lease becomes radiod's first (so that nobody
    /// takes the vehicle between the end and radiod's take-over), then the session applies the
    /// client's end action (`pilot_end`: radiod lands or holds it); on the ground it simply
    /// ends.
    async fn end_client_lease(&mut self, id: &str) {
        let (piloted, state) = {
            let s = self.session.status();
            let s = s.borrow();
            (s.piloted, s.state)
        };
        if !(piloted && state.is_airborne()) {
            self.end_lease(id).await;
            return;
        }
        let end_action = self.api.leases.info(id).map(|(i, _)| i.end_action);
        let landing = end_action != Some(radiod_api::v1::LeaseEndAction::Hold as i32);
        let why = TakeOver::LeaseEnded.to_string();
        let holder = radiod_holder(landing, &why);
        // An error: the lease ended meanwhile (preempted, expired), and whoever ended it
        // applied its end.
        let Ok(action) = self.api.leases.hand_to_radiod(id, holder, self.lease_ttl) else {
            return;
        };
        tracing::warn!(cf = %self.session.name(), "gateway: the driver went quiet in the air; radiod takes the flight over");
        self.lease = Some(Held::Radiod {
            id: id.to_owned(),
            why,
        });
        let end = match action {
            EndAction::Hold => LeaseEnd::Hold,
            EndAction::Land => LeaseEnd::Land,
        };
        if let Err(e) = self.session.end_lease(end).await {
            tracing::warn!(cf = %self.session.name(), %e, "gateway: the lease's end action failed");
        }
        self.follow_status();
    }

    /// Follow the session's status: a flight radiod took over (a guard, positions gone stale,
    /// the firmware's fallback, a stop of radiod) turns the driver's lease into radiod's; once
    /// the vehicle is down or held radiod's lease ends, with no action.
    fn follow_status(&mut self) {
        let (piloted, taken_over, state) = {
            let s = self.session.status();
            let s = s.borrow();
            (s.piloted, s.taken_over, s.state)
        };
        // Called on every status change: most of them change nothing here.
        let due = match &self.lease {
            Some(Held::Client(_)) => !piloted && taken_over.is_some(),
            Some(Held::Radiod { .. }) => !piloted && taken_over.is_none(),
            None => false,
        };
        if !due {
            return;
        }
        match self.lease.clone() {
            Some(Held::Client(id)) if !piloted => {
                let Some(why) = taken_over else { return };
                let why = why.to_string();
                let holder = radiod_holder(state == SessionState::Landing, &why);
                match self.api.leases.hand_to_radiod(&id, holder, self.lease_ttl) {
                    Ok(_) => {
                        tracing::warn!(cf = %self.session.name(), %why, "gateway: radiod took the client's flight over; it holds the lease until the Crazyflie is down");
                        if let Some(d) = self.core.driver() {
                            self.notice(
                                d,
                                &format!(
                                    "radiod took this flight over ({why}) and holds the lease \
                                     until it is down"
                                ),
                            );
                        }
                        self.lease = Some(Held::Radiod { id, why });
                    }
                    Err(_) => self.lease = None,
                }
                self.core.lease_lost();
            }
            Some(Held::Radiod { id, .. }) if !piloted && taken_over.is_none() => {
                tracing::info!(cf = %self.session.name(), ?state, "gateway: the flight radiod took over is down or held; its lease ends");
                self.end_radiods(&id);
                self.lease = None;
            }
            _ => {}
        }
    }

    /// radiod's own lease ends: no end action (radiod flew the vehicle down or holds it).
    fn end_radiods(&self, id: &str) {
        let _ = self
            .api
            .leases
            .end(id, radiod_api::v1::LeaseEndReason::Released, None);
    }

    /// The driver went quiet or the gateway stops: its lease ends (RELEASED) with its end
    /// action, which the session applies to the flight it follows (`fleet::core` `pilot.rs`:
    /// in the air radiod takes it over and lands or holds it; on the ground the thrust
    /// controller goes back off).
    async fn end_lease(&mut self, id: &str) {
        let Ok(ended) = self
            .api
            .leases
            .end(id, radiod_api::v1::LeaseEndReason::Released, None)
        else {
            return;
        };
        self.api.apply_end(&ended).await;
    }

    fn event(&mut self, e: CfEvent) {
        match e {
            CfEvent::LogRaw {
                block_id,
                timestamp_ms,
                data,
                ..
            } => {
                if let Some((to, p)) = self.core.handle_log_data(block_id, timestamp_ms, &data) {
                    self.send(to, &p);
                }
            }
            CfEvent::Console { line, .. } => {
                let packets = console_packets(&line);
                let clients: Vec<SocketAddr> = self.core.clients().collect();
                for to in clients {
                    for p in &packets {
                        self.send(to, p);
                    }
                }
            }
            // The result of a high-level command: only the driver sends those (another
            // client's are refused), so it goes to the driver alone.
            CfEvent::HighLevelReply { packet, .. } => {
                if let Some(to) = self.core.driver() {
                    self.send(to, &packet);
                }
            }
            CfEvent::Log { .. } | CfEvent::Computation { .. } => {}
        }
    }
}
