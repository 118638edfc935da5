//! Streams for another host's Crazyflie, served by the host that owns it (`docs/federation.md`,
//! "Setpoint streams across hosts" and "Console streams across hosts"): setpoint streams
//! (client to owner) and console streams (owner to client).
//!
//! ```text
//!  client ═gRPC stream═▶ host A ── open: query radiod/<lab>/setpoints/C/A/<id> (first message) ─▶ host C
//!                          │     ◀─ reply: OK, or error reply ForwardError (lease, state, …) ─┘
//!                          ├── put  …/<id>/sp  (StreamSetpointsRequest, latest per Crazyflie) ─▶ C's subscriber
//!                          ├── liveliness token …/<id> (the stream lives while it does) ─▶ C's liveliness subscriber
//!                          ◀── put  …/<id>/end (ForwardError: C ended the stream with a status) ─┘
//! ```
//!
//! The stream's first message decides where it is flown: a Crazyflie of this host's is flown
//! here; another host's (its *owner*) is flown there, through one stream over Zenoh. The owner
//! answers the opening with the same checks its own clients' streams meet
//! ([`FlightService::check_stream_message`]: validation, the lease in its own table, FLYING),
//! and then runs the forwarded messages through the very code its own streams run
//! ([`FlightService::run_stream`]): latest wins per Crazyflie, the setpoint rate, the lease
//! checked on every message, and at the end each driven vehicle's stream ended as a local
//! stream's end does (held at once when the stream broke or was refused). Every later message
//! must be for the same owner's Crazyflies (else FAILED_PRECONDITION, as a command naming
//! several hosts').
//!
//! # How a stream ends, on the owner
//! - The client half-closes: A puts an `end` marker; C ends the stream as a local half-close
//!   (the last setpoint's own deadline then holds the vehicle).
//! - The client's stream breaks (a reset, a lost connection): A puts a `fail` marker; C ends
//!   it as a broken local stream: held at once.
//! - A's stream, or A itself, goes (its handler dropped, the process killed, its session's
//!   lease run out): the stream's liveliness token drops, and C ends it as broken.
//! - No message within [`SERVED_STREAM_IDLE`]: C ends it as broken (the vehicle has been
//!   held since its last setpoint's deadline anyway, as a quiet local stream's is), and A's
//!   client gets DEADLINE_EXCEEDED.
//! - A message C refuses (a lease ended or preempted, the vehicle no longer FLYING, …): C ends
//!   it as a local stream's refusal does and puts the status on `end`; A's client gets it,
//!   named `radiod host "<C>": …`, as a forwarded command's refusal.
//! - C vanishes (from A's view): A's client gets UNAVAILABLE naming C; C's vehicles are in
//!   their firmware's hands, as for any vanished host.
//!
//! # Bounds, and what happens when full
//! - At most [`MAX_STREAMS_PER_OWNER`] streams from this host to one owner, and an owner serves
//!   at most [`MAX_SERVED_STREAMS`]: one more is RESOURCE_EXHAUSTED at its opening.
//! - Out (A): the handler keeps only the newest setpoint per Crazyflie of what has already
//!   arrived (the older ones count as `superseded` in the response, as on a local stream),
//!   then Zenoh's transmission queue, congestion control *drop*, real-time priority, express;
//!   a refused `put` is counted ([`StreamStats::put_errors`]) and the setpoint lost (the next
//!   one replaces it).
//! - In (C): Zenoh's callback pushes into the stream's inbox of [`SERVED_INBOX`] messages;
//!   full, the oldest is dropped (latest wins) and counted ([`StreamStats::inbox_dropped`],
//!   and in the end-of-stream log line).
//! - The open query waits at most [`COMMAND_QUERY_TIMEOUT`], then UNAVAILABLE naming the owner.
//!
//! # Console streams
//! ```text
//!  client ◀═gRPC stream═ host A ── liveliness token, open query radiod/<lab>/console/C/A/<id> ─▶ host C
//!                          ▲                  (StreamConsoleRequest; OK, or ForwardError)      │
//!                          └── drop-oldest ◀── sub …/<id>/out ◀── put per line (attachment: seq)
//! ```
//! A `Console.StreamConsole` whose names are all another host's is opened on that host, which
//! runs it through its own console service (its checks, its backlog, its drop-oldest buffer)
//! and puts each line on the stream's key, congestion control *drop*, numbered from 1 in the
//! attachment; the last one is `end` or `error` (a `ForwardError`). This host takes them into
//! a drop-oldest buffer of the console's size ([`CONSOLE_CAPACITY`]): a slow client loses its
//! oldest lines here, counted in `dropped` with the owner's count and the lines a gap in the
//! numbers says Zenoh dropped; the owner never waits for it. The client's going drops the
//! stream's token, which ends it on the owner; the owner vanishing ends it UNAVAILABLE naming
//! the owner (the view, looked at every 100 ms). Both kinds share the bounds above.

// The refusals are the gRPC API's own `Status`, returned by value as everywhere in `server`.
#![allow(clippy::result_large_err)]

use std::collections::VecDeque;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, PoisonError};
use std::time::Duration;

use radiod_api::v1 as pb;
use tokio::sync::{Notify, OwnedSemaphorePermit, Semaphore};
use tonic::Status;

