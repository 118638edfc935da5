//! Commands for another host's Crazyflies, forwarded to the host that flies them
//! (`docs/federation.md`, "Commands and leases across hosts").
//!
//! ```text
//!  client ─gRPC─▶ host A ─ Zenoh query radiod/<lab>/cmd/C/Flight/Takeoff (TakeoffRequest) ─▶ host C
//!                   ◀──────────── reply: TakeoffResponse, or error reply: ForwardError ─────┘
//! ```
//!
//! A command whose named Crazyflies are all another single host's goes to that host (its
//! owner) as a query whose payload is the gRPC request; the owner runs it through its own
//! gRPC service, lease checks included, as if its own client had sent it, and answers with the
//! response or the status. A request an owner serves is marked [`Forwarded`], so it is served
//! there or refused, never forwarded on. Leases therefore live only in the owner's table; this
//! host remembers which owner issued the lease ids it passed on ([`Forwarding::remember`]) so
//! that Renew, Release and KeepAlive for them go there too.
//!
//! What is forwarded: [`Method`], the unary RPCs on named Crazyflies (a setpoint stream goes
//! to its owner through `federation::stream`; server streams are refused by the services,
//! naming the owner). A target that names Crazyflies of several hosts is refused
//! (FAILED_PRECONDITION, saying which host flies which); a group or `all` target means this
//! host's own Crazyflies, as before. `ListLeases` is asked of every live host
//! ([`lab_leases`]), each query under the same bounds as any forwarded call.
//!
//! # Bounds
//! - Each forwarded call waits at most [`COMMAND_QUERY_TIMEOUT`] for its answer, then fails
//!   UNAVAILABLE naming the owner; a call to a host the view shows vanished fails at once.
//! - At most [`MAX_FORWARDED_PER_HOST`] calls in flight to one owner; one more is
//!   RESOURCE_EXHAUSTED at once, naming the owner (nothing waits in a queue).
//! - An owner serves at most [`MAX_SERVED`] forwarded calls at a time; one more is answered
//!   RESOURCE_EXHAUSTED at once.
//! - At most [`LEASES_REMEMBERED`] forwarded lease ids are remembered; beyond, the oldest is
//!   forgotten (its Renew or Release through this host is then NOT_FOUND / PERMISSION_DENIED
//!   as for any unknown lease; on the owner it still expires by its TTL).

// The refusals are the gRPC API's own `Status`, returned by value as everywhere in `server`.
#![allow(clippy::result_large_err)]

use std::collections::{BTreeMap, VecDeque};
use std::sync::{Arc, Mutex, PoisonError};
use std::time::Duration;

use radiod_api::v1 as pb;
use tokio::sync::{OwnedSemaphorePermit, Semaphore};
use tonic::{Request, Status};

use super::Federation;
use crate::server::Api;

/// How long a forwarded call waits for the owner's answer.
pub const COMMAND_QUERY_TIMEOUT: Duration = Duration::from_secs(2);
/// Forwarded calls in flight to one owner, at most.
pub const MAX_FORWARDED_PER_HOST: usize = 16;
/// Forwarded calls an owner serves at a time, at most.
pub const MAX_SERVED: usize = 32;
/// Forwarded lease ids remembered, at most (as many as one host's lease table holds).
pub const LEASES_REMEMBERED: usize = crate::server::lease::MAX_LEASES;

/// One table of the forwarded methods: the enum, [`Method::ALL`] and each key's path.
macro_rules! methods {
    ($($m:ident => $path:literal,)*) => {
        /// The gRPC methods a host forwards to the owner (and an owner serves for other hosts):
        /// the unary ones that act on or read named Crazyflies (`docs/federation.md`, "What
        /// goes to the owner"), and `ListLeases`, which a host asks every other host for.
        #[derive(Debug, Clone, Copy, PartialEq, Eq)]
        pub enum Method {
            $($m,)*
        }

        impl Method {
            pub const ALL: &'static [Method] = &[$(Method::$m,)*];

            /// `Service/Method`, the last two chunks of its key.
            pub fn path(self) -> &'static str {
                match self {
                    $(Method::$m => $path,)*
                }
            }
        }
    };
}

methods! {
    AcquireLease => "Lease/AcquireLease",
    RenewLease => "Lease/RenewLease",
    ReleaseLease => "Lease/ReleaseLease",
    ListLeases => "Lease/ListLeases",
    Arm => "Flight/Arm",
    Takeoff => "Flight/Takeoff",
    Land => "Flight/Land",
    GoTo => "Flight/GoTo",
    SetLocalFrame => "Flight/SetLocalFrame",
    GetParamToc => "Params/GetParamToc",
    GetParam => "Params/GetParam",
    SetParam => "Params/SetParam",
    SetParams => "Params/SetParams",
    GetController => "Controller/GetController",
    SetPidGains => "Controller/SetPidGains",
    SetSgsfGains => "Controller/SetSgsfGains",
    SelectController => "Controller/SelectController",
    SetThrustController => "Controller/SetThrustController",
    GetComputation => "Computation/GetComputation",
    SetComputationEnabled => "Computation/SetComputationEnabled",
    SetComputationRate => "Computation/SetComputationRate",
    SetComputationParams => "Computation/SetComputationParams",
    SetComputationEncoding => "Computation/SetComputationEncoding",
    SetBiasEstimation => "Computation/SetBiasEstimation",
    GetLogToc => "Log/GetLogToc",
    ReconnectCf => "Fleet/ReconnectCf",
}

