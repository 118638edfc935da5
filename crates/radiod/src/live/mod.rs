//! The live view: the run in Foxglove while it happens, over the Foxglove WebSocket protocol
//! ([`server`]: the SDK's protocol types, radiod's own per-viewer queues;
//! `[daemon.live_view]`, `radiod --live-view`; `docs/live-view.md`).
//!
//! # Where its data comes from
//! From the same place as the recording's: every event the daemon hands to
//! [`Recording::record`] (the recorder pumps' state, setpoints, log samples, console lines,
//! radio health and battery, and the scene pump's geofence and network once a second; the
//! pose router's poses; the network's computation packets; controller changes; marks) is
//! offered to the view as well, whether or not a file is being written. The view's own task
//! adds, once every [`SCENE_PERIOD`], the fixed `map` → `world` transform on `/tf_static`,
//! which a recording holds once per file.
//!
//! # Topics and schemas
//! Every message goes out under the recorder's topic with the recorder's schema record: both
//! come from the recorder's [`encode`] and [`SchemaKind::descriptor_set`], so a Foxglove
//! layout made on a recording works live, byte for byte. The view has no topic of its own.
//!
//! [`SchemaKind::descriptor_set`]: crate::record::schema::SchemaKind::descriptor_set
//!
//! # Queues (a viewer can never slow a radio)
//! 1. Offer → the view's task: a tokio mpsc of `queue` items, `try_send` only. When full the
//!    item is dropped and counted ([`LiveViewStats::dropped`]); the task logs a warning with
//!    the count at most once per [`SCENE_PERIOD`].
//! 2. The task → each viewer: the viewer's own queue of `client_backlog` frames
//!    ([`server::Hub`]). When full the viewer's oldest frame is dropped and counted, for that
//!    viewer and in total ([`LiveViewStats::viewer_dropped`]).
//!
//! The task waits on nothing a viewer does: publishing appends to the viewers' queues under a
//! short lock, and each viewer's writer drains its own.

pub mod server;

use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use foxglove::ws_protocol::schema::Schema;
use tokio::sync::mpsc;
use tokio::task::JoinHandle;
use tokio_util::sync::CancellationToken;

use crate::config::LiveViewSection;
use crate::daemon::Recording;
use crate::record::encode::{encode, static_frames, Encoded};
use crate::record::event::{Event, WallTime};
pub use crate::record::scene::SCENE_PERIOD;
use crate::record::schema::{SchemaError, MESSAGE_ENCODING};

/// The longest radiod's shutdown waits for the WebSocket server to close its connections.
pub const STOP_WAIT: Duration = Duration::from_secs(2);

/// What the rest of radiod offers the view: an event as the recorder gets it, stamped as the
/// recorder stamps it.
#[derive(Debug, Clone, PartialEq)]
pub struct LiveItem {
    pub at: WallTime,
    pub event: Event,
}

#[derive(Debug)]
struct Shared {
    dropped: AtomicU64,
    published: AtomicU64,
    hub: Arc<server::Hub>,
}

/// The way into the view: cheap to clone, never waits.
#[derive(Debug, Clone)]
pub struct LiveTap {
    tx: mpsc::Sender<LiveItem>,
    shared: Arc<Shared>,
}

impl LiveTap {
    /// Offers `item`; `false` when the queue was full (counted) or the view has stopped.
    pub fn offer(&self, item: LiveItem) -> bool {
        match self.tx.try_send(item) {
            Ok(()) => true,
            Err(mpsc::error::TrySendError::Full(_)) => {
                self.shared.dropped.fetch_add(1, Ordering::Relaxed);
                false
            }
            Err(mpsc::error::TrySendError::Closed(_)) => false,
        }
    }
}

/// What the view has done so far.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LiveViewStats {
    /// `ws://host:port`, the address Foxglove opens.
    pub url: String,
    /// Viewers connected now.
    pub clients: usize,
    /// Messages published (each goes to every viewer subscribed to its topic).
    pub published: u64,
    /// Items dropped because the view's queue was full.
    pub dropped: u64,
    /// Message frames dropped from full viewer queues, all viewers so far together.
    pub viewer_dropped: u64,
    /// Connections refused because `max_viewers` were connected.
    pub refused: u64,
    /// Viewers disconnected because they fell too far behind on channel advertisements.
    pub disconnected_slow: u64,
    /// Each connected viewer.
    pub viewers: Vec<server::ViewerStats>,
}

/// The running view (held by the daemon).
#[derive(Debug)]
pub struct LiveView {
    addr: SocketAddr,
    shared: Arc<Shared>,
}

impl LiveView {
    /// The address the server listens on (the port it got, for a configured port 0).
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// `ws://host:port`.
    pub fn url(&self) -> String {
        format!("ws://{}", self.addr)
    }

    pub fn stats(&self) -> LiveViewStats {
        let hub = self.shared.hub.stats();
        LiveViewStats {
            url: self.url(),
            clients: hub.viewers.len(),
            published: self.shared.published.load(Ordering::Relaxed),
            dropped: self.shared.dropped.load(Ordering::Relaxed),
            viewer_dropped: hub.viewer_dropped,
            refused: hub.refused,
            disconnected_slow: hub.disconnected_slow,
            viewers: hub.viewers,
        }
    }
}

