//! The live view: the run in Foxglove while it happens, over the Foxglove SDK's WebSocket
//! server (`[daemon.live_view]`, `radiod --live-view`; `docs/live-view.md`).
//!
//! # Where its data comes from
//! From the same place as the recording's: every event the daemon hands to
//! [`Recording::record`] (the recorder pumps' state, setpoints, log samples, console lines and
//! radio health and battery; the pose router's poses; the network's computation packets;
//! controller changes; marks) is offered to the view as well, whether or not a file is being
//! written. The view's own task adds, once every [`SCENE_PERIOD`], the geofence and the
//! computation network's edges.
//!
//! # Topics and schemas
//! Whatever the recorder writes goes out under the same topic with the same schema record:
//! both come from the recorder's [`encode`] and [`SchemaKind::descriptor_set`], so a Foxglove
//! layout made on a recording works live, byte for byte. What only the live view has:
//! - `/cf/<name>/setpoint_pose` (`foxglove.PoseInFrame`): the setpoint as a frame beside the pose;
//! - `/geofence` (`foxglove.SceneUpdate`): the box;
//! - `/network` (`foxglove.SceneUpdate`): one line per edge between its agents' latest poses,
//!   red (nothing delivered) through yellow to green (everything), grey when idle, over the
//!   last period ([`scene`]).
//!
//! # Queues (a viewer can never slow a radio)
//! 1. Offer → the view's task: a tokio mpsc of `queue` items, `try_send` only. When full the
//!    item is dropped and counted ([`LiveViewStats::dropped`]); the task logs a warning with
//!    the count at most once per [`SCENE_PERIOD`].
//! 2. The task → each viewer: the SDK's own queue of `client_backlog` messages per client.
//!    When full the SDK drops that viewer's oldest message (and logs, throttled); it does not
//!    count them, so neither can radiod.
//!
//! The task waits on nothing a viewer does: `log` hands each message to the SDK's per-client
//! queues without blocking. Its one other wait is the network's stats call, which is a caller
//! waiting on the network task, never on a radio.

pub mod scene;

use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, PoisonError};
use std::time::Duration;

use foxglove::messages::SceneUpdate;
use foxglove::{Channel, Context, PartialMetadata, RawChannel, Schema, WebSocketServer};
use prost::Message as _;
use tokio::sync::mpsc;
use tokio::task::JoinHandle;
use tokio_util::sync::CancellationToken;

use crate::config::{Config, LiveViewSection};
use crate::daemon::Recording;
use crate::network::NetworkHandle;
use crate::record::encode::{encode, WORLD_FRAME};
use crate::record::event::{Event, WallTime};
use crate::record::schema::{foxglove as fg, SchemaError, SchemaKind, MESSAGE_ENCODING};

/// How often the geofence and the network's edges are published, and the longest between two
/// drop warnings.
pub const SCENE_PERIOD: Duration = Duration::from_secs(1);

/// The longest radiod's shutdown waits for the WebSocket server to close its connections.
pub const STOP_WAIT: Duration = Duration::from_secs(2);

/// The geofence's topic.
pub const GEOFENCE_TOPIC: &str = "/geofence";
/// The computation network's topic.
pub const NETWORK_TOPIC: &str = "/network";

/// What the rest of radiod offers the view: an event as the recorder gets it, stamped as the
/// recorder stamps it.
#[derive(Debug, Clone, PartialEq)]
pub struct LiveItem {
    pub at: WallTime,
    pub event: Event,
}