impl Method {
    pub fn parse(path: &str) -> Option<Method> {
        Method::ALL.iter().copied().find(|m| m.path() == path)
    }
}

/// In a request's extensions: another host forwarded it here (it is never forwarded on).
#[derive(Debug, Clone)]
pub struct Forwarded {
    /// The host that forwarded it.
    pub from: String,
}

/// This host's forwarding state: the bounds and the lease ids it passed on.
#[derive(Debug)]
pub struct Forwarding {
    outgoing: Mutex<BTreeMap<String, Arc<Semaphore>>>,
    served: Arc<Semaphore>,
    leases: Mutex<LeaseRoutes>,
}

#[derive(Debug, Default)]
struct LeaseRoutes {
    owner: BTreeMap<String, String>,
    order: VecDeque<String>,
}

impl Default for Forwarding {
    fn default() -> Forwarding {
        Forwarding {
            outgoing: Mutex::default(),
            served: Arc::new(Semaphore::new(MAX_SERVED)),
            leases: Mutex::default(),
        }
    }
}

impl Forwarding {
    /// A slot for one more call to `owner`, or RESOURCE_EXHAUSTED.
    pub fn permit(&self, owner: &str) -> Result<OwnedSemaphorePermit, Status> {
        let sem = self
            .outgoing
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .entry(owner.to_owned())
            .or_insert_with(|| Arc::new(Semaphore::new(MAX_FORWARDED_PER_HOST)))
            .clone();
        sem.try_acquire_owned().map_err(|_| {
            Status::resource_exhausted(format!(
                "{MAX_FORWARDED_PER_HOST} commands are already on their way to radiod host \
                 {owner:?}: try again when they are answered"
            ))
        })
    }

    /// A slot to serve one more forwarded call, or RESOURCE_EXHAUSTED.
    pub fn serve_permit(&self) -> Result<OwnedSemaphorePermit, Status> {
        self.served.clone().try_acquire_owned().map_err(|_| {
            Status::resource_exhausted(format!(
                "this host is already serving {MAX_SERVED} forwarded commands"
            ))
        })
    }

    /// `lease_id` was issued by `owner` through this host.
    pub fn remember(&self, lease_id: &str, owner: &str) {
        let mut l = self.leases.lock().unwrap_or_else(PoisonError::into_inner);
        if l.owner
            .insert(lease_id.to_owned(), owner.to_owned())
            .is_none()
        {
            l.order.push_back(lease_id.to_owned());
        }
        while l.order.len() > LEASES_REMEMBERED {
            if let Some(old) = l.order.pop_front() {
                l.owner.remove(&old);
            }
        }
    }

    /// The host that issued `lease_id`, if it went through this host.
    pub fn lease_owner(&self, lease_id: &str) -> Option<String> {
        self.leases
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .owner
            .get(lease_id)
            .cloned()
    }
}

/// The names of a target by the host that flies them: `None` is here (this host's, and
/// names no host flies, which this host's own checks refuse), each in the target's order
/// without repeats; here first, then the other hosts by name.
pub fn parts(
    local: &[String],
    owner_of: impl Fn(&str) -> Option<String>,
    names: &[String],
) -> BTreeMap<Option<String>, Vec<String>> {
    let mut by_host: BTreeMap<Option<String>, Vec<String>> = BTreeMap::new();
    for n in names {
        let to = if local.contains(n) { None } else { owner_of(n) };
        let part = by_host.entry(to).or_default();
        if !part.contains(n) {
            part.push(n.clone());
        }
    }
    by_host
}

/// Where a command naming `names` goes: `None` is here (every name is here, or unknown
/// anywhere, which this host's own checks refuse), `Some(owner)` when every one is `owner`'s.
/// Names of several hosts are FAILED_PRECONDITION (a lease covers one host's vehicles; the
/// commands that can be split go through [`forwarded_split`] instead).
pub fn route(
    local: &[String],
    owner_of: impl Fn(&str) -> Option<String>,
    names: &[String],
) -> Result<Option<String>, Status> {
    let by_host = parts(local, owner_of, names);
    match by_host.len() {
        0 => Ok(None),
        1 => Ok(by_host.into_keys().next().flatten()),
        _ => {
            let parts: Vec<String> = by_host
                .iter()
                .map(|(h, ns)| {
                    let h = h.as_deref().unwrap_or("this host");
                    format!("{h}: {}", ns.join(", "))
                })
                .collect();
            Err(Status::failed_precondition(format!(
                "the target names Crazyflies of several radiod hosts ({}): a lease covers one \
                 host's vehicles; acquire one per host (a command naming several hosts' \
                 vehicles takes them all in its lease_id, comma-separated)",
                parts.join("; ")
            )))
        }
    }
}

/// The names a target gives (only a `names` target names any; a group or `all` is this
/// host's own).
pub fn target_names(target: Option<&pb::Target>) -> Vec<String> {
    match target.and_then(|t| t.selector.as_ref()) {
        Some(pb::target::Selector::Names(n)) => n.names.clone(),
        _ => Vec::new(),
    }
}

