//! The live view's WebSocket server: the Foxglove WebSocket protocol (v1), its messages built
//! and parsed by the Foxglove SDK's protocol types (`foxglove::ws_protocol`), over
//! tokio-tungstenite, with radiod's own per-viewer queues.
//!
//! radiod serves the protocol itself instead of starting the SDK's server because the SDK's
//! server drops a slow viewer's messages without telling anyone (0.30.3: its per-client send
//! returns `Ok` whatever it dropped, and no listener callback reports it), and radiod counts
//! every message it drops. Here each viewer has an [`Outbox`] whose drops are counted per
//! viewer and in total ([`HubStats`]).
//!
//! # Per viewer
//! - Handshake: the WebSocket upgrade must offer `foxglove.sdk.v1` or `foxglove.websocket.v1`
//!   (the same protocol under its old name) within [`HANDSHAKE_TIMEOUT`]; otherwise the
//!   connection is closed. Beyond `max_viewers` connected viewers the upgrade is refused (HTTP
//!   503) and counted.
//! - On connect: `serverInfo`, then one `advertise` of every channel so far; each new channel
//!   is advertised to every viewer as it appears.
//! - From the viewer: `subscribe` and `unsubscribe`; anything else is answered with a warning
//!   `status` (once per kind of request). A frame over [`MAX_CLIENT_FRAME`] ends the connection.
//! - Two queues of `backlog` frames each: control (advertisements, status) and data (message
//!   frames of its subscriptions). A full data queue drops its oldest frame for the new one,
//!   counted; a full control queue means the viewer's picture of the channels would be wrong,
//!   so the viewer is disconnected (counted too). Control frames go first.
//!
//! Publishing never waits for a socket: it appends to outboxes under a short lock, and each
//! viewer's writer task drains its own.

use std::collections::{BTreeMap, VecDeque};
use std::net::SocketAddr;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard, PoisonError};
use std::time::Duration;

use foxglove::ws_protocol::client::ClientMessage;
use foxglove::ws_protocol::schema::Schema;
use foxglove::ws_protocol::server::{Advertise, Channel, MessageData, ServerInfo, Status};
use foxglove::ws_protocol::{BinaryMessage, JsonMessage};
use futures_util::{SinkExt, StreamExt};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::Notify;
use tokio::task::JoinSet;
use tokio_tungstenite::tungstenite::handshake::server::{ErrorResponse, Request, Response};
use tokio_tungstenite::tungstenite::http::{HeaderValue, StatusCode};
use tokio_tungstenite::tungstenite::protocol::WebSocketConfig;
use tokio_tungstenite::tungstenite::Message;
use tokio_util::sync::CancellationToken;

/// The subprotocols a viewer may ask for, in radiod's order of preference: the Foxglove
/// app's current name for protocol v1, then its earlier one.
pub const SUBPROTOCOLS: [&str; 2] = ["foxglove.sdk.v1", "foxglove.websocket.v1"];

/// How long a new connection has to complete its WebSocket upgrade.
pub const HANDSHAKE_TIMEOUT: Duration = Duration::from_secs(10);

/// The largest frame a viewer may send (subscriptions are small JSON).
pub const MAX_CLIENT_FRAME: usize = 64 * 1024;

/// How long a viewer's writer waits for one frame to leave before giving the viewer up at
/// shutdown.
const CLOSE_WAIT: Duration = Duration::from_millis(500);

/// The server's limits, from `[daemon.live_view]`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Limits {
    /// Frames each of a viewer's two queues holds.
    pub backlog: usize,
    /// Viewers connected at once.
    pub max_viewers: usize,
}

/// One connected viewer, as the API shows it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ViewerStats {
    pub addr: SocketAddr,
    /// Subscriptions it holds now.
    pub subscriptions: usize,
    /// Message frames written to its socket.
    pub sent: u64,
    /// Message frames dropped from its full queue (the oldest first).
    pub dropped: u64,
}

/// What the server has done so far.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct HubStats {
    pub viewers: Vec<ViewerStats>,
    /// Message frames dropped from full viewer queues, every viewer so far together.
    pub viewer_dropped: u64,
    /// Connections refused because `max_viewers` were connected.
    pub refused: u64,
    /// Viewers disconnected because their control queue was full.
    pub disconnected_slow: u64,
}