#[derive(Debug, Default)]
struct Shared {
    dropped: AtomicU64,
    published: AtomicU64,
    server: Mutex<Option<foxglove::WebSocketServerHandle>>,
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
    /// Messages handed to the SDK (each goes to every viewer subscribed to its topic).
    pub published: u64,
    /// Items dropped because the view's queue was full.
    pub dropped: u64,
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
        let clients = self
            .shared
            .server
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .as_ref()
            .map_or(0, foxglove::WebSocketServerHandle::client_count);
        LiveViewStats {
            url: self.url(),
            clients,
            published: self.shared.published.load(Ordering::Relaxed),
            dropped: self.shared.dropped.load(Ordering::Relaxed),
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
/// offered items come from (it gets the tap) and whose clock stamps the scenes. Everything
/// stops with `shutdown`.
pub async fn start(
    section: &LiveViewSection,
    config: &Config,
    network: NetworkHandle,
    recording: &Recording,
    shutdown: CancellationToken,
) -> Result<(LiveView, JoinHandle<()>), LiveViewError> {
    let listen = section.listen;
    let ctx = Context::new();
    let host = match listen.ip() {
        std::net::IpAddr::V4(ip) => ip.to_string(),
        std::net::IpAddr::V6(ip) => format!("[{ip}]"),
    };
    let backlog = usize::try_from(section.client_backlog).unwrap_or(usize::MAX);
    let server = WebSocketServer::new()
        .name(format!("radiod {}", env!("CARGO_PKG_VERSION")))
        .bind(host, listen.port())
        .message_backlog_size(backlog)
        .context(&ctx)
        .start()
        .await
        .map_err(|e| LiveViewError::Bind {
            addr: listen,
            message: e.to_string(),
        })?;
    let addr = SocketAddr::new(listen.ip(), server.port());
    let shared = Arc::new(Shared {
        server: Mutex::new(Some(server)),
        ..Shared::default()
    });
    let capacity = usize::try_from(section.queue).unwrap_or(usize::MAX);
    let (tx, rx) = mpsc::channel(capacity);
    recording.attach_live(LiveTap {
        tx,
        shared: Arc::clone(&shared),
    });
    let agents = config
        .crazyflies
        .iter()
        .filter_map(|c| Some((c.name.clone(), c.agent?)))
        .collect();
    let publisher = Publisher {
        channels: BTreeMap::new(),
        geofence_channel: ctx.channel_builder(GEOFENCE_TOPIC).build::<SceneUpdate>(),
        network_channel: ctx.channel_builder(NETWORK_TOPIC).build::<SceneUpdate>(),
        ctx,
        shared: Arc::clone(&shared),
        geofence: (config.geofence.min_m, config.geofence.max_m),
        agents,
        positions: BTreeMap::new(),
        previous_edges: BTreeMap::new(),
    };
    let view = LiveView {
        addr,
        shared: Arc::clone(&shared),
    };
    tracing::info!(url = %view.url(), "live view: in Foxglove, Open connection, Foxglove WebSocket, this URL");
    let task = tokio::spawn(run(
        publisher,
        rx,
        network,
        recording.clone(),
        shared,
        shutdown,
    ));
    Ok((view, task))
}

async fn run(
    mut publisher: Publisher,
    mut rx: mpsc::Receiver<LiveItem>,
    network: NetworkHandle,
    clock: Recording,
    shared: Arc<Shared>,
    shutdown: CancellationToken,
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
                let at = clock.now();
                publisher.publish_geofence(at);
                if let (Ok(graph), Ok(stats)) = (network.graph().await, network.stats().await) {
                    let edges: Vec<(u8, u8)> = graph.edges.iter().map(|e| (e.src, e.dst)).collect();
                    publisher.publish_network(at, &edges, &stats.edges);
                }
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
    // Take the handle out first: the lock is not held across the wait.
    let server = shared
        .server
        .lock()
        .unwrap_or_else(PoisonError::into_inner)
        .take();
    if let Some(server) = server {
        // The SDK closes every connection; a viewer that never answers the close must not hold
        // radiod's shutdown, so the wait is bounded (the sockets go with the process anyway).
        if tokio::time::timeout(STOP_WAIT, server.stop().wait())
            .await
            .is_err()
        {
            tracing::warn!("the live view's server did not stop within {STOP_WAIT:?}; leaving it");
        }
    }
}

/// The task's state: one SDK channel per topic, created on its first message.
struct Publisher {
    ctx: Arc<Context>,
    shared: Arc<Shared>,
    /// Bounded by the vehicles' names times the kinds of event, plus the global topics.
    channels: BTreeMap<String, Arc<RawChannel>>,
    geofence_channel: Channel<SceneUpdate>,
    network_channel: Channel<SceneUpdate>,
    geofence: ([f64; 3], [f64; 3]),
    /// Crazyflie name → its agent number (the config's).
    agents: BTreeMap<String, u8>,
    /// Agent → its latest pose, in the pose frame.
    positions: BTreeMap<u8, [f64; 3]>,
    previous_edges: BTreeMap<(u8, u8), (u64, u64)>,
}

impl Publisher {
    fn log(&mut self, topic: &str, kind: SchemaKind, at: WallTime, data: &[u8]) {
        let channel = match self.channels.get(topic) {
            Some(c) => Arc::clone(c),
            None => {
                // The compiled-in descriptors are tested to hold every kind; a build where
                // they did not would show the topic without a schema rather than stop the view.
                let schema = kind
                    .descriptor_set()
                    .ok()
                    .map(|d| Schema::new(kind.full_name(), "protobuf", d));
                let Ok(c) = self
                    .ctx
                    .channel_builder(topic)
                    .message_encoding(MESSAGE_ENCODING)
                    .schema(schema)
                    .build_raw()
                else {
                    return;
                };
                self.channels.insert(topic.to_owned(), Arc::clone(&c));
                c
            }
        };
        channel.log_with_meta(data, PartialMetadata::with_log_time(at.unix_ns));
        self.shared.published.fetch_add(1, Ordering::Relaxed);
    }

    fn publish(&mut self, item: &LiveItem) {
        let LiveItem { at, event } = item;
        for m in encode(*at, event) {
            self.log(&m.topic, m.schema, *at, &m.data);
        }
        match event {
            Event::Pose(p) => {
                if let Some(&agent) = self.agents.get(&p.cf) {
                    self.positions.insert(agent, p.position_m);
                }
            }
            Event::Setpoint(s) => {
                let msg = setpoint_pose(*at, [s.x_m, s.y_m, s.z_m], s.yaw_rad);
                let topic = format!("/cf/{}/setpoint_pose", s.cf);
                self.log(&topic, SchemaKind::PoseInFrame, *at, &msg.encode_to_vec());
            }
            _ => {}
        }
    }

    fn publish_geofence(&mut self, at: WallTime) {
        let (min_m, max_m) = self.geofence;
        self.geofence_channel.log_with_meta(
            &scene::geofence(at, min_m, max_m),
            PartialMetadata::with_log_time(at.unix_ns),
        );
        self.shared.published.fetch_add(1, Ordering::Relaxed);
    }

    fn publish_network(
        &mut self,
        at: WallTime,
        edges: &[(u8, u8)],
        reports: &[crate::network::EdgeReport],
    ) {
        let rates = scene::edge_rates(edges, reports, &mut self.previous_edges);
        self.network_channel.log_with_meta(
            &scene::network(at, &rates, &self.positions),
            PartialMetadata::with_log_time(at.unix_ns),
        );
        self.shared.published.fetch_add(1, Ordering::Relaxed);
    }
}

/// A setpoint as a pose: its position, and its yaw as a rotation about the frame's z axis.
fn setpoint_pose(at: WallTime, position_m: [f64; 3], yaw_rad: f64) -> fg::PoseInFrame {
    let [x, y, z] = position_m;
    let half = yaw_rad / 2.0;
    fg::PoseInFrame {
        timestamp: crate::record::encode::timestamp(at),
        frame_id: WORLD_FRAME.to_owned(),
        pose: Some(fg::Pose {
            position: Some(fg::Vector3 { x, y, z }),
            orientation: Some(fg::Quaternion {
                x: 0.0,
                y: 0.0,
                z: half.sin(),
                w: half.cos(),
            }),
        }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_setpoint_pose_turns_by_its_yaw_about_z() {
        let p = setpoint_pose(
            WallTime::from_unix_ns(1_500_000_000),
            [1.0, 2.0, -0.5],
            std::f64::consts::PI,
        );
        assert_eq!(p.frame_id, "world");
        let ts = p.timestamp.unwrap();
        assert_eq!((ts.seconds, ts.nanos), (1, 500_000_000));
        let pose = p.pose.unwrap();
        let pos = pose.position.unwrap();
        assert_eq!((pos.x, pos.y, pos.z), (1.0, 2.0, -0.5));
        let q = pose.orientation.unwrap();
        assert!((q.z - 1.0).abs() < 1e-12 && q.w.abs() < 1e-12);
    }

    #[tokio::test]
    async fn a_full_queue_drops_and_counts() {
        let (tx, _rx) = mpsc::channel(2);
        let shared = Arc::new(Shared::default());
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