/// The federation and owner a request naming `names` is forwarded to; `None` when it is
/// served here (no federation, forwarded here already, or [`route`] says here).
pub fn destination<T>(
    api: &Api,
    request: &Request<T>,
    names: &[String],
) -> Result<Option<(Federation, String)>, Status> {
    if request.extensions().get::<Forwarded>().is_some() {
        return Ok(None);
    }
    let Some(f) = api.federation.get() else {
        return Ok(None);
    };
    let local = api.daemon.fleet().names();
    let owner = {
        let view = f.view();
        route(&local, |n| view.owner(n), names)?
    };
    Ok(owner.map(|o| (f.clone(), o)))
}

/// The federation and owner of a lease id this host does not hold but passed on.
pub fn lease_destination<T>(
    api: &Api,
    request: &Request<T>,
    lease_id: &str,
) -> Option<(Federation, String)> {
    if lease_id.is_empty()
        || request.extensions().get::<Forwarded>().is_some()
        || api.leases.info(lease_id).is_some()
    {
        return None;
    }
    let f = api.federation.get()?;
    let owner = f.forwarding().lease_owner(lease_id)?;
    Some((f.clone(), owner))
}

/// [`destination`], and when it is another host, the call forwarded there.
pub async fn forwarded<Q, R>(
    api: &Api,
    request: &Request<Q>,
    names: &[String],
    method: Method,
) -> Result<Option<R>, Status>
where
    Q: prost::Message,
    R: prost::Message + Default,
{
    match destination(api, request, names)? {
        Some((f, owner)) => f.forward(&owner, method, request.get_ref()).await.map(Some),
        None => Ok(None),
    }
}

/// [`forwarded`] for a request that names one Crazyflie (its `cf` field).
pub async fn forwarded_cf<Q, R>(
    api: &Api,
    request: &Request<Q>,
    cf: &str,
    method: Method,
) -> Result<Option<R>, Status>
where
    Q: prost::Message,
    R: prost::Message + Default,
{
    forwarded(api, request, &[cf.to_owned()], method).await
}

/// The guard a forwarded gRPC method opens with: when the request is another host's to serve,
/// the method returns the owner's answer (or its status) from here. `cf` reads the Crazyflie
/// from the request's `cf` field ([`forwarded_cf`]), `target` from its `target`, split by
/// owner when it names several hosts' vehicles ([`forwarded_split`]); the last word names the
/// [`Method`].
///
/// ```ignore
/// forward_or_return!(self.api, request, cf, GetParam);
/// ```
macro_rules! forward_or_return {
    ($api:expr, $request:ident, cf, $method:ident) => {
        if let Some(r) = $crate::federation::forward::forwarded_cf(
            &$api,
            &$request,
            &$request.get_ref().cf,
            $crate::federation::forward::Method::$method,
        )
        .await?
        {
            return Ok(::tonic::Response::new(r));
        }
    };
    ($api:expr, $request:ident, target, $method:ident) => {
        if let Some(r) = $crate::federation::forward::forwarded_split(
            &$api,
            &$request,
            $crate::federation::forward::Method::$method,
        )
        .await?
        {
            return Ok(::tonic::Response::new(r));
        }
    };
}
pub(crate) use forward_or_return;

/// A command whose target may name several hosts' vehicles: it is split into one request per
/// host, each naming that host's part, with the lease of that host ([`Split::part`]).
pub trait Split: prost::Message + Default + Clone {
    fn target_names(&self) -> Vec<String>;
    fn lease_id(&self) -> &str;
    /// This request for `names` only, under `lease_id`.
    fn part(&self, names: Vec<String>, lease_id: String) -> Self;
}

/// The answer of a split command: the names it acted on.
pub trait Names: prost::Message + Default {
    fn names(&self) -> &[String];
    fn from_names(names: Vec<String>) -> Self;
}

macro_rules! split {
    ($($q:ident => $r:ident,)*) => {
        $(
            impl Split for pb::$q {
                fn target_names(&self) -> Vec<String> {
                    target_names(self.target.as_ref())
                }
                fn lease_id(&self) -> &str {
                    &self.lease_id
                }
                fn part(&self, names: Vec<String>, lease_id: String) -> Self {
                    pb::$q {
                        target: Some(pb::Target {
                            selector: Some(pb::target::Selector::Names(pb::CfNames { names })),
                        }),
                        lease_id,
                        ..self.clone()
                    }
                }
            }
            impl Names for pb::$r {
                fn names(&self) -> &[String] {
                    &self.names
                }
                fn from_names(names: Vec<String>) -> Self {
                    pb::$r { names }
                }
            }
        )*
    };
}

split! {
    ArmRequest => ArmResponse,
    TakeoffRequest => TakeoffResponse,
    LandRequest => LandResponse,
    SetLocalFrameRequest => SetLocalFrameResponse,
    SetPidGainsRequest => SetPidGainsResponse,
    SetSgsfGainsRequest => SetSgsfGainsResponse,
    SelectControllerRequest => SelectControllerResponse,
    SetThrustControllerRequest => SetThrustControllerResponse,
    SetComputationEnabledRequest => SetComputationEnabledResponse,
    SetComputationRateRequest => SetComputationRateResponse,
    SetComputationEncodingRequest => SetComputationEncodingResponse,
    SetBiasEstimationRequest => SetBiasEstimationResponse,
    SetParamsRequest => SetParamsResponse,
}