/// A viewer's two queues and its subscriptions, under the hub's lock.
#[derive(Debug, Default)]
struct Outbox {
    control: VecDeque<Message>,
    data: VecDeque<Message>,
    /// Channel id → the viewer's subscription id for it.
    by_channel: BTreeMap<u64, u32>,
}

#[derive(Debug)]
struct Viewer {
    addr: SocketAddr,
    outbox: Mutex<Outbox>,
    ready: Notify,
    gone: CancellationToken,
    sent: AtomicU64,
    dropped: AtomicU64,
}

impl Viewer {
    fn outbox(&self) -> MutexGuard<'_, Outbox> {
        self.outbox.lock().unwrap_or_else(PoisonError::into_inner)
    }
}

#[derive(Debug, Default)]
struct State {
    /// Every channel's advertisement, by id (ids from 1, in order of first message).
    channels: BTreeMap<u64, Channel<'static>>,
    by_topic: BTreeMap<String, u64>,
    viewers: BTreeMap<u64, Arc<Viewer>>,
    next_viewer: u64,
}

/// The channels and the viewers: shared by the publisher, the accept loop and every viewer's
/// tasks.
#[derive(Debug)]
pub struct Hub {
    limits: Limits,
    name: String,
    state: Mutex<State>,
    viewer_dropped: AtomicU64,
    refused: AtomicU64,
    disconnected_slow: AtomicU64,
}

impl Hub {
    pub fn new(name: String, limits: Limits) -> Hub {
        Hub {
            limits,
            name,
            state: Mutex::new(State::default()),
            viewer_dropped: AtomicU64::new(0),
            refused: AtomicU64::new(0),
            disconnected_slow: AtomicU64::new(0),
        }
    }

