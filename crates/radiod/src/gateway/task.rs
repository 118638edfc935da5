//! The gateway's tokio side: one UDP socket and one task per Crazyflie around a
//! [`GatewayCore`].
//!
//! ```text
//!  cflib ──datagram──▶ socket ─▶ core.handle_datagram ─▶ reply at once (TOCs, ping, RESET)
//!                                      ├─ request ─▶ a small task: SchedulerHandle::request
//!                                      │                └─ reply ─▶ bounded mpsc ─▶ core ─▶ cflib
//!                                      ├─ control ─▶ lease check/renew ─▶ SchedulerHandle::send_only
//!                                      └─ estop ───▶ SessionHandle::emergency_stop
//!  session events (log data, console) ─▶ core ─▶ the client that owns the block / every client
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
use crate::fleet::{CfEvent, SessionHandle};
use crate::scheduler::{ReplyMatcher, RequestError, RequestOptions};
use crate::server::lease::TTL_RANGE;
use crate::server::Api;

/// Requests to the vehicle in flight at once per Crazyflie (module docs).
pub const MAX_IN_FLIGHT: usize = 32;
/// How often idle clients are looked for.
const IDLE_TICK: Duration = Duration::from_millis(100);
/// The patience of a request for a client: as a parameter request's.
const REQUEST: RequestOptions = crate::server::params::PARAM_REQUEST;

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

/// One Crazyflie's counters.
#[derive(Debug, Default)]
pub struct GatewayStats {
    pub datagrams_in: AtomicU64,
    pub not_allowed: AtomicU64,
    pub rejected: AtomicU64,
    pub refused: AtomicU64,
    pub requests_dropped: AtomicU64,
    pub request_failures: AtomicU64,
    pub sent: AtomicU64,
    pub sent_dropped: AtomicU64,
    pub events_lagged: AtomicU64,
}

/// One served Crazyflie.
#[derive(Debug, Clone)]
pub struct GatewayPort {
    pub cf: String,
    pub addr: SocketAddr,
    pub stats: Arc<GatewayStats>,
}

/// The running gateway: its ports, in config order.
#[derive(Debug, Clone, Default)]
pub struct Gateway {
    pub ports: Vec<GatewayPort>,
}

impl Gateway {
    /// The port of `cf`, if it is served.
    pub fn port_of(&self, cf: &str) -> Option<SocketAddr> {
        self.ports.iter().find(|p| p.cf == cf).map(|p| p.addr)
    }
}

/// Bind every Crazyflie's port and start its task (nothing when `[gateway]` is off).
pub async fn start(
    api: &Api,
    config: &GatewayConfig,
    shutdown: &CancellationToken,
) -> Result<Gateway, GatewayError> {
    if !config.enabled {
        return Ok(Gateway::default());
    }
    let daemon_config = Arc::clone(api.daemon.config());
    let mut bound = Vec::new();
    for (i, cf) in daemon_config.crazyflies.iter().enumerate() {
        let port = config.port_of(i).ok_or_else(|| GatewayError::NoPort {
            cf: cf.name.clone(),
        })?;
        let addr = SocketAddr::new(config.bind, port);
        let socket = UdpSocket::bind(addr)
            .await
            .map_err(|source| GatewayError::Bind {
                cf: cf.name.clone(),
                addr,
                source,
            })?;
        let addr = socket.local_addr().unwrap_or(addr);
        bound.push((cf.name.clone(), addr, socket));
    }
    let mut gateway = Gateway::default();
    for (cf, addr, socket) in bound {
        let Ok(session) = api.daemon.session(&cf) else {
            tracing::warn!(%cf, "gateway: no session (removed?); its port is not served");
            continue;
        };
        let stats = Arc::new(GatewayStats::default());
        let vehicle = Vehicle::new(api.clone(), config, session, socket, Arc::clone(&stats));
        tokio::spawn(vehicle.run(shutdown.child_token()));
        tracing::info!(%cf, %addr, "gateway: serving udp://{addr}");
        gateway.ports.push(GatewayPort { cf, addr, stats });
    }
    Ok(gateway)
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
    /// The lease taken for the driver, if one drives.
    lease: Option<String>,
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
            lease_ttl: idle.clamp(TTL_RANGE.0, TTL_RANGE.1),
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
                _ = tick.tick() => self.idle().await,
            }
        }
        if let Some(id) = self.lease.take() {
            self.end_lease(&id).await;
        }
        let s = &self.stats;
        let n = |c: &AtomicU64| c.load(Ordering::Relaxed);
        tracing::info!(cf = %self.session.name(), datagrams_in = n(&s.datagrams_in),
            not_allowed = n(&s.not_allowed), rejected = self.core.rejected,
            refused = n(&s.refused), requests_dropped = n(&s.requests_dropped),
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
            Uplink::Reply(p) => self.send(from, &p),
            Uplink::Request {
                packet,
                expect,
                kind,
            } => self.request(from, &packet, expect, kind),
            Uplink::Reset { deletes, reply } => {
                for d in deletes {
                    if let Uplink::Request {
                        packet,
                        expect,
                        kind,
                    } = d
                    {
                        self.request(from, &packet, expect, kind);
                    }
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
            Uplink::Ignored => {}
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
        let Some(id) = &self.lease else {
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
            self.lease = Some(info.lease_id);
            self.core.lease_taken(from);
        } else if self.core.driver() != Some(from) {
            // Its lease ended in `renew` just now: ask again next packet.
            self.stats.refused.fetch_add(1, Ordering::Relaxed);
            self.notice(from, "not flown: the lease ended");
            return;
        } else if !self.session.status().borrow().piloted {
            // radiod took the flight over (a guard, a stop, the firmware's fallback): the
            // client's packets would fight its landing.
            self.stats.refused.fetch_add(1, Ordering::Relaxed);
            self.notice(from, "not flown: radiod took this flight over");
            if let Some(id) = self.lease.take() {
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
                if let Some(id) = self.lease.take() {
                    self.end_lease(&id).await;
                }
            }
        }
        self.stats
            .rejected
            .store(self.core.rejected, Ordering::Relaxed);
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
            CfEvent::Log { .. } | CfEvent::Computation { .. } => {}
        }
    }
}
