//! Control leases (lease.proto): at most one client commands a given Crazyflie.
//!
//! [`Leases`] is the table: acquire (all-or-nothing, or preempt), renew, release, expiry, and
//! the check every commanding call makes ([`Leases::check`]). When a lease ends, one operation
//! goes to the session of every Crazyflie it covered ([`Api::apply_end`]): the session core
//! stops the motion the lease drove where it has got to and, for any reason but a preemption,
//! applies the end action (hold or land) to an airborne vehicle. No task is spawned for it. [`LeaseService`] is the gRPC face, with the KeepAlive stream that ends the lease as
//! soon as the client goes away.
//!
//! # radiod's own leases
//! When radiod takes a gateway client's flight over in the air, the gateway turns that
//! client's lease into radiod's own ([`Leases::hand_to_radiod`], one step under the table's
//! lock, so no client gets the vehicle in between) and holds it until the vehicle is down or
//! held (`docs/gateway.md`). Such a lease cannot be taken or preempted: an acquire that names
//! its Crazyflie is refused with why. Its end applies no action (radiod is flying the vehicle
//! itself).
//!
//! # Leases on other hosts' Crazyflies
//! Under federation a lease on another host's Crazyflie lives in that host's table only: the
//! calls are forwarded to it (`federation::forward`), and a KeepAlive through this host is a
//! RenewLease per heartbeat there and a ReleaseLease when the stream ends
//! ([`forward_keep_alive`]).
//!
//! # Bounds
//! At most [`MAX_LEASES`] leases in force (RESOURCE_EXHAUSTED beyond); ended leases are kept
//! for [`ENDED_KEPT`] so that a late Release or KeepAlive learns why, then forgotten. Expiry is
//! checked every [`EXPIRY_TICK`].

use std::collections::{BTreeMap, VecDeque};
use std::hash::{BuildHasher, Hasher};
use std::sync::{Arc, Mutex, PoisonError};
use std::time::{Duration, SystemTime};

use radiod_api::v1 as pb;
use radiod_api::v1::lease_server::Lease;
use tokio::time::Instant;
use tokio_stream::StreamExt;
use tonic::{Request, Response, Status, Streaming};

use super::convert::resolve;
use super::fleet::{duration, timestamp};
use super::stream::{self, DropOldestStream};
use super::Api;
use crate::federation::forward::{self, Method};
use crate::fleet::LeaseEnd;

pub const MAX_LEASES: usize = 256;
pub const ENDED_KEPT: usize = 64;
pub const EXPIRY_TICK: Duration = Duration::from_millis(100);
pub const DEFAULT_TTL: Duration = Duration::from_secs(5);
pub const TTL_RANGE: (Duration, Duration) = (Duration::from_secs(1), Duration::from_secs(60));

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EndAction {
    Hold,
    Land,
}

#[derive(Debug, Clone)]
struct Entry {
    id: String,
    holder: String,
    names: Vec<String>,
    ttl: Duration,
    expires: Instant,
    acquired: SystemTime,
    end_action: EndAction,
    end_reason: Option<pb::LeaseEndReason>,
    /// radiod holds it for itself after a take-over (module docs).
    radiod: bool,
}

#[derive(Debug, Default)]
struct Table {
    active: BTreeMap<String, Entry>,
    /// Crazyflie → lease id.
    owner: BTreeMap<String, String>,
    ended: VecDeque<Entry>,
    counter: u64,
}

/// The lease table (module docs). Cheap to clone.
#[derive(Debug, Clone)]
pub struct Leases {
    table: Arc<Mutex<Table>>,
    default_end: EndAction,
    keys: std::collections::hash_map::RandomState,
}

impl Default for Leases {
    fn default() -> Self {
        Leases::new(EndAction::Land)
    }
}

fn wall_of(i: Instant) -> SystemTime {
    let now = Instant::now();
    if i >= now {
        SystemTime::now() + (i - now)
    } else {
        SystemTime::now() - (now - i)
    }
}

impl Entry {
    fn info(&self, with_id: bool) -> pb::LeaseInfo {
        pb::LeaseInfo {
            lease_id: if with_id {
                self.id.clone()
            } else {
                String::new()
            },
            holder: self.holder.clone(),
            names: self.names.clone(),
            ttl: Some(duration(self.ttl)),
            expire_time: Some(timestamp(wall_of(self.expires))),
            end_action: match self.end_action {
                EndAction::Hold => pb::LeaseEndAction::Hold,
                EndAction::Land => pb::LeaseEndAction::Land,
            } as i32,
            acquire_time: Some(timestamp(self.acquired)),
            end_reason: self.end_reason.map_or(0, |r| r as i32),
            host: String::new(),
        }
    }
}