    fn state(&self) -> MutexGuard<'_, State> {
        self.state.lock().unwrap_or_else(PoisonError::into_inner)
    }

    /// The channel for `topic`, advertised to every viewer on creation. `None` if the schema
    /// cannot be encoded for the protocol (not for the protobuf descriptor sets radiod has).
    pub fn channel(&self, topic: &str, encoding: &str, schema: Option<Schema<'_>>) -> Option<u64> {
        let mut state = self.state();
        if let Some(&id) = state.by_topic.get(topic) {
            return Some(id);
        }
        let id = u64::try_from(state.channels.len()).unwrap_or(u64::MAX) + 1;
        let mut builder = Channel::builder(id, topic.to_owned(), encoding.to_owned());
        if let Some(schema) = schema {
            builder = builder.with_schema(schema);
        }
        let channel = builder.build().ok()?.into_owned();
        let advert = Message::Text(Advertise::new([channel.clone()]).to_string().into());
        state.channels.insert(id, channel);
        state.by_topic.insert(topic.to_owned(), id);
        for viewer in state.viewers.values() {
            self.push_control(viewer, advert.clone());
        }
        Some(id)
    }

    /// Hands one message of `channel` to every viewer subscribed to it.
    pub fn publish(&self, channel: u64, log_time_ns: u64, data: &[u8]) {
        let state = self.state();
        for viewer in state.viewers.values() {
            let mut outbox = viewer.outbox();
            let Some(&sub) = outbox.by_channel.get(&channel) else {
                continue;
            };
            let frame = MessageData::new(sub, log_time_ns, data).to_bytes();
            if outbox.data.len() >= self.limits.backlog {
                outbox.data.pop_front();
                viewer.dropped.fetch_add(1, Ordering::Relaxed);
                self.viewer_dropped.fetch_add(1, Ordering::Relaxed);
            }
            outbox.data.push_back(Message::Binary(frame.into()));
            drop(outbox);
            viewer.ready.notify_one();
        }
    }

    /// Queues a control frame; a viewer whose control queue is full is disconnected.
    fn push_control(&self, viewer: &Viewer, frame: Message) {
        let mut outbox = viewer.outbox();
        if outbox.control.len() >= self.limits.backlog {
            drop(outbox);
            if !viewer.gone.is_cancelled() {
                self.disconnected_slow.fetch_add(1, Ordering::Relaxed);
                tracing::warn!(viewer = %viewer.addr, "live view: a viewer read too slowly to follow the channels; disconnected");
                viewer.gone.cancel();
            }
            return;
        }
        outbox.control.push_back(frame);
        drop(outbox);
        viewer.ready.notify_one();
    }

    /// Registers a viewer: its `serverInfo` and every channel so far are its first frames, so
    /// a channel created meanwhile is advertised exactly once.
    fn join(&self, addr: SocketAddr, session: &str) -> (u64, Arc<Viewer>) {
        let mut state = self.state();
        let viewer = Arc::new(Viewer {
            addr,
            outbox: Mutex::new(Outbox::default()),
            ready: Notify::new(),
            gone: CancellationToken::new(),
            sent: AtomicU64::new(0),
            dropped: AtomicU64::new(0),
        });
        let info = ServerInfo::new(self.name.clone()).with_session_id(session.to_owned());
        self.push_control(&viewer, Message::Text(info.to_string().into()));
        if !state.channels.is_empty() {
            let all = Advertise::new(state.channels.values().cloned());
            self.push_control(&viewer, Message::Text(all.to_string().into()));
        }
        let id = state.next_viewer;
        state.next_viewer += 1;
        state.viewers.insert(id, Arc::clone(&viewer));
        (id, viewer)
    }

    fn leave(&self, id: u64) {
        self.state().viewers.remove(&id);
    }

    fn full(&self) -> bool {
        self.state().viewers.len() >= self.limits.max_viewers
    }

    /// Applies one frame from a viewer; `Err` ends its connection.
    fn on_frame(&self, viewer: &Viewer, frame: &Message, warned: &mut u8) -> Result<(), ()> {
        let text = match frame {
            Message::Text(_) | Message::Binary(_) => frame,
            Message::Close(_) => return Err(()),
            // Pings are answered by tungstenite; pongs and raw frames carry nothing for us.
            _ => return Ok(()),
        };
        let state = self.state();
        match ClientMessage::try_from(text) {
            Ok(ClientMessage::Subscribe(s)) => {
                let mut outbox = viewer.outbox();
                for sub in s.subscriptions {
                    if state.channels.contains_key(&sub.channel_id) {
                        outbox.by_channel.insert(sub.channel_id, sub.id);
                    }
                }
            }
            Ok(ClientMessage::Unsubscribe(u)) => {
                let mut outbox = viewer.outbox();
                outbox
                    .by_channel
                    .retain(|_, sub| !u.subscription_ids.contains(sub));
            }
            Ok(_) => self.warn_once(
                viewer,
                warned,
                1,
                "radiod's live view serves subscriptions only",
            ),
            Err(e) => self.warn_once(viewer, warned, 2, &format!("unreadable message: {e}")),
        }
        Ok(())
    }

    fn warn_once(&self, viewer: &Viewer, warned: &mut u8, bit: u8, message: &str) {
        if *warned & bit == 0 {
            *warned |= bit;
            self.push_control(
                viewer,
                Message::Text(Status::warning(message).to_string().into()),
            );
        }
    }

    pub fn stats(&self) -> HubStats {
        let state = self.state();
        let viewers = state
            .viewers
            .values()
            .map(|v| ViewerStats {
                addr: v.addr,
                subscriptions: v.outbox().by_channel.len(),
                sent: v.sent.load(Ordering::Relaxed),
                dropped: v.dropped.load(Ordering::Relaxed),
            })
            .collect();
        HubStats {
            viewers,
            viewer_dropped: self.viewer_dropped.load(Ordering::Relaxed),
            refused: self.refused.load(Ordering::Relaxed),
            disconnected_slow: self.disconnected_slow.load(Ordering::Relaxed),
        }
    }

    pub fn clients(&self) -> usize {
        self.state().viewers.len()
    }
}