/// The lease a part for `host` (`None`: here) is sent with. One lease id goes to every part
/// as it is (each owner checks it against its own table). A comma-separated list gives each
/// part the listed id its host issued: here, one in this host's table (`is_local`); another
/// host, one this host passed on from it (`issued_by`). A part none of the listed ids is
/// known for gets the one id known for no host, or else the whole list (its owner then
/// refuses it, naming the lease).
pub fn lease_for(
    lease_id: &str,
    host: Option<&str>,
    is_local: impl Fn(&str) -> bool,
    issued_by: impl Fn(&str) -> Option<String>,
) -> String {
    let ids: Vec<&str> = lease_id
        .split(',')
        .map(str::trim)
        .filter(|i| !i.is_empty())
        .collect();
    if ids.len() <= 1 {
        return ids.first().map_or_else(String::new, |i| (*i).to_owned());
    }
    let whose = |id: &str| {
        if is_local(id) {
            Some(None)
        } else {
            issued_by(id).map(Some)
        }
    };
    let want = Some(host.map(str::to_owned));
    if let Some(id) = ids.iter().find(|id| whose(id) == want) {
        return (*id).to_owned();
    }
    let unknown: Vec<&str> = ids.iter().copied().filter(|i| whose(i).is_none()).collect();
    match unknown.as_slice() {
        [one] => (*one).to_owned(),
        _ => lease_id.to_owned(),
    }
}

/// One part of a split command: its host (`None`: here), the names it gave, and the names
/// the host acted on or its status.
pub type PartOutcome = (Option<String>, Vec<String>, Result<Vec<String>, Status>);

/// How a split command went, from each part's outcome. Every part done: the names acted on,
/// this host's first. Any part failed: that status (the first failed part's code), its
/// message saying per host what was done and what failed, so that a client never takes a
/// refusal for "nothing happened" nor a success for "everything happened". Nothing done is
/// undone: a part that was done stays done (a vehicle that took off flies, under its lease).
pub fn split_outcome(results: Vec<PartOutcome>, what: &str) -> Result<Vec<String>, Status> {
    let host = |h: &Option<String>| {
        h.as_deref()
            .map_or_else(|| "this host".to_owned(), |h| format!("radiod host {h:?}"))
    };
    let mut done = Vec::new();
    let mut done_parts = Vec::new();
    let mut failed = Vec::new();
    let mut code = None;
    for (h, names, r) in results {
        match r {
            Ok(n) => {
                done_parts.push(format!("{} ({})", n.join(", "), host(&h)));
                done.extend(n);
            }
            Err(s) => {
                code.get_or_insert(s.code());
                failed.push(format!(
                    "{} ({}): {}",
                    names.join(", "),
                    host(&h),
                    s.message()
                ));
            }
        }
    }
    match code {
        None => Ok(done),
        Some(code) => {
            let done = if done_parts.is_empty() {
                "none".to_owned()
            } else {
                done_parts.join("; ")
            };
            Err(Status::new(
                code,
                format!(
                    "{what} split across radiod hosts, failed in part: done for {done}; \
                     failed for {}",
                    failed.join("; ")
                ),
            ))
        }
    }
}

/// The guard of a command with a `target`: [`forwarded`] when it names one host's vehicles;
/// when it names several hosts', one request per host (here through this host's own service,
/// elsewhere forwarded to each owner under [`COMMAND_QUERY_TIMEOUT`] and
/// [`MAX_FORWARDED_PER_HOST`]), all at once, answered per [`split_outcome`].
pub async fn forwarded_split<Q, R>(
    api: &Api,
    request: &Request<Q>,
    method: Method,
) -> Result<Option<R>, Status>
where
    Q: Split,
    R: Names,
{
    let names = request.get_ref().target_names();
    let f = match (
        request.extensions().get::<Forwarded>(),
        api.federation.get(),
    ) {
        (None, Some(f)) => f,
        _ => return Ok(None),
    };
    let by_host = {
        let local = api.daemon.fleet().names();
        let view = f.view();
        parts(&local, |n| view.owner(n), &names)
    };
    if by_host.len() <= 1 {
        return forwarded(api, request, &names, method).await;
    }
    let q = request.get_ref();
    let asks = by_host.into_iter().map(|(host, names)| {
        let lease = lease_for(
            q.lease_id(),
            host.as_deref(),
            |id| api.leases.info(id).is_some(),
            |id| f.forwarding().lease_owner(id),
        );
        let part = q.part(names.clone(), lease);
        async move {
            let r: Result<R, Status> = match &host {
                Some(owner) => f.forward(owner, method, &part).await,
                None => serve_here(api, f.host(), method, &part).await,
            };
            (host, names, r.map(|r| r.names().to_vec()))
        }
    });
    let results = futures_util::future::join_all(asks).await;
    split_outcome(results, method.path()).map(|n| Some(R::from_names(n)))
}

/// This host's part of a split command, through its own service as a forwarded request (so
/// never forwarded on).
#[cfg(feature = "federation")]
async fn serve_here<Q, R>(api: &Api, me: &str, method: Method, part: &Q) -> Result<R, Status>
where
    Q: prost::Message,
    R: prost::Message + Default,
{
    let bytes = zenoh_side::serve(api, method, me, &part.encode_to_vec()).await?;
    R::decode(&*bytes).map_err(|e| Status::internal(format!("{}: {e}", method.path())))
}