#[cfg(doc)]
use super::forward::COMMAND_QUERY_TIMEOUT;
use super::Federation;
#[cfg(doc)]
use crate::server::console::CONSOLE_CAPACITY;
#[cfg(doc)]
use crate::server::flight::FlightService;
use crate::server::Api;

/// Setpoint streams from this host to one owner at a time, at most.
pub const MAX_STREAMS_PER_OWNER: usize = 16;
/// Forwarded setpoint streams an owner serves at a time, at most.
pub const MAX_SERVED_STREAMS: usize = 16;
/// Messages waiting on the owner per forwarded stream; full, the oldest is dropped.
pub const SERVED_INBOX: usize = 16;
/// A forwarded stream with no message for this long is ended by its owner.
pub const SERVED_STREAM_IDLE: Duration = Duration::from_secs(2);
#[cfg_attr(not(feature = "federation"), allow(dead_code))]
/// How often the forwarding host looks at its view for the owner's vanishing.
const OWNER_CHECK: Duration = Duration::from_millis(100);
#[cfg_attr(not(feature = "federation"), allow(dead_code))]
/// The marker the forwarding host puts (as the attachment, empty payload) when its client
/// half-closed the stream.
const END: &str = "end";
#[cfg_attr(not(feature = "federation"), allow(dead_code))]
/// The marker for a client's stream that broke.
const FAIL: &str = "fail";
#[cfg_attr(not(feature = "federation"), allow(dead_code))]
/// The marker of a server stream's last message when the owner ended it with a status (the
/// payload a `ForwardError`); its other messages carry their sequence number from 1.
const ERROR: &str = "error";

/// Counters of the forwarded setpoint streams, both ways.
#[derive(Debug, Default)]
pub struct StreamStats {
    /// Streams this host opened on an owner.
    pub opened: AtomicU64,
    /// Streams this host served for another host.
    pub served: AtomicU64,
    /// Setpoints Zenoh refused to put (lost; the next one replaces it).
    pub put_errors: AtomicU64,
    /// Setpoints dropped from a served stream's full inbox (the older ones).
    pub inbox_dropped: AtomicU64,
}

/// This host's setpoint-stream state: the bounds, the ids, the counters.
#[derive(Debug)]
pub struct Streams {
    outgoing: Mutex<std::collections::BTreeMap<String, Arc<Semaphore>>>,
    served: Arc<Semaphore>,
    /// Unique per process: the wall clock at start, in hex.
    epoch: String,
    next: AtomicU64,
    pub stats: StreamStats,
    #[cfg_attr(not(feature = "federation"), allow(dead_code))]
    /// The console service the console streams other hosts open here run on (made at the
    /// first one: its collector task follows every session).
    console: std::sync::OnceLock<crate::server::console::ConsoleService>,
}

impl Default for Streams {
    fn default() -> Streams {
        let ns = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos());
        Streams {
            outgoing: Mutex::default(),
            served: Arc::new(Semaphore::new(MAX_SERVED_STREAMS)),
            epoch: format!("{ns:x}"),
            next: AtomicU64::new(1),
            stats: StreamStats::default(),
            console: std::sync::OnceLock::new(),
        }
    }
}

impl Streams {
    /// A slot for one more stream to `owner`, or RESOURCE_EXHAUSTED.
    pub fn permit(&self, owner: &str) -> Result<OwnedSemaphorePermit, Status> {
        let sem = self
            .outgoing
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .entry(owner.to_owned())
            .or_insert_with(|| Arc::new(Semaphore::new(MAX_STREAMS_PER_OWNER)))
            .clone();
        sem.try_acquire_owned().map_err(|_| {
            Status::resource_exhausted(format!(
                "{MAX_STREAMS_PER_OWNER} setpoint streams are already open from this host to \
                 radiod host {owner:?}"
            ))
        })
    }

    /// A slot to serve one more forwarded stream, or RESOURCE_EXHAUSTED.
    pub fn serve_permit(&self) -> Result<OwnedSemaphorePermit, Status> {
        self.served.clone().try_acquire_owned().map_err(|_| {
            Status::resource_exhausted(format!(
                "this host already serves {MAX_SERVED_STREAMS} setpoint streams forwarded by \
                 other hosts"
            ))
        })
    }

    /// A new stream id: a key chunk, unique in this process and across its restarts.
    pub fn next_id(&self) -> String {
        format!(
            "{}-{}",
            self.epoch,
            self.next.fetch_add(1, Ordering::Relaxed)
        )
    }
}

/// The key chunk of setpoint streams.
pub const SETPOINTS: &str = "setpoints";
/// The key chunk of console streams.
pub const CONSOLE: &str = "console";

/// A stream's keys: `radiod/<lab>/<kind>/<owner>/<from>/<id>` and under it, `<kind>` being
/// [`SETPOINTS`] or [`CONSOLE`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StreamKeys {
    /// The open query's key, and the liveliness token's.
    pub base: String,
}

impl StreamKeys {
    pub fn new(lab: &str, kind: &str, owner: &str, from: &str, id: &str) -> StreamKeys {
        StreamKeys {
            base: format!("radiod/{lab}/{kind}/{owner}/{from}/{id}"),
        }
    }

    /// A server stream's messages, from the owner to the forwarding host.
    pub fn out(&self) -> String {
        format!("{}/out", self.base)
    }