/// A lease that ended and what must be done about it.
#[derive(Debug, Clone)]
pub struct Ended {
    pub names: Vec<String>,
    pub action: Option<EndAction>,
    pub info: pb::LeaseInfo,
}

impl Leases {
    pub fn new(default_end: EndAction) -> Leases {
        Leases {
            table: Arc::default(),
            default_end,
            keys: std::collections::hash_map::RandomState::new(),
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Table> {
        self.table.lock().unwrap_or_else(PoisonError::into_inner)
    }

    fn new_id(&self, t: &mut Table) -> String {
        t.counter += 1;
        // Two keyed SipHashes of a counter: 128 unguessable bits (the keys come from the OS).
        let mut a = self.keys.build_hasher();
        a.write_u64(t.counter);
        let mut b = self.keys.build_hasher();
        b.write_u64(!t.counter);
        b.write_u64(a.finish());
        format!("lease-{:016x}{:016x}", a.finish(), b.finish())
    }

    /// Who holds `name`, or "".
    pub fn holder(&self, name: &str) -> String {
        let t = self.lock();
        t.owner
            .get(name)
            .and_then(|id| t.active.get(id))
            .map(|e| e.holder.clone())
            .unwrap_or_default()
    }

    /// The check of every commanding call: `lease_id` must be in force and cover `names`.
    pub fn check(&self, lease_id: &str, names: &[String]) -> Result<(), Status> {
        if lease_id.is_empty() {
            return Err(Status::permission_denied(
                "this call needs a lease_id: acquire a lease on the Crazyflies first \
                 (Lease.AcquireLease)",
            ));
        }
        let t = self.lock();
        let Some(e) = t.active.get(lease_id) else {
            let why = t
                .ended
                .iter()
                .find(|e| e.id == lease_id)
                .map_or("unknown", |_| "ended");
            return Err(Status::permission_denied(format!(
                "lease {lease_id} is {why}"
            )));
        };
        if e.expires <= Instant::now() {
            return Err(Status::permission_denied(format!(
                "lease {lease_id} has expired"
            )));
        }
        let missing: Vec<&String> = names.iter().filter(|n| !e.names.contains(n)).collect();
        if missing.is_empty() {
            Ok(())
        } else {
            Err(Status::permission_denied(format!(
                "lease {lease_id} does not cover {missing:?}"
            )))
        }
    }

    /// Take `names` for `holder`. All or nothing; with `preempt`, other leases on them end.
    pub fn acquire(
        &self,
        names: Vec<String>,
        holder: String,
        ttl: Duration,
        end_action: Option<EndAction>,
        preempt: bool,
    ) -> Result<(pb::LeaseInfo, Vec<Ended>), Status> {
        let mut t = self.lock();
        if t.active.len() >= MAX_LEASES {
            return Err(Status::resource_exhausted(format!(
                "{MAX_LEASES} leases are in force already"
            )));
        }
        let mut others: Vec<String> = names
            .iter()
            .filter_map(|n| t.owner.get(n).cloned())
            .collect();
        others.sort();
        others.dedup();
        let mut ended = Vec::new();
        let radiods: Vec<String> = others
            .iter()
            .filter_map(|id| t.active.get(id))
            .filter(|e| e.radiod)
            .map(|e| format!("{} is held by {:?}", e.names.join(","), e.holder))
            .collect();
        if !radiods.is_empty() {
            return Err(Status::failed_precondition(format!(
                "{}: radiod took over a gateway client's flight and keeps the lease until the \
                 Crazyflie is down (or held); it cannot be taken or preempted meanwhile",
                radiods.join("; ")
            )));
        }
        if !others.is_empty() {
            if !preempt {
                let who: Vec<String> = others
                    .iter()
                    .filter_map(|id| t.active.get(id))
                    .map(|e| format!("{:?} holds {}", e.holder, e.names.join(",")))
                    .collect();
                return Err(Status::failed_precondition(format!(
                    "already leased: {} (wait for it to end, or preempt)",
                    who.join("; ")
                )));
            }
            for id in others {
                if let Some(e) = Self::end_locked(&mut t, &id, pb::LeaseEndReason::Preempted) {
                    ended.push(Ended {
                        names: e.names.clone(),
                        action: None,
                        info: e.info(false),
                    });
                }
            }
        }
        let id = self.new_id(&mut t);
        let e = Entry {
            id: id.clone(),
            holder,
            names: names.clone(),
            ttl,
            expires: Instant::now() + ttl,
            acquired: SystemTime::now(),
            end_action: end_action.unwrap_or(self.default_end),
            end_reason: None,
            radiod: false,
        };
        for n in &names {
            t.owner.insert(n.clone(), id.clone());
        }
        let info = e.info(true);
        t.active.insert(id, e);
        Ok((info, ended))
    }

    /// radiod takes over the flight `lease_id` covers (module docs): the lease becomes
    /// radiod's, under `holder`, for `ttl` from now (the holder renews it), in one step so
    /// that no client can take the vehicle in between. Returns the end action the former
    /// holder's lease had. PERMISSION_DENIED when it is not in force any more.
    pub fn hand_to_radiod(
        &self,
        lease_id: &str,
        holder: String,
        ttl: Duration,
    ) -> Result<EndAction, Status> {
        let mut t = self.lock();
        let now = Instant::now();
        match t.active.get_mut(lease_id) {
            Some(e) if e.expires > now => {
                let action = e.end_action;
                e.holder = holder;
                e.radiod = true;
                e.ttl = ttl;
                e.expires = now + ttl;
                Ok(action)
            }
            _ => Err(Status::permission_denied(format!(
                "lease {lease_id} is not in force"
            ))),
        }
    }

    pub fn renew(&self, lease_id: &str) -> Result<pb::LeaseInfo, Status> {
        let mut t = self.lock();
        let now = Instant::now();
        match t.active.get_mut(lease_id) {
            Some(e) if e.expires > now => {
                e.expires = now + e.ttl;
                Ok(e.info(true))
            }
            Some(_) => Err(Status::permission_denied(format!(
                "lease {lease_id} has expired"
            ))),
            None => Err(Status::permission_denied(format!(
                "lease {lease_id} is unknown or has ended"
            ))),
        }
    }

    fn end_locked(t: &mut Table, id: &str, reason: pb::LeaseEndReason) -> Option<Entry> {
        let mut e = t.active.remove(id)?;
        e.end_reason = Some(reason);
        for n in &e.names {
            if t.owner.get(n).is_some_and(|o| o == id) {
                t.owner.remove(n);
            }
        }
        t.ended.push_back(e.clone());
        while t.ended.len() > ENDED_KEPT {
            t.ended.pop_front();
        }
        Some(e)
    }

    /// End `lease_id` (idempotent for an ended lease; NOT_FOUND for one never issued).
    pub fn end(
        &self,
        lease_id: &str,
        reason: pb::LeaseEndReason,
        action: Option<EndAction>,
    ) -> Result<Ended, Status> {
        let mut t = self.lock();
        if let Some(e) = Self::end_locked(&mut t, lease_id, reason) {
            let action = (reason != pb::LeaseEndReason::Preempted && !e.radiod)
                .then_some(action.unwrap_or(e.end_action));
            return Ok(Ended {
                names: e.names.clone(),
                action,
                info: e.info(false),
            });
        }
        match t.ended.iter().find(|e| e.id == lease_id) {
            Some(e) => Ok(Ended {
                names: e.names.clone(),
                action: None,
                info: e.info(false),
            }),
            None => Err(Status::not_found(format!(
                "no lease {lease_id} was ever issued"
            ))),
        }
    }

    /// The lease's current info, and whether it has ended.
    pub fn info(&self, lease_id: &str) -> Option<(pb::LeaseInfo, bool)> {
        let t = self.lock();
        if let Some(e) = t.active.get(lease_id) {
            return Some((e.info(true), false));
        }
        t.ended
            .iter()
            .find(|e| e.id == lease_id)
            .map(|e| (e.info(false), true))
    }

    /// Leases past their expiry end now (reason EXPIRED).
    pub fn expire(&self) -> Vec<Ended> {
        let now = Instant::now();
        let mut t = self.lock();
        let due: Vec<String> = t
            .active
            .values()
            .filter(|e| e.expires <= now)
            .map(|e| e.id.clone())
            .collect();
        due.iter()
            .filter_map(|id| Self::end_locked(&mut t, id, pb::LeaseEndReason::Expired))
            .map(|e| Ended {
                names: e.names.clone(),
                action: (!e.radiod).then_some(e.end_action),
                info: e.info(false),
            })
            .collect()
    }

    /// A Crazyflie left the fleet: drop it from its lease; a lease left empty ends.
    pub fn forget(&self, name: &str) {
        let mut t = self.lock();
        let Some(id) = t.owner.remove(name) else {
            return;
        };
        let empty = t.active.get_mut(&id).is_some_and(|e| {
            e.names.retain(|n| n != name);
            e.names.is_empty()
        });
        if empty {
            Self::end_locked(&mut t, &id, pb::LeaseEndReason::CfRemoved);
        }
    }

    pub fn list(&self) -> Vec<pb::LeaseInfo> {
        let t = self.lock();
        let mut v: Vec<&Entry> = t.active.values().collect();
        v.sort_by_key(|e| e.acquired);
        v.into_iter().map(|e| e.info(false)).collect()
    }
}

impl Api {
    /// Who holds `name`'s lease, or "".
    pub fn lease_holder(&self, name: &str) -> String {
        self.leases.holder(name)
    }

    /// The lease check of every commanding call.
    pub fn check_lease(&self, lease_id: &str, names: &[String]) -> Result<(), Status> {
        self.leases.check(lease_id, names)
    }

    /// A Crazyflie was removed.
    pub fn forget_cf(&self, name: &str) {
        self.leases.forget(name);
    }

    /// Apply an ended lease's action to the Crazyflies it covered (module docs): one
    /// operation per session, whose core stops the motion the lease drove where it has got to,
    /// then holds or lands an airborne vehicle. A preempted lease (no action) only stops it.
    pub async fn apply_end(&self, ended: &Ended) {
        let end = match ended.action {
            None => LeaseEnd::Stop,
            Some(EndAction::Hold) => LeaseEnd::Hold,
            Some(EndAction::Land) => LeaseEnd::Land,
        };
        for n in &ended.names {
            let Ok(h) = self.daemon.session(n) else {
                continue;
            };
            match h.end_lease(end).await {
                Ok(()) => tracing::info!(cf = %n, ?end, "lease ended"),
                Err(e) => tracing::warn!(cf = %n, %e, ?end, "lease end action failed"),
            }
        }
    }

    /// The expiry task: ends overdue leases and applies their end actions.
    pub fn spawn_expiry(&self) -> tokio::task::JoinHandle<()> {
        let api = self.clone();
        tokio::spawn(async move {
            let mut tick = tokio::time::interval(EXPIRY_TICK);
            tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
            let token = api.daemon.shutdown_token().clone();
            loop {
                tokio::select! {
                    () = token.cancelled() => return,
                    _ = tick.tick() => {}
                }
                for e in api.leases.expire() {
                    tracing::warn!(names = ?e.names, holder = %e.info.holder, "lease expired");
                    api.apply_end(&e).await;
                }
            }
        })
    }
}

fn end_action(v: i32) -> Result<Option<EndAction>, Status> {
    match pb::LeaseEndAction::try_from(v) {
        Ok(pb::LeaseEndAction::Unspecified) => Ok(None),
        Ok(pb::LeaseEndAction::Hold) => Ok(Some(EndAction::Hold)),
        Ok(pb::LeaseEndAction::Land) => Ok(Some(EndAction::Land)),
        Err(_) => Err(Status::invalid_argument(format!(
            "end_action {v} is unknown"
        ))),
    }
}

/// A KeepAlive for a lease another host issued through this one: each heartbeat is a
/// RenewLease forwarded to the owner, the stream's end (half-close, break, client gone) a
/// ReleaseLease. When this host goes away instead, the owner's lease expires by its TTL.
async fn forward_keep_alive(
    f: crate::federation::Federation,
    owner: String,
    id: String,
    mut input: Streaming<pb::KeepAliveRequest>,
) -> Result<DropOldestStream<pb::KeepAliveResponse>, Status> {
    let renew = pb::RenewLeaseRequest {
        lease_id: id.clone(),
    };
    let first: pb::RenewLeaseResponse = f.forward(&owner, Method::RenewLease, &renew).await?;
    let (tx, rx) = stream::channel(16, stamp_keepalive);
    tx.send(pb::KeepAliveResponse {
        lease: first.lease,
        ended: false,
        dropped: 0,
    });
    tokio::spawn(async move {
        let release = pb::ReleaseLeaseRequest {
            lease_id: id.clone(),
            end_action: pb::LeaseEndAction::Unspecified as i32,
        };
        let mut poll = tokio::time::interval(EXPIRY_TICK);
        loop {
            tokio::select! {
                m = input.next() => {
                    match m {
                        Some(Ok(hb)) => {
                            if !hb.lease_id.is_empty() && hb.lease_id != id {
                                tx.fail(Status::invalid_argument("a heartbeat named another lease"));
                                return;
                            }
                            match f.forward::<_, pb::RenewLeaseResponse>(&owner, Method::RenewLease, &renew).await {
                                Ok(r) => {
                                    tx.send(pb::KeepAliveResponse { lease: r.lease, ended: false, dropped: 0 });
                                }
                                Err(e) => {
                                    tx.fail(e);
                                    return;
                                }
                            }
                        }
                        None | Some(Err(_)) => {
                            if let Some(r) = release_forwarded(&f, &owner, &release).await {
                                tx.send(pb::KeepAliveResponse { lease: r.lease, ended: true, dropped: 0 });
                            }
                            tx.close();
                            return;
                        }
                    }
                }
                _ = poll.tick() => {
                    if tx.is_cancelled() {
                        release_forwarded(&f, &owner, &release).await;
                        return;
                    }
                }
            }
        }
    });
    Ok(rx)
}

/// Releases a forwarded lease on its owner at the end of a KeepAlive stream; when the owner
/// cannot be reached, says so and leaves the lease to expire there by its TTL.
async fn release_forwarded(
    f: &crate::federation::Federation,
    owner: &str,
    release: &pb::ReleaseLeaseRequest,
) -> Option<pb::ReleaseLeaseResponse> {
    match f.forward(owner, Method::ReleaseLease, release).await {
        Ok(r) => Some(r),
        Err(e) => {
            tracing::warn!(%owner, "cannot release a forwarded lease (it expires by its TTL): {e}");
            None
        }
    }
}

/// `radiod.v1.Lease`.
#[derive(Debug, Clone)]
pub struct LeaseService {
    api: Api,
}

impl LeaseService {
    pub fn new(api: Api) -> LeaseService {
        LeaseService { api }
    }
}

fn stamp_keepalive(m: &mut pb::KeepAliveResponse, d: u64) {
    m.dropped = d;
}

#[tonic::async_trait]
impl Lease for LeaseService {
    async fn acquire_lease(
        &self,
        request: Request<pb::AcquireLeaseRequest>,
    ) -> Result<Response<pb::AcquireLeaseResponse>, Status> {
        let given = forward::target_names(request.get_ref().target.as_ref());
        if let Some((f, owner)) = forward::destination(&self.api, &request, &given)? {
            let r: pb::AcquireLeaseResponse = f
                .forward(&owner, Method::AcquireLease, request.get_ref())
                .await?;
            if let Some(l) = &r.lease {
                f.forwarding().remember(&l.lease_id, &owner);
            }
            return Ok(Response::new(r));
        }
        let r = request.into_inner();
        let names = resolve(&self.api, r.target.as_ref(), false)?;
        self.api.check_unclaimed(&names)?;
        let ttl = match r.ttl {
            None => DEFAULT_TTL,
            Some(d) => {
                let d = super::convert::duration(&d, "ttl")?;
                if d < TTL_RANGE.0 || d > TTL_RANGE.1 {
                    return Err(Status::invalid_argument(format!(
                        "ttl {d:?} is outside 1-60 s"
                    )));
                }
                d
            }
        };
        if r.holder.is_empty() || r.holder.chars().count() > 128 {
            return Err(Status::invalid_argument(
                "holder: describe the client in 1 to 128 characters",
            ));
        }
        let action = end_action(r.end_action)?;
        let (info, preempted) = self
            .api
            .leases
            .acquire(names, r.holder, ttl, action, r.preempt)?;
        for p in preempted {
            tracing::warn!(names = ?p.names, holder = %p.info.holder, "lease preempted");
            // What the old holder started stops where it is; the new holder takes over.
            self.api.apply_end(&p).await;
        }
        Ok(Response::new(pb::AcquireLeaseResponse {
            lease: Some(info),
        }))
    }

    async fn renew_lease(
        &self,
        request: Request<pb::RenewLeaseRequest>,
    ) -> Result<Response<pb::RenewLeaseResponse>, Status> {
        if let Some((f, owner)) =
            forward::lease_destination(&self.api, &request, &request.get_ref().lease_id)
        {
            let r = f
                .forward(&owner, Method::RenewLease, request.get_ref())
                .await?;
            return Ok(Response::new(r));
        }
        let info = self.api.leases.renew(&request.get_ref().lease_id)?;
        Ok(Response::new(pb::RenewLeaseResponse { lease: Some(info) }))
    }

    type KeepAliveStream = DropOldestStream<pb::KeepAliveResponse>;

    async fn keep_alive(
        &self,
        request: Request<Streaming<pb::KeepAliveRequest>>,
    ) -> Result<Response<Self::KeepAliveStream>, Status> {
        // Counted first: a full server starts nothing (docs/api.md, "Limits").
        let permit = self.api.streams.acquire(request.remote_addr())?;
        let mut input = request.into_inner();
        let first = input
            .next()
            .await
            .ok_or_else(|| Status::invalid_argument("the stream closed before a heartbeat"))??;
        if first.lease_id.is_empty() {
            return Err(Status::invalid_argument(
                "the first heartbeat must carry lease_id",
            ));
        }
        let id = first.lease_id;
        // A KeepAlive is never forwarded to a host (the owner gets Renew and Release), so no
        // request here carries `Forwarded`.
        if let Some((f, owner)) = forward::lease_destination(&self.api, &Request::new(()), &id) {
            return forward_keep_alive(f, owner, id, input)
                .await
                .map(|rx| Response::new(rx.holding(permit)));
        }
        let info = self.api.leases.renew(&id)?;
        let (tx, rx) = stream::channel(16, stamp_keepalive);
        tx.send(pb::KeepAliveResponse {
            lease: Some(info),
            ended: false,
            dropped: 0,
        });
        let api = self.api.clone();
        tokio::spawn(async move {
            let mut poll = tokio::time::interval(EXPIRY_TICK);
            loop {
                tokio::select! {
                    m = input.next() => {
                        let reason = match m {
                            Some(Ok(hb)) => {
                                if !hb.lease_id.is_empty() && hb.lease_id != id {
                                    tx.fail(Status::invalid_argument(
                                        "a heartbeat named another lease",
                                    ));
                                    return;
                                }
                                match api.leases.renew(&id) {
                                    Ok(info) => {
                                        tx.send(pb::KeepAliveResponse {
                                            lease: Some(info),
                                            ended: false,
                                            dropped: 0,
                                        });
                                        continue;
                                    }
                                    Err(e) => {
                                        tx.fail(e);
                                        return;
                                    }
                                }
                            }
                            None => pb::LeaseEndReason::Released,
                            Some(Err(_)) => pb::LeaseEndReason::StreamBroken,
                        };
                        if let Ok(e) = api.leases.end(&id, reason, None) {
                            api.apply_end(&e).await;
                            tx.send(pb::KeepAliveResponse {
                                lease: Some(e.info),
                                ended: true,
                                dropped: 0,
                            });
                        }
                        tx.close();
                        return;
                    }
                    _ = poll.tick() => {
                        if tx.is_cancelled() {
                            // The client dropped the response stream: it is gone.
                            if let Ok(e) = api.leases.end(&id, pb::LeaseEndReason::StreamBroken, None) {
                                api.apply_end(&e).await;
                            }
                            return;
                        }
                        if let Some((info, true)) = api.leases.info(&id) {
                            // Ended elsewhere (expired, preempted, released).
                            tx.send(pb::KeepAliveResponse {
                                lease: Some(info),
                                ended: true,
                                dropped: 0,
                            });
                            tx.close();
                            return;
                        }
                    }
                }
            }
        });
        Ok(Response::new(rx.holding(permit)))
    }

    async fn release_lease(
        &self,
        request: Request<pb::ReleaseLeaseRequest>,
    ) -> Result<Response<pb::ReleaseLeaseResponse>, Status> {
        if let Some((f, owner)) =
            forward::lease_destination(&self.api, &request, &request.get_ref().lease_id)
        {
            let r = f
                .forward(&owner, Method::ReleaseLease, request.get_ref())
                .await?;
            return Ok(Response::new(r));
        }
        let r = request.into_inner();
        let action = end_action(r.end_action)?;
        let e = self
            .api
            .leases
            .end(&r.lease_id, pb::LeaseEndReason::Released, action)?;
        self.api.apply_end(&e).await;
        Ok(Response::new(pb::ReleaseLeaseResponse {
            lease: Some(e.info),
        }))
    }

    async fn list_leases(
        &self,
        request: Request<pb::ListLeasesRequest>,
    ) -> Result<Response<pb::ListLeasesResponse>, Status> {
        let mut leases = self.api.leases.list();
        let Some(f) = self.api.federation.get() else {
            return Ok(Response::new(pb::ListLeasesResponse {
                leases,
                unreachable_hosts: Vec::new(),
            }));
        };
        for l in &mut leases {
            l.host = f.host().to_owned();
        }
        // Asked by another host: this host's own table only (it asks the others itself).
        if request.extensions().get::<forward::Forwarded>().is_some() {
            return Ok(Response::new(pb::ListLeasesResponse {
                leases,
                unreachable_hosts: Vec::new(),
            }));
        }
        let (others, lab) = forward::lab_leases(f, request.get_ref()).await;
        leases.extend(others);
        // Oldest first across hosts (each host's wall clock).
        leases.sort_by_key(|l| l.acquire_time.map(|t| (t.seconds, t.nanos)));
        Ok(Response::new(pb::ListLeasesResponse {
            leases,
            unreachable_hosts: lab,
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn names(n: &str) -> Vec<String> {
        vec![n.to_owned()]
    }

    /// Issue 16: a gateway client's lease handed to radiod after a take-over can be neither
    /// taken nor preempted, says why, applies no end action when it ends, and frees the
    /// Crazyflie when it does.
    #[test]
    fn radiods_take_over_lease_is_nobodys_else_until_it_ends() {
        let leases = Leases::default();
        let ttl = Duration::from_secs(5);
        let (client, _) = leases
            .acquire(
                names("cf1"),
                "gateway udp client 127.0.0.1:5000".into(),
                ttl,
                None,
                false,
            )
            .unwrap();
        let holder = "radiod: landing after gateway take-over (battery low)".to_owned();
        let action = leases
            .hand_to_radiod(&client.lease_id, holder.clone(), ttl)
            .unwrap();
        assert_eq!(
            action,
            EndAction::Land,
            "the client's end action, for its caller"
        );
        assert_eq!(leases.holder("cf1"), holder);
        for preempt in [false, true] {
            let e = leases
                .acquire(names("cf1"), "grpc".into(), ttl, None, preempt)
                .unwrap_err();
            assert_eq!(e.code(), tonic::Code::FailedPrecondition);
            assert!(e.message().contains("radiod took over"), "{}", e.message());
            assert!(e.message().contains(&holder), "{}", e.message());
        }
        // Others are untouched.
        assert!(leases
            .acquire(names("cf2"), "grpc".into(), ttl, None, false)
            .is_ok());
        let ended = leases
            .end(&client.lease_id, pb::LeaseEndReason::Released, None)
            .unwrap();
        assert_eq!(ended.action, None, "radiod is flying it: no end action");
        assert_eq!(leases.holder("cf1"), "");
        assert!(leases
            .acquire(names("cf1"), "grpc".into(), ttl, None, false)
            .is_ok());
        // A lease no longer in force is not handed over.
        assert_eq!(
            leases
                .hand_to_radiod(&client.lease_id, holder, ttl)
                .unwrap_err()
                .code(),
            tonic::Code::PermissionDenied
        );
    }

    #[test]
    fn radiods_lease_expires_without_an_end_action() {
        let leases = Leases::default();
        let ttl = Duration::from_millis(1);
        let (l, _) = leases
            .acquire(
                names("cf1"),
                "client".into(),
                Duration::from_secs(5),
                None,
                false,
            )
            .unwrap();
        leases
            .hand_to_radiod(&l.lease_id, "radiod".into(), ttl)
            .unwrap();
        std::thread::sleep(Duration::from_millis(5));
        let ended = leases.expire();
        assert_eq!(ended.len(), 1);
        assert_eq!(ended[0].action, None);
    }
}