/// Without Zenoh no other host flies anything: never called.
#[cfg(not(feature = "federation"))]
async fn serve_here<Q, R>(_: &Api, _: &str, _: Method, _: &Q) -> Result<R, Status>
where
    Q: prost::Message,
    R: prost::Message + Default,
{
    Err(Status::unavailable(
        "this radiod was built without federation: nothing is split",
    ))
}

/// Every other host's leases, asked of each live host at once ([`Method::ListLeases`], each
/// waiting at most [`COMMAND_QUERY_TIMEOUT`]), each marked with its host; and the hosts whose
/// leases are missing (no answer in time, a refusal, or vanished from the view), sorted.
pub async fn lab_leases(
    f: &Federation,
    request: &pb::ListLeasesRequest,
) -> (Vec<pb::LeaseInfo>, Vec<String>) {
    let hosts = f.view().hosts();
    let mut missing: Vec<String> = hosts
        .iter()
        .filter(|h| !h.alive)
        .map(|h| h.name.clone())
        .collect();
    let asks = hosts.iter().filter(|h| h.alive).map(|h| async move {
        let r = f
            .forward::<_, pb::ListLeasesResponse>(&h.name, Method::ListLeases, request)
            .await;
        (h.name.clone(), r)
    });
    let mut leases = Vec::new();
    for (host, answer) in futures_util::future::join_all(asks).await {
        match answer {
            Ok(r) => leases.extend(r.leases.into_iter().map(|mut l| {
                l.host.clone_from(&host);
                l
            })),
            Err(e) => {
                tracing::warn!(%host, "federation: no lease list from this host: {}", e.message());
                missing.push(host);
            }
        }
    }
    missing.sort();
    (leases, missing)
}

/// The status a forwarded call's error reply carries, naming the host that gave it.
pub fn status_of(e: &pb::ForwardError, owner: &str) -> Status {
    let host = if e.host.is_empty() { owner } else { &e.host };
    Status::new(
        tonic::Code::from(e.code),
        format!("radiod host {host:?}: {}", e.message),
    )
}

/// The status in an error reply's payload from `owner`: its `ForwardError`, or UNKNOWN with
/// the bytes as text when they are none.
pub fn status_of_reply(bytes: &[u8], owner: &str) -> Status {
    use prost::Message;
    match pb::ForwardError::decode(bytes) {
        Ok(fe) => status_of(&fe, owner),
        Err(_) => Status::unknown(format!(
            "radiod host {owner:?}: {}",
            String::from_utf8_lossy(bytes)
        )),
    }
}

/// `status`, given by this host (`host`), as the `ForwardError` its error reply carries.
pub fn forward_error(status: &Status, host: &str) -> pb::ForwardError {
    pb::ForwardError {
        code: status.code() as i32,
        message: status.message().to_owned(),
        host: host.to_owned(),
    }
}

impl Federation {
    pub fn forwarding(&self) -> &Forwarding {
        &self.shared.forward
    }

    /// UNAVAILABLE when the view shows `owner` vanished.
    fn check_alive(&self, owner: &str) -> Result<(), Status> {
        let alive = self
            .view()
            .hosts()
            .iter()
            .any(|h| h.name == owner && h.alive);
        if alive {
            Ok(())
        } else {
            Err(Status::unavailable(format!(
                "radiod host {owner:?}, which flies this Crazyflie, is unreachable (vanished \
                 from the federation); its vehicles are in their firmware's hands"
            )))
        }
    }
}

#[cfg(not(feature = "federation"))]
impl Federation {
    /// Without Zenoh nothing is forwarded.
    pub async fn forward<Q, R>(
        &self,
        owner: &str,
        _method: Method,
        _request: &Q,
    ) -> Result<R, Status>
    where
        Q: prost::Message,
        R: prost::Message + Default,
    {
        self.check_alive(owner)?;
        Err(Status::unavailable(
            "this radiod was built without federation: nothing is forwarded",
        ))
    }
}

#[cfg(feature = "federation")]
mod zenoh_side {
    use prost::Message;
    use radiod_api::v1::computation_server::Computation;
    use radiod_api::v1::controller_server::Controller;
    use radiod_api::v1::fleet_server::Fleet;
    use radiod_api::v1::flight_server::Flight;
    use radiod_api::v1::lease_server::Lease;
    use radiod_api::v1::log_server::Log;
    use radiod_api::v1::params_server::Params;
    use tonic::{Request, Status};
    use zenoh::qos::Priority;
    use zenoh::query::{ConsolidationMode, Query, QueryTarget, Queryable};
    use zenoh::sample::Locality;

    use super::{forward_error, status_of_reply, Forwarded, Method, COMMAND_QUERY_TIMEOUT};
    use crate::federation::{Federation, FederationError};
    use crate::server::computation::ComputationService;
    use crate::server::controller::ControllerService;
    use crate::server::fleet::FleetService;
    use crate::server::flight::FlightService;
    use crate::server::lease::LeaseService;
    use crate::server::log::LogService;
    use crate::server::params::ParamsService;
    use crate::server::Api;