    /// The setpoints, from the forwarding host to the owner.
    pub fn setpoints(&self) -> String {
        format!("{}/sp", self.base)
    }

    /// The owner's end of the stream with a status, to the forwarding host.
    pub fn end(&self) -> String {
        format!("{}/end", self.base)
    }

    /// What an owner's open queryable for `kind` listens to.
    pub fn opens_of(lab: &str, kind: &str, owner: &str) -> String {
        format!("radiod/{lab}/{kind}/{owner}/*/*")
    }

    /// The forwarding host and stream id of an open query's key for `owner`.
    pub fn parse_open<'k>(
        lab: &str,
        kind: &str,
        owner: &str,
        key: &'k str,
    ) -> Option<(&'k str, &'k str)> {
        let rest = key.strip_prefix(&format!("radiod/{lab}/{kind}/{owner}/"))?;
        let (from, id) = rest.split_once('/')?;
        let chunk = |s: &str| {
            !s.is_empty()
                && s.chars()
                    .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-')
        };
        (chunk(from) && chunk(id)).then_some((from, id))
    }
}

/// The host that flies `cf`, when it is another host's and federation is on: a stream whose
/// first message names it is flown there.
pub fn owner_of(api: &Api, cf: &str) -> Option<(Federation, String)> {
    let f = api.federation.get()?;
    if api.daemon.fleet().names().iter().any(|n| n == cf) {
        return None;
    }
    let owner = f.view().owner(cf)?;
    Some((f.clone(), owner))
}

/// Where a server stream on `target` is served: another host's, when its names are all that
/// host's Crazyflies (`forward::route`: names of several hosts are FAILED_PRECONDITION); `None`
/// here (this host's names, a group or `all`, or a stream forwarded here already).
pub fn server_stream_owner<T>(
    api: &Api,
    request: &tonic::Request<T>,
    target: Option<&pb::Target>,
) -> Result<Option<(Federation, String)>, Status> {
    super::forward::destination(api, request, &super::forward::target_names(target))
}

#[cfg_attr(not(feature = "federation"), allow(dead_code))]
/// A forwarded console stream's drop count: the owner's (in the message) and this host's.
fn add_dropped(m: &mut pb::StreamConsoleResponse, here: u64) {
    m.dropped = m.dropped.saturating_add(here);
}

impl Federation {
    pub fn streams(&self) -> &Streams {
        &self.shared.streams
    }

    /// UNAVAILABLE when the view shows `owner` vanished.
    fn owner_alive(&self, owner: &str) -> Result<(), Status> {
        if self
            .view()
            .hosts()
            .iter()
            .any(|h| h.name == owner && h.alive)
        {
            Ok(())
        } else {
            Err(Status::unavailable(format!(
                "radiod host {owner:?}, which flies this Crazyflie, is unreachable (vanished \
                 from the federation); its vehicles are in their firmware's hands"
            )))
        }
    }
}

/// A served stream's inbox: the forwarded messages, bounded, oldest dropped when full, and
/// how the stream ended, if it has.
#[derive(Debug, Default)]
pub struct Inbox {
    state: Mutex<InboxState>,
    notify: Notify,
}

#[derive(Debug, Default)]
struct InboxState {
    messages: VecDeque<pb::StreamSetpointsRequest>,
    /// `Ok`: a half-close; `Err`: a broken stream.
    end: Option<Result<(), Status>>,
    dropped: u64,
}

impl Inbox {
    /// One forwarded message; `false` when the inbox was full and the oldest was dropped.
    pub fn push(&self, m: pb::StreamSetpointsRequest) -> bool {
        let mut s = self.state.lock().unwrap_or_else(PoisonError::into_inner);
        if s.end.is_some() {
            return true;
        }
        let mut kept = true;
        if s.messages.len() >= SERVED_INBOX {
            s.messages.pop_front();
            s.dropped += 1;
            kept = false;
        }
        s.messages.push_back(m);
        drop(s);
        self.notify.notify_one();
        kept
    }

    /// The stream ended (the first end counts; messages already in are still taken).
    pub fn end(&self, how: Result<(), Status>) {
        let mut s = self.state.lock().unwrap_or_else(PoisonError::into_inner);
        if s.end.is_none() {
            s.end = Some(how);
        }
        drop(s);
        self.notify.notify_one();
    }

    /// Messages dropped so far.
    pub fn dropped(&self) -> u64 {
        self.state
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .dropped
    }

    /// The next message, or the end (`None`: half-closed); an error after `idle` without
    /// either.
    pub async fn next(&self, idle: Duration) -> Option<Result<pb::StreamSetpointsRequest, Status>> {
        loop {
            {
                let mut s = self.state.lock().unwrap_or_else(PoisonError::into_inner);
                if let Some(m) = s.messages.pop_front() {
                    return Some(Ok(m));
                }
                match s.end.take() {
                    Some(Ok(())) => {
                        s.end = Some(Ok(()));
                        return None;
                    }
                    Some(Err(e)) => {
                        s.end = Some(Err(e.clone()));
                        return Some(Err(e));
                    }
                    None => {}
                }
            }
            if tokio::time::timeout(idle, self.notify.notified())
                .await
                .is_err()
            {
                let e = Status::deadline_exceeded(format!(
                    "no setpoint for {idle:?} on a stream forwarded to this host: ended"
                ));
                self.end(Err(e));
            }
        }
    }