/// Accepts viewers on `listener` until `shutdown`, then closes every connection, waiting at
/// most `stop_wait` for them.
pub async fn serve(
    hub: Arc<Hub>,
    listener: TcpListener,
    shutdown: CancellationToken,
    stop_wait: Duration,
) {
    let session = format!("radiod-{}", std::process::id());
    let mut viewers = JoinSet::new();
    loop {
        tokio::select! {
            () = shutdown.cancelled() => break,
            accepted = listener.accept() => match accepted {
                Ok((stream, addr)) => {
                    viewers.spawn(connection(Arc::clone(&hub), stream, addr, session.clone(), shutdown.clone()));
                }
                Err(e) => {
                    // Out of file descriptors, typically: wait instead of spinning.
                    tracing::warn!(error = %e, "live view: accept failed");
                    tokio::time::sleep(Duration::from_millis(100)).await;
                }
            },
            Some(_) = viewers.join_next(), if !viewers.is_empty() => {}
        }
    }
    drop(listener);
    let all_closed = async { while viewers.join_next().await.is_some() {} };
    if tokio::time::timeout(stop_wait, all_closed).await.is_err() {
        tracing::warn!("live view: viewers did not close within {stop_wait:?}; leaving them");
        viewers.abort_all();
    }
}

/// The upgrade's answer: the subprotocol radiod prefers among those offered, or a refusal.
#[allow(clippy::result_large_err)] // tungstenite's callback type
fn negotiate(req: &Request, mut res: Response, full: bool) -> Result<Response, ErrorResponse> {
    let refuse = |status: StatusCode, why: &str| {
        let mut r = ErrorResponse::new(Some(why.to_owned()));
        *r.status_mut() = status;
        r
    };
    if full {
        return Err(refuse(
            StatusCode::SERVICE_UNAVAILABLE,
            "radiod's live view has its maximum of viewers connected",
        ));
    }
    let offered: Vec<&str> = req
        .headers()
        .get_all("sec-websocket-protocol")
        .iter()
        .flat_map(|h| h.to_str().unwrap_or_default().split(','))
        .map(str::trim)
        .collect();
    let Some(chosen) = SUBPROTOCOLS.iter().find(|p| offered.contains(p)) else {
        return Err(refuse(
            StatusCode::BAD_REQUEST,
            "offer the subprotocol foxglove.sdk.v1 (or foxglove.websocket.v1)",
        ));
    };
    res.headers_mut()
        .insert("sec-websocket-protocol", HeaderValue::from_static(chosen));
    Ok(res)
}

async fn connection(
    hub: Arc<Hub>,
    stream: TcpStream,
    addr: SocketAddr,
    session: String,
    shutdown: CancellationToken,
) {
    let full = hub.full();
    let mut config = WebSocketConfig::default();
    config.max_message_size = Some(MAX_CLIENT_FRAME);
    config.max_frame_size = Some(MAX_CLIENT_FRAME);
    let upgrade = tokio_tungstenite::accept_hdr_async_with_config(
        stream,
        |req: &Request, res: Response| negotiate(req, res, full),
        Some(config),
    );
    let ws = match tokio::time::timeout(HANDSHAKE_TIMEOUT, upgrade).await {
        Ok(Ok(ws)) => ws,
        Ok(Err(e)) => {
            if full {
                hub.refused.fetch_add(1, Ordering::Relaxed);
            }
            tracing::debug!(viewer = %addr, error = %e, "live view: upgrade refused");
            return;
        }
        Err(_) => {
            tracing::debug!(viewer = %addr, "live view: no WebSocket upgrade in time; closed");
            return;
        }
    };
    let (id, viewer) = hub.join(addr, &session);
    tracing::info!(viewer = %addr, "live view: a viewer connected");
    let (mut tx, mut rx) = ws.split();
    let gone = viewer.gone.clone();
    let writer = async {
        loop {
            let next = {
                let mut outbox = viewer.outbox();
                outbox.control.pop_front().or_else(|| {
                    let frame = outbox.data.pop_front();
                    if frame.is_some() {
                        viewer.sent.fetch_add(1, Ordering::Relaxed);
                    }
                    frame
                })
            };
            let Some(frame) = next else {
                tokio::select! {
                    () = viewer.ready.notified() => continue,
                    () = gone.cancelled() => break,
                    () = shutdown.cancelled() => break,
                }
            };
            tokio::select! {
                sent = tx.send(frame) => if sent.is_err() { break },
                () = gone.cancelled() => break,
                () = shutdown.cancelled() => break,
            }
        }
        // A viewer that never reads must not hold radiod's shutdown: the close is bounded.
        let _ = tokio::time::timeout(CLOSE_WAIT, tx.close()).await;
    };
    let reader = async {
        let mut warned = 0;
        loop {
            tokio::select! {
                frame = rx.next() => match frame {
                    Some(Ok(frame)) => if hub.on_frame(&viewer, &frame, &mut warned).is_err() { break },
                    // A protocol error, an oversized frame, or a reset: the viewer is gone.
                    Some(Err(_)) | None => break,
                },
                () = gone.cancelled() => break,
                () = shutdown.cancelled() => break,
            }
        }
        gone.cancel();
    };
    tokio::join!(writer, reader);
    hub.leave(id);
    tracing::info!(
        viewer = %addr,
        sent = viewer.sent.load(Ordering::Relaxed),
        dropped = viewer.dropped.load(Ordering::Relaxed),
        "live view: a viewer left"
    );
}