    /// The first reply of `owner`'s queryable to `selector` with `payload`: UNAVAILABLE when
    /// the query cannot be sent, or when no answer comes within [`COMMAND_QUERY_TIMEOUT`]
    /// (`what` names the call in the message).
    pub(crate) async fn ask_owner(
        session: &zenoh::Session,
        selector: String,
        payload: Vec<u8>,
        owner: &str,
        what: &str,
    ) -> Result<zenoh::query::Reply, Status> {
        let replies = session
            .get(selector)
            .payload(payload)
            .target(QueryTarget::BestMatching)
            .consolidation(ConsolidationMode::None)
            .allowed_destination(Locality::Remote)
            .priority(Priority::InteractiveHigh)
            .timeout(COMMAND_QUERY_TIMEOUT)
            .await
            .map_err(|e| Status::unavailable(format!("cannot send to {owner:?}: {e}")))?;
        // The channel closes at Zenoh's timeout; ours is a backstop a little after it.
        match tokio::time::timeout(
            COMMAND_QUERY_TIMEOUT + COMMAND_QUERY_TIMEOUT / 4,
            replies.recv_async(),
        )
        .await
        {
            Ok(Ok(reply)) => Ok(reply),
            _ => Err(Status::unavailable(format!(
                "radiod host {owner:?}, which flies this Crazyflie, did not answer {what} \
                 within {COMMAND_QUERY_TIMEOUT:?}: unreachable"
            ))),
        }
    }

    impl Federation {
        /// `request` sent to `owner` as `method`; its answer, or the owner's status (named),
        /// or UNAVAILABLE when no answer came within [`COMMAND_QUERY_TIMEOUT`].
        pub async fn forward<Q, R>(
            &self,
            owner: &str,
            method: Method,
            request: &Q,
        ) -> Result<R, Status>
        where
            Q: Message,
            R: Message + Default,
        {
            self.check_alive(owner)?;
            let _permit = self.forwarding().permit(owner)?;
            let Some(session) = self.shared.session.get() else {
                return Err(Status::unavailable("federation has not started yet"));
            };
            let key = self.keys().cmd(owner, method.path());
            let reply = ask_owner(
                session,
                format!("{key}?from={}", self.host()),
                request.encode_to_vec(),
                owner,
                method.path(),
            )
            .await?;
            match reply.result() {
                Ok(sample) => R::decode(&*sample.payload().to_bytes()).map_err(|e| {
                    Status::internal(format!(
                        "radiod host {owner:?} answered {} with what does not decode: {e}",
                        method.path()
                    ))
                }),
                Err(e) => Err(status_of_reply(&e.payload().to_bytes(), owner)),
            }
        }

        /// A command another host forwarded: served by this host's own gRPC service on the
        /// runtime (never on Zenoh's thread), answered with its response or status.
        fn on_command(&self, api: &Api, runtime: &tokio::runtime::Handle, query: Query) {
            let from = query
                .parameters()
                .get("from")
                .unwrap_or("an unnamed host")
                .to_owned();
            let method = self
                .keys()
                .parse_cmd(query.key_expr().as_str())
                .ok()
                .and_then(|(_, path)| Method::parse(path));
            let payload = query
                .payload()
                .map(|p| p.to_bytes().to_vec())
                .unwrap_or_default();
            let permit = self.forwarding().serve_permit();
            let (api, me) = (api.clone(), self.host().to_owned());
            runtime.spawn(async move {
                let answer = match (method, permit) {
                    (None, _) => Err(Status::unimplemented(format!(
                        "{} is not a command radiod forwards",
                        query.key_expr()
                    ))),
                    (_, Err(s)) => Err(s),
                    (Some(m), Ok(_permit)) => serve(&api, m, &from, &payload).await,
                };
                let key = query.key_expr().clone();
                let sent = match answer {
                    Ok(bytes) => query.reply(key, bytes).await,
                    Err(s) => {
                        tracing::info!(%from, code = ?s.code(), "federation: a forwarded command refused: {}", s.message());
                        query.reply_err(forward_error(&s, &me).encode_to_vec()).await
                    }
                };
                if let Err(e) = sent {
                    tracing::warn!(%from, "federation: cannot answer a forwarded command: {e}");
                }
            });
        }
    }

    /// `payload` as `method`'s request, run through this host's service.
    pub(super) async fn serve(
        api: &Api,
        method: Method,
        from: &str,
        payload: &[u8],
    ) -> Result<Vec<u8>, Status> {
        use Method as M;
        let lease = LeaseService::new(api.clone());
        let flight = FlightService::new(api.clone());
        let params = ParamsService::new(api.clone());
        let controller = ControllerService::new(api.clone());
        let computation = ComputationService::new(api.clone());
        let log = LogService::new(api.clone());
        let fleet = FleetService::new(api.clone());
        let p = (payload, from);
        let bytes = match method {
            M::AcquireLease => call(p, |r| lease.acquire_lease(r)).await,
            M::RenewLease => call(p, |r| lease.renew_lease(r)).await,
            M::ReleaseLease => call(p, |r| lease.release_lease(r)).await,
            M::ListLeases => call(p, |r| lease.list_leases(r)).await,
            M::Arm => call(p, |r| flight.arm(r)).await,
            M::Takeoff => call(p, |r| flight.takeoff(r)).await,
            M::Land => call(p, |r| flight.land(r)).await,
            M::GoTo => call(p, |r| flight.go_to(r)).await,
            M::SetLocalFrame => call(p, |r| flight.set_local_frame(r)).await,
            M::GetParamToc => call(p, |r| params.get_param_toc(r)).await,
            M::GetParam => call(p, |r| params.get_param(r)).await,
            M::SetParam => call(p, |r| params.set_param(r)).await,
            M::SetParams => call(p, |r| params.set_params(r)).await,
            M::GetController => call(p, |r| controller.get_controller(r)).await,
            M::SetPidGains => call(p, |r| controller.set_pid_gains(r)).await,
            M::SetSgsfGains => call(p, |r| controller.set_sgsf_gains(r)).await,
            M::SelectController => call(p, |r| controller.select_controller(r)).await,
            M::SetThrustController => call(p, |r| controller.set_thrust_controller(r)).await,
            M::GetComputation => call(p, |r| computation.get_computation(r)).await,
            M::SetComputationEnabled => call(p, |r| computation.set_computation_enabled(r)).await,
            M::SetComputationRate => call(p, |r| computation.set_computation_rate(r)).await,
            M::SetComputationParams => call(p, |r| computation.set_computation_params(r)).await,
            M::SetComputationEncoding => call(p, |r| computation.set_computation_encoding(r)).await,
            M::SetBiasEstimation => call(p, |r| computation.set_bias_estimation(r)).await,
            M::GetLogToc => call(p, |r| log.get_log_toc(r)).await,
            M::ReconnectCf => call(p, |r| fleet.reconnect_cf(r)).await,
        }?;
        tracing::info!(%from, method = method.path(), "federation: served a forwarded command");
        Ok(bytes)
    }