    /// The inbox as the stream [`FlightService::run_stream`] reads.
    pub fn stream(
        self: Arc<Self>,
        idle: Duration,
    ) -> impl tokio_stream::Stream<Item = Result<pb::StreamSetpointsRequest, Status>> {
        futures_util::stream::unfold(self, move |inbox| async move {
            let item = inbox.next(idle).await?;
            Some((item, inbox))
        })
    }
}

#[cfg(not(feature = "federation"))]
impl Federation {
    /// Without Zenoh nothing is forwarded.
    pub async fn forward_console(
        &self,
        owner: &str,
        _request: pb::StreamConsoleRequest,
    ) -> Result<crate::server::stream::DropOldestStream<pb::StreamConsoleResponse>, Status> {
        self.owner_alive(owner)?;
        Err(Status::unavailable(
            "this radiod was built without federation: nothing is forwarded",
        ))
    }

    /// Without Zenoh nothing is forwarded.
    pub async fn forward_setpoints(
        &self,
        owner: &str,
        _first: pb::StreamSetpointsRequest,
        _input: tonic::Streaming<pb::StreamSetpointsRequest>,
    ) -> Result<pb::StreamSetpointsResponse, Status> {
        self.owner_alive(owner)?;
        Err(Status::unavailable(
            "this radiod was built without federation: nothing is forwarded",
        ))
    }
}

#[cfg(feature = "federation")]
mod zenoh_side {
    use std::collections::BTreeMap;
    use std::sync::atomic::Ordering;
    use std::sync::Arc;
    use std::time::Duration;

    use prost::Message;
    use radiod_api::v1 as pb;
    use tokio_stream::StreamExt;
    use tonic::Status;
    use zenoh::qos::{CongestionControl, Priority};
    use zenoh::query::{Query, Queryable};
    use zenoh::sample::{Locality, Sample, SampleKind};

    use super::{
        owner_of, Inbox, StreamKeys, CONSOLE, END, ERROR, FAIL, OWNER_CHECK, SERVED_STREAM_IDLE,
        SETPOINTS,
    };
    use crate::federation::forward::{
        ask_owner, forward_error, status_of, status_of_reply, Forwarded,
    };
    use crate::federation::{Federation, FederationError};
    use crate::server::console::{ConsoleService, CONSOLE_CAPACITY};
    use crate::server::flight::{FlightService, STREAM_BATCH};
    use crate::server::stream::{self, DropOldestStream};
    use crate::server::Api;
    use std::sync::atomic::AtomicU64;