#[cfg(test)]
mod tests {
    use super::*;

    fn hub(backlog: usize) -> Hub {
        Hub::new(
            "radiod test".to_owned(),
            Limits {
                backlog,
                max_viewers: 2,
            },
        )
    }

    fn subscribe(hub: &Hub, viewer: &Viewer, sub: u32, channel: u64) {
        let text = format!(
            r#"{{"op":"subscribe","subscriptions":[{{"id":{sub},"channelId":{channel}}}]}}"#
        );
        hub.on_frame(viewer, &Message::Text(text.into()), &mut 0)
            .unwrap();
    }

    #[test]
    fn a_full_viewer_queue_drops_its_oldest_and_counts_per_viewer() {
        let hub = hub(3);
        let ch = hub.channel("/a", "json", None).unwrap();
        let (_, slow) = hub.join("127.0.0.1:1".parse().unwrap(), "s");
        let (_, other) = hub.join("127.0.0.1:2".parse().unwrap(), "s");
        subscribe(&hub, &slow, 7, ch);
        for i in 0..5u8 {
            hub.publish(ch, u64::from(i), &[i]);
        }
        let outbox = slow.outbox();
        // The two oldest went; the frames left are 2, 3, 4 under subscription 7.
        let kept: Vec<(u32, u64, u8)> = outbox
            .data
            .iter()
            .map(|m| {
                let b = m.clone().into_data();
                let sub = u32::from_le_bytes(b[1..5].try_into().unwrap());
                let t = u64::from_le_bytes(b[5..13].try_into().unwrap());
                (sub, t, b[13])
            })
            .collect();
        assert_eq!(kept, vec![(7, 2, 2), (7, 3, 3), (7, 4, 4)]);
        drop(outbox);
        assert!(
            other.outbox().data.is_empty(),
            "not subscribed, nothing queued"
        );
        let s = hub.stats();
        assert_eq!(s.viewer_dropped, 2);
        let dropped: Vec<u64> = s.viewers.iter().map(|v| v.dropped).collect();
        assert_eq!(dropped, vec![2, 0]);
    }