    /// The request in `payload`, marked [`Forwarded`] from `from`, through `method` (one of
    /// this host's services), its response encoded.
    async fn call<Q, R, Fut>(
        (payload, from): (&[u8], &str),
        method: impl FnOnce(Request<Q>) -> Fut,
    ) -> Result<Vec<u8>, Status>
    where
        Q: Message + Default,
        R: Message,
        Fut: std::future::Future<Output = Result<tonic::Response<R>, Status>>,
    {
        let q = Q::decode(payload).map_err(|e| {
            Status::invalid_argument(format!("the payload is not the method's request: {e}"))
        })?;
        let mut r = Request::new(q);
        r.extensions_mut().insert(Forwarded {
            from: from.to_owned(),
        });
        Ok(method(r).await?.into_inner().encode_to_vec())
    }

    /// Declares this host's command queryable (every [`Method`]).
    pub async fn declare(
        session: &zenoh::Session,
        fed: &Federation,
        api: &Api,
    ) -> Result<Queryable<()>, FederationError> {
        let (f, a, runtime) = (fed.clone(), api.clone(), tokio::runtime::Handle::current());
        session
            .declare_queryable(fed.keys().cmds_of(fed.host()))
            .callback(move |q| f.on_command(&a, &runtime, q))
            .await
            .map_err(|e| FederationError::Declare {
                what: "the command queryable".to_owned(),
                message: e.to_string(),
            })
    }
}

#[cfg(feature = "federation")]
pub(crate) use zenoh_side::ask_owner;
#[cfg(feature = "federation")]
pub use zenoh_side::declare;

#[cfg(test)]
mod tests {
    use super::*;

    fn v(s: &[&str]) -> Vec<String> {
        s.iter().map(|x| x.to_string()).collect()
    }

    #[test]
    fn a_command_goes_to_the_one_host_that_flies_every_name_it_gives() {
        let local = v(&["cf1", "cf2"]);
        let owner = |n: &str| match n {
            "cf5" | "cf6" => Some("c".to_owned()),
            "cf3" => Some("b".to_owned()),
            _ => None,
        };
        assert_eq!(route(&local, owner, &v(&["cf1", "cf2"])).unwrap(), None);
        assert_eq!(route(&local, owner, &[]).unwrap(), None);
        // Unknown anywhere: here, where the usual NOT_FOUND comes from.
        assert_eq!(route(&local, owner, &v(&["cf9"])).unwrap(), None);
        assert_eq!(
            route(&local, owner, &v(&["cf5", "cf6"])).unwrap(),
            Some("c".to_owned())
        );
        // A local name another host claims too stays here (the conflict check refuses it).
        let claimed = |_: &str| Some("d".to_owned());
        assert_eq!(route(&local, claimed, &v(&["cf1"])).unwrap(), None);
        for mixed in [v(&["cf1", "cf5"]), v(&["cf3", "cf5"]), v(&["cf9", "cf5"])] {
            let e = route(&local, owner, &mixed).unwrap_err();
            assert_eq!(e.code(), tonic::Code::FailedPrecondition, "{mixed:?}");
            assert!(e.message().contains("c: cf5"), "{e:?}");
        }
    }

    #[test]
    fn a_target_of_several_hosts_splits_by_owner_here_first() {
        let local = v(&["cf1", "cf2"]);
        let owner = |n: &str| match n {
            "cf5" | "cf6" => Some("c".to_owned()),
            "cf3" => Some("b".to_owned()),
            _ => None,
        };
        let p = parts(
            &local,
            owner,
            &v(&["cf5", "cf3", "cf1", "cf9", "cf6", "cf5"]),
        );
        let got: Vec<(Option<&str>, Vec<String>)> =
            p.iter().map(|(h, n)| (h.as_deref(), n.clone())).collect();
        assert_eq!(
            got,
            [
                // Unknown names go with this host's part: its own NOT_FOUND refuses them.
                (None, v(&["cf1", "cf9"])),
                (Some("b"), v(&["cf3"])),
                (Some("c"), v(&["cf5", "cf6"])),
            ]
        );
        // b's part of a takeoff: b's names and lease, the rest of the request as it was.
        let q = pb::TakeoffRequest {
            target: None,
            lease_id: "l,m".into(),
            height: 0.5,
            ..Default::default()
        };
        let b = q.part(p[&Some("b".to_owned())].clone(), "l".into());
        assert_eq!(b.lease_id, "l");
        assert_eq!(b.target_names(), v(&["cf3"]));
        assert_eq!(b.height, 0.5);
    }