    fn declare_error(what: &str) -> impl FnOnce(zenoh::Error) -> Status + '_ {
        move |e| Status::unavailable(format!("federation: cannot declare {what}: {e}"))
    }

    /// The status a stream's end marker from `owner` carries (a `ForwardError`).
    fn end_status(bytes: &[u8], owner: &str) -> Status {
        match pb::ForwardError::decode(bytes) {
            Ok(fe) => status_of(&fe, owner),
            Err(e) => Status::unknown(format!(
                "radiod host {owner:?} ended the stream with what does not decode: {e}"
            )),
        }
    }

    impl Federation {
        /// A setpoint stream whose first message is for `owner`'s Crazyflie, flown there
        /// (module docs): opened with `first`, then every message of `input` forwarded; the
        /// response counts what this host received and superseded.
        pub async fn forward_setpoints(
            &self,
            owner: &str,
            first: pb::StreamSetpointsRequest,
            input: tonic::Streaming<pb::StreamSetpointsRequest>,
        ) -> Result<pb::StreamSetpointsResponse, Status> {
            self.owner_alive(owner)?;
            let _permit = self.streams().permit(owner)?;
            let Some(session) = self.shared.session.get() else {
                return Err(Status::unavailable("federation has not started yet"));
            };
            let id = self.streams().next_id();
            let keys = StreamKeys::new(self.keys().lab(), SETPOINTS, owner, self.host(), &id);
            // The token first: the owner's liveliness subscriber finds it at the opening.
            let token = session
                .liveliness()
                .declare_token(keys.base.clone())
                .await
                .map_err(declare_error("the stream's token"))?;
            let (ended_tx, mut ended) = tokio::sync::mpsc::channel::<Status>(1);
            let o = owner.to_owned();
            let _ends = session
                .declare_subscriber(keys.end())
                .callback(move |s: Sample| {
                    let _ = ended_tx.try_send(end_status(&s.payload().to_bytes(), &o));
                })
                .await
                .map_err(declare_error("the stream's end subscriber"))?;
            let publisher = session
                .declare_publisher(keys.setpoints())
                .congestion_control(CongestionControl::Drop)
                .priority(Priority::RealTime)
                .express(true)
                .allowed_destination(Locality::Remote)
                .await
                .map_err(declare_error("the stream's publisher"))?;
            self.open(session, &keys, owner, first.encode_to_vec())
                .await?;
            self.streams().stats.opened.fetch_add(1, Ordering::Relaxed);
            tracing::info!(%owner, cf = %first.cf, stream = %id,
                "federation: a setpoint stream opened on its owner");

            let mut input = std::pin::pin!(input);
            let mut check = tokio::time::interval(OWNER_CHECK);
            let mut received = 1u64;
            let mut superseded = 0u64;
            // The first message went with the opening; the rest, newest per Crazyflie of what
            // has already arrived (as a local stream reads them).
            let result: Result<(), Status> = loop {
                let mut next = tokio::select! {
                    m = input.next() => Some(m),
                    Some(s) = ended.recv() => break Err(s),
                    _ = check.tick() => {
                        if let Err(s) = self.owner_alive(owner) {
                            break Err(s);
                        }
                        None
                    }
                };
                let mut batch: BTreeMap<String, pb::StreamSetpointsRequest> = BTreeMap::new();
                let mut end = None;
                let mut read = 0;
                // `Some(None)`: the client half-closed.
                while let Some(m) = next.take() {
                    let m = match m {
                        None => {
                            end = Some(Ok(()));
                            break;
                        }
                        Some(Err(e)) => {
                            end = Some(Err(e));
                            break;
                        }
                        Some(Ok(m)) => m,
                    };
                    received += 1;
                    read += 1;
                    if let Err(e) = self.same_owner(&m.cf, owner) {
                        end = Some(Err(e));
                        break;
                    }
                    if batch.insert(m.cf.clone(), m).is_some() {
                        superseded += 1;
                    }
                    if read >= STREAM_BATCH {
                        break;
                    }
                    // A zero timeout polls the stream once: a message that is already here.
                    if let Ok(m) = tokio::time::timeout(Duration::ZERO, input.next()).await {
                        next = Some(m);
                    }
                }
                for m in batch.into_values() {
                    if publisher.put(m.encode_to_vec()).await.is_err() {
                        self.streams()
                            .stats
                            .put_errors
                            .fetch_add(1, Ordering::Relaxed);
                    }
                }
                if let Some(r) = end {
                    // Tell the owner how it ended: a half-close, or a broken stream.
                    let how = if r.is_ok() { END } else { FAIL };
                    if publisher
                        .put(Vec::<u8>::new())
                        .attachment(how.to_owned())
                        .await
                        .is_err()
                    {
                        self.streams()
                            .stats
                            .put_errors
                            .fetch_add(1, Ordering::Relaxed);
                    }
                    break r;
                }
            };
            // The token goes a moment after the end marker, so that the owner reads the
            // marker first (a token dropped first would end the stream as broken).
            tokio::spawn(async move {
                tokio::time::sleep(Duration::from_millis(500)).await;
                drop(token);
            });
            tracing::info!(%owner, stream = %id, received, superseded, ok = result.is_ok(),
                "federation: a forwarded setpoint stream ended");
            result.map(|()| pb::StreamSetpointsResponse {
                received,
                superseded,
            })
        }

        /// FAILED_PRECONDITION unless `cf` is `owner`'s (a forwarded stream carries one
        /// owner's Crazyflies only).
        fn same_owner(&self, cf: &str, owner: &str) -> Result<(), Status> {
            let got = self.view().owner(cf);
            if got.as_deref() == Some(owner) {
                return Ok(());
            }
            let is = got.map_or_else(|| "not".to_owned(), |h| format!("radiod host {h:?}'s, not"));
            Err(Status::failed_precondition(format!(
                "this setpoint stream is flown by radiod host {owner:?}, and {cf} is {is} \
                 {owner}'s: a stream carries one host's Crazyflies; open one per host"
            )))
        }

        /// The open query: `payload` (the stream's first message, or a server stream's
        /// request) checked by the owner, the stream set up there.
        async fn open(
            &self,
            session: &zenoh::Session,
            keys: &StreamKeys,
            owner: &str,
            payload: Vec<u8>,
        ) -> Result<(), Status> {
            let reply = ask_owner(
                session,
                keys.base.clone(),
                payload,
                owner,
                "the stream's opening",
            )
            .await?;
            match reply.result() {
                Ok(_) => Ok(()),
                Err(e) => Err(status_of_reply(&e.payload().to_bytes(), owner)),
            }
        }

        /// A stream's opening from another host: its first message checked as a local
        /// stream's, then the stream's subscriptions declared and its messages flown by
        /// [`FlightService::run_stream`] on the runtime; answered OK once it listens, or with
        /// the refusal.
        fn on_open(&self, api: &Api, runtime: &tokio::runtime::Handle, query: Query) {
            let (f, api) = (self.clone(), api.clone());
            runtime.spawn(async move {
                let served = f.serve(&api, &query).await;
                if let Err(s) = &served {
                    tracing::info!(code = ?s.code(),
                        "federation: a forwarded setpoint stream refused: {}", s.message());
                }
                f.answer_opening(&query, served, "a setpoint stream's")
                    .await;
            });
        }

        /// Answers a stream's opening: empty once the stream is set up, or the refusal as a
        /// `ForwardError`; a reply that cannot be sent is logged (the opener times out).
        async fn answer_opening(&self, query: &Query, served: Result<(), Status>, what: &str) {
            let sent = match served {
                Ok(()) => {
                    query
                        .reply(query.key_expr().clone(), Vec::<u8>::new())
                        .await
                }
                Err(s) => {
                    query
                        .reply_err(forward_error(&s, self.host()).encode_to_vec())
                        .await
                }
            };
            if let Err(e) = sent {
                tracing::warn!("federation: cannot answer {what} opening: {e}");
            }
        }

        /// A stream opening's parts: the lab, the opening host and the stream's id from the
        /// key (of `kind`), and the payload decoded as `M` (`message` names it); both
        /// INVALID_ARGUMENT when they are not.
        fn opening<M: Message + Default>(
            &self,
            query: &Query,
            kind: &str,
            what: &str,
            message: &str,
        ) -> Result<(String, String, String, M), Status> {
            let lab = self.keys().lab().to_owned();
            let Some((from, id)) =
                StreamKeys::parse_open(&lab, kind, self.host(), query.key_expr().as_str())
            else {
                return Err(Status::invalid_argument(format!(
                    "{} is not {what} key",
                    query.key_expr()
                )));
            };
            let (from, id) = (from.to_owned(), id.to_owned());
            let bytes = query
                .payload()
                .map(|p| p.to_bytes().to_vec())
                .unwrap_or_default();
            let m = M::decode(&*bytes).map_err(|e| {
                Status::invalid_argument(format!("the payload is not a {message}: {e}"))
            })?;
            Ok((lab, from, id, m))
        }

        async fn serve(&self, api: &Api, query: &Query) -> Result<(), Status> {
            let (lab, from, id, first) = self.opening::<pb::StreamSetpointsRequest>(
                query,
                SETPOINTS,
                "a setpoint stream's",
                "StreamSetpointsRequest",
            )?;
            if owner_of(api, &first.cf).is_some() {
                // Never passed on: refused here, naming its owner.
                return Err(api.session(&first.cf).err().unwrap_or_else(|| {
                    Status::failed_precondition(format!("{} is not this host's", first.cf))
                }));
            }
            let permit = self.streams().serve_permit()?;
            let flight = FlightService::new(api.clone());
            flight.check_stream_message(&first)?;
            let Some(session) = self.shared.session.get() else {
                return Err(Status::unavailable("federation has not started yet"));
            };
            let keys = StreamKeys::new(&lab, SETPOINTS, self.host(), &from, &id);
            let inbox = Arc::new(Inbox::default());
            inbox.push(first.clone());
            let (i, f) = (inbox.clone(), self.clone());
            let subscriber = session
                .declare_subscriber(keys.setpoints())
                .callback(move |s: Sample| {
                    let marker = s.attachment().and_then(|a| a.try_to_string().ok());
                    match marker.as_deref() {
                        Some(END) => i.end(Ok(())),
                        Some(FAIL) => i.end(Err(Status::cancelled(
                            "the client's stream on the forwarding host broke",
                        ))),
                        _ => match pb::StreamSetpointsRequest::decode(&*s.payload().to_bytes()) {
                            Ok(m) => {
                                if !i.push(m) {
                                    f.streams()
                                        .stats
                                        .inbox_dropped
                                        .fetch_add(1, Ordering::Relaxed);
                                }
                            }
                            Err(e) => i.end(Err(Status::invalid_argument(format!(
                                "a forwarded setpoint is not a StreamSetpointsRequest: {e}"
                            )))),
                        },
                    }
                })
                .await
                .map_err(declare_error("a served stream's subscriber"))?;
            let i = inbox.clone();
            // History: the token already declared arrives first; its drop ends the stream.
            let alive = session
                .liveliness()
                .declare_subscriber(keys.base.clone())
                .history(true)
                .callback(move |s: Sample| {
                    if s.kind() == SampleKind::Delete {
                        i.end(Err(Status::cancelled(
                            "the forwarding host's stream went (its client, or the host)",
                        )));
                    }
                })
                .await
                .map_err(declare_error("a served stream's liveliness subscriber"))?;
            let ends = session
                .declare_publisher(keys.end())
                .allowed_destination(Locality::Remote)
                .await
                .map_err(declare_error("a served stream's end publisher"))?;
            self.streams().stats.served.fetch_add(1, Ordering::Relaxed);
            tracing::info!(%from, cf = %first.cf, stream = %id,
                "federation: serving a forwarded setpoint stream");
            let me = self.host().to_owned();
            tokio::spawn(async move {
                let _permit = permit;
                let result = flight
                    .run_stream(inbox.clone().stream(SERVED_STREAM_IDLE))
                    .await;
                let dropped = inbox.dropped();
                match &result {
                    Ok(r) => tracing::info!(%from, stream = %id, received = r.received,
                        superseded = r.superseded, dropped,
                        "federation: a forwarded setpoint stream ended"),
                    Err(s) => {
                        tracing::info!(%from, stream = %id, dropped, code = ?s.code(),
                            "federation: a forwarded setpoint stream ended: {}", s.message());
                        if s.code() != tonic::Code::Cancelled {
                            let e = forward_error(s, &me);
                            let _ = ends.put(e.encode_to_vec()).await;
                        }
                    }
                }
                drop((subscriber, alive, ends));
            });
            Ok(())
        }
    }

    impl Federation {
        /// A console stream on `owner`'s Crazyflies, served there (module docs): the lines
        /// come back on one subscription into a drop-oldest buffer of the console's own size,
        /// its `dropped` the owner's count plus this host's (its buffer, and the lines Zenoh
        /// lost on the way, from the sequence numbers). Ends as the owner's stream ends, or
        /// UNAVAILABLE naming the owner when it vanishes; the client's going drops the
        /// stream's token, which ends it on the owner.
        pub async fn forward_console(
            &self,
            owner: &str,
            request: pb::StreamConsoleRequest,
        ) -> Result<DropOldestStream<pb::StreamConsoleResponse>, Status> {
            self.owner_alive(owner)?;
            let permit = self.streams().permit(owner)?;
            let Some(session) = self.shared.session.get() else {
                return Err(Status::unavailable("federation has not started yet"));
            };
            let id = self.streams().next_id();
            let keys = StreamKeys::new(self.keys().lab(), CONSOLE, owner, self.host(), &id);
            let token = session
                .liveliness()
                .declare_token(keys.base.clone())
                .await
                .map_err(declare_error("the stream's token"))?;
            let (tx, rx) = stream::channel(CONSOLE_CAPACITY, super::add_dropped);
            let (t, o) = (tx.clone(), owner.to_owned());
            let expected = AtomicU64::new(1);
            let lines = session
                .declare_subscriber(keys.out())
                .callback(move |s: Sample| {
                    let marker = s.attachment().and_then(|a| a.try_to_string().ok());
                    let bytes = s.payload().to_bytes();
                    match marker.as_deref() {
                        Some(END) => t.close(),
                        Some(ERROR) => t.fail(end_status(&bytes, &o)),
                        Some(seq) => {
                            let Ok(seq) = seq.parse::<u64>() else { return };
                            let want = expected.swap(seq.saturating_add(1), Ordering::Relaxed);
                            if seq > want {
                                // Lost on the way (Zenoh drops on congestion): counted.
                                t.count_dropped(seq - want);
                            }
                            if let Ok(m) = pb::StreamConsoleResponse::decode(&*bytes) {
                                t.send(m);
                            }
                        }
                        None => {}
                    }
                })
                .await
                .map_err(declare_error("the stream's subscriber"))?;
            self.open(session, &keys, owner, request.encode_to_vec())
                .await?;
            self.streams().stats.opened.fetch_add(1, Ordering::Relaxed);
            tracing::info!(%owner, stream = %id, "federation: a console stream opened on its owner");
            let (f, owner) = (self.clone(), owner.to_owned());
            tokio::spawn(async move {
                let _held = (permit, token, lines);
                loop {
                    tokio::time::sleep(OWNER_CHECK).await;
                    if tx.is_cancelled() {
                        break;
                    }
                    if let Err(s) = f.owner_alive(&owner) {
                        tx.fail(s);
                        break;
                    }
                }
                tracing::info!(%owner, stream = %id, dropped = tx.dropped(),
                    "federation: a forwarded console stream ended");
            });
            Ok(rx)
        }

        /// A console stream's opening from another host: the request run through this host's
        /// console service (marked forwarded), refused as it refuses its own clients, or its
        /// lines put on the stream's key until the stream ends or its token drops.
        fn on_console(&self, api: &Api, runtime: &tokio::runtime::Handle, query: Query) {
            let (f, api) = (self.clone(), api.clone());
            runtime.spawn(async move {
                let served = f.serve_console(&api, &query).await;
                f.answer_opening(&query, served, "a console stream's").await;
            });
        }

        async fn serve_console(&self, api: &Api, query: &Query) -> Result<(), Status> {
            use radiod_api::v1::console_server::Console;
            let (lab, from, id, request) = self.opening::<pb::StreamConsoleRequest>(
                query,
                CONSOLE,
                "a console stream's",
                "StreamConsoleRequest",
            )?;
            let permit = self.streams().serve_permit()?;
            let Some(session) = self.shared.session.get() else {
                return Err(Status::unavailable("federation has not started yet"));
            };
            let console = self
                .streams()
                .console
                .get_or_init(|| ConsoleService::new(api.clone()))
                .clone();
            let mut r = tonic::Request::new(request);
            r.extensions_mut().insert(Forwarded { from: from.clone() });
            let mut lines = console.stream_console(r).await?.into_inner();
            let keys = StreamKeys::new(&lab, CONSOLE, self.host(), &from, &id);
            let gone = Arc::new(tokio::sync::Notify::new());
            let g = gone.clone();
            let alive = session
                .liveliness()
                .declare_subscriber(keys.base.clone())
                .history(true)
                .callback(move |s: Sample| {
                    if s.kind() == SampleKind::Delete {
                        g.notify_one();
                    }
                })
                .await
                .map_err(declare_error("a served stream's liveliness subscriber"))?;
            let out = session
                .declare_publisher(keys.out())
                .congestion_control(CongestionControl::Drop)
                .allowed_destination(Locality::Remote)
                .await
                .map_err(declare_error("a served stream's publisher"))?;
            self.streams().stats.served.fetch_add(1, Ordering::Relaxed);
            tracing::info!(%from, stream = %id, "federation: serving a forwarded console stream");
            let f = self.clone();
            tokio::spawn(async move {
                let _held = (permit, alive);
                let mut seq = 0u64;
                let how = loop {
                    tokio::select! {
                        () = gone.notified() => break "the forwarding host's stream went",
                        m = lines.next() => match m {
                            Some(Ok(m)) => {
                                seq += 1;
                                if out.put(m.encode_to_vec()).attachment(seq.to_string()).await.is_err() {
                                    f.streams().stats.put_errors.fetch_add(1, Ordering::Relaxed);
                                }
                            }
                            Some(Err(s)) => {
                                let e = forward_error(&s, f.host());
                                let _ = out.put(e.encode_to_vec()).attachment(ERROR.to_owned()).await;
                                break "ended by this host";
                            }
                            None => {
                                let _ = out.put(Vec::<u8>::new()).attachment(END.to_owned()).await;
                                break "ended by this host";
                            }
                        },
                    }
                };
                tracing::info!(%from, stream = %id, lines = seq,
                    "federation: a forwarded console stream ended: {how}");
            });
            Ok(())
        }
    }

    /// Declares this host's queryables for streams' openings (setpoints, console).
    pub async fn declare(
        session: &zenoh::Session,
        fed: &Federation,
        api: &Api,
    ) -> Result<Vec<Queryable<()>>, FederationError> {
        let mut out = Vec::new();
        for kind in [SETPOINTS, CONSOLE] {
            let (f, a, runtime) = (fed.clone(), api.clone(), tokio::runtime::Handle::current());
            let q = session
                .declare_queryable(StreamKeys::opens_of(fed.keys().lab(), kind, fed.host()))
                .callback(move |q| {
                    if kind == SETPOINTS {
                        f.on_open(&a, &runtime, q);
                    } else {
                        f.on_console(&a, &runtime, q);
                    }
                })
                .await
                .map_err(|e| FederationError::Declare {
                    what: format!("the {kind} streams' queryable"),
                    message: e.to_string(),
                })?;
            out.push(q);
        }
        Ok(out)
    }
}