/// Why the view would not start.
#[derive(Debug, thiserror::Error)]
pub enum LiveViewError {
    #[error("cannot serve the live view on {addr}: {message}")]
    Bind { addr: SocketAddr, message: String },
    #[error(transparent)]
    Schema(#[from] SchemaError),
}

/// Starts the server on `section.listen` and the task that feeds it; `recording` is where
/// offered items come from (it gets the tap) and whose clock stamps the fixed transform.
/// Everything stops with `shutdown`.
pub async fn start(
    section: &LiveViewSection,
    recording: &Recording,
    shutdown: CancellationToken,
) -> Result<(LiveView, JoinHandle<()>), LiveViewError> {
    let listen = section.listen;
    let listener =
        tokio::net::TcpListener::bind(listen)
            .await
            .map_err(|e| LiveViewError::Bind {
                addr: listen,
                message: e.to_string(),
            })?;
    let addr = listener.local_addr().map_err(|e| LiveViewError::Bind {
        addr: listen,
        message: e.to_string(),
    })?;
    let hub = Arc::new(server::Hub::new(
        format!("radiod {}", env!("CARGO_PKG_VERSION")),
        server::Limits {
            backlog: usize::try_from(section.client_backlog).unwrap_or(usize::MAX),
            max_viewers: usize::try_from(section.max_viewers).unwrap_or(usize::MAX),
        },
    ));
    let shared = Arc::new(Shared {
        dropped: AtomicU64::new(0),
        published: AtomicU64::new(0),
        hub: Arc::clone(&hub),
    });
    let capacity = usize::try_from(section.queue).unwrap_or(usize::MAX);
    let (tx, rx) = mpsc::channel(capacity);
    recording.attach_live(LiveTap {
        tx,
        shared: Arc::clone(&shared),
    });
    let publisher = Publisher {
        channels: BTreeMap::new(),
        shared: Arc::clone(&shared),
    };
    let view = LiveView {
        addr,
        shared: Arc::clone(&shared),
    };
    tracing::info!(url = %view.url(), "live view: in Foxglove, Open connection, Foxglove WebSocket, this URL");
    let accept = tokio::spawn(server::serve(hub, listener, shutdown.clone(), STOP_WAIT));
    let task = tokio::spawn(run(
        publisher,
        rx,
        recording.clone(),
        shared,
        shutdown,
        accept,
    ));
    Ok((view, task))
}

async fn run(
    mut publisher: Publisher,
    mut rx: mpsc::Receiver<LiveItem>,
    clock: Recording,
    shared: Arc<Shared>,
    shutdown: CancellationToken,
    accept: JoinHandle<()>,
) {
    let mut tick = tokio::time::interval(SCENE_PERIOD);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut dropped_seen = 0;
    loop {
        tokio::select! {
            () = shutdown.cancelled() => break,
            item = rx.recv() => match item {
                Some(item) => publisher.publish(&item),
                None => break,
            },
            _ = tick.tick() => {
                // No latching in the protocol: republished, so a viewer that connects gets it
                // within a period.
                let at = clock.now();
                publisher.put(at, &static_frames(at));
                let dropped = shared.dropped.load(Ordering::Relaxed);
                if dropped > dropped_seen {
                    tracing::warn!(
                        lost = dropped - dropped_seen,
                        total = dropped,
                        "the live view fell behind: events dropped (its queue is full)"
                    );
                    dropped_seen = dropped;
                }
            }
        }
    }
    // The server closes every connection, each bounded (a viewer that never answers the close
    // must not hold radiod's shutdown), and all of them within STOP_WAIT.
    shutdown.cancel();
    if tokio::time::timeout(STOP_WAIT + STOP_WAIT, accept)
        .await
        .is_err()
    {
        tracing::warn!("the live view's server did not stop in time; leaving it");
    }
}

/// The task's state: one channel per topic, created on its first message.
struct Publisher {
    shared: Arc<Shared>,
    /// Bounded by the vehicles' names times the kinds of event, plus the global topics.
    channels: BTreeMap<String, u64>,
}

impl Publisher {
    fn put(&mut self, at: WallTime, m: &Encoded) {
        let channel = match self.channels.get(&m.topic) {
            Some(&c) => c,
            None => {
                // The schemas are tested to hold every kind; a build where they did not would
                // show the topic without a schema rather than stop the view.
                let data = m.schema.descriptor_set().ok();
                let schema = data
                    .as_deref()
                    .map(|d| Schema::new(m.schema.full_name(), "protobuf", d));
                let Some(c) = self.shared.hub.channel(&m.topic, MESSAGE_ENCODING, schema) else {
                    return;
                };
                self.channels.insert(m.topic.clone(), c);
                c
            }
        };
        self.shared.hub.publish(channel, at.unix_ns, &m.data);
        self.shared.published.fetch_add(1, Ordering::Relaxed);
    }

    fn publish(&mut self, item: &LiveItem) {
        for m in encode(item.at, &item.event) {
            self.put(item.at, &m);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn a_full_queue_drops_and_counts() {
        let (tx, _rx) = mpsc::channel(2);
        let limits = server::Limits {
            backlog: 16,
            max_viewers: 1,
        };
        let shared = Arc::new(Shared {
            dropped: AtomicU64::new(0),
            published: AtomicU64::new(0),
            hub: Arc::new(server::Hub::new(String::new(), limits)),
        });
        let tap = LiveTap {
            tx,
            shared: Arc::clone(&shared),
        };
        let item = LiveItem {
            at: WallTime::default(),
            event: Event::Mark("m".to_owned()),
        };
        assert!(tap.offer(item.clone()));
        assert!(tap.offer(item.clone()));
        assert!(!tap.offer(item.clone()));
        assert!(!tap.offer(item));
        assert_eq!(shared.dropped.load(Ordering::Relaxed), 2);
    }
}