    #[test]
    fn each_part_gets_the_lease_its_host_issued() {
        let local = |id: &str| id == "la";
        let issued = |id: &str| match id {
            "lb" => Some("b".to_owned()),
            "lc" => Some("c".to_owned()),
            _ => None,
        };
        // One id: every part, as it is.
        for host in [None, Some("b"), Some("c")] {
            assert_eq!(lease_for("lx", host, local, issued), "lx");
            assert_eq!(lease_for("", host, local, issued), "");
        }
        let list = "la, lb,lc";
        assert_eq!(lease_for(list, None, local, issued), "la");
        assert_eq!(lease_for(list, Some("b"), local, issued), "lb");
        assert_eq!(lease_for(list, Some("c"), local, issued), "lc");
        // d issued none this host knows: the one unknown id, else the whole list.
        assert_eq!(lease_for("la,ld", Some("d"), local, issued), "ld");
        assert_eq!(lease_for("la,lb", Some("d"), local, issued), "la,lb");
        assert_eq!(lease_for("lx,ly", Some("d"), local, issued), "lx,ly");
    }

    #[test]
    fn a_split_command_says_what_was_done_when_a_part_fails() {
        let all = split_outcome(
            vec![
                (None, v(&["cf1"]), Ok(v(&["cf1"]))),
                (Some("c".into()), v(&["cf5", "cf6"]), Ok(v(&["cf5", "cf6"]))),
            ],
            "Flight/Takeoff",
        );
        assert_eq!(all.unwrap(), v(&["cf1", "cf5", "cf6"]));
        let e = split_outcome(
            vec![
                (None, v(&["cf1"]), Ok(v(&["cf1"]))),
                (
                    Some("b".into()),
                    v(&["cf3"]),
                    Err(Status::permission_denied(
                        "radiod host \"b\": lease l is unknown",
                    )),
                ),
                (Some("c".into()), v(&["cf5"]), Ok(v(&["cf5"]))),
                (
                    Some("d".into()),
                    v(&["cf7"]),
                    Err(Status::unavailable("radiod host \"d\" did not answer")),
                ),
            ],
            "Flight/Takeoff",
        )
        .unwrap_err();
        assert_eq!(e.code(), tonic::Code::PermissionDenied, "{e:?}");
        assert_eq!(
            e.message(),
            "Flight/Takeoff split across radiod hosts, failed in part: done for cf1 (this \
             host); cf5 (radiod host \"c\"); failed for cf3 (radiod host \"b\"): radiod host \
             \"b\": lease l is unknown; cf7 (radiod host \"d\"): radiod host \"d\" did not answer"
        );
        let none = split_outcome(
            vec![(None, v(&["cf1"]), Err(Status::not_found("cf1?")))],
            "Flight/Land",
        )
        .unwrap_err();
        assert!(none.message().contains("done for none;"), "{none:?}");
    }

    #[test]
    fn methods_round_trip_through_their_paths() {
        for &m in Method::ALL {
            assert_eq!(Method::parse(m.path()), Some(m));
        }
        assert_eq!(Method::parse("Flight/EmergencyStop"), None);
        assert_eq!(Method::parse("Flight"), None);
    }

    #[test]
    fn bounds_refuse_beyond_and_forget_the_oldest_lease() {
        let f = Forwarding::default();
        let held: Vec<_> = (0..MAX_FORWARDED_PER_HOST)
            .map(|_| f.permit("c").unwrap())
            .collect();
        let e = f.permit("c").unwrap_err();
        assert_eq!(e.code(), tonic::Code::ResourceExhausted);
        assert!(e.message().contains("\"c\""), "{e:?}");
        // Another owner has its own slots.
        assert!(f.permit("b").is_ok());
        drop(held);
        assert!(f.permit("c").is_ok());
        let served: Vec<_> = (0..MAX_SERVED).map(|_| f.serve_permit().unwrap()).collect();
        assert_eq!(
            f.serve_permit().unwrap_err().code(),
            tonic::Code::ResourceExhausted
        );
        drop(served);
        for i in 0..=LEASES_REMEMBERED {
            f.remember(&format!("l{i}"), "c");
        }
        assert_eq!(f.lease_owner("l0"), None);
        assert_eq!(f.lease_owner("l1").as_deref(), Some("c"));
        assert_eq!(
            f.lease_owner(&format!("l{LEASES_REMEMBERED}")).as_deref(),
            Some("c")
        );
    }

    #[test]
    fn an_error_reply_names_the_host_and_keeps_the_code() {
        let e = pb::ForwardError {
            code: tonic::Code::PermissionDenied as i32,
            message: "lease x is unknown".into(),
            host: "c".into(),
        };
        let s = status_of(&e, "c");
        assert_eq!(s.code(), tonic::Code::PermissionDenied);
        assert_eq!(s.message(), "radiod host \"c\": lease x is unknown");
    }
}