#[cfg(feature = "federation")]
pub use zenoh_side::declare;

#[cfg(test)]
mod tests {
    use super::*;

    fn sp(cf: &str) -> pb::StreamSetpointsRequest {
        pb::StreamSetpointsRequest {
            cf: cf.into(),
            ..Default::default()
        }
    }

    #[test]
    fn keys_round_trip_and_foreign_ones_are_refused() {
        let k = StreamKeys::new("lab", SETPOINTS, "c", "a", "18f-3");
        assert_eq!(k.base, "radiod/lab/setpoints/c/a/18f-3");
        assert_eq!(k.setpoints(), "radiod/lab/setpoints/c/a/18f-3/sp");
        assert_eq!(k.end(), "radiod/lab/setpoints/c/a/18f-3/end");
        assert_eq!(
            StreamKeys::parse_open("lab", SETPOINTS, "c", &k.base),
            Some(("a", "18f-3"))
        );
        for bad in [
            "radiod/lab/setpoints/b/a/1",
            "radiod/other/setpoints/c/a/1",
            "radiod/lab/setpoints/c/a",
            "radiod/lab/setpoints/c/a/1/sp",
            "radiod/lab/setpoints/c//1",
            "radiod/lab/console/c/a/1",
        ] {
            assert_eq!(
                StreamKeys::parse_open("lab", SETPOINTS, "c", bad),
                None,
                "{bad}"
            );
        }
        let s = Streams::default();
        assert_ne!(s.next_id(), s.next_id());
    }