    #[test]
    fn a_viewer_gets_every_channel_once_and_a_full_control_queue_disconnects() {
        let hub = hub(3);
        hub.channel("/a", "json", None).unwrap();
        let (_, v) = hub.join("127.0.0.1:1".parse().unwrap(), "s");
        // serverInfo, then the one channel so far.
        let texts: Vec<String> = v
            .outbox()
            .control
            .iter()
            .map(|m| m.clone().into_text().unwrap().to_string())
            .collect();
        assert!(texts[0].contains(r#""op":"serverInfo""#), "{texts:?}");
        assert!(texts[1].contains(r#""topic":"/a""#), "{texts:?}");
        assert_eq!(
            hub.channel("/a", "json", None),
            Some(1),
            "known topic, no new advert"
        );
        assert_eq!(v.outbox().control.len(), 2);
        hub.channel("/b", "json", None).unwrap();
        assert!(!v.gone.is_cancelled());
        hub.channel("/c", "json", None).unwrap();
        assert!(v.gone.is_cancelled(), "its control queue was full");
        assert_eq!(hub.stats().disconnected_slow, 1);
    }

    /// A WebSocket upgrade offering `protocols`; the HTTP status of a refusal, or the first
    /// text frame of an accepted connection (with the connection).
    async fn open(
        addr: SocketAddr,
        protocols: &str,
    ) -> Result<(tokio_tungstenite::WebSocketStream<TcpStream>, String), u16> {
        use tokio_tungstenite::tungstenite::client::IntoClientRequest;
        use tokio_tungstenite::tungstenite::Error;
        let stream = TcpStream::connect(addr).await.unwrap();
        let mut req = format!("ws://{addr}").into_client_request().unwrap();
        if !protocols.is_empty() {
            req.headers_mut()
                .insert("sec-websocket-protocol", protocols.parse().unwrap());
        }
        match tokio_tungstenite::client_async(req, stream).await {
            Ok((mut ws, res)) => {
                let chosen = res.headers()["sec-websocket-protocol"].to_str().unwrap();
                assert_eq!(chosen, "foxglove.sdk.v1");
                let Some(Ok(Message::Text(first))) = ws.next().await else {
                    panic!("no serverInfo");
                };
                Ok((ws, first.to_string()))
            }
            Err(Error::Http(res)) => Err(res.status().as_u16()),
            Err(e) => panic!("{e}"),
        }
    }

    #[tokio::test]
    async fn upgrades_need_the_subprotocol_and_a_free_place() {
        let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        let hub = Arc::new(Hub::new(
            "radiod test".to_owned(),
            Limits {
                backlog: 16,
                max_viewers: 1,
            },
        ));
        let stop = CancellationToken::new();
        let server = tokio::spawn(serve(
            Arc::clone(&hub),
            listener,
            stop.clone(),
            Duration::from_secs(2),
        ));
        assert_eq!(open(addr, "").await.err(), Some(400));
        assert_eq!(open(addr, "json, mqtt").await.err(), Some(400));
        let (mut first, info) = open(addr, "foxglove.websocket.v1, foxglove.sdk.v1")
            .await
            .unwrap();
        assert!(info.contains(r#""op":"serverInfo""#), "{info}");
        assert!(info.contains("radiod test"), "{info}");
        assert_eq!(hub.clients(), 1);
        assert_eq!(open(addr, "foxglove.sdk.v1").await.err(), Some(503));
        assert_eq!(hub.stats().refused, 1);
        // A subscribed viewer gets the message frames of its channel, as the protocol lays
        // them out: opcode 1, its subscription id and the log time little-endian, the data.
        let ch = hub.channel("/a", "json", None).unwrap();
        let Some(Ok(Message::Text(advert))) = first.next().await else {
            panic!("no advertise");
        };
        assert!(advert.contains(r#""topic":"/a""#), "{advert}");
        let sub = format!(r#"{{"op":"subscribe","subscriptions":[{{"id":9,"channelId":{ch}}}]}}"#);
        first.send(Message::Text(sub.into())).await.unwrap();
        let frame = loop {
            hub.publish(ch, 77, b"{}");
            match tokio::time::timeout(Duration::from_millis(50), first.next()).await {
                Ok(Some(Ok(Message::Binary(b)))) => break b,
                Ok(other) => panic!("{other:?}"),
                Err(_) => {} // not subscribed yet
            }
        };
        assert_eq!(
            &frame[..],
            &[1, 9, 0, 0, 0, 77, 0, 0, 0, 0, 0, 0, 0, b'{', b'}']
        );
        // At shutdown the server closes the connection and returns.
        stop.cancel();
        tokio::time::timeout(Duration::from_secs(5), server)
            .await
            .unwrap()
            .unwrap();
        assert_eq!(hub.clients(), 0);
    }

    #[test]
    fn unsubscribe_and_unknown_requests() {
        let hub = hub(8);
        let ch = hub.channel("/a", "json", None).unwrap();
        let (_, v) = hub.join("127.0.0.1:1".parse().unwrap(), "s");
        subscribe(&hub, &v, 3, ch);
        subscribe(&hub, &v, 4, 99); // no such channel: ignored
        assert_eq!(v.outbox().by_channel.len(), 1);
        let mut warned = 0;
        let un = r#"{"op":"unsubscribe","subscriptionIds":[3]}"#;
        hub.on_frame(&v, &Message::Text(un.into()), &mut warned)
            .unwrap();
        assert!(v.outbox().by_channel.is_empty());
        let before = v.outbox().control.len();
        for _ in 0..3 {
            hub.on_frame(&v, &Message::Text("{not json".into()), &mut warned)
                .unwrap();
        }
        assert_eq!(v.outbox().control.len(), before + 1, "warned once");
        assert!(hub
            .on_frame(&v, &Message::Close(None), &mut warned)
            .is_err());
    }
}