    #[test]
    fn bounds_refuse_beyond() {
        let s = Streams::default();
        let held: Vec<_> = (0..MAX_STREAMS_PER_OWNER)
            .map(|_| s.permit("c").unwrap())
            .collect();
        let e = s.permit("c").unwrap_err();
        assert_eq!(e.code(), tonic::Code::ResourceExhausted);
        assert!(s.permit("b").is_ok());
        drop(held);
        assert!(s.permit("c").is_ok());
        let served: Vec<_> = (0..MAX_SERVED_STREAMS)
            .map(|_| s.serve_permit().unwrap())
            .collect();
        assert_eq!(
            s.serve_permit().unwrap_err().code(),
            tonic::Code::ResourceExhausted
        );
        drop(served);
    }

    #[tokio::test(start_paused = true)]
    async fn a_full_inbox_drops_the_oldest_and_the_end_comes_after_what_is_in() {
        let inbox = Inbox::default();
        for i in 0..SERVED_INBOX {
            assert!(inbox.push(sp(&format!("cf{i}"))));
        }
        assert!(!inbox.push(sp("newest")));
        assert_eq!(inbox.dropped(), 1);
        inbox.end(Ok(()));
        // A later end does not replace the first.
        inbox.end(Err(Status::cancelled("late")));
        let idle = Duration::from_secs(1);
        let mut got = Vec::new();
        while let Some(m) = inbox.next(idle).await {
            got.push(m.unwrap().cf);
        }
        assert_eq!(got.len(), SERVED_INBOX);
        assert_eq!(got.first().map(String::as_str), Some("cf1"));
        assert_eq!(got.last().map(String::as_str), Some("newest"));
        // Ended: it stays ended.
        assert!(inbox.next(idle).await.is_none());
    }

    #[tokio::test(start_paused = true)]
    async fn a_quiet_inbox_ends_as_broken_after_the_idle_bound() {
        let inbox = Inbox::default();
        let t0 = tokio::time::Instant::now();
        let e = inbox.next(SERVED_STREAM_IDLE).await.unwrap().unwrap_err();
        assert_eq!(e.code(), tonic::Code::DeadlineExceeded);
        assert_eq!(t0.elapsed(), SERVED_STREAM_IDLE);
        // A message after it is not taken: the stream has ended.
        inbox.push(sp("cf1"));
        assert_eq!(
            inbox
                .next(SERVED_STREAM_IDLE)
                .await
                .unwrap()
                .unwrap_err()
                .code(),
            tonic::Code::DeadlineExceeded
        );
    }
}
